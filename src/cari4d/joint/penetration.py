"""The penetration term's body proxy (docs/method.md §5): a union of tapered capsules ("round
cones") around the bone segments between joints, whose radii are fitted once to the rest mesh
(`fit_capsules`), so that the SDF follows the body from its joints alone; and the sparse
(object sample, primitive) candidate pairs the term evaluates (`PenetrationPairs`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cari4d.geometry.gather import take, take2


@dataclass
class CapsuleProxy:
    """Union of tapered capsules between joints: segment k goes from joint ``start[k]`` to joint
    ``end[k]`` with radius ``r0[k]`` at the start and ``r1[k]`` at the end (metres).

    Fitted once on the rest mesh (`fit_capsules`); evaluated on posed joints (T, J, 3).
    """

    start: np.ndarray  # (K,) int
    end: np.ndarray  # (K,) int
    r0: np.ndarray  # (K,) float
    r1: np.ndarray  # (K,) float
    fit_rmse: float = 0.0  # metres, RMS of the proxy SDF at the rest-mesh vertices

    @property
    def num_segments(self) -> int:
        return int(len(self.start))


def segment_sdf(points: torch.Tensor, a: torch.Tensor, b: torch.Tensor, r0: torch.Tensor,
                r1: torch.Tensor) -> torch.Tensor:
    """Approximate signed distance (m) of points to tapered capsules, element-wise.

    points, a, b (..., 3); r0, r1 (...). The distance to the segment minus the radius interpolated
    at the closest point; exact for equal radii, a close approximation for gentle tapers.
    """
    ab, pa = b - a, points - a
    s = (_dot3(pa, ab) / _dot3(ab, ab).clamp(min=1e-12)).clamp(0.0, 1.0)
    e = pa - s[..., None] * ab  # from the closest point of the segment
    return _dot3(e, e).clamp(min=1e-12).sqrt() - (r0 + s * (r1 - r0))


def _dot3(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Dot product over a last axis of 3, written out: ~30 % faster than a sum over it on CPUs."""
    return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1] + u[..., 2] * v[..., 2]


def capsule_sdf(points: torch.Tensor, joints: torch.Tensor, proxy: CapsuleProxy) -> torch.Tensor:
    """Dense proxy SDF of the body (union = min over capsules): points (B, N, 3), joints (B, J, 3)
    -> (B, N). Memory O(B N K); use `PenetrationPairs` inside the optimisation loop."""
    dev, dt = points.device, points.dtype
    st, en = torch.as_tensor(proxy.start, device=dev), torch.as_tensor(proxy.end, device=dev)
    r0 = torch.as_tensor(proxy.r0, device=dev, dtype=dt)
    r1 = torch.as_tensor(proxy.r1, device=dev, dtype=dt)
    a, b = joints[:, st][:, None], joints[:, en][:, None]  # (B, 1, K, 3)
    return segment_sdf(points[:, :, None], a, b, r0, r1).amin(-1)


def skeleton_segments(rest_joints: np.ndarray, parents, exclude=()) -> tuple[np.ndarray, np.ndarray]:
    """Bone segments (parent -> child) with non-zero rest length, skipping joints in ``exclude``.

    rest_joints (J, 3); parents (J,) int, -1 for roots. Returns (start (K,), end (K,)).
    """
    parents = np.asarray(parents)
    ex = set(int(j) for j in exclude)
    child = np.arange(len(parents))
    keep = (parents >= 0)
    keep &= np.array([c not in ex and int(p) not in ex for c, p in zip(child, parents)])
    length = np.linalg.norm(rest_joints[child] - rest_joints[parents.clip(0)], axis=-1)
    keep &= length > 1e-3
    return parents[keep].astype(np.int64), child[keep].astype(np.int64)


