"""`atari-dqn sweep`: games x agents x seeds as Ray tasks, each an ordinary run directory, then one report.

Every (game, agent, seed) is one run directory `SWEEP_DIR/GAME-AGENT-seedN`, trained and evaluated
by the same code as `atari-dqn train` and `atari-dqn eval`, so every other command works on it.
Ray schedules the runs: in-process on this machine by default (`ray.init()`), or on an existing
cluster (`--ray ADDRESS`). A run is one Ray task that asks for `--cpus-per-run` CPUs and
`--gpus-per-run` GPUs; it trains (resuming from the run's newest checkpoint when there is one),
evaluates under its agent's protocol and writes `sweep-done.json`. Ray retries a task whose worker
died (`max_retries`), and the retry resumes from the checkpoint, exactly, rather than starting
again. A run that fails for its own reason (a bad setting, a NaN) is not retried: it is marked
failed with its one-line reason and the others go on. Running the same command again (or
`--resume SWEEP_DIR`) skips the finished runs. Ctrl-C on the driver asks every running run to stop
at its next step with a checkpoint (a small Ray actor the tasks poll), then exits.

The runs' files must reach the driver's SWEEP_DIR: on one machine, or on a cluster whose nodes
share SWEEP_DIR's filesystem (NFS, a mounted bucket), they are written there directly.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from atari_dqn.errors import UserError

SPEC_FILE = "sweep.json"
DONE_FILE = "sweep-done.json"
ATTEMPTS_FILE = "sweep-attempts.jsonl"
# Aitchison et al. 2022, "Atari-5": the five games whose scores best predict the 57-game median.
ATARI5 = ("battle_zone", "double_dunk", "name_this_game", "phoenix", "qbert")
TASK_RETRIES = 3  # times Ray reruns a run whose worker process or node was lost


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: what `atari-dqn train` would be given."""

    game: str
    agent: str
    seed: int
    run_dir: str
    frames: int | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    device: str = "cpu"

    @property
    def name(self) -> str:
        return Path(self.run_dir).name


# ----------------------------------------------------------------- parsing the command line
def parse_seeds(text: str) -> list[int]:
    """`0-4`, `0,2,5` or `3` (ranges inclusive) to a sorted list of distinct seeds."""
    seeds: set[int] = set()
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                low, high = (int(x) for x in part.split("-", 1))
                if high < low:
                    raise ValueError
                seeds.update(range(low, high + 1))
            else:
                seeds.add(int(part))
    except ValueError:
        raise UserError(f"--seeds {text!r}: give seeds as 0-4, 0,2,5 or 3") from None
    if not seeds or min(seeds) < 0:
        raise UserError(f"--seeds {text!r}: seeds are non-negative integers")
    return sorted(seeds)


def suite_games(suite: str) -> list[str]:
    """The ROM ids of a named suite: atari5, atari100k (26 games) or atari57."""
    import csv

    from atari_dqn.scores import _atari100k

    if suite == "atari5":
        return list(ATARI5)
    if suite == "atari100k":
        return sorted(_atari100k())
    if suite == "atari57":
        from atari_dqn.games import normalize_game

        data = Path(__file__).parent / "data" / "atari_scores.csv"
        with open(data, newline="") as f:
            return sorted(normalize_game(row["game"]) for row in csv.DictReader(f) if "57-game" in row["source_notes"])
    raise UserError(f"--suite {suite!r}: choose atari5, atari100k or atari57")


def plan(out: Path, games: list[str], agents: list[str], seeds: list[int], *, frames: int | None = None,
         overrides: dict[str, Any] | None = None, device: str = "cpu", suite: str | None = None) -> list[RunSpec]:
    """The sweep's runs, every name and setting checked before anything starts."""
    from atari_dqn.config import PRESETS, make_config
    from atari_dqn.games import normalize_game

    overrides = dict(overrides or {})
    unknown = [a for a in agents if a not in PRESETS]
    if unknown:
        raise UserError(f"--agents: unknown agent {unknown[0]!r}; choose from {', '.join(PRESETS)}")
    roms = [g if g == "catch" else normalize_game(g) for g in games]
    if not roms or not agents:
        raise UserError("a sweep needs at least one game (--games or --suite) and one agent (--agents)")
    specs = []
    for game in roms:
        for agent in agents:
            values = {**overrides, "game": game}
            if suite == "atari100k":
                values.setdefault("protocol", "atari100k")
            if frames is not None:
                values["total_frames"] = frames
            make_config(agent, values)  # a bad --set or frame count is refused here, once
            for seed in seeds:
                specs.append(RunSpec(game, agent, seed, str(out / f"{game}-{agent}-seed{seed}"), frames,
                                     {k: v for k, v in values.items() if k not in ("game", "total_frames")}, device))
    return specs


