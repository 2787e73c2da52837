"""Recording an inspection: the evaluation episodes `eval` plays, with the actions `eval` chooses,
and at every agent step the Q of every action, the last hidden layer, the action, the reward and
the screen; the steps of the highest and the lowest max-Q kept whole (the frames and the screen).

The screen is what a person sees: on Atari, the full-colour screen of a second emulator
(`ScreenTwin`) played in lockstep; on the toy game, its newest frame in grey; on MinAtar, which has
no screen, its state drawn in colour by `envs.minatar.render` (one colour per channel, 160x160)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from atari_dqn.config import is_minatar
from atari_dqn.envs.ale import PROTOCOLS, ScreenTwin, action_names, make_env
from atari_dqn.envs.minatar import render
from atari_dqn.runs.evaluate import EpisodeStreams, choose_actions, episode_seed
from atari_dqn.runs.policy import Policy
from atari_dqn.runs.progress import sigint_deferred


@dataclass
class Extreme:
    """One recorded step kept whole: where it was, its Q values, the frames it was seen in."""

    episode: int
    step: int
    q: np.ndarray
    action: int
    stack: np.ndarray  # what the network saw: (history, 84, 84) uint8, or MinAtar's (1, C, 10, 10) of 0/1
    screen: np.ndarray  # (H, W, 3) uint8, what a person saw

    @property
    def value(self) -> float:
        return float(self.q.max())


@dataclass
class Recording:
    """Every agent step of the inspected episodes, and the few kept whole."""

    game: str
    action_names: list[str]
    protocol: str
    epsilon: float
    episode: list[int] = field(default_factory=list)
    step: list[int] = field(default_factory=list)
    q: list[np.ndarray] = field(default_factory=list)
    action: list[int] = field(default_factory=list)
    reward: list[float] = field(default_factory=list)
    scores: list[float] = field(default_factory=list)
    highest: Extreme | None = None
    lowest: Extreme | None = None
    first_screens: list[np.ndarray] = field(default_factory=list)  # every screen of episode 0
    features: list[np.ndarray] = field(default_factory=list)  # the last hidden layer at each step

    def values(self) -> np.ndarray:
        return np.array([q.max() for q in self.q], dtype=np.float32)

    def keep_finished(self) -> None:
        """Drop the steps of the episode still being played (after an interrupt)."""
        done = len(self.scores)
        steps = sum(e < done for e in self.episode)
        for name in ("episode", "step", "q", "action", "reward", "features"):
            del getattr(self, name)[steps:]
        if not done:
            self.first_screens.clear()
        for name in ("highest", "lowest"):
            if getattr(self, name) is not None and getattr(self, name).episode >= done:
                setattr(self, name, None)


class RecordingInterrupted(KeyboardInterrupt):
    """Ctrl-C during `record`: a KeyboardInterrupt that carries the episodes that had ended."""

    def __init__(self, recording: Recording) -> None:
        super().__init__()
        self.recording = recording


def _screen_of(stack: np.ndarray) -> np.ndarray:
    """The toy game has no colour screen: its newest frame, grey, is what a person sees."""
    return np.repeat(stack[-1][:, :, None], 3, axis=2)


def _minatar_screen_of(stack: np.ndarray) -> np.ndarray:
    """MinAtar has no screen: its state (the stack's one entry, C channels) drawn in colour."""
    return render(stack[-1])


def record(policy: Policy, *, episodes: int, epsilon: float | None = None, seed: int = 0,
           protocol: str | None = None, on_episode: Callable[[int, float, int], None] | None = None
           ) -> Recording:
    """Play `episodes` evaluation episodes one after another and record every step.

    `on_episode(index, score, agent_steps)` is called as each episode ends (index 0-based). On
    Ctrl-C, RecordingInterrupted carries the recording of the episodes that ended.

    The actions are eval's: episode i has eval's env seed and its actions come from eval's
    `choose_actions` with eval's `EpisodeStreams(seed, i)`, so for the same seed and epsilon inspect
    and `eval --seed` choose the same actions, a noisy network (or IQN) with fresh noise (acting
    fractions) at every step as eval draws them. What is recorded at each step (the Q values, the
    last hidden layer, and later the saliency) is one value function for the whole recording: the
    network as it held when the recording started (a loaded policy: its mean weights, IQN's evenly
    spaced acting fractions), read by a forward pass of its own that draws nothing. So a noisy
    network's greedy action is the argmax of that step's noisy Q, which may not be the recorded Q's."""
    config = policy.config
    network = policy.network
    proto = PROTOCOLS[protocol or config.protocol]
    epsilon = config.eval_epsilon if epsilon is None else epsilon
    env = make_env(config, 1, evaluation=True, protocol=proto.name)
    minatar = is_minatar(config.game)
    twin = None if config.game == "catch" or minatar else ScreenTwin(config, proto)
    screen_of = _minatar_screen_of if minatar else _screen_of  # the screen of the observation, without a twin
    rec = Recording(config.game, action_names(config.game, config.minatar_minimal_actions), proto.name, epsilon)
    was_training = network.training
    network.eval()  # as `evaluate` plays it
    held = _HeldValues(network)
    try:
        for index in range(episodes):
            seed_of_episode = episode_seed(seed, index)
            streams = [EpisodeStreams(seed, index, policy.device)]  # eval's episode `index`, draw for draw
            obs, _ = env.reset(np.array([seed_of_episode]))
            screen = twin.reset(seed_of_episode) if twin else screen_of(obs[0])
            score, t = 0.0, 0
            while True:
                held.restore()
                features, q = policy.features_and_q_values(obs)
                q = q[0]
                rec.features.append(features[0].astype(np.float16))
                action = int(choose_actions(network, obs, epsilon, _ONE_ENV, streams, policy.device)[0])
                value = float(q.max())  # the frames are copied only for a new extreme, not every step
                if rec.highest is None or value > rec.highest.value:
                    rec.highest = Extreme(index, t, q, action, obs[0].copy(), screen)
                if rec.lowest is None or value < rec.lowest.value:
                    rec.lowest = Extreme(index, t, q, action, obs[0].copy(), screen)
                if index == 0:
                    rec.first_screens.append(screen)
                obs, reward, terminated, truncated, _ = env.step(np.array([action]))
                screen = twin.step(action) if twin else screen_of(obs[0])
                rec.episode.append(index)
                rec.step.append(t)
                rec.q.append(q)
                rec.action.append(action)
                rec.reward.append(float(reward[0]))
                score += float(reward[0])
                t += 1
                if terminated[0] or truncated[0]:
                    break
            with sigint_deferred():  # a Ctrl-C keeps exactly the episodes it reported
                rec.scores.append(score)
                if on_episode is not None:
                    on_episode(index, score, t)
    except KeyboardInterrupt:
        rec.keep_finished()
        raise RecordingInterrupted(rec) from None
    finally:
        held.restore()  # the saliency (and the caller) see the value function that was recorded
        network.train(was_training)
        env.close()
        if twin:
            twin.close()
    return rec


_ONE_ENV = np.array([0])  # record plays its episodes one after another in one env


class _HeldValues:
    """The buffers acting redraws (noisy layers' noise, IQN's acting fractions) as they were when
    the recording started, put back before each recorded forward pass and at the end."""

    def __init__(self, network: torch.nn.Module) -> None:
        self._buffers = [(b, b.clone()) for b in network.buffers()] if getattr(network, "stochastic", False) else []

    @torch.no_grad()
    def restore(self) -> None:
        for buffer, held in self._buffers:
            buffer.copy_(held)
