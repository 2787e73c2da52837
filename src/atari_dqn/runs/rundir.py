"""A run directory: the name of every file atari-dqn writes in one, and what makes a folder one.

    RUN/config.json        the settings, marked as atari-dqn's (`config.RUN_FORMAT`)
    RUN/train.csv ...      the logs (`LOG_NAMES`: train, episodes, evals)
    RUN/summary.json       how far it trained, written with the model
    RUN/model.safetensors  the newest weights
    RUN/checkpoints/       the checkpoints (`runs.checkpoint`)
    RUN/tensorboard/       TensorBoard's event files
    RUN/eval-*.json        each `eval`'s result (`eval_path`); partial-eval-*.json an interrupted one's
    RUN/.lock              the pid of the process training in it (`runs.runlock`)
    RUN/sweep-*.json(l)    a sweep's record of its attempts at the run, and that it is done

A folder is a run directory when atari-dqn wrote it (`runs.start.run_directory_kind` tells, from
`marker` here); `clear_run_dir` removes exactly the files a run writes, nothing else.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from atari_dqn import config as _config
from atari_dqn.errors import UserError
from atari_dqn.files import write_text

CONFIG_FILE = "config.json"
SUMMARY_FILE = "summary.json"
MODEL_FILE = "model.safetensors"
CHECKPOINTS_DIR = "checkpoints"
TENSORBOARD_DIR = "tensorboard"
LOCK_FILE = ".lock"
LOG_NAMES = ("episodes", "train", "evals")  # RUN/NAME.csv
SWEEP_DONE_FILE = "sweep-done.json"  # written last by a sweep's task: the run is trained and evaluated
SWEEP_ATTEMPTS_FILE = "sweep-attempts.jsonl"  # one line per attempt a sweep made at the run
EVAL_GLOB = "eval-*.json"  # every finished evaluation; never a partial one
PARTIAL_PREFIX = "partial-"
# What the views write by default: RUN/plots/, RUN/report/ and RUN/inspect/ (with its inspect.json).
PLOTS_DIR, REPORT_DIR, INSPECT_DIR, INSPECT_FILE = "plots", "report", "inspect", "inspect.json"
# What a directory may hold and still be a new one: the lock's pid file, and the sweep's record of
# its attempts (written before the run starts, kept by --force).
NOT_A_RUN_YET = (LOCK_FILE, SWEEP_ATTEMPTS_FILE)


def refuse_links(run_dir: Path) -> None:
    """The folders a run writes into are never symbolic links: atari-dqn does not write through links."""
    for name in (CHECKPOINTS_DIR, TENSORBOARD_DIR):
        if (run_dir / name).is_symlink():
            raise UserError(f"{run_dir / name} is a symbolic link; atari-dqn does not write through "
                            f"links (remove it, or start the run again with --force)")


def write_summary(run_dir: Path, summary: dict) -> None:
    """RUN/summary.json: how far the run trained, written (atomically) with each model file."""
    write_text(run_dir / SUMMARY_FILE, json.dumps(summary, indent=2) + "\n")


def log_path(run_dir: Path, name: str) -> Path:
    """RUN/train.csv and the other logs of `LOG_NAMES`."""
    return Path(run_dir) / f"{name}.csv"


def eval_path(path: Path, protocol: str, epsilon: float, episodes: int, seed: int) -> Path:
    """Where `eval` writes its result: one file per protocol, epsilon, episode count and seed, in the
    run directory or beside the model file, so that no evaluation overwrites another."""
    name = f"eval-{protocol}-eps{epsilon:g}-{episodes}ep-seed{seed}.json"
    return path / name if path.is_dir() else path.with_name(f"{path.stem}.{name}")


def partial_path(path: Path) -> Path:
    """Where an interrupted evaluation keeps the episodes it finished: `partial-` before the name
    it would have had (no `eval-*.json` glob matches it, so no report or sweep takes it for a result)."""
    return path.with_name(PARTIAL_PREFIX + path.name)


def default_run_dir(config: _config.Config) -> Path:
    """runs/GAME-PRESET-seedN, the directory a run goes to when none is given."""
    from atari_dqn.envs.games import display_name

    return Path("runs") / f"{display_name(config.game)}-{config.preset}-seed{config.seed}"


def marker(path: Path) -> dict | None:
    """The parsed config.json at `path` if atari-dqn wrote it (it carries the run marker), else None."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("format") == _config.RUN_FORMAT else None


def clear_run_dir(run_dir: Path) -> None:
    """--force: remove what an earlier run wrote (only the files a run writes, by the names and
    patterns it writes them under), completely or not at all started: a file that cannot be removed
    ends the command before the new run writes anything. Only ever called on a "run" directory."""
    names = [CONFIG_FILE, *(f"{name}.csv" for name in LOG_NAMES), SUMMARY_FILE, MODEL_FILE, CHECKPOINTS_DIR,
             TENSORBOARD_DIR, SWEEP_DONE_FILE]  # a sweep's run started again is not done
    paths = [run_dir / name for name in names] + sorted(run_dir.glob("eval-*-eps*-*ep-seed*.json")) + \
        sorted(run_dir.glob(f"{PARTIAL_PREFIX}eval-*-eps*-*ep-seed*.json"))
    for path in paths:
        try:
            if path.is_symlink() or path.is_file():
                path.unlink()  # a link goes, never what it points to
            elif path.is_dir():
                shutil.rmtree(path)
        except OSError as e:
            raise UserError(f"--force: cannot remove {path}: {e.strerror or e}; the old run is not fully "
                            f"removed, so no new run was started in {run_dir}") from None
