"""Tests for the Nature CNN (atari_dqn.learning.networks).

The architecture is Mnih et al. 2015 (Extended Data Table 1 / Methods): conv 32x8x8 stride 4,
conv 64x4x4 stride 2, conv 64x3x3 stride 1, fc 512, linear to one value per action, ReLU after
every hidden layer, no padding. Inputs are uint8 frames in [0, 255] scaled to [0, 1].
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from atari_dqn.learning.networks import NatureTorso, PlainHead, QNetwork, cpu_has_bf16, use_bf16

B = 2  # tiny batches: the machine is shared


def _frames(batch: int = B, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, 4, 84, 84), dtype=torch.uint8, generator=g)


def _layers(net: QNetwork) -> list[nn.Module]:
    """The network's modules in forward order, containers left out."""
    return [m for m in net.modules() if not isinstance(m, (nn.Sequential, NatureTorso, PlainHead, QNetwork))]


# --------------------------------------------------------------------------- architecture
@pytest.mark.parametrize("num_actions", [6, 18])
def test_layers_are_exactly_the_nature_architecture(num_actions):
    net = QNetwork(num_actions)
    layers = _layers(net)
    kinds = [type(m) for m in layers]
    assert kinds == [nn.Conv2d, nn.ReLU, nn.Conv2d, nn.ReLU, nn.Conv2d, nn.ReLU, nn.Flatten,
                     nn.Linear, nn.ReLU, nn.Linear]
    convs = [m for m in layers if isinstance(m, nn.Conv2d)]
    spec = [(4, 32, 8, 4), (32, 64, 4, 2), (64, 64, 3, 1)]  # (in, out, kernel, stride)
    for conv, (cin, cout, k, s) in zip(convs, spec):
        assert conv.in_channels == cin and conv.out_channels == cout
        assert conv.kernel_size == (k, k) and conv.stride == (s, s)
        assert conv.padding == (0, 0) and conv.dilation == (1, 1) and conv.groups == 1
        assert conv.bias is not None
    fc, head = [m for m in layers if isinstance(m, nn.Linear)]
    assert (fc.in_features, fc.out_features) == (7 * 7 * 64, 512)
    assert (head.in_features, head.out_features) == (512, num_actions)
    assert fc.bias is not None and head.bias is not None
    assert net.num_actions == num_actions
    assert net.torso.out_features == 7 * 7 * 64  # the torso is the three convolutions
    assert net.head.hidden_features == 512  # the head owns the 512-unit layer


