"""The replay memory: each frame stored once, stacks rebuilt when sampled.

A frame is what the env gives per step: an 84x84 Atari screen, or a MinAtar state of n 10x10
channels (uint8 0/1: n * 100 bytes, 400 for Breakout, kept as bytes, not bits, so a minibatch is
one gather with no unpacking; MinAtar has no frame stack, history 1).

One circular buffer per environment stream (K streams, `capacity // K` slots each). A slot
holds one frame and, once the agent has acted from it, the transition that left it: the action,
the learning reward and whether that reward ended the value chain (a terminal for learning).

At the start of an episode the whole first observation stack is written, `history - 1` older
frames and the newest one, so every stack rebuilt from the memory is exactly the observation the
environment gave, and a stack never reaches back into another episode. The older frames cost
`history - 1` slots per episode (0.3% of the memory for 1,000-step episodes).

A start slot can be sampled when its transition exists (`valid`), its whole stack is still in the
memory, and the n-step window after it is complete: it either runs n transitions, meets a
terminal (discount 0), or meets the final state of a truncated episode (bootstraps from it).
No transition is dropped at an episode's end: the last ones get shorter windows.

Which slots a minibatch holds is the sampler's choice (`samplers.py`: uniform or prioritized).
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from atari_dqn.config import Config, min_slots_per_stream
from atari_dqn.errors import UserError
from atari_dqn.learning.samplers import UniformSampler, make_sampler, sampler_bytes

_SLOT_ARRAYS = ("actions", "rewards", "terminal", "valid", "final")


@dataclass
class Batch:
    """A sampled minibatch, as numpy arrays (the agent moves them to its device)."""

    states: np.ndarray  # (B, history, *frame) uint8
    actions: np.ndarray  # (B,) int64
    returns: np.ndarray  # (B,) float32: sum_{k<n} gamma^k r_{t+k}, cut at a terminal
    discounts: np.ndarray  # (B,) float32: gamma^n, gamma^k at a truncation, 0 after a terminal
    next_states: np.ndarray  # (B, history, *frame) uint8
    streams: np.ndarray  # (B,) int64, where each sample lies (for its new priority)
    slots: np.ndarray  # (B,) int64
    weights: np.ndarray | None = None  # (B,) float32 importance weights; None: all 1 (uniform sampling)


def memory_bytes(capacity_steps: int, num_streams: int, frame_shape: tuple[int, ...] = (84, 84), *,
                 replay: str = "uniform") -> int:
    """What a `ReplayMemory(capacity_steps, num_streams, frame_shape)` holds in RAM once filled:
    per slot one frame, the action (1 byte), the reward (4) and three flags (1 each), and what the
    sampler that the config's `replay` names holds (`samplers.sampler_bytes`)."""
    slots = capacity_steps // num_streams * num_streams
    return slots * (int(np.prod(frame_shape)) + 1 + 4 + 3) + num_streams * 8 + sampler_bytes(replay, slots)


