"""The agents: each preset's settings, as changes to the Nature DQN defaults of `config.Config`,
and the line `atari-dqn agents` prints for each.

This module is data only and imports nothing of the package; `atari_dqn.config` imports it (and
re-exports every name here), builds a `Config` from a preset (`make_config`) and checks the values.
A preset names each setting by its `Config` field; `make_config` refuses a name that is not one.
"""

from __future__ import annotations

from typing import Any

# What the `report` preset follows: a student report, not a paper (docs/deviations.md lists its choices).
REPORT_TITLE = ("Playing ATARI with Reinforcement Learning: Comprehensive Analysis and Implementation of a "
                "Pioneering Research Paper in Deep Reinforcement Learning")


# Each agent's settings, as changes to the Nature table (Mnih et al. 2015, Extended Data Table 1).
# The successors follow their papers' Atari settings, each paper named beside its preset;
# docs/deviations.md lists every departure, and the report preset's choices.
def _ADAM(learning_rate: float, epsilon: float = 0.01 / 32) -> dict[str, Any]:  # noqa: N802
    return {"optimizer": "adam", "learning_rate": learning_rate, "adam_epsilon": epsilon, "loss_reduction": "mean"}


_TUNED_DOUBLE = {"target_update_period_steps": 30_000, "epsilon_end": 0.01, "eval_epsilon": 0.001}
PRESETS: dict[str, dict[str, Any]] = {
    "nature": {},
    "report": {
        "batch_size": 64,
        "rmsprop_squared_gradient_momentum": 0.99,
        "rmsprop_min_squared_gradient": 1e-8,
        "rmsprop_centered": False,
        "epsilon_schedule": "exponential",
        "eval_episodes": 10,
        "eval_epsilon": 0.01,
    },
    # van Hasselt et al. 2016, the tuned Double DQN of its section "Robustness to Human starts":
    # target copied every 30,000 frames (agent steps, as Nature's 10,000), epsilon 0.01 (eval
    # 0.001), and "a single shared bias for all action values in the top layer of the network".
    # The dueling and prioritized papers build on tuned Double DQN but do not name the shared bias.
    "double": {"double": True, **_TUNED_DOUBLE, "shared_action_bias": True},
    # Wang et al. 2016, "Duel Clip": on tuned Double DQN, a lower learning rate, gradients clipped to 10.
    "dueling": {"dueling": True, "double": True, **_TUNED_DOUBLE, "learning_rate": 0.0000625, "max_grad_norm": 10.0},
    # Schaul et al. 2016, proportional variant: on tuned Double DQN, the learning rate divided by 4.
    "prioritized": {"replay": "prioritized", "double": True, **_TUNED_DOUBLE, "learning_rate": 0.00025 / 4,
                    "priority_alpha": 0.6, "priority_beta_start": 0.4},
    # Fortunato et al. 2018, NoisyNet-DQN: Nature DQN with noisy layers in place of epsilon-greedy.
    "noisy": {"noisy": True, "noisy_sigma0": 0.5, "epsilon_start": 0.0, "epsilon_end": 0.0, "eval_epsilon": 0.0},
    # Vieillard et al. 2020, M-DQN on Dopamine's DQN (Adam, 20K-step start, 8K-step target period)
    # and Dopamine's Atari setup: sticky actions 0.25, no life-loss terminal, no no-op starts,
    # episodes cut at 27,000 agent steps (the default max_episode_frames of 108,000 frames).
    "mdqn": {"protocol": "sticky", "noop_max_steps": 0, "munchausen": True, "munchausen_tau": 0.03, "munchausen_alpha": 0.9, "munchausen_clip": -1.0,
             "optimizer": "adam", "learning_rate": 0.00005, "adam_epsilon": 0.01 / 32,
             "replay_start_steps": 20_000, "target_update_period_steps": 8_000, "epsilon_end": 0.01,
             "epsilon_decay_after_replay_start_steps": 250_000, "eval_epsilon": 0.001, "loss_reduction": "mean"},
    # The distributional agents, on Nature DQN's schedule with DQN Zoo's epsilons (0.01, eval 0.001)
    # and the papers' Adam; their losses are averaged over the minibatch, as Adam's 0.01/32 assumes.
    # Bellemare et al. 2017: 51 atoms on [-10, 10].
    "c51": {"distribution": "c51", "c51_atoms": 51, "c51_v_min": -10.0, "c51_v_max": 10.0, **_ADAM(0.00025),
            "epsilon_end": 0.01, "eval_epsilon": 0.001},
    # Dabney et al. 2018a: 200 quantiles, kappa 1.
    "qrdqn": {"distribution": "qr", "qr_quantiles": 200, "quantile_kappa": 1.0, **_ADAM(0.00005),
              "epsilon_end": 0.01, "eval_epsilon": 0.001},
    # Dabney et al. 2018b: N = N' = 64, K = 32, 64 cosines, kappa 1.
    "iqn": {"distribution": "iqn", "iqn_tau_samples": 64, "iqn_target_tau_samples": 64, "iqn_acting_tau_samples": 32,
            "iqn_embedding_dim": 64, "quantile_kappa": 1.0, **_ADAM(0.00005), "epsilon_end": 0.01,
            "eval_epsilon": 0.001},
    # Hessel et al. 2018, Table 1: all six on one agent; 80K frames before learning, target every
    # 32K frames, no epsilon (noisy layers explore), eval epsilon 0.001 as in its evaluation.
    "rainbow": {"double": True, "replay": "prioritized", "priority_alpha": 0.5, "priority_beta_start": 0.4,
                "dueling": True, "n_step": 3, "noisy": True, "noisy_sigma0": 0.5, "distribution": "c51",
                "c51_atoms": 51, "c51_v_min": -10.0, "c51_v_max": 10.0, **_ADAM(0.0000625, 1.5e-4),
                "replay_start_steps": 20_000, "target_update_period_steps": 8_000,
                "epsilon_start": 0.0, "epsilon_end": 0.0, "eval_epsilon": 0.001},
    # Dopamine's rainbow.gin: n-step + prioritized (priority sqrt(loss), weights 1/sqrt(P): alpha
    # 0.5 and a fixed beta of 0.5) + C51 only, on Dopamine's schedule and the sticky protocol.
    "dopamine-rainbow": {"protocol": "sticky", "replay": "prioritized", "priority_alpha": 0.5,
                         "priority_beta_start": 0.5, "priority_beta_end": 0.5, "n_step": 3, "distribution": "c51",
                         "c51_atoms": 51, "c51_v_min": -10.0, "c51_v_max": 10.0, **_ADAM(0.0000625, 1.5e-4),
                         "replay_start_steps": 20_000, "target_update_period_steps": 8_000, "epsilon_end": 0.01,
                         "epsilon_decay_after_replay_start_steps": 250_000, "eval_epsilon": 0.001},
    # van Hasselt et al. 2019, Data-Efficient Rainbow, as Kaixhin/Rainbow runs it (the paper's
    # settings): one env, one update per agent step, 20-step
    # returns, the small network, on the Atari 100k protocol, evaluated greedily on the mean weights.
    "der": {"protocol": "atari100k", "total_frames": 400_000, "num_envs": 1, "double": True, "dueling": True,
            "noisy": True, "noisy_sigma0": 0.1, "noisy_eval": "mean", "distribution": "c51", "c51_atoms": 51,
            "c51_v_min": -10.0, "c51_v_max": 10.0, "n_step": 20, "replay": "prioritized", "priority_alpha": 0.5,
            "priority_beta_start": 0.4, "replay_capacity_steps": 100_000, "replay_start_steps": 1_600,
            "update_period_steps": 1, "target_update_period_steps": 2_000, **_ADAM(0.0001, 1.5e-4),
            "max_grad_norm": 10.0, "torso": "data-efficient", "hidden_units": 256, "epsilon_start": 0.0,
            "epsilon_end": 0.0, "eval_epsilon": 0.0, "eval_episodes": 100, "checkpoint_period_frames": 100_000},
}


