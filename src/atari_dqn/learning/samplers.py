"""Which transitions a minibatch holds: uniform, or prioritized by a sum tree (Schaul et al. 2016).

The frame-once memory (`replay.py`) stores; a sampler chooses. The memory tells it which slots
get frames and transitions, and hands it the frames written per stream, the valid slots and a
numpy Generator; the sampler hands back candidate start slots with the probability each was drawn
with (None: uniform). The memory rejects the few that cannot be sampled yet (an n-step window
still open, a stack overwritten at the ring's edge) and asks again for the rest. Slots are
numbered flat over the K streams: stream * m + slot, m the slots per stream.

Prioritized replay, proportional variant: priority p_i = |delta_i| + epsilon, drawn with
P(i) = p_i^alpha / sum_k p_k^alpha, each of the B draws from its own equal stratum of the total
(as the paper's implementation did); importance weights w_i = (N P(i))^-beta / max_j w_j over
the minibatch. A transition enters at the largest priority seen so far, and leaves the tree the
moment its slot is overwritten by a new frame.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np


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
    """Every transition held is equally likely (Nature DQN): no importance weights, nothing to learn."""

    def on_frames(self, flat_slots: np.ndarray) -> None:
        """New frames overwrote these slots (their transitions, if any, are gone)."""

    def on_transitions(self, flat_slots: np.ndarray) -> None:
        """A transition now leaves each of these slots."""

    def draw(self, written: np.ndarray, slots_per_stream: int, needed: int, rng: np.random.Generator
             ) -> tuple[np.ndarray, np.ndarray | None]:
        """Candidate flat slots for `needed` samples, given the frames `written` per stream, and the
        probability each was drawn with (None: uniform)."""
        count = 2 * needed + 8  # about half the slots of a young memory cannot be sampled yet
        sizes = np.minimum(written, slots_per_stream)
        total = int(sizes.sum())
        if total == 0:
            raise ValueError("the replay memory is empty")
        flat = rng.integers(0, total, size=count)
        ends = np.cumsum(sizes)
        streams = np.searchsorted(ends, flat, side="right")
        oldest = written[streams] - sizes[streams]
        positions = oldest + flat - (ends[streams] - sizes[streams])
        return streams * slots_per_stream + positions % slots_per_stream, None

    def weights(self, probabilities: np.ndarray | None, valid: np.ndarray, beta: float) -> np.ndarray | None:
        """Importance weights of a minibatch drawn with `probabilities`, `valid` the slots holding a
        transition; None: all 1."""
        return None

    def update(self, flat_slots: np.ndarray, priorities: np.ndarray) -> None:
        """Nothing to learn from the losses."""

    def nbytes(self) -> int:
        """The RAM this sampler holds beside the memory's arrays."""
        return 0

    def state_dict(self) -> dict[str, Any]:
        """The sampler's scalars, for the run's state file (its per-slot arrays go in `records`)."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass

    def records(self, num_streams: int, filled: int) -> dict[str, np.ndarray]:
        """Per-slot arrays to save in the memory's file: name -> (num_streams, filled) array."""
        return {}

    def load_records(self, read: Callable[[str, tuple[int, ...], Any], np.ndarray | None],
                     num_streams: int, filled: int) -> None:
        """Restore what `records` saved; `read(name, shape, dtype)` gives None for a record the file lacks."""


class PrioritizedSampler(UniformSampler):
    """Proportional prioritized replay over all K streams' slots (see the module docstring)."""

    def __init__(self, num_slots: int, alpha: float = 0.6, epsilon: float = 1e-6) -> None:
        self.tree = SumTree(num_slots)
        self.alpha = alpha
        self.epsilon = epsilon
        self.max_priority = 1.0  # the largest p = |delta| + epsilon seen so far (before alpha)

    def on_frames(self, flat_slots: np.ndarray) -> None:
        self.tree.set(flat_slots, 0.0)

    def on_transitions(self, flat_slots: np.ndarray) -> None:
        self.tree.set(flat_slots, self.max_priority ** self.alpha)

    def draw(self, written: np.ndarray, slots_per_stream: int, needed: int, rng: np.random.Generator
             ) -> tuple[np.ndarray, np.ndarray | None]:
        total = self.tree.total
        if total <= 0.0:
            raise ValueError("the replay memory holds no sampleable transition")
        targets = (np.arange(needed) + rng.random(needed)) * (total / needed)
        flat = np.minimum(self.tree.find(targets), self.tree.size - 1)
        return flat, self.tree.leaves[flat] / total

    def weights(self, probabilities: np.ndarray | None, valid: np.ndarray, beta: float) -> np.ndarray | None:
        """(N P(i))^-beta, N the transitions held, normalized by the minibatch's largest weight."""
        assert probabilities is not None
        w = (int(np.count_nonzero(valid)) * np.maximum(probabilities, 1e-300)) ** -beta
        return (w / w.max()).astype(np.float32)

    def update(self, flat_slots: np.ndarray, priorities: np.ndarray) -> None:
        """New priorities |delta| + epsilon for the sampled slots (a slot drawn twice gets its last)."""
        p = np.abs(np.asarray(priorities, dtype=np.float64)) + self.epsilon
        self.max_priority = max(self.max_priority, float(p.max()))
        self.tree.set(flat_slots, p ** self.alpha)

    def nbytes(self) -> int:
        return self.tree.nodes.nbytes

    def state_dict(self) -> dict[str, Any]:
        return {"max_priority": self.max_priority}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        value = state.get("max_priority")
        if type(value) is not float or not value > 0.0 or value != value or value == float("inf"):
            raise ValueError(f"the sampler's max_priority {value!r} is not a positive number")
        self.max_priority = value

    def records(self, num_streams: int, filled: int) -> dict[str, np.ndarray]:
        """The tree's leaves; the sums are rebuilt from them on load."""
        return {"priorities": self.tree.leaves.reshape(num_streams, -1)[:, :filled]}

    def load_records(self, read: Callable[[str, tuple[int, ...], Any], np.ndarray | None],
                     num_streams: int, filled: int) -> None:
        found = read("priorities", (num_streams, filled), np.float64)
        if found is None:
            raise ValueError("the file holds no priorities, and this run samples by priority")
        leaves = np.zeros((num_streams, self.tree.size // num_streams))
        leaves[:, :filled] = found
        if not np.isfinite(leaves).all() or leaves.min() < 0:
            raise ValueError("the file's priorities are not finite non-negative numbers")
        self.tree.set_all(leaves.reshape(-1))


def make_sampler(replay: str, num_slots: int, alpha: float = 0.6, epsilon: float = 1e-6) -> UniformSampler:
    """The sampler a config's `replay` setting names."""
    return PrioritizedSampler(num_slots, alpha, epsilon) if replay == "prioritized" else UniformSampler()


def sampler_bytes(replay: str, num_slots: int) -> int:
    """What `make_sampler(replay, num_slots).nbytes()` will be, without building it: a sum tree
    holds two float64 nodes per leaf, its leaves `num_slots` rounded up to a power of 2."""
    return 2 * tree_leaves(num_slots) * 8 if replay == "prioritized" else 0
