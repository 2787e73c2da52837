"""The Python API: what the `atari-dqn` command does, as typed functions.

    from atari_dqn import api

    config = api.make_config("nature", game="Pong", total_frames=10_000_000)
    result = api.train(config, "runs/pong")          # or api.resume("runs/pong")
    results = api.train_seeds(config, [0, 1, 2])     # one process: runs/Pong-nature-seed0 ... seed2
    policy = api.load_policy("runs/pong")            # a run, a checkpoint folder or a model file
    scores = api.evaluate(policy, episodes=30)       # the preset's protocol and epsilon
    actions = policy.act(observations)               # (K, 4, 84, 84) uint8 -> (K,) actions

Every function raises `api.UserError` (one line, naming the file or setting) for bad input,
the same errors the command prints: a wrong type, a count below one, an epsilon outside [0, 1], an
observation batch of the wrong shape (the checks are atari_dqn.checks, shared with the command).
A run started here is the same run the command starts: the same directory layout, lock,
checkpoints and resume. A run directory is one atari-dqn wrote (see `run_directory_kind`); a
folder of other files is never trained into, forced or resumed.
"""

from __future__ import annotations

from collections.abc import Callable
from os import PathLike
from pathlib import Path
from typing import Any

from atari_dqn import checks
from atari_dqn import config as _config
from atari_dqn.config import Config
from atari_dqn.errors import UserError
from atari_dqn.runs.evaluate import EvalResult
from atari_dqn.runs.policy import Policy, describe_network, load_policy
from atari_dqn.runs.rundir import default_run_dir
from atari_dqn.runs.start import resume, resume_seeds, run_directory_kind, start_line, train, train_seeds
from atari_dqn.runs.stopping import TrainResult

__all__ = ["Config", "EvalResult", "Policy", "TrainResult", "UserError", "default_run_dir", "describe_network",
           "evaluate", "load_policy", "make_config", "resolve_device", "resume", "resume_seeds", "run_directory_kind",
           "start_line", "train", "train_seeds"]

resolve_device = checks.device


def make_config(preset: str = "nature", **overrides: Any) -> Config:
    """A preset's settings with `overrides` on top, e.g. `make_config("nature", game="Pong",
    batch_size=64)`; the game may be given in any spelling. Unknown keys and bad values raise
    UserError. `atari-dqn settings` lists every key with its default and unit."""
    from atari_dqn.envs.games import normalize_game

    if not isinstance(preset, str):
        raise UserError(f"preset: expected an agent name (str), got {type(preset).__name__} {preset!r}")
    if "game" in overrides:
        overrides["game"] = normalize_game(checks.text(overrides["game"], "game"))
    return _config.make_config(preset, overrides)


def evaluate(policy: Policy | str | Path, *, episodes: int | None = None, epsilon: float | None = None,
             protocol: str | None = None, seed: int = 0,
             on_episode: Callable[[int, float, int], None] | None = None) -> EvalResult:
    """Play `episodes` evaluation episodes (default: the preset's, 30 for nature) at `epsilon`
    (default: the preset's, 0.05 for nature) under `protocol` (default: the one it trained under).
    `episodes` is a whole number of at least one, `epsilon` a probability in [0, 1], `seed` in
    [0, 2**31 - 1]: anything else raises UserError before an episode is played. Episode i is the
    same whatever `episodes` is. `on_episode(index, score, length_frames)` is called as each ends."""
    from atari_dqn.envs.ale import PROTOCOLS
    from atari_dqn.runs.evaluate import evaluate as play

    if not isinstance(policy, Policy):
        if isinstance(policy, (bytes, bytearray)) or not isinstance(policy, (str, PathLike)):
            raise UserError(f"policy: expected a Policy or a path (str or os.PathLike), got "
                            f"{type(policy).__name__} {policy!r}")
        policy = load_policy(policy)
    config = policy.config
    episodes = config.eval_episodes if episodes is None else checks.positive_count(episodes, "episodes")
    epsilon = config.eval_epsilon if epsilon is None else checks.probability(epsilon, "epsilon")
    if protocol is not None:
        protocol = checks.choice(protocol, tuple(PROTOCOLS), "protocol")
    seed = checks.seed(seed, "seed")
    if on_episode is not None and not callable(on_episode):
        raise UserError(f"on_episode: expected a function of (index, score, length_frames), got "
                        f"{type(on_episode).__name__}")
    return play(policy.network, config, episodes=episodes, epsilon=epsilon, seed=seed, protocol=protocol,
                device=policy.device, on_episode=on_episode)
