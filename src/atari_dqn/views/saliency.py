"""Perturbation saliency (Greydanus et al. 2018): where in its input the network looks, measured as
how much perturbing one spot of it changes its Q values, 0.5 * ||Q(s) - Q(s')||^2.

The perturbation fits the input. Atari's 84x84 grey frames: a Gaussian spot of them blurred
(Greydanus et al.'s own), on a grid every 4 pixels. MinAtar's 10x10 grid of boolean channels has
nothing to blur (a blurred 0/1 cell is a state the game never shows): each cell is occluded instead,
every channel of it set to 0, so a cell's score is what the network makes of what is there."""

from __future__ import annotations

import numpy as np
import torch


def perturbation_saliency(network: torch.nn.Module, stack: np.ndarray, device: torch.device, *,
                          stride: int = 4, sigma: float = 5.0) -> np.ndarray:
    """Greydanus et al. 2018: blur a Gaussian spot (sigma pixels) at each point of a grid over the
    frames and measure 0.5 * ||Q(s) - Q(s')||^2. Returns (84 // stride, 84 // stride) scores.
    A MinAtar stack (1, C, 10, 10), four axes, is scored by `occlusion_saliency` instead: (10, 10)."""
    if stack.ndim == 4:
        return occlusion_saliency(network, stack, device)
    frames = torch.as_tensor(stack, dtype=torch.float32)
    size = frames.shape[-1]
    blurred = _gaussian_blur(frames, sigma=3.0)
    centres = np.arange(stride // 2, size, stride)
    ys, xs = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    masks = [np.exp(-((ys - cy) ** 2 + (xs - cx) ** 2) / (2 * sigma ** 2)) for cy in centres for cx in centres]
    mask = torch.as_tensor(np.stack(masks), dtype=torch.float32)[:, None]  # (P, 1, H, W)
    perturbed = frames[None] * (1 - mask) + blurred[None] * mask
    with torch.no_grad():
        base = network(torch.as_tensor(stack[None], device=device)).float()
        out = []
        for chunk in torch.split(perturbed.round().clamp(0, 255).to(torch.uint8), 64):
            out.append(network(chunk.to(device)).float())
        q = torch.cat(out)
    scores = 0.5 * ((q - base) ** 2).sum(dim=1)
    return scores.reshape(len(centres), len(centres)).cpu().numpy()


def occlusion_saliency(network: torch.nn.Module, stack: np.ndarray, device: torch.device) -> np.ndarray:
    """MinAtar's saliency: for each cell (i, j) of the (history, C, H, W) stack, every channel of
    that cell set to 0 in s', scored 0.5 * ||Q(s) - Q(s')||^2; returns (H, W) scores.

    The H * W occluded states and s itself go through the network as one batch. A cell already
    empty leaves s' equal to s, so its score is exactly 0 (set so, not left to the rounding of a
    batched forward pass)."""
    height, width = stack.shape[-2:]
    cells = height * width
    states = np.repeat(stack[None], cells + 1, axis=0)  # (1 + cells, history, C, H, W); states[0] is s
    k = np.arange(cells)
    states[1 + k, ..., k // width, k % width] = 0  # state 1 + k: cell k (row-major) cleared in every channel
    with torch.no_grad():
        q = network(torch.as_tensor(states, device=device)).float()
    scores = (0.5 * ((q[1:] - q[0]) ** 2).sum(dim=1)).cpu().numpy().reshape(height, width)
    scores[~stack.any(axis=tuple(range(stack.ndim - 2)))] = 0.0
    return scores


def _gaussian_blur(frames: torch.Tensor, sigma: float) -> torch.Tensor:
    radius = int(3 * sigma)
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    kernel = torch.exp(-x ** 2 / (2 * sigma ** 2))
    kernel = kernel / kernel.sum()
    c = frames.shape[0]
    f = frames[None]
    f = torch.nn.functional.conv2d(torch.nn.functional.pad(f, (radius, radius, 0, 0), mode="replicate"),
                                   kernel.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
    f = torch.nn.functional.conv2d(torch.nn.functional.pad(f, (0, 0, radius, radius), mode="replicate"),
                                   kernel.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)
    return f[0]
