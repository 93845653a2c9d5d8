"""The console progress of `cari4d batch`, read from the files the tasks write (both engines)."""

from __future__ import annotations

import threading
from pathlib import Path

from cari4d.apps.batch_files import mtime, read_attempts

_POLL_S = 0.5  # how often the driver looks at running sequences
_POLL_MAX = 64  # running sequences looked at per poll (the earliest unfinished ones)


class BatchProgress:
    """Console progress across the batch: an overall bar, one bar per running sequence (stages
    computed so far in this attempt, read from its cache/ by a polling thread), and a line per
    finished sequence. Works the same for both engines: it only reads the files tasks write."""

    def __init__(self, console, total: int, todo: list[str], out_root: Path, since: float, enabled: bool = True):
        self.console, self.total, self.out_root, self.since = console, total, out_root, since
        self.enabled = enabled
        self.count = total - len(todo)
        self._pending = list(todo)  # unfinished, in submission order
        self._progress = None
        self._overall = None
        self._running: dict[str, int] = {}  # name -> rich task id
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = None

    def __enter__(self):
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            # Sequences finish minutes apart: estimate the batch's speed over the last hour.
            self._progress = Progress(TextColumn("{task.description:<24}", markup=False), BarColumn(),
                                      MofNCompleteColumn(), TextColumn("{task.fields[note]:<18}", markup=False),
                                      TimeElapsedColumn(), _batch_time_remaining_column(), console=self.console,
                                      transient=True, speed_estimate_period=3600.0)
            self._progress.__enter__()
            self._overall = self._progress.add_task("batch", total=self.total, completed=self.count, note="",
                                                    overall=True)
            self._thread = threading.Thread(target=self._poll_loop, name="cari4d-batch-progress", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self._progress is not None:
            self._progress.__exit__(*exc)

    def finished(self, row: dict) -> None:
        from rich.markup import escape

        with self._lock:
            self.count += 1
            if row["name"] in self._pending:
                self._pending.remove(row["name"])
            style = {"done": "green", "failed": "red"}.get(row["status"], "yellow")
            attempts = row.get("attempts", 1)
            extra = f", {attempts} attempts" if attempts > 1 else ""
            err = f"  {escape(row['error'])}" if "error" in row else ""
            self.console.print(f"\\[{self.count}/{self.total}] [{style}]{row['status']}[/] {escape(row['name'])} "
                               f"({row['seconds']:.1f} s{extra}){err}", soft_wrap=True, highlight=False)
            if self._progress is None:
                return
            self._progress.advance(self._overall)
            task = self._running.pop(row["name"], None)
            if task is not None:
                self._progress.remove_task(task)

    def _poll_loop(self) -> None:
        while not self._stop.wait(_POLL_S):
            try:
                self.poll()
            except Exception:  # progress display must never break a batch
                pass

    def poll(self) -> None:
        """Look at the earliest unfinished sequences: started ones get a bar with their stage."""
        from cari4d.run.cache import StageCache
        from cari4d.run.registry import NAMES as STAGES

        with self._lock:
            names = self._pending[:_POLL_MAX]
        for name in names:
            out_dir = self.out_root / name
            attempts = read_attempts(out_dir, self.since)
            if not attempts:
                continue
            started = attempts[-1]["started"]
            # Stages run in order: once stage k is written in this attempt, all before it are done
            # (computed now or loaded from the cache).
            cache = StageCache(out_dir / "cache")
            fresh = [i for i, s in enumerate(STAGES) if mtime(cache.path(s)) >= started]
            n_done = fresh[-1] + 1 if fresh else 0
            note = STAGES[n_done] if n_done < len(STAGES) else "result, metrics"
            if not fresh:
                note = "starting"
            if len(attempts) > 1:
                note = f"{note} (try {len(attempts)})"
            with self._lock:
                if name not in self._pending or self._progress is None:
                    continue
                if name not in self._running:
                    self._running[name] = self._progress.add_task(name, total=len(STAGES) + 1, note=note)
                self._progress.update(self._running[name], completed=n_done, note=note)


def _batch_time_remaining_column():
    from rich.progress import TimeRemainingColumn
    from rich.text import Text

    class BatchTimeRemaining(TimeRemainingColumn):
        """Time left for the whole batch only (stages differ too much in cost for a per-sequence estimate)."""

        def render(self, task):
            return super().render(task) if task.fields.get("overall") else Text("")

    return BatchTimeRemaining()
