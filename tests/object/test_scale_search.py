"""Coarse-to-fine metric scale search on a rendered, noisy, textured box."""

import numpy as np
import pytest

from cari4d.geometry.render import render_object_poses
from cari4d.geometry.rotations import random_rotation
from cari4d.perception.builtin_pose import BuiltinPoseConfig, BuiltinPoseGenerator
from cari4d.perception.object_pose import PoseHypotheses
from cari4d.perception.object_mesh import ObjectMesh
from cari4d.object.scale_search import ScaleSearchConfig, search_scale
from cari4d.core.types import Camera, Frame


def unit_box() -> ObjectMesh:
    """Normalised textured box: longest half-extent 1, one colour per side."""
    import trimesh

    m = trimesh.creation.box((2.0, 1.4, 0.9))
    m.unmerge_vertices()
    vc = np.zeros((len(m.vertices), 3), np.uint8)
    palette = np.array([[220, 40, 40], [40, 220, 40], [40, 40, 220], [220, 220, 40], [220, 40, 220], [40, 220, 220]])
    for fi, n in enumerate(m.face_normals):
        a = int(np.argmax(np.abs(n)))
        vc[m.faces[fi]] = palette[2 * a + int(n[a] < 0)]
    return ObjectMesh(np.asarray(m.vertices), np.asarray(m.faces), vc, normalized=True)


def frame_of(mesh, scale, pose, cam, noise=0.003):
    metric = mesh.scaled(scale)
    out = render_object_poses(cam, metric.vertices, metric.faces, pose[None], vertex_colors=metric.vertex_colors)
    m = out.instance[0] >= 0
    d = np.where(m, out.depth[0] + np.random.default_rng(0).normal(0, noise, m.shape), 0).astype(np.float32)
    return Frame(0, out.rgb[0], d, m, None)


@pytest.fixture(scope="module")
def scene():
    cam = Camera.from_fov(96, 72, 60)
    pose = np.eye(4)
    pose[:3, :3] = random_rotation(1, 1)[0]
    pose[:3, 3] = [0.02, 0.01, 0.95]
    return cam, unit_box(), pose


def test_recovers_known_scale_within_5_percent(scene):
    cam, mesh, pose = scene
    true_scale = 0.15  # a 0.30 x 0.21 x 0.135 m box
    f0 = frame_of(mesh, true_scale, pose, cam)
    # A lighter rotation grid than the default keeps the test fast (the default is 40 x 6).
    gen = BuiltinPoseGenerator(BuiltinPoseConfig(n_views=12, n_inplane=4, roi_size=48, icp_refine_top=6,
                                                 num_output=4, rgb_refine_top=2))
    calls = {"register": 0, "track": 0}

    class Counting:
        name = "counting"

        def register(self, obs, m, seed=0):
            calls["register"] += 1
            return gen.register(obs, m, seed)

        def track(self, obs, m, previous):
            calls["track"] += 1
            return gen.track(obs, m, previous)

    res = search_scale(f0, cam, mesh, Counting())
    assert abs(res.scale - true_scale) / true_scale < 0.05
    # Registration on the coarse grid (inside the size gate) and the 8 fine scales; the extra pass's
    # new scales (at most 6) track.
    n_coarse = sum(s <= 0.15 * 3 * 1.2 for s in np.linspace(0.03, 3.0, 30))  # generous bound of the gate
    assert 0 < calls["register"] <= n_coarse + 8 and 1 <= calls["track"] <= 6
    assert np.linalg.norm(res.pose[:3, 3] - pose[:3, 3]) < 0.02
    scores = dict(res.curve)
    assert min(scores, key=scores.get) == res.scale
    assert all(np.isfinite(v) for v in scores.values())


def test_grid_follows_method(scene):
    """With an oracle pose and no size gate: 30 coarse scales, then 8 fine ones around the top 3."""
    cam, mesh, pose = scene
    far = pose.copy()
    far[2, 3] += 4.0  # a big object (1.1 x the unit box) further away
    f0 = frame_of(mesh, 1.1, far, cam)

    class Oracle:
        name = "oracle"

        def register(self, obs, m, seed=0):
            return PoseHypotheses(far[None], np.ones(1))

        def track(self, obs, m, previous):
            return PoseHypotheses(far[None], np.ones(1))

    cfg = ScaleSearchConfig(size_gate=0.0, extra_passes=0)
    res = search_scale(f0, cam, mesh, Oracle(), cfg)
    evaluated = np.array([s for s, _ in res.curve])
    coarse = np.round(np.linspace(0.03, 3.0, 30), 6)
    assert np.isin(coarse, evaluated).sum() >= 29  # the smallest scale may render nothing (inf)
    top = sorted(coarse, key=lambda s: dict(res.curve).get(s, np.inf))[:3]
    fine = np.round(np.linspace(0.8 * min(top), 1.2 * max(top), 8), 6)
    assert np.isin(fine, evaluated).all()
    assert len(set(evaluated.tolist())) <= 30 + 8
    assert abs(res.scale - 1.1) / 1.1 < 0.1  # the fine grid alone is ~10 % resolution
