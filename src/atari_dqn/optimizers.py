"""RMSProp as DeepMind's DQN used it (centered, the constant inside the square root).

    g  <- m_g g  + (1 - m_g) grad            (gradient momentum, 0.95)
    g2 <- m_s g2 + (1 - m_s) grad^2          (squared gradient momentum, 0.95)
    w  <- w - lr * grad / sqrt(g2 - g^2 + c) (min squared gradient c = 0.01)

`torch.optim.RMSprop(centered=True)` adds its epsilon outside the square root instead, which
with c = 0.01 gives steps up to 10x larger, so it is not the paper's optimizer. The variance
estimate g2 - g^2 is clamped at 0: with unequal momenta (or rounding) it can dip below.
With `centered=False` the rule is w <- w - lr * grad / sqrt(g2 + c), plain RMSProp.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch


class DeepMindRMSprop(torch.optim.Optimizer):
    """Centered RMSProp of Mnih et al. 2015 (see the module docstring for the rule)."""

    STATE_KEYS = frozenset({"mean_grad", "mean_square"})  # per parameter, once it has been updated

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float = 0.00025,
                 gradient_momentum: float = 0.95, squared_gradient_momentum: float = 0.95,
                 min_squared_gradient: float = 0.01, centered: bool = True) -> None:
        defaults = dict(lr=lr, gradient_momentum=gradient_momentum,
                        squared_gradient_momentum=squared_gradient_momentum,
                        min_squared_gradient=min_squared_gradient, centered=centered)
        super().__init__(params, defaults)

    @torch.no_grad()
    def step(self, closure=None):  # type: ignore[override]
        """One update of every parameter that has a gradient (no closure support)."""
        if closure is not None:
            raise ValueError("DeepMindRMSprop does not take a closure")
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            grads = [p.grad for p in params]
            for p in params:
                if not self.state[p]:
                    self.state[p]["mean_grad"] = torch.zeros_like(p)
                    self.state[p]["mean_square"] = torch.zeros_like(p)
            means = [self.state[p]["mean_grad"] for p in params]
            squares = [self.state[p]["mean_square"] for p in params]
            torch._foreach_lerp_(means, grads, 1.0 - group["gradient_momentum"])
            torch._foreach_mul_(squares, group["squared_gradient_momentum"])
            torch._foreach_addcmul_(squares, grads, grads, value=1.0 - group["squared_gradient_momentum"])
            if group["centered"]:
                denom = torch._foreach_addcmul(squares, means, means, value=-1.0)
                torch._foreach_clamp_min_(denom, 0.0)
                torch._foreach_add_(denom, group["min_squared_gradient"])
            else:
                denom = torch._foreach_add(squares, group["min_squared_gradient"])
            torch._foreach_sqrt_(denom)
            torch._foreach_addcdiv_(params, grads, denom, value=-group["lr"])
        return None


# What each optimizer keeps per parameter once it has updated it: tensors shaped like the
# parameter, except Adam's step count (a scalar tensor).
_STATE_KEYS = {DeepMindRMSprop: DeepMindRMSprop.STATE_KEYS,
               torch.optim.Adam: frozenset({"step", "exp_avg", "exp_avg_sq"})}
_SCALAR_STATE = frozenset({"step"})
# Settings of an optimizer's param group that choose how torch computes the step, not what it
# computes: a checkpoint's values for them give way to the running version's.
IMPLEMENTATION_KEYS = ("fused", "foreach", "capturable", "differentiable")


def make_optimizer(params: Iterable[torch.nn.Parameter], config) -> torch.optim.Optimizer:
    """The optimizer a run's config names: DeepMind's centered RMSProp (or plain RMSProp with
    `rmsprop_centered=False`), or Adam with its epsilon (the distributional agents' and M-DQN's)."""
    if config.optimizer == "adam":
        # fused: one pass over each parameter's tensors in place of a dozen (8x faster on CPU)
        return torch.optim.Adam(params, lr=config.learning_rate, eps=config.adam_epsilon, fused=True)
    return DeepMindRMSprop(params, lr=config.learning_rate, gradient_momentum=config.rmsprop_gradient_momentum,
                           squared_gradient_momentum=config.rmsprop_squared_gradient_momentum,
                           min_squared_gradient=config.rmsprop_min_squared_gradient,
                           centered=config.rmsprop_centered)


def check_state(optimizer: torch.optim.Optimizer) -> None:
    """Raise ValueError when a loaded state does not fit the optimizer's parameters: torch checks
    neither its keys nor its shapes, so a wrong one would fail (or change the update) only later."""
    expected = _STATE_KEYS[type(optimizer)]
    for group in optimizer.param_groups:
        for p in group["params"]:
            state = optimizer.state[p]
            if state and set(state) != expected:
                raise ValueError(f"optimizer state holds {sorted(state)}, expected {sorted(expected)}")
            for name, value in state.items():
                shape = () if name in _SCALAR_STATE else p.shape
                if not isinstance(value, torch.Tensor) or value.shape != shape:
                    raise ValueError(f"optimizer state {name} does not fit its parameter")
