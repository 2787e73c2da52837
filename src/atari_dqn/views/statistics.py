"""The statistics the views draw and print: a moving average of episode scores, a 95% confidence
band over seeds (Student's t), and the aggregates across games of Agarwal et al. 2021 (median and
interquartile mean of human-normalized scores, with stratified-bootstrap intervals)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

MOVING_AVERAGE_EPISODES = 100
BOOTSTRAP_REPS = 2000
GRID_POINTS = 200
# Student's t, two-sided 95%, for 1..30 degrees of freedom; 1.96 beyond.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042)


def t975(dof: int) -> float:
    """The 97.5% quantile of Student's t with `dof` degrees of freedom (a 95% two-sided interval)."""
    return _T975[dof - 1] if dof <= len(_T975) else 1.96


def moving_average(values: np.ndarray, window: int = MOVING_AVERAGE_EPISODES) -> np.ndarray:
    """The mean of the last `window` values at each point (of all of them, fewer at the start)."""
    if len(values) == 0:
        return np.array([], dtype=float)
    sums = np.cumsum(np.insert(values.astype(float), 0, 0.0))
    ends = np.arange(1, len(values) + 1)
    starts = np.maximum(0, ends - window)
    return (sums[ends] - sums[starts]) / (ends - starts)


def training_return(frames: np.ndarray, scores: np.ndarray, at_frames: int | None = None,
                    window: int = MOVING_AVERAGE_EPISODES) -> tuple[float, int] | None:
    """The metric MinAtar's papers report: the mean score of the last `window` training episodes
    that ended by `at_frames` (by the end, when None), with how many there were; None before the
    first episode has ended."""
    ended = np.ones(len(frames), dtype=bool) if at_frames is None else np.asarray(frames) <= at_frames
    last = np.asarray(scores, dtype=float)[ended][-window:]
    return (float(last.mean()), len(last)) if len(last) else None


def training_seconds(frames: np.ndarray, frames_per_s: np.ndarray) -> float | None:
    """About how long a run's training loop ran, in seconds of wall time, from its train.csv: each
    row's frames since the row before (the first, since 0) over the rate it logged, summed. A rate
    covers everything between two rows (acting, updates, evaluations, checkpoints, a paused process);
    the start-up of each session is not counted, and the window after a resume is counted from the
    row before the checkpoint (at most one logging period too much a resume). None without rows."""
    frames, rates = np.asarray(frames, dtype=float), np.asarray(frames_per_s, dtype=float)
    if len(frames) == 0:
        return None
    spans = np.diff(frames, prepend=0.0)
    counted = np.isfinite(spans) & np.isfinite(rates) & (spans > 0) & (rates > 0)
    return float(np.sum(spans[counted] / rates[counted]))


def duration(seconds: float) -> str:
    """`seconds` as a reader takes it in: "12 min", "3.4 h"."""
    return f"{seconds / 60:.0f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"


@dataclass
class Band:
    """Several seeds' curves on one grid of frames: their mean and a 95% confidence interval."""

    frames: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    seeds: int

    def to_dict(self) -> dict[str, Any]:
        return {"frames": self.frames.tolist(), "mean": self.mean.tolist(), "low": self.low.tolist(),
                "high": self.high.tolist(), "seeds": self.seeds}


def seed_band(curves: list[tuple[np.ndarray, np.ndarray]]) -> Band | None:
    """The mean and 95% interval of several (frames, values) curves, interpolated linearly onto
    `GRID_POINTS` frames spanning what every curve covers; None for fewer than two curves or no
    common span."""
    curves = [(x[np.isfinite(y)], y[np.isfinite(y)]) for x, y in curves]
    curves = [(x, y) for x, y in curves if len(x)]
    if len(curves) < 2:
        return None
    start, end = max(x[0] for x, _ in curves), min(x[-1] for x, _ in curves)
    if end <= start:
        return None
    grid = np.linspace(start, end, GRID_POINTS)
    values = np.stack([np.interp(grid, x, y) for x, y in curves])
    mean = values.mean(axis=0)
    half = t975(len(curves) - 1) * values.std(axis=0, ddof=1) / math.sqrt(len(curves))
    return Band(grid, mean, mean - half, mean + half, len(curves))


# ----------------------------------------------------------------- across games (Agarwal et al. 2021)
def iqm(scores_by_game: list[np.ndarray]) -> float:
    """Interquartile mean: the mean of the middle 50% of all runs' scores, every game pooled (the
    25% trimmed mean, as scipy.stats.trim_mean(scores, 0.25) and rliable compute it)."""
    flat = np.sort(np.concatenate([np.asarray(g, dtype=float).ravel() for g in scores_by_game]))
    cut = int(0.25 * len(flat))
    return float(flat[cut:len(flat) - cut].mean())


def stratified_bootstrap_ci(scores_by_game: list[np.ndarray], statistic, *, reps: int = BOOTSTRAP_REPS,
                            seed: int = 0) -> tuple[float, float]:
    """A 95% percentile interval of `statistic` over all runs, resampling runs with replacement
    within each game (each game keeps its number of runs)."""
    rng = np.random.default_rng(seed)
    values = []
    for _ in range(reps):
        values.append(statistic([g[rng.integers(0, len(g), len(g))] for g in scores_by_game]))
    low, high = np.percentile(values, [2.5, 97.5])
    return float(low), float(high)


def median_of_game_means(scores_by_game: list[np.ndarray]) -> float:
    """The median over games of each game's mean over its runs (rliable's aggregate median)."""
    return float(np.median([np.mean(g) for g in scores_by_game]))


# ----------------------------------------------------------------- one run
