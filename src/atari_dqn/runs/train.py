"""The training loop: wires env, replay memory and agent together and decides when things happen.

Each iteration steps all K envs once (K agent steps), stores the transitions, starts new
episodes where one ended (seeded, so each episode can be replayed), then runs however many
updates are due so that there are `period_updates` updates (1 for Nature DQN) per
`update_period_steps` agent steps in total, whatever K is. No algorithm lives here.
"""

from __future__ import annotations

import copy
import json
import random
import shutil
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import torch

from atari_dqn.runs import checkpoint, rundir
from atari_dqn.learning.agent import Agent
from atari_dqn.config import Config, config_from_dict, save_config
from atari_dqn.envs.ale import PROTOCOLS, VectorEnv, episode_seeds, make_env, restore_episodes
from atari_dqn.errors import UserError
from atari_dqn.runs.evaluate import evaluate
from atari_dqn.envs.games import normalize_game
from atari_dqn.files import write_text
from atari_dqn.runs.metrics import MetricsWriter
from atari_dqn.runs.progress import Progress
from atari_dqn.learning.replay import Batch, check_memory, make_replay
from atari_dqn.runs.state import Counters, as_tuples, check_state
from atari_dqn.learning.schedules import priority_beta, training_epsilon



@dataclass
class TrainResult:
    frames: int
    steps: int
    updates: int
    episodes: int
    stopped_early: bool
    run_dir: Path
    stop_signal: str | None = None  # SIGINT or SIGTERM when `stopped_early`

    @property
    def exit_code(self) -> int:
        """What the command exits with: 0 for a run that reached its frames, 128 + the signal's
        number for one stopped early (130 for SIGINT, 143 for SIGTERM), as shells report."""
        if not self.stopped_early:
            return 0
        return 128 + int(getattr(signal, self.stop_signal or "SIGINT"))


class StopFlag:
    """Set by SIGINT/SIGTERM; the loop checks it once per iteration and stops cleanly."""

    def __init__(self) -> None:
        self.signal_name: str | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> "StopFlag":
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        if self.signal_name is None:
            # on a terminal the progress bar holds the cursor: start a line of our own
            print(f"{chr(10) if sys.stderr.isatty() else ''}{name}: stopping at the end of this step and saving a checkpoint (replay memory included, "
                  f"which can take a minute); a second {name} is safe", file=sys.stderr, flush=True)
        else:
            print(f"{name}: still saving the checkpoint; the run ends as soon as it is written "
                  f"(nothing is lost by waiting)", file=sys.stderr, flush=True)
        self.signal_name = name

    def __exit__(self, *exc: Any) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def __bool__(self) -> bool:
        return self.signal_name is not None


