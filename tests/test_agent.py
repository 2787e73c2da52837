"""Tests for the DQN agent (atari_dqn.learning.agent): the TD target, the target network, acting, state.

The update checked here is Mnih et al. 2015, Algorithm 1:

    y = r + discount * max_a' Q_target(s', a')     (discount = gamma^n, 0 after a terminal)
    loss = sum over the minibatch of Huber(y - Q(s, a)), delta 1
    one DeepMind RMSProp step on the online network

Batches are tiny (2-4 transitions of random uint8 states) and gradient steps few: the machine is
shared.
"""

from __future__ import annotations

import copy
import io

import numpy as np
import pytest
import torch

from atari_dqn.config import make_config
from atari_dqn.learning.agent import Agent, epsilon_greedy
from atari_dqn.learning.optimizers import DeepMindRMSprop
from atari_dqn.learning.replay import Batch

A = 6
CPU = torch.device("cpu")


def make_agent(seed: int = 0, num_actions: int = A, precision: str = "fp32", **overrides) -> Agent:
    """Float32 unless asked: `auto` would pick bfloat16 on CPUs with AMX, so results would depend
    on the machine. The main learning tests run in both precisions."""
    return Agent(num_actions, make_config(overrides={"seed": seed, "precision": precision, **overrides}), CPU)


PRECISIONS = pytest.mark.parametrize("precision", ["fp32", "bf16"])


def states(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(n, 4, 84, 84), dtype=np.uint8)


def make_batch(seed: int = 0, returns=(0.3, -2.5, 1.0, 4.0), discounts=(0.99, 0.5, 0.0, 0.9),
               actions=(0, 5, 2, 3), next_states: np.ndarray | None = None) -> Batch:
    b = len(returns)
    return Batch(
        states=states(b, seed),
        actions=np.asarray(actions, dtype=np.int64),
        returns=np.asarray(returns, dtype=np.float32),
        discounts=np.asarray(discounts, dtype=np.float32),
        next_states=states(b, seed + 1000) if next_states is None else next_states,
        streams=np.zeros(b, dtype=np.int64),
        slots=np.arange(b, dtype=np.int64),
    )


def huber(x: torch.Tensor) -> torch.Tensor:
    """Huber with delta 1, written out: 0.5 x^2 inside [-1, 1], |x| - 0.5 outside."""
    return torch.where(x.abs() <= 1.0, 0.5 * x * x, x.abs() - 0.5)


def params(net: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in net.parameters()]


def all_equal(xs, ys) -> bool:
    return all(torch.equal(x, y) for x, y in zip(xs, ys, strict=True))


def set_target_head_bias(agent: Agent) -> None:
    """Make the target network clearly different from the online one (and its max well defined)."""
    with torch.no_grad():
        agent.target.head.out.bias.copy_(torch.tensor([0.0, 2.0, -1.0, 0.5, 3.0, -2.0]))


