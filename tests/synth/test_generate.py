"""A generated sequence folder: its GT re-renders onto its masks, contacts match mesh distances,
depth/ holds the estimate and gt/depth the truth."""

import numpy as np
import pytest

from cari4d.synth import generate_sequence


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    from cari4d.io.results import load_result
    from cari4d.io.sequence import open_sequence

    out = generate_sequence(tmp_path_factory.mktemp("synth") / "s", frames=12, seed=11, family="box",
                            interaction="lift_carry", width=96, height=72)
    return out, open_sequence(out), load_result(out / "gt" / "gt.npz")


def test_layout_and_schema(seq):
    out, reader, gt = seq
    assert len(reader) == 12 and reader.camera.width == 96 and reader.has_depth
    assert (out / "object_mesh.ply").exists() and len(list((out / "gt" / "depth").glob("*.png"))) == 12
    assert gt.num_frames == 12 and gt.object.pose.shape == (12, 4, 4)
    assert gt.object.symmetry.startswith("discrete:")
    assert gt.human.vertices.shape[1] == 13718 and gt.contacts.shape == (12, 2)
    vis = gt.object.visibility
    assert vis.shape == (12,) and (vis >= 0).all() and (vis <= 1 + 1e-9).all() and vis[0] > 0.7


def test_gt_pose_reprojects_onto_masks(seq):
    from cari4d.geometry.render import MeshInstance, render

    out, reader, gt = seq
    ious = []
    for t in range(0, 12, 3):
        f = reader[t]
        r = render(reader.camera, [MeshInstance(gt.human.vertices[t], gt.human.faces),
                                   MeshInstance(gt.object.posed_vertices(t), gt.object.faces)])
        om, hm = r.instance[0] == 1, r.instance[0] == 0
        if om.sum() == 0:
            continue
        ious.append((om & f.object_mask).sum() / (om | f.object_mask).sum())
        assert (hm & f.human_mask).sum() / (hm | f.human_mask).sum() > 0.99
    assert len(ious) >= 3 and min(ious) > 0.99, ious


def test_gt_contacts_match_mesh_distances(seq):
    from cari4d.body import load_body_model
    from cari4d.geometry.mesh_query import closest_points

    out, reader, gt = seq
    body = load_body_model("anny")
    o = gt.object
    for side, s in ((0, "left"), (1, "right")):
        pts = gt.human.joints[:, body.hand_point_indices(s)]
        inv = np.linalg.inv(o.pose)
        loc = np.einsum("tij,tnj->tni", inv[:, :3, :3], pts) + inv[:, None, :3, 3]
        _, _, d = closest_points(loc.reshape(-1, 3), o.vertices, o.faces)
        label = d.reshape(12, -1).min(1) < 0.015
        np.testing.assert_array_equal(gt.contacts[:, side] > 0.5, label)
    assert gt.contacts.sum() >= 4


def test_depth_estimate_vs_truth(seq):
    from cari4d.io.images import read_depth

    out, reader, gt = seq
    scale = float(gt.extras["depth_scale"])
    offset = float(gt.extras["depth_offset"])
    assert abs(scale - 1) <= 0.1 and abs(offset) <= 0.05
    f = reader[0]
    true = read_depth(out / "gt" / "depth" / "000000.png")
    ok = (f.depth > 0) & (true > 0)
    # Robust fit est = a * true + b over the frame recovers the drawn scale within the warp (3 %).
    a, b = np.polyfit(true[ok], f.depth[ok], 1)
    assert abs(a - scale) < 0.06 * scale
    rel = np.median(np.abs(f.depth[ok] - true[ok]) / true[ok])
    assert rel > 0.002  # it is an estimate, not the truth
