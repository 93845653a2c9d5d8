"""The object prompt on synthetic 240x320 frames: a textured background, a textured object, a
skin-coloured person whose hand lies over the object.

Measured on these scenes (the asserts keep a margin): IoU with the visible object 1.00 from the box,
1.00 from each of three points, 0.98-1.00 from the proposal for a moving held object (with or
without hands) and 1.00 for a still one.
"""

import cv2
import numpy as np
import pytest
from scipy import ndimage

from cari4d.core.errors import InputError
from cari4d.object.prompt import (
    PromptConfig,
    mask_from_box,
    mask_from_point,
    no_proposal_message,
    parse_box,
    parse_point,
    propose_object_mask,
)

H, W = 240, 320
YY, XX = np.mgrid[:H, :W]
BROWN = (160.0, 100.0, 80.0)  # close enough to the background's colours for GrabCut to have to work
BLUE = (60.0, 60.0, 150.0)


def iou(a, b):
    return np.logical_and(a, b).sum() / np.logical_or(a, b).sum()


def background(seed):
    """Diagonal grey-green stripes over smooth random noise: texture that must not pass for the object."""
    noise = ndimage.gaussian_filter(np.random.default_rng(seed).normal(0, 1, (H, W)), 6)
    shade = 25 * noise / noise.std() + 18 * np.sin((XX + 0.5 * YY) / 5.0)
    return np.array([110.0, 125.0, 105.0]) + shade[..., None] * np.array([1.0, 0.9, 1.1])


def ellipse(cx, cy, rx, ry):
    return ((XX - cx) / rx) ** 2 + ((YY - cy) / ry) ** 2 <= 1


def rectangle(x0, y0, x1, y1):
    return (XX >= x0) & (XX < x1) & (YY >= y0) & (YY < y1)


def person_at(hx, hy):
    """A body from the bottom-left corner, an arm to (hx, hy) and a hand disc of radius 11 there."""
    dx, dy = hx - 40, hy - 170
    t = np.clip(((XX - 40) * dx + (YY - 170) * dy) / (dx * dx + dy * dy), 0, 1)
    arm = (XX - 40 - t * dx) ** 2 + (YY - 170 - t * dy) ** 2 <= 7 ** 2
    return ellipse(30, 230, 45, 90) | arm | ellipse(hx, hy, 11, 11)


