"""RMSProp as DeepMind's DQN used it (centered, the constant inside the square root).

    g  <- m_g g  + (1 - m_g) grad            (gradient momentum, 0.95)
    g2 <- m_s g2 + (1 - m_s) grad^2          (squared gradient momentum, 0.95)
    w  <- w - lr * grad / sqrt(g2 - g^2 + c) (min squared gradient c = 0.01)

`torch.optim.RMSprop(centered=True)` adds its epsilon outside the square root instead, which
with c = 0.01 gives steps up to 10x larger, so it is not the paper's optimizer. The variance
estimate g2 - g^2 is clamped at 0: with unequal momenta (or rounding) it can dip below.
With `centered=False` the rule is w <- w - lr * grad / sqrt(g2 + c), plain RMSProp. With
`epsilon_outside` the constant is added after the root, w <- w - lr * grad / (sqrt(g2 - g^2) + c):
torch.optim.RMSprop's rule (its `alpha` is both momenta here), which Young & Tian's MinAtar DQN used.

On the CPU the step is one fused pass over each parameter (`_rmsprop_kernel`, compiled by numba:
0.9 ms for the Nature network's 1.7M weights, against 5.7 ms for the eight foreach passes it
replaces on this project's 2-core machine); elsewhere (a CUDA device, or `fused=False`) it is
torch's foreach ops, the same rule to rounding.
"""

from __future__ import annotations

from collections.abc import Iterable
from functools import cache

import numpy as np
import torch


@cache
def _rmsprop_kernel():
    """The fused step, compiled on first use (about a second; cached on disk after that)."""
    import numba

    @numba.njit(fastmath={"contract"}, error_model="numpy", boundscheck=False, nogil=True, cache=True)
    def rmsprop(weight, grad, mean_grad, mean_square, lr, gradient_weight, square_momentum, square_weight,
                min_square, centered, outside):
        # the same operations, in the same order, as the foreach path below (FMA contraction aside);
        # every scalar comes in the arrays' dtype, so float32 stays float32
        zero = weight.dtype.type(0.0)
        for i in range(weight.shape[0]):
            g = grad[i]
            mean = mean_grad[i] + gradient_weight * (g - mean_grad[i])
            square = mean_square[i] * square_momentum + square_weight * g * g
            mean_grad[i] = mean
            mean_square[i] = square
            variance = max(square - mean * mean, zero) if centered else square
            if outside:
                weight[i] -= lr * g / (np.sqrt(variance) + min_square)
            else:
                weight[i] -= lr * g / np.sqrt(variance + min_square)

    return rmsprop


def _dense(t: torch.Tensor) -> bool:
    """Whether the elements fill their memory with no gaps: contiguous, or channels-last (conv weights)."""
    return t.is_contiguous() or (t.dim() == 4 and t.is_contiguous(memory_format=torch.channels_last))


def _fusable(p: torch.Tensor) -> bool:
    """The kernel walks the memory of a parameter, its gradient and its state in step: all CPU, dense,
    with one layout."""
    grad = p.grad
    return (p.device.type == "cpu" and p.dtype in (torch.float32, torch.float64) and _dense(p)
            and grad is not None and not grad.is_sparse and grad.dtype == p.dtype and grad.stride() == p.stride())


def _memory(t: torch.Tensor) -> np.ndarray:
    """A dense tensor's elements in memory order, as a writable 1-D numpy view."""
    return t.detach().as_strided((t.numel(),), (1,)).numpy()