# --------------------------------------------------------------------------- the TD target
@PRECISIONS
def test_learn_minimises_summed_huber_of_td_error_against_the_target_network(precision):
    agent = make_agent(seed=0, precision=precision, learning_rate=0.001, rmsprop_gradient_momentum=0.9,
                       rmsprop_squared_gradient_momentum=0.8, rmsprop_min_squared_gradient=0.02)
    set_target_head_bias(agent)
    batch = make_batch()
    s, s2 = torch.as_tensor(batch.states), torch.as_tensor(batch.next_states)
    a, r, d = torch.as_tensor(batch.actions), torch.as_tensor(batch.returns), torch.as_tensor(batch.discounts)
    idx = torch.arange(len(a))

    # My own computation, before the step, on a copy of the online network.
    mine = copy.deepcopy(agent.online)
    q = mine(s)[idx, a]
    with torch.no_grad():
        next_value = agent.target(s2).max(dim=1).values
        y = r + d * next_value
    td = (y - q).detach()
    expected = huber(y - q).sum()
    assert (td.abs() < 1).any() and (td.abs() > 1).any()  # both branches of the Huber loss are used

    # The alternatives a bug would give are all distinguishable from the right answer.
    with torch.no_grad():
        online_next = agent.online(s2).max(dim=1).values
        wrong = {
            "mean instead of sum": expected / len(a),
            "online net for s'": huber(r + d * online_next - q).sum(),
            "mean over a' instead of max": huber(r + d * agent.target(s2).mean(dim=1) - q).sum(),
            "squared error": (0.5 * (y - q) ** 2).sum(),
            "Q(s', a) instead of max": huber(r + d * agent.target(s2)[idx, a] - q).sum(),
        }
    for name, value in wrong.items():
        assert not torch.isclose(value, expected, rtol=1e-3), name

    # The step a correct learn takes: DeepMind RMSProp with the config's settings on that gradient.
    expected.backward()
    reference_opt = DeepMindRMSprop(mine.parameters(), lr=0.001, gradient_momentum=0.9,
                                    squared_gradient_momentum=0.8, min_squared_gradient=0.02)
    reference_opt.step()

    target_before = params(agent.target)
    loss, q_mean, _ = agent.learn(batch)
    assert loss.shape == () and not loss.requires_grad
    assert q_mean.shape == () and not q_mean.requires_grad
    torch.testing.assert_close(loss, expected.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(q_mean, q.detach().mean(), rtol=1e-5, atol=1e-6)
    for got, want in zip(agent.online.parameters(), mine.parameters(), strict=True):
        torch.testing.assert_close(got.detach(), want.detach(), rtol=1e-5, atol=1e-7)
    assert all_equal(params(agent.target), target_before)
    assert all(p.grad is None for p in agent.target.parameters())


@PRECISIONS
def test_discount_zero_ignores_the_next_state(precision):
    base = make_agent(seed=1, precision=precision)
    set_target_head_bias(base)
    first = states(2, 7)
    other = 255 - first
    # The next states do give different target values (so the check below is not vacuous).
    with torch.no_grad():
        v_first = base.target(torch.as_tensor(first)).max(dim=1).values
        v_other = base.target(torch.as_tensor(other)).max(dim=1).values
    assert not torch.equal(v_first, v_other)
    results = []
    for nxt in (first, other):
        agent = copy.deepcopy(base)
        batch = make_batch(seed=3, returns=(1.0, -0.5), discounts=(0.0, 0.0), actions=(1, 4), next_states=nxt)
        results.append((agent.learn(batch), params(agent.online)))
    (loss_a, q_a, _), after_a = results[0]
    (loss_b, q_b, _), after_b = results[1]
    assert torch.equal(loss_a, loss_b) and torch.equal(q_a, q_b)
    assert all_equal(after_a, after_b)


def test_discount_zero_loss_is_huber_of_return_minus_q():
    agent = make_agent(seed=2)
    batch = make_batch(seed=4, returns=(0.25, -3.0), discounts=(0.0, 0.0), actions=(2, 0))
    with torch.no_grad():
        q = agent.online(torch.as_tensor(batch.states))[torch.arange(2), torch.as_tensor(batch.actions)]
    expected = huber(torch.as_tensor(batch.returns) - q).sum()
    loss = agent.learn(batch).loss
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- the target network
@PRECISIONS
def test_target_network_is_frozen_during_learn_and_equal_to_online_after_sync(precision):
    agent = make_agent(seed=3, precision=precision)
    assert all_equal(params(agent.target), params(agent.online))  # starts as a copy
    assert not any(p.requires_grad for p in agent.target.parameters())
    target0, online0 = params(agent.target), params(agent.online)
    batch = make_batch(seed=5, returns=(1.0, -1.0), discounts=(0.99, 0.99), actions=(0, 3))

    agent.learn(batch)
    agent.learn(batch)
    assert all_equal(params(agent.target), target0)
    online1 = params(agent.online)
    for before, now in zip(online0, online1):
        assert not torch.equal(before, now)  # every online tensor moved

    agent.sync_target()
    assert all_equal(params(agent.target), online1)
    assert all(a is not b for a, b in zip(agent.target.parameters(), agent.online.parameters()))

    agent.learn(batch)  # the copy is independent: learning after a sync leaves the target alone
    assert all_equal(params(agent.target), online1)
    assert not all_equal(params(agent.online), online1)


@PRECISIONS
def test_repeated_learn_on_one_batch_drives_the_loss_down(precision):
    # The Nature settings but 4x the learning rate, so that six steps show a clear trend.
    agent = make_agent(seed=4, precision=precision, learning_rate=0.001)
    batch = make_batch(seed=6)
    losses = [agent.learn(batch)[0].item() for _ in range(6)]
    assert all(np.isfinite(losses))
    assert all(later < earlier for earlier, later in zip(losses, losses[1:])), losses
    assert losses[-1] < 0.95 * losses[0], losses


def test_optimizer_uses_the_config_settings():
    agent = make_agent(seed=0, learning_rate=0.0005, rmsprop_gradient_momentum=0.9,
                       rmsprop_squared_gradient_momentum=0.85, rmsprop_min_squared_gradient=0.03)
    assert isinstance(agent.optimizer, DeepMindRMSprop)
    (group,) = agent.optimizer.param_groups
    assert group["lr"] == 0.0005
    assert group["gradient_momentum"] == 0.9
    assert group["squared_gradient_momentum"] == 0.85
    assert group["min_squared_gradient"] == 0.03
    assert group["centered"] is True
    assert {id(p) for p in group["params"]} == {id(p) for p in agent.online.parameters()}
    assert make_agent(rmsprop_centered=False).optimizer.param_groups[0]["centered"] is False


def test_precision_setting_reaches_the_networks():
    assert make_agent(precision="fp32").online.bf16 is False
    bf16 = make_agent(precision="bf16")
    assert bf16.online.bf16 is True and bf16.target.bf16 is True
    assert all(p.dtype == torch.float32 for p in bf16.online.parameters())  # weights stay float32


def test_history_frames_sets_the_input_channels():
    agent = make_agent(seed=0, num_actions=3, history_frames=2)
    obs = np.random.default_rng(0).integers(0, 256, size=(2, 2, 84, 84), dtype=np.uint8)
    actions = agent.act(obs, 0.0)
    assert actions.shape == (2,) and ((0 <= actions) & (actions < 3)).all()


# --------------------------------------------------------------------------- acting
def _forbid_forward(agent: Agent, monkeypatch) -> None:
    def boom(*args, **kwargs):
        raise AssertionError("no forward pass should be needed at epsilon 1")
    monkeypatch.setattr(agent.online, "forward", boom)


def test_epsilon_one_is_uniform_over_all_actions_without_a_forward_pass(monkeypatch):
    agent = make_agent(seed=5)
    _forbid_forward(agent, monkeypatch)
    obs = states(16, 0)
    draws = []
    for _ in range(300):
        actions = agent.act(obs, 1.0)
        assert actions.shape == (16,)
        assert np.issubdtype(actions.dtype, np.integer)
        draws.append(actions)
    draws = np.concatenate(draws)
    assert draws.min() >= 0 and draws.max() < A
    counts = np.bincount(draws, minlength=A)
    assert (counts > 0).all()
    expected = len(draws) / A
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < 30.0, counts  # 5 degrees of freedom: P(chi2 > 30) ~ 1.5e-5


def test_epsilon_zero_is_the_argmax_of_the_q_values():
    agent = make_agent(seed=6)
    obs = states(8, 1)
    # Random-noise states all get nearly the same features, so give the head rows that pick
    # out each state's own (centred) features: then the greedy action varies with the state.
    with torch.no_grad():
        f = agent.online.features(torch.as_tensor(obs))
        centred = f - f.mean(dim=0)
        w = centred[:A] / centred[:A].norm(dim=1, keepdim=True)
        agent.online.head.out.weight.copy_(100.0 * w)
        agent.online.head.out.bias.copy_(-100.0 * w @ f.mean(dim=0))
        q = agent.online(torch.as_tensor(obs))
    greedy = q.argmax(dim=1).numpy()
    assert len(set(greedy.tolist())) > 2  # the greedy action depends on the state
    for _ in range(3):
        actions = agent.act(obs, 0.0)
        assert actions.shape == (8,)
        assert np.issubdtype(actions.dtype, np.integer)
        np.testing.assert_array_equal(actions, greedy)


def test_epsilon_mixes_greedy_and_uniform_in_one_forward_pass(monkeypatch):
    agent = make_agent(seed=7)
    calls = []

    def fixed_q(frames):  # action 3 is always best
        calls.append(len(frames))
        q = torch.zeros(len(frames), A)
        q[:, 3] = 1.0
        return q
    monkeypatch.setattr(agent.online, "forward", fixed_q)
    obs = states(16, 2)
    draws = np.concatenate([agent.act(obs, 0.5) for _ in range(300)])
    assert calls == [16] * 300  # one forward pass for all K observations
    counts = np.bincount(draws, minlength=A)
    # P(3) = 0.5 + 0.5 / 6 = 7/12; P(other) = 1/12 each.
    n = len(draws)
    assert counts[3] / n == pytest.approx(7 / 12, abs=0.03)
    for other in (0, 1, 2, 4, 5):
        assert counts[other] / n == pytest.approx(1 / 12, abs=0.02)


def test_same_seed_same_actions_other_seed_other_actions():
    obs = states(4, 3)
    runs = {}
    for key, seed in (("a", 11), ("b", 11), ("c", 12)):
        agent = make_agent(seed=seed)
        runs[key] = [agent.act(obs, eps) for eps in (1.0, 1.0, 0.3, 0.0, 1.0, 0.7)]
    for x, y in zip(runs["a"], runs["b"]):
        np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, y) for x, y in zip(runs["a"], runs["c"]))