def fit_capsules(rest_vertices: np.ndarray, rest_joints: np.ndarray, start: np.ndarray, end: np.ndarray,
                 vertex_mask: np.ndarray | None = None, min_radius: float = 0.004,
                 radius_scale: float = 1.0, inscribe_quantile: float | None = None) -> CapsuleProxy:
    """Fit per-segment start/end radii to the rest mesh by least squares.

    rest_vertices (V, 3), rest_joints (J, 3), segments start/end (K,). Each vertex (where
    ``vertex_mask``, default all) is assigned to its nearest segment; on each segment the vertex
    distances d are fitted as r0 (1 - s) + r1 s in the projection parameter s. With
    ``inscribe_quantile`` q the fit is lowered until only a fraction q of the segment's vertices
    lies inside the capsule (an inner approximation that never claims free space near the body,
    e.g. q = 0.05). ``radius_scale`` grows (> 1) or shrinks the radii. Returns the proxy with its
    RMS SDF at the vertices.
    """
    v = torch.as_tensor(rest_vertices, dtype=torch.float64)
    if vertex_mask is not None:
        v = v[torch.as_tensor(vertex_mask, dtype=torch.bool)]
    j = torch.as_tensor(rest_joints, dtype=torch.float64)
    a, b = j[start], j[end]  # (K, 3)
    K = len(start)
    best_d = torch.full((len(v),), float("inf"), dtype=torch.float64)
    best_k = torch.zeros(len(v), dtype=torch.long)
    best_s = torch.zeros(len(v), dtype=torch.float64)
    for c in range(0, len(v), 2048):  # chunks bound the (chunk, K) memory
        p = v[c : c + 2048, None]
        ab = b - a
        s = (((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp(min=1e-12)).clamp(0, 1)
        d = (p - (a + s[..., None] * ab)).norm(dim=-1)  # (n, K)
        dmin, k = d.min(-1)
        best_d[c : c + 2048], best_k[c : c + 2048] = dmin, k
        best_s[c : c + 2048] = s.gather(1, k[:, None])[:, 0]
    r0 = np.full(K, min_radius)
    r1 = np.full(K, min_radius)
    for k in range(K):  # K ~ 100 tiny least-squares problems
        sel = best_k == k
        if int(sel.sum()) < 2:
            continue
        s, d = best_s[sel].numpy(), best_d[sel].numpy()
        A = np.stack([1.0 - s, s], -1)
        if np.ptp(s) < 0.2:  # vertices only near one end: a sphere is all the data supports
            r0[k] = r1[k] = d.mean()
        else:
            sol, *_ = np.linalg.lstsq(A, d, rcond=None)
            r0[k], r1[k] = sol
        if inscribe_quantile is not None:
            shift = np.quantile(d - (r0[k] * (1.0 - s) + r1[k] * s), inscribe_quantile)
            r0[k], r1[k] = r0[k] + shift, r1[k] + shift
    r0 = np.maximum(r0 * radius_scale, min_radius)
    r1 = np.maximum(r1 * radius_scale, min_radius)
    proxy = CapsuleProxy(np.asarray(start), np.asarray(end), r0, r1)
    sdf = capsule_sdf(v[None].float(), j[None].float(), proxy)[0]
    proxy.fit_rmse = float(sdf.pow(2).mean().sqrt())
    return proxy


def _dense_unique(t: torch.Tensor, i: torch.Tensor, T: int, n: int):
    """Unique (t, i) pairs of indices t < T, i < n, in (t, i) order, through a (T n) table:
    returns (unique t, unique i, index of each input pair into the unique list)."""
    key = t * n + i
    mark = torch.zeros(T * n, dtype=torch.long, device=t.device)
    mark[key] = 1
    rank = torch.cumsum(mark, 0) - 1
    u = mark.nonzero()[:, 0]
    return u // n, u % n, rank[key]


class PenetrationPairs:
    """Sparse (frame, object point, primitive) candidates for the penetration term.

    Evaluating every object point against every primitive in every step costs O(T N K); only pairs
    closer than ``margin`` matter, and poses move by millimetres per Adam step, so the candidate
    set is recomputed (without gradients) every few steps and the loss evaluated on it.

    The object is rigid, so the search runs in the object frame, where the surface samples are
    fixed and grouped once into voxel clusters: primitives are moved into the object frame, tested
    against the object's box, then against the clusters' bounding spheres, and only the surviving
    (frame, primitive, cluster) triples are evaluated point by point. Of the pairs closer than the
    margin, those more than ``slack`` farther than the point's nearest primitive are dropped
    (the loss takes the minimum over primitives; None keeps all).

    Primitives whose start index is >= ``n_joints`` are attached points (spheres) whose positions
    are not in the window's joint tensor: `loss` then gets them from its ``attached`` function.
    Candidates are kept sorted by frame, so a window's candidates are contiguous slices.
    """

    def __init__(self, proxy: CapsuleProxy, margin: float = 0.05, chunk: int = 2_000_000,
                 clearance: float = 0.0, slack: float | None = None, n_joints: int | None = None):
        self.proxy = proxy
        self.margin = margin + clearance
        self.clearance = clearance
        self.slack = slack
        self.chunk = chunk
        self.n_joints = n_joints
        self._clusters = None
        self._prim = None
        self.num_pairs = 0
        self.pt_t = None

    def _prims(self, dev, dt):
        """The proxy's arrays as tensors (start, end, r0, r1), converted once."""
        if self._prim is None or self._prim[2].device != dev or self._prim[2].dtype != dt:
            p = self.proxy
            self._prim = (torch.as_tensor(p.start, device=dev), torch.as_tensor(p.end, device=dev),
                          torch.as_tensor(p.r0, device=dev, dtype=dt), torch.as_tensor(p.r1, device=dev, dtype=dt))
        return self._prim

    def _cluster(self, P: torch.Tensor):
        """Voxel clusters of the object-frame samples P (N, 3): centres (C, 3), radii (C,),
        members (C, M) padded with -1. Cached for the same tensor."""
        if self._clusters is not None and self._clusters[0] is P:
            return self._clusters[1:]
        ext = (P.amax(0) - P.amin(0)).max().clamp(min=1e-6)
        cell = torch.floor((P - P.amin(0)) / (ext / 6.0)).long()
        _, inv, cnt = torch.unique(cell, dim=0, return_inverse=True, return_counts=True)
        C, M = len(cnt), int(cnt.max())
        order = torch.argsort(inv, stable=True)
        start = torch.cumsum(cnt, 0) - cnt
        rank = torch.arange(len(P), device=P.device) - start[inv[order]]
        members = torch.full((C, M), -1, dtype=torch.long, device=P.device)
        members[inv[order], rank] = order
        centre = torch.zeros(C, 3, dtype=P.dtype, device=P.device).index_add_(0, inv, P) / cnt[:, None]
        rad = torch.zeros(C, dtype=P.dtype, device=P.device).scatter_reduce(
            0, inv, (P - centre[inv]).norm(dim=-1), "amax", include_self=False)
        self._clusters = (P, centre, rad, members)
        return centre, rad, members

    @torch.no_grad()
    def refresh(self, P: torch.Tensor, R: torch.Tensor, tr: torch.Tensor, joints: torch.Tensor) -> int:
        """Recompute the candidates. P (N, 3) object-frame samples, posed by R (T, 3, 3) and
        tr (T, 3) (world = R p + t); joints (T, J, 3) including any attached points.
        Returns the number of candidate pairs."""
        dev, dt = P.device, P.dtype
        p = self.proxy
        st, en, r0, r1 = self._prims(dev, dt)
        loc = lambda x: torch.einsum("tji,tkj->tki", R, x - tr[:, None])  # noqa: E731  R^T (x - t)
        a, b = loc(joints[:, st]), loc(joints[:, en])  # (T, K, 3) object frame
        reach = torch.maximum(r0, r1) + self.margin
        # 1: primitive bounding boxes against the object's box, in the object frame.
        lo = torch.minimum(a, b) - reach[:, None]
        hi = torch.maximum(a, b) + reach[:, None]
        hit = ((lo <= P.amax(0)) & (hi >= P.amin(0))).all(-1)  # (T, K)
        tk = hit.nonzero()
        t, k = tk[:, 0], tk[:, 1]
        # 2: primitive against the clusters' bounding spheres.
        centre, rad, members = self._cluster(P)
        at, bt = a[t, k][:, None], b[t, k][:, None]
        d = segment_sdf(centre[None], at, bt, r0[k][:, None], r1[k][:, None])  # (n, C)
        i, c = (d - rad[None] < self.margin).nonzero(as_tuple=True)
        t, k = t[i], k[i]
        # 3: exact proxy distances of the surviving clusters' points, in chunks.
        ts, ns, ks, ds = [], [], [], []
        step = max(1, self.chunk // members.shape[1])
        for q in range(0, len(t), step):
            tq, kq, mq = t[q : q + step], k[q : q + step], members[c[q : q + step]]  # (n, M)
            sdf = segment_sdf(P[mq.clamp(min=0)], a[tq, kq][:, None], b[tq, kq][:, None],
                              r0[kq][:, None], r1[kq][:, None])
            j, m = ((sdf < self.margin) & (mq >= 0)).nonzero(as_tuple=True)
            ts.append(tq[j]), ns.append(mq[j, m]), ks.append(kq[j]), ds.append(sdf[j, m])
        cat = lambda xs, d=torch.long: torch.cat(xs) if xs else torch.zeros(0, dtype=d, device=dev)  # noqa: E731
        t, n, k, sd = cat(ts), cat(ns), cat(ks), cat(ds, dt)  # ordered by frame (nonzero is row-major)
        T, N, K = R.shape[0], len(P), len(p.start)
        if self.slack is not None and len(t):
            nearest = torch.full((T * N,), float("inf"), device=dev, dtype=dt)
            nearest = nearest.scatter_reduce(0, t * N + n, sd, "amin", include_self=False)
            keep = sd <= nearest[t * N + n] + self.slack
            t, n, k = t[keep], n[keep], k[keep]
        # Unique (frame, point) and (frame, primitive) by marking dense tables: no sort needed.
        self.pt_t, self.pt_n, self.pair_p = _dense_unique(t, n, T, N)
        self.pr_t, self.pr_k, self.pair_q = _dense_unique(t, k, T, K)
        self.pair_t, self.pair_k = t, k
        self.pair_r0, self.pair_r1 = r0[k], r1[k]  # constant until the next refresh: sliced per window
        self.num_pairs = int(len(t))
        return self.num_pairs

    def loss(self, points, joints: torch.Tensor, frame0: int, attached=None) -> torch.Tensor:
        """Penetration (m^2): per frame the sum over object points of ReLU(clearance - sdf)^2,
        where sdf is the min over candidate primitives; averaged over the window. A small clearance
        makes up for the proxy's shortfall between its spheres.

        points: (B, N, 3) posed samples of window frames frame0 .. frame0 + B - 1, or a function
        (t (M,) window frame, n (M,) sample index) -> (M, 3) that poses only the needed samples;
        joints (B, J, 3) of the window; attached: function (t, a) -> (M, 3) positions of attached
        points a (primitive index - ``n_joints``), needed when the proxy has them and ``joints``
        does not contain them.
        """
        if self.pt_t is None:
            raise RuntimeError("PenetrationPairs.refresh must be called before loss")
        B = joints.shape[0]
        dev, dt = joints.device, joints.dtype
        sl = lambda x: (int(torch.searchsorted(x, frame0)), int(torch.searchsorted(x, frame0 + B)))  # noqa: E731
        pa, pb = sl(self.pt_t)
        qa, qb = sl(self.pr_t)
        ca, cb = sl(self.pair_t)
        if cb == ca:
            return joints.sum() * 0.0
        pt_t, pt_n = self.pt_t[pa:pb] - frame0, self.pt_n[pa:pb]
        pr_t, pr_k = self.pr_t[qa:qb] - frame0, self.pr_k[qa:qb]
        pp, pq = self.pair_p[ca:cb] - pa, self.pair_q[ca:cb] - qa
        r0, r1 = self.pair_r0[ca:cb], self.pair_r1[ca:cb]
        # Where primitives overlap a point is only as deep as in its shallowest one, so only each
        # penetrating point's nearest primitive has a gradient (as through the min): all candidate
        # pairs are evaluated without autograd, and only those pairs again with it.
        with torch.no_grad():
            X = points(pt_t, pt_n) if callable(points) else take2(points, pt_t, pt_n)
            A, Bn = self._endpoints(pr_t, pr_k, joints, attached)
            sdf = segment_sdf(take(X, pp), take(A, pq), take(Bn, pq), r0, r1)
            per_point = torch.full((pb - pa,), float("inf"), device=dev, dtype=dt)
            per_point = per_point.scatter_reduce(0, pp, sdf, "amin", include_self=False)
            hit = ((sdf == take(per_point, pp)) & (sdf < self.clearance)).nonzero()[:, 0]
            # one pair per point where two primitives tie
            first = torch.full((pb - pa,), len(sdf), device=dev, dtype=torch.long)
            first = first.scatter_reduce(0, take(pp, hit), hit, "amin")
            sel = first[first < len(sdf)]
            ps, qs = take(pp, sel), take(pq, sel)
            tp, np_, tq, kq = take(pt_t, ps), take(pt_n, ps), take(pr_t, qs), take(pr_k, qs)
        if len(sel) == 0:
            return joints.sum() * 0.0
        Xs = points(tp, np_) if callable(points) else take2(points, tp, np_)
        As, Bs = self._endpoints(tq, kq, joints, attached)
        depth = torch.relu(self.clearance - segment_sdf(Xs, As, Bs, take(r0, sel), take(r1, sel)))
        return depth.pow(2).sum() / B

    def _endpoints(self, t, k, joints, attached):
        """Both ends (n, 3) of primitives k (n,) in window frames t (n,): capsule ends from the
        window's joints, attached spheres (start = end) from ``attached`` when given."""
        st_all, en_all, _, _ = self._prims(joints.device, joints.dtype)
        st, en = take(st_all, k), take(en_all, k)
        att = (st >= self.n_joints) if (self.n_joints is not None and attached is not None) else None
        if att is None or not bool(att.any()):
            return take2(joints, t, st), take2(joints, t, en)
        ci, ai = (~att).nonzero()[:, 0], att.nonzero()[:, 0]
        tc, ta = take(t, ci), take(t, ai)
        sph = attached(ta, take(st, ai) - self.n_joints)
        A = joints.new_zeros(len(st), 3).index_copy(0, ci, take2(joints, tc, take(st, ci))).index_copy(0, ai, sph)
        Bn = joints.new_zeros(len(st), 3).index_copy(0, ci, take2(joints, tc, take(en, ci))).index_copy(0, ai, sph)
        return A, Bn
