"""Tests for DeepMind's centered RMSProp (atari_dqn.learning.optimizers).

The rule, from the module docstring (and DeepMind's released DQN code):

    g  <- m_g g  + (1 - m_g) grad
    g2 <- m_s g2 + (1 - m_s) grad^2
    w  <- w - lr * grad / sqrt(g2 - g^2 + c)

It is computed here by hand in plain torch, over several steps with fixed gradients, and compared
with the optimizer. The two momenta are set to different values so that swapping them would show.
"""

from __future__ import annotations

import copy
import io

import pytest
import torch

from atari_dqn.learning.optimizers import DeepMindRMSprop

# A few fixed gradients for a 2x3 parameter, of mixed sign and size (small ones are where the
# constant inside vs outside the square root matters most).
GRADS = [
    torch.tensor([[0.5, -1.0, 0.02], [3.0, -0.001, 0.0]], dtype=torch.float64),
    torch.tensor([[-0.2, -0.8, 0.03], [2.5, 0.004, 1.0]], dtype=torch.float64),
    torch.tensor([[0.1, 0.6, -0.01], [-4.0, 0.002, -1.0]], dtype=torch.float64),
    torch.tensor([[0.7, -0.3, 0.05], [1.0, -0.003, 0.5]], dtype=torch.float64),
    torch.tensor([[-0.4, 0.9, 0.0], [0.5, 0.001, 0.25]], dtype=torch.float64),
]
W0 = torch.tensor([[0.1, -0.2, 0.3], [-0.4, 0.5, -0.6]], dtype=torch.float64)
HYPER = dict(lr=0.01, gradient_momentum=0.9, squared_gradient_momentum=0.8, min_squared_gradient=0.05)


def reference(w0, grads, lr, gradient_momentum, squared_gradient_momentum, min_squared_gradient):
    """The DeepMind rule, step by step; returns the weights after each step."""
    w = w0.clone()
    g = torch.zeros_like(w)
    g2 = torch.zeros_like(w)
    history = []
    for grad in grads:
        g = gradient_momentum * g + (1 - gradient_momentum) * grad
        g2 = squared_gradient_momentum * g2 + (1 - squared_gradient_momentum) * grad * grad
        w = w - lr * grad / torch.sqrt(g2 - g * g + min_squared_gradient)
        history.append(w.clone())
    return history


@pytest.fixture(params=[None, False], ids=["fused", "foreach"], autouse=True)
def implementation(request, monkeypatch):
    """Every test runs twice: with the fused CPU kernel (the default) and with the foreach ops."""
    if request.param is False:
        original = DeepMindRMSprop.__init__
        monkeypatch.setattr(DeepMindRMSprop, "__init__", lambda self, *a, **k: original(self, *a, **{"fused": False, **k}))
    return request.param


def run(optimizer_cls, w0, grads, **kwargs):
    p = torch.nn.Parameter(w0.clone())
    opt = optimizer_cls([p], **kwargs)
    history = []
    for grad in grads:
        p.grad = grad.clone().to(p.dtype)
        opt.step()
        history.append(p.detach().clone())
    return history, opt, p


# --------------------------------------------------------------------------- the rule
@pytest.mark.parametrize("hyper", [HYPER, dict(lr=0.00025, gradient_momentum=0.95,
                                               squared_gradient_momentum=0.95, min_squared_gradient=0.01)])
def test_matches_the_deepmind_rule_step_by_step_float64(hyper):
    got, _, _ = run(DeepMindRMSprop, W0, GRADS, **hyper)
    want = reference(W0, GRADS, **hyper)
    for step, (a, b) in enumerate(zip(got, want)):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-15, msg=f"step {step}")


def test_matches_the_deepmind_rule_float32():
    w32 = W0.float()
    got, _, _ = run(DeepMindRMSprop, w32, [g.float() for g in GRADS], **HYPER)
    want = reference(W0, GRADS, **HYPER)
    for a, b in zip(got, want):
        assert a.dtype == torch.float32
        torch.testing.assert_close(a.double(), b, rtol=1e-5, atol=1e-6)


def test_defaults_are_the_nature_settings():
    opt = DeepMindRMSprop([torch.nn.Parameter(torch.zeros(1))])
    group = opt.param_groups[0]
    assert group["lr"] == 0.00025
    assert group["gradient_momentum"] == 0.95
    assert group["squared_gradient_momentum"] == 0.95
    assert group["min_squared_gradient"] == 0.01
    got, _, _ = run(DeepMindRMSprop, W0, GRADS)
    want = reference(W0, GRADS, lr=0.00025, gradient_momentum=0.95, squared_gradient_momentum=0.95,
                     min_squared_gradient=0.01)
    torch.testing.assert_close(got[-1], want[-1], rtol=1e-12, atol=1e-15)


