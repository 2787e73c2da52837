"""One run of a sweep, inside its Ray task: `run_one` trains (or resumes) the run and evaluates it,
records each attempt in the run's attempts file and writes its done file; `run_batch` does the same
for the runs of one seed batch, trained together in one process; `_RunWatcher` reports the
run's progress to the driver's `SweepControl` actor and stops the run when the driver asks;
`Transport` says how the run's files reach SWEEP_DIR.

Ray pickles `run_one` and `run_batch` by reference: a worker imports this module by its name, atari_dqn.sweep.task."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from atari_dqn.errors import UserError
from atari_dqn.runs import rundir
from atari_dqn.runs.rundir import SWEEP_ATTEMPTS_FILE as ATTEMPTS_FILE
from atari_dqn.runs.rundir import SWEEP_DONE_FILE as DONE_FILE
from atari_dqn.sweep.plan import RunSpec


# ----------------------------------------------------------------- one run, inside a Ray task
def _last_row(run_dir: Path) -> dict[str, str] | None:
    """train.csv's last complete row, or None before the first."""
    path = rundir.log_path(run_dir, "train")
    try:
        with open(path, "rb") as f:
            header = f.readline().decode().strip().split(",")
            start = max(0, path.stat().st_size - 4096)
            f.seek(start)
            pieces = f.read().decode(errors="replace").split("\n")
    except OSError:
        return None
    # the first piece may begin mid-line, and the last follows the last newline (a row being written)
    rows = [line.strip() for line in pieces[1 if start else 0:-1] if line.strip()]  # csv writes \r\n
    values = rows[-1].split(",") if rows else []
    if len(values) != len(header) or values == header:
        return None
    return dict(zip(header, values))


def _last_logged_frames(run_dir: Path) -> int:
    """The frames of train.csv's last row (what an attempt had reached, to the logging period)."""
    row = _last_row(Path(run_dir))
    return int(float(row["frames"])) if row else 0


@dataclass(frozen=True)
class Transport:
    """How a run's files reach the driver's SWEEP_DIR. `shared`: the run writes there itself (one
    machine, or nodes that mount it). `ray`: it trains in a scratch directory of its node and
    `store` (a `runstore.RunStore` on the driver's node) receives its checkpoints and files. `auto`:
    `ray` on the nodes that do not see SWEEP_DIR's token, `shared` on the others."""

    mode: str = "shared"
    token: str = ""
    store: Any = None
    scratch: str | None = None  # where the shipped runs train on their nodes (default: the node's temp dir)

    def ships(self, sweep_dir: Path) -> bool:
        from atari_dqn.sweep.runstore import shares_sweep_dir

        return self.mode == "ray" or (self.mode == "auto" and not shares_sweep_dir(sweep_dir, self.token))


def run_one(spec: RunSpec, control: Any = None, transport: Transport | None = None) -> dict[str, Any]:
    """Train (or resume) and evaluate one run; returns its outcome. Never raises for the run's own
    errors: they come back as {"status": "failed", "reason": one line}."""
    from atari_dqn.learning.optimizers import without_compiler_import
    from atari_dqn.sweep import runstore

    without_compiler_import()  # a worker process of this tool: it compiles nothing
    # Ray's workers block SIGINT; the training loop's stop-with-a-checkpoint needs it delivered
    blocked = signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    run_dir = Path(spec.run_dir)
    shipped = transport is not None and transport.ships(run_dir.parent)
    if shipped:
        run_dir = runstore.node_run_dir(transport.scratch, transport.token, spec.name)
    watcher = _RunWatcher(control, spec.name, run_dir) if control is not None else None
    shipper = None
    try:
        config = spec.config()
        if shipped:
            run_dir.parent.mkdir(parents=True, exist_ok=True)
            runstore.pull(transport.store, spec.name, run_dir)  # a lost node's run goes on from the driver's copy
            shipper = runstore.CheckpointShipper(transport.store, run_dir, spec.name, config.keep_checkpoints)
        outcome = _train_and_evaluate(spec, config, run_dir, control, watcher)
    except UserError as e:
        outcome = {"run": spec.name, "status": "failed", "reason": _one_line(str(e))}
    except Exception as e:  # the run's own bug or bad state: reported, the sweep goes on
        outcome = {"run": spec.name, "status": "failed", "reason": _one_line(f"{type(e).__name__}: {e}")}
    finally:
        if watcher is not None:
            watcher.close()
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
    if shipper is not None:
        try:
            shipper.finish()  # the whole run directory to the driver, then nothing is left on the node
        except Exception as e:
            return {"run": spec.name, "status": "failed",
                    "reason": _one_line(f"could not send {run_dir} to the driver: {type(e).__name__}: {e}")}
        shutil.rmtree(run_dir, ignore_errors=True)
        with contextlib.suppress(OSError):  # the sweep's scratch directory, once its last run has left
            run_dir.parent.rmdir()
    return outcome


