"""S agents of one config, one per seed, updated together: each parameter of theirs is a slice of one
stacked tensor (S, ...), and one update serves all S.

Each seed stays an ordinary `Agent`: its own networks (initialised from its seed), optimizer state,
exploration rng and noise generator, so that it acts, evaluates and saves a checkpoint exactly as a
single run does. Only where the S agents' parameters live changes: `StackedAgents` stacks every
parameter and buffer of the online and the target networks along a new first axis and points each
agent's tensors at their slice, so an agent's network reads (and its checkpoint saves) the stacked
values with no copy.

One update (`learn`) is then:

    draws_s = agent_s.draw(B)                       each seed's noise and fractions, from its generator
    loss_s, learned_s = agent_s.loss(inputs_s, draws_s)        for all s at once: torch.func.vmap over
                                                               `Agent.loss` with the stacked tensors
    sum_s loss_s, backward                          seed s's loss depends on slice s alone: its gradient
    clip each seed's gradient to its own norm       (clip_grad_norm_ per seed)
    one optimizer step on the stacked tensors       RMSProp, Adam and RAdam act element by element

which is the S separate updates of `Agent.learn` on the same minibatches (`tests/test_stacked.py`
checks it to 1e-10 in float64 for every agent family). The optimizer's state lives in the stacked
optimizer while the batch trains; `unstack_optimizers` writes each seed's slice into that seed's
own optimizer before its checkpoint is saved, and `StackedAgents(agents)` stacks them again on resume.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn
from torch.func import functional_call, vmap

from atari_dqn.config import Config
from atari_dqn.learning.agent import Agent, Draws, Learned, exploration
from atari_dqn.learning.optimizers import make_optimizer
from atari_dqn.learning.replay import Batch

BATCH_FIELDS = ("states", "actions", "returns", "discounts", "next_states", "weights")


def batch_refusal(config: Config, device: torch.device) -> str | None:
    """Why runs of `config` cannot train as a seed batch on `device`, or None when they can."""
    if config.algorithm != "dqn":
        return (f"--seeds trains the replay agents only; {config.algorithm} has a loop of its own "
                "(run its seeds one by one)")
    if config.precision == "bf16":
        return "--seeds trains in float32 (bf16 inside vmap is not built): drop --set precision=bf16"
    return None


def batch_config(config: Config) -> Config:
    """The config a seed batch trains: `precision=auto` resolved to float32 (what the batch computes in),
    so that each run's config.json says what it ran."""
    return config.replace(precision="fp32") if config.precision == "auto" else config


class _Update(nn.Module):
    """The template agent's two networks as one module, so that `functional_call` can put one seed's
    parameters into both and run `Agent.loss` on them."""

    def __init__(self, agent: Agent) -> None:
        super().__init__()
        self.online, self.target = agent.online, agent.target
        self._agent = [agent]  # not a submodule

    def forward(self, inputs: dict[str, torch.Tensor], draws: Draws) -> tuple[torch.Tensor, Learned]:
        return self._agent[0].loss(inputs, draws)


def _stack_into(modules: Sequence[nn.Module], named: str) -> dict[str, torch.Tensor]:
    """Stack the modules' parameters (`named`="parameters") or buffers along a new first axis and make
    each module's tensor a view of its slice; the stacked tensors by name."""
    stacked = {}
    lists = [dict(getattr(m, f"named_{named}")()) for m in modules]
    for name in lists[0]:
        tensors = [entries[name] for entries in lists]
        whole = torch.stack([t.detach() for t in tensors]).contiguous()
        if named == "parameters" and tensors[0].requires_grad:
            whole = nn.Parameter(whole)
        for s, t in enumerate(tensors):
            t.data = whole.data[s]
        stacked[name] = whole
    return stacked