class Trainer:
    """One training run in `run_dir`; `Trainer.resume(run_dir)` continues one from its checkpoint."""

    def __init__(self, config: Config, run_dir: Path, device: torch.device, *,
                 env: VectorEnv | None = None, progress: bool = True, tensorboard: bool = True,
                 resume_state: dict[str, Any] | None = None, replay_file: Path | None = None,
                 state_file: Path | None = None) -> None:
        self.config = config
        self.run_dir = Path(run_dir)
        for name in (rundir.CHECKPOINTS_DIR, rundir.TENSORBOARD_DIR):  # written into, so never through a link
            if (self.run_dir / name).is_symlink():
                raise UserError(f"{self.run_dir / name} is a symbolic link; atari-dqn does not write through "
                                f"links (remove it, or start the run again with --force)")
        self.device = device
        # on a GPU the CPU is free while the update runs, so the envs step then; on the CPU the
        # learner already uses every core (measured: no gain on 2 cores), so they take turns
        self.overlap_env = config.overlap_env == "on" or (config.overlap_env == "auto" and device.type == "cuda")
        check_memory(config)
        self.protocol = PROTOCOLS[config.protocol]
        self.env = env if env is not None else make_env(config, config.num_envs)
        try:
            self._build(config, device, progress, tensorboard, resume_state, replay_file, state_file)
        except BaseException:
            self.env.close()  # a refused resume leaves no emulators (or TensorBoard threads) behind
            if hasattr(self, "metrics"):
                self.metrics.close()
            raise

    def _build(self, config: Config, device: torch.device, progress: bool, tensorboard: bool,
               resume_state: dict[str, Any] | None, replay_file: Path | None, state_file: Path | None) -> None:
        self.num_envs = self.env.num_envs
        self.agent = Agent(self.env.num_actions, config, device)
        self.replay = make_replay(config, self.num_envs)
        self.counters = Counters(learn_start_steps=config.replay_start_steps)
        self.heldout: np.ndarray | None = None
        self.recent_scores: deque[float] = deque(maxlen=100)
        self.recent_mean: float | None = None
        self.loss_sum = torch.zeros((), device=device)  # since the last train.csv row
        self.q_sum = torch.zeros((), device=device)
        self.logged_updates = 0
        self.show_progress = progress
        self.replay_warning_given = False
        if resume_state is None:
            self._start_episodes()
        else:  # first, so that a checkpoint that cannot be resumed leaves the run's files untouched
            self._load_state(resume_state, replay_file, state_file)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        save_config(config, self.run_dir / rundir.CONFIG_FILE, num_actions=self.env.num_actions)
        self.metrics = MetricsWriter(self.run_dir, tensorboard=tensorboard,
                                     resume_from=None if resume_state is None else resume_state["metrics"])

    @classmethod
    def resume(cls, run_dir: Path, device: torch.device, *, total_frames: int | None = None,
               progress: bool = True, tensorboard: bool = True, env: VectorEnv | None = None) -> "Trainer":
        """Continue the run in `run_dir` from its newest loadable checkpoint."""
        state, replay_file, directory = checkpoint.load_run_checkpoint(run_dir)
        source = directory / checkpoint.STATE_FILE
        try:
            config = config_from_dict(state["config"])
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"{source} does not hold a usable atari-dqn training config ({e})") from None
        except UserError as e:
            raise UserError(f"{source}: {e}") from None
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
        print(f"resuming {run_dir} from {state['counters']['steps'] * config.action_repeat_frames:,} frames "
              f"({directory.name}){'' if replay_file else '; no replay memory saved, refilling it first'}",
              flush=True)
        return cls(config, run_dir, device, env=env, progress=progress, tensorboard=tensorboard,
                   resume_state=state, replay_file=replay_file, state_file=source)

    @property
    def frames(self) -> int:
        return self.counters.steps * self.config.action_repeat_frames

    def epsilon(self) -> float:
        """The behaviour policy's epsilon now (1 during the replay start, then the decay in agent steps)."""
        return training_epsilon(self.config, self.counters.steps)

    # ----------------------------------------------------------------- the loop
    def _start_episodes(self) -> None:
        k = self.num_envs
        self.episode_index = np.zeros(k, dtype=np.int64)  # episodes each env has started, minus one
        obs, info = self.env.reset(episode_seeds(self.config.seed, np.arange(k), self.episode_index))
        self.replay.add_first(np.arange(k), obs)
        self.obs, self.lives = obs, info["lives"]
        self.score = np.zeros(k)
        self.length = np.zeros(k, dtype=np.int64)  # agent steps into the current episode
        # The actions of the current episodes: with their seeds they let a resume replay them exactly.
        steps_cap = self.config.max_episode_frames // self.config.action_repeat_frames + 2
        self.action_log = np.zeros((k, steps_cap), dtype=np.uint8)

    def run(self, until_steps: int | None = None) -> TrainResult:
        """Train until `total_frames` (or `until_steps` agent steps, or a stop signal)."""
        try:
            return self._run(until_steps)
        except OSError as e:  # a metrics file on a full disk (checkpoint and model errors say more themselves)
            raise self.write_failed(e.filename or "a file of the run", e) from None

    def write_failed(self, what: str, error: OSError) -> UserError:
        """The one line for a file of the run that could not be written (a full disk, most often):
        what failed and why, which checkpoint is intact, and how to go on once there is room."""
        import errno

        full = error.errno in (errno.ENOSPC, errno.EDQUOT)
        cause = "the disk is full" if full else (error.strerror or str(error))
        last = checkpoint.complete_checkpoints(self.run_dir)
        if last:
            kept = (f"the checkpoint at {int(last[-1].name):,} frames ({last[-1]}) is intact; "
                    f"{'free some space' if full else 'fix that'}, then resume with: "
                    f"atari-dqn train --resume {self.run_dir}")
        else:
            kept = (f"no checkpoint had been saved yet, so the run cannot be resumed; "
                    f"{'free some space' if full else 'fix that'} and start it again")
        return UserError(f"cannot write {what}: {cause}; {kept}")

    def _run(self, until_steps: int | None) -> TrainResult:
        c, env, replay, agent, n = self.config, self.env, self.replay, self.agent, self.counters
        total_steps = -(-c.total_frames // c.action_repeat_frames)
        stop_steps = total_steps if until_steps is None else min(until_steps, total_steps)
        all_envs = np.arange(self.num_envs)
        overlap = self.overlap_env
        obs, lives, score, length, action_log = self.obs, self.lives, self.score, self.length, self.action_log
        progress = None
        if self.show_progress:
            learn_start_frames = n.learn_start_steps * c.action_repeat_frames
            progress = Progress(c.total_frames, self.frames, learn_start_frames=learn_start_frames,
                                learn_seconds_per_frame=self.learning_seconds_per_frame()
                                if self.frames < learn_start_frames else None)
        next_log = (n.steps // c.log_period_steps + 1) * c.log_period_steps
        next_eval = self._next_multiple(c.eval_period_frames)
        next_checkpoint = self._next_multiple(c.checkpoint_period_frames)
        last_log_time, last_log_frames = time.monotonic(), self.frames
        epsilon = self.epsilon()

        with StopFlag() as stop:
            while n.steps < stop_steps and not stop:
                epsilon = self.epsilon()
                actions = agent.act(obs, epsilon)
                if length.max() >= action_log.shape[1]:
                    action_log = self.action_log = np.pad(action_log, ((0, 0), (0, action_log.shape[1])))
                action_log[all_envs, length] = actions
                if overlap:  # the envs step in ale-py's threads while the learner works
                    env.send(actions)
                    self._learn_due()
                    obs, reward, terminated, truncated, info = env.recv()
                else:
                    obs, reward, terminated, truncated, info = env.step(actions)

                ended = terminated | truncated
                life_lost = info["lives"] < lives
                terminal = terminated | (life_lost & self.protocol.life_loss_terminal)
                learn_reward = np.clip(reward, -1.0, 1.0) if c.clip_rewards else reward
                replay.add_step(all_envs, actions, learn_reward, terminal, ended, obs[:, -1])
                score += reward
                length += 1
                n.steps += self.num_envs
                lives = info["lives"]
                if ended.any():
                    obs, lives = self._next_episodes(ended, score, length)

                if not overlap:
                    self._learn_due()
                if n.steps >= next_log:
                    now = time.monotonic()
                    count = n.updates - self.logged_updates
                    self._check_finite()
                    self.metrics.train({
                        "frames": self.frames, "steps": n.steps, "updates": n.updates,
                        "loss": (self.loss_sum / c.batch_size / count).item() if count else "",
                        "mean_q": (self.q_sum / count).item() if count else "",
                        "heldout_max_q": self.heldout_max_q(),
                        "epsilon": self.epsilon(),
                        "frames_per_s": (self.frames - last_log_frames) / max(now - last_log_time, 1e-9),
                    })
                    self.metrics.flush()
                    self.loss_sum.zero_()
                    self.q_sum.zero_()
                    self.logged_updates = n.updates
                    last_log_time, last_log_frames = now, self.frames
                    next_log += c.log_period_steps
                if next_eval and self.frames >= next_eval:
                    self.periodic_eval()
                    next_eval += c.eval_period_frames
                if self.frames >= next_checkpoint:
                    self.obs, self.lives = obs, lives
                    self.save_checkpoint()
                    next_checkpoint += c.checkpoint_period_frames
                if progress is not None:
                    progress.update(self.frames, self.recent_mean, epsilon)

            self.obs, self.lives = obs, lives
            stopped = bool(stop)
            if progress is not None:
                progress.update(self.frames, self.recent_mean, epsilon, force=True)
                progress.close()
            if stopped or n.steps >= total_steps:
                self.finish()
            if stopped:
                print(f"stopped by {stop.signal_name} at {self.frames:,} frames; checkpoint saved. "
                      f"Resume with: atari-dqn train --resume {self.run_dir}", flush=True)
        return TrainResult(self.frames, n.steps, n.updates, n.episodes, stopped, self.run_dir,
                           stop.signal_name if stopped else None)

    def _learn_due(self) -> None:
        """As many updates as are due at the paper's replay ratio for the agent steps stored so far."""
        c, n, replay, agent = self.config, self.counters, self.replay, self.agent
        if n.steps < n.learn_start_steps:
            return
        if self.heldout is None:
            self.heldout = replay.sample(c.heldout_states).states
        periods = (n.steps - n.learn_start_steps) // c.update_period_steps
        due = n.learn_start_updates + periods * c.period_updates
        while n.updates < due:
            batch = replay.sample(c.batch_size, beta=priority_beta(c, n.steps))
            loss, mean_q, priorities = agent.learn(batch)
            if batch.weights is not None:  # a weighting sampler learns priorities: the one sync it needs
                replay.update_priorities(batch, priorities.cpu().numpy())
            self.loss_sum += loss
            self.q_sum += mean_q
            n.updates += 1
            if n.updates % c.target_update_period_updates == 0:
                agent.sync_target()

    def _next_episodes(self, ended: np.ndarray, score: np.ndarray, length: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
        """Log the finished episodes (a rare event) and start the next ones in those envs."""
        n, envs = self.counters, np.flatnonzero(ended)
        for k in envs:
            self.metrics.episode({"frames": self.frames, "steps": n.steps, "updates": n.updates, "env": int(k),
                                  "score": float(score[k]),
                                  "length_frames": int(length[k]) * self.config.action_repeat_frames})
            self.recent_scores.append(float(score[k]))
            n.episodes += 1
        score[envs] = 0.0
        length[envs] = 0
        self.recent_mean = float(np.mean(self.recent_scores))
        self.episode_index[envs] += 1
        obs, info = self.env.reset(episode_seeds(self.config.seed, envs, self.episode_index[envs]), mask=ended)
        self.replay.add_first(envs, obs[envs])
        return obs, info["lives"]

    def finish(self) -> None:
        """Save the checkpoint and the model file, close files and the env."""
        self.save_checkpoint()
        self.save_model()
        self.metrics.close()
        self.env.close()

    # ----------------------------------------------------------------- helpers
    def learning_seconds_per_frame(self, updates: int = 8) -> float:
        """What learning adds to each frame once it starts (the updates due, and greedy actions), timed
        on throwaway copies of the networks with a synthetic minibatch: nothing of the run changes."""
        c, k = self.config, self.num_envs
        agent = copy.deepcopy(self.agent)
        rng = np.random.default_rng(0)
        shape = (c.batch_size, c.history_frames, *self.replay.frames.shape[2:])
        batch = Batch(states=rng.integers(0, 256, shape, dtype=np.uint8),
                      actions=rng.integers(0, agent.num_actions, c.batch_size),
                      returns=np.zeros(c.batch_size, np.float32), discounts=np.full(c.batch_size, c.gamma, np.float32),
                      next_states=rng.integers(0, 256, shape, dtype=np.uint8),
                      streams=np.zeros(c.batch_size, np.int64), slots=np.zeros(c.batch_size, np.int64),
                      weights=self.replay.sampler.weights(np.ones(c.batch_size), np.ones(c.batch_size, bool), 1.0))
        observations = rng.integers(0, 256, (k, *shape[1:]), dtype=np.uint8)
        for _ in range(3):  # warm-up: the first passes of each shape build their kernels
            agent.learn(batch)
            agent.act(observations, 0.0)
        start = time.perf_counter()
        for _ in range(updates):
            loss = agent.learn(batch).loss
        loss.item()
        update_s = (time.perf_counter() - start) / updates
        start = time.perf_counter()
        for _ in range(updates):
            agent.act(observations, 0.0)
        act_s = (time.perf_counter() - start) / updates
        frames_per_vector_step = k * c.action_repeat_frames
        return (act_s + update_s * k * c.period_updates / c.update_period_steps) / frames_per_vector_step
    def _next_multiple(self, period: int) -> int:
        return 0 if period == 0 else (self.frames // period + 1) * period

    def heldout_max_q(self) -> float | str:
        """Nature Fig. 2: the average over held-out states of max_a Q(s, a)."""
        if self.heldout is None:
            return ""
        with torch.no_grad():
            values = [self.agent.online(torch.as_tensor(chunk, device=self.device)).max(dim=1).values
                      for chunk in np.array_split(self.heldout, max(1, len(self.heldout) // 256))]
        return torch.cat(values).mean().item()

    def periodic_eval(self) -> None:
        c, n = self.config, self.counters
        result = evaluate(self.agent.online, c, episodes=c.periodic_eval_episodes, epsilon=c.eval_epsilon,
                          seed=c.seed + 1_000_003 * (1 + n.steps), device=self.device)
        self.metrics.evaluation({"frames": self.frames, "steps": n.steps, "updates": n.updates,
                                 "episodes": len(result.scores), "epsilon": result.epsilon,
                                 "mean": result.mean, "std": result.std,
                                 "min": min(result.scores), "max": max(result.scores)})
        self.metrics.flush()

    def _check_finite(self) -> None:
        """Stop on a NaN or infinite loss before it reaches a checkpoint (one sync per call)."""
        if not bool(torch.isfinite(self.loss_sum)):
            last = checkpoint.complete_checkpoints(self.run_dir)
            where = f"the last good checkpoint is {last[-1]}" if last else "no checkpoint was saved"
            raise UserError(f"the loss became NaN or infinite between updates {self.logged_updates:,} and "
                            f"{self.counters.updates:,}; training stopped, {where}")

    def state_dict(self) -> dict[str, Any]:
        """Everything the loop needs to continue exactly, except the replay frames (saved beside it)."""
        t = torch.from_numpy
        return {
            "config": self.config.to_dict(),
            "num_actions": self.env.num_actions,
            "counters": dict(self.counters.__dict__),
            "agent": self.agent.state_dict(),
            "replay_rng": self.replay.rng.bit_generator.state,
            "sampler": self.replay.sampler.state_dict(),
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

    def _load_state(self, state: dict[str, Any], replay_file: Path | None, source: Path | None) -> None:
        where = f"{source}: " if source is not None else ""
        try:
            check_state(state, self.config, source, self.env.num_actions)
            self.counters = Counters(**state["counters"])
            self.agent.load_state_dict(state["agent"])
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
        steps_cap = self.config.max_episode_frames // self.config.action_repeat_frames + 2
        self.action_log = np.zeros((self.num_envs, max(steps_cap, actions.shape[1])), dtype=np.uint8)
        self.action_log[:, :actions.shape[1]] = actions

        # The envs: replay each current episode from its seed; it must end where the checkpoint was.
        seeds = episode_seeds(self.config.seed, np.arange(self.num_envs), self.episode_index)
        self.obs, self.lives = restore_episodes(self.env, seeds, self.action_log, self.length)
        if not np.array_equal(self.obs, episodes["obs"].numpy()):
            raise UserError(f"{where}the environments could not be brought back to the checkpoint's state "
                            "(a different ale-py or ROM?); resume is not possible")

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

    def save_checkpoint(self) -> Path:
        """Write a checkpoint directory (state + replay memory when the disk has room)."""
        self._check_finite()
        c = self.config
        write_replay = self.replay.save if c.checkpoint_replay and self._room_for_replay() else None
        try:
            return checkpoint.save_run_checkpoint(self.run_dir, self.frames, self.state_dict(), write_replay,
                                                  keep=c.keep_checkpoints)
        except OSError as e:  # the partial checkpoint is already removed
            raise self.write_failed(f"the checkpoint at {self.frames:,} frames", e) from None

    def _room_for_replay(self) -> bool:
        """Whether the disk could hold the replay memory even uncompressed (plus 1 GB)."""
        filled = int(min(self.replay.written.max(), self.replay.slots_per_stream))
        need = filled * self.num_envs * self.replay.frames[0, 0].nbytes + 2**30
        free = shutil.disk_usage(self.run_dir).free
        if free >= need:
            return True
        if not self.replay_warning_given:
            print(f"warning: {free / 2**30:.1f} GB free in {self.run_dir}, the replay memory may need "
                  f"{need / 2**30:.1f} GB: checkpoints are saved without it (a resume will refill it)", flush=True)
            self.replay_warning_given = True
        return False

    def save_model(self) -> None:
        try:
            checkpoint.save_model(self.run_dir / rundir.MODEL_FILE, self.agent.online, self.config, self.env.num_actions,
                                  frames=self.frames, updates=self.counters.updates)
            write_text(self.run_dir / rundir.SUMMARY_FILE, json.dumps({
                "frames": self.frames, **self.counters.__dict__, "protocol": self.protocol.to_dict()}, indent=2) + "\n")
        except OSError as e:
            raise self.write_failed(e.filename or str(self.run_dir / rundir.MODEL_FILE), e) from None
