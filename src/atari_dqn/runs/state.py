"""A run's state: where it stands (`Counters`, in each unit), everything a checkpoint keeps of the
loop (`capture`, `restore`), and the check every checkpoint state passes before any of it is used
(`check_state`): a crafted or damaged file fails in one line naming it."""

from __future__ import annotations

import random
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np
import torch

from atari_dqn.config import Config
from atari_dqn.envs.ale import episode_seeds, restore_episodes
from atari_dqn.errors import UserError

if TYPE_CHECKING:
    from atari_dqn.runs.loop import RunLoop


@dataclass
class Counters:
    """Where a run stands, in each unit."""

    steps: int = 0  # agent steps (transitions), summed over envs
    updates: int = 0  # gradient updates
    episodes: int = 0  # finished training episodes
    learn_start_steps: int = 0  # learning (re)starts at this agent step: the replay start, or a refill
    learn_start_updates: int = 0  # updates done when it (re)started



def episode_steps_cap(config: Config) -> int:
    """The most agent steps a training episode can take (its frame cap, plus the reset's step and one
    to spare; with no cap, the whole run): the widest action log that replays the current episodes
    on resume."""
    frames = config.max_episode_frames or config.run_frames
    return frames // config.action_repeat_frames + 2


ACTION_LOG_STEPS = 27_002  # the action log's first width (an Atari episode's cap); it doubles as needed


def action_log_width(config: Config) -> int:
    """The action log's width when a run starts: the episode cap, or less when it is long (the log grows)."""
    return min(episode_steps_cap(config), ACTION_LOG_STEPS)


def as_tuples(value: Any) -> Any:
    """random.setstate wants the tuples that a round trip through a checkpoint may turn into lists."""
    return tuple(as_tuples(v) for v in value) if isinstance(value, (list, tuple)) else value



