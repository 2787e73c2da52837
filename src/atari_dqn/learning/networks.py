"""The Nature CNN torso, the value heads, and `build_network`, the one place a network is built.

A Q-network is a torso (the three convolutions: pixels to 3,136 features; or the two of the
data-efficient network, van Hasselt et al. 2019: 576 features) followed by a head (the 512-unit
hidden layer, 256 for the data-efficient agent, and the output). The head is what the successors
change:

- `plain`: fc 512, ReLU, linear to one value per action (Mnih et al. 2015);
- `dueling`: a value stream and an advantage stream of 512 units each, combined as
  Q = V + (A - mean_a A) (Wang et al. 2016), with the gradient entering the torso scaled by
  1/sqrt(2) as the paper did;
- either with `noisy` linear layers: factorized Gaussian noise on every weight and bias
  (Fortunato et al. 2018), redrawn by `reset_noise` from a generator the caller owns;
- either with a `shared_bias` (van Hasselt et al. 2016's tuned Double DQN: "a single shared bias
  for all action values in the top layer"): the plain head's output layer has one bias for all
  actions (one per output, M, shared by the A actions) instead of one per action, so the
  actions' values differ only through their weights. In a dueling head the value stream already
  is that shared term; there the advantage layer loses its per-action biases (a shared one would
  cancel in A - mean A).

With `layer_norm` (PQN, Gallici et al. 2024) a LayerNorm comes before every ReLU: after each
convolution (over its channels at each position, or over channels x height x width) and after
the head's hidden layer.

The head gives M numbers per action, as the value head (`values.py`: none, c51, qr, iqn) asks:
one Q, 51 atoms' logits, 200 quantiles. IQN puts a `TauEmbedding` between torso and head: the
torso's features are multiplied by an embedding of each fraction tau, and the head runs once per
(state, tau) pair (Dabney et al. 2018b, eq. 4).

PyTorch's default layer initialisation, uniform in +-1/sqrt(fan_in) for weights and biases, is
the same as the Torch7 default that DeepMind's released DQN code used.

On the CPU the convolutions run on channels-last tensors (oneDNN's fast layout: the Nature
torso's forward and backward take 1.35x less time in float32 on a 2-core AVX2 EPYC). On CPUs with
native bfloat16 (AMX, or AVX-512 BF16) the torso and the head's hidden layer can also run in
bfloat16 autocast, about 1.4x more updates per second on this project's machines; the head's
output layer and everything after it (targets, loss) stay float32.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from atari_dqn.learning.noisy import NoisyLinear
from atari_dqn.learning.patches import conv_hwc, is_batched
from atari_dqn.learning.values import ScalarValue, ValueHead, make_value

HIDDEN_UNITS = 512


class ConvNorm(nn.Module):
    """LayerNorm of a convolution's output (B, C, H, W), before its ReLU (PQN): over the C channels at
    each position (`channels`, purejaxql's flax LayerNorm on NHWC) or over all of C x H x W (`chw`,
    CleanRL's); a learned scale and offset per normalized element, as nn.LayerNorm has."""

    def __init__(self, mode: str, channels: int, height: int, width: int) -> None:
        super().__init__()
        self.mode = mode
        self.norm = nn.LayerNorm((channels,) if mode == "channels" else (channels, height, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.mode == "channels":  # on channels-last memory the permuted tensor is already contiguous
            return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        return self.norm(x)


class ConvTorso(nn.Module):
    """Convolutions with a ReLU after each (and, with `layer_norm`, a LayerNorm before it), flattened:
    uint8 observations (B, history, *frame) to features (B, out_features). An Atari frame is (84, 84)
    in [0, 255], scaled to [0, 1]; a MinAtar frame is (channels, 10, 10) of 0/1, read as it is. The
    history and channel axes are one."""

    def __init__(self, layers: list[tuple[int, int, int]], history_frames: int = 4,
                 frame_shape: tuple[int, ...] = (84, 84), *, padding: int = 0, scale: float = 1 / 255,
                 layer_norm: str = "none") -> None:
        super().__init__()
        modules: list[nn.Module] = []
        channels = history_frames * (frame_shape[0] if len(frame_shape) == 3 else 1)
        self.input_shape = (channels, *frame_shape[-2:])
        self.scale = scale
        shape = self.input_shape
        for out_channels, kernel, stride in layers:
            conv = nn.Conv2d(channels, out_channels, kernel_size=kernel, stride=stride, padding=padding)
            shape = (out_channels, *((size + 2 * padding - kernel) // stride + 1 for size in shape[1:]))
            modules += [conv, *([ConvNorm(layer_norm, *shape)] if layer_norm != "none" else []), nn.ReLU()]
            channels = out_channels
        self.convs = nn.Sequential(*modules, nn.Flatten())
        self.memory_format = torch.contiguous_format  # channels_last: set by QNetwork with the weights'
        self.out_features = math.prod(shape)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        if frames.dim() != 4:  # (B, history, channels, H, W): history and channels as one axis
            frames = frames.reshape(len(frames), *self.input_shape)
        # one copy into the weights' dtype (float32; float64 in tests) and layout, then scaled in place
        # (a seed batch's slice inside vmap is 5-D underneath: it keeps torch's default layout)
        layout = torch.contiguous_format if is_batched(frames) else self.memory_format
        x = frames.to(self.convs[0].weight.dtype, memory_format=layout)
        return self.convs(x if self.scale == 1 else x.mul_(self.scale))


class NatureTorso(ConvTorso):
    """conv 32x8x8 s4, conv 64x4x4 s2, conv 64x3x3 s1 (Mnih et al. 2015): 3,136 features from 84x84."""

    def __init__(self, history_frames: int = 4, frame_shape: tuple[int, ...] = (84, 84), layer_norm: str = "none") -> None:
        super().__init__([(32, 8, 4), (64, 4, 2), (64, 3, 1)], history_frames, frame_shape, layer_norm=layer_norm)


class DataEfficientTorso(ConvTorso):
    """conv 32x5x5 s5, conv 64x5x5 s5: 576 features from 84x84 (van Hasselt et al. 2019, the network
    that Kaixhin/Rainbow's `data-efficient` architecture builds for DER)."""

    def __init__(self, history_frames: int = 4, frame_shape: tuple[int, ...] = (84, 84), layer_norm: str = "none") -> None:
        super().__init__([(32, 5, 5), (64, 5, 5)], history_frames, frame_shape, layer_norm=layer_norm)


class MinAtarTorso(ConvTorso):
    """conv 16x3x3 s1 unpadded on MinAtar's (channels, 10, 10) states of 0/1: 1,024 features (Young
    & Tian 2019). The convolution is one matrix product over unfolded patches (`patches.py`: 3x
    faster than oneDNN at this size), its features position-major."""

    padding = 0

    def __init__(self, history_frames: int = 1, frame_shape: tuple[int, ...] = (4, 10, 10),
                 layer_norm: str = "none") -> None:
        super().__init__([(16, 3, 1)], history_frames, frame_shape, padding=self.padding, scale=1.0,
                         layer_norm=layer_norm)
        self.normed = layer_norm != "none"  # then convs[1] is the ConvNorm

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        conv = self.convs[0]
        x = frames.reshape(len(frames), *self.input_shape)
        features = conv_hwc(x, conv.weight, conv.bias, self.padding, self.scale)  # (B, H * W * C), position-major
        if self.normed:
            norm = self.convs[1].norm
            if self.convs[1].mode == "channels":
                features = F.layer_norm(features.view(len(x), -1, conv.out_channels), norm.normalized_shape,
                                        norm.weight, norm.bias).view(len(x), -1)
            else:  # the (C, H, W) scale and offset, in the features' (H, W, C) order
                order = (1, 2, 0)
                features = F.layer_norm(features, (features.shape[1],), norm.weight.permute(order).reshape(-1),
                                        norm.bias.permute(order).reshape(-1))
        return F.relu(features)


class MinAtarSameTorso(MinAtarTorso):
    """conv 16x3x3 s1 with SAME padding: 1,600 features (Dopamine's MinAtar networks, Revisiting Rainbow)."""

    padding = 1


CHANNELS_LAST_TORSOS = ("nature", "data-efficient")  # the MinAtar torsos multiply patches instead
TORSOS = {"nature": NatureTorso, "data-efficient": DataEfficientTorso, "minatar": MinAtarTorso,
          "minatar-same": MinAtarSameTorso}


def _linear(in_features: int, out_features: int, noisy_sigma0: float | None) -> nn.Module:
    return nn.Linear(in_features, out_features) if noisy_sigma0 is None else \
        NoisyLinear(in_features, out_features, noisy_sigma0)


def _hidden_layer(in_features: int, units: int, noisy_sigma0: float | None, layer_norm: bool = False) -> nn.Module:
    """fc `units` (+ LayerNorm over them) + ReLU, or nothing at all (0 units: the next layer reads the
    features themselves)."""
    if not units:
        return nn.Identity()
    return nn.Sequential(_linear(in_features, units, noisy_sigma0), *([nn.LayerNorm(units)] if layer_norm else []),
                         nn.ReLU())


class PlainHead(nn.Module):
    """fc 512 + ReLU (`hidden`), then a linear layer to M values per action (`values`: B, A * M).
    With `hidden_units` 0 there is no hidden layer: the output layer reads the torso's features.

    With `shared_bias` the output layer has no bias of its own; `out_bias` (M numbers, one for
    each output, drawn like a bias: uniform in +-1/sqrt(hidden units)) is added to every action's.
    """

    def __init__(self, in_features: int, num_actions: int, noisy_sigma0: float | None = None,
                 outputs_per_action: int = 1, hidden_units: int = HIDDEN_UNITS, *, shared_bias: bool = False,
                 layer_norm: bool = False) -> None:
        super().__init__()
        self.hidden_layer = _hidden_layer(in_features, hidden_units, noisy_sigma0, layer_norm)
        hidden_units = hidden_units or in_features
        self.outputs_per_action = outputs_per_action
        self.out_bias: nn.Parameter | None = None
        if shared_bias:
            if noisy_sigma0 is not None:
                raise ValueError("a shared output bias is built for plain linear layers, not noisy ones")
            self.out = nn.Linear(hidden_units, num_actions * outputs_per_action, bias=False)
            bound = 1.0 / math.sqrt(hidden_units)
            self.out_bias = nn.Parameter(torch.empty(outputs_per_action).uniform_(-bound, bound))
        else:
            self.out = _linear(hidden_units, num_actions * outputs_per_action, noisy_sigma0)
        self.hidden_features = hidden_units

    def hidden(self, features: torch.Tensor) -> torch.Tensor:
        return self.hidden_layer(features)

    def values(self, hidden: torch.Tensor) -> torch.Tensor:
        out = self.out(hidden)
        if self.out_bias is None:
            return out
        return (out.view(len(hidden), -1, self.outputs_per_action) + self.out_bias).view(len(hidden), -1)


class DuelingHead(nn.Module):
    """Two streams of fc 512 + ReLU; Q = V + (A - mean_a A) (Wang et al. 2016, eq. 9), for each
    of the M outputs per action (Rainbow combines the atoms' logits so).

    The hidden output is both streams side by side (B, 1024): value stream first. The gradient
    that flows back into the torso is scaled by 1/sqrt(2), as in the paper (section 4.2).

    With `shared_bias` the advantage layer has no biases: the value stream's bias is the one
    shared by all actions (one per-action bias shared by all would cancel in A - mean A).
    """

    def __init__(self, in_features: int, num_actions: int, noisy_sigma0: float | None = None,
                 outputs_per_action: int = 1, hidden_units: int = HIDDEN_UNITS, *, shared_bias: bool = False,
                 layer_norm: bool = False) -> None:
        super().__init__()
        self.value_hidden = _hidden_layer(in_features, hidden_units, noisy_sigma0, layer_norm)
        self.advantage_hidden = _hidden_layer(in_features, hidden_units, noisy_sigma0, layer_norm)
        hidden_units = hidden_units or in_features
        self.num_actions, self.outputs_per_action, self.units = num_actions, outputs_per_action, hidden_units
        self.value_out = _linear(hidden_units, outputs_per_action, noisy_sigma0)
        if shared_bias:
            if noisy_sigma0 is not None:
                raise ValueError("a shared output bias is built for plain linear layers, not noisy ones")
            self.advantage_out: nn.Module = nn.Linear(hidden_units, num_actions * outputs_per_action, bias=False)
        else:
            self.advantage_out = _linear(hidden_units, num_actions * outputs_per_action, noisy_sigma0)
        self.hidden_features = 2 * hidden_units

    def hidden(self, features: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled():  # the same numbers forward (x - x is 0), the gradient / sqrt(2) backward;
            # operations rather than a tensor hook, and not asked of `requires_grad`: both fail inside vmap
            fixed = features.detach()
            features = fixed + (features - fixed) / math.sqrt(2.0)
        return torch.cat([self.value_hidden(features), self.advantage_hidden(features)], dim=1)

    def values(self, hidden: torch.Tensor) -> torch.Tensor:
        rows, m = len(hidden), self.outputs_per_action
        value = self.value_out(hidden[:, :self.units]).view(rows, 1, m)
        advantage = self.advantage_out(hidden[:, self.units:]).view(rows, self.num_actions, m)
        return (value + advantage - advantage.mean(dim=1, keepdim=True)).view(rows, -1)


class TauEmbedding(nn.Module):
    """IQN's phi(tau) = ReLU(sum_i cos(pi i tau) w_i + b), i = 0..n-1 (Dabney et al. 2018b, eq. 4):
    fractions (B, T) to (B, T, features), which multiply the torso's features."""

    def __init__(self, embedding_dim: int, features: int) -> None:
        super().__init__()
        self.register_buffer("frequencies", torch.pi * torch.arange(embedding_dim, dtype=torch.float32),
                             persistent=False)
        self.linear = nn.Linear(embedding_dim, features)

    def forward(self, taus: torch.Tensor) -> torch.Tensor:
        return F.relu(self.linear(torch.cos(taus[..., None] * self.frequencies)))


HEADS = {"plain": PlainHead, "dueling": DuelingHead}

# Keys of networks saved before the head owned the 512-unit layer (atari-dqn 0.1 and 0.2).
_LEGACY_KEYS = {"torso.fc.0.weight": "head.hidden_layer.0.weight", "torso.fc.0.bias": "head.hidden_layer.0.bias",
                "head.linear.weight": "head.out.weight", "head.linear.bias": "head.out.bias"}


class QNetwork(nn.Module):
    """Torso and head: uint8 observations (B, history, 84, 84) to action values (B, A), and to
    the value head's M outputs per action (`outputs`: B, A, M)."""

    def __init__(self, num_actions: int, history_frames: int = 4,
                 frame_shape: tuple[int, int] = (84, 84), *, bf16: bool = False, dueling: bool = False,
                 noisy_sigma0: float | None = None, value: ValueHead | None = None, torso: str = "nature",
                 hidden_units: int = HIDDEN_UNITS, channels_last: bool | None = None,
                 shared_action_bias: bool = False, layer_norm: str = "none") -> None:
        super().__init__()
        self.num_actions = num_actions
        self.bf16 = bf16
        self.channels_last = bf16 if channels_last is None else channels_last
        self.value = ScalarValue() if value is None else value
        self.torso = TORSOS[torso](history_frames, frame_shape, layer_norm=layer_norm)
        self.tau_embedding: TauEmbedding | None = None
        if self.value.embedding_dim:  # IQN
            self.tau_embedding = TauEmbedding(self.value.embedding_dim, self.torso.out_features)
            acting = self.value.acting_tau_samples
            self.register_buffer("acting_taus", (torch.arange(acting, dtype=torch.float32) + 0.5) / acting,
                                 persistent=False)
        self.head = HEADS["dueling" if dueling else "plain"](self.torso.out_features, num_actions, noisy_sigma0,
                                                             self.value.outputs, hidden_units,
                                                             shared_bias=shared_action_bias,
                                                             layer_norm=layer_norm != "none")
        self.noisy_layers = [m for m in self.modules() if isinstance(m, NoisyLinear)]
        self.eval_noise = True  # noisy layers keep their noise in eval mode (build_network: config.noisy_eval)
        if self.channels_last:
            self.torso.to(memory_format=torch.channels_last)
            self.torso.memory_format = torch.channels_last

    @property
    def noisy(self) -> bool:
        return bool(self.noisy_layers)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """Action values (B, A): the value head's reading of the outputs (IQN: at the acting taus)."""
        return self.value.q(self.outputs(frames))

    def outputs(self, frames: torch.Tensor, taus: torch.Tensor | None = None) -> torch.Tensor:
        """The M numbers per action (B, A, M) the value head reads; IQN: one per fraction of
        `taus` (B, T), or of the acting taus when None."""
        return self._outputs(frames, self.features(frames, taus))

    def _outputs(self, frames: torch.Tensor, hidden: torch.Tensor) -> torch.Tensor:
        out = self.head.values(hidden)
        if self.tau_embedding is None:
            return out.view(len(frames), self.num_actions, -1)
        return out.view(len(frames), -1, self.num_actions).transpose(1, 2)

    def features(self, frames: torch.Tensor, taus: torch.Tensor | None = None) -> torch.Tensor:
        """The last hidden layer (B, 512; dueling: B, 1024; IQN: B * T rows) in float32: what the
        output layer reads."""
        if not self.bf16:
            return self._hidden(self.torso(frames), taus)
        with torch.autocast(frames.device.type, dtype=torch.bfloat16):
            hidden = self._hidden(self.torso(frames), taus)
        return hidden.float()

    def _hidden(self, features: torch.Tensor, taus: torch.Tensor | None) -> torch.Tensor:
        if self.tau_embedding is not None:
            if taus is None:
                taus = self.acting_taus.expand(len(features), -1)
            features = (features[:, None, :] * self.tau_embedding(taus)).flatten(0, 1)
        return self.head.hidden(features)

    def features_and_q(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The last hidden layer (B, H; IQN: averaged over the acting taus) and the action values (B, A)."""
        hidden = self.features(frames)
        q = self.value.q(self._outputs(frames, hidden))
        if self.tau_embedding is not None:
            hidden = hidden.view(len(frames), -1, hidden.shape[-1]).mean(dim=1)
        return hidden, q

    def reset_noise(self, generator: torch.Generator | None = None) -> None:
        """Fresh noise in every noisy layer (nothing for a network without them)."""
        for layer in self.noisy_layers:
            layer.reset_noise(generator)

    @torch.no_grad()
    def resample(self, generator: torch.Generator | None = None) -> None:
        """What acting draws afresh each step: the noisy layers' noise (when on) and IQN's acting taus."""
        if self.noise_on:
            self.reset_noise(generator)
        if self.tau_embedding is not None:
            self.acting_taus.copy_(self.value.draw_taus(1, len(self.acting_taus), generator)[0])

    @property
    def stochastic(self) -> bool:
        """Whether acting draws randomness of the network's own (noise in use, or IQN's taus)."""
        return self.noise_on or self.tau_embedding is not None

    @property
    def noise_on(self) -> bool:
        """Whether the noisy layers use their noise now (always in training; in eval, per `eval_noise`)."""
        return self.noisy and (self.training or self.eval_noise)

    def train(self, mode: bool = True) -> "QNetwork":
        super().train(mode)
        for layer in self.noisy_layers:
            layer.noise = mode or self.eval_noise
        return self

    def load_state_dict(self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False) -> Any:
        """Also reads the key names of networks saved before the head held the 512-unit layer."""
        if any(key in state_dict for key in _LEGACY_KEYS):
            state_dict = {_LEGACY_KEYS.get(key, key): value for key, value in state_dict.items()}
        return super().load_state_dict(state_dict, strict=strict, assign=assign)


def build_network(config: Any, num_actions: int, device: torch.device | str = "cpu") -> QNetwork:
    """The network a run of `config` trains, plays and exports: the only place one is built."""
    device = torch.device(device)
    bf16 = use_bf16(config.precision, device)
    network = QNetwork(num_actions, config.history_frames, config.frame_shape, bf16=bf16,
                       dueling=config.dueling, noisy_sigma0=config.noisy_sigma0 if config.noisy else None,
                       value=make_value(config), torso=config.torso, hidden_units=config.hidden_units,
                       channels_last=(bf16 or device.type == "cpu") and config.torso in CHANNELS_LAST_TORSOS,
                       shared_action_bias=config.shared_action_bias, layer_norm=config.layer_norm)
    network.eval_noise = config.noisy_eval == "noise"
    return network.to(device)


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
