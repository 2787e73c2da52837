"""Schedules in agent steps: exploration's epsilon, and prioritized replay's beta.

Nature DQN (and DeepMind's released code): a uniform random policy (epsilon 1) fills the replay
memory for `replay_start_steps` agent steps; from there epsilon falls linearly from 1.0 to 0.1
over 1,000,000 agent steps (4M emulator frames), then stays at 0.1. The shapes below take the
agent steps counted from the replay start.
"""

from __future__ import annotations

import math

from atari_dqn.config import Config


def linear_epsilon(steps: int, start: float, end: float, decay_steps: int) -> float:
    """Nature DQN: linear from `start` at step 0 to `end` at `decay_steps`, then fixed."""
    fraction = min(1.0, max(0, steps) / decay_steps)
    return (1.0 - fraction) * start + fraction * end


def exponential_epsilon(steps: int, start: float, end: float, decay_steps: int) -> float:
    """The DemonAttack report: geometric decay from `start` to `end`, reached at `decay_steps`.

    A geometric curve cannot reach 0, so with `start` or `end` at 0 it falls back to linear.
    """
    if steps >= decay_steps:
        return end
    if start <= 0.0 or end <= 0.0:
        return linear_epsilon(steps, start, end, decay_steps)
    return start * math.exp(math.log(end / start) * max(0, steps) / decay_steps)


SCHEDULES = {"linear": linear_epsilon, "exponential": exponential_epsilon}


def epsilon_at(steps: int, schedule: str, start: float, end: float, decay_steps: int) -> float:
    """Epsilon `steps` agent steps into the decay, under the named schedule."""
    return SCHEDULES[schedule](steps, start, end, decay_steps)


def training_epsilon(config: Config, steps: int) -> float:
    """Epsilon of the behaviour policy after `steps` agent steps of training (summed over the envs).

    1.0 until the replay start (the uniform random policy that fills the memory), then the
    configured decay over `epsilon_decay_after_replay_start_steps` agent steps, or over
    `epsilon_decay_fraction` of the run's agent steps where that is set. The pqn loop has no replay
    start: its decay counts from step 0.
    """
    start = 0 if config.algorithm == "pqn" else config.replay_start_steps
    if steps < start:
        return 1.0
    decay = (max(1, round(config.epsilon_decay_fraction * config.run_steps)) if config.epsilon_decay_fraction
             else config.epsilon_decay_after_replay_start_steps)
    return epsilon_at(steps - start, config.epsilon_schedule, config.epsilon_start, config.epsilon_end, decay)


def priority_beta(config: Config, steps: int) -> float:
    """Prioritized replay's importance-weight exponent after `steps` agent steps (Schaul et al. 2016):
    `priority_beta_start` when learning starts, moving linearly to `priority_beta_end` (1 in the
    paper) over `priority_beta_anneal_steps` agent steps (0: over the rest of training, the paper's
    "end of learning")."""
    span = config.priority_beta_anneal_steps or max(
        1, -(-config.total_frames // config.action_repeat_frames) - config.replay_start_steps)
    return linear_epsilon(steps - config.replay_start_steps, config.priority_beta_start, config.priority_beta_end,
                          span)
