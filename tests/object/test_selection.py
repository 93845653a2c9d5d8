"""Hypothesis selection on synthetic candidate lists: flips, a 40-frame full occlusion, relaxed IoU."""

from dataclasses import replace

import numpy as np
import pytest

from cari4d.geometry.render import render_object_poses
from cari4d.geometry.rotations import geodesic_angle
from cari4d.perception.object_pose import PoseHypotheses, rotvec_to_matrix
from cari4d.object.selection import (
    SelectionConfig,
    occlusion_aware_iou,
    select_object_track,
    visibility_of,
)
from cari4d.core.types import Camera, Frame
from cari4d.object.rest import mark_flipped, rest_ties
from cari4d.object.baselines import plain_tracking, top1_per_frame

T = 100
OCC = range(30, 70)  # 40 frames in which the human hides the object completely
FLIPS = (10, 95)  # frames whose top-1 candidate is the 180-degree flip (same silhouette)


def box_mesh():
    import trimesh

    m = trimesh.creation.box((0.3, 0.2, 0.12))
    return type("M", (), {"vertices": np.asarray(m.vertices), "faces": np.asarray(m.faces), "vertex_colors": None})()


def gt_poses():
    """The box turns 1 deg/frame about a tilted axis and drifts sideways."""
    axis = np.array([0.2, 1.0, 0.3]) / np.linalg.norm([0.2, 1.0, 0.3])
    P = np.tile(np.eye(4), (T, 1, 1))
    R0 = rotvec_to_matrix(np.array([0.4, -0.3, 0.2]))
    for t in range(T):
        P[t, :3, :3] = rotvec_to_matrix(axis * np.radians(1.0 * t)) @ R0
        P[t, :3, 3] = [-0.1 + 0.002 * t, 0.0, 1.2]
    return P


def flip(pose):
    """180 degrees about the box's own z axis: the identical silhouette."""
    out = pose.copy()
    out[:3, :3] = pose[:3, :3] @ np.diag([-1.0, -1.0, 1.0])
    return out


class SyntheticGenerator:
    """Stands in for a pose estimator: ranked candidate lists and a tracker with known failure modes.

    register: [flip(gt), gt, garbage] at FLIPS, else [gt, garbage, flip(gt)]; during the occlusion
    every candidate is garbage. track: snaps to gt when visible and within 20 deg, stays lost beyond,
    and drifts 2 deg/frame while the object is hidden.
    """

    name = "synthetic"

    def __init__(self, gt, frame_of):
        self.gt, self.frame_of = gt, frame_of
        self.calls = {"register": 0, "track": 0}

    def register(self, obs, mesh, seed=0):
        self.calls["register"] += 1
        t = self.frame_of[id(obs.rgb)]
        g = self.gt[t]
        garbage = g.copy()
        garbage[:3, :3] = rotvec_to_matrix(np.array([1.2, 0.4, -0.7])) @ g[:3, :3]
        garbage[:3, 3] += [0.05, 0.03, 0.1]
        if t in OCC:
            cand = [garbage, flip(garbage)]
        elif t in FLIPS:
            cand = [flip(g), g, garbage]
        else:
            cand = [g, garbage, flip(g)]
        return PoseHypotheses(np.stack(cand), np.linspace(1, 0.5, len(cand)))

    def track(self, obs, mesh, previous):
        self.calls["track"] += 1
        t = self.frame_of[id(obs.rgb)]
        if not obs.mask.any():
            out = previous.copy()
            out[:3, :3] = rotvec_to_matrix(np.array([0.0, 0.0, np.radians(2.0)])) @ previous[:3, :3]
        elif np.degrees(geodesic_angle(previous[:3, :3], self.gt[t, :3, :3])) < 20.0:
            out = self.gt[t]
        else:
            out = previous
        return PoseHypotheses(out[None], np.ones(1))


