"""Nearest-neighbour searches of the contact and mask terms of the joint optimisation."""

from __future__ import annotations


class NearestState:
    """Nearest-neighbour searches of the contact and mask terms, the largest forward cost of a
    step before (docs: speed).

    Contact: each hand point's nearest object sample, searched exactly in every step but in the
    object frame, where the samples are fixed (the hand points are moved instead of posing all
    samples of every frame). Mask: each mask pixel's nearest projected sample, exact over all
    frames every few steps (`refresh`) and one greedy hop per step on a k-NN graph of the samples
    in between (`track_mask`): the projections move by a fraction of their spacing per step.
    """

    def __init__(self, cfg, T, P_contact, P_mask, mask_targets):
        import torch

        from cari4d.joint import losses as L

        self.P_contact, self.P_mask, self.mt = P_contact, P_mask, mask_targets
        self.P_contact_sq = P_contact.pow(2).sum(-1)
        self.tree = None
        if P_contact.device.type == "cpu":  # a K = 3 matmul over every (point, sample) is slow on CPUs
            from scipy.spatial import cKDTree

            self.tree = cKDTree(P_contact.detach().double().numpy())
        self.hops = cfg.nn_hops
        self.g_mask = L.knn_graph(P_mask, cfg.nn_graph_k) if mask_targets is not None else None
        n_pix = mask_targets.pixels.shape[1] if mask_targets is not None else 0
        self.mask = torch.zeros(T, n_pix, dtype=torch.long, device=P_contact.device)

    def contact_nearest(self, hand, R, tr, active):
        """(B, 2, P) nearest contact sample of each hand point (0 where the hand is inactive)."""
        import torch

        with torch.no_grad():
            near = torch.zeros(hand.shape[:3], dtype=torch.long, device=hand.device)
            t, h = (active > 0).nonzero(as_tuple=True)
            if len(t):
                x = torch.einsum("nji,npj->npi", R[t], hand[t, h] - tr[t, None])  # R^T (x - t)
                if self.tree is not None:
                    _, idx = self.tree.query(x.reshape(-1, 3).double().numpy())
                    near[t, h] = torch.as_tensor(idx, dtype=torch.long).reshape(x.shape[:2])
                else:
                    d = torch.matmul(x, -2.0 * self.P_contact.T).add_(self.P_contact_sq)
                    near[t, h] = d.min(-1).indices
            return near

    def refresh(self, R, tr, camera, chunk: int = 64):
        """Exact mask search over all frames with object poses R (T, 3, 3), tr (T, 3)."""
        from cari4d.joint import losses as L

        if self.mt is None:
            return
        for a in range(0, R.shape[0], chunk):  # bounds the (frames, pixels, samples) memory
            b = min(a + chunk, R.shape[0])
            uv = camera.project((R[a:b] @ self.P_mask.T).transpose(1, 2) + tr[a:b, None])
            self.mask[a:b] = L.nearest_index(self.mt.pixels[a:b], uv)

    def track_mask(self, uv, s, e):
        from cari4d.joint import losses as L

        self.mask[s:e] = L.track_nearest(self.mt.pixels[s:e], uv.detach(), self.mask[s:e], self.g_mask, self.hops)
