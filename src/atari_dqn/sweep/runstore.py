"""Run directories carried through Ray, for a sweep whose nodes share no filesystem with its driver.

On such a node a run trains in a scratch directory of that node (`node_run_dir`). Each time a new
checkpoint appears there, a thread of the run sends it, with the run's other files, to a
`RunStore`: a Ray actor on the driver's node that writes them into SWEEP_DIR/RUN. The finished run
directory follows the same way, and the scratch directory is removed. A run that Ray retries on
another node (its node was lost with its disk) first fetches the newest checkpoint the store
holds, and resumes from it. Every transfer is a Ray actor call carrying at most `CHUNK_BYTES`.

On the driver's side an upload lands in a hidden staging directory, `SWEEP_DIR/.incoming/`, and is
moved into place only when complete: a checkpoint directory by one rename (so SWEEP_DIR only ever
holds complete checkpoints, as a run writing there itself would), then the other files, each by
a rename, with the sweep's done file last.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import threading
import uuid
from pathlib import Path, PurePosixPath
from typing import Any, Iterator

from atari_dqn.files import fsync_dir, fsync_file
from atari_dqn.runs.checkpoint import CHECKPOINTS_DIR, complete_checkpoints
from atari_dqn.runs.rundir import SWEEP_DONE_FILE as DONE_FILE

CHUNK_BYTES = 16 * 2**20  # the most one actor call carries (Ray keeps it in its object store meanwhile)
INCOMING_DIR = ".incoming"
TOKEN_FILE = ".sweep-token"  # a node that reads the driver's token in SWEEP_DIR shares its filesystem


def _relative(path: str) -> PurePosixPath:
    """A path inside a run directory, refusing anything that would leave it."""
    rel = PurePosixPath(path)
    if rel.is_absolute() or not rel.parts or any(part in ("", ".", "..") for part in rel.parts):
        raise ValueError(f"not a path inside a run directory: {path!r}")
    return rel


def run_files(run_dir: Path) -> list[str]:
    """The run's files outside its checkpoints (logs, config, model, evaluations), as relative paths;
    not its hidden ones (the lock, a file being written atomically, still under its temporary name)."""
    found = []
    for path in sorted(Path(run_dir).rglob("*")):
        rel = path.relative_to(run_dir)
        if path.is_file() and rel.parts[0] != CHECKPOINTS_DIR and not any(p.startswith(".") for p in rel.parts):
            found.append(rel.as_posix())
    return found


def _chunks(path: Path) -> Iterator[tuple[int, bytes]]:
    """(offset, bytes) of a file in pieces of at most CHUNK_BYTES (an empty file: one empty piece);
    of a log still being written (.csv, .jsonl), only its complete lines."""
    if path.suffix in (".csv", ".jsonl"):
        data = path.read_bytes()
        data = data[:data.rfind(b"\n") + 1]
        yield from ((o, data[o:o + CHUNK_BYTES]) for o in range(0, max(1, len(data)), CHUNK_BYTES))
        return
    with open(path, "rb") as f:
        offset = 0
        while True:
            data = f.read(CHUNK_BYTES)
            if data or not offset:
                yield offset, data
            if len(data) < CHUNK_BYTES:
                return
            offset += len(data)


class RunStore:
    """The driver's side: lives on the driver's node and writes into SWEEP_DIR (a Ray actor)."""

    def __init__(self, root: str) -> None:
        self.root = Path(root)

    # ---- uploads
    def begin(self, run: str) -> str:
        """A new, empty upload for `run`; returns its id."""
        _relative(run)
        upload = f"{run}-{uuid.uuid4().hex[:12]}"
        (self.root / INCOMING_DIR / upload).mkdir(parents=True)
        return upload

    def write(self, upload: str, path: str, offset: int, data: bytes) -> None:
        """Bytes of one file of the upload, at `offset` (chunks come in order, from 0)."""
        target = self.root / INCOMING_DIR / _relative(upload) / _relative(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        with open(target, "r+b" if offset else "wb") as f:
            f.seek(offset)
            f.write(data)

    def commit(self, upload: str, keep_checkpoints: int) -> None:
        """Move a complete upload into SWEEP_DIR/RUN: its checkpoint directory first (one rename),
        keeping the newest `keep_checkpoints`; then each other file, the done file last."""
        staging = self.root / INCOMING_DIR / _relative(upload)
        run = upload.rsplit("-", 1)[0]
        run_dir = self.root / run
        run_dir.mkdir(parents=True, exist_ok=True)
        for checkpoint in sorted((staging / CHECKPOINTS_DIR).glob("*")):
            for path in checkpoint.iterdir():
                fsync_file(path)
            fsync_dir(checkpoint)
            final = run_dir / CHECKPOINTS_DIR / checkpoint.name
            final.parent.mkdir(exist_ok=True)
            if final.exists():  # sent again (a run stopped right after a checkpoint)
                shutil.rmtree(final)
            os.replace(checkpoint, final)
            fsync_dir(final.parent)
            for old in complete_checkpoints(run_dir)[:-max(1, keep_checkpoints)]:
                shutil.rmtree(old, ignore_errors=True)
        files = [p for p in sorted(staging.rglob("*")) if p.is_file() and CHECKPOINTS_DIR not in p.parts]
        for path in sorted(files, key=lambda p: p.name == DONE_FILE):  # last: it says the run is complete
            target = run_dir / path.relative_to(staging)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)
        fsync_dir(run_dir)
        shutil.rmtree(staging, ignore_errors=True)

    def abort(self, upload: str) -> None:
        shutil.rmtree(self.root / INCOMING_DIR / _relative(upload), ignore_errors=True)

    # ---- downloads
    def newest(self, run: str) -> tuple[str | None, list[tuple[str, int]]]:
        """The name of the run's newest checkpoint (None if it has none) and the files to fetch to
        resume from it: that checkpoint's and the run's others, with their sizes."""
        run_dir = self.root / _relative(run)
        checkpoints = complete_checkpoints(run_dir)
        if not checkpoints:
            return None, []
        newest = checkpoints[-1]
        paths = [p.relative_to(run_dir).as_posix() for p in sorted(newest.iterdir()) if p.is_file()]
        paths += run_files(run_dir)
        return newest.name, [(p, (run_dir / p).stat().st_size) for p in paths]

    def read(self, run: str, path: str, offset: int, size: int) -> bytes:
        with open(self.root / _relative(run) / _relative(path), "rb") as f:
            f.seek(offset)
            return f.read(size)


# ----------------------------------------------------------------- the run's side (inside its Ray task)
def node_run_dir(scratch: str | None, token: str, run: str) -> Path:
    """Where a run trains on a node that does not share SWEEP_DIR: under `scratch` (default the
    node's temporary directory), in a directory of this sweep."""
    return Path(scratch or tempfile.gettempdir()) / f"atari-dqn-sweep-{token}" / run


def shares_sweep_dir(sweep_dir: Path, token: str) -> bool:
    """Whether this node sees the driver's SWEEP_DIR: it holds the token the driver wrote."""
    try:
        return (Path(sweep_dir) / TOKEN_FILE).read_text().strip() == token
    except OSError:
        return False


def write_token(sweep_dir: Path) -> str:
    """SWEEP_DIR's token (made once, kept across restarts of the sweep)."""
    path = Path(sweep_dir) / TOKEN_FILE
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(uuid.uuid4().hex + "\n")
    return path.read_text().strip()


def push(store: Any, run_dir: Path, run: str, keep_checkpoints: int, checkpoint: Path | None = None) -> None:
    """Send the run's files, and `checkpoint` (one of its checkpoint directories) if given, to the
    store; they replace the driver's copy only once all have arrived."""
    import ray

    upload = ray.get(store.begin.remote(run))
    try:
        paths = []
        if checkpoint is not None:  # first, so that the logs sent after it reach at least its offsets
            paths += [p.relative_to(run_dir).as_posix() for p in sorted(checkpoint.iterdir()) if p.is_file()]
        paths += [p for p in run_files(run_dir) if p not in paths]
        for rel in paths:
            for offset, data in _chunks(run_dir / rel):
                ray.get(store.write.remote(upload, rel, offset, data))
        ray.get(store.commit.remote(upload, keep_checkpoints))
    except BaseException:
        ray.get(store.abort.remote(upload))
        raise


def pull(store: Any, run: str, run_dir: Path) -> str | None:
    """Replace `run_dir` with the store's copy of the run at its newest checkpoint, if the store's
    is newer than the checkpoints `run_dir` has; returns the name of the checkpoint fetched."""
    import ray

    name, files = ray.get(store.newest.remote(run))
    local = complete_checkpoints(run_dir)
    if name is None or (local and local[-1].name >= name):
        return None
    fetching = run_dir.with_name(run_dir.name + ".fetching")
    shutil.rmtree(fetching, ignore_errors=True)
    for rel, size in files:
        target = fetching / _relative(rel)
        target.parent.mkdir(parents=True, exist_ok=True)
        with open(target, "wb") as f:
            for offset in range(0, size, CHUNK_BYTES):
                f.write(ray.get(store.read.remote(run, rel, offset, CHUNK_BYTES)))
    shutil.rmtree(run_dir, ignore_errors=True)
    os.replace(fetching, run_dir)
    return name


class CheckpointShipper:
    """A thread of the run that sends each new complete checkpoint of `run_dir` to the store, with
    the run's other files as they stand then. `finish()` waits for a send in progress, then sends
    the whole run directory once more (with its newest checkpoint, if not sent yet)."""

    def __init__(self, store: Any, run_dir: Path, run: str, keep_checkpoints: int, period_s: float = 1.0) -> None:
        self.store, self.run_dir, self.run, self.keep = store, Path(run_dir), run, keep_checkpoints
        existing = complete_checkpoints(self.run_dir)
        self.sent: str | None = existing[-1].name if existing else None  # the store has it already (it came from there)
        self._period, self._done, self._lock = period_s, threading.Event(), threading.Lock()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _send_newest(self) -> None:
        with self._lock:
            checkpoints = complete_checkpoints(self.run_dir)
            if checkpoints and checkpoints[-1].name != self.sent:
                push(self.store, self.run_dir, self.run, self.keep, checkpoints[-1])
                self.sent = checkpoints[-1].name

    def _watch(self) -> None:
        while not self._done.wait(self._period):
            try:
                self._send_newest()
            except FileNotFoundError:  # the checkpoint was pruned while being sent: the next is newer
                continue
            except Exception:  # the driver is gone: nothing to send to
                return

    def finish(self) -> None:
        self._done.set()
        self._thread.join()
        with self._lock:
            checkpoints = complete_checkpoints(self.run_dir)
            newest = checkpoints[-1] if checkpoints and checkpoints[-1].name != self.sent else None
            push(self.store, self.run_dir, self.run, self.keep, newest)