@pytest.fixture(scope="module")
def sequence():
    cam = Camera.from_fov(80, 60, 60)
    mesh = box_mesh()
    gt = gt_poses()
    masks = render_object_poses(cam, mesh.vertices, mesh.faces, gt).instance >= 0
    frames, humans, frame_of = [], [], {}
    for t in range(T):
        human = np.zeros((60, 80), bool)
        obj = masks[t].copy()
        if t in OCC:
            human[:] = True  # the person fills the view
            obj[:] = False
        rgb = np.zeros((60, 80, 3), np.uint8)
        frame_of[id(rgb)] = t
        frames.append(Frame(t, rgb, None, obj, human))
        humans.append(human)
    return cam, mesh, gt, frames, np.stack(humans), frame_of


def rot_err(P, gt):
    return np.degrees(geodesic_angle(P[:, :3, :3], gt[:, :3, :3]))


def test_selection_recovers_through_occlusion_and_flips(sequence):
    cam, mesh, gt, frames, humans, frame_of = sequence
    gen = SyntheticGenerator(gt, frame_of)
    done = []
    paper = SelectionConfig(register_every_frame=True)
    res = select_object_track(frames, cam, mesh, gen, paper, human_masks=humans,
                              progress=lambda d, n: done.append(d))
    err = rot_err(res.poses, gt)
    visible = np.array([t not in OCC for t in range(T)])
    assert err[visible].max() < 1e-6  # exact candidates: every visible frame gets the true pose
    assert np.all(res.reliable[visible]) and not np.any(res.reliable[~visible])
    assert np.allclose(res.visibility[visible], 1.0) and np.allclose(res.visibility[~visible], 0.0)
    # The flip frames chose the second-ranked candidate; the rest the first.
    assert res.chosen[10] == 1 and res.chosen[95] == 1 and res.chosen[5] == 0
    # One gap at 30: jump to 60 (still hidden), chained to 90, then backward tracking to 30.
    assert len(res.jumps) == 1
    j = res.jumps[0]
    assert (j["gap_start"], j["target"], j["chain"], j["backward_frames"]) == (30, 90, 2, 60)
    assert res.source[90] == "jump" and set(res.source[70:90]) == {"backward"}
    # Hidden frames are interpolated between frames 29 and 70: exact for this constant-rate motion.
    assert set(res.source[30:70]) == {"interpolated"}
    assert err[~visible].max() < 1e-6
    assert np.allclose(res.poses[30:70, :3, 3], gt[30:70, :3, 3])
    # Without interpolation (the paper): the backward tracker drifted 2 deg/frame from frame 70's pose.
    raw = select_object_track(frames, cam, mesh, SyntheticGenerator(gt, frame_of),
                              SelectionConfig(register_every_frame=True, interpolate_hidden=False), human_masks=humans)
    assert set(raw.source[30:90]) == {"backward"}
    assert np.isclose(geodesic_angle(raw.poses[69, :3, :3], gt[70, :3, :3]), np.radians(2.0))
    assert np.isclose(geodesic_angle(raw.poses[68, :3, :3], gt[70, :3, :3]), np.radians(4.0))
    assert done[-1] == T and sorted(done) == done
    # Re-registration ran 5 times at the gap frame (no pooled RGB-only lists: these frames have no depth).
    assert gen.calls["register"] == 39 + 6 + 2  # frames 0-29 and 91-99; 30 (+5 retries); jump targets

    # Baselines: top-1 per frame is wrong at the flips; plain tracking is lost after the occlusion.
    top1 = rot_err(top1_per_frame(frames, cam, mesh, SyntheticGenerator(gt, frame_of), humans), gt)
    assert np.isclose(top1[10], 180.0) and np.isclose(top1[95], 180.0)
    track = rot_err(plain_tracking(frames, cam, mesh, SyntheticGenerator(gt, frame_of), humans), gt)
    assert track[70:].min() > 20.0


