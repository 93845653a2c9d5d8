"""benchmarks/bench_object_rest.py's rest measure: in the world frame under a moving camera."""

import numpy as np

from benchmark_module import load_benchmark

bench = load_benchmark("bench_object_rest")


def _about_z(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_rest_is_measured_in_the_world_under_a_moving_camera(tmp_path):
    """The object rests for 10 frames while the camera dollies 1 cm and pans 0.5 deg a frame, then
    moves; the estimate follows the truth in the camera frame except a 2 deg, 3 mm wobble at frame
    4: the measure sees 10 rest frames and exactly the wobble."""
    T = 14
    world = np.tile(np.eye(4), (T, 1, 1))
    world[:, :3, 3] = [0.2, 0.1, 0.4]
    world[10:, :3, 3] += np.arange(1, T - 9)[:, None] * [0.01, 0.0, 0.0]  # moves from frame 10
    ext = np.tile(np.eye(4), (T, 1, 1))  # world -> camera
    for t in range(T):
        ext[t, :3, :3] = _about_z(0.5 * t)
        ext[t, :3, 3] = [0.01 * t, 0.0, 3.0]
    truth = ext @ world
    est = truth.copy()
    wobble = np.eye(4)
    wobble[:3, :3] = _about_z(2.0)
    wobble[:3, 3] = [0.003, 0.0, 0.0]
    est[4] = ext[4] @ wobble @ world[4]
    np.savez(tmp_path / "gt.npz", object_pose=truth, camera_extrinsics_world=ext, object_symmetry="none")
    np.savez(tmp_path / "result.npz", object_pose=est)
    got = bench.rest_drift(tmp_path / "result.npz", tmp_path / "gt.npz")
    assert got["frame"] == "world" and got["rest_frames"] == 10
    assert abs(got["rotation_change_max_deg"] - 2.0) < 1e-6
    # the wobble turns the object's position about the world origin too: |R p + d - p|
    p = world[4, :3, 3]
    assert abs(got["translation_change_max_mm"] - 1000 * np.linalg.norm(_about_z(2.0) @ p + [0.003, 0, 0] - p)) < 1e-6
    # a result 1.1x too large, still in its own world: still at its own scale, not at the truth's
    big = truth.copy()
    big[:, :3, 3] *= 1.1
    np.savez(tmp_path / "big.npz", object_pose=big)
    got = bench.rest_drift(tmp_path / "big.npz", tmp_path / "gt.npz", scale=1.1)
    assert got["rotation_change_max_deg"] < 1e-6 and got["translation_change_max_mm"] < 1e-6
    centre = np.linalg.inv(ext)[:10, :3, 3]  # the camera's centre in the world, frames 0-9
    travel = np.linalg.norm(centre - centre[0], axis=1).max()
    assert abs(got["translation_change_max_mm_unscaled"] - 100 * travel) < 1e-6  # 0.1 x the travel, in mm
    # a hand touching it from frame 8 on ends the untouched rest there
    contacts = np.zeros((T, 2), bool)
    contacts[8:, 1] = True
    np.savez(tmp_path / "gt_touched.npz", object_pose=truth, camera_extrinsics_world=ext, object_symmetry="none",
             contacts=contacts)
    assert bench.rest_drift(tmp_path / "result.npz", tmp_path / "gt_touched.npz")["rest_frames"] == 8
    # without the camera's motion the same poses would count as moving from frame 1
    np.savez(tmp_path / "gt_camera.npz", object_pose=truth, object_symmetry="none")
    assert bench.rest_drift(tmp_path / "result.npz", tmp_path / "gt_camera.npz")["rest_frames"] == 1