def compose(bg, obj, person, rng, colour=BROWN):
    """The frame: the object with its own stripes, the person in front, a slight blur and sensor noise."""
    img = bg.copy()
    img[obj] = np.array(colour) + (15 * np.sin(XX[obj] / 3.0) + 10 * np.cos(YY[obj] / 4.0))[:, None]
    img[person] = np.array([200.0, 160.0, 130.0])
    img = cv2.GaussianBlur(img, (0, 0), 0.8) + rng.normal(0, 3.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def scene():
    """A 70x50 object at x 140..210, y 90..140; the hand (x 134..156) over its left edge."""
    obj, person = rectangle(140, 90, 210, 140), person_at(145, 115)
    return compose(background(0), obj, person, np.random.default_rng(1)), obj & ~person, person


# ------------------------------------------------------------------------------------- parsing
@pytest.mark.parametrize("text, box", [("10,20,30,40", (10, 20, 30, 40)), (" 10 , 20,30 ,40 ", (10, 20, 30, 40)),
                                       ("1.5,2,3.5,4.25", (1.5, 2, 3.5, 4.25))])
def test_parse_box(text, box):
    assert parse_box(text) == box


@pytest.mark.parametrize("text", ["10,20,30", "10,20,30,40,50", "a,b,c,d", "", "nan,1,2,3", "0,0,inf,5",
                                  "30,20,10,40", "10,40,30,40"])
def test_parse_box_refuses(text):
    with pytest.raises(InputError, match="--object-box") as err:
        parse_box(text)
    assert "e.g. --object-box 120,80,260,210" in str(err.value)


def test_parse_point():
    assert parse_point("12, 34.5") == (12.0, 34.5)
    for text in ["12", "1,2,3", "x,1", "nan,2", "", "1,,2"]:
        with pytest.raises(InputError, match="--object-point .* e.g. --object-point"):
            parse_point(text)


# ----------------------------------------------------------------------------------------- box
def test_box_gives_the_visible_object(scene):
    rgb, visible, person = scene
    mask = mask_from_box(rgb, (135, 85, 215, 145), person)
    assert mask.dtype == bool and mask.shape == (H, W)
    assert iou(mask, visible) >= 0.9
    assert not (mask & person).any()


def test_box_partly_outside_is_clipped():
    obj, person = rectangle(250, 60, 320, 120), person_at(150, 100)  # the object at the right edge
    rgb = compose(background(2), obj, person, np.random.default_rng(3))
    mask = mask_from_box(rgb, (244, 54, 400, 126), person)
    assert iou(mask, obj) >= 0.9


@pytest.mark.parametrize("box, words", [
    ((400, 10, 500, 60), ["--object-box 400,10,500,60", "outside the 320x240 frame", "x0 < x1 <= 320"]),
    ((-50, -40, -1, -2), ["--object-box", "outside", "y0 < y1 <= 240"]),
    ((318, 10, 340, 60), ["--object-box", "under 4 px"]),
    ((10, 30, 30, 31.5), ["--object-box", "under 4 px"]),
    ((0, 200, 40, 238), ["--object-box", "covers only the person", "draw it around the object"]),
    ((50, 40, 20, 60), ["--object-box", "X1 <= X0"]),
])
def test_box_refusals_name_the_flag(scene, box, words):
    rgb, _, person = scene
    with pytest.raises(InputError) as err:
        mask_from_box(rgb, box, person)
    assert all(w in str(err.value) for w in words), str(err.value)
    assert str(err.value).replace("e.g. ", "").count(". ") == 0 and str(err.value).endswith(".")  # one sentence


def test_a_small_box_is_cut_with_at_least_crop_min_px_of_surroundings():
    """A 15 x 41 px bottle on synth-bench 02 grown by half its side left GrabCut 8 px of background
    on each side; it kept 8 of the bottle's 481 pixels (benchmarks/bench_object_from_video.py)."""
    from cari4d.object.prompt import _crop_of

    assert _crop_of((150, 100, 165, 141), 0.5, 320, 240, 24) == (126, 76, 189, 165)
    assert _crop_of((150, 100, 165, 141), 0.5, 320, 240) == (142, 80, 173, 161)  # half the side alone
    assert _crop_of((100, 50, 200, 150), 0.5, 320, 240, 24) == (50, 0, 250, 200)  # large: half the side


def test_grabcut_finding_nothing_says_so():
    flat = np.full((H // 2, W // 2, 3), 128, np.uint8)  # nothing to tell apart
    with pytest.raises(InputError, match="found no object inside --object-box .*--object-mask"):
        mask_from_box(flat, (50, 40, 90, 80))
    with pytest.raises(InputError, match="found no object around --object-point .*--object-box.*--object-mask"):
        mask_from_point(flat, (60, 60))


def test_no_opencv_error_escapes():
    tiny = np.random.default_rng(0).integers(0, 255, (6, 6, 3)).astype(np.uint8)
    for box in [(0, 0, 6, 6), (1, 1, 5, 5)]:
        try:
            mask_from_box(tiny, box, np.eye(6, dtype=bool))
        except InputError:
            pass


# --------------------------------------------------------------------------------------- point
@pytest.mark.parametrize("point", [(180, 115), (200, 100), (165, 132)])
def test_point_gives_the_visible_object(scene, point):
    rgb, visible, person = scene
    mask = mask_from_point(rgb, point, person)
    assert iou(mask, visible) >= 0.9
    assert not (mask & person).any()


@pytest.mark.parametrize("point, words", [
    ((320, 10), ["--object-point 320,10", "outside the 320x240 frame", "0 <= x < 320"]),
    ((10, -1), ["--object-point", "outside", "0 <= y < 240"]),
    ((145, 115), ["--object-point 145,115", "on the person"]),
])
def test_point_refusals_name_the_flag(scene, point, words):
    rgb, _, person = scene
    with pytest.raises(InputError) as err:
        mask_from_point(rgb, point, person)
    assert all(w in str(err.value) for w in words), str(err.value)


# ------------------------------------------------------------------------------------ proposal
def sequence(with_object=True, still=False, n=20, colour=BROWN):
    """n frames of a static background and a person holding (or not) an ellipse beside the hand."""
    rng, bg = np.random.default_rng(7), background(5)
    frames, objects, persons, hands = [], [], [], []
    for i in range(n):
        hx, hy = (150, 110) if still else (70 + 9 * i, 100 + 20 * np.sin(i / 3))
        obj = ellipse(hx + 25, hy - 5, 32, 24) if with_object else np.zeros((H, W), bool)
        person = person_at(hx, hy)
        frames.append(compose(bg, obj, person, rng, colour))
        objects.append(obj & ~person)
        persons.append(person)
        hands.append(np.array([[hx, hy]]) + rng.normal(0, 3, (1, 2)))  # a detector's jitter
    return frames, objects, persons, hands


@pytest.mark.parametrize("colour", [BROWN, BLUE])
def test_proposal_finds_the_moving_held_object(colour):
    frames, objects, persons, hands = sequence(colour=colour)
    for t in (3, 12):
        mask, info = propose_object_mask(frames, t, persons[t], hands[t])
        assert info["method"] == "moving" and info["chosen"] is not None
        assert iou(mask, objects[t]) >= 0.85
        assert not (mask & persons[t]).any()


def test_proposal_without_hands_takes_the_one_dominant_mover():
    frames, objects, persons, _ = sequence()
    mask, info = propose_object_mask(frames, 10, persons[10], np.zeros((0, 2)))
    assert iou(mask, objects[10]) >= 0.85
    assert "dominant" in info["why"]


def test_proposal_prefers_the_mover_near_the_hand():
    frames, objects, persons, hands = sequence()
    rng = np.random.default_rng(11)
    t, other = 10, ellipse(260, 200, 28, 22)  # a second, larger mover far from the hand
    for i in range(len(frames)):  # it moves too: in each frame somewhere else along the bottom
        o = ellipse(60 + 12 * i, 205, 28, 22) if i != t else other
        img = frames[i].astype(float)
        img[o & ~persons[i]] = np.array(BLUE) + rng.normal(0, 3, (np.count_nonzero(o & ~persons[i]), 3))
        frames[i] = np.clip(img, 0, 255).astype(np.uint8)
    mask, info = propose_object_mask(frames, t, persons[t], hands[t])
    assert len(info["candidates"]) >= 2
    assert iou(mask, objects[t]) >= 0.85
    mask, info = propose_object_mask(frames, t, persons[t], np.zeros((0, 2)))
    assert mask is None and "no single moving region dominates" in info["reason"]


def test_no_object_gives_none_with_a_reason():
    for still in (False, True):
        frames, _, persons, hands = sequence(with_object=False, still=still)
        for t, pts in ((3, hands[3]), (12, hands[12]), (12, np.zeros((0, 2)))):
            mask, info = propose_object_mask(frames, t, persons[t], pts)
            assert mask is None and info["method"] is None
            assert info["reason"]


def test_still_held_object_is_found_beside_the_hand():
    frames, objects, persons, hands = sequence(still=True)
    mask, info = propose_object_mask(frames, 5, persons[5], hands[5])
    assert info["candidates"] == []  # the object is part of the background model
    assert info["method"] == "static"
    assert iou(mask, objects[5]) >= 0.85
    mask, info = propose_object_mask(frames, 5, persons[5], np.zeros((0, 2)))
    assert mask is None  # without hands nothing says where to look


def test_proposal_at_a_reduced_working_size():
    frames, objects, persons, hands = sequence()
    mask, info = propose_object_mask(frames, 12, persons[12], hands[12], PromptConfig(work_max_side=200))
    assert mask.shape == (H, W) and iou(mask, objects[12]) >= 0.85


def test_no_proposal_message():
    msg = no_proposal_message("nothing but the person moves in the sampled frames.")
    assert "--object-box X0,Y0,X1,Y1" in msg and "--object-frame N" in msg
    assert "(nothing but the person moves in the sampled frames)" in msg
    assert msg.endswith(".") and msg.count(". ") == 0
