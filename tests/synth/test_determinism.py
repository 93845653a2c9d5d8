"""Generation is deterministic per seed (same bytes), and seeds differ."""

import numpy as np

from cari4d.synth import generate_sequence
from cari4d.synth.generate import SynthConfig
from cari4d.synth.motion import MotionConfig


def test_deterministic_per_seed(tmp_path):
    from cari4d.io.results import load_arrays

    # Few IK iterations: determinism does not depend on the solution quality.
    cfg = SynthConfig(motion=MotionConfig(ik_iters=2))
    kw = dict(frames=6, family="ball", interaction="one_hand", width=64, height=48, cfg=cfg)
    a = generate_sequence(tmp_path / "a", seed=5, **kw)
    b = generate_sequence(tmp_path / "b", seed=5, **kw)
    for rel in ("rgb/000003.png", "depth/000003.png", "masks/object/000003.png"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    ga, gb = load_arrays(a / "gt" / "gt.npz"), load_arrays(b / "gt" / "gt.npz")
    for k in ("object_pose", "human_joints", "contacts", "object_vertices"):
        np.testing.assert_array_equal(ga[k], gb[k])
    c = generate_sequence(tmp_path / "c", seed=6, **kw)
    assert (a / "rgb/000003.png").read_bytes() != (c / "rgb/000003.png").read_bytes()
