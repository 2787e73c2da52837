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
at its next step with a checkpoint (a small Ray actor, `SweepControl`, that the runs report their
progress to and poll), then exits.

The runs' files reach the driver's SWEEP_DIR in one of two ways (`--files`, see `Transport`): on
one machine, or on a cluster whose nodes share SWEEP_DIR's filesystem (NFS), a run writes there
directly; on a node that does not see SWEEP_DIR it trains in a scratch directory of its own and
sends each checkpoint, and at the end the whole run directory, through Ray (`runstore`).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from atari_dqn.errors import UserError
from atari_dqn.runs.rundir import SWEEP_ATTEMPTS_FILE as ATTEMPTS_FILE
from atari_dqn.runs.rundir import SWEEP_DONE_FILE as DONE_FILE

SPEC_FILE = "sweep.json"
# Aitchison et al. 2022, "Atari-5": the five games whose scores best predict the 57-game median.
ATARI5 = ("battle_zone", "double_dunk", "name_this_game", "phoenix", "qbert")
TASK_RETRIES = 3  # times Ray reruns a run whose worker process or node was lost


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: what `atari-dqn train` would be given. `run_dir` is the run's folder
    inside SWEEP_DIR, by its name alone (GAME-AGENT-seedN) as sweep.json stores it, so that the
    sweep means the same runs from whatever folder it is resumed; `run_sweep` makes it absolute."""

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

    def inside(self, sweep_dir: Path) -> "RunSpec":
        """This run with `run_dir` the absolute path of its folder in `sweep_dir`; a run that would
        lie anywhere else (a sweep.json edited to name `../x` or `/elsewhere`) is refused."""
        sweep_dir = Path(sweep_dir).resolve()
        if Path(self.run_dir) == sweep_dir / run_name(self.game, self.agent, self.seed):
            return self  # already there
        if self.run_dir != run_name(self.game, self.agent, self.seed):
            raise UserError(f"{sweep_dir / SPEC_FILE}: run {self.run_dir!r} is not the folder "
                            f"{run_name(self.game, self.agent, self.seed)} of SWEEP_DIR (a sweep writes only "
                            f"into its own subfolders); use another --out")
        return replace(self, run_dir=str(sweep_dir / self.run_dir))


def run_name(game: str, agent: str, seed: int) -> str:
    """A sweep's run folder, inside SWEEP_DIR: GAME-AGENT-seedN."""
    return f"{game}-{agent}-seed{seed}"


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

    from atari_dqn.envs.scores import _atari100k

    if suite == "atari5":
        return list(ATARI5)
    if suite == "atari100k":
        return sorted(_atari100k())
    if suite == "atari57":
        from importlib import resources

        from atari_dqn.envs.games import normalize_game

        with resources.files("atari_dqn").joinpath("data", "atari_scores.csv").open(newline="") as f:
            return sorted(normalize_game(row["game"]) for row in csv.DictReader(f) if "57-game" in row["source_notes"])
    raise UserError(f"--suite {suite!r}: choose atari5, atari100k or atari57")


def plan(out: Path, games: list[str], agents: list[str], seeds: list[int], *, frames: int | None = None,
         overrides: dict[str, Any] | None = None, device: str = "cpu", suite: str | None = None) -> list[RunSpec]:
    """The sweep's runs, every name and setting checked before anything starts."""
    from atari_dqn.config import PRESETS, make_config
    from atari_dqn.envs.games import normalize_game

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
                specs.append(RunSpec(game, agent, seed, run_name(game, agent, seed), frames,
                                     {k: v for k, v in values.items() if k not in ("game", "total_frames")}, device))
    return specs


