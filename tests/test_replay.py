"""Tests for the frame-once replay memory (atari_dqn.learning.replay).

A small simulator stands in for K lock-stepped Atari environments. Every frame it draws encodes
(stream, episode, step) in its pixels, and it keeps the ground truth of every episode (frames,
actions, rewards, terminals, how the episode ended), so each sampled stack, return, discount and
next stack can be checked exactly against what the environment showed.

The memory is driven the way the training loop drives it: `add_first` with the whole first stack at
an episode start (the step after an episode ended is a reset step), `add_step` with the newest frame
of the next observation otherwise.
"""

from __future__ import annotations

import pickle
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import pytest

from atari_dqn.learning.replay import Batch, ReplayMemory
from atari_dqn.learning.samplers import PrioritizedSampler

HISTORY = 4
FRAME_SHAPE = (3, 3)
NUM_ACTIONS = 18
T_OFFSET = 16  # steps t >= -(HISTORY - 1) are stored as t + T_OFFSET > 0


# --------------------------------------------------------------------------- frames
def encode(stream: int, episode: int, t: int) -> np.ndarray:
    """A unique 3x3 frame for step t (t < 0: the real frames before the episode's first one)."""
    v = t + T_OFFSET
    return np.array([[1, stream, episode % 256],
                     [episode // 256, v % 256, v // 256],
                     [(stream * 31 + episode * 7 + t) % 256, 0xAA, 0x55]], dtype=np.uint8)


def decode(frames: np.ndarray) -> np.ndarray:
    """(..., 3, 3) frames -> (..., 3) int64 array of (stream, episode, t); checks the frames are real."""
    f = frames.astype(np.int64)
    assert np.all(f[..., 0, 0] == 1), "a zero (padding) frame where a real frame was expected"
    stream, episode = f[..., 0, 1], f[..., 0, 2] + 256 * f[..., 1, 0]
    t = f[..., 1, 1] + 256 * f[..., 1, 2] - T_OFFSET
    assert np.all(f[..., 2, 0] == (stream * 31 + episode * 7 + t) % 256), "corrupt frame"
    return np.stack([stream, episode, t], axis=-1)


# --------------------------------------------------------------------------- simulator
@dataclass
class Episode:
    """One planned episode of one stream, and what has been recorded of it so far."""

    stream: int
    index: int
    start: int  # absolute write position (in its stream) of the first frame of its first stack
    length: int  # planned number of transitions; the final state is step `length`
    truncated: bool  # ends by truncation (else by game over, a terminal)
    life_losses: frozenset[int]  # steps whose transition loses a life (terminal, episode goes on)
    zero_history: bool  # the reset stack's older frames are zeros (else real earlier frames)
    actions: list[int] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    terminals: list[bool] = field(default_factory=list)
    _obs: dict[int, np.ndarray] = field(default_factory=dict, repr=False)  # obs cache

    @property
    def steps(self) -> int:
        """Transitions recorded so far."""
        return len(self.actions)

    @property
    def ended(self) -> bool:
        return self.steps == self.length

    def frame(self, t: int) -> np.ndarray:
        if t < 0 and self.zero_history:
            return np.zeros(FRAME_SHAPE, dtype=np.uint8)
        return encode(self.stream, self.index, t)

    def obs(self, t: int) -> np.ndarray:
        """The observation stack the environment showed at step t (newest frame last)."""
        if t not in self._obs:
            self._obs[t] = np.stack([self.frame(t - HISTORY + 1 + i) for i in range(HISTORY)])
        return self._obs[t]

    def pos(self, t: int) -> int:
        """Absolute write position of the newest frame of step t."""
        return self.start + HISTORY - 1 + t


class Sim:
    """K lock-stepped toy environments feeding one or more replay memories identically."""

    def __init__(self, memory: ReplayMemory, seed: int = 0, lengths=(1, 12), p_truncate: float = 0.5,
                 p_life_loss: float = 0.0, zero_history: bool | None = None) -> None:
        assert memory.history == HISTORY
        self.memory = memory
        self.sinks = [memory]  # every memory here receives the same calls
        self.rng = np.random.default_rng(seed)
        self.k = memory.num_streams
        # lengths: one (low, high) range for all streams, or one range per stream
        self.lengths = list(lengths) if isinstance(lengths[0], tuple) else [tuple(lengths)] * self.k
        self.p_truncate, self.p_life_loss, self.zero_history = p_truncate, p_life_loss, zero_history
        self.written = [0] * self.k  # frames written per stream (mirrors the documented protocol)
        self.episodes: dict[tuple[int, int], Episode] = {}
        self.count = [0] * self.k
        self.current = [self._new_episode(s) for s in range(self.k)]
        self._add_first(list(range(self.k)))

    def _new_episode(self, s: int) -> Episode:
        low, high = self.lengths[s]
        length = int(self.rng.integers(low, high + 1))
        lives = frozenset(np.flatnonzero(self.rng.random(length - 1) < self.p_life_loss).tolist())
        zero = bool(self.rng.random() < 0.5) if self.zero_history is None else self.zero_history
        ep = Episode(s, self.count[s], self.written[s], length, bool(self.rng.random() < self.p_truncate),
                     lives, zero)
        self.episodes[(s, ep.index)] = ep
        self.count[s] += 1
        self.written[s] += HISTORY
        return ep

    def _add_first(self, streams: list[int]) -> None:
        obs = np.stack([self.current[s].obs(0) for s in streams])
        for m in self.sinks:
            m.add_first(np.array(streams, dtype=np.int64), obs)

    def step(self) -> None:
        """One lock-step: streams whose episode ended reset, the others act (randomly, as planned)."""
        reset = [s for s in range(self.k) if self.current[s].ended]
        acting = [s for s in range(self.k) if not self.current[s].ended]
        if acting:
            moves = []
            for s in acting:
                ep = self.current[s]
                t = ep.steps
                last = t == ep.length - 1
                moves.append((s, int(self.rng.integers(NUM_ACTIONS)), float(self.rng.integers(-3, 4)),
                              t in ep.life_losses or (last and not ep.truncated), last))
            self.act(moves)
        if reset:
            for s in reset:
                self.current[s] = self._new_episode(s)
            self._add_first(reset)

    def act(self, moves: list[tuple[int, int, float, bool, bool]]) -> None:
        """Record (stream, action, reward, terminal, episode_end) for some streams in one add_step."""
        frames = []
        for s, a, r, term, end in moves:
            ep = self.current[s]
            assert not ep.ended
            ep.actions.append(a), ep.rewards.append(r), ep.terminals.append(term)
            if end:
                ep.length = ep.steps  # a scripted episode ends where the script says
            self.written[s] += 1
            frames.append(ep.frame(ep.steps))
        streams, actions, rewards, terminals, ends = zip(*moves)
        for m in self.sinks:
            m.add_step(np.array(streams, dtype=np.int64), np.array(actions, dtype=np.int64),
                       np.array(rewards, dtype=np.float32), np.array(terminals, dtype=bool),
                       np.array(ends, dtype=bool), np.stack(frames))

    def run(self, steps: int) -> None:
        for _ in range(steps):
            self.step()

    # ----------------------------------------------------------------- ground truth
    def oldest(self, s: int) -> int:
        """Absolute position of the oldest frame still held for stream s."""
        m = self.memory.slots_per_stream
        return self.written[s] - min(self.written[s], m)

    def target(self, ep: Episode, t: int) -> tuple[float, float, int] | None:
        """(n-step return, discount, step of the next state) from step t, or None if not sampleable."""
        n, gamma = self.memory.n_step, self.memory.gamma
        if t >= ep.steps:
            return None  # no transition leaves step t (yet): the final state, or the newest frame
        if ep.pos(t) - (HISTORY - 1) < self.oldest(ep.stream):
            return None  # the stack reaches back past the oldest frame held
        ret, disc = 0.0, 1.0
        for k in range(n):
            u = t + k
            if k > 0 and ep.ended and u == ep.length:
                return ret, disc, u  # truncated: bootstrap from the episode's final state
            if u >= ep.steps:
                return None  # the window needs a transition not recorded yet
            ret += disc * ep.rewards[u]
            disc *= gamma
            if ep.terminals[u]:
                return ret, 0.0, u + 1
        return ret, disc, t + n

    def sampleable(self) -> dict[tuple[int, int, int], tuple[float, float, int]]:
        out = {}
        for (s, e), ep in self.episodes.items():
            if ep.pos(ep.length) < self.oldest(s):
                continue  # entirely overwritten
            for t in range(ep.steps):
                target = self.target(ep, t)
                if target is not None:
                    out[(s, e, t)] = target
        return out


# --------------------------------------------------------------------------- checks
def make_memory(capacity: int = 4000, streams: int = 1, n_step: int = 1, gamma: float = 0.5,
                seed: int = 0, prioritized: bool = False) -> ReplayMemory:
    """A memory on tiny frames; `prioritized`: drawn by a sum tree (all at max priority, so the
    draws differ from uniform ones but every check of what a sample holds still applies)."""
    sampler = PrioritizedSampler(capacity // streams * streams) if prioritized else None
    return ReplayMemory(capacity, streams, FRAME_SHAPE, history=HISTORY, gamma=gamma, n_step=n_step,
                        seed=seed, sampler=sampler)


SAMPLERS = pytest.mark.parametrize("prioritized", [False, True], ids=["uniform", "prioritized"])


def check_batch(sim: Sim, batch: Batch, batch_size: int) -> list[tuple[int, int, int]]:
    """Check every row of `batch` exactly against the ground truth; return the sampled keys."""
    mem = sim.memory
    assert batch.states.shape == (batch_size, HISTORY) + FRAME_SHAPE
    assert batch.next_states.shape == batch.states.shape
    assert batch.states.dtype == np.uint8 and batch.next_states.dtype == np.uint8
    assert batch.actions.dtype == np.int64 and batch.actions.shape == (batch_size,)
    assert batch.returns.dtype == np.float32 and batch.returns.shape == (batch_size,)
    assert batch.discounts.dtype == np.float32 and batch.discounts.shape == (batch_size,)
    assert batch.streams.dtype == np.int64 and batch.slots.dtype == np.int64
    expected = sim.sampleable()
    keys = [tuple(int(v) for v in row) for row in decode(batch.states[:, -1])]
    bad = [key for key in keys if key not in expected]
    assert not bad, f"sampled {bad[:5]}, which are not sampleable transitions"
    want = {name: [] for name in ("states", "next_states", "actions", "returns", "discounts", "streams")}
    for s, e, t in keys:
        ep = sim.episodes[(s, e)]
        ret, disc, t_next = expected[(s, e, t)]
        for name, value in zip(want, (ep.obs(t), ep.obs(t_next), ep.actions[t], ret, disc, s)):
            want[name].append(value)
    for name, values in want.items():
        got, values = getattr(batch, name), np.array(values)
        if name in ("returns", "discounts"):
            ok = np.isclose(got, values, rtol=1e-6, atol=1e-5)  # float32 sums of rewards ~1
        else:
            ok = (got == values).reshape(batch_size, -1).all(axis=1)
        wrong = np.flatnonzero(~ok)
        assert not len(wrong), (f"{name} wrong for {[keys[i] for i in wrong[:5]]}: "
                                f"got {got[wrong[:1]]}, expected {values[wrong[:1]]}")
    assert np.all((0 <= batch.slots) & (batch.slots < mem.slots_per_stream))
    held = mem.frames[batch.streams, batch.slots]
    assert np.array_equal(held, batch.states[:, -1]), "streams/slots do not hold the newest frame"
    return keys


def check_sampling(sim: Sim, batch_size: int = 64) -> list[tuple[int, int, int]]:
    """Sample once: a ValueError exactly when nothing is sampleable, else an exactly-checked batch."""
    if not sim.sampleable():
        with pytest.raises(ValueError):
            sim.memory.sample(batch_size)
        return []
    return check_batch(sim, sim.memory.sample(batch_size), batch_size)


def one_episode(memory: ReplayMemory, rewards, terminals, end: bool, actions=None) -> Sim:
    """A single-stream Sim fed one hand-written episode (real older reset frames)."""
    sim = Sim(memory, lengths=(10**4, 10**4), zero_history=False)  # never ends unless scripted
    for t, (r, term) in enumerate(zip(rewards, terminals)):
        a = t % NUM_ACTIONS if actions is None else actions[t]
        sim.act([(0, a, float(r), bool(term), end and t == len(rewards) - 1)])
    return sim


def sample_all(sim: Sim, draws: int = 2000) -> dict[int, tuple[float, float, int]]:
    """Step -> (return, discount, next step) of every distinct transition seen in `draws` samples."""
    batch = sim.memory.sample(draws)
    check_batch(sim, batch, draws)
    seen = {}
    for i, (_, _, t) in enumerate(decode(batch.states[:, -1])):
        t_next = int(decode(batch.next_states[i, -1])[2])
        seen[int(t)] = (float(batch.returns[i]), float(batch.discounts[i]), t_next)
    return seen


# --------------------------------------------------------------------------- tests
def test_simulator_frames_are_unique_and_decodable():
    frames = [encode(s, e, t) for s in range(3) for e in (0, 1, 255, 256, 300) for t in range(-3, 300, 7)]
    keys = [tuple(r) for r in decode(np.stack(frames))]
    assert len(set(keys)) == len(frames)
    assert keys[0] == (0, 0, -3)


@SAMPLERS
@pytest.mark.parametrize("zero_history", [True, False, None], ids=["zeros", "real", "mixed"])
@pytest.mark.parametrize("n_step", [1, 3])
def test_sampled_stacks_are_the_true_observations(zero_history, n_step, prioritized):
    """Invariant 1: states/next_states are exactly what the env showed, from the very first step on."""
    mem = make_memory(capacity=4000, streams=3, n_step=n_step, prioritized=prioritized)
    sim = Sim(mem, seed=1, lengths=(1, 9), p_life_loss=0.1, zero_history=zero_history)
    seen = Counter()
    for _ in range(80):  # sample after every step: right after starts, ends and resets too
        seen.update((s, t) for s, _, t in check_sampling(sim, batch_size=32))
        sim.step()
    # first states of episodes were sampled (they must be sampleable)
    assert all(any(key == (s, 0) for key in seen) for s in range(3))


@SAMPLERS
@pytest.mark.parametrize("streams, n_step", [(1, 1), (1, 3), (3, 1), (3, 3)])
def test_wrap_around_never_uses_overwritten_frames(streams, n_step, prioritized):
    """Invariant 2: a small memory wraps many times; samples only come from the newest frames."""
    mem = make_memory(capacity=11 * streams, streams=streams, n_step=n_step, prioritized=prioritized)
    m = mem.slots_per_stream
    sim = Sim(mem, seed=2, lengths=(1, 7), p_life_loss=0.1)
    for _ in range(300):  # about 30 wraps
        sim.step()
        for s, e, t in check_sampling(sim, batch_size=16):
            ep = sim.episodes[(s, e)]
            # the whole stack, and the next one, lie within the last m frames written
            assert ep.pos(t) - (HISTORY - 1) >= sim.written[s] - m
            assert ep.pos(t) < sim.written[s] - 1  # never the newest frame (no transition yet)
    assert min(sim.written) > 25 * m


@pytest.mark.parametrize("truncated", [False, True], ids=["terminated", "truncated"])
def test_episode_end(truncated):
    """Invariant 3: terminal -> discount 0; truncation -> gamma^k from the final observation;
    the final state is never a start; the first state is."""
    mem = make_memory(n_step=1, gamma=0.9)
    rewards = [1.0, 2.0, 3.0]
    sim = one_episode(mem, rewards, [False, False, not truncated], end=True)
    seen = sample_all(sim)
    assert sorted(seen) == [0, 1, 2]  # first state in, final state (step 3) out
    ret, disc, t_next = seen[2]
    assert ret == 3.0
    assert t_next == 3  # next state: the episode's final observation
    assert disc == (pytest.approx(0.9) if truncated else 0.0)
    assert seen[0] == (1.0, pytest.approx(0.9), 1)


def test_episode_end_then_reset_never_mixes_episodes():
    """Invariant 3: a new episode after an end samples its own first stack, not the old frames."""
    for zero_history in (True, False):
        mem = make_memory(capacity=200, streams=1, n_step=3)
        sim = Sim(mem, seed=3, lengths=(1, 2), p_truncate=0.5, zero_history=zero_history)
        for _ in range(40):  # episodes of 1-2 steps: an episode boundary every other step
            sim.step()
            keys = check_sampling(sim, batch_size=64)
            assert all(sim.episodes[(s, e)].length > t for s, e, t in keys)


def test_one_step_episode_is_sampleable():
    """A truncated 1-step episode: its only transition bootstraps from the final state."""
    mem = make_memory(n_step=3, gamma=0.5)
    sim = one_episode(mem, [5.0], [False], end=True)
    assert sample_all(sim, 200) == {0: (5.0, 0.5, 1)}


@pytest.mark.parametrize("n_step", [1, 3])
def test_life_loss_is_terminal_and_the_episode_goes_on(n_step):
    """Invariant 4: a lost life ends the value chain (discount 0) but not the episode."""
    mem = make_memory(n_step=n_step, gamma=0.5)
    rewards = [1.0, 2.0, 4.0, 8.0, 16.0, 32.0]
    terminals = [False, True, False, False, False, False]  # a life lost on the step out of step 1
    sim = one_episode(mem, rewards, terminals, end=True)  # then truncated after step 5
    seen = sample_all(sim)
    assert sorted(seen) == list(range(6))
    if n_step == 1:
        assert seen[1] == (2.0, 0.0, 2)
        assert seen[2] == (4.0, 0.5, 3)  # the episode continues after the life loss
    else:
        assert seen[0] == (1.0 + 0.5 * 2.0, 0.0, 2)  # the window stops at the life loss
        assert seen[1] == (2.0, 0.0, 2)
        assert seen[2] == (4.0 + 4.0 + 4.0, 0.125, 5)  # stack still shows frames before the loss
        assert seen[4] == (16.0 + 16.0, 0.25, 6)  # truncated: bootstrap from the final state


def test_life_losses_in_simulation():
    """Invariant 4 at scale: frequent life losses across many episodes and streams."""
    mem = make_memory(capacity=600, streams=2, n_step=3)
    sim = Sim(mem, seed=4, lengths=(3, 15), p_life_loss=0.3)
    sim.run(120)
    keys = [k for _ in range(10) for k in check_sampling(sim, batch_size=128)]
    after_loss = [k for k in keys if any(l < k[2] for l in sim.episodes[k[:2]].life_losses)]
    assert after_loss, "transitions after a life loss are sampled"


@pytest.mark.parametrize("ending", ["truncated", "terminated", "running"])
def test_n_step_returns_by_hand(ending):
    """Invariant 5: n=3, gamma=0.5, rewards 1, 2, 4, 8."""
    mem = make_memory(n_step=3, gamma=0.5)
    rewards = [1.0, 2.0, 4.0, 8.0]
    sim = one_episode(mem, rewards, [False, False, False, ending == "terminated"], end=ending != "running")
    seen = sample_all(sim)
    assert seen[0] == (3.0, 0.125, 3)
    if ending == "running":
        assert seen[1] == (6.0, 0.125, 4)
        # steps 2 and 3 need transitions out of steps 4 and 5, not recorded yet
        assert sorted(seen) == [0, 1]
    elif ending == "truncated":
        assert seen[1] == (6.0, 0.125, 4)  # the window just reaches the final state
        assert seen[2] == (8.0, 0.25, 4)
        assert seen[3] == (8.0, 0.5, 4)
    else:
        assert seen[1] == (6.0, 0.0, 4)  # the game-over transition is inside the window
        assert seen[2] == (8.0, 0.0, 4)
        assert seen[3] == (8.0, 0.0, 4)


def test_n_step_newest_steps_become_sampleable_as_they_complete():
    """Invariant 5: a window is sampleable exactly once its n transitions are recorded."""
    mem = make_memory(n_step=3, gamma=0.5)
    sim = one_episode(mem, [1.0, 1.0], [False, False], end=False)
    with pytest.raises(ValueError):
        mem.sample(8)  # 2 transitions: no window of 3 is complete yet
    for t in range(2, 8):  # record the transition out of step t
        sim.act([(0, 0, 1.0, False, False)])
        assert sorted(sample_all(sim, 500)) == list(range(t - 1))


@pytest.mark.parametrize("n_step, gamma", [(3, 0.5), (1, 0.99), (5, 0.9)])
def test_n_step_returns_in_simulation(n_step, gamma):
    """Invariant 5 at scale, with truncations, game overs and life losses in the windows."""
    mem = make_memory(capacity=2 * 60, streams=2, n_step=n_step, gamma=gamma)
    sim = Sim(mem, seed=5, lengths=(1, 8), p_life_loss=0.15)
    for _ in range(12):
        sim.run(15)
        check_sampling(sim, batch_size=256)


def test_streams_in_lock_step_with_different_episode_lengths():
    """Invariant 6: K streams, different episode lengths; all covered, streams/slots consistent."""
    lengths = [(1, 2), (3, 6), (10, 20), (40, 60)]
    mem = make_memory(capacity=4 * 50, streams=4, n_step=3)
    sim = Sim(mem, seed=6, lengths=lengths, p_life_loss=0.05)
    covered = Counter()
    for _ in range(20):
        sim.run(10)
        covered.update(s for s, _, _ in check_sampling(sim, batch_size=128))
    assert set(covered) == {0, 1, 2, 3}
    assert all(c > 200 for c in covered.values())  # each stream gets a fair share
    assert sim.count[0] > 30 and sim.count[3] <= 6  # the streams really do differ


def test_uniform_over_sampleable_transitions():
    """Invariant 7: every sampleable transition appears, each about equally often."""
    mem = make_memory(capacity=3 * 40, streams=3, n_step=3, seed=7)
    sim = Sim(mem, seed=7, lengths=[(1, 4), (5, 12), (20, 30)], p_life_loss=0.1)
    sim.run(150)
    expected = sim.sampleable()
    draws = 40_000
    batch = mem.sample(draws)
    counts = Counter(tuple(int(v) for v in row) for row in decode(batch.states[:, -1]))
    assert set(counts) == set(expected)
    mean = draws / len(expected)
    worst = max(abs(c - mean) for c in counts.values())
    assert worst < 5 * np.sqrt(mean), (mean, sorted(counts.values())[:3], sorted(counts.values())[-3:])
    chi2 = sum((c - mean) ** 2 / mean for c in counts.values())
    dof = len(expected) - 1
    assert chi2 < dof + 6 * np.sqrt(2 * dof)


def checkpoint_round_trip(mem: ReplayMemory, restored: ReplayMemory, path) -> None:
    """The checkpoint's path (runs/train.py): the memory's file, and beside it, in the run's state,
    the sampling RNG and the sampler's scalars (through pickle, as torch.save would)."""
    mem.save(path)
    state = pickle.loads(pickle.dumps({"replay_rng": mem.rng.bit_generator.state, "sampler": mem.sampler.state_dict()}))
    restored.rng.bit_generator.state = state["replay_rng"]
    restored.sampler.load_state_dict(state["sampler"])
    restored.load(path)


@SAMPLERS
def test_checkpoint_round_trip_gives_identical_samples(prioritized, tmp_path):
    """Invariant 8: a memory restored from a checkpoint samples identically."""
    args = dict(capacity=3 * 30, streams=3, n_step=3, prioritized=prioritized)
    mem = make_memory(**args, seed=8)
    sim = Sim(mem, seed=8, lengths=(1, 10), p_life_loss=0.1)
    sim.run(70)
    batch = mem.sample(32)
    mem.update_priorities(batch, np.arange(32) / 7.0)  # uneven priorities (ignored by a uniform sampler)
    mem.sample(17)  # move the RNG off its seed
    restored = make_memory(**args, seed=123)
    checkpoint_round_trip(mem, restored, tmp_path / "replay.npz")
    assert len(restored) == len(mem)

    def same(a: Batch, b: Batch) -> None:
        for name in Batch.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)

    for size in (1, 32, 100):
        same(mem.sample(size), restored.sample(size))
    sim.sinks.append(restored)  # both keep receiving the same steps
    for _ in range(5):
        sim.run(9)
        same(mem.sample(64), restored.sample(64))
    check_batch(sim, restored.sample(64), 64)


def test_load_rejects_a_file_of_a_different_shape(tmp_path):
    make_memory(capacity=60, streams=3).save(tmp_path / "replay.npz")
    with pytest.raises(ValueError, match="layout"):
        make_memory(capacity=90, streams=3).load(tmp_path / "replay.npz")


@pytest.mark.parametrize("fill", ["nothing", "first stack only"])
def test_sample_without_transitions_raises(fill):
    """Invariant 9: nothing to sample -> ValueError."""
    mem = make_memory(streams=2)
    if fill != "nothing":
        mem.add_first(np.array([0, 1]), np.stack([encode(s, 0, 0)[None].repeat(HISTORY, 0) for s in (0, 1)]))
    assert len(mem) == 0
    with pytest.raises(ValueError):
        mem.sample(4)


def test_actions_rewards_values_and_dtypes():
    """Invariant 9: actions come back as int64 with their values; returns/discounts float32."""
    mem = make_memory(n_step=1, gamma=0.99)
    actions = [17, 0, 5, 9, 3, 12]
    rewards = [1.5, -1.0, 0.0, 250.0, -0.25, 7.0]
    sim = one_episode(mem, rewards, [False] * 6, end=False, actions=actions)
    batch = mem.sample(500)
    check_batch(sim, batch, 500)
    assert batch.actions.dtype == np.int64
    assert batch.returns.dtype == np.float32 and batch.discounts.dtype == np.float32
    t = decode(batch.states[:, -1])[:, 2]
    np.testing.assert_array_equal(batch.actions, np.array(actions)[t])
    np.testing.assert_array_equal(batch.returns, np.array(rewards, dtype=np.float32)[t])
    np.testing.assert_array_equal(batch.discounts, np.float32(0.99))
    assert set(t) == set(range(6))
    assert len(mem) == 6


def test_capacity_too_small_raises():
    with pytest.raises(ValueError):
        ReplayMemory(4 * (HISTORY + 3), 4, FRAME_SHAPE, history=HISTORY, n_step=3)


def test_memory_footprint_per_transition():
    """Invariant 10: 84x84 frames stored once: at most 7,200 bytes per transition of capacity."""
    capacity = 10_000
    mem = ReplayMemory(capacity, 4, (84, 84), history=4, gamma=0.99, n_step=3)
    assert mem.slots_per_stream * mem.num_streams == capacity
    assert 84 * 84 * capacity <= mem.nbytes() <= 7_200 * capacity


@pytest.mark.parametrize("replay", ["uniform", "prioritized"])
@pytest.mark.parametrize("capacity, streams, shape", [(10_000, 4, (84, 84)), (10_001, 3, (10, 12)), (64, 1, (84, 84))])
def test_memory_bytes_predicts_what_the_memory_allocates(capacity, streams, shape, replay):
    from atari_dqn.learning.replay import memory_bytes
    from atari_dqn.learning.samplers import make_sampler

    sampler = make_sampler(replay, capacity // streams * streams)
    memory = ReplayMemory(capacity, streams, frame_shape=shape, sampler=sampler)
    assert memory_bytes(capacity, streams, shape, replay=replay) == memory.nbytes()
