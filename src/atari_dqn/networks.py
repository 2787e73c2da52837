"""The Nature CNN torso and the value heads.

A Q-network is a torso (pixels to features) followed by a head (features to action values).
PyTorch's default layer initialisation, uniform in +-1/sqrt(fan_in) for weights and biases, is
the same as the Torch7 default that DeepMind's released DQN code used.

On CPUs with native bfloat16 (AMX, or AVX-512 BF16) the torso can run in bfloat16 autocast with
channels-last tensors, about 1.4x more updates per second on this project's machines; the head
and everything after it (targets, loss) stay in float32.
"""

from __future__ import annotations

import torch
from torch import nn


class NatureTorso(nn.Module):
    """conv 32x8x8 s4, conv 64x4x4 s2, conv 64x3x3 s1, fc 512, ReLU after each (Mnih et al. 2015)."""

    def __init__(self, history_frames: int = 4, frame_shape: tuple[int, int] = (84, 84)) -> None:
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(history_frames, 32, kernel_size=8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=1), nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            flat = self.convs(torch.zeros(1, history_frames, *frame_shape)).shape[1]
        self.fc = nn.Sequential(nn.Linear(flat, 512), nn.ReLU())
        self.out_features = 512

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 frames (B, history, 84, 84) in [0, 255] to features (B, 512)."""
        return self.fc(self.convs(frames.float() / 255.0))


class QHead(nn.Module):
    """A linear layer to one action value per action."""

    def __init__(self, in_features: int, num_actions: int) -> None:
        super().__init__()
        self.linear = nn.Linear(in_features, num_actions)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.linear(features)


class QNetwork(nn.Module):
    """Torso and head: uint8 observations (B, history, 84, 84) to action values (B, A)."""

    def __init__(self, num_actions: int, history_frames: int = 4,
                 frame_shape: tuple[int, int] = (84, 84), *, bf16: bool = False) -> None:
        super().__init__()
        self.num_actions = num_actions
        self.bf16 = bf16
        self.torso = NatureTorso(history_frames, frame_shape)
        self.head = QHead(self.torso.out_features, num_actions)
        if bf16:
            self.torso.to(memory_format=torch.channels_last)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(frames))

    def features(self, frames: torch.Tensor) -> torch.Tensor:
        """The torso's output, the last hidden layer (B, 512) in float32: what the head reads."""
        if not self.bf16:
            return self.torso(frames)
        with torch.autocast(frames.device.type, dtype=torch.bfloat16):
            features = self.torso(frames.contiguous(memory_format=torch.channels_last))
        return features.float()


BF16_CPU_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})


def cpu_has_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether this CPU computes bfloat16 natively: AMX tiles or AVX-512 BF16 (read from Linux's cpuinfo)."""
    try:
        with open(cpuinfo) as f:
            return any(line.startswith("flags") and not BF16_CPU_FLAGS.isdisjoint(line.split()) for line in f)
    except OSError:
        return False


def use_bf16(precision: str, device: torch.device) -> bool:
    """Resolve the `precision` setting: `auto` means bfloat16 on a CPU with native bfloat16, float32 elsewhere."""
    if precision == "auto":
        return device.type == "cpu" and cpu_has_bf16()
    return precision == "bf16"
