"""Object pose hypothesis selection through occlusions (CARI4D, paper Sec. 3.2; docs/method.md §2).

Per frame i the generator's pooled candidates (RGB-D and RGB-only registrations, interleaved by
rank and clustered at 10 deg / 0.1 m) are filtered by

- occlusion-aware IoU: ``|Mj & ~Mh & Mo & ~Mh| / |(Mj & ~Mh) | (Mo & ~Mh)| >= iou_threshold``;
- temporal smoothness: ``angle(Rj, R_prev) < rot_base_deg + elapsed * angular_velocity_deg``, applied
  only while the previous pose is reliable (its visibility >= ``reliable_visibility`` or the last
  visible frame is at most ``reliable_recent_frames`` back);

and the first survivor is taken. Nothing left: registration is re-run up to ``reregister_attempts``
times, alternating RGB-only and RGB-D, with the IoU threshold relaxed linearly towards
``relaxed_iou_min``. Still nothing: jump ``jump_frames`` (S) frames forward until a frame has a
candidate with IoU >= ``jump_iou_threshold`` and visibility >= ``jump_visibility`` (jumps chain for long
occlusions), take it, track backwards to the gap (filtering tracked hypotheses only where some pass),
then continue forwards from the jump target.

Speed (default, not in the paper): a frame following a reliable one is first tracked from it (the
generator's cheap ``track``) and the tracked candidates go through the same filters (IoU threshold
``track_iou_threshold``); the full registration above runs only when none passes, at jump targets, and
at least every ``register_interval`` frames. ``register_every_frame=True`` is the paper's algorithm.
"""

from __future__ import annotations

import functools
import warnings

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from cari4d.object.hidden import interpolate_runs
from cari4d.object.mend import mend_before_gap, mend_flip, tracked_in
from cari4d.object.overlap import _downsample_mask, occlusion_aware_iou, visibility_of  # noqa: F401
from cari4d.object.rest import at_rest, mark_flipped, rest_run_length
from cari4d.object.selection_config import SelectionConfig  # noqa: F401  (re-exported: users import it from here)
from cari4d.perception.object_pose import PoseHypotheses, PoseObservation, cluster_poses
from cari4d.core.types import Camera, Frame


@dataclass
class SelectionResult:
    poses: np.ndarray  # (T, 4, 4) object -> camera
    visibility: np.ndarray  # (T,) fraction of the rendered object not covered by the human mask
    reliable: np.ndarray  # (T,) bool: the pose passed the filters (False: tracked/held/top-1 fallback)
    chosen: np.ndarray  # (T,) int rank of the chosen candidate in that frame's pool, -1 when tracked
    jumps: list[dict] = field(default_factory=list)  # {"gap_start", "target", "chain", "backward_frames", ...}
    iou: np.ndarray | None = None  # (T,) occlusion-aware IoU of the chosen pose
    # (T,) str: carried (frame 0 from a start pose) / flow (tracked from the texture flow's start) /
    # flip (its twin, chosen by texture) / track / rest / register / reregister:N / jump /
    # backward / forward-track / top1 / interpolated
    source: np.ndarray | None = None
    # (T,) bool: a half-turned twin explains the mask as well and the texture does not decide
    ambiguous: np.ndarray | None = None


