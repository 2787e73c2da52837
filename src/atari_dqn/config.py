"""The run configuration: one typed dataclass, the presets applied to it, and its config.json.

Every field that counts something names its unit: `_frames` (emulator frames), `_steps`
(agent steps: one action, which is `action_repeat_frames` frames) or `_updates` (gradient steps).
The defaults are the Nature DQN settings (Mnih et al. 2015, Extended Data Table 1); the other
agents' settings and descriptions are in `atari_dqn.presets`, whose names are re-exported here;
`--set key=value` parsing is `atari_dqn.overrides`, the settings' listings `atari_dqn.settings`.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from atari_dqn.errors import UserError
from atari_dqn.presets import AGENT_SUMMARIES, MINATAR_AGENTS, PRESETS, REPORT_TITLE  # noqa: F401  (re-exported)

MAX_FRAMES = 10**12  # a bound on training lengths: 5,000 times the paper's 200M frames

# MinAtar's games (Young & Tian 2019): the channels of each one's 10x10 state. Game ids are
# "minatar/<game>"; envs/minatar.py plays them and checks this table against the package.
MINATAR_PREFIX = "minatar/"
MINATAR_CHANNELS = {"asterix": 4, "breakout": 4, "freeway": 7, "seaquest": 10, "space_invaders": 6}
MINATAR_TORSOS = ("minatar", "minatar-same")


def is_minatar(game: str) -> bool:
    """Whether `game` (a normalized game id) is one of MinAtar's, e.g. 'minatar/breakout'."""
    return game.startswith(MINATAR_PREFIX)


def frame_shape(game: str) -> tuple[int, ...]:
    """One frame as the env gives it and the replay memory stores it: (84, 84) for Atari (and the
    toy game), (channels, 10, 10) for a MinAtar game."""
    if is_minatar(game):
        return (MINATAR_CHANNELS[game[len(MINATAR_PREFIX):]], 10, 10)
    return (84, 84)


def _f(default: Any, help: str, *, min: float | None = None, max: float | None = None,
       choices: tuple[str, ...] | None = None) -> Any:
    return field(default=default, metadata={"help": help, "min": min, "max": max, "choices": choices})


def min_slots_per_stream(history: int, n_step: int = 1) -> int:
    """The fewest slots a replay stream needs: one whole stack, an n-step window after it, and the
    frame being written."""
    return history + n_step + 1

