"""Training progress: a tqdm bar on a terminal, a plain line every so often elsewhere.

The time left is estimated phase by phase. The random warm-up that fills the replay memory runs
several times faster than learning, so a single frames-per-second figure taken from it would
promise a run of days in hours. Until learning has run for a while, the learning phase is priced
from `learn_seconds_per_frame` (what the updates and greedy actions add to each frame, timed by
the trainer on throwaway copies of its networks) on top of the env's measured cost per frame;
after that, from the rate measured since learning started.
"""

from __future__ import annotations

import contextlib
import copy
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, TextIO

import numpy as np


def _duration(seconds: float) -> str:
    seconds = int(max(0, seconds))
    days, rem = divmod(seconds, 86400)
    h, rem = divmod(rem, 3600)
    clock = f"{h}:{rem // 60:02d}:{rem % 60:02d}"
    return f"{days}d {clock}" if days else clock


class Progress:
    """Shows frames done, frames/s, time left, the recent score and epsilon.

    `update` is cheap enough to call every loop iteration: it only draws every `interval_s`.
    """

    def __init__(self, total_frames: int, start_frames: int = 0, *, learn_start_frames: int = 0,
                 learn_seconds_per_frame: float | None = None, stream: TextIO | None = None,
                 tty: bool | None = None, plain_interval_s: float = 30.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.total = total_frames
        self.learn_start = learn_start_frames
        self.learn_cost = learn_seconds_per_frame
        self.interval_s = 0.5 if self.tty else plain_interval_s
        self.clock = clock
        self._last = self._start_time = clock()
        self._last_frames = self._start_frames = start_frames
        self._rate: float | None = None  # smoothed recent frames/s
        self._random_rate: float | None = None  # frames/s of the random warm-up
        self._learn_since: tuple[float, int] | None = None  # (time, frames) when learning started
        if start_frames >= learn_start_frames:
            self._learn_since = (self._start_time, start_frames)
        self._printed = False
        self._bar = None
        if self.tty:
            from tqdm import tqdm

            self._bar = tqdm(total=total_frames, initial=start_frames, unit="frame", unit_scale=True,
                             dynamic_ncols=True, file=self.stream, smoothing=0.05,
                             bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}, {rate_fmt}{postfix}]")
            self._shown = start_frames

    def seconds_left(self, frames: int, now: float) -> float | None:
        """The estimated time to `total_frames`, or None while nothing has been measured."""
        learning_rate = None
        if self._learn_since is not None and now - self._learn_since[0] >= 30.0:
            start_time, start_frames = self._learn_since
            learning_rate = (frames - start_frames) / max(now - start_time, 1e-9)
        if learning_rate is None and self._random_rate and self.learn_cost is not None:
            learning_rate = 1.0 / (1.0 / self._random_rate + self.learn_cost)
        if learning_rate is None:
            learning_rate = self._rate
        if not learning_rate or learning_rate <= 0:
            return None
        random_left = max(0, self.learn_start - frames)
        random_rate = self._random_rate or learning_rate
        return random_left / random_rate + (self.total - max(frames, self.learn_start)) / learning_rate

    def update(self, frames: int, score: float | None, epsilon: float, force: bool = False) -> None:
        now = self.clock()
        if self._learn_since is None and frames >= self.learn_start:  # once: the warm-up just ended
            self._random_rate = (frames - self._start_frames) / max(now - self._start_time, 1e-9)
            self._learn_since = (now, frames)
        if not force and now - self._last < self.interval_s:
            return
        if force and not self.tty and frames == self._last_frames and self._printed:
            return  # that line was just printed
        recent = (frames - self._last_frames) / max(now - self._last, 1e-9)
        self._rate = recent if self._rate is None else 0.5 * self._rate + 0.5 * recent
        if self._learn_since is None:
            self._random_rate = self._rate
        self._last, self._last_frames = now, frames
        left = self.seconds_left(frames, now)
        left_text = "?" if left is None else _duration(left)
        score_text = "-" if score is None else f"{score:.1f}"
        if self._bar is not None:
            self._bar.update(frames - self._shown)
            self._shown = frames
            self._bar.set_postfix_str(f"left {left_text}  score {score_text}  eps {epsilon:.3f}", refresh=True)
            return
        self._printed = True
        print(f"frames {frames:,}/{self.total:,} ({100 * frames / self.total:.1f}%)  {self._rate:,.0f} frames/s  "
              f"left {left_text}  score {score_text}  eps {epsilon:.3f}", file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


class EpisodeLines:
    """One line per episode as it ends, for `eval` and `inspect`: plain lines, flushed at once, so a
    log or a pipe shows them too; on a terminal, the same lines above a tqdm bar of the episodes done
    (the bar on `bar_stream`, stderr)."""

    def __init__(self, total: int, *, out: TextIO | None = None, bar_stream: TextIO | None = None,
                 tty: bool | None = None) -> None:
        self.out = out or sys.stdout
        bar_stream = bar_stream or sys.stderr
        if tty is None:
            tty = self.out.isatty() and bar_stream.isatty()
        self._bar = None
        if tty:
            from tqdm import tqdm

            self._bar = tqdm(total=total, unit="episode", file=bar_stream, dynamic_ncols=True, leave=False,
                             mininterval=0)  # episodes are seconds apart: draw each one

    def line(self, text: str) -> None:
        if self._bar is None:
            print(text, file=self.out, flush=True)
            return
        self._bar.write(text, file=self.out)
        self.out.flush()
        self._bar.update(1)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


@contextlib.contextmanager
def sigint_deferred() -> Iterator[None]:
    """Hold a Ctrl-C that comes inside the block until the block has run (then it acts as it would
    have): an episode is kept and its line printed together, or neither. Only the main thread can
    hold it; elsewhere the block runs as it is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[tuple] = []
    previous = signal.signal(signal.SIGINT, lambda *caught: pending.append(caught))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if pending and callable(previous):
            previous(*pending[0])


def learning_seconds_per_frame(agent: Any, config: Any, num_envs: int, frame_shape: tuple[int, ...], *,
                               weights: np.ndarray | None, updates: int = 8, seeds: int = 1) -> float:
    """What learning adds to each frame once it starts (the updates due, and greedy actions), timed
    on throwaway copies of the networks with a synthetic minibatch: nothing of the run changes.
    `weights`: the minibatch's importance weights (None for a uniform sampler). With `seeds` > 1 it
    is a seed batch's (`runs/seeds.py`): S fresh agents of `agent`'s config, stacked, update and act
    together, and the cost is per frame of each seed (the frames the batch's progress line counts)."""
    from atari_dqn.learning.replay import Batch

    c, k = config, num_envs
    rng = np.random.default_rng(0)
    shape = (c.batch_size, c.history_frames, *frame_shape)

    def batch() -> Batch:
        return Batch(states=rng.integers(0, 256, shape, dtype=np.uint8),
                     actions=rng.integers(0, agent.num_actions, c.batch_size),
                     returns=np.zeros(c.batch_size, np.float32), discounts=np.full(c.batch_size, c.gamma, np.float32),
                     next_states=rng.integers(0, 256, shape, dtype=np.uint8),
                     streams=np.zeros(c.batch_size, np.int64), slots=np.zeros(c.batch_size, np.int64),
                     weights=weights)

    observations = rng.integers(0, 256, (k, *shape[1:]), dtype=np.uint8)
    if seeds == 1:
        agent, minibatch = copy.deepcopy(agent), batch()

        def learn() -> Any:
            return agent.learn(minibatch).loss

        def act() -> Any:
            return agent.act(observations, 0.0)
    else:
        from atari_dqn.learning.agent import Agent
        from atari_dqn.learning.stacked import StackedAgents

        stacked = StackedAgents([Agent(agent.num_actions, agent.config.replace(seed=agent.config.seed + s),
                                       agent.device) for s in range(seeds)])
        minibatches = [batch() for _ in range(seeds)]

        def learn() -> Any:
            return stacked.learn(minibatches).loss

        def act() -> Any:
            return stacked.act([observations] * seeds, 0.0)
    for _ in range(3):  # warm-up: the first passes of each shape build their kernels
        learn()
        act()
    start = time.perf_counter()
    for _ in range(updates):
        loss = learn()
    loss.sum().item()
    update_s = (time.perf_counter() - start) / updates
    start = time.perf_counter()
    for _ in range(updates):
        act()
    act_s = (time.perf_counter() - start) / updates
    frames_per_vector_step = k * c.action_repeat_frames
    return (act_s + update_s * k * c.period_updates / c.update_period_steps) / frames_per_vector_step
