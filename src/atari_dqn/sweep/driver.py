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

The sweep's code: `plan` (the runs, the seeds and suites, sweep.json), `task` (what one run's Ray
task does), `runstore` (run directories sent through Ray) and this module, the driver (starting
Ray, submitting and retrying the runs, stopping them, the report). The names that the command
line and the tests use are all importable from here.
"""

from __future__ import annotations

import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from atari_dqn.errors import UserError
from atari_dqn.runs import rundir
from atari_dqn.runs.rundir import SWEEP_ATTEMPTS_FILE as ATTEMPTS_FILE  # noqa: F401  (re-exported)
from atari_dqn.runs.rundir import SWEEP_DONE_FILE as DONE_FILE

# the sweep's names, re-exported: the command line and the tests use them from here
from atari_dqn.sweep.plan import (  # noqa: F401
    ATARI5,
    BATCH_MODES,
    SPEC_FILE,
    RunSpec,
    default_agents,
    load_spec,
    parse_seeds,
    plan,
    run_name,
    save_spec,
    seed_batches,
    suite_games,
)
from atari_dqn.sweep.task import Transport, _last_logged_frames, _one_line, run_batch, run_one  # noqa: F401

TASK_RETRIES = 3  # times Ray reruns a run whose worker process or node was lost


# ----------------------------------------------------------------- the driver
@dataclass
class SweepResult:
    done: list[dict[str, Any]]
    failed: list[dict[str, Any]]
    stopped: list[dict[str, Any]]
    skipped: list[str]
    report: Path | None
    seconds: float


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
              batch_seeds: str = "auto", log=print) -> SweepResult:
    """Run every unfinished run of `specs` as a Ray task, then write the sweep's report.

    `files` says how the runs' files reach `out` (see `Transport`): `auto` (the default) sends them
    through Ray from the nodes that do not share `out`'s filesystem; `node_scratch` is where those
    runs train on their nodes (default: each node's temporary directory). `batch_seeds` (auto, on,
    off; see `plan.seed_batches`) says where the seeds of one game and agent train as one batch, in
    one task; batches need the runs to write into `out` themselves (`files` shared, or auto on one
    node)."""
    import ray

    if files not in FILES_MODES:
        raise UserError(f"--files {files!r}: choose {', '.join(FILES_MODES)}")
    if batch_seeds not in BATCH_MODES:
        raise UserError(f"--batch-seeds {batch_seeds!r}: choose {', '.join(BATCH_MODES)}")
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
            from atari_dqn.runs import checkpoint

            one = ray.remote(max_retries=TASK_RETRIES, retry_exceptions=False)(run_one)
            batch = ray.remote(max_retries=TASK_RETRIES, retry_exceptions=False)(run_batch)
            options = {"num_cpus": cpus_per_run, "num_gpus": gpus_per_run}
            capacity = int(ray.cluster_resources().get("CPU", 1) // max(cpus_per_run, 1e-9)) or 1
            slots = max(1, min(max_parallel or capacity, len(todo)))
            if transport.mode != "shared" and batch_seeds != "off":
                if batch_seeds == "on":
                    log("--batch-seeds on: the runs travel through Ray (--files), so each seed trains alone")
                batch_seeds = "off"
            tasks = seed_batches(todo, mode=batch_seeds, slots=slots, log=log,
                                 started=lambda s: bool(checkpoint.complete_checkpoints(Path(s.run_dir))))
            if any(len(t) > 1 for t in tasks):
                log("seed batches: " + "; ".join(f"{t[0].game} {t[0].agent} seeds {','.join(str(s.seed) for s in t)}"
                                                 for t in tasks if len(t) > 1))
            parallel = max(1, min(slots, len(tasks)))
            queue, running = list(tasks), {}
            last_progress = 0.0
            totals = {s.name: _total_frames(s) for s in todo}
            try:
                while queue or running:
                    while queue and len(running) < parallel:
                        group = queue.pop(0)
                        ref = (one.options(**options).remote(group[0], control, transport) if len(group) == 1 else
                               batch.options(**options).remote(group, control, transport))
                        running[ref] = group
                    ready, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
                    for ref in ready:
                        for outcome in _outcomes(ray, ref, running.pop(ref)):
                            outcomes[outcome["status"]].append(outcome)
                            if outcome["status"] == "failed":
                                log(f"{outcome['run']}: failed: {outcome['reason']}")
                    if time.monotonic() - last_progress >= progress_period_s or not (queue or running):
                        log(_progress_line(ray, control, specs, totals, done, failed, running, queue, skipped, start))
                        last_progress = time.monotonic()
            except KeyboardInterrupt:
                log("stopping the sweep: every running run saves a checkpoint "
                    f"(continue with: atari-dqn sweep --resume {out})")
                ray.get(control.stop.remote())
                for ref, group in running.items():
                    for outcome in _outcomes(ray, ref, group):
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

        page = write_report([load_run(p) for p in finished], out / rundir.REPORT_DIR,
                            warn=lambda m: log(f"report: {m}"))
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


def _outcomes(ray: Any, ref: Any, group: list[RunSpec]) -> list[dict[str, Any]]:
    """The outcomes of a task's runs (one run, or a seed batch's)."""
    try:
        result = ray.get(ref)
    except Exception as e:  # the task's worker died more often than it is retried
        return [{"run": spec.name, "status": "failed", "reason": _one_line(f"{type(e).__name__}: {e}")}
                for spec in group]
    return result if isinstance(result, list) else [result]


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
    active = [spec for group in running.values() for spec in group]
    fps = sum(reports.get(spec.name, (0, 0.0))[1] for spec in active)
    left_frames = 0
    for spec in active + [spec for group in queue for spec in group]:
        left_frames += max(0, totals[spec.name] - reports.get(spec.name, (0, 0.0))[0])
    left = f"{left_frames / fps / 60:.0f} min left at that rate" if fps > 0 else "time left: not yet known"
    return (f"sweep: {len(done) + len(skipped)}/{len(specs)} done, {len(active)} running, "
            f"{sum(map(len, queue))} queued, "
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
