"""The terms of the joint optimisation's loss, one function each: ``term(problem, window)`` -> the
term's unweighted value for that step (``window.zero`` where it is off). `TERMS` lists them in the
order of the loss log; the loop weights each by ``cfg.w_<name>``. The tensor kernels they call
(and their units) are in `cari4d.joint.losses`; docs/joint_optimization.md has the table.
"""

from __future__ import annotations

from typing import Callable

from cari4d.joint.problem import JointProblem, Window


def _posed_at(R, tr, samples):
    """(frame t (M,), sample n (M,)) -> (M, 3): object-frame ``samples`` posed by R (B, 3, 3),
    tr (B, 3) at window frames t; lets a term pose only the samples it uses."""
    from cari4d.geometry.gather import take

    return lambda t, n: (take(R, t) @ take(samples, n)[..., None])[..., 0] + take(tr, t)


def contact(pb: JointProblem, w: Window):
    """Hand contact points onto the object where a contact is active."""
    import torch

    from cari4d.joint import losses as L

    active = pb.active[w.s:w.e]
    if not bool(active.any()):
        return w.zero

    def term():
        hand = w.J[:, pb.hand_idx]
        pose_fn = _posed_at(w.R, w.tr, pb.P_contact)
        if pb.nn is not None:
            near = pb.nn.contact_nearest(hand, w.R, w.tr, active)
            return L.contact_loss(hand, None, active, pb.cfg.contact_reduce, object_fn=pose_fn,
                                  nearest=near, offset=pb.skin)
        with torch.no_grad():  # the search points; the chosen ones are posed with gradients
            Qc = torch.einsum("bij,nj->bni", w.R, pb.P_contact) + w.tr[:, None]
        return L.contact_loss(hand, Qc, active, pb.cfg.contact_reduce, object_fn=pose_fn, offset=pb.skin)

    return pb.timer("contact", term)


def hand_pen(pb: JointProblem, w: Window):
    """Hand skin inside the object, for the hands near it (the object's SDF grid)."""
    if pb.near_hands is None or not bool(pb.near_hands[w.s:w.e].any()):
        return w.zero
    return pb.timer("hand_pen", lambda: _hand_pen(pb, w))


def _hand_pen(pb: JointProblem, w: Window):
    import torch

    from cari4d.geometry.gather import take, take2
    from cari4d.joint import losses as L

    s, e, J, R, tr = w.s, w.e, w.J, w.R, w.tr
    act = pb.near_hands[s:e]
    # R^T (x - t): the grid's frame
    to_obj = lambda x, t: torch.einsum("...ji,...j->...i", take(R, t), x - take(tr, t))  # noqa: E731
    if pb.hand_skin is None:  # the contact points, each with its skin depth
        t_ = torch.arange(e - s, device=pb.device)[:, None, None]
        return L.hand_penetration_loss(pb.sdf(to_obj(J[:, pb.hand_idx], t_)), act, pb.skin)
    # Skin vertices, on the surface. Only the few inside the object have a gradient: all of
    # the near hands' vertices are checked without autograd, those inside posed again with it.
    hand_skin = pb.hand_skin
    with torch.no_grad():
        t, h = (act > 0).nonzero(as_tuple=True)
        tp, ap = t[:, None].expand(-1, hand_skin.shape[1]).reshape(-1), take(hand_skin, h).reshape(-1)
        inside = (pb.sdf(to_obj(w.attached(tp, ap), tp)) < 0).nonzero()[:, 0]
        wt = take2(act, t, h)[:, None].expand(-1, hand_skin.shape[1]).reshape(-1)
        ti, ai, wt = take(tp, inside), take(ap, inside), take(wt, inside)
    depth = (-pb.sdf(to_obj(w.attached(ti, ai), ti))).clamp_min(0.0)
    return (wt * depth.pow(2)).sum() / (e - s)


def j2d(pb: JointProblem, w: Window):
    """Body joints projected onto the 2D keypoints."""
    from cari4d.joint import losses as L

    if pb.kp is None:
        return w.zero
    uv, valid, jidx = pb.kp
    cam = pb.camera
    return pb.timer("j2d", lambda: L.joints2d_loss(w.J[:, jidx], cam.fx, cam.fy, cam.cx, cam.cy,
                                                   uv[w.s:w.e], valid[w.s:w.e]))


def mask(pb: JointProblem, w: Window):
    """Projected object samples against the object mask (chamfer in ROI pixels)."""
    from cari4d.joint import losses as L

    mt = pb.mt
    if mt is None:
        return w.zero
    s, e = w.s, w.e

    def term():
        uvp = pb.camera.project(w.Q[:, : pb.cfg.n_mask_points])
        near = None
        if pb.nn is not None:
            if not w.nn_exact:
                pb.nn.track_mask(uvp, s, e)
            near = pb.nn.mask[s:e]
        return L.mask_chamfer_loss(uvp, mt.dt[s:e], mt.roi[s:e], mt.pixels[s:e], mt.pix_valid[s:e],
                                   mt.has_mask[s:e], mt.scale[s:e], mt.area[s:e], pb.mask_tol[s:e], nearest=near)

    return pb.timer("mask", term)


def pen(pb: JointProblem, w: Window):
    """Object samples inside the body proxy (last phase only); only the candidate samples are posed."""
    if not w.pen_on:
        return w.zero
    # scaled to a sum over pen_sum_points, so that fewer samples estimate the same surface integral
    pen_scale = pb.cfg.pen_sum_points / pb.cfg.n_pen_points
    return pb.timer("pen", lambda: pen_scale * pb.pairs.loss(_posed_at(w.R, w.tr, pb.P_pen), w.J, w.s, w.attached))


def acc_body(pb: JointProblem, w: Window):
    """Acceleration of the body joints."""
    from cari4d.joint import losses as L

    return pb.timer("acc_body", lambda: L.acceleration_loss(w.J))


def acc_object(pb: JointProblem, w: Window):
    """Acceleration of object surface points (of its translation alone for a symmetric object)."""
    from cari4d.joint import losses as L

    return pb.timer("acc_object", lambda: L.acceleration_loss(
        w.tr[:, None] if pb.symmetric else w.Q[:, : pb.cfg.n_acc_points]))


def transl_prior(pb: JointProblem, w: Window):
    """Object translations near their initial ones."""
    from cari4d.joint import losses as L

    return pb.timer("transl_prior", lambda: L.translation_prior(w.tr, pb.t0[w.s:w.e]))


def rot_prior(pb: JointProblem, w: Window):
    """Object rotations near their initial (tracked) ones."""
    from cari4d.joint import losses as L

    return pb.timer("rot_prior", lambda: L.rotation_prior(w.R, pb.R0[w.s:w.e]))


def body_prior(pb: JointProblem, w: Window):
    """Body joints near their initial (depth-aligned) positions."""
    from cari4d.joint import losses as L

    return L.translation_prior(w.J, pb.J0[w.s:w.e]) if pb.J0 is not None else w.zero


TERMS: tuple[tuple[str, Callable], ...] = (
    ("contact", contact), ("hand_pen", hand_pen), ("j2d", j2d), ("mask", mask), ("pen", pen),
    ("acc_body", acc_body), ("acc_object", acc_object), ("transl_prior", transl_prior),
    ("rot_prior", rot_prior), ("body_prior", body_prior),
)
