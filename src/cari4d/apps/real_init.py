"""Training sequences whose initial poses come from the pipeline's own initialisation stages.

CoCoNet trained on perturbed ground truth alone met errors 2-5 times larger inside the pipeline
(docs/coconet.md, "Real initialisations"), so these sequences are initialised like a test sequence:
each is generated (640 x 480 as synth-bench, synth-bench families and interactions, seeds disjoint
from synth-bench and the held-out 200-201), its monocular depth estimate is aligned to the true
depth (median/MAD over the human and object pixels; docs/method.md §4: aligned before initialising, not
at test time), and the stages before `refine` run with the fast preset. Samples are then built by
`cari4d.coconet.data.build_samples_from_init` from the stage cache.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cari4d.coconet.data import InitTrack

# (seed, family, interaction): the synth-bench families / interactions, other seeds.
REAL_INIT_SPECS = (
    (300, "box", "lift_carry"), (301, "chair", "push"), (302, "stool", "rotate"), (303, "bottle", "one_hand"),
    (304, "bucket", "lift_carry"), (305, "irregular", "rotate"), (306, "table", "push"), (307, "crate", "rotate"),
    (308, "box", "push"), (309, "bag", "one_hand"), (310, "chair", "push"), (311, "irregular", "lift_carry"),
    # added for m5 (2026-12-16): more of synth-bench's interactions and a few neighbours
    (312, "box", "lift_carry"), (313, "bottle", "one_hand"), (314, "stool", "rotate"), (315, "chair", "push"),
    (316, "bucket", "lift_carry"), (317, "irregular", "rotate"), (318, "crate", "lift_carry"),
    (319, "bag", "lift_carry"), (320, "box", "rotate"), (321, "stool", "lift_carry"), (322, "bucket", "one_hand"),
    (323, "irregular", "one_hand"), (324, "box", "lift_carry"), (325, "bottle", "one_hand"),
    (326, "stool", "rotate"), (327, "chair", "push"), (328, "bucket", "lift_carry"),
)
_ALIGNED_MARK = "DEPTH_ALIGNED"


def spec_name(spec) -> str:
    seed, family, interaction = spec
    return f"r{seed}_{family}_{interaction}"


def align_sequence_depth(seq: Path) -> None:
    """Replace depth/ by the estimate aligned to gt/depth (per frame, over human + object pixels)."""
    from cari4d.coconet.data import align_depth_mad
    from cari4d.io.images import read_depth, write_depth
    from cari4d.io.sequence import open_sequence

    reader = open_sequence(seq)
    for t in range(len(reader)):
        f = reader[t]
        fg = np.zeros(f.depth.shape, bool)
        for m in (f.human_mask, f.object_mask):
            if m is not None:
                fg |= np.asarray(m, bool)
        true = read_depth(seq / "gt" / "depth" / f"{t:06d}.png")
        write_depth(seq / "depth" / f"{t:06d}.png", align_depth_mad(f.depth, true, fg))
    (seq / _ALIGNED_MARK).write_text("depth/ is the estimate aligned to gt/depth by median/MAD\n")


def prepare_sequence(spec, root: Path, frames: int = 64, console=None) -> tuple[Path, Path] | None:
    """Generate, align and initialise one sequence under ``root`` (seqs/<name>, runs/<name>); cached.

    Returns (sequence, run folder), or None when the initialisation rejects the sequence (e.g. the
    object beyond the scale search's depth range), which is reported and skipped."""
    from cari4d.run.recipes import load_config
    from cari4d.core.errors import InputError
    from cari4d.run.cache import StageCache
    from cari4d.run.runner import run_sequence
    from cari4d.synth import generate_sequence

    seed, family, interaction = spec
    seq, run = root / "seqs" / spec_name(spec), root / "runs" / spec_name(spec)
    if StageCache(run / "cache").path("human_align").is_file():
        return seq, run
    if (run / "REJECTED").is_file():
        return None
    if not (seq / "gt" / "gt.npz").is_file():
        generate_sequence(seq, frames=frames, seed=seed, family=family, interaction=interaction)
    if not (seq / _ALIGNED_MARK).is_file():
        align_sequence_depth(seq)
    cfg = load_config(None, fast=True, overrides={"refine": {"enabled": False}, "joint_opt": {"n_steps": 0}})
    if console:
        console.print(f"initialising {seq.name} (stages before refine, fast preset)")
    try:
        run_sequence(seq, run, cfg, show_progress=False, outputs=False)
    except InputError as e:
        run.mkdir(parents=True, exist_ok=True)
        (run / "REJECTED").write_text(str(e) + "\n")
        if console:
            console.print(f"skipping {seq.name}: {e}")
        return None
    return seq, run


def real_init_samples(root: Path, cfg, body_model, console=None, specs=REAL_INIT_SPECS,
                      frames: int = 64) -> list[Path]:
    """Per-sequence sample files (root/samples/<name>.npz) from real initialisations."""
    import io
    import time

    from cari4d.coconet.data import build_samples_from_init
    from cari4d.io.sequence import open_sequence
    from cari4d.core.files import atomic_write_bytes

    files = []
    for spec in specs:
        f = root / "samples" / f"{spec_name(spec)}.npz"
        if not f.is_file():
            got = prepare_sequence(spec, root, frames, console)
            if got is None:
                continue
            t0 = time.perf_counter()
            seq, run = got
            s = build_samples_from_init(seq, load_init_from_cache(run, open_sequence(seq)), body_model, cfg)
            buf = io.BytesIO()
            np.savez(buf, **s)
            atomic_write_bytes(f, buf.getvalue())
            if console:
                console.print(f"real-init samples from {seq.name}: {len(s['observed'])} windows in "
                              f"{time.perf_counter() - t0:.0f} s")
        files.append(f)
    return files


def load_init_from_cache(run_dir: str | Path, reader) -> InitTrack:
    """`InitTrack` from a `cari4d run` output folder's stage cache (cache/<stage>.npz)."""
    from cari4d.core.errors import InputError
    from cari4d.run.cache import StageCache

    cache = StageCache(Path(run_dir) / "cache")
    outs = {}
    for stage in ("human_observe", "scale", "object_track", "human_align"):
        if not cache.path(stage).is_file():
            raise InputError(f"{cache.path(stage)} is missing: run the stages before `refine` on this sequence first.")
        outs[stage] = cache.read(stage)
    T = len(reader)
    if len(outs["object_track"].poses) != T:
        raise InputError(f"The cache in {run_dir} has {len(outs['object_track'].poses)} frames, the sequence {T}.")
    masks = ([reader.human_mask(t) for t in range(T)] if reader.has_human_masks
             else [None if outs["human_observe"].person_mask is None else outs["human_observe"].person_mask[t]
                   for t in range(T)])
    mesh = outs["scale"].mesh
    return InitTrack(np.asarray(outs["object_track"].poses), dict(outs["human_align"].params),
                     np.asarray(mesh.vertices), np.asarray(mesh.faces), masks)
