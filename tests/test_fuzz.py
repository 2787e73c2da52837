"""Fuzzing the files a run reads: a model, a checkpoint's state, its replay memory and manifest.

A real run of the built-in Catch game writes each file once. Each case damages a fresh copy:
bit flips, truncation and zeroed blocks at random places (the checksums must catch every one),
and crafted contents written back with valid checksums, as someone who recomputed them would
(wrong types, wrong shapes, missing entries, out-of-range values, arrays declared huge). Then
`atari-dqn eval` or `atari-dqn train --resume` is run on it, in this process. Every damaged file
must end in exit 2 with one line that names the file; a crafted one may also be accepted (a
float64 copy of a weight still fits), but never a traceback, a hang or more than a few seconds.
"""

from __future__ import annotations

import io
import json
import shutil
import signal
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, safe_open, save_file
from test_resume import small_config

from atari_dqn.cli import main
from atari_dqn.runs import checkpoint
from atari_dqn.runs.train import Trainer

SECONDS_PER_CASE = 10.0  # generous for a shared 2-core machine; a case takes well under one here


@pytest.fixture(autouse=True)
def rng(request):
    """Each test draws its own cases, the same ones however the suite is run or ordered."""
    global RNG
    RNG = np.random.default_rng(list(request.node.name.encode()))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A finished Catch run past its replay start: model, one checkpoint with replay memory."""
    directory = tmp_path_factory.mktemp("fuzz") / "run"
    config = small_config(total_frames=4 * 500, keep_checkpoints=1)
    trainer = Trainer(config, directory, torch.device("cpu"), progress=False, tensorboard=False)
    trainer.run()
    assert trainer.counters.updates > 0 and (checkpoint.complete_checkpoints(directory)[-1] / "replay.npz").exists()
    return directory


def _run_case(capsys, argv: list[str]) -> tuple[int, list[str], float]:
    def hang(signum, frame):
        raise TimeoutError(f"{argv} hung")

    previous = signal.signal(signal.SIGALRM, hang)
    signal.alarm(60)
    start = time.monotonic()
    try:
        code = main(argv)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    seconds = time.monotonic() - start
    return code, capsys.readouterr().err.strip().splitlines(), seconds


def _check(code: int, err: list[str], seconds: float, names: str, damaged: bool, case: str) -> None:
    assert seconds < SECONDS_PER_CASE, f"{case}: took {seconds:.1f} s"
    if damaged:
        assert code == 2, f"{case}: a damaged file was accepted"
    assert code in (0, 2), f"{case}: exit {code}"
    if code == 2:
        assert len(err) == 1 and err[0].startswith("atari-dqn: error: "), f"{case}: {err}"
        assert names in err[0], f"{case}: the line does not name {names}: {err[0]}"


# ----------------------------------------------------------------- byte-level damage
def _damage(data: bytes, kind: str) -> bytes:
    b = bytearray(data)
    if kind == "flip":
        i = int(RNG.integers(len(b)))
        b[i] ^= 1 << int(RNG.integers(8))
    elif kind == "truncate":
        del b[int(RNG.integers(len(b))):]
    else:  # a zeroed block, as a bad sector gives
        i = int(RNG.integers(len(b)))
        block = bytes(min(512, len(b) - i))
        if b[i:i + len(block)] == block:  # already zero there: flip a bit instead
            b[i] ^= 1
        else:
            b[i:i + len(block)] = block
    return bytes(b)


KINDS = ["flip"] * 6 + ["truncate"] * 2 + ["zero"] * 2


def _resume_argv(run_dir: Path) -> list[str]:
    return ["train", "--resume", str(run_dir), "--no-progress", "--device", "cpu", "--frames", str(4 * 540)]


@pytest.mark.parametrize("target, cases", [("model.safetensors", 60), ("state.pt", 50), ("replay.npz", 40),
                                           ("manifest.json", 10)])
def test_every_damaged_byte_ends_in_one_line(run, tmp_path, capsys, target, cases):
    last = checkpoint.complete_checkpoints(run)[-1]
    for case in range(cases):
        copy = tmp_path / f"case{case}"
        shutil.copytree(run, copy)
        path = copy / target if target == "model.safetensors" else copy / "checkpoints" / last.name / target
        kind = KINDS[case % len(KINDS)]
        path.write_bytes(_damage(path.read_bytes(), kind))
        if target == "model.safetensors":
            argv = ["eval", str(path), "--episodes", "1", "--device", "cpu", "--out", str(tmp_path / "e.json")]
        else:
            argv = _resume_argv(copy)
        code, err, seconds = _run_case(capsys, argv)
        _check(code, err, seconds, target, damaged=True, case=f"{target} case {case} ({kind})")
        shutil.rmtree(copy)


# ----------------------------------------------------------------- crafted contents, valid checksums
def _odd_values(value):
    """Replacements of the wrong type, shape or range for `value`."""
    out = [None, "x", -1, 2**70, [1, 2], {"a": 1}, 1.5]
    if isinstance(value, torch.Tensor):
        out += [value.flatten()[:1].clone(), value.to(torch.float64) if not value.is_floating_point() else
                value.to(torch.int64), torch.zeros((3, 3, 3)), value.reshape(-1)]
        if value.numel() and not value.is_floating_point():
            out.append(torch.full_like(value, 10**6 if value.dtype != torch.uint8 else 255))
    return out


def _leaves(tree, prefix=()):
    if isinstance(tree, dict) and tree:
        for key, value in tree.items():
            yield from _leaves(value, prefix + (key,))
    elif isinstance(tree, (list, tuple)) and tree and len(tree) < 8:
        for i, value in enumerate(tree):
            yield from _leaves(value, prefix + (i,))
    else:
        yield prefix, tree


def _set(tree, path, value, delete=False):
    for key in path[:-1]:
        tree = tree[key]
    if isinstance(tree, tuple):
        raise TypeError  # a tuple leaf is replaced one level up
    if delete:
        del tree[path[-1]]
    else:
        tree[path[-1]] = value


def _rewrite_manifest(directory: Path) -> None:
    (directory / checkpoint.MANIFEST_FILE).unlink()
    checkpoint._write_manifest(directory)


def test_crafted_checkpoint_states_end_in_one_line_or_load(run, tmp_path, capsys):
    last = checkpoint.complete_checkpoints(run)[-1]
    state = torch.load(last / checkpoint.STATE_FILE, weights_only=True)
    leaves = [(p, v) for p, v in _leaves(state) if p and p[0] != "config"]
    leaves += [(("config",), state["config"]), (("config", "game"), "no_such_game"),
               (("config", "gamma"), "x"), (("config", "typo_key"), 1)]
    picks = RNG.choice(len(leaves), size=80, replace=len(leaves) < 80)
    for case, index in enumerate(picks):
        path, value = leaves[int(index)]
        mutated = torch.load(last / checkpoint.STATE_FILE, weights_only=True)
        odd = _odd_values(value)
        choice = int(RNG.integers(len(odd) + 1))
        try:
            if path[0] == "config" and len(path) == 2 and path[1] in ("game", "gamma", "typo_key"):
                _set(mutated, path, value)
            else:
                _set(mutated, path, None, delete=True) if choice == len(odd) else _set(mutated, path, odd[choice])
        except (TypeError, KeyError, IndexError):
            continue
        copy = tmp_path / f"case{case}"
        shutil.copytree(run, copy)
        directory = copy / "checkpoints" / last.name
        torch.save(mutated, directory / checkpoint.STATE_FILE)
        _rewrite_manifest(directory)
        label = f"state case {case}: {'/'.join(map(str, path))} -> {'deleted' if choice == len(odd) else 'odd'}"
        # eval first: a resume that accepts the state trains on and prunes this checkpoint
        for argv in (["eval", str(directory), "--episodes", "1", "--device", "cpu", "--out", str(tmp_path / "e.json")],
                     _resume_argv(copy)):
            code, err, seconds = _run_case(capsys, argv)
            _check(code, err, seconds, last.name, damaged=False, case=f"{label} ({argv[0]})")
        shutil.rmtree(copy)


def _npy(array: np.ndarray, shape=None, dtype=None) -> bytes:
    """An .npy record whose header may declare another shape or dtype than the data it holds."""
    buffer = io.BytesIO()
    header = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype or array.dtype)), "fortran_order": False,
              "shape": tuple(array.shape if shape is None else shape)}
    np.lib.format.write_array_header_2_0(buffer, header)
    buffer.write(np.ascontiguousarray(array).tobytes())
    return buffer.getvalue()


REPLAY_CRAFTS = [
    ("huge frames", lambda name, a: _npy(a, shape=(10**7, 84, 84)) if name.startswith("frames_0") else None),
    ("huge layout", lambda name, a: _npy(a, shape=(10**9,)) if name == "layout" else None),
    ("object dtype", lambda name, a: _npy(a, dtype=object) if name == "rewards" else None),
    ("float actions", lambda name, a: _npy(a.astype(np.float32)) if name == "actions" else None),
    ("short data", lambda name, a: _npy(a)[:-7] if name == "valid" else None),
    ("long data", lambda name, a: _npy(a) + b"xx" if name == "terminal" else None),
    ("missing member", lambda name, a: b"" if name == "final" else None),
    ("negative written", lambda name, a: _npy(-np.abs(a) - 1) if name == "written" else None),
    ("huge written", lambda name, a: _npy(a * 0 + 2**62) if name == "written" else None),
    ("bad actions", lambda name, a: _npy(np.full_like(a, 200)) if name == "actions" else None),
    ("wrong layout", lambda name, a: _npy(a + 1) if name == "layout" else None),
    ("not npy", lambda name, a: b"hello" if name == "rewards" else None),
    ("fortran", lambda name, a: _npy(a).replace(b"'fortran_order': False", b"'fortran_order': True ")
     if name == "terminal" else None),
]


@pytest.mark.parametrize("label, craft", REPLAY_CRAFTS, ids=[c[0] for c in REPLAY_CRAFTS])
def test_crafted_replay_files_end_in_one_line_without_allocating_what_they_declare(run, tmp_path, capsys,
                                                                                   label, craft):
    last = checkpoint.complete_checkpoints(run)[-1]
    copy = tmp_path / "case"
    shutil.copytree(run, copy)
    directory = copy / "checkpoints" / last.name
    replay = directory / checkpoint.REPLAY_FILE
    with zipfile.ZipFile(last / checkpoint.REPLAY_FILE) as source, zipfile.ZipFile(replay, "w") as out:
        for info in source.infolist():
            name = info.filename.removesuffix(".npy")
            with source.open(info) as f:
                array = np.lib.format.read_array(f, allow_pickle=False)
            data = craft(name, array)
            if data != b"":
                out.writestr(info.filename, _npy(array) if data is None else data)
    _rewrite_manifest(directory)
    code, err, seconds = _run_case(capsys, _resume_argv(copy))
    _check(code, err, seconds, "replay.npz", damaged=True, case=label)


MODEL_CRAFTS = [
    ("a weight of the wrong shape", lambda t, m: ({**t, next(iter(t)): torch.zeros(7)}, m)),
    ("a missing weight", lambda t, m: (dict(list(t.items())[1:]), m)),
    ("an extra weight", lambda t, m: ({**t, "extra": torch.zeros(1)}, m)),
    ("float64 weights", lambda t, m: ({k: v.double() for k, v in t.items()}, m)),
    ("int weights", lambda t, m: ({k: v.to(torch.int32) for k, v in t.items()}, m)),
    ("num_actions -1", lambda t, m: (t, {**m, "num_actions": "-1"})),
    ("num_actions 18", lambda t, m: (t, {**m, "num_actions": "18"})),
    ("num_actions text", lambda t, m: (t, {**m, "num_actions": "six"})),
    ("config not json", lambda t, m: (t, {**m, "config": "{"})),
    ("config a list", lambda t, m: (t, {**m, "config": "[1, 2]"})),
    ("config with a typo", lambda t, m: (t, {**m, "config": json.dumps({**json.loads(m["config"]), "gama": 1})})),
    ("config out of range", lambda t, m: (t, {**m, "config": json.dumps({**json.loads(m["config"]), "gamma": 7})})),
    ("unknown game", lambda t, m: (t, {**m, "config": json.dumps({**json.loads(m["config"]), "game": "zork"})})),
    ("no format", lambda t, m: (t, {k: v for k, v in m.items() if k != "format"})),
    ("frames text", lambda t, m: (t, {**m, "frames": "many"})),
    ("no tensors", lambda t, m: ({}, m)),
]


@pytest.mark.parametrize("label, craft", MODEL_CRAFTS, ids=[c[0] for c in MODEL_CRAFTS])
def test_crafted_model_files_end_in_one_line_or_load(run, tmp_path, capsys, label, craft):
    source = run / "model.safetensors"
    with safe_open(str(source), framework="pt") as f:
        metadata = f.metadata()
    tensors, metadata = craft(load_file(str(source)), dict(metadata))
    metadata.pop(checkpoint.CHECKSUM_KEY, None)
    metadata[checkpoint.CHECKSUM_KEY] = checkpoint._checksum(tensors, metadata)
    path = tmp_path / "crafted.safetensors"
    save_file(tensors, str(path), metadata=metadata)
    code, err, seconds = _run_case(capsys, ["eval", str(path), "--episodes", "1", "--device", "cpu",
                                            "--out", str(tmp_path / "e.json")])
    _check(code, err, seconds, "crafted.safetensors", damaged=label not in ("float64 weights",), case=label)