class StackedAgents:
    """The agents of a seed batch (same config but for the seed, same number of actions), stacked."""

    def __init__(self, agents: Sequence[Agent]) -> None:
        self.agents = list(agents)
        first = self.agents[0]
        self.config = first.config
        for agent in self.agents[1:]:
            if agent.config.replace(seed=first.config.seed) != first.config or agent.num_actions != first.num_actions:
                raise ValueError("a seed batch's agents must share their config (the seed aside) and actions")
        onlines, targets = [a.online for a in self.agents], [a.target for a in self.agents]
        self.params = _stack_into(onlines, "parameters")
        self.frozen = {f"online.{k}": v for k, v in _stack_into(onlines, "buffers").items()}
        self.frozen.update({f"target.{k}": v for k, v in _stack_into(targets, "parameters").items()})
        self.frozen.update({f"target.{k}": v for k, v in _stack_into(targets, "buffers").items()})
        self._update = _Update(first)
        # what the acting forward pass reads: the online networks' stacked parameters and buffers
        self._acting = {**self.params, **{k[len("online."):]: v for k, v in self.frozen.items()
                                          if k.startswith("online.")}}
        self.optimizer = make_optimizer(self.params.values(), self.config)
        self._stack_optimizers()

    def __len__(self) -> int:
        return len(self.agents)

    # ----------------------------------------------------------------- acting
    @torch.no_grad()
    def act(self, observations: Sequence[np.ndarray], epsilon: float) -> list[np.ndarray]:
        """Each seed's epsilon-greedy actions for its envs' observations (`Agent.act`, the same random
        numbers from each seed's rng), the greedy ones from one forward pass of all S networks."""
        plans = [exploration(a.online, len(obs), epsilon, a.rng, a.generator)
                 for a, obs in zip(self.agents, observations)]
        if all(explore.all() for explore, _ in plans):
            return [actions for _, actions in plans]
        frames = torch.as_tensor(np.stack(observations), device=self.agents[0].device)
        greedy = vmap(self._q)(self._acting, frames).argmax(dim=-1).cpu().numpy()
        return [np.where(explore, actions, best) for (explore, actions), best in zip(plans, greedy)]

    def _q(self, named: dict[str, torch.Tensor], frames: torch.Tensor) -> torch.Tensor:
        return functional_call(self.agents[0].online, named, (frames,), strict=True)

    # ----------------------------------------------------------------- learning
    def _one_seed(self, params: dict[str, torch.Tensor], frozen: dict[str, torch.Tensor],
                  inputs: dict[str, torch.Tensor], draws: Draws) -> tuple[torch.Tensor, Learned]:
        named = {f"online.{k}": v for k, v in params.items()}
        named.update(frozen)
        return functional_call(self._update, named, (inputs, draws), strict=True)

    def learn(self, batches: Sequence[Batch]) -> Learned:
        """One update of every seed, seed s on `batches[s]`; the S results stacked (S, ...), unsynced."""
        device = self.agents[0].device
        first = batches[0]
        inputs = {name: torch.stack([torch.as_tensor(getattr(b, name), device=device) for b in batches])
                  for name in BATCH_FIELDS if getattr(first, name) is not None}
        draws = [agent.draw(len(first.states)) for agent in self.agents]  # each from its own generator
        stacked_draws = Draws(*(None if parts[0] is None else torch.stack(parts) for parts in zip(*draws)))
        draw_dims = Draws(*(None if d is None else 0 for d in stacked_draws))
        losses, learned = vmap(self._one_seed, in_dims=(0, 0, 0, draw_dims), randomness="error")(
            self.params, self.frozen, inputs, stacked_draws)
        self.optimizer.zero_grad(set_to_none=True)
        losses.sum().backward()
        if self.config.max_grad_norm > 0:
            clip_per_seed([p.grad for p in self.params.values()], self.config.max_grad_norm)
        self.optimizer.step()
        return learned

    @torch.no_grad()
    def sync_targets(self) -> None:
        """Every seed's target network gets its online weights (`Agent.sync_target`, all at once)."""
        for name, online in self.params.items():
            self.frozen[f"target.{name}"].copy_(online)

    # ----------------------------------------------------------------- the optimizer's state
    def _pairs(self):
        """(stacked parameter, [each agent's parameter]) in the optimizers' order."""
        per_agent = [list(a.online.parameters()) for a in self.agents]
        return [(stacked, [params[i] for params in per_agent]) for i, stacked in enumerate(self.params.values())]

    def _stack_optimizers(self) -> None:
        """The stacked optimizer's state from the agents' own (empty before their first update)."""
        for stacked, each in self._pairs():
            states = [a.optimizer.state.get(p, {}) for a, p in zip(self.agents, each)]
            if not states[0]:
                if any(states):
                    raise ValueError("the batch's optimizers are at different steps")
                continue
            whole = {}
            for key, value in states[0].items():
                if value.shape == each[0].shape and value.dim() > 0:
                    whole[key] = torch.stack([state[key] for state in states]).contiguous()
                else:  # a step count: the same for every seed of a batch
                    if any(not torch.equal(state[key], value) for state in states):
                        raise ValueError("the batch's optimizers are at different steps")
                    whole[key] = value.clone()
            self.optimizer.state[stacked] = whole

    def unstack_optimizers(self) -> None:
        """Each agent's optimizer state from its slice of the stacked one: what its checkpoint saves."""
        for stacked, each in self._pairs():
            whole = self.optimizer.state.get(stacked)
            if not whole:
                continue
            for s, (agent, p) in enumerate(zip(self.agents, each)):
                agent.optimizer.state[p] = {key: value[s].clone() if value.dim() > 0 and value.shape[1:] == p.shape
                                            and len(value) == len(self.agents) else value.clone()
                                            for key, value in whole.items()}


def clip_per_seed(grads: list[torch.Tensor], max_norm: float) -> None:
    """`torch.nn.utils.clip_grad_norm_` for each seed's slice (S, ...) of the gradients on its own:
    scaled by max_norm / (norm + 1e-6) where that is below 1, the norm over all of the seed's gradients."""
    norms = torch.stack([g.flatten(1).norm(dim=1) for g in grads])  # (parameters, S)
    total = norms.norm(dim=0)
    scale = (max_norm / (total + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(scale.view(-1, *([1] * (g.dim() - 1))))
