"""`cari4d batch`: many sequences through the same runner, on Ray or sequentially.

Each sequence is one Ray task writing to ``OUT/<name>/`` through `run_sequence`, so a batch and a
single run produce identical files and share the stage cache: a worker killed mid-sequence loses
only the stage it was in, and a rerun of the batch skips sequences whose result is complete for the
same input and configuration. Ray reuses worker processes, so the heavy imports (torch, anny,
mediapipe) happen once per worker rather than once per sequence.

Files per sequence, next to the runner's own (result.npz, run.json, cache/, ...):

- ``worker.pid``: pid of the process running the current attempt (written when it starts),
- ``attempts.jsonl``: one line per attempt (pid, host, start time),
- ``batch_done.json``: the key (configuration + input fingerprint) of the finished run,
- ``error.txt``: the full traceback of the last failed attempt.

Semantics are documented in docs/batch.md.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import re
import socket
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from cari4d.apps.batch_files import ATTEMPTS_FILE, DONE_FILE, ERROR_FILE, PID_FILE, read_attempts
from cari4d.apps.batch_progress import BatchProgress
from cari4d.core.errors import BackendUnavailable, Cari4dError, InputError
from cari4d.core.files import atomic_write_bytes



@dataclass
class BatchItem:
    name: str
    path: Path
    overrides: dict = field(default_factory=dict)  # RunConfig overrides from the manifest line
    source: str = ""  # "manifest.txt:3" for manifest lines, for error messages


@dataclass
class BatchConfig:
    engine: str = "ray"  # "ray" | "local"
    address: str | None = None  # None: start a fresh local Ray cluster; else connect ("auto", "ray://...")
    workers: int = 2  # concurrent sequences on a local cluster (ignored with an address)
    retries: int = 1  # attempts after the first, for crashes and killed workers (not for input errors)
    num_cpus: float = 1.0  # per sequence (Ray resource; also torch's thread count in the task)
    num_gpus: float = 0.0  # per sequence; fractions share a GPU
    memory_gb: float | None = None  # per sequence; Ray schedules no more tasks than fit a node
    preset: str | None = None  # recipe every sequence starts from (None: default, or fast with `fast`)
    config: str | None = None  # JSON file of RunConfig overrides for every sequence
    settings: tuple[str, ...] = ()  # --set SECTION.KEY=VALUE options for every sequence, after `config`
    overrides: dict = field(default_factory=dict)  # RunConfig overrides for every sequence
    fast: bool = False  # --preset fast
    device: str = "cpu"
    outputs: bool = True  # the runner's visual outputs (overlay.mp4, scene.glb, report.html)
    progress: bool = True  # live progress on the console


# --------------------------------------------------------------------------------------- inputs
def _is_sequence(p: Path) -> bool:
    return p.is_dir() and any((p / n).exists() for n in ("rgb", "rgb.mp4", "camera.json"))


def _split_manifest_line(line: str, where: str) -> tuple[str, dict] | None:
    """'path [{json overrides}] [# comment]' -> (path, overrides); None for blank/comment lines."""
    line = line.strip()
    if not line or line.startswith("#"):
        return None
    brace = next((i for i in range(1, len(line)) if line[i] == "{" and line[i - 1].isspace()), None)
    if brace is None:
        path = line.split(" #", 1)[0].split("\t#", 1)[0].strip()
        return path, {}
    try:
        overrides, end = json.JSONDecoder().raw_decode(line[brace:])
    except json.JSONDecodeError:
        overrides, end = None, 0
    rest = line[brace + end:].strip()
    if not isinstance(overrides, dict) or (rest and not rest.startswith("#")):
        raise InputError(f"{where}: the overrides after the path are not one JSON object: {line[brace:]!r}; "
                         'write them like {"joint_opt": {"n_steps": 500}}.')
    return line[:brace].strip(), overrides


def _read_manifest(p: Path) -> list[BatchItem]:
    items = []
    for n, line in enumerate(p.read_text().splitlines(), 1):
        parsed = _split_manifest_line(line, f"{p}:{n}")
        if parsed is None:
            continue
        path = Path(parsed[0]).expanduser()
        path = path if path.is_absolute() else p.parent / path
        items.append(BatchItem(path.name, path.resolve(), parsed[1], f"{p}:{n}"))
    return items


def parse_inputs(inputs: list[str]) -> list[BatchItem]:
    """Sequence folders, folders of sequences, globs, or manifest files, in the order given.

    A manifest has one sequence folder per line (relative paths are relative to the manifest),
    optionally followed by a JSON object of config overrides for that sequence; lines starting
    with '#' and a trailing '# ...' are comments. A folder that is neither a sequence nor holds
    sequences is kept as one (broken) sequence, so that it is reported rather than stopping the batch.
    """
    items: list[BatchItem] = []
    for arg in inputs:
        p = Path(arg).expanduser()
        if p.is_file():
            items += _read_manifest(p)
        elif p.is_dir():
            subs = [] if _is_sequence(p) else sorted(q for q in p.iterdir() if _is_sequence(q))
            items += [BatchItem(q.name, q.resolve()) for q in (subs or [p])]
        else:
            matches = sorted(Path(m) for m in glob.glob(os.path.expanduser(arg)))
            seqs = [q for q in matches if _is_sequence(q)]
            if not seqs:
                raise InputError(f"{arg} is no sequence folder, manifest file or glob matching sequence "
                                 "folders; check the path.")
            items += [BatchItem(q.name, q.resolve()) for q in seqs]
    names = [i.name for i in items]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise InputError(f"Several inputs are named {', '.join(dupes)}; outputs go to OUT/<name>, so give "
                         "each sequence folder a distinct name.")
    return items


# ------------------------------------------------------------------------------ one sequence
def batch_config(cfg: BatchConfig):
    """The RunConfig every sequence starts from, as `cari4d run` builds it: the preset (``--preset``,
    ``--fast``), the config file, the ``--set`` options, then the batch-wide overrides."""
    from cari4d.run.recipes import load_config

    return load_config(cfg.config, device=cfg.device, fast=cfg.fast, preset=cfg.preset, settings=cfg.settings,
                       overrides=cfg.overrides or None)


def run_config(item: BatchItem, cfg: BatchConfig):
    """The RunConfig of one sequence: `batch_config`, then its manifest line's overrides."""
    from cari4d.run.config import apply_overrides

    run_cfg = batch_config(cfg)
    if item.overrides:
        run_cfg = apply_overrides(run_cfg, item.overrides, item.source or item.name)
    return run_cfg