class FlippingTracker(SyntheticGenerator):
    """The tracker of SyntheticGenerator, but it jumps to the 180-degree flip at FLIPS (a silhouette-
    preserving failure only the temporal filter can catch)."""

    def track(self, obs, mesh, previous):
        h = super().track(obs, mesh, previous)
        t = self.frame_of[id(obs.rgb)]
        if t in FLIPS:
            return PoseHypotheses(flip(self.gt[t])[None], np.ones(1))
        return h


def test_tracking_first_default_recovers_and_registers_rarely(sequence):
    """Default (not the paper): frames after a reliable one are tracked; registration only where the
    tracked candidates fail the filters (flips, occlusion), at jump targets and every 30 frames."""
    cam, mesh, gt, frames, humans, frame_of = sequence
    gen = FlippingTracker(gt, frame_of)
    # The rest hold is off here: this tracker is exact, and at 80 x 60 px the last frame's 1-degree
    # step leaves the mask unchanged, so a hold would be as good as the data (test_resting_...).
    res = select_object_track(frames, cam, mesh, gen, SelectionConfig(rest_mask_iou=0), human_masks=humans)
    err = rot_err(res.poses, gt)
    visible = np.array([t not in OCC for t in range(T)])
    assert err.max() < 1e-6  # flips rejected, the gap interpolated exactly as in the paper's mode
    assert np.all(res.reliable[visible]) and not np.any(res.reliable[~visible])
    # Flipped tracks fail the temporal filter: frame 10 falls back to registration, whose top-1 is the
    # flip too, so it takes the second candidate (as the paper's mode does).
    assert res.source[10] == "register" and res.chosen[10] == 1
    assert res.source[95] == "register" and res.chosen[95] == 1
    assert set(res.source[1:10]) == {"track"} and set(res.source[11:30]) == {"track"}
    # The same single jump over the occlusion: 30 -> 60 (hidden) -> 90, then backward tracking.
    assert [(j["gap_start"], j["target"], j["chain"]) for j in res.jumps] == [(30, 90, 2)]
    assert set(res.source[30:70]) == {"interpolated"} and set(res.source[70:90]) == {"backward"}
    # Registrations: frame 0, 10 (flip), 30 (+5 re-registrations), jump targets 60 and 90, 95 (flip;
    # also within 30 frames of 90, so no safety-net registration): 11, against 47 in the paper's mode.
    assert gen.calls["register"] == 1 + 1 + 6 + 2 + 1
    # Safety net: with register_interval=4 frames 1-9 register at 4 and 8 (plus the rest as above).
    g4 = FlippingTracker(gt, frame_of)
    r4 = select_object_track(frames, cam, mesh, g4, SelectionConfig(register_interval=4, rest_mask_iou=0),
                             human_masks=humans)
    assert r4.source[4] == "register" and r4.source[8] == "register" and r4.source[5] == "track"
    assert rot_err(r4.poses, gt).max() < 1e-6


class GarbageFirstTracker(SyntheticGenerator):
    """While hidden, the tracker ranks a pose 60 degrees off first and the drifted held pose second."""

    def track(self, obs, mesh, previous):
        h = super().track(obs, mesh, previous)
        if obs.mask.any():
            return h
        bad = previous.copy()
        bad[:3, :3] = rotvec_to_matrix(np.array([np.radians(60.0), 0.0, 0.0])) @ previous[:3, :3]
        return PoseHypotheses(np.stack([bad, h.poses[0]]), np.array([1.0, 0.5]))


def test_backward_tracking_keeps_the_candidate_nearest_the_pose_tracked_from(sequence):
    """Where no backward-tracked candidate passes the filters, the one nearest the next frame's pose is
    kept (not the top-ranked one): the paper leaves this case open."""
    cam, mesh, gt, frames, humans, frame_of = sequence
    raw = select_object_track(frames, cam, mesh, GarbageFirstTracker(gt, frame_of),
                              SelectionConfig(interpolate_hidden=False), human_masks=humans)
    assert set(raw.source[30:70]) == {"backward"} and not raw.reliable[30:70].any()
    # The 2 deg/frame drift of the held pose, not 60 deg jumps.
    assert np.isclose(geodesic_angle(raw.poses[69, :3, :3], gt[70, :3, :3]), np.radians(2.0))
    assert np.isclose(geodesic_angle(raw.poses[50, :3, :3], gt[70, :3, :3]), np.radians(40.0))


