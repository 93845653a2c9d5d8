"""Adapter to NVlabs FoundationPose behind the :class:`PoseHypothesisGenerator` protocol.

Not run for real in this project (it needs CUDA, nvdiffrast and the refiner / scorer weights);
it is tested against a stand-in module with the public API of FoundationPose's ``estimater.py``:

- ``FoundationPose(model_pts, model_normals, mesh=trimesh, scorer=ScorePredictor(),
  refiner=PoseRefinePredictor(), debug=0, ...)``;
- ``register(K, rgb, depth, ob_mask, iteration=5) -> (4, 4)`` best pose; afterwards ``est.poses``
  (N, 4, 4) and ``est.scores`` (N,) hold all refined hypotheses sorted best first, relative to the
  mesh centred at its bounding-box centre (``est.get_tf_to_centered_mesh()`` maps back);
- ``track_one(rgb, depth, K, iteration) -> (4, 4)`` from ``est.pose_last`` (centred-mesh frame).

Run FoundationPose's own repository on ``PYTHONPATH`` (``estimater`` must import). RGB-only mode
passes a zero depth image, as the CARI4D reference does.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

import numpy as np

from cari4d.core.errors import BackendUnavailable
from cari4d.perception.object_pose import PoseHypotheses, PoseObservation


@dataclass
class FoundationPoseConfig:
    module: str = "estimater"  # FoundationPose's module holding FoundationPose / ScorePredictor / PoseRefinePredictor
    register_iterations: int = 5
    track_iterations: int = 2
    num_output: int = 16  # K hypotheses kept from est.poses
    model_points: int = 5000
    debug: int = 0
    debug_dir: str | None = None


def _np(x) -> np.ndarray:
    """torch (cuda) tensor or array -> numpy float64."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, np.float64)


class FoundationPoseGenerator:
    """One FoundationPose estimator per mesh, created lazily on first use."""

    name = "foundationpose"

    def __init__(self, cfg: FoundationPoseConfig | None = None):
        self.cfg = cfg or FoundationPoseConfig()
        self._mod = self._import()
        self._scorer = self._refiner = None
        self._est = None
        self._mesh_key = None

    def _import(self):
        try:
            return importlib.import_module(self.cfg.module)
        except ImportError as err:
            raise BackendUnavailable(
                f"The foundationpose backend needs NVlabs FoundationPose (module '{self.cfg.module}') on the "
                "Python path with its weights; install it from github.com/NVlabs/FoundationPose or use "
                "object_pose='builtin'.") from err

    def _estimator(self, mesh):
        key = id(mesh.vertices)
        if self._est is not None and self._mesh_key == key:
            return self._est
        import trimesh

        from cari4d.geometry.sampling import sample_surface

        V, F = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
        tm = trimesh.Trimesh(V, F, vertex_colors=getattr(mesh, "vertex_colors", None), process=False)
        pts, fidx, _ = sample_surface(V, F, self.cfg.model_points, seed=0)
        normals = np.asarray(tm.face_normals)[fidx]
        if self._scorer is None:
            self._scorer = self._mod.ScorePredictor()
            self._refiner = self._mod.PoseRefinePredictor()
        kw = dict(model_pts=pts.astype(np.float32), model_normals=normals.astype(np.float32), mesh=tm,
                  scorer=self._scorer, refiner=self._refiner, debug=self.cfg.debug)
        if self.cfg.debug_dir is not None:
            kw["debug_dir"] = self.cfg.debug_dir
        self._est = self._mod.FoundationPose(**kw)
        self._mesh_key = key
        return self._est

    @staticmethod
    def _inputs(obs: PoseObservation):
        depth = np.zeros(obs.mask.shape, np.float32) if obs.depth is None else np.asarray(obs.depth, np.float32)
        return obs.camera.K.astype(np.float64), np.asarray(obs.rgb)[..., :3], depth

    def register(self, obs: PoseObservation, mesh, seed: int = 0) -> PoseHypotheses:
        if not obs.mask.any():
            return PoseHypotheses.empty()
        est = self._estimator(mesh)
        K, rgb, depth = self._inputs(obs)
        best = _np(est.register(K=K, rgb=rgb, depth=depth, ob_mask=obs.mask.astype(bool),
                                iteration=self.cfg.register_iterations))
        poses = getattr(est, "poses", None)
        scores = getattr(est, "scores", None)
        if poses is None or scores is None:  # older versions keep only the best pose
            return PoseHypotheses(best[None], np.ones(1), np.array([obs.mode], dtype=object))
        to_orig = _np(est.get_tf_to_centered_mesh())
        P = _np(poses).reshape(-1, 4, 4) @ to_orig
        S = _np(scores).reshape(-1)
        order = np.argsort(-S, kind="stable")[: self.cfg.num_output]
        return PoseHypotheses(P[order], S[order], np.array([obs.mode] * len(order), dtype=object))

    def track(self, obs: PoseObservation, mesh, previous: np.ndarray) -> PoseHypotheses:
        est = self._estimator(mesh)
        K, rgb, depth = self._inputs(obs)
        to_orig = _np(est.get_tf_to_centered_mesh())
        pose_last = np.asarray(previous, np.float64) @ np.linalg.inv(to_orig)
        try:
            import torch

            est.pose_last = torch.as_tensor(pose_last, dtype=torch.float32,
                                            device="cuda" if torch.cuda.is_available() else "cpu")
        except ImportError:
            est.pose_last = pose_last
        pose = _np(est.track_one(rgb=rgb, depth=depth, K=K, iteration=self.cfg.track_iterations)).reshape(4, 4)
        return PoseHypotheses(pose[None], np.ones(1), np.array(["track"], dtype=object))
