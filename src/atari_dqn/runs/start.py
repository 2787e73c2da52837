"""Starting a run and continuing one: what `atari-dqn train` and `train --resume` do (and
`api.train`, `api.resume`, a sweep's tasks), with the run directory's checks, lock and --force."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path

import torch

from atari_dqn import checks
from atari_dqn.config import Config
from atari_dqn.errors import UserError
from atari_dqn.runs import rundir
from atari_dqn.runs.checkpoint import STATE_FILE, complete_checkpoints, is_model_file, load_checkpoint, load_run_checkpoint
from atari_dqn.runs.cpu import thread_count
from atari_dqn.runs.rollouts import RolloutTrainer
from atari_dqn.runs.runlock import RunLock
from atari_dqn.runs.state import state_config
from atari_dqn.runs.stopping import TrainResult
from atari_dqn.runs.train import Trainer

Log = Callable[[str], None]


def _quiet(message: str) -> None:
    pass


def train(config: Config, run_dir: str | Path | None = None, *, device: str | torch.device = "auto",
          force: bool = False, progress: bool = True, tensorboard: bool = True, log: Log = _quiet) -> TrainResult:
    """Train a new run of `config` in `run_dir` (default `rundir.default_run_dir(config)`).

    `run_dir` may be new, empty, or a run directory (`run_directory_kind`). One that holds a run is
    refused unless `force`, which removes what that run wrote (nothing else) completely first, or
    refuses if it cannot; `resume` continues one. A folder of other files is refused, `force` or
    not, and nothing in it is touched. Another process training in the same directory is refused.
    `log` receives the start line.
    """
    config = checks.config(config)
    run_dir = rundir.default_run_dir(config) if run_dir is None else checks.path(run_dir, "run_dir")
    force, progress, tensorboard = (checks.flag(force, "force"), checks.flag(progress, "progress"),
                                    checks.flag(tensorboard, "tensorboard"))
    if not callable(log):
        raise UserError(f"log: expected a function of one line (str), got {type(log).__name__}")
    device = checks.device(device)
    _check_new_run_dir(run_dir)
    with RunLock(run_dir):  # refuses while another process trains here
        _clear_for_training(run_dir, force)
        log(start_line(config, device, run_dir))
        for warning in config.warnings():
            log(f"warning: {warning}")
        return loop_class(config)(config, run_dir, device, progress=progress, tensorboard=tensorboard).run()


def _check_new_run_dir(run_dir: Path) -> None:
    """What `train` refuses before it takes the run's lock; then the directory exists."""
    if run_dir.exists() and not run_dir.is_dir():
        raise UserError(f"--run-dir {run_dir} is a file, not a directory")
    if run_dir.exists() and run_directory_kind(run_dir) == "foreign":  # before the lock: it writes its pid file
        raise UserError(not_a_run_message(run_dir))
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create run directory {run_dir}: {e.strerror}") from None


def _clear_for_training(run_dir: Path, force: bool) -> None:
    """Under the run's lock: refuse a run already there unless `force`, which clears it."""
    kind = run_directory_kind(run_dir)  # again: under the lock, what it holds stays as it is now
    if kind == "foreign":
        raise UserError(not_a_run_message(run_dir))
    if kind == "run":
        if not force:
            raise UserError(existing_run_message(run_dir))
        rundir.clear_run_dir(run_dir)


def seed_run_dirs(config: Config, seeds: list[int], parent: Path | None = None) -> list[Path]:
    """Where a seed batch's runs go: PARENT/GAME-PRESET-seedN (PARENT: `runs`), as a sweep lays them out."""
    parent = Path("runs") if parent is None else parent
    return [parent / rundir.default_run_dir(config.replace(seed=seed)).name for seed in seeds]


