"""`cari4d train`: the CoCoNet training data (generated sequences, real initialisations) and the
training run of `cari4d.coconet.train`, with the shipped recipe's settings (docs/coconet.md).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Literal

from cari4d.coconet.train import TrainConfig, build_dataset, export_checkpoint, load_samples, train


def default_training_sequences(root: Path, count: int = 8, frames: int = 64, first_seed: int = 100,
                               console=None) -> list[Path]:
    """Synthetic training sequences with seeds disjoint from synth-bench (generated when missing)."""
    from cari4d.synth import generate_sequence

    seqs = []
    for i in range(count):
        seq = root / f"train_{first_seed + i:04d}"
        if not (seq / "gt" / "gt.npz").is_file():
            if console:
                console.print(f"generating training sequence {seq.name}")
            generate_sequence(seq, frames=frames, seed=first_seed + i, width=320, height=240)
        seqs.append(seq)
    return seqs


def train_cli(out: Path, data: Path | None = None, steps: int | None = None, resume: bool = True,
              align_depth: bool = True, init: Literal["real", "perturbed", "mix"] = "real",
              normalise_targets: bool | None = None) -> None:
    """``init``: where the training inputs' initial poses come from -- ``"real"`` (the shipped model):
    the pipeline's own initialisation stages run on synthetic sequences generated, depth-aligned and
    initialised under OUT/real_init (`cari4d.apps.real_init`, cached); ``"perturbed"``: ground
    truth perturbed by `PerturbConfig` on the sequences in ``data`` (default: generated seeds 100-107);
    ``"mix"``: both. The shipped model (m5) is the default: real initialisations and `TrainConfig`'s
    defaults (1 200 steps, normalised pose targets; docs/coconet.md); ``steps`` and
    ``normalise_targets`` left None keep those."""
    from rich.console import Console

    from cari4d.body import load_body_model
    from cari4d.core.errors import InputError

    if init not in ("real", "perturbed", "mix"):
        raise InputError(f"--init must be real, perturbed or mix, not {init!r}.")
    console = Console()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = TrainConfig()
    cfg = replace(cfg, steps=cfg.steps if steps is None else steps,
                  normalise_targets=cfg.normalise_targets if normalise_targets is None else normalise_targets,
                  data=replace(cfg.data, align_depth=align_depth))
    body = load_body_model("anny")
    parts: list = []  # None stands for the perturbed-ground-truth samples
    perturbed = None
    if init in ("perturbed", "mix"):
        if data is None:
            seqs = default_training_sequences(out / "sequences", console=console)
        else:
            seqs = sorted(p for p in Path(data).iterdir() if (p / "gt" / "gt.npz").is_file())
        perturbed = build_dataset(seqs, out, cfg.data, body, console)
        parts.append(None)
    if init in ("real", "mix"):
        from cari4d.apps.real_init import real_init_samples

        files = real_init_samples(out / "real_init", cfg.data, body, console)
        parts += files
        console.print(f"{len(files)} real-initialisation sequences")
    samples = load_samples(parts, first=perturbed)
    console.print(f"{len(samples['observed'])} windows of {cfg.data.window} frames; training {cfg.steps} steps")
    curve = train(samples, out, cfg, console, resume=resume)
    export_checkpoint(out / "checkpoint.pt", out / "coconet.pt")
    console.print(f"final train loss {curve['train'][-1]:.4f}; val {curve['val'][-1] if curve['val'] else float('nan'):.4f}; "
                  f"inference checkpoint {out / 'coconet.pt'} (copy to src/cari4d/data/coconet.pt to ship it)")
