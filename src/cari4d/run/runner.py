"""Orchestrates the stages of one sequence: I/O, caching, resuming, progress and run.json.

Stages are pure functions of typed inputs (see each stage module); this file is the only place
that reads the sequence, the cache and the config. The stages, their order and their inputs are
those of `cari4d.run.registry.STAGES`:

    human_observe -> human_fit -> depth -> object_shape -> scale -> object_track -> object_metric
    -> human_align -> refine (CoCoNet, when a checkpoint is available) -> contacts -> joint_opt -> result
"""

from __future__ import annotations

import functools
import json
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cari4d.run.config import RunConfig, config_as_dict
from cari4d.core.errors import InputError
from cari4d.io.results import save_result
from cari4d.io.sequence import SequenceReader, open_sequence
from cari4d.core.files import atomic_write_bytes
from cari4d.core.threads import torch_threads
from cari4d.run.cache import StageCache, input_fingerprint, stage_key
from cari4d.run import outputs as final_outputs
from cari4d.run import registry, stages
from cari4d.run.output_folder import claim_output_folder, disk_full_is_reported
from cari4d.run.resources import measure
from cari4d.core.types import HOITrack

@dataclass
class RunContext:
    """Everything a stage wrapper may read; `outputs` fills up as stages finish."""

    reader: SequenceReader
    cfg: RunConfig
    out: Path
    progress: Callable[[int, int], None]
    outputs: dict[str, Any] = field(default_factory=dict)
    _body: Any = None
    _fit_track: Any = None  # the body fit's HumanTrack, skinned once (`stages.fitted_track`)

    @property
    def camera(self):
        return self.reader.camera

    @property
    def body(self):
        if self._body is None:
            self._body = cached_body_model(self.cfg.body_model, self.cfg.device)
        return self._body


@functools.lru_cache(maxsize=4)
def cached_body_model(name: str, device: str):
    """One body model per process: batch workers reuse it across sequences."""
    from cari4d.body import load_body_model

    return load_body_model(name, device=device)


class ProgressDisplay:
    """A rich progress bar per stage on a terminal; where the output is a file or a pipe (a log, CI),
    one plain line per stage instead (its name and seconds when it finishes, or "cached"), since
    rich draws nothing there until the end; or silence (``enabled=False``).

    ``stream``: where to write (default: ``sys.stdout`` at the time of each write)."""

    def __init__(self, enabled: bool = True, stream=None):
        self.enabled = enabled
        self._stream = stream
        self._progress = None
        self._plain = False
        self._task = None
        self._current: tuple[str, float] | None = None  # plain mode: the running stage, its start

    def __enter__(self):
        if self.enabled:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            console = Console(file=self._stream)
            if not console.is_terminal:
                self._plain = True
                return self
            self._progress = Progress(TextColumn("{task.description:<14}"), BarColumn(), MofNCompleteColumn(),
                                      TimeElapsedColumn(), transient=False, console=console)
            self._progress.__enter__()
        return self

    def __exit__(self, *exc):
        if self._progress is not None:
            self._progress.__exit__(*exc)

    def _line(self, text: str) -> None:
        import sys

        stream = self._stream if self._stream is not None else sys.stdout
        stream.write(text + "\n")
        stream.flush()

    def stage(self, name: str) -> Callable[[int, int], None]:
        self.finish()
        if self._plain:
            self._current = (name, time.perf_counter())
        if self._progress is None:
            return lambda done, total: None
        task = self._task = self._progress.add_task(name, total=None)

        def update(done: int, total: int) -> None:
            self._progress.update(task, completed=done, total=total)

        return update

    def finish(self) -> None:
        """Mark the current stage complete (stages that report no progress included): its bar full,
        or its plain line written."""
        if self._current is not None:
            name, start = self._current
            self._current = None
            self._line(f"{name:<14} done in {time.perf_counter() - start:.1f} s")
        task = self._task
        if self._progress is not None and task is not None:
            total = self._progress.tasks[task].total or 1
            self._progress.update(task, total=total, completed=total)
            self._task = None

    def note(self, name: str, message: str) -> None:
        if self._plain:
            self._line(f"{name:<14} {message}")
        elif self._progress is not None:
            self._progress.console.print(f"[dim]{name:<14}[/] {message}")