def run_key(item: BatchItem, cfg: BatchConfig) -> str:
    """Identity of a finished sequence: its full configuration and its input files."""
    from cari4d.run.config import config_as_dict
    from cari4d.run.cache import input_fingerprint

    payload = json.dumps([config_as_dict(run_config(item, cfg)), input_fingerprint(item.path), cfg.outputs],
                         sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def is_finished(out_dir: Path, key: str | None = None) -> bool:
    """Whether ``out_dir`` holds a complete run (for the configuration and input identified by ``key``)."""
    out_dir = Path(out_dir)
    try:
        info = json.loads((out_dir / "run.json").read_text())
        done = json.loads((out_dir / DONE_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return ((out_dir / "result.npz").is_file() and "total_seconds" in info
            and (key is None or done.get("key") == key))


def _start_attempt(out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    # From here until this attempt finishes, result.npz may be replaced: the folder is not "finished".
    (out_dir / DONE_FILE).unlink(missing_ok=True)
    (out_dir / PID_FILE).write_text(str(os.getpid()))
    with open(out_dir / ATTEMPTS_FILE, "a") as f:
        f.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}) + "\n")


def process_item(item: BatchItem, out_root: str, cfg: BatchConfig) -> dict:
    """Run one sequence in this process and return its summary row; errors propagate.

    Uses ``cfg.num_cpus`` torch threads (as a Ray task of that size would), restored afterwards.
    """
    from cari4d.io.sequence import open_sequence
    from cari4d.run.runner import run_sequence

    out_dir = Path(out_root) / item.name
    _start_attempt(out_dir)
    t0 = time.perf_counter()
    run_cfg = run_config(item, cfg)
    key = run_key(item, cfg)
    open_sequence(item.path, run_cfg.input)  # a broken input fails here, in a second, before torch is imported
    from cari4d.core.threads import torch_threads

    with torch_threads(max(1, int(cfg.num_cpus))):
        run_sequence(item.path, out_dir, run_cfg, show_progress=False, outputs=cfg.outputs)
    atomic_write_bytes(out_dir / DONE_FILE, json.dumps({"key": key, "finished": time.time()}).encode())
    (out_dir / ERROR_FILE).unlink(missing_ok=True)
    return summary_row(item, out_dir, "done", time.perf_counter() - t0)


def _attempt(item: BatchItem, out_root: str, cfg: BatchConfig) -> dict:
    """`process_item`, with user-facing errors turned into a failed row: they are deterministic
    (a broken input stays broken), so retrying them would only waste a worker."""
    t0 = time.perf_counter()
    try:
        return process_item(item, out_root, cfg)
    except Cari4dError as exc:
        out_dir = Path(out_root) / item.name
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / ERROR_FILE).write_text(traceback.format_exc())
        return summary_row(item, out_dir, "failed", time.perf_counter() - t0, str(exc))