def check_state(state: Any, config: Config, source: Path | None, num_actions: int | None = None, *,
                weights_only: bool = False) -> None:
    """Refuse, in one line naming `source`, a checkpoint state whose parts are not what a run of
    `config` writes (types, shapes, ranges), so that a crafted or damaged file fails here rather
    than as a traceback (or a hang) later in the loop. `weights_only`: check only what playing
    the online network needs (its weights, the action count and the counters)."""
    where = f"{source}: " if source is not None else ""

    def fail(what: str) -> NoReturn:
        raise UserError(f"{where}the checkpoint {what}")

    def tensor(value: Any, name: str, kinds: str, shape: tuple[int, ...]) -> torch.Tensor:
        if not isinstance(value, torch.Tensor):
            fail(f"entry {name} is a {type(value).__name__}, not a tensor")
        if value.dtype.is_complex or value.dtype.is_floating_point != (kinds == "f") or \
                (kinds == "u8" and value.dtype != torch.uint8) or tuple(value.shape) != shape:
            fail(f"entry {name} is a {value.dtype} tensor of shape {tuple(value.shape)}, expected {shape}")
        return value

    def count(value: Any, name: str, high: int = 2**62) -> int:
        if type(value) is not int or not 0 <= value <= high:
            fail(f"entry {name} is {value!r}, not a count in [0, {high}]")
        return value

    if not isinstance(state, dict):
        fail("is not a mapping")
    needed = ("config", "num_actions", "counters", "agent") + (() if weights_only else (
        "replay_rng", "torch_rng", "python_rng", "heldout", "episodes", "recent_scores", "accumulators", "metrics"))
    missing = [key for key in needed if key not in state]
    if missing:
        fail(f"lacks {', '.join(missing)}")
    count(state["num_actions"], "num_actions", 18)
    if num_actions is not None and state["num_actions"] != num_actions:
        raise UserError(f"{where}the checkpoint has {state['num_actions']} actions, the game {config.game} "
                        f"has {num_actions}")
    counters = state["counters"]
    fields = {"steps", "updates"} if weights_only else set(Counters.__dataclass_fields__)
    if not isinstance(counters, dict) or not fields <= set(counters) or (not weights_only and set(counters) != fields):
        fail(f"counters are not {sorted(fields)}")
    for key in sorted(fields):
        count(counters[key], f"counters.{key}")
    agent = state["agent"]
    parts = {"online"} if weights_only else {"online", "target", "optimizer", "rng"}
    if not isinstance(agent, dict) or not parts <= set(agent):
        fail(f"agent entry lacks one of {', '.join(sorted(parts))}")
    for name in sorted(parts & {"online", "target"}):
        weights = agent[name]
        if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
            fail(f"agent.{name} is not a mapping of tensors")
    if weights_only:
        return
    k, frame = config.num_envs, (config.history_frames, *config.frame_shape)
    if state["heldout"] is not None:
        tensor(state["heldout"], "heldout", "u8", (config.heldout_states, *frame))
    episodes = state["episodes"]
    if not isinstance(episodes, dict):
        fail("episodes entry is not a mapping")
    tensor(episodes.get("obs"), "episodes.obs", "u8", (k, *frame))
    tensor(episodes.get("score"), "episodes.score", "f", (k,))
    for name in ("lives", "length", "index"):
        tensor(episodes.get(name), f"episodes.{name}", "i", (k,))
    cap = episode_steps_cap(config)
    length, index = episodes["length"], episodes["index"]
    if int(length.min()) < 0 or int(length.max()) > cap or int(index.min()) < 0:
        fail("episode lengths or indices are out of range")
    actions = episodes.get("actions")
    if not isinstance(actions, torch.Tensor) or actions.dtype != torch.uint8 or actions.dim() != 2 \
            or actions.shape[0] != k or not max(1, int(length.max())) <= actions.shape[1] <= cap:
        fail("episodes.actions does not fit the episode lengths")
    if int(actions.max()) >= state["num_actions"]:
        fail("episodes.actions holds actions the game does not have")
    scores = state["recent_scores"]
    if not isinstance(scores, list) or len(scores) > 100 or not all(type(v) in (int, float) for v in scores):
        fail("recent_scores is not a list of at most 100 numbers")
    accumulators = state["accumulators"]
    if not isinstance(accumulators, dict):
        fail("accumulators entry is not a mapping")
    tensor(accumulators.get("loss_sum"), "accumulators.loss_sum", "f", ())
    tensor(accumulators.get("q_sum"), "accumulators.q_sum", "f", ())
    count(accumulators.get("logged_updates"), "accumulators.logged_updates", counters["updates"])
    metrics = state["metrics"]
    if not isinstance(metrics, dict) or not isinstance(metrics.get("offsets"), dict):
        fail("metrics entry lacks its file offsets")
    count(metrics.get("frames"), "metrics.frames")
    for name, offset in metrics["offsets"].items():
        count(offset, f"metrics.offsets.{name}")


def capture(self: RunLoop) -> dict[str, Any]:
    """Everything the loop of `self` needs to continue exactly, except the replay frames (saved beside it)."""
    t = torch.from_numpy
    return {
        "config": self.config.to_dict(),
        "num_actions": self.env.num_actions,
        "counters": dict(self.counters.__dict__),
        "agent": self.agent.state_dict(),
        "replay_rng": None if self.replay is None else self.replay.rng.bit_generator.state,
        "sampler": {} if self.replay is None else self.replay.sampler.state_dict(),
        "torch_rng": torch.get_rng_state(),
        "python_rng": random.getstate(),
        "heldout": None if self.heldout is None else t(self.heldout.copy()),
        "episodes": {
            "obs": t(self.obs.copy()), "lives": t(np.asarray(self.lives).copy()), "score": t(self.score.copy()),
            "length": t(self.length.copy()), "index": t(self.episode_index.copy()),
            "actions": t(self.action_log[:, :max(1, int(self.length.max()))].copy()),
        },
        "recent_scores": list(self.recent_scores),
        "accumulators": {"loss_sum": self.loss_sum.cpu(), "q_sum": self.q_sum.cpu(),
                         "logged_updates": self.logged_updates},
        "metrics": {"offsets": self.metrics.offsets(), "frames": self.frames},
    }


