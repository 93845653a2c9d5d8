"""FoundationPose adapter against a stand-in module with the public estimater.py API."""

import sys
import types

import numpy as np
import pytest

from cari4d.core.errors import BackendUnavailable
from cari4d.perception.foundationpose import FoundationPoseConfig, FoundationPoseGenerator
from cari4d.perception.factory import make_pose_generator
from cari4d.perception.object_pose import PoseObservation
from cari4d.perception.object_mesh import ObjectMesh
from cari4d.core.types import Camera


def make_standin():
    """Module 'estimater' mimicking FoundationPose: poses are relative to the bbox-centred mesh."""
    mod = types.ModuleType("estimater")
    calls = {}

    class ScorePredictor:
        pass

    class PoseRefinePredictor:
        pass

    class FoundationPose:
        def __init__(self, model_pts, model_normals, symmetry_tfs=None, mesh=None, scorer=None, refiner=None,
                     glctx=None, debug=0, debug_dir="/tmp"):
            assert model_pts.shape == model_normals.shape and model_pts.shape[1] == 3
            assert isinstance(scorer, ScorePredictor) and isinstance(refiner, PoseRefinePredictor)
            self.center = (mesh.vertices.max(0) + mesh.vertices.min(0)) / 2
            self.pose_last = None
            calls["init"] = calls.get("init", 0) + 1

        def get_tf_to_centered_mesh(self):
            T = np.eye(4)
            T[:3, 3] = -self.center
            return T

        def register(self, K, rgb, depth, ob_mask, iteration=5):
            calls["register"] = dict(K=K, depth_max=float(depth.max()), mask_sum=int(ob_mask.sum()), iteration=iteration)
            poses = np.tile(np.eye(4), (3, 1, 1))
            poses[:, :3, 3] = [[0, 0, 1.0], [0, 0, 2.0], [0, 0, 3.0]]  # centred-mesh frame
            scores = np.array([0.2, 0.9, 0.5])
            order = np.argsort(-scores)
            self.poses, self.scores = poses[order], scores[order]
            self.pose_last = self.poses[0]
            return self.poses[0] @ self.get_tf_to_centered_mesh()

        def track_one(self, rgb, depth, K, iteration, extra={}):
            calls["track"] = dict(pose_last=np.asarray(self.pose_last), iteration=iteration)
            pose = np.asarray(self.pose_last).copy()
            pose[2, 3] += 0.1
            self.pose_last = pose
            return pose @ self.get_tf_to_centered_mesh()

    mod.FoundationPose, mod.ScorePredictor, mod.PoseRefinePredictor = FoundationPose, ScorePredictor, PoseRefinePredictor
    return mod, calls


@pytest.fixture
def standin(monkeypatch):
    mod, calls = make_standin()
    monkeypatch.setitem(sys.modules, "estimater", mod)
    return calls


def mesh_and_obs():
    import trimesh

    box = trimesh.creation.box((0.2, 0.2, 0.2))
    mesh = ObjectMesh(np.asarray(box.vertices) + [0.1, 0, 0], np.asarray(box.faces))  # bbox centre at x = 0.1
    cam = Camera.from_fov(32, 24)
    mask = np.zeros((24, 32), bool)
    mask[8:16, 10:20] = True
    obs = PoseObservation(cam, np.zeros((24, 32, 3), np.uint8), mask, np.full((24, 32), 1.5, np.float32))
    return mesh, obs


def test_register_returns_ranked_poses_in_the_original_mesh_frame(standin):
    mesh, obs = mesh_and_obs()
    gen = make_pose_generator("foundationpose")
    h = gen.register(obs, mesh)
    assert h.scores.tolist() == [0.9, 0.5, 0.2]
    # Centred pose at z=2 maps the original mesh's bbox centre (0.1, 0, 0) to (0, 0, 2).
    centre = np.array([0.1, 0, 0, 1.0])
    assert np.allclose(h.poses[0] @ centre, [0, 0, 2.0, 1])
    assert np.allclose(standin["register"]["K"], obs.camera.K) and standin["register"]["mask_sum"] == 80
    # RGB-only mode feeds a zero depth image.
    gen.register(obs.rgb_only(), mesh)
    assert standin["register"]["depth_max"] == 0.0
    assert standin["init"] == 1  # one estimator per mesh


def test_track_starts_from_the_previous_pose(standin):
    mesh, obs = mesh_and_obs()
    gen = FoundationPoseGenerator(FoundationPoseConfig(track_iterations=3))
    prev = np.eye(4)
    prev[:3, 3] = [0.0, 0.0, 1.0]
    h = gen.track(obs, mesh, prev)
    assert standin["track"]["iteration"] == 3
    # pose_last is given in the centred frame: prev @ inv(tf_to_centered) shifts by +centre.
    assert np.allclose(np.asarray(standin["track"]["pose_last"])[:3, 3], [0.1, 0, 1.0])
    assert np.allclose(h.poses[0][:3, 3], [0, 0, 1.1])


def test_missing_foundationpose_is_one_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "estimater", None)  # import raises ImportError
    with pytest.raises(BackendUnavailable, match="FoundationPose"):
        FoundationPoseGenerator()