@dataclass
class Config:
    """All settings of a run. Defaults are Nature DQN; see `PRESETS` for the others."""

    # What to play, and under which rules.
    game: str = _f("demon_attack", "the game: its ALE ROM id or minatar/<game>; any spelling is taken (DemonAttack, demon_attack, ALE/DemonAttack-v5, MinAtar/Breakout; 'atari-dqn games' lists them)")
    protocol: str = _f("nature", "training/evaluation protocol (see envs.PROTOCOLS; minatar for MinAtar's games)",
                       choices=("nature", "sticky", "atari100k", "minatar", "pqn"))
    preset: str = _f("nature", "the agent (preset) these settings started from: --agent picks it",
                     choices=tuple(PRESETS))
    seed: int = _f(0, "seed of every random number generator of the run", min=0, max=2**31 - 1)
    num_envs: int = _f(4, "K, environments stepped together (one replay stream each)", min=1, max=256)
    total_frames: int = _f(200_000_000, "training length in emulator frames (Nature: 50M agent steps = 200M frames)",
                           min=1, max=MAX_FRAMES)

    # The loop: DQN's (a replay memory and a target network) or PQN's (rollouts, Q(lambda) targets).
    algorithm: str = _f("dqn", "the training loop: dqn (a replay memory and a target network: every agent but "
                        "pqn) or pqn (Gallici et al. 2024: rollouts of num_envs x pqn_rollout_steps, Q(lambda) "
                        "targets, a few epochs on each rollout, no replay memory, no target network)",
                        choices=("dqn", "pqn"))
    pqn_rollout_steps: int = _f(32, "PQN: agent steps each env takes in one rollout", min=1, max=4096)
    pqn_epochs: int = _f(2, "PQN: passes over each rollout", min=1, max=100)
    pqn_minibatches: int = _f(32, "PQN: minibatches each pass splits the rollout into (each num_envs x "
                              "pqn_rollout_steps / pqn_minibatches transitions)", min=1, max=65_536)
    q_lambda: float = _f(0.65, "PQN: lambda of the Q(lambda) targets (0: one-step Q-learning targets, 1: the "
                         "return to the end of the rollout)", min=0.0, max=1.0)

    # The Atari preprocessing (done by ale-py's C++ vector env).
    action_repeat_frames: int = _f(4, "frames each action is repeated for (max over the last two)", min=1, max=16)
    history_frames: int = _f(4, "frames stacked into one state", min=1, max=16)
    noop_max_steps: int = _f(30, "at most this many no-op actions at the start of an episode", min=0, max=1000)
    fire_reset: bool = _f(False, "press FIRE at every reset in games that have it (the paper's agent pressed it itself)")
    max_episode_frames: int = _f(108_000, "training episodes are truncated (not terminated) after this many frames "
                                 "(0: no limit, MinAtar's published setting)", min=0)
    clip_rewards: bool = _f(True, "clip rewards to [-1, 1] for learning (scores are always raw)")

    # MinAtar's own environment settings (Young & Tian 2019; the defaults are the published ones).
    minatar_sticky_action_prob: float = _f(0.1, "MinAtar: probability that the previous action repeats (its own "
                                           "sticky actions)", min=0.0, max=1.0)
    minatar_difficulty_ramping: bool = _f(True, "MinAtar: the games speed up as they go on")
    minatar_minimal_actions: bool = _f(False, "MinAtar: only the game's own actions (its -v1) instead of all 6 (-v0, "
                                       "the published setting)")

    # Replay memory.
    replay_capacity_steps: int = _f(1_000_000, "replay memory size in transitions (one per agent step)", min=1)
    replay_start_steps: int = _f(50_000, "transitions of a uniform random policy before learning starts", min=1)
    batch_size: int = _f(32, "transitions per minibatch", min=1, max=65536)

    # Learning.
    gamma: float = _f(0.99, "discount factor", min=0.0, max=1.0)
    update_period_steps: int = _f(4, "gradient updates are made every this many agent steps, summed over all K envs",
                                  min=1)
    period_updates: int = _f(1, "gradient updates made each update period (Nature: 1; more for a replay ratio above "
                             "one update per agent step)", min=1, max=256)
    target_update_period_steps: int = _f(10_000, "target network copied every this many agent steps", min=1)
    optimizer: str = _f("rmsprop", "rmsprop (DeepMind's centered form, or plain: rmsprop_centered), adam or radam "
                        "(rectified Adam, PQN's)", choices=("rmsprop", "adam", "radam"))
    learning_rate: float = _f(0.00025, "learning rate of the optimizer", min=0.0, max=1.0)
    learning_rate_schedule: str = _f("constant", "the learning rate over the run: constant, or linear from "
                                     "learning_rate to 0 at the run's last update (PQN's MinAtar and CleanRL "
                                     "settings; the pqn loop only)", choices=("constant", "linear"))
    rmsprop_gradient_momentum: float = _f(0.95, "RMSProp decay of the mean gradient (centered RMSProp)", min=0.0, max=1.0)
    rmsprop_squared_gradient_momentum: float = _f(0.95, "RMSProp decay of the mean squared gradient", min=0.0, max=1.0)
    rmsprop_min_squared_gradient: float = _f(0.01, "added to the variance estimate under the square root", min=0.0, max=1.0)
    rmsprop_centered: bool = _f(True, "subtract the squared mean gradient (DeepMind's RMSProp) or not (plain RMSProp)")
    rmsprop_epsilon_outside: bool = _f(False, "add rmsprop_min_squared_gradient after the square root, as "
                                       "torch.optim.RMSprop does (Young & Tian's MinAtar DQN), not under it (DeepMind's)")
    adam_epsilon: float = _f(0.01 / 32, "Adam's (and RAdam's) epsilon (added to the root of the squared-gradient average)",
                             min=0.0, max=1.0)
    torso: str = _f("nature", "the convolutions: Nature's three (3,136 features), the data-efficient two of "
                    "van Hasselt et al. 2019 (5x5 stride 5, 576 features), or MinAtar's one of 16 3x3 filters, "
                    "unpadded (minatar: 1,024 features) or padded (minatar-same: 1,600)",
                    choices=("nature", "data-efficient", *MINATAR_TORSOS))
    hidden_units: int = _f(512, "units of the head's hidden layer (of each stream, dueling); 0: none, the output "
                           "layer reads the torso (Revisiting Rainbow's MinAtar networks)", min=0, max=65_536)
    layer_norm: str = _f("none", "LayerNorm before each ReLU (PQN's network): none; channels, over the channels at "
                         "each position after a convolution (purejaxql); chw, over channels x height x width "
                         "(CleanRL); either one also over the units of the head's hidden layer",
                         choices=("none", "channels", "chw"))
    max_grad_norm: float = _f(0.0, "clip the gradient to this global L2 norm before each step (0: no clipping)", min=0.0)
    td_loss: str = _f("huber", "the loss of one-Q heads (distribution none): Huber (Nature) or the squared error "
                      "(Dopamine's DQN, as Revisiting Rainbow runs it); a distributional head has its own loss",
                      choices=("huber", "mse"))
    loss_reduction: str = _f("sum", "the minibatch's loss: summed (DeepMind's DQN code) or averaged (the Adam "
                             "agents' papers, whose Adam epsilon assumes it)", choices=("sum", "mean"))

    # DQN's successors: each one switch (docs/deviations.md says where each departs from its paper).
    double: bool = _f(False, "Double DQN: the online network picks the bootstrap action, the target network values it")
    dueling: bool = _f(False, "dueling head: Q = V + (A - mean A), two streams of 512 units")
    shared_action_bias: bool = _f(False, "one output bias shared by all actions instead of one per action, so "
                                  "actions differ only by their weights (tuned Double DQN, van Hasselt et al. "
                                  "2016); dueling: the advantage layer has no biases, the value stream's is the "
                                  "shared one")
    n_step: int = _f(1, "transitions summed into one return before bootstrapping (cut at terminals)", min=1, max=100)
    noisy: bool = _f(False, "noisy linear layers in the head (factorized Gaussian); explore by their noise")
    noisy_sigma0: float = _f(0.5, "initial noise scale of the noisy layers (sigma = sigma0 / sqrt(fan_in))",
                             min=0.0, max=10.0)
    noisy_eval: str = _f("noise", "noisy layers at evaluation: with fresh noise each step, or the mean weights",
                         choices=("noise", "mean"))
    replay: str = _f("uniform", "how minibatches are drawn from the replay memory", choices=("uniform", "prioritized"))
    priority_alpha: float = _f(0.6, "prioritized replay: P(i) proportional to priority^alpha", min=0.0, max=1.0)
    priority_beta_start: float = _f(0.4, "prioritized replay: importance-weight exponent when learning starts",
                                    min=0.0, max=1.0)
    priority_beta_anneal_steps: int = _f(
        0, "agent steps, from the replay start, over which beta rises linearly to 1 (0: until the end of training)",
        min=0)
    priority_beta_end: float = _f(1.0, "prioritized replay: the importance-weight exponent at the end of its anneal",
                                  min=0.0, max=1.0)
    priority_epsilon: float = _f(1e-6, "prioritized replay: priority = |TD error| (or the distributional loss) + this",
                                 min=0.0, max=1.0)
    munchausen: bool = _f(False, "Munchausen DQN: soft target plus the scaled log-policy bonus")
    munchausen_tau: float = _f(0.03, "Munchausen: softmax temperature (entropy scale)", min=1e-6, max=100.0)
    munchausen_alpha: float = _f(0.9, "Munchausen: weight of the log-policy bonus", min=0.0, max=1.0)
    munchausen_clip: float = _f(-1.0, "Munchausen: lower clip of tau * log pi (the upper one is 0)", max=0.0)

    # The value head: one Q per action, or a distribution of returns (values.py).
    distribution: str = _f("none", "what the network predicts per action: one Q (none), C51's atoms (c51), "
                           "quantiles at fixed fractions (qr) or at sampled ones (iqn)",
                           choices=("none", "c51", "qr", "iqn"))
    c51_atoms: int = _f(51, "C51: atoms of the return distribution", min=2, max=1001)
    c51_v_min: float = _f(-10.0, "C51: the lowest atom (a return, in clipped-reward units)")
    c51_v_max: float = _f(10.0, "C51: the highest atom")
    qr_quantiles: int = _f(200, "QR-DQN: quantiles per action", min=1, max=1000)
    quantile_kappa: float = _f(1.0, "QR-DQN and IQN: the quantile Huber loss's threshold kappa", min=1e-6, max=100.0)
    iqn_tau_samples: int = _f(64, "IQN: N, fractions sampled for each state's prediction", min=1, max=1000)
    iqn_target_tau_samples: int = _f(64, "IQN: N', fractions sampled for each target", min=1, max=1000)
    iqn_acting_tau_samples: int = _f(32, "IQN: K, fractions sampled to choose an action (acting and the target's a*)",
                                     min=1, max=1000)
    iqn_embedding_dim: int = _f(64, "IQN: cosine features of each fraction tau", min=1, max=1024)

    # Exploration.
    epsilon_schedule: str = _f("linear", "shape of the epsilon decay", choices=("linear", "exponential"))
    epsilon_start: float = _f(1.0, "epsilon when learning starts (before it, a uniform random policy fills the memory)",
                              min=0.0, max=1.0)
    epsilon_end: float = _f(0.1, "epsilon after the decay", min=0.0, max=1.0)
    epsilon_decay_after_replay_start_steps: int = _f(
        1_000_000, "agent steps, counted from the replay start, over which epsilon goes from start to end", min=1)
    epsilon_decay_fraction: float = _f(0.0, "above 0: epsilon goes from start to end over this fraction of the "
                                       "run's agent steps (PQN: 0.1), in place of "
                                       "epsilon_decay_after_replay_start_steps", min=0.0, max=1.0)

    # Evaluation.
    eval_episodes: int = _f(30, "episodes of `atari-dqn eval` unless --episodes says otherwise", min=1, max=100_000)
    eval_epsilon: float = _f(0.05, "epsilon of every evaluation unless --epsilon says otherwise", min=0.0, max=1.0)
    eval_period_frames: int = _f(1_000_000, "a periodic evaluation every this many training frames (0: none)", min=0)
    periodic_eval_episodes: int = _f(5, "episodes of each periodic evaluation during training", min=1, max=100_000)

    # Numerics.
    precision: str = _f("auto", "network arithmetic: auto (bf16 on CPUs with AMX or AVX-512 BF16), fp32 or bf16",
                        choices=("auto", "fp32", "bf16"))
    overlap_env: str = _f("auto", "step the envs while the learner makes the updates due so far (so each action is "
                                  "chosen one vector step's updates early): auto (on a CUDA device only), on or off",
                          choices=("auto", "on", "off"))
    cuda_graphs: bool = _f(True, "on a CUDA device, replay each update as one captured CUDA graph (not for noisy "
                                 "networks or IQN, whose updates draw random numbers)")
    cpu_threads: int = _f(0, "threads torch trains with on the CPU: 0 (auto) is OMP_NUM_THREADS if set, else 1 "
                             "for a run of MinAtar's small networks, which a second thread slows, else every core "
                             "(a batch of MinAtar seeds too)",
                          min=0, max=1024)

    # Logging and checkpoints.
    heldout_states: int = _f(500, "states of the random policy kept to track the average max-Q (Nature Fig. 2)", min=1, max=100_000)
    log_period_steps: int = _f(10_000, "a row of training metrics every this many agent steps", min=1)
    checkpoint_period_frames: int = _f(1_000_000, "save a checkpoint every this many frames", min=1)
    checkpoint_replay: bool = _f(True, "save the replay memory with each checkpoint (when the disk has room)")
    keep_checkpoints: int = _f(3, "checkpoints kept in the run directory (the newest ones)", min=1, max=1000)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _check_value(f, getattr(self, f.name))
        if self.replay_start_steps > self.replay_capacity_steps:
            raise UserError(f"replay_start_steps ({self.replay_start_steps}) must not exceed "
                            f"replay_capacity_steps ({self.replay_capacity_steps})")
        if self.batch_size > self.replay_start_steps:
            raise UserError(f"batch_size ({self.batch_size}) must not exceed replay_start_steps ({self.replay_start_steps})")
        if self.munchausen and self.double:
            raise UserError("munchausen and double do not combine: Munchausen's target is a softmax over the "
                            "target network's values, with no argmax for the online network to pick")
        if self.munchausen and self.n_step > 1:
            raise UserError("munchausen with n_step > 1 is not defined by its paper (Vieillard et al. 2020 use "
                            "one-step targets); choose one")
        if self.distribution != "none" and self.munchausen:
            raise UserError(f"munchausen and distribution={self.distribution} do not combine here: its soft "
                            f"target is defined on one Q per action (M-IQN is not built)")
        if self.shared_action_bias and self.noisy:
            raise UserError("shared_action_bias is built for plain output layers, not noisy ones (a noisy "
                            "layer's bias carries noise of its own)")
        if not self.c51_v_min < self.c51_v_max:
            raise UserError(f"c51_v_min ({self.c51_v_min}) must be below c51_v_max ({self.c51_v_max})")
        self._check_game_family()
        if self.algorithm == "pqn":
            self._check_pqn()
        elif self.learning_rate_schedule != "constant":
            raise UserError("learning_rate_schedule=linear is built for the pqn loop (algorithm=pqn); the dqn "
                            "loop keeps a constant learning rate, as its papers do")
        need = min_slots_per_stream(self.history_frames, self.n_step)
        if self.replay_capacity_steps // self.num_envs < need:
            raise UserError(f"replay_capacity_steps ({self.replay_capacity_steps:,}) is too small for "
                            f"{self.num_envs} env streams: each needs at least {need} slots")

    def _check_pqn(self) -> None:
        """PQN has no replay memory and no target network: the switches that live there are refused."""
        rollout = self.num_envs * self.pqn_rollout_steps
        if rollout % self.pqn_minibatches:
            raise UserError(f"pqn: a rollout of {self.num_envs} envs x {self.pqn_rollout_steps} steps = {rollout:,} "
                            f"transitions does not split into {self.pqn_minibatches} equal minibatches")
        refused = [(self.double, "double (it needs a target network)"),
                   (self.replay != "uniform", "replay=prioritized (there is no replay memory)"),
                   (self.n_step != 1, "n_step (Q(lambda) replaces n-step returns: set q_lambda)"),
                   (self.distribution != "none", f"distribution={self.distribution} (PQN learns one Q per action)"),
                   (self.munchausen, "munchausen (its target needs a target network)"),
                   (self.noisy, "noisy layers (PQN explores by epsilon)")]
        for on, what in refused:
            if on:
                raise UserError(f"algorithm=pqn does not take {what}")

    def _check_game_family(self) -> None:
        """A MinAtar game wants a MinAtar agent (10x10 states, no frame stack) and an Atari game an Atari one."""
        minatar_agent = self.protocol == "minatar" or self.torso in MINATAR_TORSOS
        if is_minatar(self.game):
            if not minatar_agent:
                raise UserError(f"{self.game} is a MinAtar game, and agent {self.preset!r} is built for Atari's 84x84 "
                                f"frames (torso {self.torso}); train it with a MinAtar agent: "
                                f"{', '.join(MINATAR_AGENTS)}")
            for key, wanted in (("protocol", "minatar"), ("history_frames", 1), ("action_repeat_frames", 1)):
                if getattr(self, key) != wanted:
                    raise UserError(f"{key}={getattr(self, key)!r}: a MinAtar game is played with {key}={wanted!r}")
            if self.torso not in MINATAR_TORSOS:
                raise UserError(f"torso {self.torso} reads 84x84 frames; a MinAtar game's 10x10 states need "
                                f"{' or '.join(MINATAR_TORSOS)}")
        elif minatar_agent:
            raise UserError(f"{self.game} is not a MinAtar game, and agent {self.preset!r} (protocol {self.protocol}, "
                            f"torso {self.torso}) is built for MinAtar's 10x10 states; give --game MinAtar/Breakout "
                            f"(or another: atari-dqn games), or an Atari agent")

    @property
    def frame_shape(self) -> tuple[int, ...]:
        """One frame of this run's game: (84, 84) for Atari, (channels, 10, 10) for MinAtar."""
        return frame_shape(self.game)

    def warnings(self) -> list[str]:
        """Combinations that run but are probably not what was meant, one line each."""
        found = []
        if self.noisy and max(self.epsilon_start, self.epsilon_end) > 0:
            found.append(f"noisy layers explore by their noise, yet epsilon stays at {self.epsilon_end} or more "
                         f"after learning starts (--set epsilon_start=0 epsilon_end=0 leaves it to the noise)")
        if self.replay == "prioritized" and self.priority_alpha == 0:
            found.append("prioritized replay with priority_alpha=0 draws uniformly, at the sum tree's cost")
        return found

    @property
    def target_update_period_updates(self) -> int:
        """The target period converted to gradient updates (10,000 agent steps = 2,500 updates)."""
        return max(1, self.target_update_period_steps * self.period_updates // self.update_period_steps)

    @property
    def pqn_minibatch_size(self) -> int:
        """PQN: transitions per minibatch (num_envs x pqn_rollout_steps / pqn_minibatches; 128 for purejaxql)."""
        return self.num_envs * self.pqn_rollout_steps // self.pqn_minibatches

    @property
    def run_steps(self) -> int:
        """The agent steps a run of this config ends at (`run_frames` in agent steps)."""
        return self.run_frames // self.action_repeat_frames

    @property
    def run_frames(self) -> int:
        """The frames a run of this config ends at: `total_frames` rounded up to whole vector steps,
        since the `num_envs` envs step together (`action_repeat_frames` each): 2,500 frames on 4 envs
        end at 2,512. The pqn loop stops only between rollouts: whole rollouts of `pqn_rollout_steps`
        vector steps."""
        return -(-self.total_frames // self.frames_per_round) * self.frames_per_round

    @property
    def frames_per_round(self) -> int:
        """The frames of the loop's smallest whole unit: one vector step of the envs (dqn), one rollout (pqn)."""
        steps = self.pqn_rollout_steps if self.algorithm == "pqn" else 1
        return self.num_envs * self.action_repeat_frames * steps

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> "Config":
        return dataclasses.replace(self, **changes)


FIELDS: dict[str, dataclasses.Field] = {f.name: f for f in dataclasses.fields(Config)}

def _check_value(f: dataclasses.Field, value: Any) -> None:
    meta = f.metadata
    kind = f.type if isinstance(f.type, str) else f.type.__name__
    expected = {"int": int, "float": (int, float), "bool": bool, "str": str}[kind]
    if not isinstance(value, expected) or (kind in ("int", "float") and isinstance(value, bool)):
        described = {"int": "a whole number (int)", "float": "a number", "bool": "true or false (bool)",
                     "str": "a string (str)"}[kind]
        raise UserError(f"{f.name}: expected {described}, got {value!r}")
    if meta.get("choices") and value not in meta["choices"]:
        raise UserError(f"{f.name}: {value!r} is not one of {', '.join(meta['choices'])}")
    lo, hi = meta.get("min"), meta.get("max")
    finite = kind != "float" or math.isfinite(value)
    if not finite or (lo is not None and value < lo) or (hi is not None and value > hi):
        bounds = f"[{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}]"
        raise UserError(f"{f.name}: {value!r} is out of range {bounds}")


def unknown_key_error(key: str) -> UserError:
    close = difflib.get_close_matches(key, FIELDS, n=3, cutoff=0.5)
    hint = f"did you mean {', '.join(close)}? " if close else ""
    return UserError(f"unknown setting {key!r}; {hint}valid keys: {', '.join(FIELDS)}")


def make_config(preset: str = "nature", overrides: dict[str, Any] | None = None) -> Config:
    """The preset's settings with `overrides` applied on top; validates everything."""
    if preset not in PRESETS:
        raise UserError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    overrides = overrides or {}
    if "preset" in overrides:
        raise UserError("the preset is chosen by name (--preset), not overridden")
    values = {**PRESETS[preset], "preset": preset, **overrides}
    for key in values:
        if key not in FIELDS:
            raise unknown_key_error(key)
    return Config(**values)


# config.json of a run says atari-dqn wrote it: these keys come first, then the settings. They make a
# directory a run directory (api.run_directory_kind); config_from_dict strips them again.
RUN_FORMAT = "atari-dqn-run-1"
RUN_MARKER_KEYS = ("format", "atari_dqn_version", "num_actions")


def save_config(config: Config, path: Path, *, num_actions: int | None = None) -> None:
    """Write a run's config.json: the marker (format, the atari-dqn version, the game's action count
    when given), then every setting."""
    from atari_dqn import __version__
    from atari_dqn.files import write_text

    marker: dict[str, Any] = {"format": RUN_FORMAT, "atari_dqn_version": __version__}
    if num_actions is not None:
        marker["num_actions"] = int(num_actions)
    write_text(path, json.dumps({**marker, **config.to_dict()}, indent=2) + "\n")


def _from_version_0_1(data: dict[str, Any]) -> dict[str, Any] | None:
    """A config saved by atari-dqn 0.1.0, read for what a saved model needs (playing it); None if not one.

    0.1.0 decayed epsilon over `epsilon_decay_frames` counted from frame 0 and pressed FIRE at every
    reset; its `total_frames` defaulted to 50M. Playing its model needs only the game, the protocol
    and the evaluation settings, so the schedule is translated as closely as the new one allows.
    """
    if "epsilon_decay_frames" not in data or "epsilon_decay_after_replay_start_steps" in data:
        return None
    new = {k: v for k, v in data.items() if k != "epsilon_decay_frames"}
    frames, repeat = data["epsilon_decay_frames"], data.get("action_repeat_frames", 4)
    start = data.get("replay_start_steps", 50_000)
    if isinstance(frames, int) and isinstance(repeat, int) and isinstance(start, int):
        new["epsilon_decay_after_replay_start_steps"] = max(1, frames // max(repeat, 1) - start)
    new.setdefault("fire_reset", True)
    return new


def config_from_dict(data: dict[str, Any], *, older_versions: bool = False) -> Config:
    """Rebuild a Config from its saved dict, refusing keys this version does not know (the marker of
    a run's config.json, see `save_config`, is read past; config.json of earlier versions has none).

    With `older_versions`, a config saved by atari-dqn 0.1.0 is translated (for playing its model;
    a training run of 0.1.0 cannot be resumed by this version, since its schedule differs).
    """
    if not isinstance(data, dict):
        raise UserError("the saved config is not a mapping")
    if "format" in data:  # a run's config.json: the marker goes, the settings stay
        if data["format"] != RUN_FORMAT:
            raise UserError(f"the saved config has format {data['format']!r}, not {RUN_FORMAT!r}: another "
                            f"program's, or a newer atari-dqn's")
        data = {k: v for k, v in data.items() if k not in RUN_MARKER_KEYS}
    old = _from_version_0_1(data)
    if old is not None:
        if not older_versions:
            raise UserError("this run was made by atari-dqn 0.1.0, whose epsilon schedule and resets differ; "
                            "its model can be evaluated and exported, but resume it with atari-dqn 0.1.0")
        data = old
    for key in data:
        if key not in FIELDS:
            raise UserError(f"the saved config has a setting this version does not know: {key!r}")
    return Config(**data)


def load_config(path: Path) -> Config:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"cannot read config {path}: {e}") from None
    return config_from_dict(data)
