"""MinAtar's five games (Young & Tian 2019) behind the vector interface the Atari env exposes.

MinAtar is an optional extra under the GPL (`pip install atari-dqn[minatar]`): it is imported here,
never copied, and atari-dqn itself does not include it. A game's state is a 10x10 grid of n boolean
channels (4 to 10, by game); the observation is that state as uint8 0/1, (K, 1, n, 10, 10): one
state per step, no frame stack (the paper's input), with the history axis of the Atari interface
(length 1) so that the loops and the replay memory treat both alike.

The published setting is the default: all 6 actions, MinAtar's own sticky actions (0.1) and
difficulty ramping, no time limit of ours (Freeway ends itself after 2,500 frames) unless
`max_episode_steps` sets one (evaluation's cap: the episode is then truncated). K games step
together in this process (MinAtar is pure numpy).

Episodes are reproducible from their seed and actions, as `restore_episodes` needs for exact
resume: each reset reseeds that env's generator (which draws both the game's randomness and the
sticky-action coin) and sets the sticky "last action" back to 0, as a new MinAtar environment starts.
MinAtar's own `reset` keeps the last action of the previous episode; docs/deviations.md says so.
Resets and autoreset follow ale-py's vector env, as `toy.CatchVectorEnv` does: `reset(seed, mask)`;
after a step that ended env k, the next `step` ignores its action and starts a new episode.
"""

from __future__ import annotations

import numpy as np

from atari_dqn.config import MINATAR_CHANNELS
from atari_dqn.errors import UserError

GAMES = tuple(MINATAR_CHANNELS)
INSTALL = "pip install 'atari-dqn[minatar]'"  # the GPL extra


def _minatar():
    try:
        import minatar
    except ImportError:
        raise UserError(f"MinAtar games need the minatar package (GPL-3.0, not part of atari-dqn): {INSTALL}") \
            from None
    return minatar


