"""Which transitions a minibatch holds: uniform, or prioritized by a sum tree (Schaul et al. 2016).

The frame-once memory (`replay.py`) stores; a sampler chooses. A sampler hands the memory
candidate start slots with the probability each was drawn with; the memory rejects the few
that cannot be sampled yet (an n-step window still open, a stack overwritten at the ring's
edge) and asks again for the rest. Slots are numbered flat over the K streams: stream * m + slot.

Prioritized replay, proportional variant: priority p_i = |delta_i| + epsilon, drawn with
P(i) = p_i^alpha / sum_k p_k^alpha, each of the B draws from its own equal stratum of the total
(as the paper's implementation did); importance weights w_i = (N P(i))^-beta / max_j w_j over
the minibatch. A transition enters at the largest priority seen so far, and leaves the tree the
moment its slot is overwritten by a new frame.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from atari_dqn.learning.replay import ReplayMemory


def tree_leaves(size: int) -> int:
    """The leaves a SumTree of `size` holds: `size` rounded up to a power of two."""
    return 1 << max(0, (size - 1).bit_length())


class SumTree:
    """A complete binary tree of sums over `size` non-negative leaves, in one float64 array.

    Node 1 is the root, node i has children 2i and 2i+1, the leaves start at `first_leaf` (a
    power of two). Every update recomputes a parent as the sum of its two children, so a tree
    rebuilt from its leaves (`set_all`) is bit-for-bit the one that the updates built.
    """

    def __init__(self, size: int) -> None:
        self.size = size
        self.first_leaf = tree_leaves(size)
        self.depth = self.first_leaf.bit_length() - 1
        self.nodes = np.zeros(2 * self.first_leaf, dtype=np.float64)

    @property
    def total(self) -> float:
        return float(self.nodes[1])

    @property
    def leaves(self) -> np.ndarray:
        return self.nodes[self.first_leaf:self.first_leaf + self.size]

    def set(self, indices: np.ndarray, values: np.ndarray | float) -> None:
        """Set leaves `indices` to `values` and update their ancestors: O(len(indices) log size)."""
        nodes = self.nodes
        node = np.asarray(indices, dtype=np.int64) + self.first_leaf
        nodes[node] = values
        for _ in range(self.depth):
            node >>= 1
            nodes[node] = nodes[2 * node] + nodes[2 * node + 1]

    def set_all(self, leaves: np.ndarray) -> None:
        """Replace every leaf and rebuild the sums level by level."""
        nodes = self.nodes
        nodes[:] = 0.0
        nodes[self.first_leaf:self.first_leaf + self.size] = leaves
        low = self.first_leaf
        while low > 1:
            nodes[low // 2:low] = nodes[low:2 * low:2] + nodes[low + 1:2 * low:2]
            low //= 2

    def find(self, values: np.ndarray) -> np.ndarray:
        """For each value in [0, total), the leaf whose prefix-sum interval holds it, all at once."""
        nodes = self.nodes
        node = np.ones(len(values), dtype=np.int64)
        values = np.asarray(values, dtype=np.float64).copy()
        for _ in range(self.depth):
            left = 2 * node
            left_sum = nodes[left]
            right = values >= left_sum
            values -= np.where(right, left_sum, 0.0)
            node = left + right
        return node - self.first_leaf


class UniformSampler:
    """Every transition held is equally likely (Nature DQN); importance weights are all 1."""

    prioritized = False

    def on_frames(self, flat_slots: np.ndarray) -> None:
        """New frames overwrote these slots (their transitions, if any, are gone)."""

    def on_transitions(self, flat_slots: np.ndarray) -> None:
        """A transition now leaves each of these slots."""

    def draw(self, memory: "ReplayMemory", needed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Candidates for `needed` samples: (streams, absolute positions, probabilities or None)."""
        count = 2 * needed + 8  # about half the slots of a young memory cannot be sampled yet
        sizes = np.minimum(memory.written, memory.slots_per_stream)
        total = int(sizes.sum())
        if total == 0:
            raise ValueError("the replay memory is empty")
        flat = memory.rng.integers(0, total, size=count)
        ends = np.cumsum(sizes)
        streams = np.searchsorted(ends, flat, side="right")
        oldest = memory.written[streams] - sizes[streams]
        return streams, oldest + flat - (ends[streams] - sizes[streams]), None

    def weights(self, probabilities: np.ndarray | None, count: int, held: int, beta: float) -> np.ndarray:
        return np.ones(count, dtype=np.float32)

    def update(self, flat_slots: np.ndarray, priorities: np.ndarray) -> None:
        """Nothing to learn from the losses."""

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


class PrioritizedSampler(UniformSampler):
    """Proportional prioritized replay over all K streams' slots (see the module docstring)."""

    prioritized = True

    def __init__(self, num_slots: int, alpha: float = 0.6, epsilon: float = 1e-6) -> None:
        self.tree = SumTree(num_slots)
        self.alpha = alpha
        self.epsilon = epsilon
        self.max_priority = 1.0  # the largest p = |delta| + epsilon seen so far (before alpha)

    def on_frames(self, flat_slots: np.ndarray) -> None:
        self.tree.set(flat_slots, 0.0)

    def on_transitions(self, flat_slots: np.ndarray) -> None:
        self.tree.set(flat_slots, self.max_priority ** self.alpha)

    def draw(self, memory: "ReplayMemory", needed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        total = self.tree.total
        if total <= 0.0:
            raise ValueError("the replay memory holds no sampleable transition")
        targets = (np.arange(needed) + memory.rng.random(needed)) * (total / needed)
        flat = np.minimum(self.tree.find(targets), self.tree.size - 1)
        m = memory.slots_per_stream
        streams, slots = flat // m, flat % m
        last = memory.written[streams] - 1  # the slot's newest use: its absolute position
        positions = last - (last - slots) % m
        return streams, positions, self.tree.leaves[flat] / total

    def weights(self, probabilities: np.ndarray | None, count: int, held: int, beta: float) -> np.ndarray:
        """(N P(i))^-beta, normalized by the minibatch's largest weight."""
        assert probabilities is not None
        w = (held * np.maximum(probabilities, 1e-300)) ** -beta
        return (w / w.max()).astype(np.float32)

    def update(self, flat_slots: np.ndarray, priorities: np.ndarray) -> None:
        """New priorities |delta| + epsilon for the sampled slots (a slot drawn twice gets its last)."""
        p = np.abs(np.asarray(priorities, dtype=np.float64)) + self.epsilon
        self.max_priority = max(self.max_priority, float(p.max()))
        self.tree.set(flat_slots, p ** self.alpha)

    def state_dict(self) -> dict[str, Any]:
        return {"max_priority": self.max_priority}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        value = state.get("max_priority")
        if type(value) is not float or not value > 0.0 or value != value or value == float("inf"):
            raise ValueError(f"the sampler's max_priority {value!r} is not a positive number")
        self.max_priority = value


def make_sampler(replay: str, num_slots: int, alpha: float = 0.6, epsilon: float = 1e-6) -> UniformSampler:
    """The sampler a config's `replay` setting names."""
    return PrioritizedSampler(num_slots, alpha, epsilon) if replay == "prioritized" else UniformSampler()
