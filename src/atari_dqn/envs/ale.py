"""Environments: ale-py's C++ vector env behind one small interface, and the named protocols.

The interface (shared with the built-in toy game, `toy.CatchVectorEnv`):

    reset(seeds, mask=None) -> obs (K, history, 84, 84) uint8 newest frame last, info {"lives": (K,) int32}
    step(actions) -> obs, raw reward (K,) float32, terminated (K,) bool, truncated (K,) bool, info
    send(actions); recv() -> what step(actions) returns: the step runs in between (ale-py's threads)

`reset` with a boolean `mask` starts new episodes in those envs only, one seed each, and leaves
the others as they are. The loops reset every env whose episode ended right after the step that
ended it, with a seed derived from (run seed, env, episode number): an episode is then fully
determined by its seed and its actions, which is what makes an exact resume possible.

ale-py does the Atari preprocessing in C++: action repeat with a max over the last two frames,
84x84 grayscale, the 4-frame stack and 0 to 29 no-op actions at the start of an episode (no FIRE
press at reset unless `fire_reset`: the paper's agent pressed FIRE itself). It is
asked for raw rewards and for no life-loss signal: the training loop clips rewards itself and
reads life losses from `info["lives"]`, so the scores it logs are the real game scores.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from atari_dqn.config import MINATAR_PREFIX, Config, is_minatar
from atari_dqn.errors import UserError


@dataclass(frozen=True)
class EvalProtocol:
    """How the emulator behaves and what counts as an episode, for training and evaluation."""

    name: str
    repeat_action_probability: float  # sticky actions
    life_loss_terminal: bool  # a lost life ends the value chain for learning (the game goes on)
    eval_max_episode_frames: int
    description: str

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


PROTOCOLS: dict[str, EvalProtocol] = {
    "nature": EvalProtocol(
        "nature", 0.0, True, 18_000,
        "Mnih et al. 2015: deterministic emulator, up to 30 no-ops, a lost life is a terminal for "
        "learning, evaluation episodes capped at 18,000 frames (5 minutes)"),
    "sticky": EvalProtocol(
        "sticky", 0.25, False, 108_000,
        "Machado et al. 2018: sticky actions 0.25, no life-loss signal, episodes capped at "
        "108,000 frames (30 minutes)"),
    "atari100k": EvalProtocol(
        "atari100k", 0.0, True, 108_000,
        "Kaiser et al. 2019, as Dopamine's atari_100k runs it: deterministic emulator, up to 30 no-ops, a lost "
        "life is a terminal for learning, episodes capped at 108,000 frames (30 minutes)"),
    "minatar": EvalProtocol(
        "minatar", 0.1, False, 100_000,
        "Young & Tian 2019, MinAtar's games as published: its own sticky actions 0.1 "
        "(minatar_sticky_action_prob), difficulty ramping, all 6 actions, a frame per agent step, no "
        "time limit in training; evaluation episodes capped at 100,000 frames"),
    "pqn": EvalProtocol(
        "pqn", 0.0, True, 108_000,
        "Gallici et al. 2024, the envpool settings of purejaxql's PQN: deterministic emulator, FIRE at reset "
        "(fire_reset), up to 30 no-ops, a lost life is a terminal for learning, episodes capped at 108,000 "
        "frames (30 minutes)"),
}


class VectorEnv(Protocol):
    num_envs: int
    num_actions: int

    def reset(self, seed: int | np.ndarray, mask: np.ndarray | None = None
              ) -> tuple[np.ndarray, dict[str, np.ndarray]]: ...

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                 dict[str, np.ndarray]]: ...

    def send(self, actions: np.ndarray) -> None: ...

    def recv(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]: ...

    def close(self) -> None: ...


class AtariEnv:
    """K Atari games in ale-py's C++ vector env, with raw rewards and `lives` in the info."""

    def __init__(self, game: str, num_envs: int, *, protocol: EvalProtocol, max_episode_frames: int,
                 noop_max_steps: int = 30, action_repeat_frames: int = 4, history_frames: int = 4,
                 fire_reset: bool = False, num_threads: int = 0) -> None:
        from ale_py.vector_env import AtariVectorEnv

        self._env = AtariVectorEnv(
            game, num_envs,
            num_threads=num_threads or min(num_envs, os.cpu_count() or 1),
            repeat_action_probability=protocol.repeat_action_probability,
            max_num_frames_per_episode=max_episode_frames,
            frameskip=action_repeat_frames, stack_num=history_frames, noop_max=noop_max_steps,
            episodic_life=False, life_loss_info=False, reward_clipping=False,
            use_fire_reset=fire_reset, autoreset_mode="NextStep")
        self.num_envs = num_envs
        self.num_actions = int(self._env.single_action_space.n)

    def reset(self, seed: int | np.ndarray, mask: np.ndarray | None = None
              ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        seeds = seed if np.isscalar(seed) else np.asarray(seed, dtype=np.int64)
        if mask is None:
            obs, info = self._env.reset(seed=seeds)
        else:
            obs, info = self._env.reset(seed=seeds, options={"reset_mask": np.asarray(mask, dtype=bool)})
        return obs, {"lives": info["lives"]}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                 dict[str, np.ndarray]]:
        obs, reward, terminated, truncated, info = self._env.step(actions.astype(np.int32))
        return obs, reward.astype(np.float32), terminated, truncated, {"lives": info["lives"]}

    def send(self, actions: np.ndarray) -> None:
        """Start a step in ale-py's threads and return at once; `recv` gives what `step` would have."""
        self._env.send(actions.astype(np.int32))

    def recv(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        obs, reward, terminated, truncated, info = self._env.recv()
        return obs, reward.astype(np.float32), terminated, truncated, {"lives": info["lives"]}

    def close(self) -> None:
        self._env.close()


class ScreenTwin:
    """The full-colour 210x160 screens of one Atari game played in lockstep with an `AtariEnv` of
    the same settings: ale-py's vector env gives only the preprocessed frames, so a second
    emulator, reset with the same seed and given the same actions, shows what a person would
    see (the emulator is deterministic given both, sticky actions included)."""

    def __init__(self, config: Config, protocol: EvalProtocol) -> None:
        from ale_py.vector_env import AtariVectorEnv

        self._env = AtariVectorEnv(
            config.game, 1, num_threads=1, repeat_action_probability=protocol.repeat_action_probability,
            max_num_frames_per_episode=protocol.eval_max_episode_frames, frameskip=config.action_repeat_frames,
            stack_num=1, grayscale=False, img_height=210, img_width=160, maxpool=False,
            noop_max=config.noop_max_steps, episodic_life=False, life_loss_info=False, reward_clipping=False,
            use_fire_reset=config.fire_reset, autoreset_mode="NextStep")

    def reset(self, seed: int) -> np.ndarray:
        obs, _ = self._env.reset(seed=np.array([seed], dtype=np.int64))
        return obs[0, -1]

    def step(self, action: int) -> np.ndarray:
        obs, *_ = self._env.step(np.array([action], dtype=np.int32))
        return obs[0, -1]

    def close(self) -> None:
        self._env.close()


def action_names(game: str, minatar_minimal_actions: bool = False) -> list[str]:
    """ALE's names of the game's minimal action set, in the order the agent's outputs use (MinAtar:
    all six, or its minimal set)."""
    if game == "catch":
        from atari_dqn.envs.toy import ACTION_NAMES

        return list(ACTION_NAMES)
    if is_minatar(game):
        from atari_dqn.envs.minatar import action_names as minatar_action_names

        return minatar_action_names(game, minatar_minimal_actions)
    import ale_py
    from ale_py import roms

    ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)
    ale = ale_py.ALEInterface()
    ale.loadROM(roms.get_rom_path(game))
    return [action.name for action in ale.getMinimalActionSet()]