# ----------------------------------------------------------------- one run, inside a Ray task
def _last_row(run_dir: Path) -> dict[str, str] | None:
    """train.csv's last complete row, or None before the first."""
    path = run_dir / "train.csv"
    try:
        with open(path, "rb") as f:
            header = f.readline().decode().strip().split(",")
            start = max(0, path.stat().st_size - 4096)
            f.seek(start)
            pieces = f.read().decode(errors="replace").split("\n")
    except OSError:
        return None
    # the first piece may begin mid-line, and the last follows the last newline (a row being written)
    rows = [line for line in pieces[1 if start else 0:-1] if line.strip()]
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
    from atari_dqn.config import make_config
    from atari_dqn.sweep import runstore

    # Ray's workers block SIGINT; the training loop's stop-with-a-checkpoint needs it delivered
    blocked = signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    run_dir = Path(spec.run_dir)
    shipped = transport is not None and transport.ships(run_dir.parent)
    if shipped:
        run_dir = runstore.node_run_dir(transport.scratch, transport.token, spec.name)
    watcher = _RunWatcher(control, spec.name, run_dir) if control is not None else None
    shipper = None
    try:
        values = {**spec.overrides, "game": spec.game, "seed": spec.seed}
        if spec.frames is not None:
            values["total_frames"] = spec.frames
        config = make_config(spec.agent, values)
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
    from atari_dqn.files import write_text
    from atari_dqn.runs import checkpoint
    from atari_dqn.runs.evaluate import EvalInterrupted, evaluate_run
    from atari_dqn.runs.policy import load_policy
    from atari_dqn.runs.start import resume, train

    redone = 0
    if checkpoint.complete_checkpoints(run_dir):  # an earlier attempt (or sweep) left one
        state, _, _ = checkpoint.load_run_checkpoint(run_dir)
        resumed_from = state["counters"]["steps"] * config.action_repeat_frames
        reached = _last_logged_frames(run_dir)
        if control is not None:  # what a lost attempt last reported, past the logs its node took with it
            import ray

            reached = max(reached, ray.get(control.frames_reached.remote(spec.name)))
        redone = max(0, reached - resumed_from)
        _append(run_dir / ATTEMPTS_FILE, {"pid": os.getpid(), "resumed_from_frames": resumed_from,
                                          "frames_redone": redone})
        result = resume(run_dir, device=spec.device, progress=False, tensorboard=False)
    else:
        run_dir.mkdir(parents=True, exist_ok=True)
        _append(run_dir / ATTEMPTS_FILE, {"pid": os.getpid(), "resumed_from_frames": 0, "frames_redone": 0})
        result = train(config, run_dir, device=spec.device, force=True, progress=False, tensorboard=False)
    if result.stopped_early:
        return {"run": spec.name, "status": "stopped", "frames": result.frames}
    if watcher is not None:
        watcher.evaluating = True
    try:  # the preset's evaluation, written where `atari-dqn eval RUN` writes it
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

    def __init__(self, control: Any, run: str, run_dir: Path, period_s: float = 1.0) -> None:
        self._control, self._run, self._run_dir = control, run, run_dir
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
            if stop and not signalled:
                os.kill(os.getpid(), signal.SIGINT)
                signalled = True

    def close(self) -> None:
        self._done.set()


class SweepControl:
    """A Ray actor on the driver's side: the runs report their frames and frames per second to it,
    and read from it whether the driver has asked them to stop (Ctrl-C, SIGTERM)."""

    def __init__(self) -> None:
        self.stopping = False
        self.runs: dict[str, tuple[int, float]] = {}

    def stop(self) -> None:
        self.stopping = True

    def heartbeat(self, run: str, frames: int, frames_per_s: float) -> bool:
        self.runs[run] = (max(frames, self.runs.get(run, (0, 0.0))[0]), frames_per_s)
        return self.stopping

    def frames_reached(self, run: str) -> int:
        return self.runs.get(run, (0, 0.0))[0]

    def status(self) -> dict[str, tuple[int, float]]:
        return dict(self.runs)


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
    record = [asdict(replace(s.inside(out), run_dir=s.name)) for s in specs]  # names, relative to SWEEP_DIR
    if path.exists():
        try:
            old = [asdict(s) for s in _specs_of(json.loads(path.read_text()))]
        except (OSError, ValueError, TypeError, AttributeError):
            raise UserError(f"{path} is not a sweep file; use another --out") from None
        if old != record:
            raise UserError(f"{out} holds another sweep (other games, agents, seeds or settings); "
                            f"use another --out, or --resume {out} to continue that one")
        return
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1) + "\n")


def _specs_of(records: Any) -> list[RunSpec]:
    """sweep.json's records as RunSpecs. Sweeps of atari-dqn 0.2.0 stored each run directory as the
    path it had from the folder the sweep was started in (`sw/catch/catch-nature-seed0`); a run's
    folder was always SWEEP_DIR/NAME, so the name alone is what it means."""
    if not isinstance(records, list):
        raise ValueError("not a list of runs")
    specs = [RunSpec(**record) for record in records]
    return [replace(s, run_dir=Path(s.run_dir).name)
            if Path(s.run_dir).name == run_name(s.game, s.agent, s.seed) else s for s in specs]


