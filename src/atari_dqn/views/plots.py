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
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from atari_dqn.config import make_config
from atari_dqn.envs.games import display_name
from atari_dqn.config import is_minatar
from atari_dqn.envs.scores import minatar_scores, pqn_scores, reference_scores
from atari_dqn.files import write_text
from atari_dqn.runs.rundata import RunData
from atari_dqn.views.statistics import MOVING_AVERAGE_EPISODES, moving_average, seed_band

# Which of Dopamine's agents a preset's agent is, for the orientation curve.
DOPAMINE_AGENT = {"nature": "DQN", "report": "DQN", "c51": "C51", "qrdqn": "QR-DQN", "iqn": "IQN",
                  "rainbow": "Rainbow", "dopamine-rainbow": "Rainbow"}
DOPAMINE_LABEL = "Dopamine {agent} (sticky actions 0.25, training returns, {seeds} seeds)"
COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive")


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
    file = f"{name}-score.png"
    fig, ax = _figure(f"{name}: training episodes ({protocol}, ε-greedy as trained)", "raw game score")
    xs: list[np.ndarray] = []
    for colour, label, group in zip(COLOURS * 8, labels, groups):
        entry: dict[str, Any] = {"label": label, "runs": [], "bands": {}}
        curves = []
        for run in group:
            frames, score = run.episodes["frames"], run.episodes["score"]
            average = moving_average(score)
            entry["runs"].append({"path": str(run.path), "seed": run.config.seed, "frames": frames.tolist(),
                                  "score": score.tolist(), "moving_average": average.tolist()})
            curves.append((frames, average))
        band = seed_band(curves)
        alone = band is None  # one seed, or seeds without a common span: each drawn bold
        for run, (frames, average) in zip(group, curves):
            if not np.isfinite(average).any():
                warn(f"note: {file}: not enough data yet for {run.path} (no training episode in its episodes.csv "
                     f"has ended)")
                continue
            _draw(ax, xs, frames, run.episodes["score"], color=colour, alpha=0.15, linewidth=0.6)
            _draw(ax, xs, frames, average, color=colour, alpha=1.0 if alone else 0.35,
                  linewidth=2.0 if alone else 1.0, label=label if alone else None)
            if alone:
                label = None  # the group's legend entry, once
        if band is not None:
            entry["bands"]["moving_average"] = band.to_dict()
            ax.plot(_millions(band.frames), band.mean, color=colour, linewidth=2.2,
                    label=f"{label}: mean of {band.seeds} seeds")
            ax.fill_between(_millions(band.frames), band.low, band.high, color=colour, alpha=0.2,
                            label="95% confidence interval")
        data["groups"].append(entry)
    data["dopamine"] = _dopamine_lines(ax, game, runs, last_frame, xs)
    data["pqn_published"] = _pqn_points(ax, game, runs)
    top = max([float(np.nanmax(r.episodes["score"])) for r in runs if len(r.episodes["score"])] +
              [max(np.asarray(d["mean"]) + np.asarray(d["std"])) for d in (data["dopamine"] or {}).values()] +
              [1.0])
    data["references"] = _references(ax, game, warn, top=top)
    _frame_axis(ax, xs, last_frame, empty=not any(len(run.episodes["frames"]) for run in runs),
                note="not enough data yet: no training episode has ended")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="best")
    written.append(_save(fig, out_dir / file))

    # --- held-out average max-Q, loss, epsilon: one line per run, bands for seeds
    for column, suffix, title, ylabel in (
            ("heldout_max_q", "avg-q", f"{name}: average max-Q over the held-out states (Nature Fig. 2)",
             "average max_a Q(s, a)"),
            ("loss", "loss", f"{name}: training loss (Huber, per sample)", "loss"),
            ("epsilon", "epsilon", f"{name}: exploration ε of the behaviour policy", "ε")):
        file = f"{name}-{suffix}.png"
        fig, ax = _figure(f"{title} ({protocol})", ylabel)
        xs = []
        for colour, label, group, entry in zip(COLOURS * 8, labels, groups, data["groups"]):
            curves = []
            for run, run_entry in zip(group, entry["runs"]):
                frames, values = run.train["frames"], run.train[column]
                run_entry[column] = {"frames": frames.tolist(), "values": _finite_list(values)}
                curves.append((frames, values))
            band = seed_band(curves)
            alone = band is None
            for run, (frames, values) in zip(group, curves):
                if not np.isfinite(values).any():
                    warn(f"note: {file}: not enough data yet for {run.path} ("
                         f"{'its train.csv has no rows yet' if not len(values) else f'no {column} in its train.csv yet'})")
                    continue
                _draw(ax, xs, frames, values, color=colour, alpha=1.0 if alone else 0.35,
                      label=label if alone else None)
                if alone:
                    label = None
            if band is not None:
                entry["bands"][column] = band.to_dict()
                ax.plot(_millions(band.frames), band.mean, color=colour, linewidth=2.0,
                        label=f"{label}: mean of {band.seeds} seeds")
                ax.fill_between(_millions(band.frames), band.low, band.high, color=colour, alpha=0.2)
        losses = np.concatenate([r.train["loss"] for r in runs])
        losses = losses[np.isfinite(losses)]
        if column == "loss" and len(losses) and losses.min() > 0:
            ax.set_yscale("log")
        _frame_axis(ax, xs, last_frame, empty=not xs, note=f"not enough data yet: no {column} logged")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="best")
        written.append(_save(fig, out_dir / file))

    # --- periodic evaluations
    fig, ax = _figure(f"{name}: periodic evaluations ({protocol}, ε = "
                      f"{', '.join(sorted({f'{r.config.eval_epsilon:g}' for r in runs}))})", "raw game score")
    file = f"{name}-eval.png"
    xs = []
    for colour, label, group, entry in zip(COLOURS * 8, labels, groups, data["groups"]):
        for run, run_entry in zip(group, entry["runs"]):
            e = run.evals
            run_entry["evals"] = {k: e[k].tolist() for k in ("frames", "episodes", "mean", "std", "min", "max")}
            if not len(e["frames"]):
                period = run.config.eval_period_frames
                warn(f"note: {file}: not enough data yet for {run.path} (no periodic evaluation in its evals.csv; "
                     f"one runs every {period:,} frames)" if period else
                     f"note: {file}: nothing to draw for {run.path} (it runs no periodic evaluation: "
                     f"eval_period_frames = 0)")
                continue
            x = _millions(e["frames"])
            xs.append(x)
            ax.fill_between(x, e["min"], e["max"], color=colour, alpha=0.12)
            ax.errorbar(x, e["mean"], yerr=e["std"], color=colour, marker="o", markersize=3, capsize=2,
                        label=label)
            label = None  # the group's legend entry, once
    _references(ax, game, lambda message: None)
    _frame_axis(ax, xs, last_frame, empty=not xs, note="not enough data yet: no periodic evaluation")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="best")
    written.append(_save(fig, out_dir / file))

    path = out_dir / f"{name}-curves.json"
    write_text(path, json.dumps(data, indent=1) + "\n")
    written.append(path)
    return written