# MinAtar (Young & Tian 2019): a frame is an agent step (no action repeat), no frame stack, no
# no-op starts, no time limit of ours; MinAtar's own sticky actions (0.1) and ramping.
_MINATAR = {"game": "minatar/breakout", "protocol": "minatar", "action_repeat_frames": 1, "history_frames": 1,
            "noop_max_steps": 0, "max_episode_frames": 0, "num_envs": 1, "precision": "fp32",
            "replay_capacity_steps": 100_000, "checkpoint_period_frames": 250_000, "eval_period_frames": 500_000}
# Obando-Ceron & Castro 2021 ("Revisiting Rainbow"), as Dopamine's MinAtar configs run it: 10M
# frames, 1,000 random steps first, an update every 4 steps, the target every 1,000 steps, Dopamine's
# epsilon (0.01 after 250K steps, eval 0.001), one padded conv into the output layer; C51's
# support +-100 and Dopamine's prioritized replay (alpha 0.5, fixed beta 0.5) for the switches.
_REVISITING = {**_MINATAR, "total_frames": 10_000_000, "replay_start_steps": 1_000, "update_period_steps": 4,
               "target_update_period_steps": 1_000, "epsilon_end": 0.01,
               "epsilon_decay_after_replay_start_steps": 250_000, "eval_epsilon": 0.001, "torso": "minatar-same",
               "hidden_units": 0, "c51_atoms": 51, "c51_v_min": -100.0, "c51_v_max": 100.0,
               "priority_alpha": 0.5, "priority_beta_start": 0.5, "priority_beta_end": 0.5}
