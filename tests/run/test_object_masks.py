"""The object_masks stage: where the masks start (the sequence's, one mask, a box, a point, a
proposal), propagation to every frame, and the prompt's one-sentence errors."""

import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from cari4d.core.errors import InputError
from cari4d.io.images import read_mask, write_mask
from cari4d.io.input_options import InputOptions
from cari4d.io.sequence import open_sequence
from cari4d.run.config import RunConfig
from cari4d.run.object_masks import check_prompt, object_masks


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    from cari4d.synth import generate_sequence
    from cari4d.synth.appearance import SensorConfig
    from cari4d.synth.generate import SynthConfig

    # 12 frames play a whole interaction, ten times faster per frame than a real video: the
    # sensor's motion blur (a blend with the previous frame) would leave ghosts, not smears.
    cfg = SynthConfig(sensor=SensorConfig(blur=(0.0, 0.0)))
    return generate_sequence(tmp_path_factory.mktemp("seq") / "s", frames=12, seed=4, width=320, height=240,
                             template="metric", family="box", interaction="lift_carry", cfg=cfg)


def _view(seq, dst, object_masks=()):
    """``seq`` with rgb, camera.json, masks/human and only the object masks of ``object_masks``."""
    dst.mkdir()
    for name in ("rgb", "camera.json"):
        (dst / name).symlink_to(seq / name)
    (dst / "masks").mkdir()
    (dst / "masks" / "human").symlink_to(seq / "masks" / "human")
    (dst / "masks" / "object").mkdir()
    for t in object_masks:
        write_mask(dst / "masks" / "object" / f"{t:06d}.png", read_mask(seq / "masks" / "object" / f"{t:06d}.png"))
    return dst


def _ctx(path, **input_options):
    opts = InputOptions(**input_options)
    return SimpleNamespace(reader=open_sequence(path, opts), cfg=replace(RunConfig(), input=opts), outputs={},
                           progress=lambda done, total: None)


def _ious(seq, masks):
    out = []
    for t in range(len(masks.packed)):
        gt = read_mask(seq / "masks" / "object" / f"{t:06d}.png")
        m = masks.mask(t)
        out.append(np.count_nonzero(gt & m) / max(np.count_nonzero(gt | m), 1))
    return np.asarray(out)


def _box(seq, t=0):
    ys, xs = np.nonzero(read_mask(seq / "masks" / "object" / f"{t:06d}.png"))
    return (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))


def test_a_fully_masked_sequence_keeps_its_masks(seq):
    masks = object_masks(_ctx(seq))
    assert masks.source == "sequence" and masks.packed is None and masks.mask(3) is None


def test_one_frames_mask_is_propagated_and_kept(seq, tmp_path):
    masks = object_masks(_ctx(_view(seq, tmp_path / "v", object_masks=(0,))))
    assert masks.source == "mask" and masks.frame == 0 and masks.packed.shape == (12, 240, 40)
    ious = _ious(seq, masks)
    assert ious[0] == 1.0  # the user's own mask, as given
    assert np.median(ious) >= 0.7  # propagated to the other frames


def test_a_box_prompt_on_a_later_frame(seq, tmp_path):
    """The box of a later frame's true mask gives that frame's mask (IoU >= 0.85), propagated both ways."""
    view = _view(seq, tmp_path / "v")
    areas = [np.count_nonzero(read_mask(seq / "masks" / "object" / f"{t:06d}.png")) for t in range(12)]
    t = 4 + int(np.argmax(areas[4:]))  # the frame where the object shows most, past the start
    masks = object_masks(_ctx(view, object_box=_box(seq, t), object_frame=t))
    ious = _ious(seq, masks)
    assert masks.source == "box" and masks.frame == t and ious[t] >= 0.85
    assert np.median(ious) >= 0.7


def test_a_box_at_the_working_size_is_scaled_from_the_video_size(seq, tmp_path):
    """--max-size 160 halves the frames; the box stays in pixels of the video as it plays."""
    view = _view(seq, tmp_path / "v")
    masks = object_masks(_ctx(view, max_size=160, object_box=_box(seq, 0)))
    gt = read_mask(seq / "masks" / "object" / "000000.png")[::2, ::2]
    m = masks.mask(0)
    assert m.shape == (120, 160) and np.count_nonzero(gt & m) / np.count_nonzero(gt | m) >= 0.8


@pytest.mark.parametrize("options, message", [
    ({"object_box": (400.0, 10.0, 500.0, 50.0)}, "--object-box 400,10,500,50 lies outside the video's 320x240"),
    ({"object_point": (-5.0, 300.0)}, "--object-point -5,300 lies outside the video's 320x240"),
    ({"object_box": (0.0, 0.0, 10.0, 10.0), "object_frame": 12}, "--object-frame 12 is beyond the video's 12"),
])
def test_a_prompt_outside_the_video_is_one_sentence_at_start_up(seq, tmp_path, options, message):
    reader = open_sequence(_view(seq, tmp_path / "v"), InputOptions(**options))
    with pytest.raises(InputError, match=message) as err:
        check_prompt(reader, reader.options)
    assert "\n" not in str(err.value)


def test_a_box_on_the_person_alone_is_one_sentence(seq, tmp_path):
    view = _view(seq, tmp_path / "v")
    person = read_mask(seq / "masks" / "human" / "000000.png")
    ys, xs = np.nonzero(person)
    cy, cx = int(np.median(ys)), int(np.median(xs))
    with pytest.raises(InputError, match="--object-box"):
        object_masks(_ctx(view, object_box=(cx - 4.0, cy - 4.0, cx + 4.0, cy + 4.0)))


def test_the_cli_refuses_a_bad_box_before_any_stage(seq, tmp_path):
    from typer.testing import CliRunner

    from cari4d.cli import app

    view = _view(seq, tmp_path / "v")
    for flags, message in ((["--object-box", "10,20,5"], "--object-box"),
                           (["--object-box", "400,10,500,50"], "lies outside"),
                           (["--object-box", "1,2,30,40", "--object-point", "5,5"], "give one of them")):
        res = CliRunner().invoke(app, ["run", str(view), "--out", str(tmp_path / "out"), *flags])
        assert res.exit_code != 0 and message in res.output, res.output
        assert "Traceback" not in res.output and not (tmp_path / "out" / "cache").exists()
