"""The Python API: what the `atari-dqn` command does, as typed functions.

    from atari_dqn import api

    config = api.make_config("nature", game="Pong", total_frames=10_000_000)
    result = api.train(config, "runs/pong")          # or api.resume("runs/pong")
    policy = api.load_policy("runs/pong")            # a run, a checkpoint folder or a model file
    scores = api.evaluate(policy, episodes=30)       # the preset's protocol and epsilon
    actions = policy.act(observations)               # (K, 4, 84, 84) uint8 -> (K,) actions

Every function raises `api.UserError` (one line, naming the file or setting) for bad input,
the same errors the command prints. A run started here is the same run the command starts: the
same directory layout, lock, checkpoints and resume.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from atari_dqn import config as _config
from atari_dqn.config import Config
from atari_dqn.errors import UserError
from atari_dqn.evaluate import EvalResult
from atari_dqn.runlock import LOCK_NAME, RunLock
from atari_dqn.train import MODEL_NAME, TrainResult, Trainer

__all__ = ["Config", "EvalResult", "Policy", "TrainResult", "UserError", "default_run_dir", "evaluate",
           "load_policy", "make_config", "resume", "train"]

Log = Callable[[str], None]


def _quiet(message: str) -> None:
    pass


def resolve_device(name: str | torch.device = "auto") -> torch.device:
    """`auto` is a CUDA GPU when there is one, else the CPU; `cuda` without a GPU is refused."""
    if isinstance(name, torch.device):
        return name
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA GPU is available on this machine (use --device cpu or auto)")
    if name not in ("cpu", "cuda"):
        raise UserError(f"unknown device {name!r}; use auto, cpu or cuda")
    return torch.device(name)


def make_config(preset: str = "nature", **overrides: Any) -> Config:
    """A preset's settings with `overrides` on top, e.g. `make_config("nature", game="Pong",
    batch_size=64)`; the game may be given in any spelling. Unknown keys and bad values raise
    UserError. `atari-dqn settings` lists every key with its default and unit."""
    from atari_dqn.games import normalize_game

    if "game" in overrides:
        overrides["game"] = normalize_game(str(overrides["game"]))
    return _config.make_config(preset, overrides)


def default_run_dir(config: Config) -> Path:
    """runs/GAME-PRESET-seedN, the directory a run goes to when none is given."""
    from atari_dqn.games import display_name

    return Path("runs") / f"{display_name(config.game)}-{config.preset}-seed{config.seed}"


def train(config: Config, run_dir: str | Path | None = None, *, device: str | torch.device = "auto",
          force: bool = False, progress: bool = True, tensorboard: bool = True, log: Log = _quiet) -> TrainResult:
    """Train a new run of `config` in `run_dir` (default `default_run_dir(config)`).

    A directory that already holds a run is refused unless `force` (which removes that run
    completely first, or refuses if it cannot); `resume` continues one. Another process training
    in the same directory is refused. `log` receives the start line.
    """
    device = resolve_device(device)
    run_dir = Path(run_dir) if run_dir is not None else default_run_dir(config)
    if run_dir.exists() and not run_dir.is_dir():
        raise UserError(f"--run-dir {run_dir} is a file, not a directory")
    created = not run_dir.exists()
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create run directory {run_dir}: {e.strerror}") from None
    with RunLock(run_dir):  # refuses while another process trains here
        if not created and any(p.name != LOCK_NAME for p in run_dir.iterdir()):
            if not force:
                raise UserError(_existing_run_message(run_dir))
            _clear_run_dir(run_dir)
        log(start_line(config, device, run_dir))
        for warning in config.warnings():
            log(f"warning: {warning}")
        return Trainer(config, run_dir, device, progress=progress, tensorboard=tensorboard).run()


def start_line(config: Config, device: torch.device, run_dir: Path) -> str:
    """What a new run says first: game, preset, length in both units, device, replay memory size."""
    from atari_dqn.games import display_name
    from atari_dqn.replay import memory_bytes

    gigabytes = memory_bytes(config.replay_capacity_steps, config.num_envs,
                             prioritized=config.replay == "prioritized") / 1e9
    return (f"training {display_name(config.game)} ({config.preset} agent, {config.protocol} protocol) for "
            f"{config.total_frames:,} frames ({config.total_frames // config.action_repeat_frames:,} agent steps) "
            f"on {device}, {config.num_envs} envs, replay memory {config.replay_capacity_steps:,} transitions "
            f"({gigabytes:.2f} GB); run directory {run_dir}")


def resume(run_dir: str | Path, *, total_frames: int | None = None, device: str | torch.device = "auto",
           progress: bool = True, tensorboard: bool = True) -> TrainResult:
    """Continue the run in `run_dir` from its newest checkpoint, exactly; `total_frames` may extend it."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise UserError(f"--resume {run_dir}: no such run directory")
    device = resolve_device(device)
    with RunLock(run_dir):
        return Trainer.resume(run_dir, device, total_frames=total_frames, progress=progress,
                              tensorboard=tensorboard).run()


def _existing_run_message(run_dir: Path) -> str:
    from atari_dqn.checkpoint import complete_checkpoints

    if complete_checkpoints(run_dir):
        return (f"run directory {run_dir} already exists; continue it with --resume {run_dir}, "
                f"or pass --force to start it again from scratch")
    return (f"run directory {run_dir} holds a run that saved no checkpoint (it cannot be resumed); "
            f"pass --force to start it again from scratch, or choose another --run-dir")


def _clear_run_dir(run_dir: Path) -> None:
    """--force: remove what an earlier run left (only the files a run writes), completely or not at all
    started: a file that cannot be removed ends the command before the new run writes anything."""
    from atari_dqn.checkpoint import CHECKPOINTS_DIR

    names = ["config.json", "episodes.csv", "train.csv", "evals.csv", "summary.json", MODEL_NAME,
             CHECKPOINTS_DIR, "tensorboard"]
    paths = [run_dir / name for name in names] + sorted(run_dir.glob("eval-*.json"))
    for path in paths:
        try:
            if path.is_symlink() or path.is_file():
                path.unlink()  # a link goes, never what it points to
            elif path.is_dir():
                shutil.rmtree(path)
        except OSError as e:
            raise UserError(f"--force: cannot remove {path}: {e.strerror or e}; the old run is not fully "
                            f"removed, so no new run was started in {run_dir}") from None


# ----------------------------------------------------------------- trained networks
@dataclass
class Policy:
    """A trained Q-network ready to act, with what it is: where its weights came from and how
    long they trained (`frames`, `updates`; None where the file does not record it)."""

    network: torch.nn.Module
    config: Config
    num_actions: int
    source: Path
    frames: int | None
    updates: int | None
    device: torch.device
    note: str | None = None  # why these weights were chosen, when a run directory offered two

    @torch.no_grad()
    def q_values(self, observations: np.ndarray) -> np.ndarray:
        """Q(s, a) for every action: (K, history, 84, 84) uint8 -> (K, num_actions) float32."""
        return self.network(torch.as_tensor(observations, device=self.device)).float().cpu().numpy()

    @torch.no_grad()
    def features_and_q_values(self, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The last hidden layer (K, 512) and Q(s, a) (K, num_actions) of a batch of observations."""
        features, q = self.network.features_and_q(torch.as_tensor(observations, device=self.device))
        return features.float().cpu().numpy(), q.float().cpu().numpy()

    def act(self, observations: np.ndarray, epsilon: float = 0.0, rng: np.random.Generator | None = None
            ) -> np.ndarray:
        """One action per observation: greedy, or epsilon-greedy with `rng` (a fresh one if None)."""
        from atari_dqn.agent import epsilon_greedy

        return epsilon_greedy(self.network, observations, epsilon, rng or np.random.default_rng(), self.device)


def load_policy(path: str | Path, device: str | torch.device = "auto") -> Policy:
    """The network of a model file (.safetensors), of one checkpoint folder, or of a run directory
    (its model.safetensors, or its newest checkpoint when that is newer: a resumed run killed
    with -9). Damaged or foreign files raise UserError naming them; nothing in them is run."""
    from atari_dqn.games import normalize_game
    from atari_dqn.networks import build_network

    path = Path(path)
    device = resolve_device(device)
    tensors, config, num_actions, source, frames, updates, note = _load_weights(path)
    try:  # a model of a game this ale-py does not ship: one line, not a crash
        config = config.replace(game=normalize_game(config.game))
    except UserError as e:
        raise UserError(f"{source}: {e}") from None
    network = build_network(config, num_actions, device)
    try:
        network.load_state_dict(tensors)
    except (RuntimeError, TypeError, AttributeError, KeyError, ValueError):
        raise UserError(f"{source}: the weights do not fit the {describe_network(config)} its config describes, "
                        f"with {num_actions} actions") from None
    network.eval()
    return Policy(network, config, num_actions, source, frames, updates, device, note)


def describe_network(config: Config) -> str:
    """`Nature Q-network`, `dueling noisy C51 Q-network`, ...: what build_network makes of `config`."""
    kinds = [name for name, on in (("dueling", config.dueling), ("noisy", config.noisy)) if on]
    if config.distribution != "none":
        kinds.append(config.distribution.upper())
    return f"{' '.join(kinds) or 'Nature'} Q-network"


def evaluate(policy: Policy | str | Path, *, episodes: int | None = None, epsilon: float | None = None,
             protocol: str | None = None, seed: int = 0) -> EvalResult:
    """Play `episodes` evaluation episodes (default: the preset's, 30 for nature) at `epsilon`
    (default: the preset's, 0.05 for nature) under `protocol` (default: the one it trained under)."""
    from atari_dqn.evaluate import evaluate as play

    if not isinstance(policy, Policy):
        policy = load_policy(policy)
    config = policy.config
    return play(policy.network, config, episodes=episodes or config.eval_episodes,
                epsilon=config.eval_epsilon if epsilon is None else epsilon, seed=seed, protocol=protocol,
                device=policy.device)


def _load_weights(path: Path) -> tuple[dict, Config, int, Path, int | None, int | None, str | None]:
    """(tensors, config, num_actions, source, frames, updates, note) of a model file, a checkpoint
    folder or a run directory."""
    from atari_dqn.checkpoint import (STATE_FILE, complete_checkpoints, load_checkpoint, load_model,
                                      load_run_checkpoint, model_training, verify_checkpoint_dir)

    if path.is_dir() and (path / STATE_FILE).is_file():
        verify_checkpoint_dir(path)
        return (*_from_checkpoint(load_checkpoint(path / STATE_FILE), path), None)
    if path.is_dir():
        model, checkpoints = path / MODEL_NAME, complete_checkpoints(path)
        newest = int(checkpoints[-1].name) if checkpoints else None
        if model.exists():
            frames, updates = model_training(model)
            if newest is None or frames is None or frames >= newest:
                return (*load_model(model), model, frames, updates, None)
            note = (f"the newest checkpoint ({newest:,} frames) is newer than {MODEL_NAME} ({frames:,} frames): "
                    f"the run went on after the model was written, so the checkpoint is evaluated")
        elif checkpoints:
            note = f"no {MODEL_NAME} yet: the newest checkpoint is evaluated"
        else:
            raise UserError(f"{path} holds neither {MODEL_NAME} nor a checkpoint")
        import sys

        state, _, directory = load_run_checkpoint(path, warn=lambda m: print(m, file=sys.stderr))
        return (*_from_checkpoint(state, directory), note)
    if path.exists():
        return (*load_model(path), path, *model_training(path), None)
    raise UserError(f"no run directory or model file at {path}")


def _from_checkpoint(state: dict, directory: Path) -> tuple[dict, Config, int, Path, int, int]:
    from atari_dqn.checkpoint import STATE_FILE
    from atari_dqn.train import check_state

    source = directory / STATE_FILE
    try:
        config = _config.config_from_dict(state["config"], older_versions=True)
    except (KeyError, TypeError, ValueError) as e:
        raise UserError(f"{source} does not hold a usable atari-dqn training config ({e})") from None
    except UserError as e:
        raise UserError(f"{source}: {e}") from None
    check_state(state, config, source, weights_only=True)
    return (state["agent"]["online"], config, state["num_actions"], directory,
            state["counters"]["steps"] * config.action_repeat_frames, state["counters"]["updates"])
