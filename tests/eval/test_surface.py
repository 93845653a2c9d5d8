"""The evaluation's speed devices change no figure: the spatial order of the samples, the threaded
chamfer queries and the batched hand-object distances."""

import numpy as np
import trimesh

from cari4d.eval.alignment import IDENTITY, Similarity
from cari4d.eval.measures import hand_object_contact
from cari4d.eval.surface import TrackSamples, _in_spatial_order, chamfer_views, spatial_order
from tests.eval.test_metrics import make_track, moved


def test_spatial_order_is_a_permutation_that_puts_neighbours_together():
    pts = np.random.default_rng(0).random((3, 4000, 3)) * [2.0, 1.0, 0.5]
    order = spatial_order(pts)
    assert all(np.array_equal(np.sort(o), np.arange(4000)) for o in order)
    moved = _in_spatial_order(pts)
    np.testing.assert_array_equal(moved, np.take_along_axis(pts, order[..., None], 1))

    def step(p):  # mean distance between consecutive points
        return np.linalg.norm(np.diff(p, axis=1), axis=-1).mean()

    # 2^15 cells over the box: consecutive points lie a cell or two apart, random ones ~0.8 apart.
    assert step(moved) < step(pts) / 5


def test_chamfer_views_agree_on_one_and_two_threads():
    gt = make_track(T=6)
    pred = moved(gt, 1.0, np.eye(3), [0.02, -0.01, 0.0])
    rng = np.random.default_rng(4)
    n = 500

    def samples(track):
        human = np.asarray(track.human.vertices, np.float64)[:, rng.integers(0, track.human.vertices.shape[1], n)]
        local = np.asarray(track.object.vertices, np.float64)[rng.integers(0, len(track.object.vertices), n)]
        P = track.object.pose
        obj = local @ P[:, :3, :3].transpose(0, 2, 1) + P[:, None, :3, 3]
        return TrackSamples(human + rng.normal(0, 1e-3, human.shape), obj, local)

    ps, gs = samples(pred), samples(gt)
    pos = np.arange(6)
    sim = Similarity(1.1, trimesh.transformations.rotation_matrix(0.2, [0, 1, 0])[:3, :3], np.array([0.01, 0, 0]))
    views = {"aligned": [sim] * 6, "camera": [IDENTITY] * 6}
    one = chamfer_views(pred, gt, ps, gs, pos, views, workers=1)
    two = chamfer_views(pred, gt, ps, gs, pos, views, workers=2)
    for view in views:
        for k in ("cd_h", "cd_o", "cd_c"):
            np.testing.assert_array_equal(one[view][k], two[view][k])
    # The camera view's CD-h by brute force on frame 2.
    d = np.linalg.norm(ps.human[2][:, None] - gs.human[2][None], axis=-1)
    assert abs(one["camera"]["cd_h"][2] - 100 * (d.min(1).mean() + d.min(0).mean())) < 1e-9


def test_hand_object_contact_matches_the_brute_force_distance():
    rng = np.random.default_rng(5)
    obj = rng.normal(0, 0.05, (4, 300, 3)) + [0.0, 0.0, 2.5]
    hands = obj[:, :2].copy()
    hands[:, 0] += [0.0, 0.0, 0.012]  # 1.2 cm off its sample: in contact at 1.5 cm, not at 1 cm
    hands[:, 1] += [0.5, 0.0, 0.0]  # far away
    for distance in (0.015, 0.010):
        brute = np.linalg.norm(hands[:, :, None] - obj[:, None], axis=-1).min(-1) < distance
        np.testing.assert_array_equal(hand_object_contact(hands, obj, distance), brute)
    assert hand_object_contact(hands, obj, 0.015)[:, 0].all() and not hand_object_contact(hands, obj, 0.015)[:, 1].any()