def summary_row(item: BatchItem, out_dir: Path, status: str, seconds: float, error: str | None = None) -> dict:
    """One line of batch.json: status, wall time, per-stage times, metrics where ground truth exists.

    ``stage_seconds`` are the compute times of the stages (for stages served from the cache, the time
    they took when computed); ``cached`` lists those stages.
    """
    row = {"name": item.name, "sequence": str(item.path), "status": status, "seconds": round(seconds, 2)}
    info = Path(out_dir) / "run.json"
    if info.is_file() and status in ("done", "skipped"):
        try:
            d = json.loads(info.read_text())
        except json.JSONDecodeError:
            d = {}
        stages = d.get("stages", {})
        row["stage_seconds"] = {k: v.get("seconds", v.get("computed_seconds")) for k, v in stages.items()}
        row["cached"] = [k for k, v in stages.items() if v.get("cached")]
        summary = (d.get("metrics") or {}).get("summary")
        if summary:
            row["metrics"] = summary
    if error:
        row["error"] = error
    return row


# ---------------------------------------------------------------------------------- errors
def _error_text(exc: BaseException, attempts: int) -> str:
    """One sentence for the summary; the full text goes to error.txt."""
    if isinstance(exc, Cari4dError):
        return str(exc)
    cause = getattr(exc, "cause", None)  # ray.exceptions.RayTaskError wraps the original exception
    if isinstance(cause, Cari4dError):
        return str(cause)
    kind = type(exc).__name__
    if kind in ("WorkerCrashedError", "NodeDiedError", "ActorDiedError"):
        return (f"The worker process died in each of {attempts} attempt(s) (killed, or out of memory); "
                "see its attempts.jsonl and the Ray worker logs.")
    if kind == "OutOfMemoryError":
        return (f"Ray stopped the task for lack of memory in each of {attempts} attempt(s); declare more "
                "memory per sequence (memory_gb) or run fewer workers.")
    if isinstance(cause, BaseException):
        exc = cause
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0] if lines else ''} (a bug: full traceback in error.txt)"


def _strip_ansi(text: str) -> str:
    return re.sub(r"\x1b\[[0-9;]*m", "", text)


# ---------------------------------------------------------------------------------- engines
def _run_local(items, out_root: Path, cfg: BatchConfig, since: float, report) -> None:
    for item in items:
        t0 = time.perf_counter()
        for attempt in range(cfg.retries + 1):
            try:
                row = _attempt(item, str(out_root), cfg)
                break
            except Exception as exc:  # a sequence's failure must not stop the batch
                if attempt == cfg.retries:
                    (out_root / item.name / ERROR_FILE).write_text(traceback.format_exc())
                    row = summary_row(item, out_root / item.name, "failed", 0.0, _error_text(exc, attempt + 1))
        row["seconds"] = round(time.perf_counter() - t0, 2)
        row["attempts"] = len(read_attempts(out_root / item.name, since))
        report(row)


