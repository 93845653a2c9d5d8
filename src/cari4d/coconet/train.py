"""CoCoNet training on synthetic sequences: `cari4d train`.

Resumable: ``OUT/checkpoint.pt`` holds model, optimiser, step and the loss curve and is rewritten
atomically every ``save_every`` steps; rerunning the command continues from it. Samples built
from the sequences are cached in ``OUT/samples.npz``.
"""

from __future__ import annotations

import io
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from cari4d.coconet.data import DataConfig
from cari4d.coconet.model import CoCoNetConfig
from cari4d.core.files import atomic_write_bytes


@dataclass
class LossWeights:
    """docs/method.md §4 (reference): rotation 0.8, body joints 2, body translation 1, shape 0.1, contact 0.1.

    Contact is 1.0 here: with 0.1 and a few hundred CPU steps the contact head stayed at chance
    (held-out F1 0.75 vs 0.90 with 1.0, docs/coconet.md). With normalised pose terms
    (`target_scales`) 2.0 was tried (held-out contact F1 0.74, docs/coconet.md)."""

    obj_rot6d: float = 0.8
    obj_transl: float = 1.0
    body_rot6d: float = 2.0
    body_transl: float = 1.0
    shape: float = 0.1
    contacts: float = 1.0
    # Smooth-L1 transition, in units of each target's scale (`target_scales`); 0 = plain L1 (the
    # reference's and the shipped model's). Plain L1 learnt a per-frame translation probe slower
    # than a quadratic loss at equal steps (held-out correlation 0.49 / 0.29 vs 0.61 / 0.71,
    # docs/coconet.md); beyond one target scale smooth L1 is L1 again.
    huber: float = 0.0


def _shipped_data() -> DataConfig:
    """The shipped model's samples: 16-frame windows every 8 frames, 3 draws each (docs/coconet.md)."""
    return DataConfig(window=16, stride=8, draws=3)


@dataclass
class TrainConfig:
    """The defaults are the shipped model's recipe (m5, `cari4d train`; docs/coconet.md)."""

    steps: int = 1200
    batch: int = 4  # windows (clips) per step
    # Frames per training clip (None: whole windows). The pose error is mostly one offset per
    # window, so a batch of 4 whole windows holds only 4 independent errors; 16 clips of 4 frames
    # cost the same and hold 16 (tried, docs/coconet.md; the shipped model uses whole windows).
    clip: int | None = None
    lr: float = 1e-3  # reference 1e-4 with batch 16 on 8 GPUs; a short from-scratch CPU run wants more
    weight_decay: float = 1e-4
    warmup: int = 50  # reference 200
    # divide each L1 term by the target's mean size (`target_scales`); the shipped m5 recipe; m3/m4
    # ran without it
    normalise_targets: bool = True
    # Steps trained on the pose terms alone before the contact loss joins: the contact BCE is easy
    # to fit and otherwise dominates the trunk's gradient (docs/coconet.md).
    pose_first: int = 0
    save_every: int = 100
    seed: int = 0
    val_fraction: float = 0.1
    weights: LossWeights = field(default_factory=LossWeights)
    model: CoCoNetConfig = field(default_factory=CoCoNetConfig)
    data: DataConfig = field(default_factory=_shipped_data)


TARGETS = ("obj_rot6d", "obj_transl", "body_rot6d", "body_transl", "contacts")
POSE_TARGETS = TARGETS[:-1]
_IDENTITY6D = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])


