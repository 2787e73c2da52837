"""One page per run: `atari-dqn report RUN [RUN ...]` writes a self-contained HTML page.

The page opens with no network connection: its pictures and the video lie beside it, in the same
directory, and it loads nothing else. For each run it shows what was trained (game, preset,
protocol, frames, seed, training time and every setting that differs from the preset), the training curves
(`plot`), the final evaluation against random, human and Nature DQN with the human-normalized
score, the inspect views and video when the run has them (`inspect`), and the settings in which
the run departs from the paper. With runs of several games it adds a table of human-normalized
scores with their median and interquartile mean, each with a stratified-bootstrap 95% interval
(Agarwal et al. 2021, as the `rliable` package computes them).

A MinAtar run is compared as its papers report: by its training return (the mean of the last 100
training episodes, exploration on) at the published frame count, beside Young & Tian's DQN and
random play; its evaluation is shown too, but has no published counterpart. Several MinAtar runs
get a table of run against paper per game (mean ± standard error over seeds, by agent).
"""

from __future__ import annotations

import html
import json
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from atari_dqn.config import AGENT_SUMMARIES, PRESETS, is_minatar, make_config
from atari_dqn.envs.ale import PROTOCOLS
from atari_dqn.envs.games import display_name
from atari_dqn.envs.scores import human_normalized, minatar_reference, minatar_table, reference_scores
from atari_dqn.files import write_text
from atari_dqn.runs import rundir
from atari_dqn.runs.rundata import RunData
from atari_dqn.views.plots import plot_runs
from atari_dqn.views.statistics import (BOOTSTRAP_REPS, duration, iqm, median_of_game_means,
                                        stratified_bootstrap_ci, training_return, training_seconds)

INSPECT_FILES = ("extremes.png", "value-trace.png", "tsne.png", "saliency.png", "episode.mp4")


@dataclass
class RunSummary:
    run: RunData
    frames: int
    evaluation: dict[str, Any] | None  # the eval-*.json the report shows
    evaluation_file: str | None
    damaged: list[tuple[str, str]] = field(default_factory=list)  # (eval-*.json, what is wrong) left out

    @property
    def human_normalized(self) -> float | None:
        ref = reference_scores(self.run.config.game)
        if ref is None or self.evaluation is None:
            return None
        return human_normalized(float(self.evaluation["mean"]), ref)


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def evaluation_problem(data: Any) -> str | None:
    """What keeps `data` (an eval-*.json, parsed) from being a final evaluation result, or None."""
    if not isinstance(data, dict):
        return "not an evaluation result: not a JSON object"
    if data.get("partial"):
        return "an interrupted evaluation's partial result, not a final one"
    missing = [key for key in ("protocol", "scores", "mean", "std", "epsilon") if key not in data]
    if missing:
        return f"not an evaluation result: no {', '.join(repr(key) for key in missing)}"
    if not isinstance(data["protocol"], dict) or not isinstance(data["protocol"].get("name"), str):
        return "'protocol' has no name"
    if not isinstance(data["scores"], list) or not data["scores"] or not all(map(_number, data["scores"])):
        return "'scores' is not a list of numbers"
    for key in ("mean", "std", "epsilon"):
        if not _number(data[key]):
            return f"'{key}' is not a number"
    return None