def load_spec(out: Path) -> list[RunSpec]:
    path = out / SPEC_FILE
    try:
        return _specs_of(json.loads(path.read_text()))
    except FileNotFoundError:
        raise UserError(f"--resume {out}: no sweep there ({SPEC_FILE} is missing)") from None
    except (OSError, ValueError, TypeError, AttributeError):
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


def _init_ray(address: str | None, num_cpus: int | None) -> Path | None:
    """Start Ray in this process (`address` None) or join a cluster; returns the folder a local Ray
    keeps its session in, which the caller removes after `ray.shutdown()`.

    A local Ray writes nothing outside that folder: its session (logs, sockets, spilled objects)
    goes to a temporary folder of its own instead of TMP/ray, and its authentication token is made
    for this sweep and handed to its processes in the environment, where Ray would otherwise
    write ~/.ray/auth_token (and say so on stderr). Its logs stay out of the output. A cluster's
    own settings (`--ray`) are left as they are."""
    import secrets

    import ray

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no network calls from a sweep
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": "ERROR",
                              "configure_logging": True}
    session = None
    try:
        if address is None:  # a new Ray in this process, never a cluster that happens to run here
            if not {"RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH"} & set(os.environ):
                os.environ["RAY_AUTH_TOKEN"] = secrets.token_hex(32)
            session = _ray_session_dir()
            ray.init(address="local", num_cpus=num_cpus or os.cpu_count(), _temp_dir=str(session), **kwargs)
        else:
            ray.init(address=address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as e:
        if session is not None:
            shutil.rmtree(session, ignore_errors=True)
        raise UserError(f"--ray {address or 'local'}: cannot start or reach Ray ({_one_line(str(e))})") from None
    return session


def _ray_session_dir() -> Path:
    """A new folder for a local Ray's session, in the temp folder, or in /tmp where the temp
    folder's path is so long that Ray's socket paths inside it would pass the 107 bytes a Unix
    socket's path may have (Ray adds about 60: session_DATE_TIME_PID/sockets/plasma_store)."""
    import tempfile

    base = tempfile.gettempdir()
    if len(base) > 40 and Path("/tmp").is_dir():
        base = "/tmp"
    return Path(tempfile.mkdtemp(prefix="adqn-ray-", dir=base))


FILES_MODES = ("auto", "shared", "ray")


def run_sweep(specs: list[RunSpec], out: Path, *, ray_address: str | None = None, cpus_per_run: float = 1,
              gpus_per_run: float = 0, max_parallel: int | None = None, files: str = "auto",
              node_scratch: str | None = None, report: bool = True, progress_period_s: float = 10.0,
              log=print) -> SweepResult:
    """Run every unfinished run of `specs` as a Ray task, then write the sweep's report.

    `files` says how the runs' files reach `out` (see `Transport`): `auto` (the default) sends them
    through Ray from the nodes that do not share `out`'s filesystem; `node_scratch` is where those
    runs train on their nodes (default: each node's temporary directory)."""
    import ray

    if files not in FILES_MODES:
        raise UserError(f"--files {files!r}: choose {', '.join(FILES_MODES)}")
    start = time.monotonic()
    out = Path(out).resolve()
    specs = [s.inside(out) for s in specs]  # every run in SWEEP_DIR, whatever folder the command runs from
    skipped = [s.name for s in specs if (Path(s.run_dir) / DONE_FILE).exists()]
    todo = [s for s in specs if s.name not in skipped]
    if skipped:
        log(f"{len(skipped)} of {len(specs)} runs already finished; skipping them")
    outcomes: dict[str, list[dict[str, Any]]] = {"done": [], "failed": [], "stopped": []}
    done, failed, stopped = outcomes["done"], outcomes["failed"], outcomes["stopped"]
    if todo:
        session = _init_ray(ray_address, None)
        previous = signal.signal(signal.SIGTERM, _interrupt) if threading.current_thread() is threading.main_thread() \
            else None
        try:
            control = ray.remote(num_cpus=0)(SweepControl).remote()
            transport = _transport(ray, out, files, node_scratch)
            task = ray.remote(max_retries=TASK_RETRIES, retry_exceptions=False)(run_one)
            options = {"num_cpus": cpus_per_run, "num_gpus": gpus_per_run}
            capacity = int(ray.cluster_resources().get("CPU", 1) // max(cpus_per_run, 1e-9)) or 1
            parallel = max(1, min(max_parallel or capacity, len(todo)))
            queue, running = list(todo), {}
            last_progress = 0.0
            totals = {s.name: _total_frames(s) for s in todo}
            try:
                while queue or running:
                    while queue and len(running) < parallel:
                        spec = queue.pop(0)
                        running[task.options(**options).remote(spec, control, transport)] = spec
                    ready, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
                    for ref in ready:
                        spec = running.pop(ref)
                        outcome = _outcome(ray, ref, spec)
                        outcomes[outcome["status"]].append(outcome)
                        if outcome["status"] == "failed":
                            log(f"{spec.name}: failed: {outcome['reason']}")
                    if time.monotonic() - last_progress >= progress_period_s or not (queue or running):
                        log(_progress_line(ray, control, specs, totals, done, failed, running, queue, skipped, start))
                        last_progress = time.monotonic()
            except KeyboardInterrupt:
                log("stopping the sweep: every running run saves a checkpoint "
                    f"(continue with: atari-dqn sweep --resume {out})")
                ray.get(control.stop.remote())
                for ref, spec in running.items():
                    outcome = _outcome(ray, ref, spec)
                    outcomes[outcome["status"]].append(outcome)
                return SweepResult(done, failed, stopped, skipped, None, time.monotonic() - start)
        finally:
            from atari_dqn.sweep.runstore import INCOMING_DIR

            ray.shutdown()
            if session is not None:  # a local Ray's session folder: its logs, sockets and spilled objects
                shutil.rmtree(session, ignore_errors=True)
            shutil.rmtree(out / INCOMING_DIR, ignore_errors=True)  # uploads that a lost node left unfinished
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
    page = None
    finished = [Path(s.run_dir) for s in specs if (Path(s.run_dir) / DONE_FILE).exists()]
    if report and finished:
        from atari_dqn.runs.rundata import load_run
        from atari_dqn.views.report import write_report

        page = write_report([load_run(p) for p in finished], out / "report", warn=lambda m: log(f"report: {m}"))
    return SweepResult(done, failed, stopped, skipped, page, time.monotonic() - start)


def _transport(ray: Any, out: Path, files: str, node_scratch: str | None) -> Transport:
    """The sweep's Transport; its RunStore actor (on this, the driver's, node) only where runs may
    need it: `ray`, or `auto` on a cluster of more than one node."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    from atari_dqn.sweep.runstore import RunStore, write_token

    if files == "shared" or (files == "auto" and sum(n["Alive"] for n in ray.nodes()) <= 1):
        return Transport("shared")
    here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=False)
    store = ray.remote(num_cpus=0)(RunStore).options(scheduling_strategy=here).remote(str(out))
    return Transport(files, write_token(out), store, node_scratch)


def _interrupt(signum: int, frame: Any) -> None:
    """SIGTERM on the driver stops the sweep as Ctrl-C does."""
    raise KeyboardInterrupt


def _outcome(ray: Any, ref: Any, spec: RunSpec) -> dict[str, Any]:
    try:
        return ray.get(ref)
    except Exception as e:  # the task's worker died more often than it is retried
        return {"run": spec.name, "status": "failed", "reason": _one_line(f"{type(e).__name__}: {e}")}


def _total_frames(spec: RunSpec) -> int:
    from atari_dqn.config import make_config

    return spec.frames or make_config(spec.agent, {"game": spec.game, **spec.overrides}).total_frames


def _progress_line(ray: Any, control: Any, specs: list[RunSpec], totals: dict[str, int], done: list, failed: list,
                   running: dict, queue: list, skipped: list, start: float) -> str:
    """runs done / running / queued / failed, frames per second summed over the runs training now
    (as of each one's last train.csv row, which its watcher reports to the control actor), and the
    time left at that rate."""
    try:
        reports = ray.get(control.status.remote(), timeout=10)
    except Exception:  # the actor is busy or gone: the counts alone
        reports = {}
    fps = sum(reports.get(spec.name, (0, 0.0))[1] for spec in running.values())
    left_frames = 0
    for spec in list(running.values()) + queue:
        left_frames += max(0, totals[spec.name] - reports.get(spec.name, (0, 0.0))[0])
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
