"""`atari-dqn bench`: speed and memory of each part alone, then of the whole training loop.

All rates are measured in one process, one after another, so their ratios are meaningful even on
a shared, noisy machine. The loop is set against two bounds its parts give at the agent's replay
ratio, with learner_steps_per_s = steps_per_update * updates_per_s and steps_per_update =
update_period_steps / period_updates (4 for Nature DQN, 1 for DER):

- serial, `predicted_train_steps_per_s` = 1 / (1/env_steps_per_s + 1/learner_steps_per_s): env
  and learner one after the other; `loop_efficiency` is the loop's rate over it;
- overlapped, `overlap_bound_steps_per_s` = min(env_steps_per_s, learner_steps_per_s): the env
  stepping entirely while the learner updates; `loop_efficiency_overlap` is the loop over it.

Acting and sampling are in neither bound, so a loop can only approach them.

The update is also set against its floor, `update_floor_us`: the same networks' bare work in the
same process (the online network's forward and backward on the minibatch's states, the target
network's forward on the next states, one optimizer step), with no target rule, loss or
bookkeeping; `update_over_floor` is the update's time over it.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from atari_dqn.config import Config, make_config
from atari_dqn.envs.ale import make_env
from atari_dqn.learning.agent import Agent
from atari_dqn.learning.replay import ReplayMemory
from atari_dqn.learning.samplers import PrioritizedSampler
from atari_dqn.runs.cpu import cpu_setup

BENCH_BATCH = 32


def _rate(fn: Callable[[], int], seconds: float, warmup: int = 3,
          sync: Callable[[], None] | None = None) -> float:
    """Calls of `fn` per second (each call returns how many units it did), over about `seconds`;
    `sync` waits for queued device work (a CUDA update returns before the GPU has done it)."""
    for _ in range(warmup):
        fn()
    if sync is not None:
        sync()
    done, start = 0, time.perf_counter()
    while True:
        done += fn()
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            if sync is not None:
                sync()
                elapsed = time.perf_counter() - start
            return done / elapsed


def _env_steps_per_s(config: Config, k: int, seconds: float,
                     rng: np.random.Generator) -> tuple[float, int, np.ndarray]:
    """The K envs alone, stepped with random actions: agent steps per second (all envs together), the
    game's action count, and the first observations."""
    env = make_env(config, k)
    obs, _ = env.reset(seed=0)
    num_actions = env.num_actions

    def env_step() -> int:
        env.step(rng.integers(0, num_actions, size=k))
        return k

    try:
        return _rate(env_step, seconds), num_actions, obs
    finally:
        env.close()