class ReplayMemory:
    """Frame-once circular replay memory over K environment streams."""

    def __init__(self, capacity_steps: int, num_streams: int, frame_shape: tuple[int, ...] = (84, 84),
                 history: int = 4, gamma: float = 0.99, n_step: int = 1, seed: int = 0,
                 sampler: UniformSampler | None = None) -> None:
        self.slots_per_stream = capacity_steps // num_streams
        if self.slots_per_stream < min_slots_per_stream(history, n_step):
            raise ValueError("replay capacity too small for the number of streams")
        self.num_streams = num_streams
        self.history = history
        self.gamma = gamma
        self.n_step = n_step
        shape = (num_streams, self.slots_per_stream)
        self.frames = np.zeros(shape + tuple(frame_shape), dtype=np.uint8)
        self.actions = np.zeros(shape, dtype=np.uint8)
        self.rewards = np.zeros(shape, dtype=np.float32)
        self.terminal = np.zeros(shape, dtype=bool)  # the transition from this slot ended the value chain
        self.valid = np.zeros(shape, dtype=bool)  # a transition leaves this slot
        self.final = np.zeros(shape, dtype=bool)  # this slot holds the last state of an episode
        self.written = np.zeros(num_streams, dtype=np.int64)  # frames ever written per stream
        self.rng = np.random.default_rng(seed)
        self.sampler = sampler if sampler is not None else UniformSampler()

    # ----------------------------------------------------------------- writing
    def _write_frames(self, streams: np.ndarray, frames: np.ndarray) -> None:
        slots = self.written[streams] % self.slots_per_stream
        self.sampler.on_frames(streams * self.slots_per_stream + slots)
        self.frames[streams, slots] = frames
        self.valid[streams, slots] = False
        self.final[streams, slots] = False
        self.terminal[streams, slots] = False
        self.written[streams] += 1

    def add_first(self, streams: np.ndarray, observations: np.ndarray) -> None:
        """Start a new episode in `streams` with their first observation stacks (n, history, H, W)."""
        for i in range(self.history):
            self._write_frames(streams, observations[:, i])

    def add_step(self, streams: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
                 terminals: np.ndarray, episode_ends: np.ndarray, next_frames: np.ndarray) -> None:
        """Record one step of `streams`: the transition out of their newest frame, then the next frame.

        `terminals`: the value chain ends here (game over, or a lost life under the Nature protocol).
        `episode_ends`: the episode is over (terminated or truncated); the next frame is its last.
        """
        slots = (self.written[streams] - 1) % self.slots_per_stream
        self.actions[streams, slots] = actions
        self.rewards[streams, slots] = rewards
        self.terminal[streams, slots] = terminals
        self.valid[streams, slots] = True
        self.sampler.on_transitions(streams * self.slots_per_stream + slots)
        self._write_frames(streams, next_frames)
        last = (self.written[streams] - 1) % self.slots_per_stream
        self.final[streams, last] = episode_ends

    # ----------------------------------------------------------------- reading
    def __len__(self) -> int:
        """Transitions stored (including the few not yet sampleable at the edges)."""
        return int(self.valid.sum())

    def nbytes(self) -> int:
        arrays = (self.frames, self.actions, self.rewards, self.terminal, self.valid, self.final, self.written)
        return self.sampler.nbytes() + sum(a.nbytes for a in arrays)

    def _stacks(self, streams: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """The `history`-frame stacks whose newest frame is at absolute `positions`."""
        offsets = np.arange(self.history - 1, -1, -1)
        slots = (positions[:, None] - offsets) % self.slots_per_stream
        return self.frames[streams[:, None], slots]

    def _window(self, streams: np.ndarray, positions: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """n-step returns from each start: (ok, returns, discounts, next positions)."""
        m = self.slots_per_stream
        written = self.written[streams]
        oldest = written - np.minimum(written, m)
        ok = (positions - (self.history - 1) >= oldest) & self.valid[streams, positions % m]
        returns = np.zeros(len(streams), dtype=np.float32)
        discounts = np.ones(len(streams), dtype=np.float32)
        steps = np.zeros(len(streams), dtype=np.int64)
        running = ok.copy()
        for k in range(self.n_step):
            slot = (positions + k) % m
            present = positions + k < written
            if k > 0:
                # The window stops at a truncated episode's last state and bootstraps from it;
                # a slot with no transition yet (the stream's newest frame) makes it incomplete.
                stop = running & present & ~self.valid[streams, slot] & self.final[streams, slot]
                incomplete = running & ~(present & (self.valid[streams, slot] | self.final[streams, slot]))
                ok &= ~incomplete
                running &= ~(stop | incomplete)
            returns += np.where(running, discounts * self.rewards[streams, slot], 0.0).astype(np.float32)
            ended = running & self.terminal[streams, slot]
            steps += running
            discounts = np.where(running, discounts * np.float32(self.gamma), discounts)
            discounts = np.where(ended, 0.0, discounts).astype(np.float32)
            running &= ~ended
        return ok, returns, discounts, positions + steps

    def sample(self, batch_size: int, beta: float = 1.0, max_tries: int = 100) -> Batch:
        """A minibatch drawn by the sampler (uniform: over the sampleable transitions), with the
        sampler's importance weights at exponent `beta` (None for a uniform one)."""
        m = self.slots_per_stream
        parts: list[tuple[np.ndarray, ...]] = []
        chances: list[np.ndarray] = []  # each accepted sample's draw probability, when the sampler gives one
        have = 0
        for _ in range(max_tries):
            flat, prob = self.sampler.draw(self.written, m, batch_size - have, self.rng)
            s = flat // m
            last = self.written[s] - 1  # the slot's newest use: its absolute position
            p = last - (last - flat % m) % m
            ok, r, d, nxt = self._window(s, p)
            parts.append((s[ok], p[ok], r[ok], d[ok], nxt[ok]))
            if prob is not None:
                chances.append(prob[ok])
            have += int(ok.sum())
            if have >= batch_size:
                break
        else:
            raise ValueError("the replay memory holds no sampleable transition")
        streams, positions, returns, discounts, next_positions = (
            np.concatenate(cols)[:batch_size] for cols in zip(*parts))
        probabilities = np.concatenate(chances)[:batch_size] if chances else None
        weights = self.sampler.weights(probabilities, self.valid, beta)
        return Batch(
            states=self._stacks(streams, positions),
            actions=self.actions[streams, positions % m].astype(np.int64),
            returns=returns.astype(np.float32),
            discounts=discounts.astype(np.float32),
            next_states=self._stacks(streams, next_positions),
            streams=streams,
            slots=positions % m,
            weights=weights,
        )

    def update_priorities(self, batch: Batch, priorities: np.ndarray) -> None:
        """Give the sampled transitions their new priorities (the sampler ignores them if uniform)."""
        self.sampler.update(batch.streams * self.slots_per_stream + batch.slots, priorities)

    # ----------------------------------------------------------------- files
    def save(self, path: Path) -> None:
        """Write the filled part of the memory to a deflate-compressed .npz (no pickle inside).

        Frames compress about 30x at level 1, at about 0.5 GB/s here; the sampler's per-slot arrays
        (`records`) go in the file, but not the sampling RNG nor the sampler's scalars: the caller keeps
        `rng.bit_generator.state` and `sampler.state_dict()` with the rest of the run's state.
        """
        filled = int(min(self.written.max(), self.slots_per_stream))
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1, allowZip64=True) as zf:
            def put(name: str, array: np.ndarray) -> None:
                with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.ascontiguousarray(array), allow_pickle=False)

            put("layout", np.array([self.num_streams, self.slots_per_stream, self.history, *self.frames.shape[2:]]))
            put("written", self.written)
            for k in range(self.num_streams):
                put(f"frames_{k}", self.frames[k, :filled])
            for name in _SLOT_ARRAYS:
                put(name, getattr(self, name)[:, :filled])
            for name, array in self.sampler.records(self.num_streams, filled).items():
                put(name, array)

    def load(self, path: Path) -> None:
        """Fill this memory from a file written by `save`; a damaged or foreign file raises ValueError.

        Every array's declared shape and dtype is checked against this memory before anything is
        read, so a crafted file cannot make it allocate more than the memory itself; each record's
        CRC is checked as it is read.
        """
        layout = [self.num_streams, self.slots_per_stream, self.history, *self.frames.shape[2:]]
        try:
            with zipfile.ZipFile(path) as zf:
                found = _read_npy(zf, "layout", None, None)
                if found.ndim != 1 or found.tolist() != layout:
                    raise ValueError(f"replay layout {found.tolist()[:8]} does not match {layout}")
                written = _read_npy(zf, "written", self.written.shape, self.written.dtype)
                if written.min() < 0:
                    raise ValueError("replay frame counts are negative")
                filled = int(min(written.max(), self.slots_per_stream))
                for k in range(self.num_streams):
                    _read_npy(zf, f"frames_{k}", (filled, *self.frames.shape[2:]), self.frames.dtype,
                              out=self.frames[k, :filled])
                for name in _SLOT_ARRAYS:
                    target = getattr(self, name)
                    target[:, :filled] = _read_npy(zf, name, (self.num_streams, filled), target.dtype)
                names = set(zf.namelist())
                self.sampler.load_records(
                    lambda name, shape, dtype: _read_npy(zf, name, shape, dtype) if f"{name}.npy" in names else None,
                    self.num_streams, filled)
                self.written[:] = written
        except ValueError:
            raise
        except Exception as e:  # zipfile, zlib and numpy raise many types for a damaged file
            raise ValueError(f"unreadable replay file ({type(e).__name__}: {e})") from None