MINATAR_PRESETS: dict[str, dict[str, Any]] = {
    # Young & Tian 2019's DQN: conv 16 3x3 (unpadded) -> 128 -> actions; torch's centered RMSProp
    # (lr 2.5e-4, decay 0.95, epsilon 0.01 outside the root); Huber loss averaged over 32; replay
    # 100K from 5K frames; an update every frame; target every 1,000 updates; epsilon 1 -> 0.1
    # over 100K frames; 5M frames.
    "minatar-dqn": {**_MINATAR, "total_frames": 5_000_000, "replay_start_steps": 5_000, "update_period_steps": 1,
                    "target_update_period_steps": 1_000, "learning_rate": 0.00025,
                    "rmsprop_gradient_momentum": 0.95, "rmsprop_squared_gradient_momentum": 0.95,
                    "rmsprop_min_squared_gradient": 0.01, "rmsprop_epsilon_outside": True,
                    "loss_reduction": "mean", "torso": "minatar", "hidden_units": 128, "epsilon_end": 0.1,
                    "epsilon_decay_after_replay_start_steps": 100_000, "eval_epsilon": 0.01},
    # Revisiting Rainbow's DQN: Adam lr 2.5e-4 (epsilon 3.125e-4), the squared TD error; each
    # Rainbow component is one --set on it (double, dueling, replay=prioritized, n_step=3,
    # noisy with epsilon 0, distribution=c51).
    "revisiting-dqn": {**_REVISITING, **_ADAM(0.00025, 3.125e-4), "td_loss": "mse"},
    # Revisiting Rainbow's Rainbow: all six components, Adam lr 1e-4; noisy layers explore
    # (epsilon 0, as Dopamine's full Rainbow with noisy layers).
    "revisiting-rainbow": {**_REVISITING, **_ADAM(0.0001, 3.125e-4), "double": True, "dueling": True,
                           "replay": "prioritized", "n_step": 3, "noisy": True, "noisy_sigma0": 0.5,
                           "distribution": "c51", "epsilon_start": 0.0, "epsilon_end": 0.0, "eval_epsilon": 0.0},
    # Revisiting Rainbow's QR-DQN and IQN, Adam lr 1e-4, with Dopamine's agents' 3-step returns
    # (and, for QR-DQN, its prioritized replay): QR-DQN 200 quantiles, kappa 1; IQN N = N' = K = 32,
    # 64 cosines, kappa 1.
    "revisiting-qrdqn": {**_REVISITING, **_ADAM(0.0001, 3.125e-4), "distribution": "qr", "qr_quantiles": 200,
                         "quantile_kappa": 1.0, "n_step": 3, "replay": "prioritized"},
    "revisiting-iqn": {**_REVISITING, **_ADAM(0.0001, 3.125e-4), "distribution": "iqn", "n_step": 3,
                       "iqn_tau_samples": 32,
                       "iqn_target_tau_samples": 32, "iqn_acting_tau_samples": 32, "iqn_embedding_dim": 64,
                       "quantile_kappa": 1.0},
}
PRESETS.update(MINATAR_PRESETS)
MINATAR_AGENTS = tuple(MINATAR_PRESETS)

# Gallici et al. 2024, PQN, in purejaxql's settings (config/alg/pqn_atari.yaml, pqn_minatar.yaml):
# 128 envs x 32-step rollouts, 2 epochs x 32 minibatches, RAdam, gradient norm 10, Q(lambda 0.65),
# LayerNorm over the channels after each conv and over the hidden layer, epsilon decayed over the
# first 10% of the run. Atari: its envpool settings as the `pqn` protocol (no sticky actions, a lost
# life a terminal, FIRE at reset, 30 no-ops, 108K-frame episodes), 200M frames, lr 2.5e-4 constant,
# epsilon to 0.001, greedy evaluation. MinAtar: 10M frames, lr 5e-4 decayed to 0, epsilon to 0.05,
# conv 16 3x3 (padded, as flax's default) -> LN -> 128 -> LN, on MinAtar's own published settings.
_PQN = {"algorithm": "pqn", "num_envs": 128, "pqn_rollout_steps": 32, "pqn_epochs": 2, "pqn_minibatches": 32,
        "q_lambda": 0.65, "optimizer": "radam", "adam_epsilon": 1e-8, "loss_reduction": "mean", "max_grad_norm": 10.0,
        "layer_norm": "channels", "epsilon_start": 1.0, "epsilon_decay_fraction": 0.1, "periodic_eval_episodes": 8}
