"""Noisy linear layers (Fortunato et al. 2018): factorized Gaussian noise on every weight and bias,
redrawn by `reset_noise` from a generator the caller owns; `same_noisy_weights`, for an update that
puts two minibatches through one network with the same noise."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from atari_dqn.learning.patches import is_batched

# Rows of input from which the forward pass builds the noisy weight instead of making two products.
BUILD_MIN_ROWS = 8


class NoisyLinear(nn.Module):
    """y = (mu_w + sigma_w * eps_w) x + mu_b + sigma_b * eps_b, with factorized Gaussian noise
    eps_w = f(e_out) f(e_in)^T, eps_b = f(e_out), f(x) = sgn(x) sqrt|x| (Fortunato et al. 2018, 3.2).

    mu starts uniform in +-1/sqrt(fan_in), sigma at sigma0/sqrt(fan_in). The noise is held in
    buffers that are not saved (a model file holds mu and sigma only); with `noise` off the layer
    is the plain linear layer of its mean weights.
    """

    def __init__(self, in_features: int, out_features: int, sigma0: float = 0.5) -> None:
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        bound = 1.0 / math.sqrt(in_features)
        self.weight_mu = nn.Parameter(torch.empty(out_features, in_features).uniform_(-bound, bound))
        self.weight_sigma = nn.Parameter(torch.full((out_features, in_features), sigma0 * bound))
        self.bias_mu = nn.Parameter(torch.empty(out_features).uniform_(-bound, bound))
        self.bias_sigma = nn.Parameter(torch.full((out_features,), sigma0 * bound))
        self.register_buffer("noise_in", torch.zeros(in_features), persistent=False)
        self.register_buffer("noise_out", torch.zeros(out_features), persistent=False)
        self.noise = True
        self._keep = False  # inside `same_noisy_weights`: keep the weight a minibatch built
        self._kept: torch.Tensor | None = None

    @staticmethod
    def _scaled(noise: torch.Tensor) -> torch.Tensor:
        return noise.sign() * noise.abs().sqrt()

    @torch.no_grad()
    def reset_noise(self, generator: torch.Generator | None = None) -> None:
        """Draw fresh noise: p + q standard normals (factorized), from `generator`."""
        self._kept = None  # a weight built from the old noise
        self.noise_in.copy_(self._scaled(torch.randn(self.in_features, generator=generator,
                                                     device=self.noise_in.device)))
        self.noise_out.copy_(self._scaled(torch.randn(self.out_features, generator=generator,
                                                      device=self.noise_out.device)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.noise:
            return F.linear(x, self.weight_mu, self.bias_mu)
        bias = self.bias_mu + self.bias_sigma * self.noise_out
        if x.numel() >= BUILD_MIN_ROWS * self.in_features:
            # a minibatch: build the noisy weight once (a few passes over p x q numbers) and make one
            # product, and its backward two, where the factorized form below makes two and four
            if self._kept is not None and not torch.is_grad_enabled():
                weight = self._kept  # built by this update's minibatch, from the same parameters and noise
            else:
                weight = torch.addcmul(self.weight_mu, self.weight_sigma, torch.outer(self.noise_out, self.noise_in))
                if self._keep and not is_batched(weight):
                    self._kept = weight.detach()
            return F.linear(x, weight, bias)
        # a few rows (acting): x (mu_w + sigma_w * e_out e_in^T)^T = x mu_w^T + ((x * e_in) sigma_w^T) * e_out,
        # two matrix-vector products that read mu_w and sigma_w once each and build nothing
        noisy = F.linear(x * self.noise_in, self.weight_sigma) * self.noise_out
        return F.linear(x, self.weight_mu, bias) + noisy


@contextlib.contextmanager
def same_noisy_weights(layers: Sequence[NoisyLinear]) -> Iterator[None]:
    """Within this block, the noisy weight a layer builds for a minibatch with gradients on serves its
    later minibatches without gradients (Double DQN's choice of a* by the online network, the same
    network with the same noise): built once, not twice. The caller promises that neither the
    parameters nor the noise change inside the block. Not for a seed batch inside vmap (each build
    there is one seed's view), where the layer builds each time as before."""
    for layer in layers:
        layer._keep = True
    try:
        yield
    finally:
        for layer in layers:
            layer._keep, layer._kept = False, None
