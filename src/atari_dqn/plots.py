"""Training curves of one or more runs, as PNG files with the numbers they draw beside them.

`atari-dqn plot RUN [RUN ...]` writes, per game:
- `GAME-score.png`: the raw score of every training episode (faint) and the mean of the last 100
  (bold), with the published random, human and Nature DQN scores and Dopamine's DQN training
  curve for orientation;
- `GAME-avg-q.png`: the average over the held-out states of max_a Q(s, a) (Nature Figure 2);
- `GAME-eval.png`: the periodic evaluations, mean with its standard deviation and the min-max range;
- `GAME-loss.png`, `GAME-epsilon.png`;
- `GAME-curves.json`: every series drawn, so that a figure can be checked or redrawn.

Runs whose settings differ only in their seed (and length) form a group, drawn as the seeds'
mean with a 95% confidence band (Student's t over seeds, on a common grid of frames) and each
seed faint; groups get their own colour and a legend naming the settings that differ. The x
axis is always emulator frames, in millions. Figures are drawn with matplotlib's object API on
the Agg canvas: no display, no global pyplot state.
"""

from __future__ import annotations

import csv
import gzip
import json
import math
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from atari_dqn.config import make_config
from atari_dqn.files import write_text
from atari_dqn.games import display_name
from atari_dqn.rundata import RunData
from atari_dqn.scores import reference_scores

MOVING_AVERAGE_EPISODES = 100
GRID_POINTS = 200
# Student's t, two-sided 95%, for 1..30 degrees of freedom; 1.96 beyond.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042)
# Which of Dopamine's agents a preset's agent is, for the orientation curve.
DOPAMINE_AGENT = {"nature": "DQN", "report": "DQN", "c51": "C51", "qrdqn": "QR-DQN", "iqn": "IQN",
                  "rainbow": "Rainbow", "dopamine-rainbow": "Rainbow"}
DOPAMINE_LABEL = "Dopamine {agent} (sticky actions 0.25, training returns, {seeds} seeds)"
COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive")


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


@cache
def _dopamine() -> dict[tuple[str, str], dict[str, np.ndarray]]:
    path = resources.files("atari_dqn").joinpath("data", "dopamine_curves.csv.gz")
    table: dict[tuple[str, str], dict[str, list[float]]] = {}
    with path.open("rb") as raw, gzip.open(raw, "rt", encoding="utf-8", newline="") as f:
        for row in csv.DictReader(f):
            curve = table.setdefault((row["game"], row["agent"]), {"frames": [], "mean": [], "std": [], "seeds": []})
            for key in ("frames", "mean", "std", "seeds"):
                curve[key].append(float(row[key]))
    return {key: {k: np.asarray(v) for k, v in curve.items()} for key, curve in table.items()}


def dopamine_curve(game: str, agent: str) -> dict[str, np.ndarray] | None:
    """Dopamine's published training curve (JAX, Nature CNN) for a ROM id and agent, or None."""
    return _dopamine().get((game, agent))


# ----------------------------------------------------------------- grouping
_NOT_SETTINGS = ("seed", "total_frames")  # runs that differ only in these are seeds of one experiment


def _settings(run: RunData) -> dict[str, Any]:
    return {k: v for k, v in run.config.to_dict().items() if k not in _NOT_SETTINGS}


def group_runs(runs: list[RunData]) -> list[list[RunData]]:
    """Runs with the same settings but their seed and length, in the order first seen."""
    groups: dict[str, list[RunData]] = {}
    for run in runs:
        groups.setdefault(json.dumps(_settings(run), sort_keys=True), []).append(run)
    return list(groups.values())


def group_labels(groups: list[list[RunData]]) -> list[str]:
    """A legend entry per group naming only the settings in which the groups differ."""
    settings = [_settings(group[0]) for group in groups]
    differing = [k for k in settings[0] if len({json.dumps(s.get(k)) for s in settings}) > 1]
    labels = []
    for s, group in zip(settings, groups):
        names, shown = [], [k for k in differing if k not in ("game", "preset")]
        if "preset" in differing:  # other agents: name each, and only what its run changed from its preset
            preset = make_config(s["preset"]).to_dict()
            names, shown = [s["preset"]], [k for k in shown if json.dumps(s.get(k)) != json.dumps(preset.get(k))]
        what = ", ".join(names + [f"{k}={s[k]}" for k in shown]) or s["preset"]
        seeds = ", ".join(str(run.config.seed) for run in group)
        labels.append(f"{what} (seed{'s' if len(group) > 1 else ''} {seeds})")
    return labels