PQN_PRESETS: dict[str, dict[str, Any]] = {
    "pqn": {**_PQN, "protocol": "pqn", "fire_reset": True, "learning_rate": 0.00025, "epsilon_end": 0.001,
            "eval_epsilon": 0.0, "eval_period_frames": 2_000_000},
    "pqn-minatar": {**_MINATAR, **_PQN, "total_frames": 10_000_000, "learning_rate": 0.0005,
                    "learning_rate_schedule": "linear", "epsilon_end": 0.05, "eval_epsilon": 0.0,
                    "torso": "minatar-same", "hidden_units": 128},
}
PRESETS.update(PQN_PRESETS)
MINATAR_AGENTS = (*MINATAR_AGENTS, "pqn-minatar")

# One line per agent for `atari-dqn agents`: its paper and what differs from `nature`.
AGENT_SUMMARIES: dict[str, str] = {
    "nature": "Mnih et al. 2015, Nature DQN as published (the defaults)",
    "report": "the DemonAttack student report: batch 64, plain RMSProp, exponential epsilon decay",
    "double": "van Hasselt et al. 2016, tuned Double DQN: online argmax for the target, 30K-step target "
              "period, epsilon 0.01 (eval 0.001), one output bias shared by all actions",
    "dueling": "Wang et al. 2016, dueling head on tuned Double DQN, lr 6.25e-5, gradient norm clipped to 10",
    "prioritized": "Schaul et al. 2016, proportional prioritized replay (alpha 0.6, beta 0.4 to 1) on tuned "
                   "Double DQN, lr 6.25e-5",
    "noisy": "Fortunato et al. 2018, NoisyNet-DQN: noisy head layers (sigma0 0.5) instead of epsilon-greedy",
    "mdqn": "Vieillard et al. 2020, Munchausen DQN (tau 0.03, alpha 0.9, clip -1) with Adam lr 5e-5 on "
            "Dopamine's DQN settings, sticky actions, no no-op starts",
    "c51": "Bellemare et al. 2017, C51: a categorical return distribution on 51 atoms in [-10, 10], "
           "cross-entropy loss, Adam lr 2.5e-4, epsilon 0.01 (eval 0.001)",
    "qrdqn": "Dabney et al. 2018, QR-DQN: 200 return quantiles, quantile Huber loss, Adam lr 5e-5, "
             "epsilon 0.01 (eval 0.001)",
    "iqn": "Dabney et al. 2018, IQN: quantiles at sampled fractions (N = N' = 64, K = 32), Adam lr 5e-5, "
           "epsilon 0.01 (eval 0.001)",
    "rainbow": "Hessel et al. 2018, Rainbow: double, prioritized, dueling, 3-step, noisy, C51; Adam lr 6.25e-5; "
               "learning after 80K frames, target every 32K frames",
    "dopamine-rainbow": "Dopamine's Rainbow: 3-step, prioritized, C51 only, Adam lr 6.25e-5, epsilon 0.01 "
                        "over 1M frames, sticky actions",
    "der": "van Hasselt et al. 2019, Data-Efficient Rainbow for Atari 100k: one update per agent step, 20-step "
           "returns, a small network, 400K frames, 100 greedy evaluation episodes",
    "minatar-dqn": "MinAtar: Young & Tian 2019's DQN (conv 16 3x3 -> 128, torch's centered RMSProp, an update "
                   "every frame, 5M frames)",
    "revisiting-dqn": "MinAtar: Obando-Ceron & Castro 2021's DQN (one padded conv into the output, Adam, squared "
                      "loss, 10M frames); each Rainbow component is a --set on it",
    "revisiting-rainbow": "MinAtar: Obando-Ceron & Castro 2021's Rainbow (double, dueling, prioritized, 3-step, "
                          "noisy, C51 on +-100), Adam lr 1e-4",
    "revisiting-qrdqn": "MinAtar: Obando-Ceron & Castro 2021's QR-DQN (200 quantiles, 3-step, prioritized), Adam lr 1e-4",
    "revisiting-iqn": "MinAtar: Obando-Ceron & Castro 2021's IQN (N = N' = K = 32, 3-step), Adam lr 1e-4",
    "pqn": "Gallici et al. 2024, PQN as purejaxql runs it: no replay memory, no target network; 128 envs x "
           "32-step rollouts, Q(lambda 0.65) targets, 2 epochs x 32 minibatches, RAdam lr 2.5e-4, LayerNorm",
    "pqn-minatar": "MinAtar: Gallici et al. 2024's PQN in purejaxql's MinAtar settings (128 x 32, lr 5e-4 "
                   "decayed to 0, epsilon to 0.05, conv 16 -> LN -> 128 -> LN, 10M frames)",
}
