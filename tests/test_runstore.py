"""runstore: a run directory sent to the driver's SWEEP_DIR, and fetched back, through actor calls.

The store is the plain class here and its calls are made directly (Ray's `.remote()` and
`ray.get` stood in for), so every invariant is checked in milliseconds; tests/test_sweep.py runs
the same code through real Ray, with a node lost mid-run.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from atari_dqn.runs.checkpoint import complete_checkpoints
from atari_dqn.sweep import runstore

ray = pytest.importorskip("ray", reason="ray is installed by `make test` (the test extra)")


class Remote:
    """`handle.method.remote(...)` that calls the method at once (ray.get is the identity here)."""

    def __init__(self, target):
        self.target = target

    def __getattr__(self, name):
        method = getattr(self.target, name)
        return type("M", (), {"remote": staticmethod(method)})


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.setattr(runstore, "CHUNK_BYTES", 1000)  # several chunks per file
    monkeypatch.setattr(ray, "get", lambda value, **kw: value)
    return Remote(runstore.RunStore(str(tmp_path / "sweep")))


def make_run(root: Path, checkpoints: list[int]) -> Path:
    run = root / "catch-nature-seed0"
    for frames in checkpoints:
        directory = run / "checkpoints" / f"{frames:015d}"
        directory.mkdir(parents=True)
        (directory / "state.pt").write_bytes(bytes(range(256)) * (frames // 100))
        (directory / "manifest.json").write_text("{}\n")
    (run / "train.csv").write_text("frames,frames_per_s\n400,10\n800,11\n12")  # a row being written
    (run / "config.json").write_text('{"game": "catch"}\n')
    (run / ".lock").write_text("123\n")
    (run / ".summary.json.k2j4.tmp").write_text('{"half": ')  # an atomic write not yet renamed
    (run / "empty.json").write_bytes(b"")
    return run


def test_a_push_lands_complete_checkpoints_and_whole_log_lines_only(tmp_path, store):
    node = make_run(tmp_path / "node", [1600, 3200])
    runstore.push(store, node, node.name, keep_checkpoints=3, checkpoint=complete_checkpoints(node)[-1])
    driver = tmp_path / "sweep" / node.name
    assert [p.name for p in complete_checkpoints(driver)] == ["000000000003200"]
    sent = driver / "checkpoints" / "000000000003200" / "state.pt"
    assert sent.read_bytes() == (node / "checkpoints" / "000000000003200" / "state.pt").read_bytes()
    assert (driver / "train.csv").read_text() == "frames,frames_per_s\n400,10\n800,11\n"
    assert (driver / "config.json").exists() and (driver / "empty.json").read_bytes() == b""
    assert not (driver / ".lock").exists(), "the node's lock is not the driver's"
    assert not (driver / ".summary.json.k2j4.tmp").exists(), "a file still being written is not sent"
    assert not any((tmp_path / "sweep" / runstore.INCOMING_DIR).iterdir()), "the upload was cleared"


def test_the_driver_keeps_the_newest_checkpoints_only(tmp_path, store):
    node = make_run(tmp_path / "node", [400, 800, 1200])
    for checkpoint in complete_checkpoints(node):
        runstore.push(store, node, node.name, keep_checkpoints=2, checkpoint=checkpoint)
    assert [p.name for p in complete_checkpoints(tmp_path / "sweep" / node.name)] == ["000000000000800",
                                                                                      "000000000001200"]


def test_a_failed_push_leaves_the_drivers_copy_as_it_was(tmp_path, store):
    node = make_run(tmp_path / "node", [400, 800])
    first, second = complete_checkpoints(node)
    runstore.push(store, node, node.name, keep_checkpoints=3, checkpoint=first)
    before = {p: p.read_bytes() for p in (tmp_path / "sweep" / node.name).rglob("*") if p.is_file()}
    (node / "config.json").write_text('{"changed": true}\n')
    real_write = store.target.write
    calls = []

    def write_then_fail(upload, path, offset, data):
        calls.append(path)
        if len(calls) == 3:
            raise ConnectionError("the node lost the driver")
        real_write(upload, path, offset, data)

    store.target.write = write_then_fail
    with pytest.raises(ConnectionError):
        runstore.push(store, node, node.name, keep_checkpoints=3, checkpoint=second)
    after = {p: p.read_bytes() for p in (tmp_path / "sweep" / node.name).rglob("*") if p.is_file()}
    assert after == before
    assert not any((tmp_path / "sweep" / runstore.INCOMING_DIR).iterdir())


def test_a_pull_brings_the_newest_checkpoint_and_the_logs_to_a_new_node(tmp_path, store):
    node = make_run(tmp_path / "node", [400, 800])
    for checkpoint in complete_checkpoints(node):
        runstore.push(store, node, node.name, keep_checkpoints=3, checkpoint=checkpoint)
    other = tmp_path / "other-node" / node.name
    other.parent.mkdir()
    assert runstore.pull(store, node.name, other) == "000000000000800"
    assert [p.name for p in complete_checkpoints(other)] == ["000000000000800"]
    assert (other / "train.csv").read_text() == "frames,frames_per_s\n400,10\n800,11\n"
    assert (other / "checkpoints" / "000000000000800" / "state.pt").read_bytes() == \
        (node / "checkpoints" / "000000000000800" / "state.pt").read_bytes()
    # a node that has the newest checkpoint itself (its process died, not the node) keeps its own
    (node / "train.csv").write_text("mine\n")
    assert runstore.pull(store, node.name, node) is None and (node / "train.csv").read_text() == "mine\n"
    assert runstore.pull(store, "no-such-run", tmp_path / "x") is None


@pytest.mark.parametrize("bad", ["../escape", "/etc/passwd", "a/../../b", ""])
def test_the_store_writes_nowhere_outside_the_sweep(tmp_path, store, bad):
    upload = store.target.begin("catch-nature-seed0")
    with pytest.raises(ValueError):
        store.target.write(upload, bad, 0, b"x")
    with pytest.raises(ValueError):
        store.target.begin(bad)


def test_a_node_shares_the_sweep_directory_only_if_it_reads_the_drivers_token(tmp_path):
    from atari_dqn.sweep.driver import Transport

    token = runstore.write_token(tmp_path)
    assert runstore.write_token(tmp_path) == token, "kept across restarts"
    assert not Transport("auto", token).ships(tmp_path)
    assert Transport("auto", token).ships(tmp_path / "elsewhere")
    assert Transport("auto", "another-sweeps-token").ships(tmp_path)
    assert Transport("ray", token).ships(tmp_path) and not Transport("shared").ships(tmp_path / "elsewhere")
