"""The value heads (atari_dqn.learning.values) and the network parts they need: C51's projection worked
by hand and against Algorithm 1's loop, the quantile Huber loss against its formula, IQN's
fractions and cosine embedding, and each head wired through the agent and the network."""

import math

import numpy as np
import pytest
import torch

from atari_dqn.config import make_config
from atari_dqn.learning.agent import Agent
from atari_dqn.learning.networks import QNetwork, TauEmbedding
from atari_dqn.learning.replay import Batch
from atari_dqn.learning.values import (
    CategoricalValue,
    ImplicitQuantileValue,
    QuantileValue,
    ScalarValue,
    quantile_huber_loss,
)

CPU = torch.device("cpu")


# --------------------------------------------------------------------------- C51's projection
def project(value: CategoricalValue, probs, returns, discounts) -> torch.Tensor:
    return value.project(torch.tensor(probs, dtype=torch.float32), torch.tensor(returns, dtype=torch.float32),
                         torch.tensor(discounts, dtype=torch.float32))


def brute_force_projection(value: CategoricalValue, probs: np.ndarray, returns: np.ndarray,
                           discounts: np.ndarray) -> np.ndarray:
    """Bellemare et al. 2017, Algorithm 1, one sample and one atom at a time."""
    z = np.linspace(value.v_min, value.v_max, value.outputs)
    out = np.zeros_like(probs, dtype=np.float64)
    for i in range(len(probs)):
        for j in range(value.outputs):
            tz = min(max(returns[i] + discounts[i] * z[j], value.v_min), value.v_max)
            b = (tz - value.v_min) / value.delta
            low, up = math.floor(b), math.ceil(b)
            if low == up:
                out[i, low] += probs[i, j]
            else:
                out[i, low] += probs[i, j] * (up - b)
                out[i, up] += probs[i, j] * (b - low)
    return out


def test_projection_by_hand_on_five_atoms():
    value = CategoricalValue(5, -2.0, 2.0)  # atoms -2, -1, 0, 1, 2
    # a point mass at 0 moved by r = 0.5: half on atom 0, half on atom 1
    torch.testing.assert_close(project(value, [[0, 0, 1, 0, 0]], [0.5], [1.0]), torch.tensor([[0, 0, 0.5, 0.5, 0]]))
    # uniform, r = 1, gamma = 0.5: the atoms move to 0, 0.5, 1, 1.5, 2
    torch.testing.assert_close(project(value, [[0.2] * 5], [1.0], [0.5]), torch.tensor([[0, 0, 0.3, 0.4, 0.3]]))


def test_projection_puts_what_falls_outside_the_support_on_its_edge_atoms():
    value = CategoricalValue(5, -2.0, 2.0)
    uniform = [[0.2] * 5] * 2
    torch.testing.assert_close(project(value, uniform, [10.0, -10.0], [0.99, 0.99]),
                               torch.tensor([[0, 0, 0, 0, 1.0], [1.0, 0, 0, 0, 0]]))
    # only the atoms beyond the edge are clipped: z + 1.5 is -0.5, 0.5, 1.5, 2.5, 3.5
    torch.testing.assert_close(project(value, uniform[:1], [1.5], [1.0]), torch.tensor([[0, 0.1, 0.2, 0.2, 0.5]]))


def test_a_terminal_target_is_a_point_mass_at_the_reward():
    value = CategoricalValue(51, -10.0, 10.0)
    probs = torch.softmax(torch.randn(3, 51), dim=1)
    target = value.project(probs, torch.tensor([0.0, 1.2, -3.6]), torch.zeros(3))
    for row, atom in zip(target, (25, 28, 16)):  # -10 + 0.4 * atom
        assert row[atom] == pytest.approx(1.0, abs=1e-5) and row.sum() == pytest.approx(1.0, abs=1e-6)
    # a reward between two atoms: its mass split so that the mean is the reward
    between = value.project(probs[:1], torch.tensor([1.0]), torch.zeros(1))
    assert (between[0] * value.support).sum().item() == pytest.approx(1.0, abs=1e-5)
    assert between[0, 27].item() == pytest.approx(0.5, abs=1e-5) and between[0, 28].item() == pytest.approx(0.5, abs=1e-5)


