"""Evaluation episodes under a named protocol, and the comparison with the published scores.

Episode i (i = 0, 1, ...) of seed S is always the same episode, whatever the episode count and
however many envs play: its env seed is `episode_seed(S, i)`, and its ε draws, random actions and
(for a noisy network or IQN) noise come from its own generators, `EpisodeStreams(S, i)`. Episodes run
in parallel in up to MAX_EVAL_ENVS envs: an env that ends an episode starts the next unplayed one,
and every one of the `episodes` episodes is played to its end, so long episodes are never
under-counted the way "the first N episodes to finish" would under-count them. Scores are kept in
episode order, not in the order the episodes ended.

One forward pass serves every env whose episode acts greedily at a step. A network that draws
randomness of its own (`network.stochastic`: noisy layers with `noisy_eval = "noise"`, or IQN's
acting fractions) draws each episode's noise from that episode's generator at every step of it and
runs one forward pass per greedy env, so no episode's noise depends on which others play beside it.
The one limit: a forward pass of several states may round differently from one of a single state
(BLAS and cuDNN pick kernels by batch size), which could change a greedy action only where two
actions' values tie to within that rounding.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from atari_dqn.config import Config
from atari_dqn.envs.ale import PROTOCOLS, episode_seeds, make_env
from atari_dqn.errors import UserError
from atari_dqn.learning.networks import QNetwork
from atari_dqn.streams import EVAL_EPSILON_STREAM, EVAL_NOISE_STREAM, periodic_eval_seed

if TYPE_CHECKING:
    from atari_dqn.runs.policy import Policy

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


def episode_seed(seed: int, index: int) -> int:
    """The env seed of evaluation episode `index` (0-based) of `seed`, in the evaluation range."""
    return int(episode_seeds(seed, np.array([0]), np.array([index]), "eval")[0])


class EpisodeStreams:
    """The random numbers of one evaluation episode, drawn from (seed, episode index) alone."""

    def __init__(self, seed: int, index: int, device: torch.device = torch.device("cpu")) -> None:
        self.rng = np.random.default_rng([seed, EVAL_EPSILON_STREAM, index])
        self._noise_key = [seed, EVAL_NOISE_STREAM, index]
        self._device = device
        self._generator: torch.Generator | None = None

    def explores(self, epsilon: float, num_actions: int) -> tuple[bool, int]:
        """(whether this step's action is random, the random action); both drawn every step."""
        return bool(self.rng.random() < epsilon), int(self.rng.integers(num_actions))

    @property
    def generator(self) -> torch.Generator:
        """The episode's torch generator, for a noisy network's noise or IQN's acting fractions."""
        if self._generator is None:
            state = np.random.SeedSequence(self._noise_key).generate_state(2, dtype=np.uint32)
            self._generator = torch.Generator(device=self._device).manual_seed(int(state[0]) << 32 | int(state[1]))
        return self._generator


@torch.no_grad()
def choose_actions(network: QNetwork, observations: np.ndarray, epsilon: float, playing: np.ndarray,
                   streams: list[EpisodeStreams], device: torch.device) -> np.ndarray:
    """One action for each env of `playing` (the others get 0), each from its episode's `streams[k]`:
    random with probability epsilon, else greedy. The greedy envs share one forward pass; a
    stochastic network draws each episode's noise at every step of it and runs one forward pass per
    greedy env, so no episode's noise depends on which others play beside it."""
    actions = np.zeros(len(observations), dtype=np.int64)
    greedy = []
    for k in playing:
        explore, actions[k] = streams[k].explores(epsilon, network.num_actions)
        if network.stochastic:
            network.resample(streams[k].generator)
            if not explore:
                actions[k] = int(network(torch.as_tensor(observations[k:k + 1], device=device)).argmax(dim=1)[0])
        elif not explore:
            greedy.append(k)
    if greedy:
        q = network(torch.as_tensor(observations[greedy], device=device))
        actions[greedy] = q.argmax(dim=1).cpu().numpy()
    return actions


def partial_result(config: Config, *, protocol: str, epsilon: float, seed: int, episodes: int,
                   finished: dict[int, tuple[float, int]]) -> dict[str, Any]:
    """What an interrupted evaluation keeps: the episodes that ended (`finished`: index -> (score,
    length in frames)), in episode order and numbered from 1 as `eval` prints them, marked partial.
    No mean: the episodes that end first are the short ones, so their mean is not the policy's."""
    numbers = sorted(finished)
    return {"partial": True, "game": config.game, "protocol": PROTOCOLS[protocol].to_dict(), "epsilon": epsilon,
            "seed": seed, "episodes_requested": episodes, "episodes_finished": len(numbers),
            "episode_numbers": [i + 1 for i in numbers], "scores": [finished[i][0] for i in numbers],
            "lengths_frames": [finished[i][1] for i in numbers]}


def evaluate(network: QNetwork, config: Config, *, episodes: int, epsilon: float, seed: int,
             protocol: str | None = None, device: torch.device = torch.device("cpu"),
             on_episode: Callable[[int, float, int], None] | None = None) -> EvalResult:
    """Play `episodes` episodes epsilon-greedily with `network`; scores are raw game scores.

    `on_episode(index, score, length_frames)` is called as each episode ends (index 0-based; the
    episodes end in any order). A noisy network plays in eval mode: with fresh noise at every step,
    or with its mean weights (the config's `noisy_eval`, which `build_network` gave the network)."""
    proto = PROTOCOLS[protocol or config.protocol]
    num_envs = min(episodes, MAX_EVAL_ENVS)
    env = make_env(config, num_envs, evaluation=True, protocol=proto.name)
    if env.num_actions != network.num_actions:  # ale-py waits forever on an action it does not have
        env.close()
        raise UserError(f"the network has {network.num_actions} actions, {config.game} has {env.num_actions}: "
                        f"these weights are not for this game")
    playing = np.arange(num_envs)  # the episode each env plays; -1: none left for it
    streams = [EpisodeStreams(seed, int(i), device) for i in playing]
    next_episode = num_envs
    scores: list[float | None] = [None] * episodes
    lengths: list[int | None] = [None] * episodes
    score = np.zeros(num_envs)
    length = np.zeros(num_envs, dtype=np.int64)
    was_training = network.training
    network.eval()
    try:
        obs, _ = env.reset(np.array([episode_seed(seed, int(i)) for i in playing]))
        finished = 0
        while finished < episodes:
            actions = choose_actions(network, obs, epsilon, np.flatnonzero(playing >= 0), streams, device)
            obs, reward, terminated, truncated, _ = env.step(actions)
            score += reward
            length += 1
            ended = (terminated | truncated) & (playing >= 0)
            if not ended.any():
                continue
            starting = np.zeros(num_envs, dtype=bool)
            for k in np.flatnonzero(ended):
                i = int(playing[k])
                scores[i], lengths[i] = float(score[k]), int(length[k]) * config.action_repeat_frames
                finished += 1
                if next_episode < episodes:
                    playing[k], streams[k] = next_episode, EpisodeStreams(seed, next_episode, device)
                    next_episode += 1
                    starting[k] = True
                else:
                    playing[k] = -1
                if on_episode is not None:
                    on_episode(i, scores[i], lengths[i])
            score[ended] = 0.0
            length[ended] = 0
            if starting.any():
                obs, _ = env.reset(np.array([episode_seed(seed, int(i)) for i in playing[starting]]), mask=starting)
    finally:
        env.close()
        network.train(was_training)
    return EvalResult(game=config.game, protocol=proto.to_dict(), epsilon=epsilon, seed=seed,
                      scores=scores, lengths_frames=lengths)


def periodic_evaluation(network: QNetwork, config: Config, steps: int, device: torch.device) -> dict[str, Any]:
    """The periodic evaluation at `steps` agent steps (a fresh seed each time): the row of evals.csv."""
    result = evaluate(network, config, episodes=config.periodic_eval_episodes, epsilon=config.eval_epsilon,
                      seed=periodic_eval_seed(config.seed, steps), device=device)
    return {"episodes": len(result.scores), "epsilon": result.epsilon, "mean": result.mean, "std": result.std,
            "min": min(result.scores), "max": max(result.scores)}


def eval_settings(config: Config, episodes: int | None, epsilon: float | None, protocol: str | None
                  ) -> tuple[int, float, str]:
    """(episodes, epsilon, protocol) of an evaluation: those given, else the preset's."""
    return (episodes or config.eval_episodes, config.eval_epsilon if epsilon is None else epsilon,
            protocol or config.protocol)


class EvalInterrupted(Exception):
    """Ctrl-C during `evaluate_run`: `finished` episodes had ended; their partial result is in
    `partial` (None when none had, or when it could not be written: `error` says why)."""

    def __init__(self, episodes: int, finished: int, partial: Path | None, error: str | None = None) -> None:
        super().__init__(f"interrupted after {finished:,} of {episodes:,} episodes")
        self.episodes, self.finished, self.partial, self.error = episodes, finished, partial, error


def evaluate_run(path: Path, policy: Policy, *, episodes: int | None = None, epsilon: float | None = None,
                 protocol: str | None = None, seed: int = 0, out: Path | None = None,
                 on_episode: Callable[[int, float, int], None] | None = None) -> tuple[EvalResult, Path]:
    """Evaluate `policy`, loaded from `path` (a run directory or a model file), with the preset's
    episodes, epsilon and protocol where None, and write the result to `out` (default: `rundir.eval_path`
    in the run directory or beside the model file); returns the result and that path.

    The file holds the scores, the weights' source and training length, and the comparison with the
    published scores. Ctrl-C keeps the finished episodes in `rundir.partial_path(out)` and raises
    EvalInterrupted; a result that cannot be written raises UserError naming the file, before any
    episode is played where it can be told."""
    from atari_dqn.envs.scores import comparison
    from atari_dqn.files import check_writable, write_text
    from atari_dqn.runs.progress import sigint_deferred
    from atari_dqn.runs.rundir import eval_path, partial_path

    config = policy.config
    episodes, epsilon, protocol = eval_settings(config, episodes, epsilon, protocol)
    out = out or eval_path(path, protocol, epsilon, episodes, seed)
    check_writable(out)
    weights = {"path": str(policy.source), "frames": policy.frames, "updates": policy.updates, "note": policy.note}
    finished: dict[int, tuple[float, int]] = {}  # episode index -> (score, length in frames), as they end

    def ended(index: int, score: float, length_frames: int) -> None:
        with sigint_deferred():  # a Ctrl-C keeps exactly the episodes `on_episode` was told of
            finished[index] = (score, length_frames)
            if on_episode is not None:
                on_episode(index, score, length_frames)

    try:
        result = evaluate(policy.network, config, episodes=episodes, epsilon=epsilon, seed=seed, protocol=protocol,
                          device=policy.device, on_episode=ended)
    except KeyboardInterrupt:
        if not finished:
            raise EvalInterrupted(episodes, 0, None) from None
        partial = partial_path(out)
        kept = partial_result(config, protocol=protocol, epsilon=epsilon, seed=seed, episodes=episodes,
                              finished=finished)
        try:
            write_text(partial, json.dumps({**kept, "weights": weights}, indent=2) + "\n")
        except OSError as e:
            raise EvalInterrupted(episodes, len(finished), None, f"cannot write {partial}: {e.strerror or e}") \
                from None
        raise EvalInterrupted(episodes, len(finished), partial) from None
    try:
        write_text(out, json.dumps({**result.to_dict(), "weights": weights,
                                    "comparison": comparison(result.mean, config.game)}, indent=2) + "\n")
    except OSError as e:
        raise UserError(f"cannot write {out}: {e.strerror}") from None
    return result, out
