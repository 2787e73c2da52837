"""Tests for atomic saving and safe loading (atari_dqn.runs.checkpoint).

A checkpoint must survive a crash at any moment (old file or new file, never half of one, and no
temporary file left behind), and loading must never run code from the file: a damaged, foreign or
malicious file is a UserError with a one-line message.
"""

from __future__ import annotations

import errno
import io
import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from atari_dqn.config import make_config
from atari_dqn.errors import UserError
from atari_dqn.learning.agent import Agent
from atari_dqn.learning.networks import QNetwork
from atari_dqn.learning.replay import Batch
from atari_dqn.runs.checkpoint import (
    CHECKPOINT_FORMAT,
    MODEL_FORMAT,
    atomic_write,
    load_checkpoint,
    load_model,
    save_checkpoint,
    save_model,
)


def assert_same(a, b, where="state"):
    """Recursive equality: same types, tensors equal in dtype, shape and value."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor), where
        assert a.dtype == b.dtype and a.shape == b.shape, where
        assert torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), where
        for k in a:
            assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert type(a) is type(b) and a == b, where


def sample_state() -> dict:
    rng = np.random.default_rng(12345)
    rng.random(7)  # a state part way through the stream
    return {
        "tensor": torch.randn(3, 4, generator=torch.Generator().manual_seed(0)),
        "ints": torch.arange(5, dtype=torch.int64),
        "frames": torch.randint(0, 256, (2, 4, 5, 5), dtype=torch.uint8),
        "mask": torch.tensor([True, False, True]),
        "scalar": torch.tensor(2.5, dtype=torch.float64),
        "nested": {"a": {"b": [1, 2.5, "x", None, True], "t": torch.zeros(2, dtype=torch.uint8)},
                   "tuple": (1, "two", 3.0), "empty": {}},
        "counters": {"steps": 123_456_789, "updates": 30_864_197, "episodes": 0},
        "big": 2**127 + 12345,  # beyond 64 bits, like PCG64's state
        "negative_big": -(2**100),
        "rng": rng.bit_generator.state,
        "text": "demon_attack",
        "flag": False,
        "nothing": None,
    }


def one_line(e: BaseException) -> bool:
    msg = str(e)
    return bool(msg.strip()) and "\n" not in msg and "\r" not in msg


def listing(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


# --------------------------------------------------------------------------- round trip
def test_checkpoint_round_trip(tmp_path):
    state = sample_state()
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, state)
    loaded = load_checkpoint(path)
    assert loaded.pop("format") == CHECKPOINT_FORMAT
    assert_same(state, loaded)
    assert listing(tmp_path) == ["checkpoint.pt"]


def test_checkpoint_round_trip_restores_a_numpy_generator(tmp_path):
    rng = np.random.default_rng(2024)
    rng.integers(0, 10, size=100)
    state = rng.bit_generator.state
    assert state["state"]["state"] >= 2**64 or state["state"]["inc"] >= 2**64  # a 128-bit int
    save_checkpoint(tmp_path / "c.pt", {"rng": state})
    restored = np.random.default_rng()
    restored.bit_generator.state = load_checkpoint(tmp_path / "c.pt")["rng"]
    np.testing.assert_array_equal(restored.random(10), rng.random(10))


def test_agent_state_survives_a_checkpoint_bit_for_bit(tmp_path):
    def batch(seed):
        r = np.random.default_rng(seed)
        return Batch(states=r.integers(0, 256, (2, 4, 84, 84), dtype=np.uint8), actions=np.array([1, 4]),
                     returns=np.array([1.0, -0.5], np.float32), discounts=np.array([0.99, 0.0], np.float32),
                     next_states=r.integers(0, 256, (2, 4, 84, 84), dtype=np.uint8),
                     streams=np.zeros(2, np.int64), slots=np.arange(2))

    cpu = torch.device("cpu")
    a = Agent(6, make_config(overrides={"seed": 0}), cpu)
    a.learn(batch(0))
    a.act(np.zeros((3, 4, 84, 84), np.uint8), 1.0)
    save_checkpoint(tmp_path / "c.pt", {"agent": a.state_dict()})
    b = Agent(6, make_config(overrides={"seed": 1}), cpu)
    b.load_state_dict(load_checkpoint(tmp_path / "c.pt")["agent"])
    loss_a = a.learn(batch(1)).loss
    loss_b = b.learn(batch(1)).loss
    assert torch.equal(loss_a, loss_b)
    for x, y in zip(a.online.parameters(), b.online.parameters(), strict=True):
        assert torch.equal(x, y)
    obs = np.random.default_rng(2).integers(0, 256, (4, 4, 84, 84), dtype=np.uint8)
    np.testing.assert_array_equal(a.act(obs, 0.5), b.act(obs, 0.5))


# --------------------------------------------------------------------------- atomic write
def test_successful_save_replaces_the_old_content(tmp_path):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"version": 1, "t": torch.ones(3)})
    save_checkpoint(path, {"version": 2, "t": torch.zeros(5)})
    loaded = load_checkpoint(path)
    assert loaded["version"] == 2
    assert torch.equal(loaded["t"], torch.zeros(5))
    assert listing(tmp_path) == ["checkpoint.pt"]


def test_the_temporary_file_is_beside_the_target(tmp_path):
    seen = []

    def write(tmp: Path) -> None:
        seen.append(Path(tmp))
        Path(tmp).write_bytes(b"new")
    atomic_write(tmp_path / "out.bin", write)
    (tmp,) = seen
    assert tmp.parent == tmp_path  # same directory, so the rename is atomic
    assert tmp.name != "out.bin"
    assert (tmp_path / "out.bin").read_bytes() == b"new"
    assert listing(tmp_path) == ["out.bin"]


@pytest.mark.parametrize("error", [OSError("disk full"), KeyboardInterrupt()])
def test_a_write_that_fails_midway_leaves_the_old_file_and_no_temporary(tmp_path, error):
    path = tmp_path / "out.bin"
    path.write_bytes(b"old content")

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(b"half of the new con")
            f.flush()
        raise error
    with pytest.raises(type(error)):
        atomic_write(path, write)
    assert path.read_bytes() == b"old content"
    assert listing(tmp_path) == ["out.bin"]


def test_a_failing_first_save_leaves_nothing(tmp_path):
    def write(tmp: Path) -> None:
        Path(tmp).write_bytes(b"partial")
        raise RuntimeError("boom")
    with pytest.raises(RuntimeError):
        atomic_write(tmp_path / "out.bin", write)
    assert listing(tmp_path) == []


def _disk_fills_half_way(monkeypatch):
    """Every Path.write_bytes writes half its data, then fails as a full disk does."""
    real = Path.write_bytes

    def half_then_full(self, data):
        real(self, bytes(data)[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(Path, "write_bytes", half_then_full)


def test_save_checkpoint_that_fails_half_way_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"version": 1})
    good = path.read_bytes()
    _disk_fills_half_way(monkeypatch)
    with pytest.raises(OSError) as error:
        save_checkpoint(path, {"version": 2, "big": torch.zeros(1000)})
    monkeypatch.undo()
    assert error.value.errno == errno.ENOSPC and error.value.filename == str(path)  # the file wanted, not its temporary
    assert path.read_bytes() == good
    assert load_checkpoint(path)["version"] == 1
    assert listing(tmp_path) == ["checkpoint.pt"]


def test_save_model_that_fails_half_way_keeps_the_previous_model(tmp_path, monkeypatch):
    path = tmp_path / "model.safetensors"
    config = make_config()
    save_model(path, QNetwork(4), config, 4)
    good = path.read_bytes()
    _disk_fills_half_way(monkeypatch)
    with pytest.raises(OSError) as error:
        save_model(path, QNetwork(4), config, 4)
    monkeypatch.undo()
    assert error.value.errno == errno.ENOSPC and error.value.filename == str(path)
    assert path.read_bytes() == good
    assert listing(tmp_path) == ["model.safetensors"]


def test_saved_files_get_the_usual_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        save_checkpoint(tmp_path / "c.pt", {"a": 1})
        save_model(tmp_path / "m.safetensors", QNetwork(3), make_config(), 3)
    finally:
        os.umask(old)
    for name in ("c.pt", "m.safetensors"):
        assert oct((tmp_path / name).stat().st_mode & 0o777) == oct(0o644), name


# --------------------------------------------------------------------------- refusing bad files
def _real_checkpoint_bytes(tmp_path: Path) -> bytes:
    save_checkpoint(tmp_path / "real.pt", sample_state())
    return (tmp_path / "real.pt").read_bytes()


def _torch_file(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


BAD_CHECKPOINTS = {
    "empty": lambda tmp: b"",
    "truncated": lambda tmp: _real_checkpoint_bytes(tmp)[: len(_real_checkpoint_bytes(tmp)) // 2],
    "truncated to a few bytes": lambda tmp: _real_checkpoint_bytes(tmp)[:10],
    "random bytes": lambda tmp: np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes(),
    "text": lambda tmp: b"this is not a checkpoint\n",
    "torch dict without format": lambda tmp: _torch_file({"agent": {"x": torch.ones(2)}}),
    "torch dict with another format": lambda tmp: _torch_file({"format": "someone-else-1", "x": 1}),
    "torch dict with the model format": lambda tmp: _torch_file({"format": MODEL_FORMAT}),
    "torch list": lambda tmp: _torch_file([CHECKPOINT_FORMAT, 1]),
    "torch tensor": lambda tmp: _torch_file(torch.zeros(3)),
    "plain pickle of a dict": lambda tmp: pickle.dumps({"format": "nope"}),
}


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
@pytest.mark.parametrize("kind", list(BAD_CHECKPOINTS))
def test_load_checkpoint_refuses_bad_files_with_one_line(tmp_path, kind):
    path = tmp_path / "bad.pt"
    path.write_bytes(BAD_CHECKPOINTS[kind](tmp_path))
    with pytest.raises(UserError) as info:
        load_checkpoint(path)
    assert one_line(info.value), repr(str(info.value))


def test_load_checkpoint_missing_file(tmp_path):
    with pytest.raises(UserError) as info:
        load_checkpoint(tmp_path / "nowhere" / "checkpoint.pt")
    assert one_line(info.value)
    assert "checkpoint.pt" in str(info.value)


def test_load_checkpoint_on_a_directory(tmp_path):
    with pytest.raises(UserError) as info:
        load_checkpoint(tmp_path)
    assert one_line(info.value)


def test_load_checkpoint_on_a_model_file(tmp_path):
    save_model(tmp_path / "model.safetensors", QNetwork(3), make_config(), 3)
    with pytest.raises(UserError) as info:
        load_checkpoint(tmp_path / "model.safetensors")
    assert one_line(info.value)


def test_a_checkpoint_holding_numpy_values_is_refused_on_load(tmp_path):
    """Only tensors and plain Python values load the safe way; numpy objects are refused."""
    save_checkpoint(tmp_path / "c.pt", {"x": np.float64(1.5), "a": np.zeros(3)})
    with pytest.raises(UserError) as info:
        load_checkpoint(tmp_path / "c.pt")
    assert one_line(info.value)


# --------------------------------------------------------------------------- code in a pickle
class _Exec:
    """Unpickling this runs Python that writes a marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