def train_seeds(config: Config, seeds: list[int], parent: str | Path | None = None, *,
                device: str | torch.device = "auto", force: bool = False, progress: bool = True,
                tensorboard: bool = True, log: Log = _quiet,
                run_dirs: list[Path] | None = None) -> list[TrainResult]:
    """Train runs of `config` for each of `seeds` in one process, as a batch (`runs/seeds.py`), into
    `seed_run_dirs(config, seeds, parent)` (or `run_dirs`, one per seed: a sweep's folders); each
    directory is checked, locked and forced as `train`'s."""
    from atari_dqn.learning.stacked import batch_config
    from atari_dqn.runs.seeds import SeedBatch, refuse

    config = checks.config(config)
    if isinstance(seeds, (str, bytes)) or not hasattr(seeds, "__iter__"):
        raise UserError(f"seeds: expected a list of seeds, got {type(seeds).__name__}")
    seeds = [checks.seed(seed, "seeds") for seed in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise UserError("seeds: expected one or more different seeds")
    parent = None if parent is None else checks.path(parent, "run_dir")
    force, progress, tensorboard = (checks.flag(force, "force"), checks.flag(progress, "progress"),
                                    checks.flag(tensorboard, "tensorboard"))
    device = checks.device(device)
    refuse(config, device, len(seeds))
    if len(seeds) > 1:
        config = batch_config(config)
    configs = [checks.config(config.replace(seed=seed)) for seed in seeds]
    if run_dirs is None:
        run_dirs = seed_run_dirs(config, seeds, parent)
    elif len(run_dirs) != len(seeds):
        raise UserError(f"run_dirs: expected one run directory per seed ({len(seeds)}), got {len(run_dirs)}")
    else:
        run_dirs = [checks.path(d, "run_dirs") for d in run_dirs]
    if len(seeds) == 1:  # a batch of one is a single run: nothing to stack
        return [train(configs[0], run_dirs[0], device=device, force=force, progress=progress,
                      tensorboard=tensorboard, log=log)]
    for run_dir in run_dirs:
        _check_new_run_dir(run_dir)
    with contextlib.ExitStack() as locks:
        for run_dir in run_dirs:
            locks.enter_context(RunLock(run_dir))
        for run_dir in run_dirs:
            _clear_for_training(run_dir, force)
        log(start_line(config, device, run_dirs[0], len(seeds)).replace(
            f"run directory {run_dirs[0]}",
            f"{len(seeds)} seeds as one batch ({', '.join(map(str, seeds))}), run directories "
            f"{run_dirs[0].parent / run_dirs[0].name.rsplit('-seed', 1)[0]}-seed{{{','.join(map(str, seeds))}}}"))
        for warning in config.warnings():
            log(f"warning: {warning}")
        return SeedBatch.start(configs, run_dirs, device, progress=progress, tensorboard=tensorboard).run()


def resume_seeds(run_dirs: list[str | Path], *, total_frames: int | None = None, device: str | torch.device = "auto",
                 progress: bool = True, tensorboard: bool = True) -> list[TrainResult]:
    """Continue the runs of a seed batch together, from the newest checkpoint they all have, exactly."""
    from atari_dqn.runs.seeds import SeedBatch

    paths = [checks.path(d, "run_dir") for d in run_dirs]
    if len(set(map(Path.resolve, paths))) != len(paths):
        raise UserError("--resume names one run directory twice")
    if total_frames is not None:
        total_frames = checks.frame_count(total_frames, "total_frames")
    for run_dir in paths:
        _check_resumable(run_dir)
    device = checks.device(device)
    with contextlib.ExitStack() as locks:
        for run_dir in paths:
            locks.enter_context(RunLock(run_dir))
        return SeedBatch.resume(paths, device, total_frames=total_frames, progress=progress,
                                tensorboard=tensorboard).run()


def loop_class(config: Config) -> type[Trainer] | type[RolloutTrainer]:
    """The training loop `config.algorithm` names: DQN's (`Trainer`) or PQN's (`RolloutTrainer`)."""
    return RolloutTrainer if config.algorithm == "pqn" else Trainer


def start_line(config: Config, device: torch.device, run_dir: Path, seeds: int = 1) -> str:
    """What a new run (or each of a batch of `seeds`) says first: game, preset, length in both units,
    device and threads, replay memory size."""
    from atari_dqn.envs.games import display_name
    from atari_dqn.learning.replay import memory_bytes

    frames = config.run_frames
    unit = "rollouts" if config.algorithm == "pqn" else "steps"
    rounded = "" if frames == config.total_frames else (
        f" (--frames {config.total_frames:,} rounded up to whole {unit} of the {config.num_envs} envs together, "
        f"{config.frames_per_round:,} frames each)")
    if config.algorithm == "pqn":
        from atari_dqn.learning.pqn import rollout_bytes

        memory = (f"rollouts of {config.pqn_rollout_steps} steps, {config.pqn_epochs} epochs x "
                  f"{config.pqn_minibatches} minibatches of {config.pqn_minibatch_size} "
                  f"({rollout_bytes(config) / 1e9:.2f} GB a rollout)")
    else:
        gigabytes = memory_bytes(config.replay_capacity_steps, config.num_envs, config.frame_shape,
                                 replay=config.replay) / 1e9
        memory = f"replay memory {config.replay_capacity_steps:,} transitions ({gigabytes:.2f} GB)"
    threads = ""
    if device.type == "cpu":
        count = thread_count(config, device, seeds)
        threads = f" ({count} thread{'s' if count != 1 else ''})"
    return (f"training {display_name(config.game)} ({config.preset} agent, {config.protocol} protocol) for "
            f"{frames:,} frames{rounded} ({frames // config.action_repeat_frames:,} agent steps) "
            f"on {device}{threads}, {config.num_envs} env{'s' if config.num_envs != 1 else ''}, {memory}; "
            f"run directory {run_dir}")


def resume(run_dir: str | Path, *, total_frames: int | None = None, device: str | torch.device = "auto",
           progress: bool = True, tensorboard: bool = True) -> TrainResult:
    """Continue the run in `run_dir` from its newest checkpoint, exactly; `total_frames` may extend it."""
    run_dir = checks.path(run_dir, "run_dir")
    if total_frames is not None:
        total_frames = checks.frame_count(total_frames, "total_frames")
    progress, tensorboard = checks.flag(progress, "progress"), checks.flag(tensorboard, "tensorboard")
    _check_resumable(run_dir)
    device = checks.device(device)
    with RunLock(run_dir):
        loaded = load_run_checkpoint(run_dir)
        config = state_config(loaded[0], loaded[2] / STATE_FILE)
        return loop_class(config).resume(run_dir, device, total_frames=total_frames, progress=progress,
                                         tensorboard=tensorboard, loaded=loaded).run()


def _check_resumable(run_dir: Path) -> None:
    if run_dir.exists() and not run_dir.is_dir():
        raise UserError(f"--resume {run_dir} is a file, not a run directory")
    if not run_dir.is_dir():
        raise UserError(f"--resume {run_dir}: no such run directory")
    if run_directory_kind(run_dir) == "foreign":
        raise UserError(f"--resume: {run_dir} is not an atari-dqn run directory (no config.json atari-dqn wrote, "
                        f"no atari-dqn checkpoint or model): there is nothing here to resume")


# Names a directory may hold and still be trained into as if empty: the run lock's pid file, and


def run_directory_kind(run_dir: Path) -> str:
    """What an existing directory is to `train`: "empty" (nothing but the lock's pid file: train
    into it), "run" (atari-dqn wrote it: its config.json carries the marker `config.save_config`
    writes, or, from versions before the marker, it holds an atari-dqn checkpoint or model file,
    which are read to tell) or "foreign" (anything else: never trained into, forced or resumed)."""
    try:
        names = [p.name for p in run_dir.iterdir()]
    except OSError as e:
        raise UserError(f"cannot read the directory {run_dir}: {e.strerror or e}") from None
    if all(name in rundir.NOT_A_RUN_YET for name in names):
        return "empty"
    if rundir.marker(run_dir / rundir.CONFIG_FILE) is not None:
        return "run"
    if (run_dir / rundir.MODEL_FILE).is_file() and is_model_file(run_dir / rundir.MODEL_FILE):
        return "run"
    for directory in reversed(complete_checkpoints(run_dir)):
        try:
            load_checkpoint(directory / STATE_FILE)
            return "run"
        except UserError:
            continue
    return "foreign"


def not_a_run_message(run_dir: Path) -> str:
    return (f"{run_dir} is not an atari-dqn run directory (it holds files atari-dqn did not write: no config.json "
            f"of a run, no atari-dqn checkpoint or model); nothing in it was touched. Choose another --run-dir, "
            f"or a new or empty directory")


def existing_run_message(run_dir: Path) -> str:
    if complete_checkpoints(run_dir):
        return (f"run directory {run_dir} already exists; continue it with --resume {run_dir}, "
                f"or pass --force to start it again from scratch")
    return (f"run directory {run_dir} holds a run that saved no checkpoint (it cannot be resumed); "
            f"pass --force to start it again from scratch, or choose another --run-dir")
