"""Seeds as a batch: S runs of one config, one per seed, trained in one process.

Each seed is an ordinary `Trainer` in its own run directory: its envs (seeded from its seed), its
replay memory, its agent's initialisation, exploration rng and noise generator, its logs, evaluations,
checkpoints and model file, all exactly as a single run of that seed keeps them. What the batch
changes is only how the agents compute: their networks are stacked (`learning/stacked.py`), so at
each step one forward pass picks every seed's greedy actions and one update trains all S networks.
The seeds step in lockstep, so they share the schedule (epsilon, the update and target periods, the
log, evaluation and checkpoint steps) as their configs do.

A stop (Ctrl-C, SIGTERM) saves every seed's checkpoint; `SeedBatch.resume(run_dirs)` (`atari-dqn
train --resume DIR...`) continues the S runs from the newest checkpoint that all of them have, as a
batch, exactly. Older checkpoints are deleted only once every seed has saved its newer one, so a
SIGKILL in between still leaves one they share.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from atari_dqn.config import Config
from atari_dqn.errors import UserError
from atari_dqn.learning.replay import check_memory
from atari_dqn.learning.stacked import StackedAgents, batch_refusal
from atari_dqn.runs import checkpoint
from atari_dqn.runs.cpu import cpu_setup
from atari_dqn.runs.progress import Progress
from atari_dqn.runs.state import resume_config, state_config
from atari_dqn.runs.stopping import StopFlag, TrainResult
from atari_dqn.runs.train import Trainer


def parse_seeds(text: str) -> list[int]:
    """`0-7`, `0,2,5` or `3` (and mixes: `0-3,9`): the seeds in the order given, each once."""
    seeds: list[int] = []
    try:
        for part in str(text).split(","):
            first, dash, last = part.strip().partition("-")
            span = range(int(first), int(last) + 1) if dash else [int(first)]
            if dash and int(last) < int(first):
                raise ValueError(part)
            seeds += [s for s in span if s not in seeds]
    except ValueError:
        raise UserError(f"--seeds {text!r}: expected seeds like 0-7, 0,2,5 or 3") from None
    if not seeds or any(not 0 <= s < 2**31 for s in seeds):
        raise UserError(f"--seeds {text!r}: seeds are whole numbers from 0 to 2**31 - 1")
    return seeds


def refuse(config: Config, device: torch.device, seeds: int) -> None:
    """Raise UserError when runs of `config` cannot be trained as a batch of `seeds` on `device`."""
    why = batch_refusal(config, device)
    if why is None and config.overlap_env == "on":
        why = "--seeds steps the envs between updates: drop --set overlap_env=on"
    if why is not None:
        raise UserError(why)
    if seeds < 1:
        raise UserError("--seeds names no seed")


class SeedBatch:
    """S `Trainer`s of one config (seeds apart), their agents stacked, stepped together."""

    def __init__(self, trainers: Sequence[Trainer], *, progress: bool = True) -> None:
        self.trainers = list(trainers)
        for t in self.trainers:
            t.prune_checkpoints = False  # pruned here, once every seed has saved
            t.show_progress = False
        self.stacked = StackedAgents([t.agent for t in self.trainers])
        self.show_progress = progress

    @classmethod
    def start(cls, configs: Sequence[Config], run_dirs: Sequence[Path], device: torch.device, *,
              progress: bool = True, tensorboard: bool = True) -> SeedBatch:
        """New runs, one per config (the same but for the seed), in `run_dirs`."""
        refuse(configs[0], device, len(configs))
        check_memory(configs[0], runs=len(configs))
        return cls._build(lambda i: Trainer(configs[i], run_dirs[i], device, progress=False,
                                            tensorboard=tensorboard), len(configs), progress)

    @classmethod
    def resume(cls, run_dirs: Sequence[Path], device: torch.device, *, total_frames: int | None = None,
               progress: bool = True, tensorboard: bool = True) -> SeedBatch:
        """Continue the runs of `run_dirs` as a batch, from the newest checkpoint they all have."""
        loaded = load_batch_checkpoints(run_dirs)
        configs = [resume_config(state, directory / checkpoint.STATE_FILE, run_dir, total_frames)
                   for (state, _, directory), run_dir in zip(loaded, run_dirs)]
        for config in configs[1:]:
            if config.replace(seed=configs[0].seed) != configs[0]:
                raise UserError(f"--resume: the runs of a batch must share their settings (the seed aside); "
                                f"{run_dirs[configs.index(config)]} differs from {run_dirs[0]}")
        if len({c.seed for c in configs}) != len(configs):
            raise UserError("--resume: two of these runs have the same seed")
        refuse(configs[0], device, len(configs))
        check_memory(configs[0], runs=len(configs))
        frames = loaded[0][0]["counters"]["steps"] * configs[0].action_repeat_frames
        refill = ""
        if not all(replay for _, replay, _ in loaded):  # the seeds must start learning again at the same step
            loaded = [(state, None, directory) for state, _, directory in loaded]
            refill = "; not every seed's replay memory was saved, so all of them refill first"
        print(f"resuming {len(run_dirs)} runs as a batch from {frames:,} frames ({loaded[0][2].name}){refill}", flush=True)
        return cls._build(lambda i: Trainer.resume(run_dirs[i], device, total_frames=total_frames, progress=False,
                                                   tensorboard=tensorboard, loaded=loaded[i], quiet=True),
                          len(run_dirs), progress)

    @classmethod
    def _build(cls, make, count: int, progress: bool) -> SeedBatch:
        trainers: list[Trainer] = []
        try:
            for i in range(count):
                trainers.append(make(i))
            return cls(trainers, progress=progress)
        except BaseException:
            for t in trainers:
                t.close()
            raise

    # ----------------------------------------------------------------- the loop
    def run(self, until_steps: int | None = None) -> list[TrainResult]:
        """Train every seed until `total_frames` (or `until_steps` agent steps, or a stop signal)."""
        try:
            with cpu_setup(self.trainers[0].config, self.trainers[0].device, seeds=len(self.trainers)):
                return self._run(until_steps)
        except OSError as e:
            raise checkpoint.write_failed(self.trainers[0].run_dir, e.filename or "a file of the run", e) from None

    def _run(self, until_steps: int | None) -> list[TrainResult]:
        trainers, lead = self.trainers, self.trainers[0]
        total_steps = lead.total_steps
        stop_steps = total_steps if until_steps is None else min(until_steps, total_steps)
        progress = self._progress() if self.show_progress else None
        for t in trainers:
            t._start_schedule()
        epsilon = lead.epsilon()
        with StopFlag() as stop:
            while lead.counters.steps < stop_steps and not stop:
                epsilon = lead.epsilon()
                for t, actions in zip(trainers, self.stacked.act([t.obs for t in trainers], epsilon)):
                    t._store(actions, t.env.step(actions))
                self._learn_due()
                saving = lead.frames >= lead.next_checkpoint
                if saving:  # every seed saves now: its own optimizer state first
                    self.stacked.unstack_optimizers()
                for t in trainers:
                    t._after_step()
                if saving:
                    self.prune()
                if progress is not None:
                    progress.update(lead.frames, self.recent_mean, epsilon)
            return self._end(stop, progress, epsilon, total_steps)

    def _learn_due(self) -> None:
        trainers, lead = self.trainers, self.trainers[0]
        due = [t._due_updates() for t in trainers]
        if len(set(due)) != 1:
            raise RuntimeError(f"the seeds of a batch fell out of step: updates due {due}")
        for _ in range(due[0]):
            batches = [t._sample() for t in trainers]
            learned = self.stacked.learn(batches)
            for s, (t, batch) in enumerate(zip(trainers, batches)):
                t._learned(batch, type(learned)(*(value[s] for value in learned)))
            if lead.counters.updates % lead.config.target_update_period_updates == 0:
                self.stacked.sync_targets()

    @property
    def recent_mean(self) -> float | None:
        """The seeds' mean of their recent episodes' mean score (None before any episode ended)."""
        means = [t.recent_mean for t in self.trainers if t.recent_mean is not None]
        return float(np.mean(means)) if means else None

    def _progress(self) -> Progress:
        return self.trainers[0]._progress(seeds=len(self.trainers))

    def _end(self, stop: StopFlag, progress: Progress | None, epsilon: float, total_steps: int) -> list[TrainResult]:
        lead, stopped = self.trainers[0], bool(stop)
        if progress is not None:
            progress.update(lead.frames, self.recent_mean, epsilon, force=True)
            progress.close()
        if stopped or lead.counters.steps >= total_steps:
            self.stacked.unstack_optimizers()
            for t in self.trainers:
                t.finish()
            self.prune()
        if stopped:
            dirs = " ".join(str(t.run_dir) for t in self.trainers)
            print(f"stopped by {stop.signal_name} at {lead.frames:,} frames; checkpoints saved. "
                  f"Resume the batch with: atari-dqn train --resume {dirs}", flush=True)
        return [TrainResult(t.frames, t.counters.steps, t.counters.updates, t.counters.episodes, stopped, t.run_dir,
                            stop.signal_name if stopped else None) for t in self.trainers]

    def save_checkpoints(self) -> None:
        """Every seed's checkpoint now (with its own optimizer state), then the older ones pruned."""
        self.stacked.unstack_optimizers()
        for t in self.trainers:
            t.save_checkpoint()
        self.prune()

    def prune(self) -> None:
        for t in self.trainers:
            checkpoint.prune_checkpoints(t.run_dir, t.config.keep_checkpoints)

    def close(self) -> None:
        for t in self.trainers:
            t.close()


def load_batch_checkpoints(run_dirs: Sequence[Path]) -> list[tuple[dict[str, Any], Path | None, Path]]:
    """For each run, (state, replay file or None, directory) of the newest checkpoint that every run of
    the batch has and can load: the runs stopped together, or were killed while saving one."""
    names = [{p.name for p in checkpoint.complete_checkpoints(d)} for d in run_dirs]
    for d, held in zip(run_dirs, names):
        if not held:
            raise UserError(f"{d} holds no checkpoint to resume from")
    common = sorted(set.intersection(*names), reverse=True)
    for name in common:
        loaded = []
        with contextlib.suppress(UserError):
            for d in run_dirs:
                directory = Path(d) / checkpoint.CHECKPOINTS_DIR / name
                checkpoint.verify_checkpoint_dir(directory)
                state = checkpoint.load_checkpoint(directory / checkpoint.STATE_FILE)
                state_config(state, directory / checkpoint.STATE_FILE)
                replay = directory / checkpoint.REPLAY_FILE
                loaded.append((state, replay if replay.exists() else None, directory))
            return loaded
    raise UserError("--resume: these runs share no checkpoint that loads in all of them (they were not one "
                    "batch, or their common checkpoints are damaged); resume them one by one")