def _read_npy(zf: zipfile.ZipFile, name: str, shape: tuple[int, ...] | None, dtype: np.dtype | None,
              out: np.ndarray | None = None) -> np.ndarray:
    """Read `name`.npy from the archive after checking its header declares `shape` and `dtype`
    (None: any, for the few-element layout record), straight into `out` when given."""
    info = zf.getinfo(f"{name}.npy")
    with zf.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version not in ((1, 0), (2, 0)):
            raise ValueError(f"replay record {name}: unsupported .npy version {version}")
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        found_shape, fortran, found_dtype = read_header(f)
        if fortran or found_dtype.hasobject:
            raise ValueError(f"replay record {name}: not a plain C-order array")
        if shape is None:
            if found_dtype.kind not in "iu" or len(found_shape) != 1 or found_shape[0] > 16:
                raise ValueError(f"replay record {name}: unexpected {found_dtype} array of shape {found_shape}")
        elif tuple(found_shape) != tuple(shape) or found_dtype != np.dtype(dtype):
            raise ValueError(f"replay record {name}: {found_dtype} array of shape {tuple(found_shape)}, "
                             f"this run needs {np.dtype(dtype)} of shape {tuple(shape)}")
        assert out is None or out.flags.c_contiguous
        array = out if out is not None else np.empty(found_shape, dtype=found_dtype)
        view = memoryview(array.reshape(-1).view(np.uint8)) if array.size else memoryview(b"")
        got = 0
        while got < len(view):  # in 16 MB pieces: one read of 1.8 GB would build a 1.8 GB temporary
            count = f.readinto(view[got:got + (1 << 24)])
            if not count:
                break
            got += count
        if got != array.nbytes or f.read(1):  # the extra read also makes zipfile check the CRC
            raise ValueError(f"replay record {name}: holds {'more' if got == array.nbytes else 'less'} data than its header declares")
    return array