class _System:
    """Unpickling this runs a shell command that writes a marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


def _payload_files(payload) -> dict[str, bytes]:
    wrapped = {"format": CHECKPOINT_FORMAT, "agent": {"x": payload}}
    legacy = io.BytesIO()
    torch.save(wrapped, legacy, _use_new_zipfile_serialization=False)
    return {
        "torch zip": _torch_file(wrapped),
        "torch legacy": legacy.getvalue(),
        "raw pickle": pickle.dumps(wrapped, protocol=2),
        "raw pickle, payload at top level": pickle.dumps(payload),
    }


@pytest.mark.parametrize("payload_cls", [_Exec, _System])
def test_the_malicious_payload_is_live(tmp_path, payload_cls):
    """Sanity check: unpickled naively, each payload does write its marker (so the next test means something)."""
    marker = tmp_path / "marker"
    pickle.loads(pickle.dumps(payload_cls(marker)))
    assert marker.exists()


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
@pytest.mark.parametrize("payload_cls", [_Exec, _System])
def test_load_checkpoint_refuses_a_pickle_that_would_run_code(tmp_path, payload_cls):
    marker = tmp_path / "marker"
    for kind, data in _payload_files(payload_cls(marker)).items():
        path = tmp_path / f"evil-{kind.replace(' ', '_').replace(',', '')}.pt"
        path.write_bytes(data)
        with pytest.raises(UserError) as info:
            load_checkpoint(path)
        assert one_line(info.value), kind
        assert not marker.exists(), f"{kind}: code from the file ran"


# --------------------------------------------------------------------------- model files
@pytest.mark.parametrize("num_actions", [6, 18])
def test_model_round_trip(tmp_path, num_actions):
    torch.manual_seed(num_actions)
    net = QNetwork(num_actions)
    config = make_config("report", {"seed": 3, "game": "pong", "total_frames": 10_000_000})
    path = tmp_path / "model.safetensors"
    save_model(path, net, config, num_actions)
    assert listing(tmp_path) == ["model.safetensors"]

    tensors, loaded_config, loaded_actions = load_model(path)
    assert loaded_actions == num_actions and isinstance(loaded_actions, int)
    assert loaded_config == config
    assert loaded_config.to_dict() == config.to_dict()
    expected = net.state_dict()
    assert set(tensors) == set(expected)
    for k, v in expected.items():
        assert tensors[k].dtype == v.dtype and torch.equal(tensors[k], v), k

    fresh = QNetwork(loaded_actions, loaded_config.history_frames)
    fresh.load_state_dict(tensors, strict=True)
    x = torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(fresh(x), net(x))


def test_model_file_metadata(tmp_path):
    from safetensors import safe_open
    path = tmp_path / "model.safetensors"
    config = make_config()
    save_model(path, QNetwork(5), config, 5)
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    assert meta["format"] == MODEL_FORMAT
    assert meta["num_actions"] == "5"
    assert json.loads(meta["config"]) == config.to_dict()


def _model_tensors() -> dict[str, torch.Tensor]:
    return {k: v.contiguous() for k, v in QNetwork(3).state_dict().items()}


def _safetensors_bytes(tmp_path: Path, metadata) -> bytes:
    p = tmp_path / "foreign.st"
    save_file({"w": torch.ones(2, 2)} if metadata == "net-no-meta" else _model_tensors(), str(p),
              metadata=None if metadata in (None, "net-no-meta") else metadata)
    return p.read_bytes()


def _real_model_bytes(tmp_path: Path) -> bytes:
    save_model(tmp_path / "real.safetensors", QNetwork(3), make_config(), 3)
    return (tmp_path / "real.safetensors").read_bytes()


GOOD_CONFIG = json.dumps(make_config().to_dict())
BAD_MODELS = {
    "empty": lambda tmp: b"",
    "random bytes": lambda tmp: np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes(),
    "text": lambda tmp: b"not a model\n",
    "truncated": lambda tmp: _real_model_bytes(tmp)[: len(_real_model_bytes(tmp)) // 2],
    "header only": lambda tmp: _real_model_bytes(tmp)[:200],
    "torch checkpoint": lambda tmp: _real_checkpoint_bytes(tmp),
    "foreign safetensors, no metadata": lambda tmp: _safetensors_bytes(tmp, "net-no-meta"),
    "foreign safetensors, network but no metadata": lambda tmp: _safetensors_bytes(tmp, None),
    "foreign safetensors, other format": lambda tmp: _safetensors_bytes(tmp, {"format": "pt"}),
    "right format, no config": lambda tmp: _safetensors_bytes(tmp, {"format": MODEL_FORMAT, "num_actions": "3"}),
    "right format, config not json": lambda tmp: _safetensors_bytes(
        tmp, {"format": MODEL_FORMAT, "config": "{not json", "num_actions": "3"}),
    "right format, config not a mapping": lambda tmp: _safetensors_bytes(
        tmp, {"format": MODEL_FORMAT, "config": "[1, 2]", "num_actions": "3"}),
    "right format, unknown config key": lambda tmp: _safetensors_bytes(
        tmp, {"format": MODEL_FORMAT, "config": json.dumps({"no_such_key": 1}), "num_actions": "3"}),
    "right format, bad config value": lambda tmp: _safetensors_bytes(
        tmp, {"format": MODEL_FORMAT, "config": json.dumps({"seed": "zero"}), "num_actions": "3"}),
    "right format, no num_actions": lambda tmp: _safetensors_bytes(
        tmp, {"format": MODEL_FORMAT, "config": GOOD_CONFIG}),
    "right format, num_actions not a number": lambda tmp: _safetensors_bytes(
        tmp, {"format": MODEL_FORMAT, "config": GOOD_CONFIG, "num_actions": "six"}),
}


@pytest.mark.parametrize("kind", list(BAD_MODELS))
def test_load_model_refuses_bad_files_with_one_line(tmp_path, kind):
    path = tmp_path / "bad.safetensors"
    path.write_bytes(BAD_MODELS[kind](tmp_path))
    with pytest.raises(UserError) as info:
        load_model(path)
    assert one_line(info.value), repr(str(info.value))


def test_load_model_missing_file_and_directory(tmp_path):
    for path in (tmp_path / "nowhere.safetensors", tmp_path):
        with pytest.raises(UserError) as info:
            load_model(path)
        assert one_line(info.value)
