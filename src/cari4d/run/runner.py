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
from cari4d.run import registry, stages, stitch, windows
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
    carry: Any = None  # a long video's window: what the previous window hands on (run/windows.py)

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
) -> HOITrack | None:
    """Reconstruct one sequence into ``out`` (result.npz, run.json, cache/ and the visual outputs).

    ``out`` is locked for the run: a second run on it raises an InputError (run/output_folder.py).
    Returns the result track, or None for a video longer than ``cfg.windows.frames``: its windows
    are stitched into ``out/result.npz`` without holding the whole track (run/windows.py)."""
    cfg = cfg or RunConfig()
    if from_stage is not None and from_stage not in registry.NAMES:
        raise InputError(f"--from {from_stage!r} is not a stage; choose one of {', '.join(registry.NAMES)}.")
    with claim_output_folder(out) as out, disk_full_is_reported(out):
        return _run_claimed(seq, out, cfg, from_stage, show_progress, outputs)


def _run_claimed(seq, out: Path, cfg: RunConfig, from_stage: str | None, show_progress: bool,
                 outputs: bool) -> HOITrack | None:
    reader = open_sequence(seq, cfg.input)
    cfg = stages.check_inputs(reader, cfg)
    with ProgressDisplay(show_progress) as display, torch_threads(cfg.cpu_threads if cfg.device == "cpu" else None):
        if windows.windowed(cfg, len(reader)):
            run_windows(reader, out, cfg, from_stage, display, outputs)
            return None
        t_start = time.perf_counter()
        ctx, records = run_stages(reader, out, cfg, from_stage, display)
        return finish_run(ctx, records, display, outputs, t_start)


def run_stages(reader, out: Path, cfg: RunConfig, from_stage: str | None, display: ProgressDisplay,
               carry=None) -> tuple[RunContext, dict]:
    """Every stage on ``reader``, each loaded from ``out/cache`` when its key matches; returns the
    context (its ``outputs`` filled) and each stage's record for run.json. ``carry``: what a long
    video's previous window hands this one (run/windows.py), part of every key."""
    cache = StageCache(out / "cache")
    fingerprint = input_fingerprint(reader.path, [f for f in (cfg.input.object_mask, cfg.object_template) if f])
    if carry is not None:
        fingerprint = f"{fingerprint}:{carry.digest()}"
    keys: dict[str, str] = {}
    records: dict[str, dict] = {}
    forced = set(registry.NAMES[registry.NAMES.index(from_stage):]) if from_stage else set()
    ctx = RunContext(reader, cfg, out, progress=lambda d, t: None, carry=carry)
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
    return ctx, records


def finish_run(ctx: RunContext, records: dict, display: ProgressDisplay, outputs: bool, t_start: float,
               videos: bool = True) -> HOITrack:
    """result.npz, run.json (the metrics when the sequence has ground truth) and, with ``outputs``,
    the visual outputs (``videos``: overlay.mp4 and recording.rrd among them)."""
    out = ctx.out
    track = stages.assemble_result(ctx)
    save_result(out / "result.npz", track)
    metrics = final_outputs.evaluate_if_gt(ctx, track)
    run_info = _run_info(ctx.reader, ctx.cfg, records, time.perf_counter() - t_start, metrics)
    run_info["object_metric"] = stages.object_metric_info(ctx)
    motion = ctx.outputs["camera_motion"]
    run_info["camera_motion"] = {"method": motion.method, **motion.info}
    write_run_info(out, run_info)
    if outputs:
        ctx.progress = display.stage("outputs")
        with measure(records.setdefault("outputs", {})):
            final_outputs.write_outputs(ctx, track, run_info, metrics, videos=videos)
        display.finish()
        run_info["stages"]["outputs"] = records["outputs"]
        write_run_info(out, run_info)
    return track


def run_windows(reader, out: Path, cfg: RunConfig, from_stage: str | None, display: ProgressDisplay,
                outputs: bool) -> None:
    """A long video window by window (run/windows.py), then its stitched result.npz, run.json,
    overlay.mp4 and recording.rrd (run/stitch.py)."""
    from cari4d.io.frame_window import FrameWindow

    plan = windows.plan_windows(len(reader), cfg.windows.frames, cfg.windows.overlap)
    windows.check_prompt_frame(cfg, plan)
    t_start = time.perf_counter()
    carry, shape, records = None, None, []
    for k, (start, stop) in enumerate(plan):
        display.note("windows", f"window {k + 1} of {len(plan)}: frames {start}..{stop - 1}")
        folder = out / "windows" / f"{k:03d}"
        folder.mkdir(parents=True, exist_ok=True)
        record: dict = {"start": start, "stop": stop, "folder": str(folder.relative_to(out))}
        with measure(record):
            window = FrameWindow(reader, start, stop, None if carry is None else carry.mask)
            ctx, stage_records = run_stages(window, folder, windows.window_config(cfg, carry), from_stage, display,
                                            carry)
            finish_run(ctx, stage_records, display, outputs, time.perf_counter(), videos=False)
        # each stage resets the peak: the window's is the highest of its stages'
        record["peak_rss_mb"] = max((r.get("peak_rss_mb") or 0.0) for r in stage_records.values())
        records.append(record)
        if k + 1 < len(plan):
            shape = shape or windows.body_shape(ctx)
            carry = windows.carry_from(ctx, plan[k + 1][0] - start, shape)
        del ctx, stage_records  # the next window must not hold this one's arrays
    _stitch_windows(reader, out, cfg, plan, records, display, outputs, t_start)


def _stitch_windows(reader, out: Path, cfg: RunConfig, plan, records: list[dict], display: ProgressDisplay,
                    outputs: bool, t_start: float) -> None:
    """The whole video's result.npz, run.json (every window's stages summed, the windows listed)
    and, with ``outputs``, overlay.mp4 and recording.rrd."""

    folders = [out / r["folder"] for r in records]
    stitch_record: dict = {}
    display.stage("stitch")
    with measure(stitch_record):
        body = cached_body_model(cfg.body_model, cfg.device)
        keys = stitch.frame_keys(folders, plan)
        blends = [stitch.overlap_blend(folders[k], folders[k + 1], plan[k], plan[k + 1], body, keys)
                  for k in range(len(plan) - 1)]
        world = stitch.world_cameras(folders, plan)
        stitch.stream_result(out / "result.npz", folders, plan, blends, keys, world)
    display.finish()
    metrics, note = stitch.evaluate_stitched(reader, out, cfg)
    stages = {**stitch.combined_stages(folders), "stitch": stitch_record}
    run_info = _run_info(reader, cfg, stages, time.perf_counter() - t_start, metrics)
    run_info.update(windows=records, **({"metrics_note": note} if note else {}))
    write_run_info(out, run_info)
    if not outputs:
        return
    progress = display.stage("videos")
    with measure(stages.setdefault("videos", {})):
        final_outputs.write_frame_outputs(stitch.segments(folders, plan, blends, keys, world), reader, out,
                                          reader.camera, cfg, progress)
    display.finish()
    run_info["total_seconds"] = round(time.perf_counter() - t_start, 3)
    write_run_info(out, run_info)


def write_run_info(out: Path, run_info: dict) -> None:
    atomic_write_bytes(out / "run.json", json.dumps(run_info, indent=2, default=_json_default).encode())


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
