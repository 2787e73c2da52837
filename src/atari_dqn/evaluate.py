"""Evaluation episodes under a named protocol, and the comparison with the published scores.

Episodes run in parallel in K envs. Each env plays a fixed quota of the episodes (30 episodes on
8 envs: 4,4,4,4,4,4,3,3), so long episodes are never under-counted the way "the first N episodes
to finish" would under-count them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from atari_dqn.agent import epsilon_greedy
from atari_dqn.config import Config
from atari_dqn.envs import PROTOCOLS, episode_seeds, make_env
from atari_dqn.errors import UserError
from atari_dqn.networks import QNetwork

MAX_EVAL_ENVS = 8


@dataclass
class EvalResult:
    """Raw game scores of evaluation episodes, and how they were obtained."""

    game: str
    protocol: dict[str, Any]
    epsilon: float
    seed: int
    scores: list[float]
    lengths_frames: list[int]
    mean: float = field(init=False)
    std: float = field(init=False)

    def __post_init__(self) -> None:
        self.mean = float(np.mean(self.scores))
        self.std = float(np.std(self.scores))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def evaluate(network: QNetwork, config: Config, *, episodes: int, epsilon: float, seed: int,
             protocol: str | None = None, device: torch.device = torch.device("cpu")) -> EvalResult:
    """Play `episodes` episodes epsilon-greedily with `network`; scores are raw game scores.

    A noisy network plays in eval mode: with fresh noise at every step, or with its mean weights
    (the config's `noisy_eval`, which `build_network` gave the network)."""
    proto = PROTOCOLS[protocol or config.protocol]
    num_envs = min(episodes, MAX_EVAL_ENVS)
    quotas = np.full(num_envs, episodes // num_envs) + (np.arange(num_envs) < episodes % num_envs)
    env = make_env(config, num_envs, evaluation=True, protocol=proto.name)
    if env.num_actions != network.num_actions:  # ale-py waits forever on an action it does not have
        env.close()
        raise UserError(f"the network has {network.num_actions} actions, {config.game} has {env.num_actions}: "
                        f"these weights are not for this game")
    rng = np.random.default_rng([seed, 2])
    generator = torch.Generator(device=device).manual_seed(seed)  # a noisy network's noise
    scores: list[float] = []
    lengths: list[int] = []
    done_count = np.zeros(num_envs, dtype=np.int64)
    score = np.zeros(num_envs)
    length = np.zeros(num_envs, dtype=np.int64)
    was_training = network.training
    network.eval()
    try:
        obs, _ = env.reset(episode_seeds(seed, np.arange(num_envs), done_count, "eval"))
        while (done_count < quotas).any():
            actions = epsilon_greedy(network, obs, epsilon, rng, device, generator)
            obs, reward, terminated, truncated, _ = env.step(actions)
            score += reward
            length += 1
            ended = terminated | truncated
            if ended.any():
                envs = np.flatnonzero(ended)
                for k in envs:
                    if done_count[k] < quotas[k]:
                        scores.append(float(score[k]))
                        lengths.append(int(length[k]) * config.action_repeat_frames)
                    done_count[k] += 1
                score[envs] = 0.0
                length[envs] = 0
                obs, _ = env.reset(episode_seeds(seed, envs, done_count[envs], "eval"), mask=ended)
    finally:
        env.close()
        network.train(was_training)
    return EvalResult(game=config.game, protocol=proto.to_dict(), epsilon=epsilon, seed=seed,
                      scores=scores, lengths_frames=lengths)