# ----------------------------------------------------------------- one run, inside a Ray task
def _last_logged_frames(run_dir: Path) -> int:
    """The frames of train.csv's last row (what a lost attempt had reached, to the logging period)."""
    path = run_dir / "train.csv"
    if not path.exists():
        return 0
    lines = path.read_text().strip().splitlines()
    if len(lines) < 2:
        return 0
    header = lines[0].split(",")
    return int(float(lines[-1].split(",")[header.index("frames")]))


def run_one(spec: RunSpec, stop: Any = None) -> dict[str, Any]:
    """Train (or resume) and evaluate one run; returns its outcome. Never raises for the run's own
    errors: they come back as {"status": "failed", "reason": one line}."""
    from atari_dqn import api, checkpoint, cli

    run_dir = Path(spec.run_dir)
    # Ray's workers block SIGINT; the training loop's stop-with-a-checkpoint needs it delivered
    blocked = signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    watcher = _StopWatcher(stop) if stop is not None else None
    try:
        values = {**spec.overrides, "game": spec.game, "seed": spec.seed}
        if spec.frames is not None:
            values["total_frames"] = spec.frames
        config = api.make_config(spec.agent, **values)
        redone = 0
        if checkpoint.complete_checkpoints(run_dir):  # an earlier attempt (or sweep) left one
            state, _, directory = checkpoint.load_run_checkpoint(run_dir)
            resumed_from = state["counters"]["steps"] * config.action_repeat_frames
            redone = max(0, _last_logged_frames(run_dir) - resumed_from)
            _append(run_dir / ATTEMPTS_FILE, {"pid": os.getpid(), "resumed_from_frames": resumed_from,
                                              "frames_redone": redone})
            result = api.resume(run_dir, device=spec.device, progress=False, tensorboard=False)
        else:
            run_dir.mkdir(parents=True, exist_ok=True)
            _append(run_dir / ATTEMPTS_FILE, {"pid": os.getpid(), "resumed_from_frames": 0, "frames_redone": 0})
            result = api.train(config, run_dir, device=spec.device, force=True, progress=False, tensorboard=False)
        if result.stopped_early:
            return {"run": spec.name, "status": "stopped", "frames": result.frames}
        error = io.StringIO()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(error):
            code = cli.main(["eval", str(run_dir), "--device", spec.device])
        if code != 0:
            return {"run": spec.name, "status": "failed", "reason": _one_line(error.getvalue()) or "eval failed"}
        evals = sorted(run_dir.glob("eval-*.json"), key=lambda p: p.stat().st_mtime)
        score = json.loads(evals[-1].read_text())["mean"]
        outcome = {"run": spec.name, "status": "done", "frames": result.frames, "score": score,
                   "frames_redone": sum(json.loads(line)["frames_redone"]
                                        for line in (run_dir / ATTEMPTS_FILE).read_text().splitlines())}
        (run_dir / DONE_FILE).write_text(json.dumps(outcome) + "\n")
        return outcome
    except UserError as e:
        return {"run": spec.name, "status": "failed", "reason": _one_line(str(e))}
    except Exception as e:  # the run's own bug or bad state: reported, the sweep goes on
        return {"run": spec.name, "status": "failed", "reason": _one_line(f"{type(e).__name__}: {e}")}
    finally:
        if watcher is not None:
            watcher.close()
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)


def _one_line(text: str) -> str:
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return lines[-1] if lines else ""