class WanderingTracker:
    """A tracker like ICP on noisy depth: the truth plus a fresh 3 deg / 1 cm error every frame."""

    name = "wandering"

    def __init__(self, gt, frame_of):
        self.gt, self.frame_of = gt, frame_of
        self.rng = np.random.default_rng(0)

    def register(self, obs, mesh, seed=0):
        return PoseHypotheses(self.gt[self.frame_of[id(obs.rgb)]][None], np.ones(1))

    def track(self, obs, mesh, previous):
        out = self.gt[self.frame_of[id(obs.rgb)]].copy()
        out[:3, :3] = rotvec_to_matrix(self.rng.normal(0, np.radians(3.0), 3)) @ out[:3, :3]
        out[:3, 3] += self.rng.normal(0, 0.01, 3)
        return PoseHypotheses(out[None], np.ones(1))


def test_resting_object_keeps_its_pose_and_motion_is_tracked_after():
    """The box rests for 40 frames, then slides and turns: while it rests the pose stays exactly
    that of the first frame (no wander), from the first moving frame on it is tracked again."""
    n, rest = 70, 40
    cam = Camera.from_fov(320, 240, 60)
    mesh = box_mesh()
    gt = np.tile(np.eye(4), (n, 1, 1))
    R0 = rotvec_to_matrix(np.array([0.4, -0.3, 0.2]))
    for t in range(n):
        k = max(0, t - rest + 1)
        gt[t, :3, :3] = rotvec_to_matrix(np.array([0.0, np.radians(3.0 * k), 0.0])) @ R0
        gt[t, :3, 3] = [-0.1 + 0.01 * k, 0.0, 1.5]
    masks = render_object_poses(cam, mesh.vertices, mesh.faces, gt).instance >= 0
    frames, frame_of = [], {}
    for t in range(n):
        rgb = np.where(masks[t][..., None], 180, 40).astype(np.uint8)
        frame_of[id(rgb)] = t
        frames.append(Frame(t, rgb, None, masks[t], np.zeros((240, 320), bool)))
    gen = WanderingTracker(gt, frame_of)
    res = select_object_track(frames, cam, mesh, gen, SelectionConfig(register_interval=30))
    assert set(res.source[1:rest]) == {"rest"}
    assert np.abs(res.poses[1:rest] - res.poses[0]).max() == 0.0  # held exactly, past the 30-frame safety net
    moving = np.arange(rest, n)
    assert "rest" not in set(res.source[moving])
    assert rot_err(res.poses[moving], gt[moving]).max() < 12.0  # the tracker's own noise, not a frozen pose
    assert np.linalg.norm(res.poses[-1, :3, 3] - gt[-1, :3, 3]) < 0.05
    off = select_object_track(frames, cam, mesh, WanderingTracker(gt, frame_of), SelectionConfig(rest_mask_iou=0))
    assert rot_err(off.poses[1:rest], gt[1:rest]).mean() > 2.0  # without the hold the pose wanders


class TiltedRegistrar(WanderingTracker):
    """Registration 2 degrees off the truth (its silhouette nearly the same)."""

    def register(self, obs, mesh, seed=0):
        out = self.gt[self.frame_of[id(obs.rgb)]].copy()
        out[:3, :3] = rotvec_to_matrix(np.array([0.0, 0.0, np.radians(2.0)])) @ out[:3, :3]
        return PoseHypotheses(out[None], np.ones(1))


