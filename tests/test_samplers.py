"""Tests for the samplers (atari_dqn.learning.samplers): the sum tree, and proportional prioritized replay
over the frame-once memory (Schaul et al. 2016): draw frequencies, importance weights, priority
updates of exactly the sampled slots, slots leaving the tree when overwritten, files round trips."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from atari_dqn.learning.replay import ReplayMemory
from atari_dqn.learning.samplers import PrioritizedSampler, SumTree, UniformSampler, make_sampler

FRAME = (6, 6)
HISTORY = 4


# --------------------------------------------------------------------------- the sum tree
@pytest.mark.parametrize("size", [1, 2, 5, 8, 1000])
def test_sum_tree_totals_and_finds_the_prefix_sum_interval(size):
    rng = np.random.default_rng(size)
    tree = SumTree(size)
    leaves = rng.random(size) * (rng.random(size) < 0.7)  # some zeros
    leaves[0] = max(leaves[0], 0.1)
    tree.set(np.arange(size), leaves)
    assert tree.total == pytest.approx(leaves.sum())
    values = rng.random(500) * tree.total
    found = tree.find(values)
    expected = np.searchsorted(np.cumsum(leaves), values, side="right")
    np.testing.assert_array_equal(found, expected)
    assert (leaves[found] > 0).all()  # a zero leaf is never found


def test_sum_tree_rebuilt_from_its_leaves_is_bit_for_bit_the_updated_one():
    rng = np.random.default_rng(0)
    tree = SumTree(37)
    for _ in range(200):
        idx = rng.integers(0, 37, size=4)  # duplicates too
        tree.set(idx, rng.random(4))
    rebuilt = SumTree(37)
    rebuilt.set_all(tree.leaves.copy())
    np.testing.assert_array_equal(rebuilt.nodes, tree.nodes)


# --------------------------------------------------------------------------- over the memory
def filled_memory(streams: int = 2, steps: int = 40, capacity: int = 400, seed: int = 0,
                  n_step: int = 1, alpha: float = 0.6) -> ReplayMemory:
    """A prioritized memory after `steps` lock-steps of episodes of 10 steps; frame value = step."""
    mem = ReplayMemory(capacity, streams, FRAME, history=HISTORY, gamma=0.9, n_step=n_step, seed=seed,
                       sampler=PrioritizedSampler(capacity // streams * streams, alpha=alpha, epsilon=1e-6))
    all_streams = np.arange(streams)
    mem.add_first(all_streams, np.zeros((streams, HISTORY, *FRAME), np.uint8))
    for t in range(steps):
        end = np.full(streams, (t + 1) % 10 == 0)
        mem.add_step(all_streams, np.full(streams, t % 3), np.ones(streams, np.float32), end, end,
                     np.full((streams, *FRAME), (t + 1) % 256, np.uint8))
        if end[0]:
            mem.add_first(all_streams, np.zeros((streams, HISTORY, *FRAME), np.uint8))
    return mem


def valid_slots(mem: ReplayMemory) -> np.ndarray:
    return np.flatnonzero(mem.valid.reshape(-1))


def test_new_transitions_enter_at_the_max_priority_and_only_transitions_have_one():
    mem = filled_memory()
    sampler = mem.sampler
    leaves = sampler.tree.leaves
    valid = np.zeros(len(leaves), bool)
    valid[valid_slots(mem)] = True
    assert (leaves[valid] == 1.0).all() and (leaves[~valid] == 0).all()  # max priority starts at 1
    batch = mem.sample(8)
    mem.update_priorities(batch, np.full(8, 3.0))
    assert sampler.max_priority == pytest.approx(3.0 + 1e-6)
    streams = np.arange(2)
    mem.add_step(streams, np.zeros(2), np.zeros(2, np.float32), np.zeros(2, bool), np.zeros(2, bool),
                 np.zeros((2, *FRAME), np.uint8))
    newest = streams * mem.slots_per_stream + (mem.written - 2) % mem.slots_per_stream
    np.testing.assert_allclose(sampler.tree.leaves[newest], (3.0 + 1e-6) ** 0.6)


def test_draw_frequencies_are_proportional_to_priority_to_the_alpha():
    """40,000 draws over 76 transitions with priorities spread over 1..20: each slot's count lies
    within 5 standard deviations of N P(i), and the chi-square statistic within 6 of its spread."""
    mem = filled_memory(streams=2, steps=40)
    slots = valid_slots(mem)
    streams, within = slots // mem.slots_per_stream, slots % mem.slots_per_stream
    rng = np.random.default_rng(1)
    priorities = rng.uniform(1.0, 20.0, len(slots))
    mem.sampler.update(slots, priorities - 1e-6)  # so that p = |delta| + epsilon is exactly `priorities`
    p = priorities ** 0.6
    expected_prob = dict(zip(zip(streams.tolist(), within.tolist()), p / p.sum()))
    counts: Counter = Counter()
    draws = 0
    for _ in range(160):
        batch = mem.sample(250)
        counts.update(zip(batch.streams.tolist(), batch.slots.tolist()))
        draws += 250
    assert set(counts) <= set(expected_prob)
    chi2 = 0.0
    for key, prob in expected_prob.items():
        mean = draws * prob
        sd = np.sqrt(draws * prob * (1 - prob))
        assert abs(counts[key] - mean) < 5 * sd, (key, counts[key], mean)
        chi2 += (counts[key] - mean) ** 2 / mean
    dof = len(expected_prob) - 1
    assert chi2 < dof + 6 * np.sqrt(2 * dof)


def test_importance_weights_follow_the_formula():
    mem = filled_memory(steps=30)
    slots = valid_slots(mem)
    mem.sampler.update(slots, np.linspace(0.5, 6.0, len(slots)))
    beta = 0.4
    batch = mem.sample(16, beta=beta)
    flat = batch.streams * mem.slots_per_stream + batch.slots
    leaves = mem.sampler.tree.leaves
    prob = leaves[flat] / leaves.sum()
    n = len(slots)
    w = (n * prob) ** -beta
    np.testing.assert_allclose(batch.weights, w / w.max(), rtol=1e-5)
    assert batch.weights.dtype == np.float32 and batch.weights.max() == pytest.approx(1.0)
    # beta = 1 undoes the prioritization fully; beta = 0 not at all.
    assert (mem.sample(16, beta=0.0).weights == 1.0).all()


def test_an_update_touches_exactly_the_sampled_slots():
    mem = filled_memory(steps=30)
    before = mem.sampler.tree.leaves.copy()
    batch = mem.sample(6)
    mem.update_priorities(batch, np.arange(1, 7, dtype=float))
    after = mem.sampler.tree.leaves
    flat = batch.streams * mem.slots_per_stream + batch.slots
    changed = np.flatnonzero(after != before)
    assert set(changed.tolist()) == set(flat.tolist())
    last = {f: i for i, f in enumerate(flat.tolist())}  # a slot drawn twice keeps its last priority
    for f, i in last.items():
        assert after[f] == pytest.approx((i + 1 + 1e-6) ** 0.6)
    assert mem.sampler.tree.total == pytest.approx(after.sum())


def test_a_slot_overwritten_by_a_new_frame_leaves_the_tree():
    mem = filled_memory(streams=1, steps=30, capacity=12)  # 12 slots: wrapped twice
    m = mem.slots_per_stream
    leaves = mem.sampler.tree.leaves
    np.testing.assert_array_equal(leaves > 0, mem.valid.reshape(-1))
    newest = (mem.written[0] - 1) % m  # holds the newest frame, no transition yet
    assert leaves[newest] == 0
    mem.sampler.update(np.flatnonzero(leaves), np.full(np.count_nonzero(leaves), 5.0))
    victim = mem.written[0] % m  # the next frame goes here
    assert leaves[victim] > 0
    mem.add_step(np.array([0]), np.array([1]), np.ones(1, np.float32), np.zeros(1, bool), np.zeros(1, bool),
                 np.zeros((1, *FRAME), np.uint8))
    assert leaves[victim] == 0  # its old transition is gone
    assert leaves[(victim - 1) % m] == pytest.approx((5.0 + 1e-6) ** 0.6)  # the new one, at max priority
    assert mem.sampler.tree.total == pytest.approx(leaves.sum())


def test_prioritized_memory_file_round_trip_restores_the_tree(tmp_path):
    mem = filled_memory(steps=33)
    batch = mem.sample(10)
    mem.update_priorities(batch, np.linspace(0.1, 9.0, 10))
    mem.save(tmp_path / "replay.npz")
    fresh = filled_memory(steps=0)
    fresh.load(tmp_path / "replay.npz")
    np.testing.assert_array_equal(fresh.sampler.tree.nodes, mem.sampler.tree.nodes)
    fresh.sampler.load_state_dict(mem.sampler.state_dict())
    fresh.rng.bit_generator.state = mem.rng.bit_generator.state
    a, b = mem.sample(20, beta=0.5), fresh.sample(20, beta=0.5)
    for name in ("states", "actions", "returns", "streams", "slots", "weights"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_a_uniform_file_cannot_fill_a_prioritized_memory(tmp_path):
    uniform = ReplayMemory(400, 2, FRAME, history=HISTORY)
    uniform.add_first(np.arange(2), np.zeros((2, HISTORY, *FRAME), np.uint8))
    uniform.save(tmp_path / "replay.npz")
    with pytest.raises(ValueError, match="no priorities"):
        filled_memory(steps=0).load(tmp_path / "replay.npz")


def test_damaged_priorities_are_refused(tmp_path):
    mem = filled_memory(steps=20)
    mem.sampler.tree.leaves[3] = np.nan
    mem.save(tmp_path / "replay.npz")
    with pytest.raises(ValueError, match="priorities"):
        filled_memory(steps=0).load(tmp_path / "replay.npz")
    with pytest.raises(ValueError, match="max_priority"):
        mem.sampler.load_state_dict({"max_priority": -1.0})


def test_make_sampler_names():
    assert type(make_sampler("uniform", 10)) is UniformSampler
    assert type(make_sampler("prioritized", 10)) is PrioritizedSampler
