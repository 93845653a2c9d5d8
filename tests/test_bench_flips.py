"""benchmarks/bench_object_rotation.py's flip measure on hand-made turns of a box."""

import numpy as np

from benchmark_module import load_benchmark

bench = load_benchmark("bench_object_rotation")


def _about_x(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _box():
    """Corners of a 0.4 x 0.2 x 0.1 box: principal axes x, y, z."""
    return np.array([[x, y, z] for x in (-0.2, 0.2) for y in (-0.1, 0.1) for z in (-0.05, 0.05)])


def test_following_the_half_turn_resolves_it_and_standing_still_does_not():
    angles = np.linspace(0.0, 180.0, 19)  # 10 degrees a frame: past 90 from the tenth frame on
    R_gt = np.stack([_about_x(a) for a in angles])
    none = np.zeros(len(angles), bool)
    followed = bench.flip_shares(R_gt, R_gt, _box(), "none", none)
    assert followed["turned_frames"] == 9 and followed["resolved"] == 1.0 and followed["rot_rel_mean_deg_turned"] < 1e-6
    still = bench.flip_shares(np.repeat(R_gt[:1], len(R_gt), 0), R_gt, _box(), "none", none)
    assert still["resolved"] == 0.0  # nearer the twin turned back about x on every turned frame
    # flipped from frame 14 on (the truth half turned back about x): 4 of the 9 turned frames right
    flipped = R_gt.copy()
    flipped[14:] = R_gt[14:] @ np.diag([1.0, -1.0, -1.0])
    flagged = none.copy()
    flagged[16:] = True
    half = bench.flip_shares(flipped, R_gt, _box(), "none", flagged)
    assert abs(half["resolved"] - 4 / 9) < 1e-12 and abs(half["ambiguous"] - 3 / 9) < 1e-12


def test_a_twin_the_symmetry_declares_equal_is_not_a_flip():
    R_gt = np.stack([_about_x(a) for a in np.linspace(0.0, 180.0, 19)])
    # declared symmetric by half turns about x: the truth's turn is no turn, nothing to resolve
    still = bench.flip_shares(np.repeat(R_gt[:1], len(R_gt), 0), R_gt, _box(), "discrete:2:x", np.zeros(19, bool))
    assert still["turned_frames"] == 0