def test_first_step_by_hand():
    """One number worked through: grad 0.5, defaults.

    g = 0.05 * 0.5 = 0.025; g2 = 0.05 * 0.25 = 0.0125; g2 - g^2 + c = 0.0125 - 0.000625 + 0.01
    = 0.021875; step = 0.00025 * 0.5 / sqrt(0.021875) = 0.000845154...
    """
    p = torch.nn.Parameter(torch.tensor([1.0], dtype=torch.float64))
    opt = DeepMindRMSprop([p])
    p.grad = torch.tensor([0.5], dtype=torch.float64)
    opt.step()
    assert p.item() == pytest.approx(1.0 - 0.00025 * 0.5 / 0.021875 ** 0.5, rel=0, abs=1e-15)
    assert 1.0 - p.item() == pytest.approx(0.000845154, rel=1e-6)


def test_running_averages_are_kept_in_state():
    _, opt, p = run(DeepMindRMSprop, W0, GRADS, **HYPER)
    g = torch.zeros_like(W0)
    g2 = torch.zeros_like(W0)
    for grad in GRADS:
        g = 0.9 * g + 0.1 * grad
        g2 = 0.8 * g2 + 0.2 * grad * grad
    state = opt.state[p]
    torch.testing.assert_close(state["mean_grad"], g, rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(state["mean_square"], g2, rtol=1e-12, atol=1e-15)


def test_differs_from_torch_centered_rmsprop():
    """torch's RMSprop adds eps outside the square root: sqrt(g2 - g^2) + eps."""
    ours, _, _ = run(DeepMindRMSprop, W0, GRADS, lr=0.01, gradient_momentum=0.95,
                     squared_gradient_momentum=0.95, min_squared_gradient=0.01)
    theirs, _, _ = run(torch.optim.RMSprop, W0, GRADS, lr=0.01, alpha=0.95, eps=0.01, centered=True,
                       momentum=0.0, weight_decay=0.0)
    assert not torch.allclose(ours[-1], theirs[-1], rtol=1e-3, atol=1e-6)
    # First step for grad 0.02 (entry [0, 2]): ours divides by sqrt(0.0475 * 0.0004 + 0.01) ~ 0.1001,
    # torch by sqrt(0.0475 * 0.0004) + 0.01 ~ 0.01436, so torch's step is ~7x larger.
    step_ours = (W0 - ours[0]).abs()[0, 2].item()
    step_theirs = (W0 - theirs[0]).abs()[0, 2].item()
    assert step_theirs / step_ours == pytest.approx((0.0475 * 0.0004 + 0.01) ** 0.5
                                                    / ((0.0475 * 0.0004) ** 0.5 + 0.01), rel=1e-9)
    assert step_theirs > 5 * step_ours


def test_parameters_without_grad_are_untouched():
    a = torch.nn.Parameter(W0.clone())
    frozen = torch.nn.Parameter(W0.clone() + 1.0)
    no_grad = torch.nn.Parameter(W0.clone() - 1.0, requires_grad=False)
    opt = DeepMindRMSprop([a, frozen, no_grad], **HYPER)
    before_frozen, before_no_grad = frozen.detach().clone(), no_grad.detach().clone()
    for grad in GRADS:
        a.grad = grad.clone()
        opt.step()
    assert torch.equal(frozen, before_frozen)
    assert torch.equal(no_grad, before_no_grad)
    assert frozen not in opt.state or not opt.state[frozen]
    assert no_grad not in opt.state or not opt.state[no_grad]
    # ...and the one with a gradient followed the rule as if it were alone.
    torch.testing.assert_close(a.detach(), reference(W0, GRADS, **HYPER)[-1], rtol=1e-12, atol=1e-15)


def test_step_with_no_gradients_at_all_is_a_no_op():
    p = torch.nn.Parameter(W0.clone())
    opt = DeepMindRMSprop([p], **HYPER)
    opt.step()
    assert torch.equal(p, W0)
    assert not opt.state[p]


def test_gradient_that_reappears_uses_its_own_history():
    """A param skipped on one step (grad None) keeps its averages; they are not decayed."""
    p = torch.nn.Parameter(W0.clone())
    opt = DeepMindRMSprop([p], **HYPER)
    for i, grad in enumerate(GRADS):
        p.grad = grad.clone()
        opt.step()
        if i == 1:
            p.grad = None
            opt.step()
    torch.testing.assert_close(p.detach(), reference(W0, GRADS, **HYPER)[-1], rtol=1e-12, atol=1e-15)


def test_param_groups_use_their_own_settings():
    a = torch.nn.Parameter(W0.clone())
    b = torch.nn.Parameter(W0.clone())
    other = dict(lr=0.003, gradient_momentum=0.99, squared_gradient_momentum=0.5, min_squared_gradient=0.2)
    opt = DeepMindRMSprop([{"params": [a]}, {"params": [b], **other}], **HYPER)
    for grad in GRADS:
        a.grad, b.grad = grad.clone(), grad.clone()
        opt.step()
    torch.testing.assert_close(a.detach(), reference(W0, GRADS, **HYPER)[-1], rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(b.detach(), reference(W0, GRADS, **other)[-1], rtol=1e-12, atol=1e-15)
    assert torch.isfinite(b).all() and not torch.allclose(a, b)


# --------------------------------------------------------------------------- state
@pytest.mark.parametrize("through_bytes", [False, True])
def test_state_dict_round_trip_continues_identically(through_bytes):
    first, rest = GRADS[:2], GRADS[2:]
    a = torch.nn.Parameter(W0.clone())
    opt_a = DeepMindRMSprop([a], **HYPER)
    for grad in first:
        a.grad = grad.clone()
        opt_a.step()
    state = copy.deepcopy(opt_a.state_dict())
    if through_bytes:  # the way a checkpoint stores it
        buf = io.BytesIO()
        torch.save(state, buf)
        buf.seek(0)
        state = torch.load(buf, weights_only=True)

    b = torch.nn.Parameter(a.detach().clone())
    # Built with other settings: loading the state dict must restore the saved ones.
    opt_b = DeepMindRMSprop([b], lr=1.0, gradient_momentum=0.1, squared_gradient_momentum=0.1,
                            min_squared_gradient=1.0)
    opt_b.load_state_dict(state)
    assert opt_b.param_groups[0]["lr"] == HYPER["lr"]
    assert opt_b.param_groups[0]["gradient_momentum"] == HYPER["gradient_momentum"]
    for grad in rest:
        a.grad, b.grad = grad.clone(), grad.clone()
        opt_a.step()
        opt_b.step()
        assert torch.equal(a, b)
    torch.testing.assert_close(b.detach(), reference(W0, GRADS, **HYPER)[-1], rtol=1e-12, atol=1e-15)


def test_fresh_optimizer_without_the_state_does_not_continue_identically():
    """Sanity check of the test above: the running averages do matter after a restart."""
    a = torch.nn.Parameter(W0.clone())
    opt_a = DeepMindRMSprop([a], **HYPER)
    for grad in GRADS[:2]:
        a.grad = grad.clone()
        opt_a.step()
    b = torch.nn.Parameter(a.detach().clone())
    opt_b = DeepMindRMSprop([b], **HYPER)
    for grad in GRADS[2:]:
        a.grad, b.grad = grad.clone(), grad.clone()
        opt_a.step()
        opt_b.step()
    assert not torch.allclose(a, b)


def test_state_dict_holds_only_tensors_and_plain_values():
    _, opt, _ = run(DeepMindRMSprop, W0, GRADS[:1], **HYPER)
    state = opt.state_dict()
    assert set(state) == {"state", "param_groups"}
    assert set(state["state"][0]) == {"mean_grad", "mean_square"}
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    torch.load(buf, weights_only=True)  # loadable the safe way


# --------------------------------------------------------------------------- the variance estimate
def test_variance_estimate_is_never_negative_with_equal_momenta():
    """With m_g == m_s (Nature), g2 - g^2 >= 0 always (Cauchy-Schwarz), so no NaN can appear."""
    p = torch.nn.Parameter(torch.zeros(3, dtype=torch.float64))
    opt = DeepMindRMSprop([p], lr=0.00025, gradient_momentum=0.95, squared_gradient_momentum=0.95,
                          min_squared_gradient=0.0)
    for _ in range(50):  # a gradient of constant sign is the worst case
        p.grad = torch.tensor([1.0, -0.5, 1e-3], dtype=torch.float64)
        opt.step()
        state = opt.state[p]
        assert (state["mean_square"] - state["mean_grad"] ** 2 >= -1e-15).all()
    assert torch.isfinite(p).all()


def test_a_negative_variance_estimate_is_clamped_to_zero():
    """With a fast mean and a slow mean square, g^2 overtakes g2 on a constant gradient: the step
    is then lr * grad / sqrt(0 + c), never the NaN of a negative square root."""
    p = torch.nn.Parameter(torch.zeros(1, dtype=torch.float64))
    lr, c = 0.01, 0.01
    opt = DeepMindRMSprop([p], lr=lr, gradient_momentum=0.5, squared_gradient_momentum=0.99,
                          min_squared_gradient=c)
    p.grad = torch.ones(1, dtype=torch.float64)
    opt.step()  # g = 0.5, g2 = 0.01: g2 - g^2 = -0.24, clamped
    assert p.item() == pytest.approx(-lr * 1.0 / (0.0 + c) ** 0.5, rel=1e-12)


def plain_reference(w0, grads, lr, squared_gradient_momentum, min_squared_gradient):
    """Plain (uncentered) RMSProp with the constant inside the root: w -= lr * grad / sqrt(g2 + c)."""
    w = w0.clone()
    g2 = torch.zeros_like(w)
    out = []
    for grad in grads:
        g2 = squared_gradient_momentum * g2 + (1 - squared_gradient_momentum) * grad * grad
        w = w - lr * grad / torch.sqrt(g2 + min_squared_gradient)
        out.append(w.clone())
    return out


def test_report_preset_runs_plain_rmsprop_by_the_formula():
    """The report preset's optimizer (uncentered, 0.99, 1e-8) follows the plain rule step by step."""
    from atari_dqn.config import make_config

    c = make_config("report")
    assert c.rmsprop_centered is False
    p = torch.nn.Parameter(W0.clone())
    opt = DeepMindRMSprop([p], lr=c.learning_rate, gradient_momentum=c.rmsprop_gradient_momentum,
                          squared_gradient_momentum=c.rmsprop_squared_gradient_momentum,
                          min_squared_gradient=c.rmsprop_min_squared_gradient, centered=c.rmsprop_centered)
    expected = plain_reference(W0, GRADS, c.learning_rate, c.rmsprop_squared_gradient_momentum,
                               c.rmsprop_min_squared_gradient)
    for grad, want in zip(GRADS, expected):
        p.grad = grad.clone()
        opt.step()
        torch.testing.assert_close(p.detach(), want, rtol=1e-10, atol=1e-12)
    # and it is not the centered rule
    centered = reference(W0, GRADS, c.learning_rate, c.rmsprop_gradient_momentum,
                         c.rmsprop_squared_gradient_momentum, c.rmsprop_min_squared_gradient)
    assert not torch.allclose(p.detach(), centered[-1], rtol=1e-6, atol=0)


# --------------------------------------------------------------------------- the fused kernel
@pytest.mark.parametrize("centered", [True, False])
def test_fused_kernel_matches_the_foreach_ops_float32(centered):
    """Nature-sized tensors (the fc layer's 3136 x 512), many steps: the one-pass kernel and the
    eight foreach passes agree to float32 rounding, weights and both running averages."""
    gen = torch.Generator().manual_seed(0)
    shapes = [(32, 4, 8, 8), (32,), (512, 3136), (6,)]
    start = [torch.randn(s, generator=gen) for s in shapes]
    grads = [[torch.randn(s, generator=gen) * 10 ** torch.randint(-4, 1, s, generator=gen) for s in shapes]
             for _ in range(6)]
    results = []
    for fused in (True, False):
        params = [torch.nn.Parameter(w.clone()) for w in start]
        opt = DeepMindRMSprop(params, lr=0.01, gradient_momentum=0.9, squared_gradient_momentum=0.8,
                              min_squared_gradient=0.01, centered=centered, fused=fused)
        for step in grads:
            for p, g in zip(params, step):
                p.grad = g.clone()
            opt.step()
        results.append((params, opt))
    (fused_params, fused_opt), (plain_params, plain_opt) = results
    assert all(not torch.equal(p, w) for p, w in zip(fused_params, start))
    for a, b in zip(fused_params, plain_params):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
        for key in ("mean_grad", "mean_square"):
            torch.testing.assert_close(fused_opt.state[a][key], plain_opt.state[b][key], rtol=1e-6, atol=1e-9)


def test_fused_kernel_runs_on_cpu_and_falls_back_where_it_cannot(monkeypatch):
    """Contiguous CPU tensors go through the kernel; a strided one makes its group take the foreach ops."""
    import atari_dqn.learning.optimizers as optimizers

    calls = []
    kernel = optimizers._rmsprop_kernel()
    monkeypatch.setattr(optimizers, "_rmsprop_kernel", lambda: lambda *a: (calls.append(1), kernel(*a)))
    p = torch.nn.Parameter(W0.clone().float())
    opt = DeepMindRMSprop([p], **HYPER, fused=None)  # None (the default): the kernel where it applies
    p.grad = GRADS[0].float()
    opt.step()
    assert calls == [1]
    strided = torch.nn.Parameter(torch.zeros(3, 2).t())  # not contiguous
    opt = DeepMindRMSprop([strided], **HYPER, fused=None)
    strided.grad = GRADS[0].float()
    opt.step()
    assert calls == [1]
    want = reference(torch.zeros(2, 3, dtype=torch.float64), GRADS[:1], **HYPER)[0]
    torch.testing.assert_close(strided.detach().double(), want, rtol=1e-5, atol=1e-6)
