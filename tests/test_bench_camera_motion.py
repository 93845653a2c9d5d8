"""benchmarks/bench_camera_motion.py's error measure, against hand-computed values."""

import numpy as np

from benchmark_module import load_benchmark

bench = load_benchmark("bench_camera_motion")


def test_errors_are_relative_to_frame_0_with_the_truth_scaled_by_the_depth_scale():
    """A camera 2 m from the world origin moves 10 cm along x; the estimate, in a depth 1.1x too
    large, says 11 cm and a 1 deg turn about y at frame 1: errors 0 / 0 mm at frame 0, 1 deg and
    0 mm at frame 1 (the 11 cm are the truth's 10 at the depth's scale)."""
    ext = np.tile(np.eye(4), (2, 1, 1))  # world -> camera
    ext[:, :3, 3] = [0.0, 0.0, 2.0]
    ext[1, 0, 3] = -0.10
    est = np.tile(np.eye(4), (2, 1, 1))  # frame 0 -> frame t
    c, s = np.cos(np.radians(1.0)), np.sin(np.radians(1.0))
    est[1, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    est[1, 0, 3] = -0.11
    rot, tr = bench.errors(est, {"camera_extrinsics_world": ext}, 1.1)
    assert np.allclose(rot, [0.0, 1.0], atol=1e-6)
    assert np.allclose(tr, [0.0, 0.0], atol=1e-9)
    rot, tr = bench.errors(est, {"camera_extrinsics_world": ext}, 1.0)
    assert np.allclose(tr, [0.0, 10.0])  # mm: the depth's scale not taken out
