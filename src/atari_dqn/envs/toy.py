"""Catch: a tiny built-in pixel game with the same vector interface as the Atari env.

It exists so tests can prove that DQN learns end to end, in seconds, on the CPU,
through exactly the interface the Atari training env exposes.

The 84x84 screen shows a ``grid`` x ``grid`` board; each cell is ``84 // grid``
pixels square (10 for the default grid of 8) and the board is centred, leaving a
black border (2 pixels for grid 8). A ball (pixel value 255) starts in row 0 at
a uniformly random column and falls one row per step. The paddle (pixel value
128), one cell wide, lives in the bottom row and moves one cell per step
(0 = stay, 1 = left, 2 = right, clamped at the walls); it starts in the middle
column (``grid // 2``) at the start of each episode. Within a step: the paddle
moves, the ball falls, then a landing is scored: +1 if the paddle is under the
ball, else -1. A new ball then appears in row 0 at a random column.

An episode is ``balls_per_episode`` balls. ``info["lives"]`` is the number of
balls still to land, so a "life" is lost on every landing, caught or missed;
the last landing sets ``terminated``. A ball needs ``grid - 1`` steps to land
and the paddle moves before the ball on each of them, so the paddle can cross
the whole board in time: every ball is catchable from any paddle position. On
the terminal frame the landed ball is drawn (over the paddle when caught).

Resets, like ale-py's vector env: ``reset(seed, mask)`` starts new episodes in the
envs of ``mask`` only, each from its own seed, so an episode is reproducible from
its seed and its actions. Without an explicit reset, autoreset has "next step"
semantics: after a step that returned terminated or truncated for env k, the next
``step`` ignores env k's action, starts a new episode and returns its first
observation (older stack slots zero) with reward 0, terminated and truncated
False and full lives.
"""

from __future__ import annotations

import numpy as np

FRAME_SIZE = 84
BALL_PIXEL = 255
PADDLE_PIXEL = 128
ACTION_MOVES = np.array([0, -1, 1], dtype=np.int64)  # stay, left, right
ACTION_NAMES = ("NOOP", "LEFT", "RIGHT")