def test_vectorized_projection_equals_the_loop_of_algorithm_1_and_keeps_the_mass():
    rng = np.random.default_rng(0)
    for atoms, v_min, v_max in ((51, -10.0, 10.0), (11, -1.0, 3.0), (2, 0.0, 1.0)):
        value = CategoricalValue(atoms, v_min, v_max)
        probs = rng.dirichlet(np.ones(atoms), size=64)
        returns = rng.normal(0, 4, size=64) * (rng.random(64) < 0.8)
        discounts = np.where(rng.random(64) < 0.2, 0.0, 0.99 ** rng.integers(1, 4, size=64))
        fast = value.project(torch.tensor(probs), torch.tensor(returns), torch.tensor(discounts)).numpy()
        np.testing.assert_allclose(fast, brute_force_projection(value, probs, returns, discounts), atol=1e-9)
        np.testing.assert_allclose(fast.sum(axis=1), 1.0, atol=1e-9)
        assert (fast >= 0).all()


def test_c51_q_is_the_mean_of_the_distribution_and_its_loss_the_cross_entropy():
    value = CategoricalValue(5, -2.0, 2.0)
    logits = torch.tensor([[0.0, 1.0, 2.0, 0.5, -1.0]])
    p = torch.softmax(logits, dim=1)
    assert value.q(logits).item() == pytest.approx((p * torch.tensor([-2.0, -1, 0, 1, 2])).sum().item())
    target = torch.tensor([[0.0, 0.0, 0.5, 0.5, 0.0]])
    assert value.loss(logits, target).item() == pytest.approx(-(0.5 * p[0, 2].log() + 0.5 * p[0, 3].log()).item())


# --------------------------------------------------------------------------- the quantile Huber loss
def direct_quantile_huber(theta: np.ndarray, taus: np.ndarray, targets: np.ndarray, kappa: float) -> np.ndarray:
    """Dabney et al. 2018a, eq. 9-10, one pair at a time: sum_i (1/N') sum_j rho^kappa_tau_i(T_j - theta_i)."""
    out = np.zeros(len(theta))
    for b in range(len(theta)):
        for i in range(theta.shape[1]):
            for j in range(targets.shape[1]):
                u = targets[b, j] - theta[b, i]
                huber = 0.5 * u * u if abs(u) <= kappa else kappa * (abs(u) - 0.5 * kappa)
                out[b] += abs(taus[b, i] - (1.0 if u < 0 else 0.0)) * huber / kappa / targets.shape[1]
    return out


@pytest.mark.parametrize("kappa", [1.0, 0.3, 5.0])
def test_quantile_huber_loss_is_its_formula(kappa):
    rng = np.random.default_rng(1)
    theta, targets = rng.normal(0, 2, (4, 7)), rng.normal(0, 2, (4, 5))
    taus = rng.random((4, 7))
    got = quantile_huber_loss(torch.tensor(theta), torch.tensor(taus), torch.tensor(targets), kappa).numpy()
    np.testing.assert_allclose(got, direct_quantile_huber(theta, taus, targets, kappa), rtol=1e-10)
    # QR-DQN's fixed fractions (2i + 1) / 2N, shared by every sample
    value = QuantileValue(7, kappa)
    fixed = np.tile((np.arange(7) + 0.5) / 7, (4, 1))
    np.testing.assert_allclose(value.loss(torch.tensor(theta, dtype=torch.float32),
                                          torch.tensor(targets, dtype=torch.float32)).numpy(),
                               direct_quantile_huber(theta, fixed, targets, kappa), rtol=1e-5)


def test_quantile_loss_pulls_each_quantile_toward_its_fraction():
    """Minimising the loss over one set of targets puts quantile i at the tau_i-quantile of the targets."""
    targets = torch.arange(101, dtype=torch.float32)[None, :]  # 0..100: the tau-quantile is 100 tau
    theta = torch.zeros(1, 4, requires_grad=True)
    value = QuantileValue(4, kappa=0.01)
    optimizer = torch.optim.Adam([theta], lr=0.5)
    for _ in range(3000):
        optimizer.zero_grad()
        value.loss(theta, targets).sum().backward()
        optimizer.step()
    np.testing.assert_allclose(theta.detach().numpy()[0], [12.5, 37.5, 62.5, 87.5], atol=1.5)