def _append(path: Path, record: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


class _StopWatcher:
    """Polls the sweep's stop flag (a Ray actor) and, once it is set, sends this process the
    SIGINT that `atari-dqn train` answers by stopping at the end of the step with a checkpoint."""

    def __init__(self, flag: Any, period_s: float = 1.0) -> None:
        self._flag, self._period, self._done = flag, period_s, threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        import ray

        while not self._done.wait(self._period):
            try:
                if ray.get(self._flag.is_set.remote()):
                    os.kill(os.getpid(), signal.SIGINT)
                    return
            except Exception:  # the driver (and its actor) is gone: nothing to watch
                return

    def close(self) -> None:
        self._done.set()


class StopFlag:
    """A Ray actor holding one boolean: set by the driver on Ctrl-C, read by the runs."""

    def __init__(self) -> None:
        self.value = False

    def set(self) -> None:
        self.value = True

    def is_set(self) -> bool:
        return self.value


# ----------------------------------------------------------------- the driver
@dataclass
class SweepResult:
    done: list[dict[str, Any]]
    failed: list[dict[str, Any]]
    stopped: list[dict[str, Any]]
    skipped: list[str]
    report: Path | None
    seconds: float


def save_spec(out: Path, specs: list[RunSpec]) -> None:
    """The sweep's runs in SWEEP_DIR/sweep.json, for --resume; a different sweep there is refused."""
    path = out / SPEC_FILE
    record = [asdict(s) for s in specs]
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError):
            raise UserError(f"{path} is not a sweep file; use another --out") from None
        if old != record:
            raise UserError(f"{out} holds another sweep (other games, agents, seeds or settings); "
                            f"use another --out, or --resume {out} to continue that one")
        return
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1) + "\n")


def load_spec(out: Path) -> list[RunSpec]:
    path = out / SPEC_FILE
    try:
        return [RunSpec(**record) for record in json.loads(path.read_text())]
    except FileNotFoundError:
        raise UserError(f"--resume {out}: no sweep there ({SPEC_FILE} is missing)") from None
    except (OSError, ValueError, TypeError):
        raise UserError(f"--resume {out}: {path} is not a sweep file") from None


def check_address(address: str, timeout_s: float = 5.0) -> None:
    """Refuse an address where nothing listens, in one line and seconds (Ray itself retries for minutes)."""
    import socket

    if address == "auto":
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout_s):
            pass
    except ValueError:
        raise UserError(f"--ray {address!r}: give the head node as HOST:PORT (or auto)") from None
    except OSError as e:
        raise UserError(f"--ray {address}: cannot start or reach Ray (nothing answers there: "
                        f"{e.strerror or e}); start the head with `ray start --head`") from None