def run_sequence(
    seq: str | Path,
    out: str | Path,
    cfg: RunConfig | None = None,
    from_stage: str | None = None,
    show_progress: bool = True,
    outputs: bool = True,
) -> HOITrack:
    """Reconstruct one sequence into ``out`` (result.npz, run.json, cache/ and the visual outputs).

    ``out`` is locked for the run: a second run on it raises an InputError (run/output_folder.py)."""
    cfg = cfg or RunConfig()
    if from_stage is not None and from_stage not in registry.NAMES:
        raise InputError(f"--from {from_stage!r} is not a stage; choose one of {', '.join(registry.NAMES)}.")
    with claim_output_folder(out) as out, disk_full_is_reported(out):
        return _run_claimed(seq, out, cfg, from_stage, show_progress, outputs)


def _run_claimed(seq, out: Path, cfg: RunConfig, from_stage: str | None, show_progress: bool,
                 outputs: bool) -> HOITrack:
    reader = open_sequence(seq, cfg.input)
    cfg = stages.check_inputs(reader, cfg)
    cache = StageCache(out / "cache")
    fingerprint = input_fingerprint(reader.path, [f for f in (cfg.input.object_mask, cfg.object_template) if f])
    keys: dict[str, str] = {}
    records: dict[str, dict] = {}
    forced = set(registry.NAMES[registry.NAMES.index(from_stage):]) if from_stage else set()
    t_start = time.perf_counter()
    with ProgressDisplay(show_progress) as display, torch_threads(cfg.cpu_threads if cfg.device == "cpu" else None):
        ctx = RunContext(reader, cfg, out, progress=lambda d, t: None)
        for entry in registry.STAGES:
            name = entry.name
            keys[name] = stage_key(name, registry.settings(cfg, name), [keys[d] for d in registry.inputs(cfg, name)], fingerprint)
            record = records[name] = {"cached": False}
            value = None if name in forced else cache.load(name, keys[name])
            if value is not None:
                record.update({f"computed_{k}": v for k, v in cache.load_record(name).items() if k != "cached"})
                record["cached"] = True
                display.note(name, "cached")
            else:
                ctx.progress = display.stage(name)
                with measure(record):
                    value = entry.run(ctx)
                display.finish()
                cache.save(name, keys[name], value)
                cache.save_record(name, record)
            ctx.outputs[name] = value
        track = stages.assemble_result(ctx)
        save_result(out / "result.npz", track)
        metrics = final_outputs.evaluate_if_gt(ctx, track)
        run_info = _run_info(reader, cfg, records, time.perf_counter() - t_start, metrics)
        run_info["object_metric"] = stages.object_metric_info(ctx)
        atomic_write_bytes(out / "run.json", json.dumps(run_info, indent=2, default=_json_default).encode())
        if outputs:
            ctx.progress = display.stage("outputs")
            with measure(records.setdefault("outputs", {})):
                final_outputs.write_outputs(ctx, track, run_info, metrics)
            display.finish()
            run_info["stages"]["outputs"] = records["outputs"]
            atomic_write_bytes(out / "run.json", json.dumps(run_info, indent=2, default=_json_default).encode())
    return track


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("cari4d", "torch", "numpy", "anny", "mediapipe", "trimesh", "av", "warp-lang", "embreex"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _run_info(reader, cfg: RunConfig, records: dict, total_s: float, metrics) -> dict:
    return {
        "sequence": str(reader.path), "frames": len(reader), "camera": reader.camera.to_dict(),
        "camera_source": getattr(reader, "camera_source", "camera.json"),
        "config": config_as_dict(cfg), "backends": cfg.backends(), "versions": _versions(),
        "stages": records, "total_seconds": round(total_s, 3), "metrics": metrics,
    }
