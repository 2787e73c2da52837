"""Copy training runs into results/ (what the README's result tables are read from) and print their rows.

For each run directory: its config.json, CSV logs, summary.json and finished evaluations; then, if
the run has not reached its frame count, its newest complete checkpoint (so that a later session, on
another machine, can resume it from the repository), or, if it has, its model file and no checkpoint.
Tensorboard files and older checkpoints stay behind. The copy goes to results/SUITE/GAME-AGENT-seedN,
replacing what was there, through a temporary folder beside it, so an interrupted copy leaves the old
one whole.

Then it prints, per run, the cells of the README table that tests/test_docs.py checks against these
logs (training return, at frames) and the running time: train.csv's rows, each span of frames over
the rate it logged, with rows slower than 0.3 of the run's median rate (a process paused with
SIGSTOP while the test suite ran) counted at the median rate. For the minatar suite it then prints
the table over seeds: each game's finished `minatar-dqn` runs in results/minatar, mean ± standard error.

A checkpoint goes into the repository's history each time a run is kept, so an unfinished run
costs its checkpoint's size per session: about 5 MB for `minatar-dqn` (its replay memory included),
21-23 MB for Revisiting Rainbow's Rainbow (1.1M parameters, their Adam moments and the target copy,
18.7 MB, and its replay memory). `--logs-only` keeps the logs and neither checkpoint nor model, for
a run that will not be resumed on another machine: it then resumes only from its own machine's disk.

To resume a kept run elsewhere: copy its folder out of the repository and resume the copy,
    cp -r results/minatar/MinAtar-Asterix-minatar-dqn-seed0 /work/minatar-runs/
    OMP_NUM_THREADS=1 atari-dqn train --resume /work/minatar-runs/MinAtar-Asterix-minatar-dqn-seed0 --no-progress

Usage: python scripts/keep_results.py RUN_DIR [RUN_DIR ...] [--suite minatar] [--logs-only]
"""

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

from atari_dqn.envs.games import display_name
from atari_dqn.runs import checkpoint, rundir
from atari_dqn.runs.rundata import load_run
from atari_dqn.envs.scores import minatar_table
from atari_dqn.views.report import minatar_results, published_frames, trained_frames
from atari_dqn.views.statistics import training_return, training_seconds

ROOT = Path(__file__).resolve().parent.parent


def running_seconds(frames: np.ndarray, rates: np.ndarray) -> float:
    """Seconds of training from train.csv (`training_seconds`), a row paused by SIGSTOP counted at the median rate."""
    rates = np.asarray(rates, dtype=float)
    if len(rates) == 0:
        return 0.0
    median = float(np.median(rates))
    return training_seconds(frames, np.where(rates < 0.3 * median, median, rates)) or 0.0


def keep(run_dir: Path, suite: str, root: Path = ROOT, logs_only: bool = False) -> Path:
    """Copy one run into ROOT/results/SUITE/NAME (with `logs_only`, no checkpoint or model); returns the new folder."""
    if rundir.marker(run_dir / rundir.CONFIG_FILE) is None:
        raise SystemExit(f"{run_dir} is not an atari-dqn run directory (no config.json of one)")
    run = load_run(run_dir)
    name = rundir.default_run_dir(run.config).name
    dest = root / "results" / suite / name
    tmp = dest.with_name(f".{name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    names = [rundir.CONFIG_FILE, rundir.SUMMARY_FILE, *(f"{n}.csv" for n in rundir.LOG_NAMES)]
    for path in [run_dir / n for n in names] + sorted(run_dir.glob(rundir.EVAL_GLOB)):
        if path.is_file():
            shutil.copy2(path, tmp / path.name)
    if logs_only:
        pass  # the logs above are all that is kept
    elif trained_frames(run) >= run.config.total_frames:
        if (run_dir / rundir.MODEL_FILE).is_file():
            shutil.copy2(run_dir / rundir.MODEL_FILE, tmp / rundir.MODEL_FILE)
    else:
        newest = checkpoint.complete_checkpoints(run_dir)
        if not newest:
            raise SystemExit(f"{run_dir} has no complete checkpoint to keep (stop it with Ctrl-C or SIGINT first)")
        shutil.copytree(newest[-1], tmp / rundir.CHECKPOINTS_DIR / newest[-1].name)
    if dest.exists():
        old = dest.with_name(f".{name}.old")
        shutil.rmtree(old, ignore_errors=True)
        dest.rename(old)
        tmp.rename(dest)
        shutil.rmtree(old)
    else:
        tmp.rename(dest)
    return dest


def row(path: Path, root: Path = ROOT) -> str:
    """The README cells these logs give: game, agent, seed, training return, at frames, running time, logs."""
    run = load_run(path)
    frames = min(trained_frames(run), published_frames(run))
    value, _ = training_return(run.episodes["frames"], run.episodes["score"], published_frames(run))
    done = " (done)" if trained_frames(run) >= run.config.total_frames else ""
    hours = running_seconds(run.train["frames"], run.train["frames_per_s"]) / 3600
    rate = float(np.median(run.train["frames_per_s"])) if len(run.train["frames_per_s"]) else 0.0
    cells = [display_name(run.config.game), f"`{run.config.preset}`", str(run.config.seed), f"{value:.2f}",
             f"{frames:,}{done}",
             f"≈{hours:.1f} h" + ("" if done else " so far"), f"`{path.relative_to(root)}`"]
    return "| " + " | ".join(cells) + f" |   (median {rate:.0f} frames/s)"


def seeds_table(suite: str = "minatar", preset: str = "minatar-dqn", root: Path = ROOT) -> str:
    """The README's table over seeds: per game, the mean training return (± the standard error) of the
    finished runs of `preset` kept in results/SUITE, as `report` gives it."""
    runs = [load_run(p) for p in sorted((root / "results" / suite).glob(f"*-{preset}-seed*")) if p.is_dir()]
    finished = [run for run in runs if run.config.preset == preset and trained_frames(run) >= run.config.total_frames]
    return minatar_table(*minatar_results(finished)) if finished else ""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories")
    parser.add_argument("--suite", default="minatar", help="the folder under results/ (default minatar)")
    parser.add_argument("--logs-only", action="store_true", help="keep the logs, neither checkpoint nor model")
    args = parser.parse_args()
    kept = [keep(run_dir, args.suite, logs_only=args.logs_only) for run_dir in args.runs]
    for path in kept:
        print(row(path))
    if args.suite == "minatar":
        print(seeds_table(args.suite), end="")
    print(json.dumps({str(p.relative_to(ROOT)): sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
                      for p in kept}, indent=1), "bytes")


if __name__ == "__main__":
    main()
