"""Mending the frames around a forward jump of the object track (`cari4d.object.selection`).

A jump is taken where tracking and registration both fail at frame ``stop``; the jump's target
``start`` is registered and the frames between are tracked back from it. Two things can still be
wrong there, and both are mended from the verified target's side:

- `mend_flip`: the backward segment arrives half turned at the gap (the target took a twin);
- `mend_before_gap`: the run *before* the gap had already gone wrong (it ended in the failure that
  made the jump: RGB alone lost synth-bench 14's turning box 46-79 deg off for 26 frames before
  the gap, then held that pose at rest). The backward tracking continues past the gap while its
  pose explains each frame at least as well as the one there and disagrees with it.

`tracked_in` tracks given poses in a frame, for the flip check's twins (`flips.check_flips`).
"""

from __future__ import annotations

import numpy as np

from cari4d.object.rest import mark_flipped


def mend_flip(sel, stop: int, start: int) -> None:
    """Frames ``stop..start`` (a jump's target and the frames tracked back from it) turned half
    round as one when they arrive at the gap turned half round from the pose before it, and the
    target's twin explains its mask as well (`cari4d.object.flips.segment_flip`). ``sel``: the
    selection (`_Selector`)."""
    from cari4d.object.flips import segment_flip

    prev = sel.last_done(stop)
    if prev is None or not sel.cfg.flips.enabled:
        return
    M = segment_flip(sel.poses[prev], sel.poses[stop], *sel._principal)
    if M is None:
        return
    if sel.iou_of(start, (sel.poses[start] @ M)[None])[0] >= sel.iou[start] - sel.cfg.flips.iou_slack:
        segment = np.zeros(sel.T, bool)
        segment[stop:start + 1] = True
        sel.poses[segment] = sel.poses[segment] @ M
        mark_flipped(sel.source, segment)


def mend_before_gap(sel, stop: int) -> int:
    """Track on backwards from frame ``stop`` (the gap's first frame, tracked back from the jump's
    target) into the frames before it, at most ``jump_frames`` of them, replacing each frame's
    pose while the tracked one passes the filters, differs from it by more than ``mend_min_deg``,
    explains its mask at least as well (within ``flips.iou_slack``) and, where the mesh has
    colours, agrees with the image's texture at least as well. Returns the frames replaced."""
    from cari4d.geometry.rotations import geodesic_angle
    from cari4d.object.flow import texture_agreement

    cfg = sel.cfg
    textured = getattr(sel.mesh, "vertex_colors", None) is not None
    replaced = 0
    for i in range(stop - 1, max(-1, stop - 1 - cfg.jump_frames), -1):
        if not sel.done[i] or str(sel.source[i]).startswith(("register", "reregister", "jump", "carried")):
            break  # a registered frame is as trusted as the jump's target
        h, iou, vis, j = sel.track_back(i)
        if j is None:
            break
        angle = float(np.degrees(geodesic_angle(h.poses[j:j + 1, :3, :3], sel.poses[i:i + 1, :3, :3]))[0])
        if angle <= cfg.mend_min_deg or iou[j] < sel.iou[i] - cfg.flips.iou_slack:
            break
        if textured:
            obs = sel._frame(i)[0]
            agree = texture_agreement(sel.camera, sel.mesh, np.stack([h.poses[j], sel.poses[i]]), obs.rgb, obs.mask,
                                      obs.human_mask)
            if agree[0] < agree[1]:
                break
        sel.record(i, h.poses[j], iou[j], vis[j], True, -1, "backward")
        replaced += 1
    return replaced


def tracked_in(sel, t: int, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each of ``poses`` (K, 4, 4) tracked in frame t by the selector's generator: (K, 4, 4) the best
    of it and its tracked candidates by the frame's IoU, and (K,) that IoU (the flip check's twins)."""
    best, best_iou = [], []
    for p in poses:
        cand = np.concatenate([p[None], sel.gen.track(sel._frame(t)[0], sel.mesh, p).poses])
        i = sel.iou_of(t, cand)
        best.append(cand[int(np.argmax(i))])
        best_iou.append(float(i.max()))
    return np.stack(best), np.array(best_iou)
