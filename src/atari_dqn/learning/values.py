"""The value heads: what the network's numbers per action mean, and how they learn.

The network gives M numbers per action (`outputs`). Each value head reads them in the same five
ways, so that the target rule (max, double), the head (plain, dueling, noisy), n-step returns,
prioritized replay and bf16 combine with any of them unchanged:

- `q(out)`: action values, (..., M) -> (...): what acting, evaluation and inspection read;
- `draw_taus(batch, count, generator)`: the quantile fractions a forward pass is asked for
  (IQN only; None for the others, whose outputs have fixed meanings);
- `bootstrap(next_out, returns, discounts)`: the target (B, M') from the target network's
  outputs at the bootstrap action (B, M'), the n-step returns and the discounts (0 at a terminal);
- `loss(predicted, targets, taus)`: the per-sample loss (B,) of the taken action's outputs
  (B, M) against the targets; the agent weights and reduces it;
- `priorities(losses, predicted, targets)`: each sample's new priority for prioritized replay.

    none  (Mnih et al. 2015)       one number per action; Huber loss on y - Q (or its square,
                                   td_loss=mse); priority |y - Q|
    c51   (Bellemare et al. 2017)  logits over fixed atoms z_i; cross-entropy to the target
                                   r + gamma^n z projected onto the atoms; priority the loss
    qr    (Dabney et al. 2018a)    N quantiles at the fixed fractions (2i + 1) / 2N; quantile
                                   Huber loss; priority the loss
    iqn   (Dabney et al. 2018b)    quantiles at fractions tau ~ U(0, 1) that the network embeds
                                   (networks.TauEmbedding); quantile Huber loss; priority the loss
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import torch
import torch.nn.functional as F

DISTRIBUTIONS = ("none", "c51", "qr", "iqn")


class ValueHead(ABC):
    """The five jobs of the module docstring. By default: no sampled fractions (IQN has them), and
    the loss is the priority."""

    outputs = 1
    embedding_dim = 0  # the tau embedding's cosines (IQN's networks.TauEmbedding); 0: none
    tau_samples = target_tau_samples = acting_tau_samples = 0  # IQN's N, N' and K

    @abstractmethod
    def q(self, out: torch.Tensor) -> torch.Tensor: ...

    @abstractmethod
    def bootstrap(self, next_out: torch.Tensor, returns: torch.Tensor, discounts: torch.Tensor) -> torch.Tensor: ...

    @abstractmethod
    def loss(self, predicted: torch.Tensor, targets: torch.Tensor, taus: torch.Tensor | None = None
             ) -> torch.Tensor: ...

    def draw_taus(self, batch: int, count: int, generator: torch.Generator | None) -> torch.Tensor | None:
        return None

    def priorities(self, losses: torch.Tensor, predicted: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        return losses


class ScalarValue(ValueHead):
    """Nature DQN: one Q per action, the Huber loss (the TD error clipped to [-1, 1] in the gradient);
    or (`td_loss="mse"`) the squared TD error (y - Q)^2, as Dopamine's DQN computes it (no 1/2)."""

    def __init__(self, td_loss: str = "huber") -> None:
        if td_loss not in ("huber", "mse"):
            raise ValueError(f"td_loss must be huber or mse, got {td_loss!r}")
        self.td_loss = td_loss

    def q(self, out: torch.Tensor) -> torch.Tensor:
        return out[..., 0]

    def bootstrap(self, next_out: torch.Tensor, returns: torch.Tensor, discounts: torch.Tensor) -> torch.Tensor:
        return returns[:, None] + discounts[:, None] * next_out

    def loss(self, predicted: torch.Tensor, targets: torch.Tensor, taus: torch.Tensor | None = None) -> torch.Tensor:
        if self.td_loss == "mse":
            return (targets - predicted).square()[:, 0]
        return F.huber_loss(predicted, targets, reduction="none", delta=1.0)[:, 0]

    def priorities(self, losses: torch.Tensor, predicted: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        return (targets - predicted)[:, 0].abs()


class CategoricalValue(ValueHead):
    """C51: a softmax over `atoms` returns z_i evenly spaced on [v_min, v_max]."""

    def __init__(self, atoms: int = 51, v_min: float = -10.0, v_max: float = 10.0) -> None:
        if atoms < 2 or not v_min < v_max:
            raise ValueError("c51 needs at least 2 atoms and v_min < v_max")
        self.outputs = atoms
        self.v_min, self.v_max = float(v_min), float(v_max)
        self.delta = (self.v_max - self.v_min) / (atoms - 1)
        self._exact_support = torch.linspace(self.v_min, self.v_max, atoms, dtype=torch.float64)
        self.support = self._exact_support.float()

    def _support(self, like: torch.Tensor) -> torch.Tensor:
        """The atoms z_i on `like`'s device, in its dtype."""
        if self.support.device != like.device or self.support.dtype != like.dtype:
            self.support = self._exact_support.to(device=like.device, dtype=like.dtype)
        return self.support

    def q(self, out: torch.Tensor) -> torch.Tensor:
        return (out.softmax(dim=-1) * self._support(out)).sum(dim=-1)

    def bootstrap(self, next_out: torch.Tensor, returns: torch.Tensor, discounts: torch.Tensor) -> torch.Tensor:
        return self.project(next_out.softmax(dim=-1), returns, discounts)

    def project(self, probs: torch.Tensor, returns: torch.Tensor, discounts: torch.Tensor) -> torch.Tensor:
        """Bellemare et al. 2017, Algorithm 1, for a whole batch at once: the distribution `probs`
        (B, atoms) moved to r + discount * z, clipped to [v_min, v_max], each atom's mass split
        between its two nearest atoms in proportion to their closeness."""
        atoms = self.outputs
        moved = returns[:, None] + discounts[:, None] * self._support(probs)
        position = ((moved - self.v_min) / self.delta).clamp(0, atoms - 1)  # clipped to [v_min, v_max]
        lower = position.floor().clamp(max=atoms - 2)  # so that lower + 1 is an atom; v_max lands on it fully
        upper_share = position - lower
        lower = lower.long()
        target = torch.zeros_like(probs)
        target.scatter_add_(1, lower, probs * (1.0 - upper_share))
        target.scatter_add_(1, lower + 1, probs * upper_share)
        return target

    def loss(self, predicted: torch.Tensor, targets: torch.Tensor, taus: torch.Tensor | None = None) -> torch.Tensor:
        return -(targets * predicted.log_softmax(dim=-1)).sum(dim=-1)


def quantile_huber_loss(quantiles: torch.Tensor, taus: torch.Tensor, targets: torch.Tensor,
                        kappa: float) -> torch.Tensor:
    """rho^kappa_tau (Dabney et al. 2018a, eq. 10), summed over the N predicted quantiles and
    averaged over the N' target samples: (B, N) quantiles at fractions `taus` ((B, N) or (N,)),
    (B, N') targets -> (B,)."""
    errors = targets[:, None, :] - quantiles[:, :, None]  # (B, N, N'): u = T theta_j - theta_i
    size = errors.abs()
    huber = torch.where(size <= kappa, 0.5 * errors**2, kappa * (size - 0.5 * kappa))
    taus = taus if taus.dim() == 2 else taus[None, :]
    weight = (taus[:, :, None] - (errors.detach() < 0).to(errors.dtype)).abs()
    return (weight * huber / kappa).mean(dim=2).sum(dim=1)


class QuantileValue(ValueHead):
    """QR-DQN: `quantiles` values at the fixed fractions (2i + 1) / (2N), i = 0..N-1."""

    def __init__(self, quantiles: int = 200, kappa: float = 1.0) -> None:
        self.outputs = quantiles
        self.kappa = kappa
        self.taus = (torch.arange(quantiles, dtype=torch.float32) + 0.5) / quantiles

    def q(self, out: torch.Tensor) -> torch.Tensor:
        return out.mean(dim=-1)

    def bootstrap(self, next_out: torch.Tensor, returns: torch.Tensor, discounts: torch.Tensor) -> torch.Tensor:
        return returns[:, None] + discounts[:, None] * next_out

    def loss(self, predicted: torch.Tensor, targets: torch.Tensor, taus: torch.Tensor | None = None) -> torch.Tensor:
        if self.taus.device != predicted.device:
            self.taus = self.taus.to(predicted.device)
        return quantile_huber_loss(predicted, self.taus if taus is None else taus, targets, self.kappa)


class ImplicitQuantileValue(QuantileValue):
    """IQN: one output per action for each fraction tau the network is given; N taus for the
    prediction, N' for the target, K for choosing an action (the same K when acting)."""

    outputs = 1  # per tau: the network returns (B, A, T) for T taus

    def __init__(self, tau_samples: int = 64, target_tau_samples: int = 64, acting_tau_samples: int = 32,
                 embedding_dim: int = 64, kappa: float = 1.0) -> None:
        self.kappa = kappa
        self.tau_samples, self.target_tau_samples = tau_samples, target_tau_samples
        self.acting_tau_samples, self.embedding_dim = acting_tau_samples, embedding_dim

    def draw_taus(self, batch: int, count: int, generator: torch.Generator | None) -> torch.Tensor:
        """(batch, count) fractions uniform in [0, 1), from `generator` (the agent's, saved in checkpoints)."""
        device = generator.device if generator is not None else None
        return torch.rand(batch, count, generator=generator, device=device)

    def loss(self, predicted: torch.Tensor, targets: torch.Tensor, taus: torch.Tensor | None = None) -> torch.Tensor:
        if taus is None:
            raise ValueError("IQN's loss needs the fractions its quantiles were computed at")
        return quantile_huber_loss(predicted, taus, targets, self.kappa)


def make_value(config: Any) -> ValueHead:
    """The value head `config.distribution` names, with its settings."""
    kind = config.distribution
    if kind == "none":
        return ScalarValue(getattr(config, "td_loss", "huber"))
    if kind == "c51":
        return CategoricalValue(config.c51_atoms, config.c51_v_min, config.c51_v_max)
    if kind == "qr":
        return QuantileValue(config.qr_quantiles, config.quantile_kappa)
    if kind == "iqn":
        return ImplicitQuantileValue(config.iqn_tau_samples, config.iqn_target_tau_samples,
                                     config.iqn_acting_tau_samples, config.iqn_embedding_dim, config.quantile_kappa)
    raise ValueError(f"unknown distribution {kind!r}; choose one of {', '.join(DISTRIBUTIONS)}")
