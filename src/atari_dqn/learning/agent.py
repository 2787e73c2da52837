"""The DQN agent and its successors: act, learn from a minibatch, copy the target network.

The update of Mnih et al. 2015, Algorithm 1, with the successors as switches of the config:

    a* = argmax_a' Q_target(s', a')                 double: argmax_a' Q_online(s', a')
    y  = r + gamma^n * Z_target(s', a*)             (y = r at a terminal: its discount is 0)
         munchausen: r + alpha * clip(tau log pi(a|s), l0, 0)
                       + gamma * sum_a' pi(a'|s') (Q_target(s', a') - tau log pi(a'|s')),
                     pi = softmax(Q_target / tau)                      (Vieillard et al. 2020)
    loss = sum (or mean) over the minibatch of w_i * L(Z(s_i, a_i), y_i)  (w = 1 unless prioritized)
    one optimizer step on the online network (its gradient clipped when max_grad_norm > 0)

Z is what the value head (`values.py`) makes of the network's outputs: one Q (L the Huber loss,
the paper's clipping of the TD error to [-1, 1]), C51's atoms (y projected onto them, L the
cross-entropy), or quantiles (QR-DQN, IQN: L the quantile Huber loss); Q is Z's mean. The
network (plain or dueling head, noisy or not) comes from `networks.build_network`, the sampling
(and so the weights w) from the replay memory's sampler, n from the memory's returns. Nature's
loss is summed over the minibatch, as DeepMind's released code did; the Adam agents' papers
average it (`loss_reduction`).

On a CUDA device the minibatch is staged (`staging.py`) into tensors that keep their addresses,
and after `GRAPH_WARMUP_UPDATES` ordinary updates the whole update (forward, backward, optimizer
step) is captured once as a CUDA graph and replayed from then on: one launch per update and no
host sync (`cuda_graphs`; a noisy network or IQN draws random numbers in its update and runs
eagerly). Every update, warm-up and captured, is a real one: the same numbers as eager mode.
"""

from __future__ import annotations

import copy
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from atari_dqn.config import Config
from atari_dqn.learning.networks import QNetwork, build_network
from atari_dqn.learning.noisy import same_noisy_weights
from atari_dqn.learning.optimizers import ADDED_GROUP_KEYS, IMPLEMENTATION_KEYS, check_state, make_optimizer
from atari_dqn.learning.replay import Batch
from atari_dqn.learning.staging import MinibatchStage
from atari_dqn.learning.values import ValueHead
from atari_dqn.streams import EXPLORATION_STREAM, TRAINING_NOISE_OFFSET

# Eager updates on the staged tensors before the update is captured as a CUDA graph (they warm up
# the kernels and the allocator, as torch's graph capture asks).
GRAPH_WARMUP_UPDATES = 3


@torch.no_grad()
def epsilon_greedy(network: QNetwork, observations: np.ndarray, epsilon: float, rng: np.random.Generator,
                   device: torch.device, generator: torch.Generator | None = None) -> np.ndarray:
    """A random action with probability epsilon, else the greedy one; all K envs in one forward pass.

    A noisy network draws fresh noise (from `generator`) for each call: one sample for the K envs.
    IQN draws its K acting taus so too. The forward pass is skipped when every env explores (the
    random start of training).
    """
    explore, actions = exploration(network, len(observations), epsilon, rng, generator)
    if not explore.all():
        greedy = network(torch.as_tensor(observations, device=device)).argmax(dim=1).cpu().numpy()
        actions = np.where(explore, actions, greedy)
    return actions


def exploration(network: QNetwork, count: int, epsilon: float, rng: np.random.Generator,
                generator: torch.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The random part of `epsilon_greedy`, in its order: which of `count` envs explore, their random
    actions, and the network's fresh acting noise (noisy layers, IQN's taus) for the greedy ones."""
    explore = rng.random(count) < epsilon
    actions = rng.integers(0, network.num_actions, size=count)
    if network.stochastic:
        network.resample(generator)
    return explore, actions


def take(outputs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Each row's outputs (B, A, M) at its action (B,): (B, M)."""
    return outputs[torch.arange(len(actions), device=actions.device), actions]


def captures_update(config: Config, network: QNetwork, device: torch.device | str) -> bool:
    """Whether the update is replayed as a CUDA graph: on a CUDA device, with `cuda_graphs`, for a
    network whose update draws no random numbers (no noisy layers, no IQN fractions)."""
    return (torch.device(device).type == "cuda" and config.cuda_graphs and not network.noisy
            and network.tau_embedding is None)


class Learned(NamedTuple):
    """What one update reports, as tensors on the agent's device (nothing synced)."""

    loss: torch.Tensor  # the minibatch's (weighted) loss, summed over it
    mean_q: torch.Tensor  # mean Q of the taken actions
    priorities: torch.Tensor  # (B,) each sample's new priority (|y - Q(s, a)|, or its distributional loss)


