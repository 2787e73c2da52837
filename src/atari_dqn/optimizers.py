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