def make_replay(config: Config, num_streams: int) -> ReplayMemory:
    """The run's replay memory: frame-once storage, n-step returns, and the sampler the config names."""
    slots = config.replay_capacity_steps // num_streams * num_streams
    return ReplayMemory(config.replay_capacity_steps, num_streams, config.frame_shape, history=config.history_frames,
                        gamma=config.gamma,
                        n_step=config.n_step, seed=config.seed,
                        sampler=make_sampler(config.replay, slots, config.priority_alpha, config.priority_epsilon))


def available_memory_bytes() -> int | None:
    """The memory Linux says new allocations can get without swapping (MemAvailable); None elsewhere."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


HEADROOM_BYTES = 2**30  # the networks, the envs and Python itself, beside the replay memory


def check_memory(config: Config, runs: int = 1) -> None:
    """Refuse a replay memory this machine cannot hold (`runs` of them: a seed batch holds one per
    seed): numpy reserves it lazily, so without this a run would start and be killed hours later,
    when the memory fills up."""
    one = memory_bytes(config.replay_capacity_steps, config.num_envs, config.frame_shape, replay=config.replay)
    need = runs * one
    available = available_memory_bytes()
    if available is None or need + HEADROOM_BYTES <= available:
        return
    what = f"the replay memory of {config.replay_capacity_steps:,} transitions needs {need / 1e9:.2f} GB"
    if runs > 1:
        what = (f"{runs} replay memories of {config.replay_capacity_steps:,} transitions (one per seed) need "
                f"{need / 1e9:.2f} GB")
        if one + HEADROOM_BYTES <= available:
            seeds = int((available - HEADROOM_BYTES) // one)
            raise UserError(f"{what} and this machine has {available / 1e9:.2f} GB available: {seeds} seed"
                            f"{'s' if seeds != 1 else ''} at a time fit{'s' if seeds == 1 else ''}; pass fewer --seeds")
    per_transition = runs * memory_bytes(10**6, 1, config.frame_shape) / 10**6
    fits = int(max(0, available - HEADROOM_BYTES) * 0.9 / per_transition) // 10_000 * 10_000
    fix = (f"--set replay_capacity_steps={fits:_} fits (the paper's is 1_000_000)" if fits >= 10_000
           else "this machine cannot hold a useful replay memory")
    raise UserError(f"{what} and this machine has {available / 1e9:.2f} GB available; free memory, or: {fix}")
