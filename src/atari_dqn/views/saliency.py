"""Perturbation saliency (Greydanus et al. 2018): where in the frames the network looks, measured
as how much blurring a spot of them changes its Q values."""

from __future__ import annotations

import numpy as np
import torch


def perturbation_saliency(network: torch.nn.Module, stack: np.ndarray, device: torch.device, *,
                          stride: int = 4, sigma: float = 5.0) -> np.ndarray:
    """Greydanus et al. 2018: blur a Gaussian spot (sigma pixels) at each point of a grid over the
    frames and measure 0.5 * ||Q(s) - Q(s')||^2. Returns (84 // stride, 84 // stride) scores."""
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