def _random_replay(config: Config, capacity: int, fill_steps: int, rng: np.random.Generator) -> ReplayMemory:
    from atari_dqn.learning.replay import make_replay

    replay = make_replay(config.replace(replay_capacity_steps=capacity, replay_start_steps=min(
        capacity, config.replay_start_steps), batch_size=min(config.batch_size, capacity)), config.num_envs)
    streams = np.arange(config.num_envs)
    frames = _random_frames(config, rng, (64, config.num_envs))
    replay.add_first(streams, np.repeat(frames[0][:, None], config.history_frames, axis=1))
    zeros = np.zeros(config.num_envs, dtype=bool)
    for t in range(fill_steps // config.num_envs):
        replay.add_step(streams, rng.integers(0, 6, config.num_envs), rng.random(config.num_envs, dtype=np.float32),
                        zeros, zeros, frames[t % 64])
    return replay


def _random_frames(config: Config, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Random frames of the config's game: 84x84 pixels in [0, 255], or MinAtar's 0/1 channels (a tenth on)."""
    if len(config.frame_shape) == 3:
        return (rng.random((*shape, *config.frame_shape)) < 0.1).astype(np.uint8)
    return rng.integers(0, 256, size=(*shape, *config.frame_shape), dtype=np.uint8)


def update_floor_us(agent: Agent, batch: Any, seconds: float, sync: Callable[[], None] | None = None) -> float:
    """Microseconds of the networks' bare work in one update: the online forward and backward on
    the states, the target's forward on the next states, one optimizer step; no target rule, loss
    or bookkeeping (a copy of the optimizer, so the agent's own state is untouched)."""
    import copy

    online, target = copy.deepcopy(agent.online), agent.target
    optimizer = type(agent.optimizer)(online.parameters(), **{k: v for k, v in agent.optimizer.defaults.items()
                                                                if k not in ("differentiable",)})
    states = torch.as_tensor(batch.states, device=agent.device)
    next_states = torch.as_tensor(batch.next_states, device=agent.device)

    def bare() -> int:
        with torch.no_grad():
            target.outputs(next_states)
        loss = online.outputs(states).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return 1

    return 1e6 / _rate(bare, seconds, warmup=8, sync=sync)


def _sampler_us(config: Config, slots: int, rng: np.random.Generator, seconds: float) -> float:
    """Microseconds to draw a minibatch from a full prioritized sum tree of `slots` leaves and give
    the drawn slots new priorities: the part of an update that prioritized replay adds."""
    sampler = PrioritizedSampler(slots, config.priority_alpha, config.priority_epsilon)
    sampler.tree.set_all(rng.random(slots) + 0.01)
    batch = config.batch_size

    written = np.full(1, slots)  # one stream, full

    def draw_and_update() -> int:
        flat, _ = sampler.draw(written, slots, batch, rng)
        sampler.update(flat, rng.random(batch))
        return 1

    return 1e6 / _rate(draw_and_update, seconds)


def train_steps_per_s(config: Config, device: torch.device, seconds: float, warmup_steps: int = 2_000) -> float:
    """Agent steps per second of the real training loop (acting, env, replay, updates at the
    config's replay ratio) once learning has started: `warmup_steps` random steps first, then
    about `seconds` of training, in a temporary run directory with a 100k-step memory."""
    from atari_dqn.runs.train import Trainer

    k = config.num_envs
    loop_config = config.replace(replay_capacity_steps=100_000, replay_start_steps=warmup_steps,
                                 batch_size=min(config.batch_size, warmup_steps),
                                 total_frames=10**12, eval_period_frames=0, checkpoint_period_frames=10**12,
                                 heldout_states=100)
    return _loop_steps_per_s(Trainer, loop_config, device, seconds, start_steps=warmup_steps + 200,
                             chunk_steps=max(200, int(50 * k)))


def _loop_steps_per_s(loop: Any, config: Config, device: torch.device, seconds: float, *, start_steps: int,
                      chunk_steps: int) -> float:
    """Agent steps per second of the training loop class `loop` on `config` in a temporary run
    directory: run to `start_steps` unmeasured, then `chunk_steps` at a time for about `seconds`."""
    with tempfile.TemporaryDirectory() as tmp:
        trainer = loop(config, tmp, device, progress=False, tensorboard=False)
        try:
            trainer.run(until_steps=start_steps)
            measured_from, start = trainer.counters.steps, time.perf_counter()
            while time.perf_counter() - start < seconds:
                trainer.run(until_steps=trainer.counters.steps + chunk_steps)
            return (trainer.counters.steps - measured_from) / (time.perf_counter() - start)
        finally:
            trainer.env.close()
            trainer.metrics.close()


def run_bench(game: str, *, device: torch.device, num_envs: int | None = None, seconds: float = 10.0,
              preset: str = "nature", log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Measure every part of the agent `preset`, then the whole loop; a flat dict of numbers and facts.
    `log` is told what is measured as each measurement starts (the CLI prints it on stderr)."""
    say = log or (lambda line: None)
    overrides: dict[str, Any] = {"game": game}
    if num_envs is not None:
        overrides["num_envs"] = num_envs
    config = make_config(preset, overrides)
    if config.algorithm == "pqn":
        return run_pqn_bench(config, device=device, seconds=seconds, log=say)
    k = config.num_envs
    rng = np.random.default_rng(0)
    report: dict[str, Any] = {
        "agent": preset, "game": game, "num_envs": k, "device": str(device), "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(), "machine": platform.machine(),
        "batch_size": BENCH_BATCH, "update_period_steps": config.update_period_steps,
        "period_updates": config.period_updates,
    }

    envs = f"{k} env{'s' if k != 1 else ''}"
    say(f"bench: the {preset} agent on {game}, {envs}, {device}; about {seconds:g} s a measurement")

    # The vector env alone, random actions.
    say(f"  measuring the env alone: {envs} stepped with random actions")
    report["env_steps_per_s"], num_actions, _ = _env_steps_per_s(config, k, seconds, rng)

    # Replay memory: bytes per transition at full Nature size (allocated, not touched), sampling.
    from atari_dqn.learning.replay import make_replay

    say(f"  measuring the replay memory: its bytes at {config.replay_capacity_steps:,} agent steps, and "
        f"drawing minibatches of {BENCH_BATCH}")
    full = make_replay(config, k)
    report["replay_bytes_per_transition"] = full.nbytes() / config.replay_capacity_steps
    del full
    replay = _random_replay(config, 200_000, 20_000, rng)
    report["replay_sample_us"] = 1e6 / _rate(lambda: (replay.sample(BENCH_BATCH), 1)[1], seconds / 2)

    # One gradient update of a fixed minibatch, and one batched action choice for K envs.
    agent = Agent(num_actions, config, device)
    batch = replay.sample(BENCH_BATCH)
    report["precision"] = "bf16" if agent.online.bf16 else "fp32"
    say(f"  measuring gradient updates: one minibatch of {BENCH_BATCH}, {report['precision']}")
    sync = torch.cuda.synchronize if device.type == "cuda" else None
    report["updates_per_s"] = _rate(lambda: (agent.learn(batch), 1)[1], seconds, warmup=8, sync=sync)
    report["update_us"] = 1e6 / report["updates_per_s"]
    say("  measuring the update's floor: the same networks' bare forward, backward and optimizer step")
    report["update_floor_us"] = update_floor_us(agent, batch, seconds / 2, sync)
    report["update_over_floor"] = report["update_us"] / report["update_floor_us"]
    if agent.capture:  # a CUDA device: was the update replayed as one CUDA graph?
        report["update_captured"] = agent.captured
    if agent.online.bf16:  # the same update in float32, for the speed-up ratio within this run
        say("  measuring gradient updates in fp32, for the bf16 speed-up")
        fp32 = Agent(num_actions, config.replace(precision="fp32"), device)
        report["updates_per_s_fp32"] = _rate(lambda: (fp32.learn(batch), 1)[1], seconds, warmup=8, sync=sync)
        del fp32
    say(f"  measuring the action choice: one forward pass for {envs}")
    observations = batch.states[:1].repeat(k, axis=0)
    report["act_us"] = 1e6 / _rate(lambda: (agent.act(observations, 0.0), 1)[1], seconds / 2)
    if config.replay == "prioritized":  # at the full memory's size: the tree's depth is what costs
        say("  measuring the prioritized sampler: a minibatch drawn from a full-size sum tree, new priorities set")
        report["sampler_us"] = _sampler_us(config, config.replay_capacity_steps // k * k, rng, seconds / 2)
        report["sampler_share_of_update"] = report["sampler_us"] * report["updates_per_s"] / 1e6

    # The whole training loop at the paper's replay ratio, after a short random warm-up.
    say(f"  measuring the whole training loop: 2,000 random agent steps, then about {seconds:g} s of training")
    report["train_steps_per_s"] = train_steps_per_s(config, device, seconds)

    steps_per_update = config.update_period_steps / config.period_updates
    learner = steps_per_update * report["updates_per_s"]
    predicted = 1.0 / (1.0 / report["env_steps_per_s"] + 1.0 / learner)
    report["predicted_train_steps_per_s"] = predicted
    report["loop_efficiency"] = report["train_steps_per_s"] / predicted
    report["overlap_bound_steps_per_s"] = min(report["env_steps_per_s"], learner)
    report["loop_efficiency_overlap"] = report["train_steps_per_s"] / report["overlap_bound_steps_per_s"]
    report["train_frames_per_s"] = report["train_steps_per_s"] * config.action_repeat_frames
    return report


def rollout_steps_per_s(config: Config, device: torch.device, seconds: float) -> float:
    """Agent steps per second of the real PQN loop (rollouts and their updates), after one rollout,
    for about `seconds`, in a temporary run directory."""
    from atari_dqn.runs.rollouts import RolloutTrainer

    per_rollout = config.num_envs * config.pqn_rollout_steps
    loop_config = config.replace(total_frames=10**12, eval_period_frames=0, checkpoint_period_frames=10**12,
                                 heldout_states=100)
    return _loop_steps_per_s(RolloutTrainer, loop_config, device, seconds, start_steps=per_rollout,
                             chunk_steps=per_rollout)


def run_pqn_bench(config: Config, *, device: torch.device, seconds: float,
                  log: Callable[[str], None]) -> dict[str, Any]:
    """PQN's parts (the N envs, the acting forward pass for N states, one minibatch update) and its
    loop, set against the bound the parts give for a rollout (`rollout_bound_steps_per_s`: T env
    steps and T acting passes, then epochs x minibatches updates, one after another), with each
    part's share of it; then the Nature DQN loop on the same game in the same process, for the
    ratio `train_frames_per_s_over_nature`."""
    from atari_dqn.learning.pqn import PQNLearner

    k, steps = config.num_envs, config.pqn_rollout_steps
    rng = np.random.default_rng(0)
    updates = config.pqn_epochs * config.pqn_minibatches
    report: dict[str, Any] = {
        "agent": config.preset, "game": config.game, "num_envs": k, "device": str(device), "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(), "machine": platform.machine(),
        "rollout_steps": steps, "updates_per_rollout": updates, "minibatch_size": config.pqn_minibatch_size,
    }
    log(f"bench: the {config.preset} agent on {config.game}, {k} envs x {steps}-step rollouts, {device}; "
        f"about {seconds:g} s a measurement")
    log(f"  measuring the env alone: {k} envs stepped with random actions")
    report["env_steps_per_s"], num_actions, obs = _env_steps_per_s(config, k, seconds, rng)
    learner = PQNLearner(num_actions, config, device)
    report["precision"] = "bf16" if learner.online.bf16 else "fp32"
    log(f"  measuring the acting pass: one forward pass for {k} states, epsilon-greedy, with max Q kept")
    report["act_us"] = 1e6 / _rate(lambda: (learner.act(obs, 0.5), 1)[1], seconds / 2)
    log(f"  measuring updates: one minibatch of {config.pqn_minibatch_size}")
    batch = config.pqn_minibatch_size
    states = torch.as_tensor(_random_frames(config, rng, (batch, config.history_frames)), device=device)
    actions = torch.as_tensor(rng.integers(0, num_actions, batch), device=device)
    targets = torch.as_tensor(rng.normal(size=batch).astype(np.float32), device=device)
    sync = torch.cuda.synchronize if device.type == "cuda" else None
    report["update_us"] = 1e6 / _rate(lambda: (learner.learn(states, actions, targets, config.learning_rate), 1)[1],
                                      seconds, sync=sync)
    rollout_s = {"env": steps * k / report["env_steps_per_s"], "act": steps * report["act_us"] / 1e6,
                 "update": updates * report["update_us"] / 1e6}
    bound = k * steps / sum(rollout_s.values())
    report["rollout_bound_steps_per_s"] = bound
    for part, cost in rollout_s.items():
        report[f"{part}_share_of_rollout"] = cost / sum(rollout_s.values())
    log(f"  measuring the whole loop: one rollout, then about {seconds:g} s of rollouts and updates")
    report["train_steps_per_s"] = rollout_steps_per_s(config, device, seconds)
    report["loop_efficiency"] = report["train_steps_per_s"] / bound
    report["train_frames_per_s"] = report["train_steps_per_s"] * config.action_repeat_frames
    if config.frame_shape == (84, 84):  # an Atari game: the Nature DQN loop beside it, in this sitting
        log(f"  measuring the Nature DQN loop on {config.game} for comparison: 2,000 random agent steps, then "
            f"about {seconds:g} s of training")
        nature = make_config("nature", {"game": config.game})
        report["nature_train_frames_per_s"] = train_steps_per_s(nature, device, seconds) * nature.action_repeat_frames
        report["train_frames_per_s_over_nature"] = report["train_frames_per_s"] / report["nature_train_frames_per_s"]
    return report


def batch_train_steps_per_s(config: Config, seeds: int, device: torch.device, seconds: float,
                            warmup_steps: int = 2_000) -> float:
    """`train_steps_per_s` of a seed batch (`runs/seeds.py`): agent steps per second of each seed."""
    from pathlib import Path

    from atari_dqn.runs.seeds import SeedBatch

    loop_config = config.replace(replay_capacity_steps=100_000, replay_start_steps=warmup_steps,
                                 batch_size=min(config.batch_size, warmup_steps), total_frames=10**12,
                                 eval_period_frames=0, checkpoint_period_frames=10**12, heldout_states=100)
    with tempfile.TemporaryDirectory() as tmp:
        batch = SeedBatch.start([loop_config.replace(seed=s) for s in range(seeds)],
                                [Path(tmp) / f"seed{s}" for s in range(seeds)], device, progress=False,
                                tensorboard=False)
        try:
            lead = batch.trainers[0]
            batch.run(until_steps=warmup_steps + 200)
            start_steps, start = lead.counters.steps, time.perf_counter()
            step = max(200, int(50 * config.num_envs))
            while time.perf_counter() - start < seconds:
                batch.run(until_steps=lead.counters.steps + step)
            return (lead.counters.steps - start_steps) / (time.perf_counter() - start)
        finally:
            batch.close()


def run_seeds_bench(preset: str, game: str | None, counts: list[int], *, device: torch.device, seconds: float,
                    log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Seeds as a batch against one run, in one sitting: for each S of `counts`, the update of S
    stacked agents (`learning/stacked.py`) and the whole batch loop, as updates/s and train frames/s
    of each seed, and their ratio to a single run's (S = 1 without stacking)."""
    from atari_dqn.learning.stacked import StackedAgents, batch_config

    say = log or (lambda line: None)
    config = batch_config(make_config(preset, {} if game is None else {"game": game}))  # the single run too
    rng = np.random.default_rng(0)
    report: dict[str, Any] = {"agent": preset, "game": config.game, "device": str(device), "torch": torch.__version__,
                              "torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
                              "batch_size": config.batch_size}
    say(f"bench: {preset} on {config.game}, seeds as a batch of {', '.join(map(str, counts))} against one run, "
        f"{device}; about {seconds:g} s a measurement")
    replay = _random_replay(config, 20_000, 5_000, rng)
    probe = make_env(config, 1)
    num_actions = probe.num_actions
    probe.close()
    batches = [replay.sample(config.batch_size) for _ in range(8 * max(counts))]
    sync = torch.cuda.synchronize if device.type == "cuda" else None

    say("  measuring one run's update and loop")
    single = Agent(num_actions, config, device)
    report["single_updates_per_s"] = _rate(lambda: (single.learn(batches[0]), 1)[1], seconds, sync=sync)
    report["single_train_frames_per_s"] = train_steps_per_s(config, device, seconds) * config.action_repeat_frames
    for count in counts:
        say(f"  measuring a batch of {count}: its update, then its loop")
        stacked = StackedAgents([Agent(num_actions, config.replace(seed=s), device) for s in range(count)])
        chosen = batches[:count]
        with cpu_setup(config, device, seeds=count):  # the threads a batch of `count` trains with
            report[f"seeds_{count}_torch_threads"] = torch.get_num_threads()
            per_seed_updates = _rate(lambda: (stacked.learn(chosen), 1)[1], seconds, sync=sync)
            frames = batch_train_steps_per_s(config, count, device, seconds) * config.action_repeat_frames
        report[f"seeds_{count}_updates_per_s_per_seed"] = per_seed_updates
        report[f"seeds_{count}_update_over_single"] = per_seed_updates * count / report["single_updates_per_s"]
        report[f"seeds_{count}_train_frames_per_s_per_seed"] = frames
        report[f"seeds_{count}_train_over_single"] = frames * count / report["single_train_frames_per_s"]
    return report


def format_report(report: dict[str, Any]) -> str:
    """The report as aligned `name  value` lines."""
    lines = []
    for key, value in report.items():
        text = f"{value:,.1f}" if isinstance(value, float) else str(value)
        if key.startswith("loop_efficiency") or key in ("update_over_floor", "train_frames_per_s_over_nature") \
                or key.endswith("_over_single"):
            text = f"{value:.2f}"
        elif key == "sampler_share_of_update" or key.endswith("_share_of_rollout"):
            text = f"{value:.1%}"
        lines.append(f"{key:30s} {text}")
    return "\n".join(lines)