def _init_ray(cfg: BatchConfig) -> bool:
    """Connect to (or start) a cluster; True when this call started it (and must shut it down)."""
    try:
        import ray
    except ImportError:
        raise BackendUnavailable("The ray engine needs ray: pip install 'ray>=2.9' (or use --engine local).") from None
    if ray.is_initialized():
        return False
    import logging

    if cfg.address:
        ray.init(address=cfg.address, log_to_driver=False, logging_level=logging.WARNING)
    else:
        # address="local": a fresh private cluster even when another one runs on this machine.
        ray.init(address="local", num_cpus=max(1, int(cfg.workers * cfg.num_cpus)), include_dashboard=False,
                 log_to_driver=False, logging_level=logging.WARNING, object_store_memory=100 * 2**20)
    return True


def _run_ray(items, out_root: Path, cfg: BatchConfig, since: float, report) -> None:
    import ray

    started = _init_ray(cfg)
    try:
        options = {"num_cpus": cfg.num_cpus, "num_gpus": cfg.num_gpus, "max_retries": cfg.retries,
                   "retry_exceptions": True}
        if cfg.memory_gb:
            options["memory"] = int(cfg.memory_gb * 2**30)
        remote = ray.remote(_attempt).options(**options)
        pending = {remote.remote(item, str(out_root), cfg): item for item in items}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            item = pending.pop(done[0])
            attempts = read_attempts(out_root / item.name, since)
            first = attempts[0]["started"] if attempts else time.time()
            try:
                row = ray.get(done[0])
            except Exception as exc:  # retries exhausted: record and carry on
                (out_root / item.name).mkdir(parents=True, exist_ok=True)
                (out_root / item.name / ERROR_FILE).write_text(_strip_ansi(f"{type(exc).__name__}: {exc}\n"))
                row = summary_row(item, out_root / item.name, "failed", 0.0, _error_text(exc, len(attempts)))
            row["seconds"] = round(max(0.0, time.time() - first), 2)
            row["attempts"] = len(attempts)
            report(row)
    finally:
        if started:
            ray.shutdown()


ENGINES = {"local": _run_local, "ray": _run_ray}


# ------------------------------------------------------------------------------------ batch
def run_batch(inputs: list[str], out: Path, cfg: BatchConfig | None = None, console=None) -> list[dict]:
    """Process every input; returns the summary rows (also written to OUT/batch.json and batch.md).

    Rows are in input order; ``status`` is ``done``, ``skipped`` (finished before with the same
    input and configuration), or ``failed`` (with ``error``, one sentence).
    """
    from rich.console import Console

    cfg = cfg or BatchConfig()
    if cfg.engine not in ENGINES:
        raise InputError(f"Unknown engine {cfg.engine!r}; choose 'ray' or 'local'.")
    batch_config(cfg)  # a bad preset, config file or --set: one sentence before any folder is made
    console = console or Console()
    out = Path(out).expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    items = parse_inputs(inputs)
    since = time.time()
    rows: dict[str, dict] = {}
    todo = []
    for item in items:  # also validates every sequence's overrides before anything runs
        if is_finished(out / item.name, run_key(item, cfg)):
            rows[item.name] = {**summary_row(item, out / item.name, "skipped", 0.0), "attempts": 0}
        else:
            rows[item.name] = {"name": item.name, "sequence": str(item.path), "status": "pending", "seconds": 0.0,
                               "attempts": 0}
            todo.append(item)
    where = (cfg.address or f"local cluster, {cfg.workers} workers") if cfg.engine == "ray" else "sequential"
    console.print(f"batch: {len(items)} sequences, {len(items) - len(todo)} already finished, {len(todo)} to run "
                  f"({cfg.engine} engine, {where}) -> {out}", markup=False, highlight=False, soft_wrap=True)
    summary = _SummaryWriter(out, items, rows)
    summary.write(force=True)
    try:
        if todo:
            with BatchProgress(console, len(items), [i.name for i in todo], out, since,
                               enabled=cfg.progress) as progress:
                def report(row):
                    rows[row["name"]] = row
                    progress.finished(row)
                    summary.write()

                ENGINES[cfg.engine](todo, out, cfg, since, report)
    finally:
        summary.write(force=True)
    result = [rows[i.name] for i in items]
    _print_totals(console, result, out)
    return result