class _Selector:
    def __init__(self, frames, camera, mesh, generator, cfg, human_masks, progress, start_pose=None, hands=None,
                 motion=None):
        self.frames, self.camera, self.mesh, self.gen, self.cfg = frames, camera, mesh, generator, cfg
        self.hands, self.human_masks, self.progress = hands, human_masks, progress
        self.motion = motion if motion is not None and motion.moving else None
        self.start_pose = None if start_pose is None else np.asarray(start_pose, np.float64)
        T = len(frames)
        self.T = T
        self.poses = np.tile(np.eye(4), (T, 1, 1))
        self.vis = np.zeros(T)
        self.iou = np.zeros(T)
        self.reliable = np.zeros(T, bool)
        self.chosen = -np.ones(T, np.int64)
        self.source = np.array([""] * T, dtype=object)
        self.done = np.zeros(T, bool)
        self.jumps: list[dict] = []
        self.last_visible: int | None = None
        self.last_registered = -(10**9)
        f = max(1, int(np.ceil(max(camera.width, camera.height) / cfg.iou_max_side)))
        self.f, self.h, self.w = f, camera.height // f, camera.width // f
        self.small_cam = camera.crop((0.0, 0.0, float(self.w * f), float(self.h * f)), (self.h, self.w))
        self._frame_cache: dict[int, tuple] = {}
        self.rest_anchor: tuple | None = None  # (frame, observation) whose pose a resting object keeps
        self.rest_source: tuple | None = None  # (anchor frame, its `rest.warp_source`) under a moving camera

    # ---- observations
    def _frame(self, t: int):
        hit = self._frame_cache.get(t)
        if hit is not None:
            return hit
        fr: Frame = self.frames[t]
        hm = None
        if self.human_masks is not None:
            hm = np.asarray(self.human_masks[t], bool)
        elif fr.human_mask is not None:
            hm = np.asarray(fr.human_mask, bool)
        obs = PoseObservation.from_frame(fr, self.camera, use_depth=True, human_mask=hm)
        om = _downsample_mask(obs.mask, self.f, self.h, self.w)
        hs = None if hm is None else _downsample_mask(hm, self.f, self.h, self.w)
        self._frame_cache = {t: (obs, om, hs)}  # frames are visited near-sequentially: keep one
        return obs, om, hs

    def evaluate(self, t: int, hyps: PoseHypotheses) -> tuple[np.ndarray, np.ndarray]:
        """(iou (K,), visibility (K,)) of the hypotheses against frame t's masks."""
        if len(hyps) == 0:
            return np.zeros(0), np.zeros(0)
        from cari4d.geometry.render import render_object_poses

        obs, om, hs = self._frame(t)
        gate = self.cfg.depth_gate_rel > 0 and obs.depth is not None
        maps = ("instance", "depth") if gate else ("instance",)
        out = render_object_poses(self.small_cam, self.mesh.vertices, self.mesh.faces, hyps.poses, maps=maps)
        rend = out.instance >= 0
        iou = occlusion_aware_iou(rend, om, hs)
        if gate:
            iou = np.where(self._depth_consistent(obs, om, hs, out.depth, rend), iou, 0.0)
        return iou, visibility_of(rend, hs)

    @functools.cached_property
    def _principal(self) -> tuple[np.ndarray, np.ndarray]:
        """The point the rotation cues turn the object about, and the axes of its half-turned twins."""
        from cari4d.object.flips import principal_axes

        return principal_axes(self.mesh.vertices)

    def iou_of(self, t: int, poses: np.ndarray) -> np.ndarray:
        """(K,) the occlusion-aware IoU of poses (K, 4, 4) in frame t."""
        return self.evaluate(t, PoseHypotheses(poses, np.zeros(len(poses))))[0]

    def _depth_consistent(self, obs, om, hs, depth, rend) -> np.ndarray:
        """(K,) bool: the candidate's rendered depth matches the observed depth where both see the object."""
        f = self.f
        d_obs = obs.depth[: self.h * f : f, : self.w * f : f][: self.h, : self.w]
        visible = om & (d_obs > 0) if hs is None else om & ~hs & (d_obs > 0)
        if visible.sum() < 5:
            return np.ones(len(depth), bool)
        both = rend & visible[None] & (depth > 0)
        rel = np.where(both, np.abs(depth - d_obs[None]) / np.where(d_obs > 0, d_obs, 1.0)[None], np.nan)
        with warnings.catch_warnings():  # a candidate that overlaps nothing is an all-NaN row
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(rel.reshape(len(depth), -1), axis=1)
        return ~(med > self.cfg.depth_gate_rel)  # NaN (no overlap) passes; its IoU is 0 then

    def candidates(self, t: int) -> PoseHypotheses:
        obs, _, _ = self._frame(t)
        lists = []
        if obs.depth is not None:
            lists.append(self.gen.register(obs, self.mesh))
        if obs.depth is None or self.cfg.pool_rgb_only:
            lists.append(self.gen.register(obs.rgb_only(), self.mesh))
        pool = PoseHypotheses.interleave(lists)
        if self.cfg.include_tracked and t > 0 and self.done[t - 1]:
            tr = self.gen.track(obs, self.mesh, self.poses[t - 1]).top(1)
            pool = PoseHypotheses.interleave([tr, pool])
        keep = cluster_poses(pool.poses, None, self.cfg.pool_cluster_deg, self.cfg.pool_cluster_dist)
        return PoseHypotheses(pool.poses[keep], pool.scores[keep], pool.mode[keep])

    # ---- filters
    def last_done(self, t: int, direction: int = -1) -> int | None:
        idx = np.nonzero(self.done[:t])[0] if direction < 0 else None
        return int(idx[-1]) if idx is not None and len(idx) else None

    def temporal_gate(self, t: int, prev: int | None) -> bool:
        if prev is None:
            return False
        recent = self.last_visible is not None and (t - self.last_visible) <= self.cfg.reliable_recent_frames
        return bool(self.vis[prev] >= self.cfg.reliable_visibility or recent)

    def passing(self, hyps, iou, vis, iou_thr, prev_R, elapsed, vis_thr=None) -> np.ndarray:
        """(K,) bool: the candidates that pass the IoU (and visibility) and the temporal filters."""
        ok = iou >= iou_thr
        if vis_thr is not None:
            ok &= vis >= vis_thr
        if prev_R is not None and len(hyps):
            from cari4d.geometry.rotations import geodesic_angle

            thr = np.radians(self.cfg.rot_base_deg + elapsed * self.cfg.angular_velocity_deg)
            ok &= geodesic_angle(hyps.poses[:, :3, :3], prev_R[None]) < thr
        return ok

    def pick(self, hyps, iou, vis, iou_thr, prev_R, elapsed, vis_thr=None) -> int | None:
        idx = np.nonzero(self.passing(hyps, iou, vis, iou_thr, prev_R, elapsed, vis_thr))[0]
        return int(idx[0]) if len(idx) else None

    def record(self, t, pose, iou, vis, reliable, chosen, source):
        self.poses[t] = pose
        self.iou[t], self.vis[t] = iou, vis
        self.reliable[t], self.chosen[t], self.source[t] = reliable, chosen, source
        self.done[t] = True
        if vis >= self.cfg.reliable_visibility and reliable:
            self.last_visible = t if self.last_visible is None else max(self.last_visible, t)
        if self.progress is not None:
            self.progress(int(self.done.sum()), self.T)

    def still(self, pose: np.ndarray, a: int, t: int) -> np.ndarray:
        """Frame a's ``pose`` of an object that stays still in the world, in frame t's camera."""
        return pose if self.motion is None else self.motion.between(a, t) @ pose

    # ---- steps
    def _track_from(self, t: int, pose: np.ndarray, gate: bool, flow: bool = False):
        """(candidates, iou, visibility, index of the first that passes the tracking filters or None)
        of frame t tracked from ``pose``; ``gate``: the rotation must stay near ``pose``'s. ``flow``
        (``pose`` is the texture flow's prediction): ``pose`` itself is a candidate too, and of the
        passing candidates that explain the mask about as well as the best (``flow.iou_slack``) the
        one whose rendered texture agrees best with the image wins: where the mask and the depth
        cannot tell rotations apart (a symmetric object turning), the texture can."""
        cfg = self.cfg
        obs = self._frame(t)[0]
        h = self.gen.track(obs, self.mesh, pose)
        if flow:
            h = PoseHypotheses.concat([PoseHypotheses(pose[None], [np.inf], ["flow"]), h])
        iou, vis = self.evaluate(t, h)
        thr = max(cfg.iou_threshold, cfg.track_iou_threshold)
        ok = self.passing(h, iou, vis, thr, pose[:3, :3] if gate else None, 1)
        if gate and ok.any() and cfg.gate_escape_iou > 0:
            # a start gone astray (the texture's flow lagging a fast turn) must not gate out a
            # candidate that explains the mask far better: synth-bench 14, 0.81 IoU kept over 0.98
            wide = self.passing(h, iou, vis, thr, pose[:3, :3], cfg.gate_escape_frames)
            if iou[wide].max() > iou[ok].max() + cfg.gate_escape_iou:
                if obs.depth is None:  # a box's silhouette alone fitted 68 deg off at 0.97: not
                    return h, iou, vis, None  # to be taken, but the track is lost: register
                ok = wide & (iou > iou[ok].max() + cfg.gate_escape_iou)
        if not ok.any():
            return h, iou, vis, None
        if not flow:
            return h, iou, vis, int(np.argmax(ok))
        from cari4d.object.flow import pick_by_texture

        h, j = pick_by_texture(self.camera, self.mesh, obs, h, iou, ok, cfg.flow, lambda p: self.iou_of(t, p),
                               self._principal[0])
        if h.mode[0] == "polished":
            iou, vis = self.evaluate(t, h)
        return h, iou, vis, j

    def try_track(self, t: int, prev: int | None) -> bool:
        """The cheap path: candidates tracked from the previous frame's reliable pose. A resting
        object keeps its anchor's pose unless a tracked candidate explains the masks clearly better
        (slow real motion stays tracked)."""
        cfg = self.cfg
        if cfg.register_every_frame or prev is None or prev != t - 1 or not self.reliable[prev]:
            self.rest_anchor = None
            return False
        start, source = self._predicted_start(t, prev)
        if source == "hand":  # a hand reaching for a resting object turns too: not where the mask says no
            both = self.iou_of(t, np.stack([start, self.poses[prev]]))
            if both[0] < both[1] - cfg.hand.iou_slack:
                start, source = None, ""
        if source == "hand":  # the hand turns it: not at rest, however alike its images (a plain spin)
            self.rest_anchor = (t, self._frame(t)[0])
            anchor = None
        else:
            anchor = at_rest(self, t, prev)
        # the safety-net registration catches tracking drift, which a held pose does not have
        if anchor is None and cfg.register_interval > 0 and t - self.last_registered >= cfg.register_interval:
            return False
        gate = self.temporal_gate(t, prev)
        obs, _, _ = self._frame(t)
        h, iou, vis, j = self._track_from(t, start if start is not None else self.poses[prev], gate, start is not None)
        if start is None or j is None:
            source = "track"
        if start is not None and j is None:  # the predicted start explains nothing: track from the previous pose
            h, iou, vis, j = self._track_from(t, self.poses[prev], gate)
        if anchor is not None:
            held = PoseHypotheses(self.still(self.poses[anchor], anchor, t)[None], np.zeros(1),
                                  np.array(["rest"], dtype=object))
            hi, hv = self.evaluate(t, held)
            # The image is unchanged, so the object did not move: the held pose stays unless a tracked
            # pose explains this frame clearly better, and then the whole rest run takes that pose.
            # Two frames' IoUs are not compared: a chair's thin legs under a moving camera moved the
            # held pose's IoU by 0.08 between frames of one unchanged image (synth-bench 05).
            if (hi[0] >= self.iou[anchor] - cfg.rest_iou_margin if j is None
                    else hi[0] >= iou[j] - cfg.rest_iou_margin):
                self.record(t, held.poses[0], hi[0], hv[0], True, -1, "rest")
                return True
            if j is not None:
                for s in range(anchor, t):
                    self.poses[s] = self.still(h.poses[j], t, s)
                self.record(t, h.poses[j], iou[j], vis[j], True, -1, "rest")
                return True
            self.rest_anchor = (t, obs)  # nothing tracked, and the held pose explains the mask worse
        if j is None:
            return False
        self.record(t, h.poses[j], iou[j], vis[j], True, -1, source)
        return True

    def _predicted_start(self, t: int, prev: int) -> tuple[np.ndarray | None, str]:
        """(frame t's tracking start predicted from frame ``prev``, by what: "flow", the texture's
        motion, or "hand", the holding hand's turn), or (None, "")."""
        hand = self.cfg.hand.enabled and self.hands is not None
        if not (self.cfg.flow.enabled or hand):
            return None, ""
        before, now = self._frame(prev)[0], self._frame(t)[0]  # the cache holds prev: read it first
        if self.cfg.flow.enabled:
            from cari4d.object.flow import flow_pose

            pose = flow_pose(self.camera, self.mesh, self.poses[prev], before.rgb, now.rgb, before.mask,
                             before.human_mask, self.cfg.flow)
            if pose is not None:
                return pose, "flow"
        if hand:
            from cari4d.object.hand_cue import hand_turn, turned

            R = hand_turn(self.hands, prev, t, before.mask, self.cfg.hand)
            if R is not None:
                return turned(self.poses[prev], R, self._principal[0]), "hand"
        return None, ""

    def try_start(self) -> bool:
        """Frame 0 tracked from ``start_pose`` (the pose a long video's previous window gave this
        frame, run/windows.py): a fresh registration could pick a symmetric twin and turn the object
        between windows."""
        h, iou, vis, j = self._track_from(0, self.start_pose, True)
        if j is None:
            return False
        self.last_registered = 0
        self.record(0, h.poses[j], iou[j], vis[j], True, -1, "carried")
        return True

    def try_frame(self, t: int) -> bool:
        cfg = self.cfg
        prev = self.last_done(t)
        carried = t == 0 and self.start_pose is not None
        if self.try_track(t, prev) or (carried and self.try_start()):
            return True
        self.last_registered = t
        gate = self.temporal_gate(t, prev)
        prev_R = self.poses[prev, :3, :3] if gate else None
        elapsed = t - prev if prev is not None else 0
        if carried:  # registered after all: the candidates must still agree with the carried rotation
            prev_R, elapsed = self.start_pose[:3, :3], 1
        hyps = self.candidates(t)
        iou, vis = self.evaluate(t, hyps)
        j = self.pick(hyps, iou, vis, cfg.iou_threshold, prev_R, elapsed)
        if j is not None and prev == t - 1 and rest_run_length(self.source, prev) >= cfg.register_interval > 0:
            # the end of a long rest (the hands reach it): the held pose unless the registration
            # explains the frame better (synth-bench 16: a registration 1.7-2.7 deg off, then held)
            held = self.still(self.poses[prev], prev, t)
            hi, hv = self.evaluate(t, PoseHypotheses(held[None], np.zeros(1)))
            if hi[0] >= iou[j] - cfg.rest_iou_margin:
                self.record(t, held, hi[0], hv[0], True, -1, "rest")
                return True
        if j is not None:
            self.record(t, hyps.poses[j], iou[j], vis[j], True, j, "register")
            return True
        obs, _, _ = self._frame(t)
        for a in range(1, cfg.reregister_attempts + 1):
            rgb_only = (a % 2 == 1) or obs.depth is None
            o = obs.rgb_only() if rgb_only else obs
            thr = cfg.iou_threshold + (cfg.relaxed_iou_min - cfg.iou_threshold) * a / cfg.reregister_attempts
            h = self.gen.register(o, self.mesh, seed=a)
            hi, hv = self.evaluate(t, h)
            j = self.pick(h, hi, hv, thr, prev_R, elapsed)
            if j is not None:
                self.record(t, h.poses[j], hi[j], hv[j], True, j, f"reregister:{a}")
                return True
        self._fallback = (hyps, iou, vis)
        return False

    def jump(self, gap: int) -> int | None:
        """Forward jumps from the gap start; returns the target frame (recorded) or None."""
        cfg = self.cfg
        prev = self.last_done(gap)
        gate = self.temporal_gate(gap, prev)
        k, chain = gap, 0
        tried_last = False
        while True:
            k += cfg.jump_frames
            if k >= self.T:
                if tried_last or self.T - 1 <= gap:
                    return None
                k, tried_last = self.T - 1, True
            chain += 1
            hyps = self.candidates(k)
            iou, vis = self.evaluate(k, hyps)
            prev_R = self.poses[prev, :3, :3] if gate else None
            elapsed = k - prev if prev is not None else 0
            j = self.pick(hyps, iou, vis, cfg.jump_iou_threshold, prev_R, elapsed, vis_thr=cfg.jump_visibility)
            if j is not None:
                self.record(k, hyps.poses[j], iou[j], vis[j], True, j, "jump")
                self.last_registered = k
                self.jumps.append({"gap_start": int(gap), "target": int(k), "chain": int(chain),
                                   "backward_frames": int(k - gap), "iou": float(iou[j]), "visibility": float(vis[j])})
                return k
            if tried_last:
                return None

    def track_back(self, i: int, filtered: bool = True):
        """Frame i tracked from frame i + 1's pose: (candidates, iou, visibility, index of the first
        that passes the IoU and temporal filters, or None; None too when not ``filtered``)."""
        h = self.gen.track(self._frame(i)[0], self.mesh, self.poses[i + 1])
        iou, vis = self.evaluate(i, h)
        j = self.pick(h, iou, vis, self.cfg.iou_threshold, self.poses[i + 1, :3, :3], 1) if filtered else None
        return h, iou, vis, j

    def track_backward(self, start: int, stop: int):
        """Track from frame ``start`` (done) back to ``stop`` (inclusive)."""
        passed = 0
        for i in range(start - 1, stop - 1, -1):
            h, iou, vis, j = self.track_back(i, self.cfg.backward_filter)
            ok = j is not None
            if not ok:  # nothing passes (few pixels seen): the candidate nearest the pose tracked from
                from cari4d.geometry.rotations import geodesic_angle

                j = int(np.argmin(geodesic_angle(h.poses[:, :3, :3], self.poses[i + 1, :3, :3][None])))
            passed += ok
            self.record(i, h.poses[j], iou[j], vis[j], ok, -1, "backward")
        if self.jumps:
            self.jumps[-1]["backward_passed"] = int(passed)

    def track_forward_to_end(self, start: int):
        """No usable future frame: track forwards from the last pose (or hold top-1) to the end."""
        prev = self.last_done(start)
        for i in range(start, self.T):
            obs, _, _ = self._frame(i)
            if prev is None:
                h = self.candidates(i)
                src = "top1"
            else:
                h = self.gen.track(obs, self.mesh, self.poses[prev])
                src = "forward-track"
            if len(h) == 0:
                continue
            iou, vis = self.evaluate(i, h)
            self.record(i, h.poses[0], iou[0], vis[0], False, 0 if src == "top1" else -1, src)
            prev = i
        self.jumps.append({"gap_start": int(start), "target": None, "chain": 0, "backward_frames": 0})

    def interpolate_hidden(self):
        """Slerp / lerp over runs of unreliable, hidden frames bounded by reliable frames on both sides."""
        hidden = ~self.reliable & (self.vis < self.cfg.hidden_visibility) & self.done
        interpolate_runs(self.poses, hidden, self.reliable, self.source)

    def run(self) -> SelectionResult:
        t = 0
        while t < self.T:
            if self.try_frame(t):
                t += 1
                continue
            k = self.jump(t)
            if k is None:
                self.track_forward_to_end(t)
                break
            self.track_backward(k, t)
            mend_flip(self, t, k)
            if self.jumps and self.cfg.mend_min_deg > 0:
                self.jumps[-1]["mended_before"] = mend_before_gap(self, t)
            t = k + 1
        if not self.done.all():  # nothing could ever be registered (e.g. the object is never seen)
            missing = ~self.done
            self.reliable[missing] = False
        if self.cfg.interpolate_hidden:
            self.interpolate_hidden()
        ambiguous = self.check_flips() if self.cfg.flips.enabled else np.zeros(self.T, bool)
        return SelectionResult(self.poses, self.vis, self.reliable, self.chosen, self.jumps, self.iou, self.source,
                               ambiguous)

    def check_flips(self) -> np.ndarray:
        """Half-turned twins that explain a frame as well: replaced where the texture prefers them
        (``source`` "flip"), else the frame is marked ambiguous (`cari4d.object.flips`)."""
        from cari4d.object.flips import check_flips
        from cari4d.object.flow import texture_agreement

        def agree_of(t, poses):
            obs = self._frame(t)[0]
            return texture_agreement(self.camera, self.mesh, poses, obs.rgb, obs.mask, obs.human_mask)

        textured = getattr(self.mesh, "vertex_colors", None) is not None
        flipped, ambiguous = check_flips(self.poses, self.iou, self.vis, self.done & (self.source != "interpolated"),
                                         self.iou_of, agree_of if textured else None, self._principal[0],
                                         self.cfg.flips, self._principal[1], lambda t, p: tracked_in(self, t, p))
        mark_flipped(self.source, flipped)
        return ambiguous


def select_object_track(frames: Sequence[Frame], camera: Camera, mesh, generator, cfg: SelectionConfig | None = None,
                        human_masks=None, progress: Callable[[int, int], None] | None = None,
                        start_pose: np.ndarray | None = None, hands=None, motion=None) -> SelectionResult:
    """Per-frame object poses by hypothesis selection with forward jumps and backward tracking.

    frames: T frames (``object_mask`` required where the object is visible, ``depth`` optional);
    mesh: metric mesh (``vertices (V, 3)``, ``faces``, ``vertex_colors``); generator: a
    :class:`~cari4d.perception.object_pose.PoseHypothesisGenerator`; human_masks: (T, H, W) bool or
    None (then ``frame.human_mask``); progress(done, total) is called after each frame is decided;
    start_pose: (4, 4) the pose frame 0 is tracked from (a long video's previous window), or None;
    hands: the person's `~cari4d.object.hand_cue.HandLandmarks` (the hand-turn cue), or None;
    motion: the camera's `~cari4d.perception.camera_motion.CameraMotion`, or None (a still camera):
    a resting object is held still in the world.
    """
    return _Selector(frames, camera, mesh, generator, cfg or SelectionConfig(), human_masks, progress,
                     start_pose, hands, motion).run()