class DeepMindRMSprop(torch.optim.Optimizer):
    """Centered RMSProp of Mnih et al. 2015 (see the module docstring for the rule)."""

    STATE_KEYS = frozenset({"mean_grad", "mean_square"})  # per parameter, once it has been updated

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float = 0.00025,
                 gradient_momentum: float = 0.95, squared_gradient_momentum: float = 0.95,
                 min_squared_gradient: float = 0.01, centered: bool = True, fused: bool | None = None,
                 epsilon_outside: bool = False) -> None:
        """`fused`: None or True, the fused CPU kernel wherever it applies; False, always the foreach ops."""
        defaults = dict(lr=lr, gradient_momentum=gradient_momentum,
                        squared_gradient_momentum=squared_gradient_momentum,
                        min_squared_gradient=min_squared_gradient, centered=centered, fused=fused,
                        epsilon_outside=epsilon_outside)
        super().__init__(params, defaults)

    @torch.no_grad()
    def step(self, closure=None):  # type: ignore[override]
        """One update of every parameter that has a gradient (no closure support)."""
        if closure is not None:
            raise ValueError("DeepMindRMSprop does not take a closure")
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            grads = [p.grad for p in params]
            for p in params:
                if not self.state[p]:
                    self.state[p]["mean_grad"] = torch.zeros_like(p)
                    self.state[p]["mean_square"] = torch.zeros_like(p)
            if group.get("fused") is not False and all(_fusable(p) for p in params):
                self._fused_step(group, params)
                continue
            means = [self.state[p]["mean_grad"] for p in params]
            squares = [self.state[p]["mean_square"] for p in params]
            torch._foreach_lerp_(means, grads, 1.0 - group["gradient_momentum"])
            torch._foreach_mul_(squares, group["squared_gradient_momentum"])
            torch._foreach_addcmul_(squares, grads, grads, value=1.0 - group["squared_gradient_momentum"])
            outside = group.get("epsilon_outside", False)
            if group["centered"]:
                denom = torch._foreach_addcmul(squares, means, means, value=-1.0)
                torch._foreach_clamp_min_(denom, 0.0)
            else:
                denom = [square.clone() for square in squares]
            if not outside:
                torch._foreach_add_(denom, group["min_squared_gradient"])
            torch._foreach_sqrt_(denom)
            if outside:
                torch._foreach_add_(denom, group["min_squared_gradient"])
            torch._foreach_addcdiv_(params, grads, denom, value=-group["lr"])
        return None

    def _fused_step(self, group: dict, params: list[torch.Tensor]) -> None:
        kernel = _rmsprop_kernel()
        scalar = np.float32 if params[0].dtype == torch.float32 else np.float64
        args = (scalar(group["lr"]), scalar(1.0 - group["gradient_momentum"]),
                scalar(group["squared_gradient_momentum"]), scalar(1.0 - group["squared_gradient_momentum"]),
                scalar(group["min_squared_gradient"]), bool(group["centered"]), bool(group.get("epsilon_outside", False)))
        for p in params:
            weight, mean_grad, mean_square = self._views(p)
            if p.dtype != params[0].dtype:  # every scalar in the parameter's dtype
                cast = np.float32 if p.dtype == torch.float32 else np.float64
                args = tuple(a if isinstance(a, bool) else cast(a) for a in args)
            kernel(weight, _memory(p.grad), mean_grad, mean_square, *args)

    def _views(self, p: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """numpy views of a parameter and its two state tensors, made once while their memory stays
        the same (they are updated in place; a loaded state brings new tensors, and new views)."""
        state = self.state[p]
        for key in ("mean_grad", "mean_square"):
            if state[key].stride() != p.stride():  # loaded in another layout (an older, contiguous network)
                state[key] = torch.empty_like(p).copy_(state[key])
        where = (p.data_ptr(), state["mean_grad"].data_ptr(), state["mean_square"].data_ptr())
        cache = self.__dict__.setdefault("_view_cache", {})  # not in copies made by copy or pickle
        cached = cache.get(id(p))
        if cached is None or cached[0] != where:
            cached = (where, (_memory(p), _memory(state["mean_grad"]), _memory(state["mean_square"])))
            cache[id(p)] = cached
        return cached[1]


# What each optimizer keeps per parameter once it has updated it: tensors shaped like the
# parameter, except Adam's step count (a scalar tensor).
_STATE_KEYS = {DeepMindRMSprop: DeepMindRMSprop.STATE_KEYS,
               torch.optim.Adam: frozenset({"step", "exp_avg", "exp_avg_sq"}),
               torch.optim.RAdam: frozenset({"step", "exp_avg", "exp_avg_sq"})}
_SCALAR_STATE = frozenset({"step"})
# Settings of an optimizer's param group that choose how torch computes the step, not what it
# computes: a checkpoint's values for them give way to the running version's.
IMPLEMENTATION_KEYS = ("fused", "foreach", "capturable", "differentiable")
# Settings added to a param group after checkpoints were first written, with the value those
# older checkpoints' optimizers had.
ADDED_GROUP_KEYS = {"epsilon_outside": False}


def without_compiler_import() -> int:
    """Keep torch's compiler unloaded in a process that never compiles; returns how many methods it
    changed.

    torch wraps four of `torch.optim.Optimizer`'s methods (add_param_group, zero_grad, state_dict,
    load_state_dict) so that `torch.compile` leaves them out, and the wrapper imports torch._dynamo
    on its first call: 2 s of imports on this project's CPUs, a third of a short `train` command's
    time, for a compiler nothing here uses (and every call after that goes through the compiler's
    skip context). The wrapper keeps the function it calls in the wrapped function's attribute
    `__dynamo_disable`, made on the first call; setting it to the wrapped function itself up front
    makes every call the plain method, without the import. That spares the whole import to the
    agents that step with the RMSProp here (Nature DQN and its family, `minatar-dqn`); torch's own
    optimizers (Adam, RAdam) import the compiler in their `step` regardless, so the Adam agents
    spare only the skip context. Only the tool's own processes call this
    (`atari-dqn train`, `bench` and `sweep`, and a sweep's workers): a program that imports the
    library and compiles its own code keeps torch's wrappers as they are. Where torch's wrapper is
    not of that shape (another version), nothing is changed and the import happens as before.
    """
    changed = 0
    for method in vars(torch.optim.Optimizer).values():
        code, wrapped = getattr(method, "__code__", None), getattr(method, "__wrapped__", None)
        if code is None or wrapped is None or code.co_name != "inner" or "__dynamo_disable" not in code.co_names \
                or not code.co_filename.endswith("_compile.py"):
            continue
        if getattr(wrapped, "__dynamo_disable", None) is None:
            wrapped.__dynamo_disable = wrapped
            changed += 1
    return changed


def make_optimizer(params: Iterable[torch.nn.Parameter], config) -> torch.optim.Optimizer:
    """The optimizer a run's config names: DeepMind's centered RMSProp (or plain RMSProp with
    `rmsprop_centered=False`), Adam with its epsilon (the distributional agents' and M-DQN's), or
    RAdam (Liu et al. 2020, PQN's: Adam with its early steps' variance rectified)."""
    params = list(params)
    if config.optimizer == "radam":  # torch has no fused RAdam; foreach is its fastest form
        return torch.optim.RAdam(params, lr=config.learning_rate, eps=config.adam_epsilon, foreach=True)
    if config.optimizer == "adam":
        # fused: one pass over each parameter's tensors in place of a dozen (8x faster on CPU);
        # capturable on a GPU: its step count stays on the device, so a CUDA graph can replay the step
        cuda = bool(params) and params[0].device.type == "cuda"
        return torch.optim.Adam(params, lr=config.learning_rate, eps=config.adam_epsilon, fused=True, capturable=cuda)
    return DeepMindRMSprop(params, lr=config.learning_rate, gradient_momentum=config.rmsprop_gradient_momentum,
                           squared_gradient_momentum=config.rmsprop_squared_gradient_momentum,
                           min_squared_gradient=config.rmsprop_min_squared_gradient,
                           centered=config.rmsprop_centered, epsilon_outside=config.rmsprop_epsilon_outside)


def check_state(optimizer: torch.optim.Optimizer) -> None:
    """Raise ValueError when a loaded state does not fit the optimizer's parameters: torch checks
    neither its keys nor its shapes, so a wrong one would fail (or change the update) only later."""
    expected = _STATE_KEYS[type(optimizer)]
    for group in optimizer.param_groups:
        for p in group["params"]:
            state = optimizer.state[p]
            if state and set(state) != expected:
                raise ValueError(f"optimizer state holds {sorted(state)}, expected {sorted(expected)}")
            for name, value in state.items():
                shape = () if name in _SCALAR_STATE else p.shape
                if not isinstance(value, torch.Tensor) or value.shape != shape:
                    raise ValueError(f"optimizer state {name} does not fit its parameter")