def read_evaluation(path: Path) -> tuple[dict[str, Any] | None, str | None]:
    """An eval-*.json: (its result, None), or (None, why it cannot be shown)."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        return None, "not valid JSON: not UTF-8 text"
    except OSError as e:
        return None, f"cannot be read: {e.strerror or e}"
    if not text.strip():
        return None, "empty"
    try:
        data = json.loads(text)
    except ValueError as e:
        where = f": it goes wrong at line {e.lineno}, column {e.colno}" if isinstance(e, json.JSONDecodeError) else ""
        return None, f"not valid JSON{where}"
    problem = evaluation_problem(data)
    return (None, problem) if problem else (data, None)


def trained_frames(run: RunData) -> int:
    """How many frames the run has trained: its summary.json's count (written at its end), else its
    last train.csv row or last ended episode, whichever is further."""
    frames = max([int(np.nanmax(column)) for column in (run.train["frames"], run.episodes["frames"])
                  if len(column)], default=0)
    try:
        frames = max(frames, int(json.loads((run.path / rundir.SUMMARY_FILE).read_text())["frames"]))
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return frames


def summarize(run: RunData, warn=print) -> RunSummary:
    """How far the run trained, and its final evaluation: the eval-*.json of its own protocol with
    the most episodes (then the newest). A file that does not read as a final result (damaged,
    cut short, or an interrupted evaluation's) is left out, named in `damaged` and through `warn`;
    `partial-eval-*.json` (what an interrupted `eval` keeps) is never read."""
    frames = trained_frames(run)
    candidates, damaged = [], []
    for path in sorted(run.path.glob(rundir.EVAL_GLOB)):
        data, problem = read_evaluation(path)
        if data is None:
            damaged.append((path, problem))
            continue
        try:
            mtime = path.stat().st_mtime
        except OSError:
            mtime = 0.0
        candidates.append((data["protocol"]["name"] == run.config.protocol, len(data["scores"]), mtime, path, data))
    chosen = max(candidates, key=lambda c: c[:3]) if candidates else None
    for path, problem in damaged:
        what = "is damaged" if not problem.startswith("an interrupted") else "is left out"
        instead = f"the report shows {chosen[3].name} instead" if chosen else "the report has no final evaluation to show"
        warn(f"warning: {path} {what} ({problem}); {instead}")
    damaged_names = [(path.name, problem) for path, problem in damaged]
    if chosen is None:
        return RunSummary(run, frames, None, None, damaged_names)
    *_, path, data = chosen
    return RunSummary(run, frames, data, path.name, damaged_names)


def differing_settings(run: RunData) -> list[tuple[str, Any, Any]]:
    """(setting, this run's value, the preset's) for every setting the run changed."""
    preset = make_config(run.config.preset).to_dict()
    return [(k, v, preset[k]) for k, v in run.config.to_dict().items()
            if k not in ("game", "seed", "preset") and v != preset[k]]


def paper_deviations(run: RunData) -> list[str]:
    """The ways this run departs from Mnih et al. 2015 (a MinAtar run: from its agent's paper), in
    words (docs/deviations.md has them all)."""
    if is_minatar(run.config.game):
        return _minatar_deviations(run)
    nature = make_config("nature").to_dict()
    out = []
    for key, value in run.config.to_dict().items():
        if key in ("game", "seed", "preset", "total_frames", "precision", "fire_reset") or value == nature[key]:
            continue
        out.append(f"{key} = {value} (the paper: {nature[key]})")
    if run.config.total_frames < nature["total_frames"]:
        out.append(f"trained for {run.config.total_frames:,} frames, {run.config.total_frames / 2e6:.2g}% of the "
                   f"paper's 200,000,000")
    if run.config.preset in PRESETS and run.config.preset != "nature":
        out.append(f"the {run.config.preset} agent: {AGENT_SUMMARIES[run.config.preset]}")
    out.append(f"precision {run.config.precision}: on CPUs with native bfloat16 the convolutions and the 512-unit layer run in "
               f"bfloat16 autocast (measured to change no greedy action of a trained network)")
    out.append("evaluation during training: 5 episodes every 1M frames (the paper's released code: 125,000 "
               "steps every 250,000 agent steps)")
    return out


# ----------------------------------------------------------------- the page
def write_report(runs: list[RunData], out: Path, warn=print) -> Path:
    """The page and everything it shows, in `out`; returns the page's path."""
    out.mkdir(parents=True, exist_ok=True)
    summaries = [summarize(run, warn) for run in runs]
    sections = []
    figures = plot_runs(runs, out / "curves", warn=warn)
    if len(runs) > 1:
        sections.append(_aggregate_section(summaries))
    for i, summary in enumerate(summaries):
        sections.append(_run_section(summary, out, f"run{i + 1}", figures if len(runs) == 1 else None))
    if len(runs) > 1:
        sections.append("<h2>Training curves</h2>" + "".join(
            _figure(f"curves/{p.name}", p.stem) for p in figures if p.suffix == ".png"))
    games = sorted({display_name(r.config.game) for r in runs})
    title = f"atari-dqn report: {', '.join(games)}"
    page = PAGE.format(title=html.escape(title), body="\n".join(sections))
    path = out / "index.html"
    write_text(path, page)
    return path


def _figure(src: str, caption: str) -> str:
    return f'<figure><img src="{html.escape(src)}" alt="{html.escape(caption)}"><figcaption>' \
           f'{html.escape(caption)}</figcaption></figure>'


def _table(rows: list[list[str]], header: list[str]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _minatar_deviations(run: RunData) -> list[str]:
    c = run.config
    paper = make_config(c.preset) if c.preset in PRESETS else c
    out = [f"the {c.preset} agent: {AGENT_SUMMARIES.get(c.preset, 'not a known agent')}"]
    out += [f"{k} = {v} (the paper: {p})" for k, v, p in differing_settings(run) if k != "total_frames"]
    if c.total_frames < paper.total_frames:
        out.append(f"trained for {c.total_frames:,} frames of the paper's {paper.total_frames:,}")
    out.append("each episode starts with MinAtar's sticky last action 0 (its own reset keeps the previous "
               "episode's), so that an episode follows from its seed and actions (exact resume)")
    cap = PROTOCOLS["minatar"].eval_max_episode_frames
    out.append(f"evaluation episodes are capped at {cap:,} frames (the papers evaluate none; training has no cap)")
    out.append("the convolution's features are flattened position-major (as Dopamine's networks do), not "
               "filter-major as torch's: the same function up to an ordering of the next layer's inputs")
    return out


def _run_section(summary: RunSummary, out: Path, slug: str, figures: list[Path] | None) -> str:
    run, c = summary.run, summary.run.config
    name = display_name(c.game)
    parts = [f"<h2>{html.escape(name)}: {html.escape(run.name)}</h2>"]
    trained = [["game", f"{name} ({c.game})"], ["agent", f"DQN, {c.preset} preset"],
               ["protocol", c.protocol], ["trained", f"{summary.frames:,} frames of {c.total_frames:,} "
                                                     f"({summary.frames // c.action_repeat_frames:,} agent steps)"],
               ["seed", str(c.seed)], ["run directory", str(run.path)]]
    seconds = training_seconds(run.train["frames"], run.train["frames_per_s"])
    if seconds is not None:
        trained.insert(4, ["training time", f"about {duration(seconds)} of wall time (the rates train.csv "
                                            f"logs, summed over the run's sessions)"])
    parts.append(_table(trained, ["what", "value"]))
    changed = differing_settings(run)
    parts.append("<h3>Settings changed from the preset</h3>" + (
        _table([[k, v, p] for k, v, p in changed], ["setting", "this run", f"{c.preset} preset"]) if changed
        else "<p>None: every setting is the preset's.</p>"))
    if is_minatar(c.game):
        parts.append("<h3>Training return against the paper</h3>" + _minatar_return(run, summary.frames))
    parts.append("<h3>Final evaluation</h3>" + _evaluation(summary))
    if figures is not None:
        parts.append("<h3>Training curves</h3>" + "".join(
            _figure(f"curves/{p.name}", p.stem) for p in figures if p.suffix == ".png"))
    parts.append("<h3>Inside the network</h3>" + _inspect_views(run, out, slug))
    parts.append("<h3>Where this run departs from the paper</h3><ul>" + "".join(
        f"<li>{html.escape(d)}</li>" for d in paper_deviations(run)) + "</ul>")
    return "<section>" + "\n".join(parts) + "</section>"


def published_frames(run: RunData) -> int:
    """Where a MinAtar run's return is read: at its paper's length (Young & Tian's 5M frames for
    minatar-dqn, Revisiting Rainbow's 10M for the others: the preset's total_frames), or its own end."""
    return PRESETS.get(run.config.preset, {}).get("total_frames", run.config.total_frames)


def _minatar_return(run: RunData, run_frames: int) -> str:
    """The run's training return at its paper's frame count (or where it stands) against the paper's.
    `run_frames`: the frames the run has trained (`trained_frames`)."""
    frames, length = published_frames(run), run.config.total_frames
    at = training_return(run.episodes["frames"], run.episodes["score"], frames)
    dqn, random = minatar_reference(run.config.game, "dqn"), minatar_reference(run.config.game, "random")
    if run_frames >= frames:
        short = ""
    elif length >= frames:
        short = f" (the run has not reached {frames:,} frames yet)"
    elif run_frames >= length:  # a run set shorter than the paper's, and finished
        short = f" (the run ended at {length:,} frames, short of the paper's {frames:,})"
    else:
        short = f" (the run has not reached its {length:,} frames yet; the paper's run is {frames:,})"
    rows = [["this run", "" if at is None else f"{at[0]:.2f}",
             "no training episode has ended yet" if at is None else
             f"mean of the last {at[1]} training episodes by {min(frames, run_frames):,} frames" + short]]
    if dqn is not None:
        rows.append([dqn.label, f"≈{dqn.value:g}", f"{dqn.statistic}; {dqn.seeds} seeds; {dqn.approximate}"])
    if random is not None:
        rows.append(["random", f"{random.value:g}", random.statistic])
    return _table(rows, ["agent", "training return", "how"]) + (
        "<p class=note>MinAtar's papers report training returns (the agent's exploration on), so this is the "
        "comparison with them; Revisiting Rainbow (Obando-Ceron & Castro 2021) publishes figures only.</p>")


def _evaluation(summary: RunSummary) -> str:
    e = summary.evaluation
    left_out = "".join(
        f"<p class=note><b>{html.escape(name)} "
        f"{'is left out' if problem.startswith('an interrupted') else 'is damaged'}</b>: {html.escape(problem)}."
        f"{'' if e is None else ' Shown instead: ' + html.escape(summary.evaluation_file or '') + '.'}</p>"
        for name, problem in summary.damaged)
    play = f"<code>atari-dqn eval {html.escape(str(summary.run.path))}</code>"
    if e is None and summary.damaged:
        return left_out + f"<p>No readable final evaluation: {play} plays one again.</p>"
    if e is None:
        return f"<p>No final evaluation yet: {play} plays it.</p>"
    rows = [["this run", f"{e['mean']:.1f} ± {e['std']:.1f}",
             f"{len(e['scores'])} episodes, ε = {e['epsilon']:g}, {e['protocol']['name']} protocol"]]
    ref = reference_scores(summary.run.config.game)
    if ref is not None:
        rows += [["random", f"{ref.random:g}", "57-game no-op baselines"],
                 ["human", f"{ref.human:g}", "57-game no-op baselines"]]
        if ref.dqn_nature_mean is not None:
            rows.append(["Nature DQN", f"{ref.dqn_nature_mean:g} ± {ref.dqn_nature_std:g}",
                         "Mnih et al. 2015, 200M frames"])
    text = _table(rows, ["agent", "score", "how"])
    if summary.human_normalized is not None:
        text += f"<p>Human-normalized score: <b>{summary.human_normalized:.1f}%</b> (0% random, 100% human).</p>"
    elif is_minatar(summary.run.config.game):
        text += "<p>MinAtar's papers publish training returns, not evaluation scores: see the training return above.</p>"
    else:
        text += "<p>No published scores for this game: no human-normalized score.</p>"
    return text + f"<p class=note>From {html.escape(summary.evaluation_file or '')}.</p>" + left_out


def _inspect_views(run: RunData, out: Path, slug: str) -> str:
    source = run.path / rundir.INSPECT_DIR
    present = [name for name in INSPECT_FILES if (source / name).is_file()]
    if not present:
        return (f"<p>Not inspected yet: <code>atari-dqn inspect {html.escape(str(run.path))}</code> records the "
                f"extreme-Q frames, the value trace, saliency and a video.</p>")
    target = out / slug
    target.mkdir(exist_ok=True)
    parts = []
    try:
        seen = json.loads((source / rundir.INSPECT_FILE).read_text())
        weights, trained = seen["weights"], seen["weights"].get("frames")
        parts.append(f"<p class=note>Inspected: {seen['episodes']} episode(s), scores "
                     f"{', '.join(f'{x:g}' for x in seen['scores'])}, {seen['protocol']} protocol, ε = "
                     f"{seen['epsilon']:g}, with {html.escape(str(weights['path']))}"
                     f"{f' ({trained:,} frames)' if trained else ''}.</p>")
    except (OSError, ValueError, KeyError, TypeError):
        pass
    for name in present:
        shutil.copyfile(source / name, target / name)
        if name.endswith(".mp4"):
            parts.append(f'<figure><video controls muted preload="metadata" src="{slug}/{name}"></video>'
                         f'<figcaption>the first inspected episode, Q of each action beside the screen'
                         f'</figcaption></figure>')
        else:
            parts.append(_figure(f"{slug}/{name}", name.removesuffix(".png").replace("-", " ")))
    return "".join(parts)


def minatar_results(runs: list[RunData]) -> tuple[dict[str, dict[str, list[float]]], dict[tuple[str, str], int]]:
    """Each MinAtar run's training return at its paper's frame count (or its end, before it), by
    game and agent (runs with no ended episode left out); and the fewest frames each game and
    agent's runs were read at."""
    results: dict[str, dict[str, list[float]]] = {}
    frames: dict[tuple[str, str], int] = {}
    for run in runs:
        if not is_minatar(run.config.game):
            continue
        limit = published_frames(run)
        at = training_return(run.episodes["frames"], run.episodes["score"], limit)
        if at is not None:
            key = (run.config.game, run.config.preset)
            results.setdefault(key[0], {}).setdefault(key[1], []).append(at[0])
            reached = min(limit, trained_frames(run))
            frames[key] = min(frames.get(key, reached), reached)
    return results, frames


def _aggregate_section(summaries: list[RunSummary]) -> str:
    minatar, frames = minatar_results([s.run for s in summaries])
    table = ""
    if minatar:
        header, _, *rows = [[cell.strip() for cell in line.strip("|").split("|")]
                            for line in minatar_table(minatar, frames).splitlines()]
        table = ("<h2>MinAtar: run against paper</h2>" + _table(rows, header) +
                 "<p class=note>Training returns (the mean of the last 100 training episodes) at each agent's "
                 "paper's frame count, or where its runs stand before it (the frames column); ± the standard "
                 "error over seeds. Young & Tian's values are read from "
                 "their figure (about ±5%).</p>")
    summaries = [s for s in summaries if not is_minatar(s.run.config.game)]
    if not summaries:
        return table
    return table + _atari_aggregate(summaries)


def _atari_aggregate(summaries: list[RunSummary]) -> str:
    by_game: dict[str, list[float]] = {}
    rows = []
    for s in summaries:
        hns = s.human_normalized
        rows.append([display_name(s.run.config.game), s.run.name, s.run.config.seed,
                     "" if s.evaluation is None else f"{s.evaluation['mean']:.1f}",
                     "" if hns is None else f"{hns:.1f}%"])
        if hns is not None:
            by_game.setdefault(s.run.config.game, []).append(hns)
    text = "<h2>Across games</h2>" + _table(rows, ["game", "run", "seed", "final score", "human-normalized"])
    if len(by_game) < 2:
        return text + "<p>Aggregates need evaluated runs of at least two games with published scores.</p>"
    groups = [np.asarray(v) for v in by_game.values()]
    scores = np.concatenate(groups)
    lines = []
    for label, statistic in (("median", median_of_game_means), ("interquartile mean (IQM)", iqm)):
        low, high = stratified_bootstrap_ci(groups, statistic)
        lines.append([label, f"{statistic(groups):.1f}%", f"[{low:.1f}%, {high:.1f}%]"])
    return text + _table(lines, ["human-normalized", "value", "95% interval (stratified bootstrap)"]) + (
        f"<p class=note>Over {len(scores)} runs of {len(groups)} games; {BOOTSTRAP_REPS:,} bootstrap samples "
        f"resampling runs within each game (Agarwal et al. 2021).</p>")


PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>
body {{ font-family: sans-serif; max-width: 1150px; margin: 2em auto; color: #222; line-height: 1.4; }}
table {{ border-collapse: collapse; margin: 0.6em 0; }}
td, th {{ border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; }}
figure {{ margin: 1em 0; }} img, video {{ max-width: 100%; }}
figcaption, .note {{ color: #666; font-size: 0.85em; }}
section {{ border-top: 2px solid #ddd; margin-top: 2em; }}
</style>
</head>
<body>
<h1>{title}</h1>
<p class=note>Written by atari-dqn; every picture and the video lie beside this page.</p>
{body}
<pre id="page-check" hidden></pre>
<script>
// For the test: once everything has loaded, say which pictures or videos failed to.
window.addEventListener("error", e => {{  // capture: failed pictures and videos report here too
  document.body.dataset.errors = (document.body.dataset.errors || "") + (e.message || ("cannot load " + (e.target.src || e.target))) + ";";
}}, true);
window.addEventListener("load", () => {{
  const broken = [...document.images].filter(i => !i.complete || i.naturalWidth === 0).map(i => i.src);
  const videos = [...document.querySelectorAll("video")];
  const settle = () => {{
    const bad = videos.filter(v => v.error || v.readyState < 1).map(v => v.src + (v.error ? " error " + v.error.code : ""));
    document.getElementById("page-check").textContent = JSON.stringify({{
      images: document.images.length, broken, videos: videos.length, badVideos: bad,
      errors: document.body.dataset.errors || "" }});
  }};
  Promise.all(videos.map(v => v.readyState >= 1 || v.error ? null :
    new Promise(r => {{ v.addEventListener("loadedmetadata", r); v.addEventListener("error", r); }})))
    .then(settle);
}});
</script>
</body>
</html>
"""
