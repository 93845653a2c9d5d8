"""Mask propagation on synthetic videos: a textured object that moves and turns over a textured
background, a skin-coloured "hand" (the person mask) covering part or all of it."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from cari4d.core.errors import InputError
from cari4d.object.mask_track import MaskTrack, MaskTrackConfig, propagate_masks

H, W = 240, 320
OBJ_W, OBJ_H = 50, 30
SKIN = np.array([205.0, 150.0, 125.0])


@dataclass
class Video:
    frames: list  # (H, W, 3) uint8
    person: list  # (H, W) bool
    visible: np.ndarray  # (T, H, W) bool: the object minus the hand, the truth

    def frame_at(self, t):
        return self.frames[t]

    def person_at(self, t):
        return self.person[t]


def _background(rng) -> np.ndarray:
    """Smooth greens and greys with a fine grey texture (corners everywhere, none of the object's colours)."""
    low = cv2.resize(rng.uniform(0, 1, (6, 8, 3)), (W, H), interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.normal(0, 30, (H, W)), (0, 0), 1.0)[..., None]
    return np.array([60.0, 110.0, 90.0]) + low * np.array([40.0, 50.0, 80.0]) + fine


def _object_texture(rng) -> np.ndarray:
    """Red and yellow 6-px checks with dark dots and noise."""
    yy, xx = np.mgrid[:OBJ_H, :OBJ_W]
    checks = ((yy // 6 + xx // 6) % 2).astype(bool)
    tex = np.where(checks[..., None], [230.0, 200.0, 40.0], [200.0, 40.0, 30.0])
    for _ in range(12):
        cv2.circle(tex, (int(rng.integers(3, OBJ_W - 3)), int(rng.integers(3, OBJ_H - 3))), 2, (40, 20, 20), -1)
    return tex + rng.normal(0, 8, tex.shape)


def _place_object(tex, cx, cy, angle):
    """(image, alpha) of the texture turned by ``angle`` deg about its centre, centred at (cx, cy)."""
    M = cv2.getRotationMatrix2D((OBJ_W / 2, OBJ_H / 2), angle, 1.0)
    M[:, 2] += (cx - OBJ_W / 2, cy - OBJ_H / 2)
    image = cv2.warpAffine(tex.astype(np.float32), M, (W, H), flags=cv2.INTER_LINEAR)
    alpha = cv2.warpAffine(np.ones((OBJ_H, OBJ_W), np.float32), M, (W, H), flags=cv2.INTER_LINEAR)
    return image, alpha


def make_video(obj_path, hand_path, hand_axes, seed=0) -> Video:
    """``obj_path``: (T, 3) centre x, y and angle; ``hand_path``: (T, 2) hand centres."""
    rng = np.random.default_rng(seed)
    bg, tex = _background(rng), _object_texture(rng)
    hand_tex = SKIN + cv2.GaussianBlur(rng.normal(0, 12, (H, W)), (0, 0), 2.0)[..., None]
    frames, person, visible = [], [], []
    for (cx, cy, angle), (hx, hy) in zip(obj_path, hand_path):
        image, alpha = _place_object(tex, cx, cy, angle)
        hand = np.zeros((H, W), np.uint8)
        cv2.ellipse(hand, (int(round(hx)), int(round(hy))), hand_axes, 0, 0, 360, 1, -1)
        hand = hand.astype(bool)
        img = bg * (1 - alpha[..., None]) + image * alpha[..., None]
        img[hand] = hand_tex[hand]
        img += rng.normal(0, 3, img.shape)  # sensor noise, new every frame
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
        person.append(hand)
        visible.append((alpha > 0.5) & ~hand)
    return Video(frames, person, np.array(visible))


def partial_occlusion(T=36) -> Video:
    """4 px + 1 px and 3 deg a frame; in frames 12-27 the hand covers up to 45 % of the object."""
    t = np.arange(T, dtype=float)
    obj = np.stack([70 + 4 * t, 100 + 1 * t, 3 * t], 1)
    reach = np.interp(t, [0, 10, 16, 22, 30, T], [75, 45, 18, 18, 60, 75])  # hand below the object
    hand = np.stack([obj[:, 0] + 8, obj[:, 1] + reach], 1)
    return make_video(obj, hand, (26, 20))


def full_occlusion(T=34) -> Video:
    """A big hand closes over the object (frames 13-19 fully hidden), carries it, and leaves upwards."""
    t = np.arange(T, dtype=float)
    obj = np.stack([80 + 3 * t, 120 + 0.5 * t, 3 * t], 1)
    dy = np.interp(t, [0, 6, 13, 19, 27, T], [95, 95, 0, 0, -100, -100])
    hand = np.stack([obj[:, 0], obj[:, 1] + dy], 1)
    return make_video(obj, hand, (44, 38), seed=1)


def out_of_view(T=32) -> Video:
    """The object runs off the right edge (frames 13-17 out of view) and comes back."""
    t = np.arange(T, dtype=float)
    obj = np.stack([250 + 8 * np.minimum(t, 30 - t).clip(0), 130 - 0.5 * t, 2 * t], 1)
    hand = np.stack([np.full(T, 60.0), np.full(T, 60.0)], 1)  # far away: no occlusion
    return make_video(obj, hand, (20, 16), seed=2)


def iou(a, b):
    union = np.count_nonzero(a | b)
    return np.count_nonzero(a & b) / union if union else 1.0


def ious(track: MaskTrack, video: Video) -> np.ndarray:
    return np.array([iou(track.mask(t), video.visible[t]) for t in range(len(track.masks))])


def run(video: Video, start: int) -> MaskTrack:
    return propagate_masks(video.frame_at, len(video.frames), start, video.visible[start], video.person_at,
                           MaskTrackConfig())


@pytest.fixture(scope="module")
def partial():
    video = partial_occlusion()
    assert 0.3 < min(v.sum() for v in video.visible) / video.visible[0].sum() < 0.7  # the hand covers a lot
    return video


@pytest.mark.parametrize("start", [0, 18])
def test_follows_a_moving_turning_object_under_a_hand(partial, start):
    track = run(partial, start)
    q = ious(track, partial)
    assert q.min() >= 0.85, np.round(q, 2)  # measured: min 0.975, mean 0.98
    assert not track.lost.any()
    assert track.confidence[start] == 1.0 and (track.confidence > 0).all() and (track.confidence <= 1).all()
    for t in range(len(track.masks)):
        assert not (track.mask(t) & partial.person[t]).any()  # a hand over the object is not object


def _check_recovery(track, video, hidden, recover_within=3):
    """Lost exactly while hidden (and maybe while a sliver shows), IoU >= 0.8 a few frames after."""
    q = ious(track, video)
    truth_area = video.visible.reshape(len(q), -1).sum(1)
    assert (truth_area[hidden] == 0).all()  # the scene hides it there
    assert track.lost[hidden].all() and (track.area[hidden] == 0).all() and (track.confidence[hidden] == 0).all()
    back = hidden[-1] + 1 + recover_within
    assert q[back:].min() >= 0.8, np.round(q, 2)  # measured: >= 0.975 (from frame 22 / 21 on)
    assert q[: hidden[0] - 3].min() >= 0.85, np.round(q, 2)  # before it starts to disappear
    assert not track.lost[back:].any() and not track.lost[: hidden[0] - 3].any()


def test_a_fully_hidden_object_is_lost_then_found_again():
    video = full_occlusion()
    hidden = np.arange(13, 20)
    track = run(video, 0)
    _check_recovery(track, video, hidden)
    for t in range(len(track.masks)):
        assert not (track.mask(t) & video.person[t]).any()


def test_an_object_that_leaves_the_image_is_lost_then_found_again():
    video = out_of_view()
    truth_area = video.visible.reshape(len(video.frames), -1).sum(1)
    hidden = np.flatnonzero(truth_area == 0)
    assert len(hidden) >= 3 and np.all(np.diff(hidden) == 1)
    track = run(video, 0)
    _check_recovery(track, video, hidden)


def test_frames_without_a_person_mask_are_followed_too(partial):
    track = propagate_masks(partial.frame_at, len(partial.frames), 0, partial.visible[0],
                            lambda t: None if t % 3 == 0 else partial.person[t])
    q = ious(track, partial)
    # the hand is told apart by its colour (measured: min 0.95, mean 0.98)
    assert q.min() >= 0.8 and q.mean() >= 0.95, np.round(q, 2)


def test_packed_masks_round_trip_and_areas_count_their_pixels(partial):
    track = run(partial, 0)
    T = len(partial.frames)
    assert track.masks.shape == (T, H, (W + 7) // 8) and track.masks.dtype == np.uint8
    assert track.shape == (H, W)
    for t in range(T):
        m = track.mask(t)
        assert m.dtype == bool and m.shape == (H, W)
        assert np.array_equal(np.packbits(m, axis=-1), track.masks[t])
        assert track.area[t] == np.count_nonzero(m)
    odd = np.random.default_rng(3).uniform(size=(5, 13)) > 0.5  # a width that is no multiple of 8
    assert np.array_equal(MaskTrack(np.packbits(odd, axis=-1)[None], odd.shape, np.zeros(1), np.zeros(1),
                                    np.zeros(1, bool)).mask(0), odd)


def test_frames_are_read_in_order_forward_then_backward(partial):
    read, done = [], []

    def frame_at(t):
        read.append(t)
        return partial.frames[t]

    propagate_masks(frame_at, 12, 5, partial.visible[5], partial.person_at, progress=lambda d, n: done.append((d, n)))
    assert read == [5, 6, 7, 8, 9, 10, 11, 4, 3, 2, 1, 0]
    assert done == [(i, 12) for i in range(1, 13)]


def test_user_errors_are_one_sentence(partial):
    with pytest.raises(InputError, match="empty"):
        propagate_masks(partial.frame_at, 5, 0, np.zeros((H, W), bool))
    with pytest.raises(InputError, match="size"):
        propagate_masks(partial.frame_at, 5, 0, np.ones((10, 10), bool))
    with pytest.raises(InputError, match="outside"):
        propagate_masks(partial.frame_at, 5, 7, partial.visible[0])