def test_the_end_of_a_long_rest_keeps_the_held_pose_against_a_registration_no_better():
    """The box never moves; from frame 40 the light changes, so the image test ends the rest and
    the 30-frame safety net registers: the registration, 2 deg off and no better on the mask, does
    not replace the held pose (synth-bench 16: the hands reaching the object)."""
    n = 50
    cam = Camera.from_fov(320, 240, 60)
    mesh = box_mesh()
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, :3, :3] = rotvec_to_matrix(np.array([0.4, -0.3, 0.2]))
    gt[:, :3, 3] = [-0.1, 0.0, 1.5]
    masks = render_object_poses(cam, mesh.vertices, mesh.faces, gt).instance >= 0
    frames, frame_of = [], {}
    for t in range(n):
        rgb = np.where(masks[t][..., None], 180 if t < 40 else 210, 40).astype(np.uint8)
        frame_of[id(rgb)] = t
        frames.append(Frame(t, rgb, None, masks[t], np.zeros((240, 320), bool)))
    res = select_object_track(frames, cam, mesh, TiltedRegistrar(gt, frame_of), SelectionConfig(register_interval=30))
    assert "register" not in set(res.source[1:])
    assert rot_err(res.poses, gt).max() < 2.0  # frame 0's registration is 2 deg off; nothing moves it
    assert np.abs(res.poses - res.poses[0]).max() == 0.0


def test_rest_ties_point_each_rest_run_at_its_anchor():
    src = ["register", "track", "rest", "rest", "track", "rest", "backward", "rest"]
    assert rest_ties(src).tolist() == [0, 1, 1, 1, 4, 4, 6, 6]


def test_a_flipped_rest_run_stays_tied_to_its_anchor():
    """A half turn of frames 1-5 relabels the anchor and the tracked frame, not the held ones: the
    joint optimisation still gives the rest run one pose (synth-flip's crate wandered 1.9 deg)."""
    src = np.array(["register", "track", "rest", "rest", "track", "rest", "track"], dtype=object)
    mark_flipped(src, np.array([0, 1, 1, 1, 1, 1, 0], bool))
    assert src.tolist() == ["register", "flip", "rest", "rest", "flip", "rest", "track"]
    assert rest_ties(src).tolist() == [0, 1, 1, 1, 4, 4, 6]


def test_relaxed_iou_reregistration():
    """Candidates with IoU ~0.3 are only accepted once the threshold has been relaxed below it."""
    cam = Camera.from_fov(80, 60, 60)
    mesh = box_mesh()
    gt = gt_poses()[:2]
    masks = render_object_poses(cam, mesh.vertices, mesh.faces, gt).instance >= 0
    shifted = gt[1].copy()
    shifted[0, 3] += 0.17  # slides the box sideways by about two thirds of its width
    iou = occlusion_aware_iou(render_object_poses(cam, mesh.vertices, mesh.faces, shifted[None]).instance >= 0,
                              masks[1], None)[0]
    assert 0.1 < iou < 0.45
    frames = [Frame(t, np.full((60, 80, 3), t, np.uint8), None, masks[t], None) for t in range(2)]
    seeds = []

    class Gen:
        name = "g"

        def register(self, obs, mesh, seed=0):
            seeds.append(seed)
            if obs.rgb[0, 0, 0] == 0:
                return PoseHypotheses(gt[:1], np.ones(1))
            return PoseHypotheses(shifted[None], np.ones(1))

        def track(self, obs, mesh, previous):
            return PoseHypotheses(previous[None], np.ones(1))

    cfg = SelectionConfig(register_every_frame=True)  # the tracked pose would pass at frame 1
    res = select_object_track(frames, cam, mesh, Gen(), cfg)
    thr = [cfg.iou_threshold + (cfg.relaxed_iou_min - cfg.iou_threshold) * a / 5 for a in range(1, 6)]
    expected = next(a for a in range(1, 6) if thr[a - 1] <= iou)
    assert res.source[1] == f"reregister:{expected}"
    assert seeds == [0, 0] + list(range(1, expected + 1))
    assert np.allclose(res.poses[1], shifted) and res.reliable[1]