class _SummaryWriter:
    """batch.json / batch.md, rewritten as sequences finish (at most every few seconds) so that a
    long batch can be watched and an interrupted one still leaves its summary."""

    def __init__(self, out: Path, items, rows: dict, every_s: float = 5.0):
        self.out, self.items, self.rows, self.every_s = out, items, rows, every_s
        self._last = 0.0

    def write(self, force: bool = False) -> None:
        if force or time.monotonic() - self._last >= self.every_s:
            write_summary(self.out, [self.rows[i.name] for i in self.items])
            self._last = time.monotonic()


def _print_totals(console, rows: list[dict], out: Path) -> None:
    from rich.markup import escape

    counts = {s: sum(r["status"] == s for r in rows) for s in ("done", "skipped", "failed")}
    style = "red" if counts["failed"] else "green"
    console.print(f"[{style}]batch finished[/]: {counts['done']} done, {counts['skipped']} skipped, "
                  f"{counts['failed']} failed; summary in {escape(str(out / 'batch.md'))}", highlight=False,
                  soft_wrap=True)


def write_summary(out: Path, rows: list[dict]) -> None:
    """OUT/batch.json (all fields) and OUT/batch.md (a table: status, times per stage, metrics)."""
    from cari4d.eval.benchmark import TABLE_COLUMNS
    from cari4d.eval.metrics import UNITS
    from cari4d.eval.report import DISPLAY
    from cari4d.run.registry import NAMES as STAGES

    atomic_write_bytes(out / "batch.json", json.dumps({"sequences": rows}, indent=2, default=str).encode())
    # The paper's metrics (batch.json has them all).
    metric_keys = [k for k in TABLE_COLUMNS[:7] if any(k in r.get("metrics", {}) for r in rows)]
    stage_keys = [s for s in (*STAGES, "outputs") if any(s in r.get("stage_seconds", {}) for r in rows)]
    head = (["name", "status", "attempts", "seconds"] + [f"{s} s" for s in stage_keys]
            + [f"{DISPLAY.get(k, k)} ({UNITS[k]})" if k in UNITS else DISPLAY.get(k, k) for k in metric_keys])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["name"], r["status"], str(r.get("attempts", "")), f"{r['seconds']:.1f}"]
        for s in stage_keys:
            v = r.get("stage_seconds", {}).get(s)
            cells.append("" if v is None else f"{v:.1f}" + (" (c)" if s in r.get("cached", []) else ""))
        cells += [_fmt(r["metrics"][k]) if k in r.get("metrics", {}) else "" for k in metric_keys]
        lines.append("| " + " | ".join(cells) + " |")
    if stage_keys:
        lines += ["", "Stage times in seconds; (c): served from the cache, time of the run that computed it."]
    failed = [r for r in rows if r["status"] == "failed"]
    if failed:
        lines += ["", "Failures:"] + [f"- {r['name']}: {r.get('error', '')}" for r in failed]
    atomic_write_bytes(out / "batch.md", ("\n".join(lines) + "\n").encode())


def _fmt(v) -> str:
    return f"{v:.2f}" if isinstance(v, (int, float)) else str(v)


def run_batch_cli(inputs, out, engine="ray", address=None, workers=2, retries=1, num_cpus=1.0, num_gpus=0.0,
                  memory_gb=None, config=None, fast=False, device="cpu", outputs=True, preset=None,
                  settings=()) -> None:
    cfg = BatchConfig(engine=engine, address=address, workers=workers, retries=retries, num_cpus=num_cpus,
                      num_gpus=num_gpus, memory_gb=memory_gb, config=None if config is None else str(config),
                      fast=fast, device=device, outputs=outputs, preset=preset, settings=tuple(settings or ()))
    rows = run_batch(list(inputs), Path(out), cfg)
    if any(r["status"] == "failed" for r in rows):
        raise SystemExit(1)