# --------------------------------------------------------------------------- IQN
def test_iqn_draws_its_fractions_from_the_generator_it_is_given():
    value = ImplicitQuantileValue(tau_samples=8, target_tau_samples=6, acting_tau_samples=3)
    a = value.draw_taus(5, 8, torch.Generator().manual_seed(4))
    b = value.draw_taus(5, 8, torch.Generator().manual_seed(4))
    assert a.shape == (5, 8) and torch.equal(a, b) and (a >= 0).all() and (a < 1).all()
    assert not torch.equal(a, value.draw_taus(5, 8, torch.Generator().manual_seed(5)))


def test_the_tau_embedding_is_relu_of_a_linear_map_of_cosines():
    embedding = TauEmbedding(4, 3)
    taus = torch.tensor([[0.0, 0.25], [0.5, 0.9]])
    cosines = torch.stack([torch.cos(math.pi * i * taus) for i in range(4)], dim=-1)  # i = 0..n-1
    expected = torch.relu(cosines @ embedding.linear.weight.T + embedding.linear.bias)
    torch.testing.assert_close(embedding(taus), expected)
    assert embedding(taus).shape == (2, 2, 3)


def iqn_agent(**overrides) -> Agent:
    return Agent(6, make_config("iqn", {"precision": "fp32", "iqn_tau_samples": 5, "iqn_target_tau_samples": 7,
                                        "iqn_acting_tau_samples": 3, **overrides}), CPU)


def frames(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 4, 84, 84), dtype=np.uint8)


def batch_of(n: int, seed: int = 3, discounts=None) -> Batch:
    rng = np.random.default_rng(seed)
    return Batch(states=frames(n), actions=rng.integers(0, 6, n), returns=rng.normal(size=n).astype(np.float32),
                 discounts=np.full(n, 0.99, np.float32) if discounts is None else np.asarray(discounts, np.float32),
                 next_states=frames(n, 1), streams=np.zeros(n, np.int64), slots=np.arange(n))


def test_k_fractions_choose_actions_and_n_n_prime_make_the_loss():
    agent = iqn_agent()
    rows_seen: list[int] = []
    hidden = agent.online.head.hidden_layer
    handle = hidden.register_forward_hook(lambda module, inputs, out: rows_seen.append(len(inputs[0])))
    agent.act(frames(2), epsilon=0.0)
    assert rows_seen == [2 * 3]  # K = 3 fractions for each of the 2 envs
    assert agent.online.acting_taus.shape == (3,)

    shapes = {}
    loss = agent.value.loss
    agent.value.loss = lambda predicted, targets, taus: (shapes.update(p=predicted.shape, t=targets.shape,
                                                                       taus=taus.shape), loss(predicted, targets, taus))[1]
    rows_seen.clear()
    target_rows: list[int] = []
    agent.target.head.hidden_layer.register_forward_hook(lambda m, i, o: target_rows.append(len(i[0])))
    agent.learn(batch_of(4))
    handle.remove()
    assert shapes == {"p": (4, 5), "t": (4, 7), "taus": (4, 5)}  # N = 5 predicted, N' = 7 target quantiles
    assert rows_seen == [4 * 5] and sorted(target_rows) == [4 * 3, 4 * 7]  # the target picks a* with K


def test_iqn_acting_taus_are_fresh_each_step_and_reproducible_from_the_agent_generator():
    a, b = iqn_agent(), iqn_agent()
    obs = frames(2)
    a.act(obs, 0.0)
    first = a.online.acting_taus.clone()
    a.act(obs, 0.0)
    assert not torch.equal(first, a.online.acting_taus)
    b.act(obs, 0.0)
    assert torch.equal(first, b.online.acting_taus)


# --------------------------------------------------------------------------- heads through the network
@pytest.mark.parametrize("dueling", [False, True])
@pytest.mark.parametrize("value", [ScalarValue(), CategoricalValue(7), QuantileValue(9),
                                   ImplicitQuantileValue(4, 4, 3, 8)], ids=["none", "c51", "qr", "iqn"])