class Draws(NamedTuple):
    """The random numbers of one update other than the noisy layers' noise: IQN's fractions, (B, N),
    (B, N') and (B, K), each None where the value head (or the target rule) uses none."""

    taus: torch.Tensor | None
    target_taus: torch.Tensor | None
    acting_taus: torch.Tensor | None


class Agent:
    """Online and target Q-networks, the optimizer, and the agent's own random generators."""

    def __init__(self, num_actions: int, config: Config, device: torch.device, *,
                 staged: bool | None = None) -> None:
        """`staged`: copy each minibatch into fixed tensors (default: on a CUDA device, where the update is
        also captured as a CUDA graph when `config.cuda_graphs` allows); on the CPU it is for tests."""
        self.num_actions = num_actions
        self.device = device
        self.config = config
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.online = build_network(config, num_actions, device)
        self.target = copy.deepcopy(self.online).requires_grad_(False)
        self.optimizer = make_optimizer(self.online.parameters(), config)
        self._optimizer_settings = [{k: v for k, v in group.items() if k != "params"}
                                    for group in self.optimizer.param_groups]
        self.rng = np.random.default_rng([config.seed, EXPLORATION_STREAM])
        self.generator = torch.Generator(device=device).manual_seed(config.seed + TRAINING_NOISE_OFFSET)
        self.staged = device.type == "cuda" if staged is None else staged
        self.capture = self.staged and captures_update(config, self.online, device)
        self._stage: MinibatchStage | None = None
        self._graph: Any = None  # torch.cuda.CUDAGraph, once captured
        self._graph_out: Learned | None = None
        self._eager_updates = 0

    # ----------------------------------------------------------------- acting
    def act(self, observations: np.ndarray, epsilon: float) -> np.ndarray:
        """One epsilon-greedy action per observation (K, history, 84, 84), in one forward pass."""
        return epsilon_greedy(self.online, observations, epsilon, self.rng, self.device, self.generator)

    # ----------------------------------------------------------------- learning
    def learn(self, batch: Batch) -> Learned:
        """One gradient step on `batch`; returns the loss, the mean Q and the new priorities, unsynced."""
        if not self.staged:  # the CPU: the batch's own arrays, as tensors that share their memory
            fields = ("states", "actions", "returns", "discounts", "next_states", "weights")
            return self._update({name: torch.as_tensor(getattr(batch, name), device=self.device)
                                 for name in fields if getattr(batch, name) is not None})
        if self._stage is None:
            self._stage = MinibatchStage(len(batch.states), batch.states.shape[1:], self.device,
                                         weighted=batch.weights is not None)
        inputs = self._stage.put(batch)
        if not self.capture:
            return self._update(inputs)
        if self._graph is not None:
            self._graph.replay()
            return self._graph_out
        if self._eager_updates < GRAPH_WARMUP_UPDATES:  # on a side stream, as torch's capture asks
            self._eager_updates += 1
            side = torch.cuda.Stream(self.device)
            side.wait_stream(torch.cuda.current_stream(self.device))
            with torch.cuda.stream(side):
                out = self._update(inputs)
            torch.cuda.current_stream(self.device).wait_stream(side)
            return out
        self.optimizer.zero_grad(set_to_none=True)  # backward in the graph then makes its gradients
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            out = self._update(inputs, zero_grad=False)
        graph.replay()  # capturing records the update; this runs it
        self._graph, self._graph_out = graph, out
        return out

    def _update(self, inputs: dict[str, torch.Tensor], zero_grad: bool = True) -> Learned:
        """The update of the module docstring on tensors already on the device."""
        loss, learned = self.loss(inputs, self.draw(len(inputs["states"])))
        if zero_grad:
            self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(self.online.parameters(), self.config.max_grad_norm)
        self.optimizer.step()
        return learned

    def draw(self, count: int) -> Draws:
        """The random numbers one update of `count` samples uses, from the agent's generator, in a fixed
        order: fresh noise in the online and then the target network (noisy nets, held in their layers),
        then IQN's N, N' and K fractions (None where the value head has none)."""
        if self.online.noisy:  # independent in the two networks
            self.online.reset_noise(self.generator)
            self.target.reset_noise(self.generator)
        value, draw = self.value, self.value.draw_taus
        return Draws(draw(count, value.tau_samples, self.generator),
                     draw(count, value.target_tau_samples, self.generator),
                     draw(count, value.acting_tau_samples, self.generator)
                     if self.config.double or value.acting_tau_samples else None)

    def loss(self, inputs: dict[str, torch.Tensor], draws: Draws) -> tuple[torch.Tensor, Learned]:
        """The minibatch's reduced loss, with the gradient to come, and what the update reports. A pure
        function of the networks' parameters, the inputs and the draws: `stacked.py` maps it over seeds."""
        states, actions, weights = inputs["states"], inputs["actions"], inputs.get("weights")
        value = self.value
        with same_noisy_weights(self.online.noisy_layers):  # Double's a* reuses the online noisy weights
            predicted = take(self.online.outputs(states, draws.taus), actions)  # (B, M): Z(s, a)
            with torch.no_grad():
                targets = self.targets(states, actions, inputs["returns"], inputs["discounts"],
                                       inputs["next_states"], draws)  # (B, M')
        per_sample = value.loss(predicted, targets, draws.taus)
        weighted = per_sample if weights is None else weights * per_sample
        loss = weighted.sum() if self.config.loss_reduction == "sum" else weighted.mean()
        predicted = predicted.detach()
        return loss, Learned(weighted.detach().sum(), value.q(predicted).mean(),
                             value.priorities(per_sample.detach(), predicted, targets))

    def targets(self, states: torch.Tensor, actions: torch.Tensor, returns: torch.Tensor,
                discounts: torch.Tensor, next_states: torch.Tensor, draws: Draws | None = None) -> torch.Tensor:
        """The bootstrap targets y (B, M') of the module docstring: the target rule chosen by the config
        (`draws`: the update's random numbers; drawn afresh when None)."""
        c, value = self.config, self.value
        draws = self.draw(len(states)) if draws is None else draws
        if c.munchausen:  # one value per action (the config refuses a distribution with it)
            tau = c.munchausen_tau
            next_q = self.target(next_states)
            log_pi_next = F.log_softmax(next_q / tau, dim=1)
            soft_next = (log_pi_next.exp() * (next_q - tau * log_pi_next)).sum(dim=1)
            log_pi = F.log_softmax(self.target(states) / tau, dim=1).gather(1, actions[:, None]).squeeze(1)
            bonus = c.munchausen_alpha * (tau * log_pi).clamp(min=c.munchausen_clip, max=0.0)
            return (returns + bonus + discounts * soft_next)[:, None]
        next_out = self.target.outputs(next_states, draws.target_taus)
        if c.double or value.acting_tau_samples:  # IQN picks a* by K fractions of its own
            chooser = self.online if c.double else self.target
            next_q = value.q(chooser.outputs(next_states, draws.acting_taus))
        else:
            next_q = value.q(next_out)
        return value.bootstrap(take(next_out, next_q.argmax(dim=1)), returns, discounts)

    @property
    def captured(self) -> bool:
        """Whether the update is now replayed as a captured CUDA graph."""
        return self._graph is not None

    @property
    def value(self) -> ValueHead:
        """The value head (values.py) both networks share."""
        return self.online.value

    @torch.no_grad()
    def mean_max_q(self, states: np.ndarray) -> float:
        """Nature Fig. 2: the average over `states` (held-out uint8 stacks) of max_a Q(s, a), online."""
        values = [self.online(torch.as_tensor(chunk, device=self.device)).max(dim=1).values
                  for chunk in np.array_split(states, max(1, len(states) // 256))]
        return torch.cat(values).mean().item()

    def sync_target(self) -> None:
        """Copy the online weights into the target network."""
        self.target.load_state_dict(self.online.state_dict())

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        return {
            # copies: in a seed batch the weights are slices of stacked tensors (stacked.py), which torch.save
            # would write whole
            "online": {k: v.clone() for k, v in self.online.state_dict().items()},
            "target": {k: v.clone() for k, v in self.target.state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            "rng": self.rng.bit_generator.state,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._graph, self._graph_out, self._eager_updates = None, None, 0  # new optimizer tensors: capture anew
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))  # never share tensors
        for group, ours in zip(self.optimizer.param_groups, self._optimizer_settings):
            # how torch runs the step (fused, foreach) is this version's choice, not the checkpoint's:
            # an older run's unfused Adam resumes fused, with the same numbers
            group.update({key: ours[key] for key in IMPLEMENTATION_KEYS if key in ours})
            for key, older in ADDED_GROUP_KEYS.items():  # a checkpoint written before the setting existed
                if key in ours:
                    group.setdefault(key, older)
            if {key: group.get(key) for key in ours} != ours:
                raise ValueError("the optimizer settings in the checkpoint differ from the run's config")
        check_state(self.optimizer)
        self.rng.bit_generator.state = state["rng"]
        if "generator" in state:  # checkpoints of atari-dqn 0.2 have none (and no noise to restore)
            generator = state["generator"]
            if not isinstance(generator, torch.Tensor) or generator.dtype != torch.uint8:
                raise ValueError("the agent's generator state is not a byte tensor")
            self.generator.set_state(generator)