def test_temporal_filter_allowance_grows_with_elapsed_frames():
    """A candidate 20 deg away passes after 3 elapsed frames (13 + 3 x 2.5 = 20.5) but not after 2."""
    from cari4d.object.selection import _Selector

    cam = Camera.from_fov(16, 12)
    sel = _Selector([None] * 4, cam, None, None, SelectionConfig(), None, None)
    cand = PoseHypotheses(np.eye(4)[None].copy(), np.ones(1))
    cand.poses[0, :3, :3] = rotvec_to_matrix(np.array([np.radians(20.0), 0, 0]))
    ok = np.ones(1)
    assert sel.pick(cand, ok, ok, 0.5, np.eye(3), elapsed=3) == 0
    assert sel.pick(cand, ok, ok, 0.5, np.eye(3), elapsed=2) is None
    assert sel.pick(cand, ok * 0.4, ok, 0.5, None, elapsed=1) is None  # IoU filter


def test_occlusion_aware_iou_and_visibility_by_hand():
    rend = np.zeros((1, 4, 4), bool)
    rend[0, :, :2] = True  # 8 px
    obs = np.zeros((4, 4), bool)
    obs[:, 1:3] = True  # 8 px, 4 shared
    human = np.zeros((4, 4), bool)
    human[:2] = True  # hides the top half
    # Without the human: 4 / 12. With it (bottom half only): 2 / 6.
    assert np.isclose(occlusion_aware_iou(rend, obs, None)[0], 4 / 12)
    assert np.isclose(occlusion_aware_iou(rend, obs, human)[0], 2 / 6)
    assert np.isclose(visibility_of(rend, human)[0], 0.5)
    assert occlusion_aware_iou(np.zeros((1, 4, 4), bool), np.zeros((4, 4), bool), None)[0] == 0.0


def test_interleave_merges_by_rank():
    a = PoseHypotheses(np.tile(np.eye(4), (2, 1, 1)), [0.9, 0.1], ["rgbd", "rgbd"])
    b = PoseHypotheses(np.tile(np.eye(4), (3, 1, 1)), [5.0, 4.0, 3.0], ["rgb"] * 3)
    m = PoseHypotheses.interleave([a, b])
    assert m.mode.tolist() == ["rgbd", "rgb", "rgbd", "rgb", "rgb"]


def test_depth_gate_rejects_candidates_at_the_wrong_depth(sequence):
    from cari4d.object.selection import _Selector

    cam, mesh, gt, frames, humans, frame_of = sequence
    depth = render_object_poses(cam, mesh.vertices, mesh.faces, gt[:1]).depth[0]
    hyps = PoseHypotheses(gt[:1], np.ones(1))

    def iou_with(depth_scale, cfg):
        f = frames[0]
        frame = Frame(0, f.rgb, depth * depth_scale, f.object_mask, f.human_mask)
        sel = _Selector([frame], cam, mesh, SyntheticGenerator(gt, frame_of), cfg, None, None)
        return sel.evaluate(0, hyps)[0][0]

    assert iou_with(1.03, SelectionConfig()) > 0.9  # within the estimate's local warp (3 %): kept
    assert iou_with(1.07, SelectionConfig()) == 0.0  # an RGB-only candidate 7 % off the depth: rejected
    assert iou_with(2.4, SelectionConfig()) == 0.0  # same silhouette, 2.4x the observed depth: rejected
    assert iou_with(1.07, SelectionConfig(depth_gate_rel=0.1)) > 0.9
    assert iou_with(2.4, SelectionConfig(depth_gate_rel=0.0)) > 0.9  # gate off: mask IoU only