def target_scales(data: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean absolute size of each pose target (6D deltas measured from the identity).

    Dividing the L1 terms by these puts every term near 1 at "no correction": raw, a 4 cm
    translation error is ~0.05 in its unit and the trunk's gradient came almost only from the
    contact BCE (~0.6), which is one reason the pose heads of the first models learnt nothing."""
    out = {}
    for k in POSE_TARGETS:
        v = data[k].astype(np.float64)
        out[k] = float(np.abs(v - _IDENTITY6D if k.endswith("rot6d") else v).mean()) or 1.0
    return out


def losses(pred: dict, batch: dict, w: LossWeights, scales: dict[str, float] | None = None) -> dict:
    """Weighted loss terms: L1 on the pose deltas (targets already symmetry-resolved; divided by
    ``scales`` when given, see `target_scales`), BCE on contacts."""
    import torch.nn.functional as F

    scales = scales or {}
    terms = {}
    for k in POSE_TARGETS:
        r = (pred[k] - batch[k]) / scales.get(k, 1.0)
        terms[k] = getattr(w, k) * (F.smooth_l1_loss(r, r.new_zeros(()).expand_as(r), beta=w.huber) if w.huber > 0
                                    else r.abs().mean())
    terms["contacts"] = w.contacts * F.binary_cross_entropy_with_logits(pred["contact_logits"], batch["contacts"])
    return terms


def load_samples(paths: list[Path | None], first: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Concatenated sample files; ``first`` (already loaded samples) stands for each None entry."""
    parts = [first if p is None else dict(np.load(p)) for p in paths]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def build_dataset(seq_dirs: list[Path], out: Path, cfg: DataConfig, body_model, console) -> dict[str, np.ndarray]:
    """Samples of every sequence, each cached as OUT/samples/<name>.npz."""
    from cari4d.coconet.data import build_samples

    files = []
    for seq in seq_dirs:
        f = out / "samples" / f"{seq.name}.npz"
        if not f.is_file():
            t0 = time.perf_counter()
            s = build_samples(seq, body_model, cfg)
            buf = io.BytesIO()
            np.savez(buf, **s)
            atomic_write_bytes(f, buf.getvalue())
            console.print(f"samples from {seq.name}: {len(s['observed'])} windows in {time.perf_counter() - t0:.0f} s")
        files.append(f)
    return load_samples(files)


def _batch(data, idx, torch, clip: int | None = None, rng=None):
    """Windows ``idx``; with ``clip``, a random run of ``clip`` frames from each."""
    keys = ("observed", "rendered", *TARGETS)
    if not clip or clip >= data["observed"].shape[1]:
        return {k: torch.from_numpy(data[k][idx].astype(np.float32)) for k in keys}
    starts = rng.integers(0, data["observed"].shape[1] - clip + 1, len(idx))
    return {k: torch.from_numpy(np.stack([data[k][i, s:s + clip] for i, s in zip(idx, starts)]).astype(np.float32))
            for k in keys}


def train(data: dict[str, np.ndarray], out: Path, cfg: TrainConfig, console=None, resume: bool = True) -> dict:
    """Train on prepared samples; returns the curve ({"step", "train", "val", "terms"})."""
    import torch

    from cari4d.coconet.model import CoCoNet

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    N = len(data["observed"])
    order = rng.permutation(N)
    n_val = max(1, int(round(N * cfg.val_fraction))) if N > 1 and cfg.val_fraction > 0 else 0
    val_idx, train_idx = order[:n_val], order[n_val:]
    mcfg = CoCoNetConfig(**{**asdict(cfg.model), "num_body_joints": int(data["body_rot6d"].shape[2]),
                            "crop": int(data["observed"].shape[-1])})
    model = CoCoNet(mcfg)
    scales = target_scales({k: data[k][train_idx] for k in POSE_TARGETS}) if cfg.normalise_targets else None
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ckpt_path = out / "checkpoint.pt"
    curve = {"step": [], "train": [], "val": [], "val_step": [], "terms": {}}
    step = 0
    if resume and ckpt_path.is_file():
        ckpt = torch.load(ckpt_path, weights_only=True)
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        step, curve = ckpt["step"], ckpt["curve"]
        if console:
            console.print(f"resuming from step {step}")

    def lr_at(s):
        if s < cfg.warmup:
            return cfg.lr * (s + 1) / cfg.warmup
        return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, (s - cfg.warmup) / max(1, cfg.steps - cfg.warmup))))

    def save():
        buf = io.BytesIO()
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step, "curve": curve,
                    "config": mcfg.to_dict(), "train_config": asdict(cfg), "target_scales": scales}, buf)
        atomic_write_bytes(ckpt_path, buf.getvalue())

    def validate() -> float:
        model.eval()
        with torch.no_grad():
            tot = 0.0
            for i in range(0, len(val_idx), cfg.batch):
                b = _batch(data, val_idx[i:i + cfg.batch], torch)
                tot += float(sum(losses(model(b["observed"], b["rendered"]), b, cfg.weights, scales).values())) * len(b["observed"])
        model.train()
        return tot / max(1, len(val_idx))

    from rich.progress import Progress

    model.train()
    with Progress(transient=True) as prog:
        task = prog.add_task("training", total=cfg.steps, completed=step)
        while step < cfg.steps:
            b = _batch(data, rng.choice(train_idx, size=min(cfg.batch, len(train_idx)), replace=False), torch,
                       cfg.clip, rng)
            for g in opt.param_groups:
                g["lr"] = lr_at(step)
            w = cfg.weights if step >= cfg.pose_first else replace(cfg.weights, contacts=0.0)
            terms = losses(model(b["observed"], b["rendered"]), b, w, scales)
            loss = sum(terms.values())
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            step += 1
            curve["step"].append(step)
            curve["train"].append(float(loss.detach()))
            for k, v in terms.items():
                curve["terms"].setdefault(k, []).append(float(v.detach()))
            if step % cfg.save_every == 0 or step == cfg.steps:
                if n_val:
                    curve["val"].append(validate())
                    curve["val_step"].append(step)
                save()
            prog.update(task, completed=step)
    atomic_write_bytes(out / "curve.json", json.dumps(curve).encode())
    return curve


def export_checkpoint(ckpt_path: Path, dest: Path) -> Path:
    """A small inference checkpoint (model weights as float16 + config) for shipping in the package."""
    import torch

    ckpt = torch.load(ckpt_path, weights_only=True)
    small = {"model": {k: v.half() if v.is_floating_point() else v for k, v in ckpt["model"].items()},
             "config": ckpt["config"], "step": ckpt["step"], "train_config": ckpt.get("train_config")}
    buf = io.BytesIO()
    torch.save(small, buf)
    atomic_write_bytes(dest, buf.getvalue())
    return dest