def _draw(ax, xs: list[np.ndarray], frames: np.ndarray, values: np.ndarray, **style) -> None:
    """One run's curve, its frames added to `xs`. A point without a drawn neighbour (the only one
    logged yet, say) gets a marker: a line through one point draws nothing."""
    x, y = _millions(frames), np.asarray(values, dtype=float)
    finite = np.isfinite(x) & np.isfinite(y)
    lonely = finite & ~np.r_[False, finite[:-1]] & ~np.r_[finite[1:], False]
    if lonely.any():
        style.update(marker="o", markersize=4, markevery=np.flatnonzero(lonely).tolist())
    ax.plot(x, y, **style)
    xs.append(x[finite])


def _frame_axis(ax, xs: list[np.ndarray], last_frame: float, *, empty: bool, note: str) -> None:
    """The x axis from 0 when the curves drawn span no frames (nothing, or one point in time, which
    matplotlib would centre in a span of a few frames); with none of the runs' data (`empty`), `note`
    in the middle."""
    x = np.concatenate(xs) if xs else np.array([])
    if empty:
        ax.text(0.5, 0.5, note, transform=ax.transAxes, ha="center")
    if not len(x):
        ax.set_xlim(0, _millions(max(last_frame, 1e6)))
        ax.set_yticks([])
    elif x.min() == x.max():
        ax.set_xlim(0, max(x.max() * 1.25, 1e-6))