def _init_ray(address: str | None, num_cpus: int | None) -> None:
    import ray

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no network calls from a sweep
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": "ERROR",
                              "configure_logging": True}
    try:
        if address is None:  # a new Ray in this process, never a cluster that happens to run here
            ray.init(address="local", num_cpus=num_cpus or os.cpu_count(), **kwargs)
        else:
            ray.init(address=address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise UserError(f"--ray {address or 'local'}: cannot start or reach Ray ({_one_line(str(e))})") from None


def run_sweep(specs: list[RunSpec], out: Path, *, ray_address: str | None = None, cpus_per_run: float = 1,
              gpus_per_run: float = 0, max_parallel: int | None = None, report: bool = True,
              progress_period_s: float = 10.0, log=print) -> SweepResult:
    """Run every unfinished run of `specs` as a Ray task, then write the sweep's report."""
    import ray

    start = time.monotonic()
    skipped = [s.name for s in specs if (Path(s.run_dir) / DONE_FILE).exists()]
    todo = [s for s in specs if s.name not in skipped]
    if skipped:
        log(f"{len(skipped)} of {len(specs)} runs already finished; skipping them")
    done: list[dict[str, Any]] = []
    failed: list[dict[str, Any]] = []
    stopped: list[dict[str, Any]] = []
    if todo:
        _init_ray(ray_address, None)
        previous = signal.signal(signal.SIGTERM, _interrupt) if threading.current_thread() is threading.main_thread() \
            else None
        try:
            flag = ray.remote(num_cpus=0)(StopFlag).remote()
            task = ray.remote(max_retries=TASK_RETRIES, retry_exceptions=False)(run_one)
            options = {"num_cpus": cpus_per_run, "num_gpus": gpus_per_run}
            capacity = int(ray.cluster_resources().get("CPU", 1) // max(cpus_per_run, 1e-9)) or 1
            parallel = max(1, min(max_parallel or capacity, len(todo)))
            queue, running = list(todo), {}
            last_progress = 0.0
            try:
                while queue or running:
                    while queue and len(running) < parallel:
                        spec = queue.pop(0)
                        running[task.options(**options).remote(spec, flag)] = spec
                    ready, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
                    for ref in ready:
                        spec = running.pop(ref)
                        outcome = _outcome(ray, ref, spec)
                        {"done": done, "failed": failed, "stopped": stopped}[outcome["status"]].append(outcome)
                        if outcome["status"] == "failed":
                            log(f"{spec.name}: failed: {outcome['reason']}")
                    if time.monotonic() - last_progress >= progress_period_s or not (queue or running):
                        log(_progress_line(specs, done, failed, running, queue, skipped, start))
                        last_progress = time.monotonic()
            except KeyboardInterrupt:
                log("stopping the sweep: every running run saves a checkpoint "
                    f"(continue with: atari-dqn sweep --resume {out})")
                ray.get(flag.set.remote())
                for ref, spec in running.items():
                    outcome = _outcome(ray, ref, spec)
                    {"done": done, "failed": failed, "stopped": stopped}[outcome["status"]].append(outcome)
                return SweepResult(done, failed, stopped, skipped, None, time.monotonic() - start)
        finally:
            ray.shutdown()
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
    page = None
    finished = [Path(s.run_dir) for s in specs if (Path(s.run_dir) / DONE_FILE).exists()]
    if report and finished:
        from atari_dqn.report import write_report
        from atari_dqn.rundata import load_run

        page = write_report([load_run(p) for p in finished], out / "report", warn=lambda m: log(f"report: {m}"))
    return SweepResult(done, failed, stopped, skipped, page, time.monotonic() - start)


def _interrupt(signum: int, frame: Any) -> None:
    """SIGTERM on the driver stops the sweep as Ctrl-C does."""
    raise KeyboardInterrupt


def _outcome(ray: Any, ref: Any, spec: RunSpec) -> dict[str, Any]:
    try:
        return ray.get(ref)
    except Exception as e:  # the task's worker died more often than it is retried
        return {"run": spec.name, "status": "failed", "reason": _one_line(f"{type(e).__name__}: {e}")}


def _progress_line(specs: list[RunSpec], done: list, failed: list, running: dict, queue: list, skipped: list,
                   start: float) -> str:
    """runs done / running / queued / failed, frames per second summed over the running runs
    (from their train.csv), and the time left at that rate."""
    import csv

    from atari_dqn.config import make_config

    fps, left_frames = 0.0, 0
    for spec in running.values():
        path = Path(spec.run_dir) / "train.csv"
        if path.exists():
            with open(path, newline="") as f:
                rows = list(csv.DictReader(f))
            if rows:
                fps += float(rows[-1]["frames_per_s"] or 0)
    for spec in list(running.values()) + queue:
        total = spec.frames or make_config(spec.agent, {"game": spec.game, **spec.overrides}).total_frames
        left_frames += max(0, total - _last_logged_frames(Path(spec.run_dir)))
    left = f"{left_frames / fps / 60:.0f} min left at that rate" if fps > 0 else "time left: not yet known"
    return (f"sweep: {len(done) + len(skipped)}/{len(specs)} done, {len(running)} running, {len(queue)} queued, "
            f"{len(failed)} failed; {fps:,.0f} frames/s; {left}; {time.monotonic() - start:.0f} s so far")


def summary_lines(result: SweepResult) -> list[str]:
    lines = [f"sweep finished in {result.seconds:.0f} s: {len(result.done)} runs done, {len(result.skipped)} "
             f"skipped (already done), {len(result.failed)} failed, {len(result.stopped)} stopped"]
    redone = sum(o.get("frames_redone", 0) for o in result.done)
    if redone:
        lines.append(f"frames redone after lost workers: {redone:,}")
    lines += [f"  {o['run']}: failed: {o['reason']}" for o in result.failed]
    if result.report is not None:
        lines.append(f"wrote {result.report} (open it in a browser; it needs no network)")
    return lines


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use: atari-dqn sweep")
