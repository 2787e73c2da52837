"""A small convolution as one matrix product over unfolded patches (im2col), for MinAtar's torsos.

On the CPU, oneDNN's convolution of a batch of 32 MinAtar states (4 to 10 channels, 10x10, 16
filters of 3x3) costs about 160 us forward and 240 us backward on this project's machines: per-call
cost, not arithmetic (2.4 MFLOP). Written as patches (B * positions, C * 9) times the filters
(C * 9, 16), the product is one small matrix multiply, and its backward (the filters' gradient)
another; the patches are gathered from the uint8 states by one compiled pass over a precomputed index
(`unfold`), which also converts them to float32. The input needs no gradient (it is data), so autograd sees only
the matrix product.

The output is position-major, (B, H', W', filters) flattened: the order Dopamine's and Young &
Tian's networks do not share (torch's is filter-major), so a network built on it is the same
function up to a fixed permutation of the next layer's inputs. `conv_hwc` computes the same numbers
with torch's convolution for any input (float, on a GPU), so both paths agree.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import torch
import torch.nn.functional as F


@cache
def _gather_kernel():
    import numba

    @numba.njit(cache=True, nogil=True, boundscheck=False)
    def gather(x, index, scale, out):
        # out[b * P + r, c] = x[b, index[r, c]] * scale, or 0 where index is -1 (the padding)
        positions, columns = index.shape
        for b in range(x.shape[0]):
            for r in range(positions):
                row = b * positions + r
                for c in range(columns):
                    i = index[r, c]
                    out[row, c] = x[b, i] * scale if i >= 0 else 0.0

    return gather


@cache
def patch_index(channels: int, height: int, width: int, kernel: int, padding: int) -> np.ndarray:
    """For each output position (row) and each (channel, dy, dx) of the filter (column), the index
    of the input element it reads in the flattened (C * H * W) state, or -1 in the padding."""
    out_h, out_w = height + 2 * padding - kernel + 1, width + 2 * padding - kernel + 1
    c, dy, dx = np.meshgrid(np.arange(channels), np.arange(kernel), np.arange(kernel), indexing="ij")
    i, j = np.meshgrid(np.arange(out_h), np.arange(out_w), indexing="ij")
    y = i.reshape(-1, 1) + dy.reshape(1, -1) - padding
    x = j.reshape(-1, 1) + dx.reshape(1, -1) - padding
    inside = (y >= 0) & (y < height) & (x >= 0) & (x < width)
    index = c.reshape(1, -1) * height * width + y * width + x
    return np.where(inside, index, -1).astype(np.int32)


def unfold(x: np.ndarray, kernel: int, padding: int, scale: float = 1.0) -> np.ndarray:
    """The (B * OH * OW, C * kernel**2) float32 patches of uint8 `x` (B, C, H, W), stride 1, times `scale`."""
    index = patch_index(*x.shape[1:], kernel, padding)
    out = np.empty((len(x) * index.shape[0], index.shape[1]), dtype=np.float32)
    _gather_kernel()(np.ascontiguousarray(x).reshape(len(x), -1), index, np.float32(scale), out)
    return out


def is_batched(x: torch.Tensor) -> bool:
    """Whether `x` is one seed's slice inside `torch.func.vmap` (a seed batch, `stacked.py`): it has no
    memory of its own to hand to numpy."""
    return torch._C._functorch.is_batchedtensor(x)


@torch.library.custom_op("atari_dqn::unfold", mutates_args=())
def unfold_op(x: torch.Tensor, kernel: int, padding: int, scale: float) -> torch.Tensor:
    """`unfold` as a torch operator, so that vmap can map it over a seed batch (its rule below)."""
    return torch.from_numpy(unfold(x.numpy(), kernel, padding, scale))


@unfold_op.register_fake
def _(x: torch.Tensor, kernel: int, padding: int, scale: float) -> torch.Tensor:
    out_h, out_w = (size + 2 * padding - kernel + 1 for size in x.shape[-2:])
    return x.new_empty((len(x) * out_h * out_w, x.shape[1] * kernel * kernel), dtype=torch.float32)


@torch.library.register_vmap("atari_dqn::unfold")
def _(info, in_dims, x: torch.Tensor, kernel: int, padding: int, scale: float):
    """S seeds' states (S, B, C, H, W) unfolded in one call: each seed's patches (B * OH * OW, C * k * k)."""
    x = x.movedim(in_dims[0], 0)
    seeds = len(x)
    patches = unfold_op(x.reshape(-1, *x.shape[2:]), kernel, padding, scale)
    return patches.view(seeds, -1, patches.shape[-1]), 0


def conv_hwc(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, padding: int, scale: float) -> torch.Tensor:
    """Stride-1 convolution of `x` (B, C, H, W), position-major: (B, OH * OW * filters).

    uint8 input on the CPU goes through `unfold` and one matrix product; anything else (and a seed
    inside vmap) through torch's convolution, permuted to the same order."""
    filters, kernel = weight.shape[0], weight.shape[-1]
    if x.device.type == "cpu" and x.dtype == torch.uint8:
        if is_batched(x):  # a seed inside vmap: the op's vmap rule unfolds every seed's states at once
            patches = unfold_op(x, kernel, padding, float(scale)).to(weight.dtype)
        else:
            patches = torch.from_numpy(unfold(x.numpy(), kernel, padding, scale)).to(weight.dtype)
        return torch.addmm(bias, patches, weight.reshape(filters, -1).t()).view(len(x), -1)
    out = F.conv2d(x.to(weight.dtype) * scale, weight, bias, padding=padding)
    return out.permute(0, 2, 3, 1).reshape(len(x), -1)