def _train_and_evaluate(spec: RunSpec, config: Any, run_dir: Path, control: Any,
                        watcher: "_RunWatcher | None") -> dict[str, Any]:
    from atari_dqn.runs import checkpoint
    from atari_dqn.runs.start import resume, train

    if checkpoint.complete_checkpoints(run_dir):  # an earlier attempt (or sweep) left one
        state, _, _ = checkpoint.load_run_checkpoint(run_dir)
        _record_attempt(spec, run_dir, state["counters"]["steps"] * config.action_repeat_frames, control)
        result = resume(run_dir, device=spec.device, progress=False, tensorboard=False)
    else:
        run_dir.mkdir(parents=True, exist_ok=True)
        _record_attempt(spec, run_dir, None, control)
        result = train(config, run_dir, device=spec.device, force=True, progress=False, tensorboard=False)
    return _evaluate(spec, run_dir, result, watcher)


def _record_attempt(spec: RunSpec, run_dir: Path, resumed_from: int | None, control: Any) -> None:
    """One line in the run's attempts file: where this attempt starts (None: anew), and the frames
    it trains again that an earlier, lost attempt had reached (its logs, or what it last reported)."""
    redone = 0
    if resumed_from is not None:
        reached = _last_logged_frames(run_dir)
        if control is not None:  # what a lost attempt last reported, past the logs its node took with it
            import ray

            reached = max(reached, ray.get(control.frames_reached.remote(spec.name)))
        redone = max(0, reached - resumed_from)
    _append(run_dir / ATTEMPTS_FILE, {"pid": os.getpid(), "resumed_from_frames": resumed_from or 0,
                                      "frames_redone": redone})


def _evaluate(spec: RunSpec, run_dir: Path, result: Any, watcher: "_RunWatcher | None") -> dict[str, Any]:
    """The trained run's evaluation under its preset, written where `atari-dqn eval RUN` writes it,
    then its done file; a run stopped early is reported as stopped."""
    from atari_dqn.files import write_text
    from atari_dqn.runs.evaluate import EvalInterrupted, evaluate_run
    from atari_dqn.runs.policy import load_policy

    if result.stopped_early:
        return {"run": spec.name, "status": "stopped", "frames": result.frames}
    if watcher is not None:
        watcher.evaluating = True
    try:
        evaluation, _ = evaluate_run(run_dir, load_policy(run_dir, spec.device))
    except EvalInterrupted:  # asked to stop while evaluating: the next sweep evaluates it again
        return {"run": spec.name, "status": "stopped", "frames": result.frames}
    except UserError as e:
        return {"run": spec.name, "status": "failed", "reason": _one_line(str(e)) or "eval failed"}
    score = evaluation.mean
    outcome = {"run": spec.name, "status": "done", "frames": result.frames, "score": score,
               "frames_redone": sum(json.loads(line)["frames_redone"]
                                    for line in (run_dir / ATTEMPTS_FILE).read_text().splitlines())}
    write_text(run_dir / DONE_FILE, json.dumps(outcome) + "\n")  # atomic: it says the run is complete
    return outcome