class CatchVectorEnv:
    """K independent Catch games stepped together, observed as stacked 84x84 uint8 frames."""

    def __init__(
        self,
        num_envs: int,
        *,
        balls_per_episode: int = 5,
        grid: int = 8,
        history_frames: int = 4,
        max_episode_steps: int | None = None,
    ) -> None:
        """Set up K games; call ``reset(seed)`` before ``step``."""
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        if balls_per_episode < 1:
            raise ValueError(f"balls_per_episode must be at least 1, got {balls_per_episode}")
        if not 2 <= grid <= FRAME_SIZE:
            raise ValueError(f"grid must be between 2 and {FRAME_SIZE}, got {grid}")
        if history_frames < 1:
            raise ValueError(f"history_frames must be at least 1, got {history_frames}")
        if max_episode_steps is not None and max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be at least 1, got {max_episode_steps}")
        self.num_envs: int = num_envs
        self.num_actions: int = len(ACTION_MOVES)
        self.frame_shape: tuple[int, int] = (FRAME_SIZE, FRAME_SIZE)
        self.best_return: float = float(balls_per_episode)
        self.balls_per_episode = balls_per_episode
        self.grid = grid
        self.history_frames = history_frames
        self.max_episode_steps = max_episode_steps
        self._cell = FRAME_SIZE // grid
        self._border = (FRAME_SIZE - self._cell * grid) // 2
        self._pixels = np.arange(self._cell, dtype=np.int64)
        self._env_index = np.arange(num_envs)

        k = num_envs
        self.ball_row = np.zeros(k, dtype=np.int64)
        self.ball_col = np.zeros(k, dtype=np.int64)
        self.paddle_col = np.zeros(k, dtype=np.int64)
        self.balls_left = np.zeros(k, dtype=np.int64)
        self.steps = np.zeros(k, dtype=np.int64)
        self.needs_reset = np.zeros(k, dtype=bool)
        # The columns of an episode's balls are drawn when it starts, so one step
        # never loops over envs; only (rare) episode starts do.
        self._ball_cols = np.zeros((k, balls_per_episode), dtype=np.int64)
        self._stack = np.zeros((k, history_frames, FRAME_SIZE, FRAME_SIZE), dtype=np.uint8)
        self._rngs: list[np.random.Generator] = []

    def reset(self, seed: int | np.ndarray, mask: np.ndarray | None = None
              ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Start a new episode in every env, or only in the envs of the boolean `mask`.

        `seed` is an int (env k then draws from ``default_rng([seed, k])``) or one seed per env
        being reset. A partial reset needs a full one first; the other envs are left untouched.
        """
        envs = self._env_index if mask is None else np.flatnonzero(mask)
        if mask is not None and not self._rngs:
            raise RuntimeError("a partial reset needs a full reset first")
        if not self._rngs:
            self._rngs = [np.random.default_rng([0, k]) for k in range(self.num_envs)]
        seeds = [[int(seed), int(k)] for k in envs] if np.isscalar(seed) else [int(s) for s in np.asarray(seed)]
        if len(seeds) != len(envs):
            raise ValueError(f"expected {len(envs)} seeds, got {len(seeds)}")
        for k, env_seed in zip(envs, seeds):
            self._rngs[k] = np.random.default_rng(env_seed)
        self._start_episodes(envs)
        self._stack[envs] = 0
        self._stack[envs, -1] = self._render()[envs]
        return self._stack.copy(), {"lives": self.balls_left.astype(np.int32)}

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Advance every env one step; returns (obs, reward, terminated, truncated, info)."""
        if not self._rngs:
            raise RuntimeError("call reset(seed) before step()")
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,):
            raise ValueError(f"actions must have shape ({self.num_envs},), got {actions.shape}")
        resetting = self.needs_reset.copy()
        active = ~resetting
        if active.any():
            acts = actions[active]
            if not np.issubdtype(acts.dtype, np.integer) or acts.min() < 0 or acts.max() >= self.num_actions:
                raise ValueError(f"actions must be integers in [0, {self.num_actions}), got {actions}")
        moves = np.zeros(self.num_envs, dtype=np.int64)
        moves[active] = ACTION_MOVES[actions[active]]

        # Active envs: move paddle, move ball, score a landing.
        self.paddle_col = np.where(active, np.clip(self.paddle_col + moves, 0, self.grid - 1), self.paddle_col)
        self.ball_row = self.ball_row + active
        self.steps = self.steps + active
        landed = active & (self.ball_row == self.grid - 1)
        caught = self.paddle_col == self.ball_col
        reward = np.where(landed, np.where(caught, 1.0, -1.0), 0.0).astype(np.float32)
        self.balls_left = self.balls_left - landed
        terminated = landed & (self.balls_left == 0)
        respawn = landed & ~terminated
        next_ball = self.balls_per_episode - self.balls_left[respawn]
        self.ball_col[respawn] = self._ball_cols[respawn.nonzero()[0], next_ball]
        self.ball_row[respawn] = 0
        if self.max_episode_steps is None:
            truncated = np.zeros(self.num_envs, dtype=bool)
        else:
            truncated = active & ~terminated & (self.steps >= self.max_episode_steps)

        # Envs that ended on the previous step start a new episode instead.
        if resetting.any():
            self._start_episodes(resetting.nonzero()[0])
            self._stack[resetting] = 0
        frame = self._render()
        self._stack[active, :-1] = self._stack[active, 1:]
        self._stack[:, -1] = frame
        self.needs_reset = terminated | truncated
        return (
            self._stack.copy(),
            reward,
            terminated,
            truncated,
            {"lives": self.balls_left.astype(np.int32)},
        )

    def send(self, actions: np.ndarray) -> None:
        """The Atari env's asynchronous half-step, for interface parity: the step itself runs in `recv`."""
        self._sent = np.array(actions, copy=True)

    def recv(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        actions, self._sent = self._sent, None
        return self.step(actions)

    def close(self) -> None:
        """Nothing to release; kept for interface parity with the Atari env."""

    def _start_episodes(self, envs: np.ndarray) -> None:
        """Reset the state of the given envs and draw their episodes' ball columns."""
        for k in envs:
            self._ball_cols[k] = self._rngs[k].integers(0, self.grid, size=self.balls_per_episode)
        self.ball_row[envs] = 0
        self.ball_col[envs] = self._ball_cols[envs, 0]
        self.paddle_col[envs] = self.grid // 2
        self.balls_left[envs] = self.balls_per_episode
        self.steps[envs] = 0
        self.needs_reset[envs] = False

    def _cell_pixels(self, cells: np.ndarray) -> np.ndarray:
        """Pixel coordinates (K, cell) covered by each env's row or column index."""
        return self._border + cells[:, None] * self._cell + self._pixels[None, :]

    def _render(self) -> np.ndarray:
        """The current frame of every env, (K, 84, 84) uint8; the ball is drawn over the paddle."""
        frames = np.zeros((self.num_envs, FRAME_SIZE, FRAME_SIZE), dtype=np.uint8)
        envs = self._env_index[:, None, None]
        bottom = np.full(self.num_envs, self.grid - 1, dtype=np.int64)
        rows, cols = self._cell_pixels(bottom), self._cell_pixels(self.paddle_col)
        frames[envs, rows[:, :, None], cols[:, None, :]] = PADDLE_PIXEL
        rows, cols = self._cell_pixels(self.ball_row), self._cell_pixels(self.ball_col)
        frames[envs, rows[:, :, None], cols[:, None, :]] = BALL_PIXEL
        return frames