def _finite_list(values: np.ndarray) -> list[float | None]:
    return [float(v) if math.isfinite(v) else None for v in values]


def _references(ax, game: str, warn, top: float | None = None) -> dict[str, float] | None:
    """The published random, human and Nature DQN scores as horizontal lines. With `top` (the
    highest value the data reach), a line far above it is named in a note at the top of the plot
    instead, so that an early curve is not squashed against the x axis. A MinAtar game: random
    play as a line, the published returns as points at their frame counts (`_minatar_references`)."""
    if is_minatar(game):
        return _minatar_references(ax, game)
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


def _minatar_references(ax, game: str) -> dict[str, float] | None:
    """MinAtar's published returns (Young & Tian 2019, read from their figure: approximate) as
    points at their frame counts, with a bar of the figure's reading error (5% of the value's
    axis, taken as 5% of the value), and random play as a line."""
    drawn: dict[str, float] = {}
    rows = [r for r in minatar_scores(game) if r.agent in ("dqn", "dqn-no-replay", "random")]  # the DQN family
    for row, marker in zip(sorted(rows, key=lambda r: r.agent), "osD^v"):
        label = f"{row.label}: ≈{row.value:g}" + (f" ({row.seeds} seeds, read from their figure)"
                                                    if row.approximate else "")
        if row.frames is None:
            ax.axhline(row.value, color="grey", linestyle=":", linewidth=1.0, label=label)
        else:
            ax.errorbar([_millions(np.array([row.frames]))[0]], [row.value], yerr=[0.05 * row.value],
                        color="black" if row.agent == "dqn" else "grey", marker=marker, markersize=6,
                        linestyle="none", capsize=3, label=label)
        drawn[row.label] = row.value
    return drawn or None


def _dopamine_lines(ax, game: str, runs: list[RunData], last_frame: float,
                    xs: list[np.ndarray]) -> dict[str, Any] | None:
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
        xs.append(_millions(x))
        ax.fill_between(_millions(x), mean - std, mean + std, color="black", alpha=0.08)
        drawn[agent] = {"label": label, "frames": x.tolist(), "mean": mean.tolist(), "std": std.tolist()}
    return drawn or None


def _pqn_points(ax, game: str, runs: list[RunData]) -> list[dict[str, Any]] | None:
    """CleanRL's published PQN training returns as points at their frame counts, for PQN runs (the
    curve's readings with a 5% bar, the table's values with their standard deviation over seeds)."""
    if not any(run.config.algorithm == "pqn" for run in runs):
        return None
    drawn = []
    for row in pqn_scores(game):
        error = 0.05 * abs(row.score) if row.approximate else (row.std or 0.0)
        ax.errorbar([row.frames / 1e6], [row.score], yerr=[error], color="black", marker="s" if row.approximate else "D",
                    markersize=5, linestyle="none", capsize=3, label=f"{row.label} ({row.seeds} seeds)")
        drawn.append({"label": row.label, "frames": row.frames, "score": row.score, "error": error})
    return drawn or None


def _save(fig, path: Path) -> Path:
    from atari_dqn.files import atomic_write

    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    return path