# ----------------------------------------------------------------- a seed batch, inside one Ray task
def run_batch(specs: list[RunSpec], control: Any = None, transport: Transport | None = None) -> list[dict[str, Any]]:
    """Train (or resume) the runs of one seed batch (`plan.seed_batches`: one game, agent and settings,
    seeds apart) together in this process, as `atari-dqn train --seeds` does, then evaluate each;
    returns one outcome per run. The runs write into SWEEP_DIR themselves (the driver batches only
    runs that do not travel through Ray). A retry after a lost worker resumes the batch from the
    newest checkpoint its runs share, or, where not all of them saved one yet, starts it anew."""
    from atari_dqn.learning.optimizers import without_compiler_import
    from atari_dqn.runs import checkpoint
    from atari_dqn.runs.seeds import load_batch_checkpoints
    from atari_dqn.runs.start import resume_seeds, train_seeds

    without_compiler_import()

    outcomes = {}
    for spec in specs:  # finished by a lost attempt of this task: its outcome stands
        with contextlib.suppress(OSError, ValueError):
            outcomes[spec.name] = json.loads((Path(spec.run_dir) / DONE_FILE).read_text())
    specs = [s for s in specs if s.name not in outcomes]
    if len(specs) == 1:
        return [*outcomes.values(), run_one(specs[0], control, transport)]
    if not specs:
        return list(outcomes.values())
    blocked = signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    run_dirs = [Path(s.run_dir) for s in specs]
    watchers = [_RunWatcher(control, s.name, d, signals=i == 0) for i, (s, d) in enumerate(zip(specs, run_dirs))] \
        if control is not None else [None] * len(specs)
    try:
        first = specs[0]
        config = first.config()  # train_seeds resolves its precision for the batch
        if all(checkpoint.complete_checkpoints(d) for d in run_dirs):
            for spec, run_dir, (state, _, _) in zip(specs, run_dirs, load_batch_checkpoints(run_dirs)):
                _record_attempt(spec, run_dir, state["counters"]["steps"] * config.action_repeat_frames, control)
            results = resume_seeds(run_dirs, device=first.device, progress=False, tensorboard=False)
        else:
            for spec, run_dir in zip(specs, run_dirs):
                run_dir.mkdir(parents=True, exist_ok=True)
                _record_attempt(spec, run_dir, None, control)
            results = train_seeds(config, [s.seed for s in specs], device=first.device, force=True, progress=False,
                                  tensorboard=False, run_dirs=run_dirs)
        for spec, run_dir, result, watcher in zip(specs, run_dirs, results, watchers):
            outcomes[spec.name] = _evaluate(spec, run_dir, result, watcher)
    except UserError as e:
        for spec in specs:
            outcomes.setdefault(spec.name, {"run": spec.name, "status": "failed", "reason": _one_line(str(e))})
    except Exception as e:  # the batch's own bug or bad state: reported, the sweep goes on
        for spec in specs:
            outcomes.setdefault(spec.name, {"run": spec.name, "status": "failed",
                                            "reason": _one_line(f"{type(e).__name__}: {e}")})
    finally:
        for watcher in watchers:
            if watcher is not None:
                watcher.close()
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
    return list(outcomes.values())


def _one_line(text: str) -> str:
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return lines[-1] if lines else ""


def _append(path: Path, record: dict[str, Any]) -> None:
    from atari_dqn.files import open_append

    with open_append(path) as f:
        f.write(json.dumps(record) + "\n")


class _RunWatcher:
    """Tells the sweep's control actor, each second, how far the run has come (from its train.csv),
    and once the driver asks the runs to stop, sends this process the SIGINT that `atari-dqn train`
    answers by stopping at the end of the step with a checkpoint."""

    def __init__(self, control: Any, run: str, run_dir: Path, period_s: float = 1.0, *, signals: bool = True) -> None:
        self._control, self._run, self._run_dir = control, run, run_dir
        self._signals = signals  # a seed batch's runs share one process: one of their watchers stops it
        self.evaluating = False  # set once training is over: its frames per second are then 0
        self._period, self._done = period_s, threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        import ray

        signalled = False
        while not self._done.wait(self._period):
            row = _last_row(self._run_dir) or {}
            frames = int(float(row.get("frames") or 0))
            rate = 0.0 if self.evaluating else float(row.get("frames_per_s") or 0)
            try:
                stop = ray.get(self._control.heartbeat.remote(self._run, frames, rate))
            except Exception:  # the driver (and its actor) is gone: nothing to watch
                return
            if stop and self._signals and not signalled:
                os.kill(os.getpid(), signal.SIGINT)
                signalled = True

    def close(self) -> None:
        self._done.set()