def test_epsilon_zero_plays_the_network_s_argmax():
    agent = make_agent(seed=8)
    obs = states(16, 4)
    with torch.no_grad():
        greedy = agent.online(torch.as_tensor(obs)).argmax(dim=1).numpy()
    np.testing.assert_array_equal(agent.act(obs, 0.0), greedy)
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(epsilon_greedy(agent.online, obs, 0.0, rng, CPU), greedy)


# --------------------------------------------------------------------------- state
def _advance(agent: Agent) -> None:
    """Give an agent non-trivial state: optimizer averages, a target != online, a used RNG."""
    agent.learn(make_batch(seed=20, returns=(1.0, -1.0), discounts=(0.99, 0.0), actions=(0, 5)))
    agent.sync_target()
    agent.learn(make_batch(seed=21, returns=(0.5, 2.0), discounts=(0.9, 0.99), actions=(2, 1)))
    agent.act(states(3, 22), 1.0)
    agent.act(states(3, 23), 0.5)


def _assert_same_future(a: Agent, b: Agent) -> None:
    batch = make_batch(seed=30, returns=(-1.5, 0.7), discounts=(0.99, 0.99), actions=(4, 1))
    loss_a, q_a, _ = a.learn(batch)
    loss_b, q_b, _ = b.learn(batch)
    assert torch.equal(loss_a, loss_b) and torch.equal(q_a, q_b)
    assert all_equal(params(a.online), params(b.online))
    assert all_equal(params(a.target), params(b.target))
    obs = states(5, 31)
    for eps in (1.0, 0.5, 0.0, 1.0):
        np.testing.assert_array_equal(a.act(obs, eps), b.act(obs, eps))