# Episode seeds live in two disjoint ranges, so no evaluation episode ever replays the start of a
# training episode: training in [1, 2**30), evaluation in [2**30, 2**31). (ale-py ignores seed 0.)
_SEED_RANGES = {"train": (1, 2**30 - 1), "eval": (2**30, 2**30)}


def episode_seeds(run_seed: int, envs: np.ndarray, episodes: np.ndarray, purpose: str = "train") -> np.ndarray:
    """The seed of episode `episodes[i]` of env `envs[i]`: a hash of (run seed, env, episode), in the
    range of `purpose` ("train" or "eval")."""
    low, size = _SEED_RANGES[purpose]
    return np.array([low + int(np.random.SeedSequence([run_seed, int(k), int(e)]).generate_state(1)[0]) % size
                     for k, e in zip(envs, episodes)], dtype=np.int64)


def make_env(config: Config, num_envs: int, *, evaluation: bool = False, protocol: str | None = None
             ) -> VectorEnv:
    """The env a run trains on (or evaluates on, with the protocol's episode cap)."""
    proto = PROTOCOLS[protocol or config.protocol]
    if is_minatar(config.game):
        from atari_dqn.envs.minatar import MinAtarVectorEnv

        if proto.name != "minatar":
            raise UserError(f"{config.game} is played under the minatar protocol, not {proto.name}")
        cap_frames = proto.eval_max_episode_frames if evaluation else config.max_episode_frames
        return MinAtarVectorEnv(config.game[len(MINATAR_PREFIX):], num_envs,
                                sticky_action_prob=config.minatar_sticky_action_prob,
                                difficulty_ramping=config.minatar_difficulty_ramping,
                                minimal_actions=config.minatar_minimal_actions, max_episode_steps=cap_frames)
    if proto.name == "minatar":
        raise UserError(f"the minatar protocol is for MinAtar's games, not {config.game}")
    if config.game == "catch":
        from atari_dqn.envs.toy import CatchVectorEnv

        return CatchVectorEnv(num_envs, history_frames=config.history_frames)
    return AtariEnv(config.game, num_envs, protocol=proto,
                    max_episode_frames=proto.eval_max_episode_frames if evaluation else config.max_episode_frames,
                    noop_max_steps=config.noop_max_steps, action_repeat_frames=config.action_repeat_frames,
                    history_frames=config.history_frames, fire_reset=config.fire_reset)


def restore_episodes(env: VectorEnv, seeds: np.ndarray, action_log: np.ndarray, lengths: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Bring every env back to where its current episode stood: reset it with the episode's seed
    and replay its `lengths[k]` logged actions. Returns (observations, lives).

    All envs step together, so env k is reset (masked) `lengths[k]` steps before the end and
    steps with a placeholder action until then; what it does before its reset is discarded.
    """
    k = env.num_envs
    total = int(lengths.max()) if k else 0
    start = total - lengths
    obs, info = env.reset(seeds)
    for t in range(total + 1):
        late = (start == t) & (t > 0)
        if late.any():
            obs, info = env.reset(seeds[late], mask=late)
        if t == total:
            break
        active = start <= t
        actions = np.where(active, action_log[np.arange(k), np.clip(t - start, 0, None)], 0).astype(np.int64)
        obs, _, _, _, info = env.step(actions)
    return obs, info["lives"]
