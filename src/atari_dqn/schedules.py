"""Exploration schedules: epsilon as a function of the frame count."""

from __future__ import annotations

import math


def linear_epsilon(frames: int, start: float, end: float, decay_frames: int) -> float:
    """Nature DQN: linear from `start` at frame 0 to `end` at `decay_frames`, then fixed."""
    fraction = min(1.0, frames / decay_frames)
    return (1.0 - fraction) * start + fraction * end


def exponential_epsilon(frames: int, start: float, end: float, decay_frames: int) -> float:
    """The DemonAttack report: geometric decay from `start` to `end`, reached at `decay_frames`.

    A geometric curve cannot reach 0, so with `start` or `end` at 0 it falls back to linear.
    """
    if frames >= decay_frames:
        return end
    if start <= 0.0 or end <= 0.0:
        return linear_epsilon(frames, start, end, decay_frames)
    return start * math.exp(math.log(end / start) * frames / decay_frames)


SCHEDULES = {"linear": linear_epsilon, "exponential": exponential_epsilon}


def epsilon_at(frames: int, schedule: str, start: float, end: float, decay_frames: int) -> float:
    """Epsilon after `frames` emulator frames under the named schedule."""
    return SCHEDULES[schedule](frames, start, end, decay_frames)