def restore(self: RunLoop, state: dict[str, Any], replay_file: Path | None, source: Path | None) -> None:
    """Put `self` (a trainer just built) where `state` says its run stood; refuse a state that does not
    fit, before any file of the run is touched."""
    where = f"{source}: " if source is not None else ""
    try:
        check_state(state, self.config, source, self.env.num_actions)
        self.counters = Counters(**state["counters"])
        self.agent.load_state_dict(state["agent"])
        if self.replay is not None:
            self.replay.rng.bit_generator.state = state["replay_rng"]
            self.replay.sampler.load_state_dict(state.get("sampler", {}))
        torch.set_rng_state(state["torch_rng"])
        random.setstate(as_tuples(state["python_rng"]))
        self.heldout = None if state["heldout"] is None else state["heldout"].numpy()
        episodes = state["episodes"]
        self.score = episodes["score"].numpy().copy()
        self.length = episodes["length"].numpy().copy()
        self.episode_index = episodes["index"].numpy().copy()
        actions = episodes["actions"].numpy()
        self.recent_scores.extend(state["recent_scores"])
        self.recent_mean = float(np.mean(self.recent_scores)) if self.recent_scores else None
        acc = state["accumulators"]
        self.loss_sum = acc["loss_sum"].to(self.device)
        self.q_sum = acc["q_sum"].to(self.device)
        self.logged_updates = int(acc["logged_updates"])
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError, OverflowError, IndexError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise UserError(f"{where}the checkpoint does not fit this run ({type(e).__name__}: {first})") from None
    self.action_log = np.zeros((self.num_envs, max(action_log_width(self.config), actions.shape[1])), dtype=np.uint8)
    self.action_log[:, :actions.shape[1]] = actions

    # The envs: replay each current episode from its seed; it must end where the checkpoint was.
    seeds = episode_seeds(self.config.seed, np.arange(self.num_envs), self.episode_index)
    self.obs, self.lives = restore_episodes(self.env, seeds, self.action_log, self.length)
    if not np.array_equal(self.obs, episodes["obs"].numpy()):
        raise UserError(f"{where}the environments could not be brought back to the checkpoint's state "
                        "(a different ale-py or ROM?); resume is not possible")

    if self.replay is None:  # a loop without a replay memory (PQN): nothing more to bring back
        return
    if replay_file is not None:
        try:
            self.replay.load(replay_file)
        except ValueError as e:
            raise UserError(f"{replay_file}: {e}") from None
        if int(self.replay.actions.max(initial=0)) >= self.env.num_actions:
            raise UserError(f"{replay_file}: holds actions this game does not have")
    else:  # no saved memory: refill it with the current policy before learning goes on
        self.replay.add_first(np.arange(self.num_envs), self.obs)
        self.counters.learn_start_steps = self.counters.steps + self.config.replay_start_steps
        self.counters.learn_start_updates = self.counters.updates



def state_config(state: dict[str, Any], source: Path, *, older_versions: bool = False) -> Config:
    """The training config a checkpoint state holds, or one line naming `source` that says why not."""
    from atari_dqn.config import config_from_dict

    try:
        return config_from_dict(state["config"], older_versions=older_versions)
    except (KeyError, TypeError, ValueError) as e:
        raise UserError(f"{source} does not hold a usable atari-dqn training config ({e})") from None
    except UserError as e:
        raise UserError(f"{source}: {e}") from None


def resume_config(state: dict[str, Any], source: Path, run_dir: Path, total_frames: int | None) -> Config:
    """The config a checkpoint state resumes under (`total_frames`, where given, the run's new total),
    after `check_state`; refused in one line naming `source` (or `run_dir`)."""
    from atari_dqn.envs.games import normalize_game

    config = state_config(state, source)
    try:
        known = normalize_game(config.game) == config.game
    except UserError as e:
        raise UserError(f"{source}: {e}") from None
    if not known:
        raise UserError(f"{source}: the checkpoint's game {config.game!r} is not a ROM id of this ale-py")
    check_state(state, config, source)
    trained_frames = state["counters"]["steps"] * config.action_repeat_frames
    if total_frames is not None:
        if total_frames <= trained_frames:  # refused before anything of the run is rewritten
            raise UserError(f"{run_dir} already has {trained_frames:,} frames; --frames must be more "
                            f"(it is the run's new total, not frames to add)")
        config = config.replace(total_frames=total_frames)
    return config