def test_intermediate_shapes_84_to_20_to_9_to_7():
    net = QNetwork(6)
    shapes = []
    hooks = [m.register_forward_hook(lambda m, i, o: shapes.append(tuple(o.shape)))
             for m in net.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    with torch.no_grad():
        net(_frames())
    for h in hooks:
        h.remove()
    # (84 - 8) / 4 + 1 = 20; (20 - 4) / 2 + 1 = 9; (9 - 3) / 1 + 1 = 7
    assert shapes == [(B, 32, 20, 20), (B, 64, 9, 9), (B, 64, 7, 7), (B, 512), (B, 6)]


@pytest.mark.parametrize("num_actions", [1, 6, 18])
def test_output_shape_and_dtype_for_uint8_input(num_actions):
    net = QNetwork(num_actions)
    with torch.no_grad():
        q = net(_frames(3))
    assert q.shape == (3, num_actions)
    assert q.dtype == torch.float32
    assert torch.isfinite(q).all()


# Parameter count, by hand (weights + biases):
#   conv1: 4 in,  32 out, 8x8:  4 * 32 * 8 * 8  + 32  =     8,192 +  32 =     8,224
#   conv2: 32 in, 64 out, 4x4: 32 * 64 * 4 * 4  + 64  =    32,768 +  64 =    32,832
#   conv3: 64 in, 64 out, 3x3: 64 * 64 * 3 * 3  + 64  =    36,864 +  64 =    36,928
#   fc:    7 * 7 * 64 = 3,136 in, 512 out: 3,136 * 512 + 512 = 1,605,632 + 512 = 1,606,144
#   torso (the convs): 8,224 + 32,832 + 36,928 = 77,984
#   head:  fc 1,606,144 + 512 * A + A = 1,606,144 + 513 * A
#   A = 6:  1,684,128 + 3,078 = 1,687,206
#   A = 18: 1,684,128 + 9,234 = 1,693,362
@pytest.mark.parametrize("num_actions,expected", [(6, 1_687_206), (18, 1_693_362)])
def test_parameter_count_by_hand(num_actions, expected):
    net = QNetwork(num_actions)
    assert sum(p.numel() for p in net.parameters()) == expected
    assert sum(p.numel() for p in net.torso.parameters()) == 77_984
    assert sum(p.numel() for p in net.head.parameters()) == 1_606_144 + 513 * num_actions
    assert all(p.requires_grad for p in net.parameters())


# --------------------------------------------------------------------------- forward
def _reference_forward(net: QNetwork, x01: torch.Tensor) -> torch.Tensor:
    """The Nature forward pass in plain functional torch, on an input already in [0, 1]."""
    c1, c2, c3 = [m for m in net.modules() if isinstance(m, nn.Conv2d)]
    fc, head = [m for m in net.modules() if isinstance(m, nn.Linear)]
    h = F.relu(F.conv2d(x01, c1.weight, c1.bias, stride=4))
    h = F.relu(F.conv2d(h, c2.weight, c2.bias, stride=2))
    h = F.relu(F.conv2d(h, c3.weight, c3.bias, stride=1))
    h = F.relu(F.linear(h.reshape(len(h), -1), fc.weight, fc.bias))
    return F.linear(h, head.weight, head.bias)


def test_forward_divides_uint8_by_255():
    torch.manual_seed(0)
    net = QNetwork(6)
    x = _frames(B, seed=1)
    with torch.no_grad():
        out = net(x)
        ref = _reference_forward(net, x.float() / 255.0)
        unscaled = _reference_forward(net, x.float())
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(out, unscaled, rtol=1e-3, atol=1e-3)


def test_uint8_255_equals_float_one_past_the_scaling():
    torch.manual_seed(0)
    net = QNetwork(6)
    white = torch.full((1, 4, 84, 84), 255, dtype=torch.uint8)
    with torch.no_grad():
        out = net(white)
        # Bypass the scaling: feed 1.0 straight into the convolutions.
        ones = torch.ones(1, 4, 84, 84)
        past_scaling = net.head.values(net.head.hidden(net.torso.convs(ones)))
        black = net(torch.zeros(1, 4, 84, 84, dtype=torch.uint8))
    torch.testing.assert_close(out, past_scaling, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out, _reference_forward(net, ones), rtol=1e-5, atol=1e-6)
    assert not torch.allclose(out, black)  # the input does reach the output


def test_batch_items_are_independent():
    net = QNetwork(6)
    x = _frames(3, seed=2)
    with torch.no_grad():
        together = net(x)
        alone = torch.cat([net(x[i:i + 1]) for i in range(3)])
    torch.testing.assert_close(together, alone, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- init
def _fan_in(m: nn.Module) -> int:
    if isinstance(m, nn.Conv2d):
        return m.in_channels * m.kernel_size[0] * m.kernel_size[1]
    return m.in_features


@pytest.mark.parametrize("seed", [0, 1])
def test_default_init_within_torch7_bounds(seed):
    """Torch7's default (DeepMind's code): weights and biases uniform in +-1/sqrt(fan_in)."""
    torch.manual_seed(seed)
    net = QNetwork(18)
    layers = [m for m in net.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    fan_ins = [_fan_in(m) for m in layers]
    assert fan_ins == [4 * 8 * 8, 32 * 4 * 4, 64 * 3 * 3, 3136, 512]
    for m, fan_in in zip(layers, fan_ins):
        bound = 1.0 / math.sqrt(fan_in)
        for name, p in (("weight", m.weight), ("bias", m.bias)):
            assert p.abs().max().item() <= bound * (1 + 1e-6), (m, name)
            if p.numel() >= 1000:
                # Uniform on [-b, b]: it reaches near the bound, mean 0, std b / sqrt(3)
                # (so the scale is the Torch7 one, not something much smaller).
                assert p.abs().max().item() >= 0.95 * bound, (m, name)
                assert abs(p.mean().item()) < 0.1 * bound, (m, name)
                assert p.std().item() == pytest.approx(bound / math.sqrt(3), rel=0.05), (m, name)


def test_same_seed_same_init_different_seed_different_init():
    torch.manual_seed(3)
    a = QNetwork(6)
    torch.manual_seed(3)
    b = QNetwork(6)
    torch.manual_seed(4)
    c = QNetwork(6)
    for pa, pb, pc in zip(a.parameters(), b.parameters(), c.parameters()):
        assert torch.equal(pa, pb)
        assert not torch.equal(pa, pc)


def test_gradients_reach_every_parameter():
    net = QNetwork(6)
    net(_frames()).sum().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


# --------------------------------------------------------------------------- bfloat16 option
@pytest.mark.parametrize("distribution", ["none", "c51", "qr", "iqn"])
def test_bf16_network_matches_fp32_within_bfloat16_precision(distribution):
    from atari_dqn.learning.values import make_value

    value = make_value(make_config("nature", {"distribution": distribution}))
    torch.manual_seed(0)
    fp32 = QNetwork(6, value=value)
    torch.manual_seed(0)
    bf16 = QNetwork(6, bf16=True, value=value)
    assert all(p.dtype == torch.float32 for p in bf16.parameters())  # weights stay float32
    for a, b in zip(fp32.parameters(), bf16.parameters(), strict=True):
        assert torch.equal(a, b)  # same init, only the layout differs
    x = _frames(B, seed=3)
    with torch.no_grad():
        q32, q16 = fp32(x), bf16(x)
    assert q16.shape == (B, 6) and q16.dtype == torch.float32  # the head runs in float32
    scale = q32.abs().max().item()
    assert (q16 - q32).abs().max().item() <= 0.05 * scale + 1e-3
    # Loading fp32 weights into a bf16 network (and back) works: same keys and shapes.
    bf16.load_state_dict(fp32.state_dict())
    fp32.load_state_dict(bf16.state_dict())


@pytest.mark.parametrize("native", [True, False])
def test_use_bf16_resolves_the_precision_setting(monkeypatch, native):
    """auto: bf16 on a CPU that computes it natively, fp32 on one that does not and on a GPU;
    fp32 and bf16 are obeyed whatever the CPU."""
    import atari_dqn.learning.networks as networks

    monkeypatch.setattr(networks, "cpu_has_bf16", lambda cpuinfo="/proc/cpuinfo": native)
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert use_bf16("auto", cpu) is native
    assert use_bf16("auto", cuda) is False
    assert use_bf16("fp32", cpu) is False
    assert use_bf16("bf16", cpu) is True


@pytest.mark.parametrize("flags, expected", [
    ("fpu sse2 avx512f amx_bf16 amx_tile", True),   # Intel Sapphire Rapids and later
    ("fpu sse2 avx512f avx512_bf16", True),         # AMD Zen 4, Intel Cooper Lake
    ("fpu sse2 avx2 avx512f avx512bw", False),      # AVX-512 without bf16
])
def test_cpu_has_bf16_reads_the_cpu_flags(tmp_path, flags, expected):
    info = tmp_path / "cpuinfo"
    info.write_text(f"processor\t: 0\nmodel name\t: test\nflags\t\t: {flags}\n\n")
    assert cpu_has_bf16(str(info)) is expected
    assert cpu_has_bf16(str(tmp_path / "missing")) is False


# --------------------------------------------------------------------------- the successors' heads

from atari_dqn.config import make_config  # noqa: E402
from atari_dqn.learning.networks import DuelingHead, NoisyLinear, build_network  # noqa: E402


def test_dueling_head_is_value_plus_centred_advantage_by_hand():
    head = DuelingHead(8, 3)
    hidden = torch.randn(2, 1024)
    with torch.no_grad():
        v = head.value_out(hidden[:, :512])  # (2, 1)
        a = head.advantage_out(hidden[:, 512:])  # (2, 3)
        q = head.values(hidden)
    for i in range(2):
        for j in range(3):
            expected = v[i, 0] + a[i, j] - (a[i, 0] + a[i, 1] + a[i, 2]) / 3
            assert q[i, j].item() == pytest.approx(expected.item(), abs=1e-6)
    # The advantages are centred: the mean Q over actions is V itself.
    torch.testing.assert_close(q.mean(dim=1), v[:, 0])


def test_dueling_network_scales_the_gradient_into_the_torso_by_one_over_root_two():
    torch.manual_seed(0)
    net = QNetwork(4, dueling=True)
    x = _frames(1)
    features = net.torso(x).detach().requires_grad_(True)
    net.head.values(net.head.hidden(features)).sum().backward()
    unscaled = features.detach().requires_grad_(True)  # the same values, without the head's hook
    hidden = torch.cat([net.head.value_hidden(unscaled), net.head.advantage_hidden(unscaled)], dim=1)
    net.head.values(hidden).sum().backward()
    torch.testing.assert_close(features.grad, unscaled.grad / math.sqrt(2.0))


@pytest.mark.parametrize("rows", [4, 32])  # acting's few rows (two products) and a minibatch (the built weight)
def test_noisy_layer_noise_shapes_factorization_and_mean_weights(rows):
    from atari_dqn.learning.noisy import BUILD_MIN_ROWS

    assert (rows >= BUILD_MIN_ROWS) == (rows == 32)
    layer = NoisyLinear(5, 3, sigma0=0.5)
    assert layer.weight_sigma.shape == (3, 5) and layer.bias_sigma.shape == (3,)
    assert torch.allclose(layer.weight_sigma, torch.full((3, 5), 0.5 / math.sqrt(5)))
    bound = 1 / math.sqrt(5)
    assert layer.weight_mu.abs().max() <= bound and layer.bias_mu.abs().max() <= bound
    g = torch.Generator().manual_seed(1)
    layer.reset_noise(g)
    assert layer.noise_in.shape == (5,) and layer.noise_out.shape == (3,)  # p + q draws, not p * q
    # f(x) = sgn(x) sqrt|x| of standard normals, drawn in that order from the generator.
    raw = torch.randn(5, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(layer.noise_in, raw.sign() * raw.abs().sqrt())
    x = torch.randn(rows, 5)
    eps_w = torch.outer(layer.noise_out, layer.noise_in)
    expected = x @ (layer.weight_mu + layer.weight_sigma * eps_w).T + layer.bias_mu + layer.bias_sigma * layer.noise_out
    torch.testing.assert_close(layer(x), expected)
    # ... and the same gradients as that explicit weight
    explicit = [p.detach().clone().requires_grad_() for p in (layer.weight_mu, layer.weight_sigma,
                                                              layer.bias_mu, layer.bias_sigma)]
    weight = explicit[0] + explicit[1] * eps_w
    (x @ weight.T + explicit[2] + explicit[3] * layer.noise_out).square().sum().backward()
    layer(x).square().sum().backward()
    for got, want in zip((layer.weight_mu, layer.weight_sigma, layer.bias_mu, layer.bias_sigma), explicit):
        torch.testing.assert_close(got.grad, want.grad)
    noisy_out = layer(x)
    layer.reset_noise(g)
    assert not torch.allclose(layer(x), noisy_out)  # fresh noise, a different output
    layer.noise = False  # the mean weights: deterministic, whatever the noise
    mean = layer(x)
    layer.reset_noise(g)
    torch.testing.assert_close(layer(x), mean)
    torch.testing.assert_close(mean, x @ layer.weight_mu.T + layer.bias_mu)
    assert set(layer.state_dict()) == {"weight_mu", "weight_sigma", "bias_mu", "bias_sigma"}  # noise not saved


def test_same_noisy_weights_builds_once_for_the_update_and_never_serves_stale_ones(monkeypatch):
    from atari_dqn.learning import noisy

    layer = NoisyLinear(5, 3, sigma0=0.5)
    g = torch.Generator().manual_seed(2)
    layer.reset_noise(g)
    states, next_states = torch.randn(32, 5), torch.randn(32, 5)
    with torch.no_grad():
        want = layer(next_states)  # the same layer, noise and input, outside the block
    builds = []
    real = torch.addcmul
    monkeypatch.setattr(noisy.torch, "addcmul", lambda *a, **k: builds.append(1) or real(*a, **k))
    with noisy.same_noisy_weights([layer]):
        layer(states).sum().backward()  # the update's minibatch, with gradients: builds and keeps
        with torch.no_grad():
            got = layer(next_states)  # Double's choice of a*: served the kept weight
        assert len(builds) == 1
        torch.testing.assert_close(got, want, rtol=0, atol=0)
        layer.reset_noise(g)  # fresh noise inside the block: built again, never the old weight
        with torch.no_grad():
            fresh = layer(next_states)
        assert len(builds) == 2 and not torch.allclose(fresh, want)
    assert layer._kept is None  # nothing held past the block
    with torch.no_grad():
        layer(next_states)
        layer(next_states)
    assert len(builds) == 4  # outside it, each minibatch builds its own


def test_noisy_network_eval_mode_follows_noisy_eval():
    for setting, noise_in_eval in (("noise", True), ("mean", False)):
        net = build_network(make_config("noisy", {"noisy_eval": setting, "precision": "fp32"}), 6)
        assert net.noisy and len(net.noisy_layers) == 2
        assert net.noise_on and all(layer.noise for layer in net.noisy_layers)
        net.eval()
        assert net.noise_on is noise_in_eval
        assert all(layer.noise is noise_in_eval for layer in net.noisy_layers)
        net.train()
        assert all(layer.noise for layer in net.noisy_layers)


@pytest.mark.parametrize("agent,dueling,noisy", [("nature", False, False), ("dueling", True, False),
                                                 ("noisy", False, True)])
def test_build_network_makes_the_configured_head(agent, dueling, noisy):
    net = build_network(make_config(agent, {"precision": "fp32"}), 6)
    assert isinstance(net.head, DuelingHead if dueling else PlainHead)
    assert net.noisy is noisy
    assert net(_frames()).shape == (B, 6)
    assert net.features(_frames()).shape == (B, 1024 if dueling else 512)


def test_the_data_efficient_network_of_der():
    """van Hasselt et al. 2019 via Kaixhin/Rainbow: conv 32 5x5 s5 (84 -> 16), conv 64 5x5 s5 (16 -> 3),
    576 features, dueling streams of 256 units."""
    network = build_network(make_config("der"), 6)
    convs = [m for m in network.torso.modules() if isinstance(m, nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (4, 32, (5, 5), (5, 5)), (32, 64, (5, 5), (5, 5))]
    assert network.torso.out_features == 64 * 3 * 3 == 576
    head = network.head
    assert isinstance(head, DuelingHead) and head.hidden_features == 2 * 256
    assert head.advantage_out.out_features == 6 * 51 and head.value_out.out_features == 51
    assert all(isinstance(layer, NoisyLinear) for layer in (head.value_out, head.advantage_out))
    assert network(torch.zeros(2, 4, 84, 84, dtype=torch.uint8)).shape == (2, 6)


def test_weights_saved_before_the_head_owned_the_hidden_layer_still_load():
    """atari-dqn 0.1 and 0.2 named the 512-unit layer torso.fc.0 and the output head.linear."""
    net = QNetwork(6)
    renamed = {"head.hidden_layer.0.weight": "torso.fc.0.weight", "head.hidden_layer.0.bias": "torso.fc.0.bias",
               "head.out.weight": "head.linear.weight", "head.out.bias": "head.linear.bias"}
    old = {renamed.get(k, k): v.clone() for k, v in net.state_dict().items()}
    fresh = QNetwork(6)
    fresh.load_state_dict(old)
    x = _frames()
    with torch.no_grad():
        torch.testing.assert_close(fresh(x), net(x))


# --------------------------------------------------------------------------- shared output bias
@pytest.mark.parametrize("dueling", [False, True])
def test_a_shared_action_bias_is_one_number_that_no_action_difference_depends_on(dueling):
    """van Hasselt et al. 2016, tuned Double DQN: "a single shared bias for all action values in the
    top layer". Moving that one number moves every Q(s, a) alike, so Q(s, a) - Q(s, b) stays."""
    torch.manual_seed(0)
    net = QNetwork(6, dueling=dueling, shared_action_bias=True)
    head = net.head
    if dueling:  # the value stream's bias is the shared one; the advantages have none
        assert head.advantage_out.bias is None and head.value_out.bias.shape == (1,)
        shared = head.value_out.bias
    else:
        assert head.out.bias is None and head.out_bias.shape == (1,)
        shared = head.out_bias
    per_action = sum(p.numel() for p in QNetwork(6, dueling=dueling).parameters())
    assert sum(p.numel() for p in net.parameters()) == per_action - 6 + (0 if dueling else 1)
    x = _frames()
    with torch.no_grad():
        q = net(x)
        shared.add_(3.0)
        moved = net(x)
    torch.testing.assert_close(moved - q, torch.full_like(q, 3.0))
    torch.testing.assert_close(moved - moved[:, :1], q - q[:, :1])


def test_the_double_preset_shares_its_output_bias_and_the_others_do_not():
    assert make_config("double").shared_action_bias
    for agent in ("nature", "dueling", "prioritized", "c51", "rainbow"):
        config = make_config(agent, {"precision": "fp32"})
        assert not config.shared_action_bias, agent
    net = build_network(make_config("double", {"precision": "fp32"}), 6)
    assert net.head.out.bias is None and net.head.out_bias.shape == (1,)
    c51 = build_network(make_config("c51", {"precision": "fp32", "shared_action_bias": True}), 6)
    assert c51.head.out_bias.shape == (51,)  # one per atom, shared by the actions
    assert c51(_frames()).shape == (B, 6)


def test_a_shared_bias_with_noisy_layers_is_refused():
    from atari_dqn.errors import UserError

    with pytest.raises(UserError, match="shared_action_bias is built for plain output layers, not noisy"):
        make_config("noisy", {"shared_action_bias": True})


def test_a_model_with_a_shared_bias_round_trips_and_one_saved_before_the_switch_still_loads(tmp_path):
    import json

    from safetensors.torch import save_file

    from atari_dqn.runs.checkpoint import CHECKSUM_KEY, MODEL_FORMAT, _checksum, load_model, save_model

    config = make_config("double", {"precision": "fp32"})
    net = build_network(config, 6)
    save_model(tmp_path / "shared.safetensors", net, config, 6)
    tensors, loaded, actions = load_model(tmp_path / "shared.safetensors")
    assert loaded.shared_action_bias and "head.out_bias" in tensors and "head.out.bias" not in tensors
    fresh = build_network(loaded, actions)
    fresh.load_state_dict(tensors, strict=True)
    x = _frames()
    with torch.no_grad():
        assert torch.equal(fresh(x), net(x))

    # a double run's model written before the setting existed: per-action biases, no key in its config
    old_net = build_network(config.replace(shared_action_bias=False), 6)
    old_tensors = {k: v.contiguous() for k, v in old_net.state_dict().items()}
    old_config = {k: v for k, v in config.to_dict().items() if k != "shared_action_bias"}
    metadata = {"format": MODEL_FORMAT, "config": json.dumps(old_config), "num_actions": "6"}
    metadata[CHECKSUM_KEY] = _checksum(old_tensors, metadata)
    save_file(old_tensors, str(tmp_path / "old.safetensors"), metadata=metadata)
    tensors, loaded, actions = load_model(tmp_path / "old.safetensors")
    assert not loaded.shared_action_bias
    played = build_network(loaded, actions)
    played.load_state_dict(tensors, strict=True)
    with torch.no_grad():
        assert torch.equal(played(x), old_net(x))
