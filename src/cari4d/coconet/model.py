"""CoCoNet: render-and-compare refinement of human and object poses plus hand-contact prediction.

Per frame the network sees two branches, cropped around human + object (docs/method.md §4):

- observed: RGB with the background masked out (3), xyz from depth (3), human and object masks (2);
- rendered at the current poses: part-coloured RGB (3), xyz (3), human and object masks (2).

xyz maps are centred on the human translation and scaled by 2 / body diameter. The default
``fusion="late"`` (the shipped model) encodes each branch with one shared encoder and merges the
token maps at 1/8 resolution. ``fusion="early"`` instead stacks the two branches and their explicit
difference (observed minus rendered xyz where both see the human or object, signed mask
differences) into one 21-channel image that a single conv encoder reads, so a pose error shows up
directly as a thin band of +-1 mask pixels and an xyz offset (the trials: docs/coconet.md). The
token map then goes through spatio-temporal
blocks that mix information over space (within a frame) and time (across a window), blended by a
learnable factor a in [0, 1]. Mean-pooled MLP heads predict per frame: object delta rotation (6D),
object delta translation, per-bone body pose delta (6D), shape delta, body translation delta and
two hand-contact logits.

Encoders: ``cnn`` (default, compact, trained from scratch on CPU) or ``dinov2`` (frozen ViT-B/14
for RGB + ViT-S/14 for xyz/masks, for users with DINOv2 weights; see `build_encoder`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import torch
from torch import nn

IN_CHANNELS = 8  # rgb 3 + xyz 3 + human mask + object mask
DIFF_CHANNELS = 5  # observed - rendered: xyz (3), human mask, object mask
# A 4 cm offset is ~0.05 in the xyz unit (2 / body diameter); the gain brings it to the scale of
# the other channels and the clamp stops depth-edge outliers (metres off) from dominating.
DIFF_XYZ_GAIN = 10.0


@dataclass
class CoCoNetConfig:
    crop: int = 64  # input crop side (the reference uses 224; 64 keeps CPU training feasible)
    dim: int = 128  # token width after merging (reference: 512)
    heads: int = 4
    ffn: int = 256  # reference: 512
    blocks: int = 2
    encoder: Literal["cnn", "dinov2"] = "cnn"
    # Defaults = the shipped model's recipe. "early" (branches + difference, one encoder; cnn only)
    # and pool_norm=False made a per-frame translation probe learn, but the full multi-task
    # training with them did not beat this recipe on held-out data in our budget (docs/coconet.md).
    fusion: Literal["late", "early"] = "late"
    pool_norm: bool = True  # LayerNorm on the pooled tokens
    num_body_joints: int = 24  # P bones of the body model's body_pose
    num_shape: int = 10
    dropout: float = 0.0
    # Output scaling (reference, docs/method.md §4): rotation deltas are bounded, translations in
    # body-diameter units.
    obj_rot_scale: float = 0.349
    body_rot_scale: float = 0.349

    def to_dict(self) -> dict:
        return asdict(self)


def fuse_inputs(observed: torch.Tensor, rendered: torch.Tensor) -> torch.Tensor:
    """(..., 8, S, S) branches -> (..., 21, S, S): both branches and their explicit difference."""
    fg_o = observed[..., 6:8, :, :].amax(-3, keepdim=True) > 0.5
    fg_r = rendered[..., 6:8, :, :].amax(-3, keepdim=True) > 0.5
    dxyz = (observed[..., 3:6, :, :] - rendered[..., 3:6, :, :]) * (fg_o & fg_r)
    dxyz = (DIFF_XYZ_GAIN * dxyz).clamp(-1.0, 1.0)
    dmask = observed[..., 6:8, :, :] - rendered[..., 6:8, :, :]
    return torch.cat([observed, rendered, dxyz, dmask], -3)


class ConvEncoder(nn.Module):
    """(N, C_in, S, S) -> (N, C, S/8, S/8) token map."""

    def __init__(self, out_dim: int, in_channels: int = IN_CHANNELS):
        super().__init__()

        def block(cin, cout):
            return nn.Sequential(
                nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.GroupNorm(8, cout), nn.GELU(),
                nn.Conv2d(cout, cout, 3, padding=1), nn.GroupNorm(8, cout), nn.GELU(),
            )

        self.net = nn.Sequential(block(in_channels, 32), block(32, 64), block(64, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class DinoV2Encoder(nn.Module):
    """Frozen DINOv2 ViT-B/14 on RGB + ViT-S/14 (5-channel patch embedding) on xyz + masks.

    Built against the torch-hub interface of facebookresearch/dinov2 (``forward_features`` returns
    ``x_norm_patchtokens``); weights must already be in the user's torch hub cache. Not run here.
    """

    def __init__(self, out_dim: int):
        super().__init__()
        try:
            self.rgb = torch.hub.load("facebookresearch/dinov2", "dinov2_vitb14", trust_repo=True)
            self.geo = torch.hub.load("facebookresearch/dinov2", "dinov2_vits14", trust_repo=True)
        except Exception as exc:
            from cari4d.core.errors import BackendUnavailable

            raise BackendUnavailable("The 'dinov2' CoCoNet encoder needs the DINOv2 weights in the torch hub "
                                     f"cache ({type(exc).__name__}); use the default 'cnn' encoder.") from None
        for p in self.rgb.parameters():
            p.requires_grad_(False)
        old = self.geo.patch_embed.proj
        self.geo.patch_embed.proj = nn.Conv2d(5, old.out_channels, old.kernel_size, old.stride)
        self.proj = nn.Conv2d(768 + 384, out_dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, _, s, _ = x.shape
        g = s // 14
        rgb = self.rgb.forward_features(x[:, :3])["x_norm_patchtokens"]
        geo = self.geo.forward_features(x[:, 3:])["x_norm_patchtokens"]
        tokens = torch.cat([rgb, geo], -1).transpose(1, 2).reshape(n, -1, g, g)
        return self.proj(tokens)


def build_encoder(cfg: CoCoNetConfig) -> nn.Module:
    if cfg.fusion not in ("early", "late"):
        raise ValueError(f"unknown CoCoNet fusion {cfg.fusion!r}; choose 'early' or 'late'")
    if cfg.encoder == "cnn":
        return ConvEncoder(cfg.dim, 2 * IN_CHANNELS + DIFF_CHANNELS if cfg.fusion == "early" else IN_CHANNELS)
    if cfg.encoder == "dinov2":
        if cfg.fusion != "late":
            raise ValueError("the 'dinov2' CoCoNet encoder reads the branches separately; use fusion='late'")
        return DinoV2Encoder(cfg.dim)
    raise ValueError(f"unknown CoCoNet encoder {cfg.encoder!r}; choose 'cnn' or 'dinov2'")


class SpatioTemporalBlock(nn.Module):
    """F = (1 - a) F_spatial + a F_temporal, a = sigmoid(learnable)."""

    def __init__(self, dim: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.norm_s = nn.LayerNorm(dim)
        self.attn_s = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.norm_t = nn.LayerNorm(dim)
        self.attn_t = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.blend_logit = nn.Parameter(torch.zeros(()))
        self.norm_f = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn), nn.GELU(), nn.Linear(ffn, dim))

    @property
    def blend(self) -> torch.Tensor:
        return torch.sigmoid(self.blend_logit)

    def forward(self, x: torch.Tensor, frame_mask: torch.Tensor | None = None) -> torch.Tensor:
        """x: (B, T, N, D) tokens; frame_mask: (B, T) bool, True = padding frame to ignore."""
        b, t, n, d = x.shape
        xs = self.norm_s(x).reshape(b * t, n, d)
        fs = self.attn_s(xs, xs, xs, need_weights=False)[0].reshape(b, t, n, d)
        xt = self.norm_t(x).permute(0, 2, 1, 3).reshape(b * n, t, d)
        pad = None if frame_mask is None else frame_mask[:, None, :].expand(b, n, t).reshape(b * n, t)
        ft = self.attn_t(xt, xt, xt, key_padding_mask=pad, need_weights=False)[0]
        ft = ft.reshape(b, n, t, d).permute(0, 2, 1, 3)
        a = self.blend
        x = x + (1 - a) * fs + a * ft
        return x + self.ffn(self.norm_f(x))


def _head(dim: int, out: int) -> nn.Sequential:
    head = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, out))
    # Start at "no correction": the network first learns to leave good initialisations alone.
    nn.init.zeros_(head[-1].weight)
    nn.init.zeros_(head[-1].bias)
    return head


class CoCoNet(nn.Module):
    def __init__(self, cfg: CoCoNetConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or CoCoNetConfig()
        self.encoder = build_encoder(cfg)
        tokens = (cfg.crop // 8) ** 2 if cfg.encoder == "cnn" else (cfg.crop // 14) ** 2
        self.pos = nn.Parameter(torch.zeros(1, 1, tokens, cfg.dim))
        merge_in = cfg.dim if cfg.fusion == "early" else 2 * cfg.dim
        self.merge = nn.Sequential(nn.Conv2d(merge_in, cfg.dim, 1), nn.GELU(), nn.Conv2d(cfg.dim, cfg.dim, 3, padding=1))
        self.blocks = nn.ModuleList(SpatioTemporalBlock(cfg.dim, cfg.heads, cfg.ffn, cfg.dropout) for _ in range(cfg.blocks))
        self.norm = nn.LayerNorm(cfg.dim) if cfg.pool_norm else nn.Identity()
        self.heads = nn.ModuleDict({
            "obj_rot6d": _head(cfg.dim, 6),
            "obj_transl": _head(cfg.dim, 3),
            "body_rot6d": _head(cfg.dim, 6 * cfg.num_body_joints),
            "shape": _head(cfg.dim, cfg.num_shape),
            "body_transl": _head(cfg.dim, 3),
            "contact_logits": _head(cfg.dim, 2),
        })

    def forward(self, observed: torch.Tensor, rendered: torch.Tensor,
                frame_mask: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """observed, rendered: (B, T, 8, S, S); frame_mask (B, T) True = padding.

        Returns per frame: obj_rot6d (B,T,6) as a delta from identity, obj_transl (B,T,3) in units of
        half the body diameter, body_rot6d (B,T,P,6), shape (B,T,S'), body_transl (B,T,3) (same unit
        as obj_transl), contact_logits (B,T,2).
        """
        b, t = observed.shape[:2]
        x = self.merge(self._features(observed, rendered))  # (B*T, D, h, w)
        x = x.flatten(2).transpose(1, 2).reshape(b, t, -1, self.cfg.dim) + self.pos
        for blk in self.blocks:
            x = blk(x, frame_mask)
        pooled = self.norm(x.mean(2))  # (B, T, D)
        out = {k: h(pooled) for k, h in self.heads.items()}
        identity6d = pooled.new_tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
        out["obj_rot6d"] = identity6d + self.cfg.obj_rot_scale * out["obj_rot6d"]
        out["body_rot6d"] = identity6d + self.cfg.body_rot_scale * out["body_rot6d"].reshape(b, t, -1, 6)
        return out

    def _features(self, observed: torch.Tensor, rendered: torch.Tensor) -> torch.Tensor:
        if self.cfg.fusion == "early":
            return self.encoder(fuse_inputs(observed, rendered).flatten(0, 1))
        n = observed.shape[0] * observed.shape[1]
        feats = self.encoder(torch.cat([observed, rendered], 0).flatten(0, 1))  # shared encoder, one pass
        return torch.cat(feats.split(n, 0), 1)


def rot6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3); the 6 numbers are the first two columns (Zhou et al.), via roma."""
    import roma

    return roma.special_gramschmidt(x.reshape(*x.shape[:-1], 2, 3).transpose(-1, -2))


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6), the inverse of `rot6d_to_matrix` on rotations."""
    return R[..., :, :2].transpose(-1, -2).reshape(*R.shape[:-2], 6)
