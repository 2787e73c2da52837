"""The DQN agent: act epsilon-greedily, learn from a minibatch, copy the target network.

The update of Mnih et al. 2015, Algorithm 1:

    y = r + gamma^n * max_a' Q_target(s', a')      (y = r at a terminal: its discount is 0)
    loss = sum over the minibatch of Huber(y - Q(s, a))
    one DeepMind RMSProp step on the online network

The Huber loss is the paper's clipping of the TD error to [-1, 1]: its gradient is the clipped
error. It is summed, not averaged, over the minibatch, as DeepMind's released code did.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from atari_dqn.config import Config
from atari_dqn.networks import QNetwork, use_bf16
from atari_dqn.optimizers import DeepMindRMSprop
from atari_dqn.replay import Batch


@torch.no_grad()
def epsilon_greedy(network: QNetwork, observations: np.ndarray, epsilon: float, rng: np.random.Generator,
                   device: torch.device) -> np.ndarray:
    """A random action with probability epsilon, else the greedy one; all K envs in one forward pass.

    The forward pass is skipped when every env explores (the random start of training).
    """
    count = len(observations)
    explore = rng.random(count) < epsilon
    actions = rng.integers(0, network.num_actions, size=count)
    if not explore.all():
        greedy = network(torch.as_tensor(observations, device=device)).argmax(dim=1).cpu().numpy()
        actions = np.where(explore, actions, greedy)
    return actions


class Agent:
    """Online and target Q-networks, the optimizer, and the exploration RNG."""

    def __init__(self, num_actions: int, config: Config, device: torch.device) -> None:
        self.num_actions = num_actions
        self.device = device
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.online = QNetwork(num_actions, config.history_frames,
                                   bf16=use_bf16(config.precision, device)).to(device)
        self.target = copy.deepcopy(self.online).requires_grad_(False)
        self.optimizer = DeepMindRMSprop(
            self.online.parameters(), lr=config.learning_rate,
            gradient_momentum=config.rmsprop_gradient_momentum,
            squared_gradient_momentum=config.rmsprop_squared_gradient_momentum,
            min_squared_gradient=config.rmsprop_min_squared_gradient, centered=config.rmsprop_centered)
        self._optimizer_settings = [{k: v for k, v in group.items() if k != "params"}
                                    for group in self.optimizer.param_groups]
        self.rng = np.random.default_rng([config.seed, 1])

    # ----------------------------------------------------------------- acting
    def act(self, observations: np.ndarray, epsilon: float) -> np.ndarray:
        """One epsilon-greedy action per observation (K, history, 84, 84), in one forward pass."""
        return epsilon_greedy(self.online, observations, epsilon, self.rng, self.device)

    # ----------------------------------------------------------------- learning
    def learn(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """One gradient step on `batch`; returns (loss, mean Q of the taken actions), unsynced."""
        to = lambda a: torch.as_tensor(a, device=self.device)  # noqa: E731
        states, next_states = to(batch.states), to(batch.next_states)
        actions, returns, discounts = to(batch.actions), to(batch.returns), to(batch.discounts)

        q_taken = self.online(states).gather(1, actions[:, None]).squeeze(1)
        with torch.no_grad():
            next_value = self.target(next_states).max(dim=1).values
            targets = returns + discounts * next_value
        loss = F.huber_loss(q_taken, targets, reduction="sum", delta=1.0)

        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return loss.detach(), q_taken.detach().mean()

    def sync_target(self) -> None:
        """Copy the online weights into the target network."""
        self.target.load_state_dict(self.online.state_dict())

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        return {
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))  # never share tensors
        # torch checks neither the shapes of the optimizer's state nor its settings: a wrong one
        # would fail (or silently change the update) only later, inside the loop.
        for group, saved in zip(self.optimizer.param_groups, self._optimizer_settings):
            if {key: group[key] for key in saved} != saved:
                raise ValueError("the optimizer settings in the checkpoint differ from the run's config")
            for p in group["params"]:
                if self.optimizer.state[p] and set(self.optimizer.state[p]) != self.optimizer.STATE_KEYS:
                    raise ValueError(f"optimizer state holds {sorted(self.optimizer.state[p])}")
                for name, value in self.optimizer.state[p].items():
                    if not isinstance(value, torch.Tensor) or value.shape != p.shape:
                        raise ValueError(f"optimizer state {name} does not fit its parameter")
        self.rng.bit_generator.state = state["rng"]