def test_every_head_gives_outputs_per_action_and_q_as_their_reading(value, dueling):
    torch.manual_seed(0)
    network = QNetwork(5, value=value, dueling=dueling).eval()
    x = torch.as_tensor(frames(3))
    with torch.no_grad():
        out = network.outputs(x)
        per_action = 3 if value.embedding_dim else value.outputs  # IQN: one per acting tau
        assert out.shape == (3, 5, per_action)
        torch.testing.assert_close(network(x), value.q(out))
        features, q = network.features_and_q(x)
        assert features.shape == (3, network.head.hidden_features)
        torch.testing.assert_close(q, network(x))


def test_dueling_combines_value_and_advantage_for_each_atom():
    torch.manual_seed(0)
    network = QNetwork(3, value=CategoricalValue(4), dueling=True)
    head = network.head
    hidden = torch.randn(2, 1024)
    v = head.value_out(hidden[:, :512]).view(2, 1, 4)
    a = head.advantage_out(hidden[:, 512:]).view(2, 3, 4)
    torch.testing.assert_close(head.values(hidden).view(2, 3, 4), v + a - a.mean(dim=1, keepdim=True))


@pytest.mark.parametrize("preset", ["c51", "qrdqn", "iqn", "rainbow"])
def test_distributional_agents_learn_with_their_loss_as_priority_and_mean_q(preset):
    agent = Agent(6, make_config(preset, {"precision": "fp32"}), CPU)
    batch = batch_of(4)
    before = [p.clone() for p in agent.online.parameters()]
    learned = agent.learn(batch)
    assert learned.priorities.shape == (4,) and (learned.priorities > 0).all()
    assert learned.loss.item() == pytest.approx(learned.priorities.sum().item(), rel=1e-5)  # unweighted here
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.online.parameters()))
    assert math.isfinite(learned.mean_q.item())


def test_c51_agent_targets_a_terminal_at_the_reward_and_double_picks_the_online_argmax():
    agent = Agent(3, make_config("c51", {"precision": "fp32", "double": True, "c51_atoms": 5,
                                         "c51_v_min": -2.0, "c51_v_max": 2.0}), CPU)
    with torch.no_grad():
        for net, prefer in ((agent.online, 2), (agent.target, 0)):
            net.head.out.weight.zero_()
            logits = torch.full((3, 5), -20.0)
            logits[:, 1] = 0.0  # every action: all mass on atom -1 ...
            logits[prefer] = -20.0
            logits[prefer, 3] = 0.0  # ... except the preferred one: atom +1
            net.head.out.bias.copy_(logits.flatten())
    n = 2
    s, s2 = torch.as_tensor(frames(n)), torch.as_tensor(frames(n, 1))
    y = agent.targets(s, torch.zeros(n, dtype=torch.long), torch.tensor([1.0, 1.0]), torch.tensor([0.0, 1.0]), s2)
    torch.testing.assert_close(y[0], torch.tensor([0.0, 0, 0, 1, 0]), atol=1e-6, rtol=0)  # terminal: r = 1
    # double: a* = 2 (the online net's), whose target distribution is all on -1: 1 + (-1) = 0
    torch.testing.assert_close(y[1], torch.tensor([0.0, 0, 1, 0, 0]), atol=1e-6, rtol=0)


def test_the_mean_loss_reduction_averages_the_weighted_per_sample_losses():
    summed = Agent(6, make_config("nature", {"precision": "fp32"}), CPU)
    mean = Agent(6, make_config("nature", {"precision": "fp32", "loss_reduction": "mean",
                                           "optimizer": "adam"}), CPU)
    sgd = {}
    for name, agent in (("sum", summed), ("mean", mean)):
        agent.optimizer = torch.optim.SGD(agent.online.parameters(), lr=1.0)
        agent.learn(batch_of(8))
        sgd[name] = [p.detach().clone() for p in agent.online.parameters()]
    start = Agent(6, make_config("nature", {"precision": "fp32"}), CPU)
    for s, m, p0 in zip(sgd["sum"], sgd["mean"], start.online.parameters()):
        torch.testing.assert_close((s - p0) / 8, m - p0, atol=1e-6, rtol=1e-4)
