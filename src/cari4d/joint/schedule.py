"""When the joint optimisation does what: its random windows, its learning rate and its stopping rule."""

from __future__ import annotations

import math

import numpy as np


def window(rng: np.random.Generator, T: int, W: int) -> tuple[int, int]:
    """A random contiguous window of W frames. The centre frame is uniform over the sequence and
    the window is shifted inside it, so frame 0 is in about W / (2T) of the windows (a uniform
    start would include it only 1 / (T - W + 1) of the time: 1 % for T = 300, W = 192)."""
    if T <= W:
        return 0, T
    c = int(rng.integers(0, T))
    s = min(max(c - W // 2, 0), T - W)
    return s, s + W


def lr_factor(cfg, step: int) -> float:
    """The learning rate of ``step`` as a fraction of ``cfg.lr`` (warm-up, then linear or cosine decay)."""
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    n = max(cfg.n_steps - cfg.warmup_steps, 1)
    x = min(max(step - cfg.warmup_steps, 0) / n, 1.0)
    if cfg.lr_schedule == "cosine":
        f = 0.5 * (1.0 + math.cos(math.pi * x))
    elif cfg.lr_schedule == "linear":
        f = 1.0 - x
    else:
        raise ValueError(f"lr_schedule must be 'linear' or 'cosine', got {cfg.lr_schedule!r}")
    return cfg.lr_final_ratio + (1.0 - cfg.lr_final_ratio) * f


class EarlyStop:
    """Convergence of a phase (before / with the penetration term) on an EMA of the total loss:
    random windows make single steps noisy. Fed every `EVERY` steps with those steps' totals."""

    EVERY = 50

    def __init__(self, cfg):
        self.cfg = cfg
        self.ema: float | None = None
        self.history: list[float] = []
        self.phase_start = 0

    def converged(self, totals, step: int) -> bool:
        """Whether the phase has converged after ``step`` steps; ``totals``: the last `EVERY` totals."""
        cfg = self.cfg
        for v in totals:
            self.ema = float(v) if self.ema is None else (1 - cfg.converge_ema) * self.ema + cfg.converge_ema * float(v)
        self.history.append(self.ema)
        k = cfg.converge_steps // self.EVERY
        if step - self.phase_start < max(cfg.min_steps_per_phase, cfg.converge_steps) or len(self.history) <= k:
            return False
        old = self.history[-1 - k]
        return old - self.ema < cfg.converge_rel_tol * max(abs(old), 1e-12)

    def next_phase(self, step: int) -> None:
        self.ema, self.history, self.phase_start = None, [], step