@PRECISIONS
def test_state_dict_through_bytes_to_a_new_agent_continues_bit_for_bit(precision):
    a = make_agent(seed=0, precision=precision)
    _advance(a)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)

    b = make_agent(seed=1, precision=precision)
    assert not all_equal(params(a.online), params(b.online))  # a different agent before loading
    b.load_state_dict(state)
    assert all_equal(params(a.online), params(b.online))
    assert all_equal(params(a.target), params(b.target))
    assert not all_equal(params(b.online), params(b.target))  # target state restored, not re-synced
    _assert_same_future(a, b)


def test_state_dict_to_a_new_agent_from_a_snapshot_continues_bit_for_bit():
    a = make_agent(seed=0)
    _advance(a)
    snapshot = copy.deepcopy(a)  # what `a` would have done from here
    b = make_agent(seed=1)
    b.load_state_dict(a.state_dict())
    _assert_same_future(snapshot, b)


def test_state_dict_in_memory_gives_an_independent_agent():
    a = make_agent(seed=0)
    a.learn(make_batch(seed=20, returns=(1.0, -1.0), discounts=(0.99, 0.0), actions=(0, 5)))
    b = make_agent(seed=1)
    b.load_state_dict(a.state_dict())
    shared = [x is y for pa, pb in zip(a.online.parameters(), b.online.parameters(), strict=True)
              for x, y in zip(a.optimizer.state[pa].values(), b.optimizer.state[pb].values(), strict=True)]
    assert not any(shared), "b's RMSProp averages are a's tensors"
    batch = make_batch(seed=30, returns=(-1.5, 0.7), discounts=(0.99, 0.99), actions=(4, 1))
    loss_a = a.learn(batch).loss
    loss_b = b.learn(batch).loss
    assert torch.equal(loss_a, loss_b)
    assert all_equal(params(a.online), params(b.online))


def test_state_dict_holds_what_a_checkpoint_needs():
    agent = make_agent(seed=0)
    state = agent.state_dict()
    assert set(state) == {"online", "target", "optimizer", "rng", "generator"}
    assert state["rng"] == agent.rng.bit_generator.state
    # The RNG state is a snapshot: drawing afterwards does not change it.
    before = copy.deepcopy(state["rng"])
    agent.act(states(2, 0), 1.0)
    assert state["rng"] == before