# ----------------------------------------------------------------- drawing
def _figure(title: str, ylabel: str):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 4.5), dpi=110, layout="constrained")
    ax = fig.subplots()
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("emulator frames (millions)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    return fig, ax


def _millions(frames: np.ndarray) -> np.ndarray:
    return np.asarray(frames, dtype=float) / 1e6


def plot_runs(runs: list[RunData], out_dir: Path, warn=print) -> list[Path]:
    """Draw every figure for `runs` into `out_dir`; returns the files written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    games: dict[str, list[RunData]] = {}
    for run in runs:
        games.setdefault(run.config.game, []).append(run)
    for game, game_runs in games.items():
        written += _plot_game(game, game_runs, out_dir, warn)
    return written


def _plot_game(game: str, runs: list[RunData], out_dir: Path, warn) -> list[Path]:
    name = display_name(game)
    groups = group_runs(runs)
    labels = group_labels(groups)
    protocols = sorted({run.config.protocol for run in runs})
    protocol = f"{'/'.join(protocols)} protocol"
    data: dict[str, Any] = {"game": game, "protocol": protocols, "x_unit": "emulator frames",
                            "moving_average_episodes": MOVING_AVERAGE_EPISODES, "groups": []}
    last_frame = max([float(np.nanmax(r.episodes["frames"])) for r in runs if len(r.episodes["frames"])] +
                     [float(np.nanmax(r.train["frames"])) for r in runs if len(r.train["frames"])] + [1.0])
    written = []

    # --- scores
    fig, ax = _figure(f"{name}: training episodes ({protocol}, ε-greedy as trained)", "raw game score")
    for colour, label, group in zip(COLOURS * 8, labels, groups):
        entry: dict[str, Any] = {"label": label, "runs": [], "bands": {}}
        curves = []
        for run in group:
            frames, score = run.episodes["frames"], run.episodes["score"]
            average = moving_average(score)
            entry["runs"].append({"path": str(run.path), "seed": run.config.seed, "frames": frames.tolist(),
                                  "score": score.tolist(), "moving_average": average.tolist()})
            curves.append((frames, average))
            alone = len(group) == 1
            ax.plot(_millions(frames), score, color=colour, alpha=0.15, linewidth=0.6)
            ax.plot(_millions(frames), average, color=colour, alpha=1.0 if alone else 0.35,
                    linewidth=2.0 if alone else 1.0, label=label if alone else None)
        band = seed_band(curves)
        if band is not None:
            entry["bands"]["moving_average"] = band.to_dict()
            ax.plot(_millions(band.frames), band.mean, color=colour, linewidth=2.2,
                    label=f"{label}: mean of {band.seeds} seeds")
            ax.fill_between(_millions(band.frames), band.low, band.high, color=colour, alpha=0.2,
                            label="95% confidence interval")
        data["groups"].append(entry)
    if not any(len(run.episodes["frames"]) for run in runs):
        ax.text(0.5, 0.5, "no training episode has ended yet", transform=ax.transAxes, ha="center")
    data["dopamine"] = _dopamine_lines(ax, game, runs, last_frame)
    top = max([float(np.nanmax(r.episodes["score"])) for r in runs if len(r.episodes["score"])] +
              [max(np.asarray(d["mean"]) + np.asarray(d["std"])) for d in (data["dopamine"] or {}).values()] +
              [1.0])
    data["references"] = _references(ax, game, warn, top=top)
    ax.legend(fontsize=7, loc="best")
    written.append(_save(fig, out_dir / f"{name}-score.png"))

    # --- held-out average max-Q, loss, epsilon: one line per run, bands for seeds
    for column, suffix, title, ylabel in (
            ("heldout_max_q", "avg-q", f"{name}: average max-Q over the held-out states (Nature Fig. 2)",
             "average max_a Q(s, a)"),
            ("loss", "loss", f"{name}: training loss (Huber, per sample)", "loss"),
            ("epsilon", "epsilon", f"{name}: exploration ε of the behaviour policy", "ε")):
        fig, ax = _figure(f"{title} ({protocol})", ylabel)
        for colour, label, group, entry in zip(COLOURS * 8, labels, groups, data["groups"]):
            curves = []
            for run, run_entry in zip(group, entry["runs"]):
                frames, values = run.train["frames"], run.train[column]
                run_entry[column] = {"frames": frames.tolist(), "values": _finite_list(values)}
                curves.append((frames, values))
                ax.plot(_millions(frames), values, color=colour, alpha=1.0 if len(group) == 1 else 0.35,
                        label=label if len(group) == 1 else None)
            band = seed_band(curves)
            if band is not None:
                entry["bands"][column] = band.to_dict()
                ax.plot(_millions(band.frames), band.mean, color=colour, linewidth=2.0,
                        label=f"{label}: mean of {band.seeds} seeds")
                ax.fill_between(_millions(band.frames), band.low, band.high, color=colour, alpha=0.2)
        if column == "loss" and any(np.nanmin(r.train["loss"], initial=np.inf) > 0 for r in runs):
            ax.set_yscale("log")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="best")
        written.append(_save(fig, out_dir / f"{name}-{suffix}.png"))

    # --- periodic evaluations
    fig, ax = _figure(f"{name}: periodic evaluations ({protocol}, ε = "
                      f"{', '.join(sorted({f'{r.config.eval_epsilon:g}' for r in runs}))})", "raw game score")
    for colour, label, group, entry in zip(COLOURS * 8, labels, groups, data["groups"]):
        for run, run_entry in zip(group, entry["runs"]):
            e = run.evals
            run_entry["evals"] = {k: e[k].tolist() for k in ("frames", "episodes", "mean", "std", "min", "max")}
            if len(e["frames"]):
                x = _millions(e["frames"])
                ax.fill_between(x, e["min"], e["max"], color=colour, alpha=0.12)
                ax.errorbar(x, e["mean"], yerr=e["std"], color=colour, marker="o", markersize=3, capsize=2,
                            label=label)
    if not any(len(run.evals["frames"]) for run in runs):
        ax.text(0.5, 0.5, "no periodic evaluation yet", transform=ax.transAxes, ha="center")
    _references(ax, game, lambda message: None)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="best")
    written.append(_save(fig, out_dir / f"{name}-eval.png"))

    path = out_dir / f"{name}-curves.json"
    write_text(path, json.dumps(data, indent=1) + "\n")
    written.append(path)
    return written


def _finite_list(values: np.ndarray) -> list[float | None]:
    return [float(v) if math.isfinite(v) else None for v in values]


def _references(ax, game: str, warn, top: float | None = None) -> dict[str, float] | None:
    """The published random, human and Nature DQN scores as horizontal lines. With `top` (the
    highest value the data reach), a line far above it is named in a note at the top of the plot
    instead, so that an early curve is not squashed against the x axis."""
    ref = reference_scores(game)
    if ref is None:
        warn(f"note: no published scores for {display_name(game)} in the reference table; "
             f"the score plot has no reference lines")
        return None
    lines = {"random": ref.random, "human": ref.human}
    if ref.dqn_nature_mean is not None:
        lines["Nature DQN (Mnih et al. 2015, 200M frames)"] = ref.dqn_nature_mean
    limit = None if top is None else 2.5 * max(top, max(lines.values()) / 100)
    above = []
    for (label, value), style in zip(lines.items(), (":", "--", "-.")):
        if limit is not None and value > limit:
            above.append(f"{label} {value:g}")
            continue
        ax.axhline(value, color="grey", linestyle=style, linewidth=1.0, label=f"{label}: {value:g}")
    if above:
        ax.set_ylim(top=limit)
        ax.text(0.01, 0.98, "above this scale: " + "; ".join(above), transform=ax.transAxes, va="top",
                fontsize=7, color="dimgrey")
    return lines


def _dopamine_lines(ax, game: str, runs: list[RunData], last_frame: float) -> dict[str, Any] | None:
    agents = {DOPAMINE_AGENT.get(run.config.preset) for run in runs} - {None}
    drawn = {}
    for agent in sorted(agents):
        curve = dopamine_curve(game, agent)
        if curve is None:
            continue
        keep = curve["frames"] <= max(last_frame, curve["frames"][0])  # at least its first iteration
        x, mean, std = curve["frames"][keep], curve["mean"][keep], curve["std"][keep]
        label = DOPAMINE_LABEL.format(agent=agent, seeds=int(curve["seeds"][0]))
        ax.plot(_millions(x), mean, color="black", linewidth=1.2, marker=".", label=label)
        ax.fill_between(_millions(x), mean - std, mean + std, color="black", alpha=0.08)
        drawn[agent] = {"label": label, "frames": x.tolist(), "mean": mean.tolist(), "std": std.tolist()}
    return drawn or None


def _save(fig, path: Path) -> Path:
    from atari_dqn.files import atomic_write

    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    return path