class MinAtarVectorEnv:
    """K independent games of one MinAtar game, observed as (K, channels, 10, 10) uint8 states."""

    def __init__(self, game: str, num_envs: int, *, sticky_action_prob: float = 0.1,
                 difficulty_ramping: bool = True, minimal_actions: bool = False,
                 max_episode_steps: int = 0) -> None:
        if game not in GAMES:
            raise UserError(f"unknown MinAtar game {game!r}; choose one of {', '.join(GAMES)}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        minatar = _minatar()
        self.game = game
        self.num_envs = num_envs
        self._envs = [minatar.Environment(game, sticky_action_prob=sticky_action_prob,
                                          difficulty_ramping=difficulty_ramping) for _ in range(num_envs)]
        self.channels: int = self._envs[0].state_shape()[2]
        if self.channels != MINATAR_CHANNELS[game]:
            raise UserError(f"this minatar package gives {game} {self.channels} channels, not the "
                            f"{MINATAR_CHANNELS[game]} of minatar 1.0.15 that atari-dqn is built for")
        self.frame_shape: tuple[int, ...] = (self.channels, *self._envs[0].state_shape()[:2])
        self.max_episode_steps = max_episode_steps
        # the actions the agent chooses among, as MinAtar's action indices (0-5)
        self.action_set = np.asarray(self._envs[0].minimal_action_set() if minimal_actions else range(6))
        self.num_actions: int = len(self.action_set)
        self.needs_reset = np.zeros(num_envs, dtype=bool)
        self._obs = np.zeros((num_envs, 1, *self.frame_shape), dtype=np.uint8)
        self._seeds = np.zeros(num_envs, dtype=np.int64)
        self._lengths = np.zeros(num_envs, dtype=np.int64)
        self._started = False
        self._pending: np.ndarray | None = None

    def _start(self, k: int, seed: int) -> None:
        env = self._envs[k]
        self._seeds[k] = seed
        env.seed(int(seed))
        env.last_action = 0  # as a new environment starts: the episode depends on its seed and actions only
        env.reset()
        self._obs[k, 0] = self._state(k)
        self.needs_reset[k] = False
        self._lengths[k] = 0

    def _state(self, k: int) -> np.ndarray:
        return np.moveaxis(self._envs[k].state(), -1, 0)

    def reset(self, seed: int | np.ndarray, mask: np.ndarray | None = None
              ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Start a new episode in every env, or only in those of the boolean `mask`. `seed` is an int
        (env k then plays seed * 1,000,003 + k) or one seed per env being reset."""
        envs = np.arange(self.num_envs) if mask is None else np.flatnonzero(mask)
        if mask is not None and not self._started:
            raise RuntimeError("a partial reset needs a full reset first")
        seeds = [int(seed) * 1_000_003 + int(k) for k in envs] if np.isscalar(seed) else \
            [int(s) for s in np.asarray(seed)]
        if len(seeds) != len(envs):
            raise ValueError(f"expected {len(envs)} seeds, got {len(seeds)}")
        for k, env_seed in zip(envs, seeds):
            self._start(int(k), env_seed % 2**32)
        self._started = True
        return self._obs.copy(), {"lives": np.ones(self.num_envs, dtype=np.int32)}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                  dict[str, np.ndarray]]:
        """Advance every env one step; returns (obs, reward, terminated, truncated, info)."""
        if not self._started:
            raise RuntimeError("call reset(seed) before step()")
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,) or not np.issubdtype(actions.dtype, np.integer) \
                or actions.min() < 0 or actions.max() >= self.num_actions:
            raise ValueError(f"actions must be {self.num_envs} integers in [0, {self.num_actions}), got {actions}")
        reward = np.zeros(self.num_envs, dtype=np.float32)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        for k in range(self.num_envs):
            if self.needs_reset[k]:  # autoreset: this step starts the next episode, from the next seed
                self._seeds[k] += 1
                self._start(k, self._seeds[k] % 2**32)
                continue
            r, done = self._envs[k].act(int(self.action_set[actions[k]]))
            self._lengths[k] += 1
            reward[k], terminated[k] = r, done
            truncated[k] = not done and 0 < self.max_episode_steps <= self._lengths[k]
            self._obs[k, 0] = self._state(k)
            self.needs_reset[k] = done or truncated[k]
        return (self._obs.copy(), reward, terminated, truncated, {"lives": np.ones(self.num_envs, dtype=np.int32)})

    def send(self, actions: np.ndarray) -> None:
        self._pending = np.asarray(actions).copy()

    def recv(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        if self._pending is None:
            raise RuntimeError("recv() without send()")
        actions, self._pending = self._pending, None
        return self.step(actions)

    def close(self) -> None:
        self._envs = []


# MinAtar's action indices 0-5, in its own order ('n', 'l', 'u', 'r', 'd', 'f'), named as ALE's are
ACTION_NAMES = ("NOOP", "LEFT", "UP", "RIGHT", "DOWN", "FIRE")


def action_names(game: str, minimal_actions: bool = False) -> list[str]:
    """The names of the agent's actions on MinAtar `game` ('minatar/breakout' or 'breakout'), in
    the order of its outputs: all six, or the game's minimal set."""
    name = game.split("/", 1)[-1]
    if not minimal_actions:
        return list(ACTION_NAMES)
    return [ACTION_NAMES[i] for i in _minatar().Environment(name).minimal_action_set()]


# The colour of each channel on the screen `render` draws, in channel order (MinAtar has at most 10):
# our own palette of distinct colours that all stand out from the black background.
PALETTE = np.array([
    (255, 215, 0),    # gold
    (0, 170, 255),    # sky blue
    (235, 60, 50),    # red
    (60, 200, 70),    # green
    (190, 90, 220),   # violet
    (255, 140, 0),    # orange
    (235, 235, 235),  # white
    (0, 140, 140),    # teal
    (255, 120, 190),  # pink
    (170, 125, 65),   # brown
], dtype=np.uint8)
GRID_COLOUR = (40, 40, 40)  # the thin lines between cells: dark grey, so empty cells stay black
CELL_PIXELS = 16  # each cell of the 10x10 grid as 16x16 pixels: a 160x160 screen


def render(state: np.ndarray, cell: int = CELL_PIXELS) -> np.ndarray:
    """One MinAtar state (C, 10, 10) of 0/1 as an RGB image (10 * cell, 10 * cell, 3) uint8, for a
    person to look at (MinAtar has no screen of its own): each channel in its PALETTE colour on black,
    the highest channel index winning where several are on in one cell (as MinAtar's own display
    orders them), each cell `cell` pixels square with a one-pixel dark grey line at its top and left."""
    state = np.asarray(state)
    if state.ndim != 3 or not 0 < state.shape[0] <= len(PALETTE):
        raise ValueError(f"a MinAtar state is (channels <= {len(PALETTE)}, H, W), got shape {state.shape}")
    on = state.astype(bool)
    top = len(on) - 1 - np.argmax(on[::-1], axis=0)  # the highest channel on in each cell
    cells = np.where(on.any(axis=0)[..., None], PALETTE[top], np.uint8(0))  # (H, W, 3)
    image = np.repeat(np.repeat(cells, cell, axis=0), cell, axis=1)
    if cell > 2:
        image[::cell, :] = GRID_COLOUR
        image[:, ::cell] = GRID_COLOUR
    return image


def channel_names(game: str) -> list[str]:
    """The names of MinAtar `game`'s channels ('minatar/breakout' or 'breakout'), in channel order,
    as the minatar package names them (its game's `channels` table, e.g. 'paddle', 'ball'); 'channel i'
    where this package version has no such table."""
    name = game.split("/", 1)[-1]
    env = _minatar().Environment(name)
    table = getattr(getattr(env, "env", None), "channels", None)
    count = env.state_shape()[2]
    if not isinstance(table, dict) or sorted(table.values()) != list(range(count)):
        return [f"channel {i}" for i in range(count)]
    return [n for n, _ in sorted(table.items(), key=lambda item: item[1])]