def test_a_window_starts_from_the_carried_pose_not_a_symmetric_twin(sequence):
    """A long video's later window (run/windows.py) tracks its first frame from the pose the
    previous window gave it; registered afresh, frame 10 takes its 180-degree twin."""
    cam, mesh, gt, frames, humans, frame_of = sequence
    window, masks = frames[10:20], humans[10:20]  # black frames: no rest hold (an unchanged image)
    fresh = select_object_track(window, cam, mesh, SyntheticGenerator(gt, frame_of), SelectionConfig(rest_mask_iou=0),
                                human_masks=masks)
    assert rot_err(fresh.poses[:1], gt[10:11])[0] > 179.0
    start = gt[10].copy()
    start[:3, :3] = rotvec_to_matrix(np.array([0.0, np.radians(5.0), 0.0])) @ start[:3, :3]
    carried = select_object_track(window, cam, mesh, SyntheticGenerator(gt, frame_of), SelectionConfig(rest_mask_iou=0),
                                  human_masks=masks, start_pose=start)
    assert carried.source[0] == "carried"
    assert rot_err(carried.poses, gt[10:20]).max() < 1e-6


class LostBeforeTheGap(WanderingTracker):
    """Tracking slides off the box from frame 20 on, 6 deg a frame, until it fails at 30;
    registration fails on frames 30-54 and works from 55; tracking from a right pose is exact."""

    def register(self, obs, mesh, seed=0):
        t = self.frame_of[id(obs.rgb)]
        if 30 <= t < 55:
            return PoseHypotheses(np.zeros((0, 4, 4)), np.zeros(0))
        return PoseHypotheses(self.gt[t][None], np.ones(1))

    def track(self, obs, mesh, previous):
        t = self.frame_of[id(obs.rgb)]
        kicked = t == 20 and np.degrees(geodesic_angle(previous[None, :3, :3], self.gt[19:20, :3, :3]))[0] < 0.1
        off = np.degrees(geodesic_angle(previous[None, :3, :3], self.gt[t:t + 1, :3, :3]))[0] > 2.0
        if kicked or (off and t < 30):
            out = previous.copy()
            out[:3, :3] = rotvec_to_matrix(np.array([np.radians(6.0), 0.0, 0.0])) @ previous[:3, :3]
            return PoseHypotheses(out[None], np.ones(1))
        if off:  # lost: nothing passes
            return PoseHypotheses(np.zeros((0, 4, 4)), np.zeros(0))
        return PoseHypotheses(self.gt[t][None], np.ones(1))


def test_the_frames_lost_before_a_jump_are_mended_from_its_target():
    """The run before the gap slid 6-60 deg off; after the jump to frame 55 the backward tracking
    goes on past the gap and puts back every frame more than 20 deg off (29 down to 23)."""
    n = 70
    cam = Camera.from_fov(160, 120, 60)
    mesh = box_mesh()
    gt = np.tile(np.eye(4), (n, 1, 1))
    R0 = rotvec_to_matrix(np.array([0.4, -0.3, 0.2]))
    for t in range(n):
        gt[t, :3, :3] = rotvec_to_matrix(np.array([0.0, np.radians(1.0 * t), 0.0])) @ R0
        gt[t, :3, 3] = [0.0, 0.0, 1.2]
    masks = render_object_poses(cam, mesh.vertices, mesh.faces, gt).instance >= 0
    frames, frame_of = [], {}
    for t in range(n):
        rgb = np.zeros((120, 160, 3), np.uint8)
        frame_of[id(rgb)] = t
        frames.append(Frame(t, rgb, None, masks[t], np.zeros((120, 160), bool)))
    cfg = SelectionConfig(rest_mask_iou=0, register_interval=0, track_iou_threshold=0.3, iou_threshold=0.3,
                          jump_frames=25)
    res = select_object_track(frames, cam, mesh, LostBeforeTheGap(gt, frame_of), cfg)
    assert res.jumps[0]["target"] == 55 and res.jumps[0]["mended_before"] == 7
    err = rot_err(res.poses, gt)
    assert err[23:].max() < 1e-6 and 5.0 < err[20:23].max() < 20.0  # within 20 deg of the mend: left
    off = select_object_track(frames, cam, mesh, LostBeforeTheGap(gt, frame_of), replace(cfg, mend_min_deg=0.0))
    assert rot_err(off.poses[23:30], gt[23:30]).min() > 20.0
