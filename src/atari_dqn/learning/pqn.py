"""PQN's learner (Gallici et al. 2024): Q(lambda) targets over a rollout, and minibatch updates on it.

No replay memory and no target network. The loop (`runs/rollouts.py`) lets N envs act
epsilon-greedily for T steps with the online network, keeping max_a Q(s, a) of every state it
acted from, then computes each transition's target once, backwards through the rollout:

    G_t = r_t + gamma (1 - d_t) [lambda G_{t+1} + (1 - lambda) max_a Q(s_{t+1}, a)]
    G_{T-1} = r_{T-1} + gamma (1 - d_{T-1}) max_a Q(s_T, a)

with d_t = 1 at a terminal (a lost life too, under a protocol that counts it). Where an episode
ends at step t without a terminal (a time limit: a truncation), its next row in the rollout
belongs to the next episode, so the lambda-term is cut there as well and the target bootstraps
from the truncated episode's own final state: G_t = r_t + gamma max_a Q(s_final, a). The next
episode's first state is never a "next state" of anything, so no transition across a reset is
trained on. The targets stay fixed for all `pqn_epochs` passes; each pass splits the rollout into
`pqn_minibatches` random minibatches, and each minibatch is one step of the optimizer on
0.5 * mean (Q(s, a) - G)^2, its gradient clipped to `max_grad_norm`.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch

from atari_dqn.config import Config
from atari_dqn.learning.networks import QNetwork, build_network
from atari_dqn.learning.optimizers import check_state, make_optimizer
from atari_dqn.streams import EXPLORATION_STREAM, MINIBATCH_STREAM


def rollout_bytes(config: Config) -> int:
    """What one rollout holds in memory: every state it acted from as its whole stack of uint8 frames
    (116 MB for purejaxql's 128 x 32 Atari rollout; the stacks overlap, but a rollout is thrown
    away after its update, so they are not stored once as the replay memory stores its frames), and
    per transition the action, reward, flags, max Q and target."""
    transitions = config.num_envs * config.pqn_rollout_steps
    state = config.history_frames * int(np.prod(config.frame_shape))
    return transitions * (state + 8 + 4 + 2 + 4 + 4 + 4)


@torch.no_grad()
def q_lambda_targets(rewards: torch.Tensor, terminals: torch.Tensor, ends: torch.Tensor,
                     next_max_q: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    """The Q(lambda) targets G (T, N) of the module docstring, for a rollout of T steps of N envs.

    `rewards` r_t (the learning rewards); `terminals` d_t, whether step t ended the value chain;
    `ends` whether the env's episode ended at step t (terminal or truncated: the next row is another
    episode's); `next_max_q` max_a Q(s_{t+1}, a) of the state that step t led to (at a truncation,
    the episode's final state; at the last step, the state the next rollout starts from)."""
    steps = len(rewards)
    targets = torch.empty_like(rewards)
    keep = 1.0 - terminals.to(rewards.dtype)
    for t in reversed(range(steps)):
        bootstrap = next_max_q[t]
        if t < steps - 1:
            blended = lam * targets[t + 1] + (1.0 - lam) * next_max_q[t]
            bootstrap = torch.where(ends[t], next_max_q[t], blended)
        targets[t] = rewards[t] + gamma * keep[t] * bootstrap
    return targets


def learning_rate_at(config: Config, updates: int, total_updates: int) -> float:
    """The learning rate of update `updates` (0-based) of `total_updates`: constant, or linear to 0."""
    if config.learning_rate_schedule == "constant":
        return config.learning_rate
    return config.learning_rate * max(0.0, 1.0 - updates / max(1, total_updates))


class PQNLearner:
    """The online network, its optimizer and the learner's random generators; no target network."""

    def __init__(self, num_actions: int, config: Config, device: torch.device) -> None:
        self.num_actions = num_actions
        self.config = config
        self.device = device
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.online: QNetwork = build_network(config, num_actions, device)
        self.optimizer = make_optimizer(self.online.parameters(), config)
        self.rng = np.random.default_rng([config.seed, EXPLORATION_STREAM])  # epsilon draws, random actions
        self.minibatch_rng = np.random.default_rng([config.seed, MINIBATCH_STREAM])  # each epoch's split

    @torch.no_grad()
    def act(self, observations: np.ndarray, epsilon: float) -> tuple[np.ndarray, torch.Tensor]:
        """Epsilon-greedy actions for the N envs, and max_a Q(s, a) of each state (N,), from one
        forward pass (always made: the targets need the values even while every action is random)."""
        q = self.online(torch.as_tensor(observations, device=self.device))
        count = len(observations)
        explore = self.rng.random(count) < epsilon
        random_actions = self.rng.integers(0, self.num_actions, size=count)
        greedy = q.argmax(dim=1).cpu().numpy()
        return np.where(explore, random_actions, greedy), q.max(dim=1).values

    @torch.no_grad()
    def max_q(self, observations: np.ndarray) -> torch.Tensor:
        """max_a Q(s, a) (B,) of `observations`."""
        return self.online(torch.as_tensor(observations, device=self.device)).max(dim=1).values

    def epoch_minibatches(self, transitions: int) -> list[np.ndarray]:
        """One pass: the rollout's `transitions` indices in a random order, split into equal minibatches."""
        return np.split(self.minibatch_rng.permutation(transitions), self.config.pqn_minibatches)

    def learn(self, states: torch.Tensor, actions: torch.Tensor, targets: torch.Tensor,
              learning_rate: float) -> tuple[torch.Tensor, torch.Tensor]:
        """One optimizer step on a minibatch; returns its loss and mean Q(s, a), unsynced."""
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate
        q = self.online(states).gather(1, actions[:, None]).squeeze(1)
        loss = 0.5 * (q - targets).pow(2).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(self.online.parameters(), self.config.max_grad_norm)
        self.optimizer.step()
        return loss.detach(), q.detach().mean()

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """In the layout of `Agent.state_dict`, so checkpoints of both loops are read alike: PQN has no
        target network (an empty mapping) and no noise generator."""
        return {"online": self.online.state_dict(), "target": {}, "optimizer": self.optimizer.state_dict(),
                "rng": self.rng.bit_generator.state, "minibatch_rng": self.minibatch_rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.online.load_state_dict(state["online"])
        if state.get("target"):
            raise ValueError("the checkpoint has a target network: it is a DQN run's, not a PQN run's")
        ours = [{k: v for k, v in group.items() if k not in ("params", "lr")} for group in self.optimizer.param_groups]
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        for group, settings in zip(self.optimizer.param_groups, ours):
            if {key: group.get(key) for key in settings} != settings:
                raise ValueError("the optimizer settings in the checkpoint differ from the run's config")
        check_state(self.optimizer)
        self.rng.bit_generator.state = state["rng"]
        self.minibatch_rng.bit_generator.state = state["minibatch_rng"]
