"""Atomic saving and safe loading of checkpoints and model files.

A checkpoint is written to a temporary file in the same directory, flushed to disk, then renamed
over the target, so a crash at any moment leaves either the old file or the new one, never half
of one. Loading goes through `torch.load(weights_only=True)` (tensors and plain Python values
only) or safetensors: it never runs code from the file.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, safe_open
from safetensors.torch import save as save_safetensors

from atari_dqn.config import Config, config_from_dict
from atari_dqn.errors import UserError
from atari_dqn.files import atomic_write, current_umask, fsync_dir, fsync_file
from atari_dqn.runs.rundir import CHECKPOINTS_DIR

MODEL_FORMAT = "atari-dqn-model-1"
CHECKPOINT_FORMAT = "atari-dqn-checkpoint-1"


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Atomically save a checkpoint dict (tensors and plain Python values).

    The state is serialised in memory (tens of MB) and written by Python: torch's own file writer
    turns a full disk into a RuntimeError that names no cause, where this raises OSError(ENOSPC)."""
    buffer = io.BytesIO()
    torch.save({**state, "format": CHECKPOINT_FORMAT}, buffer)
    atomic_write(path, lambda tmp: tmp.write_bytes(buffer.getbuffer()))


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Load a checkpoint safely; a missing, corrupt or foreign file raises UserError."""
    try:
        # torch.load does not check the zip's CRCs, so a flipped bit in a tensor would load as a
        # silently different number: check them first (about 30 ms for a Nature checkpoint).
        with zipfile.ZipFile(path) as archive:
            damaged = archive.testzip()
        if damaged is not None:
            raise UserError(f"{path} is damaged (its record {damaged} fails its checksum)")
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise UserError(f"no checkpoint at {path}") from None
    except UserError:
        raise
    except Exception as e:  # torch and zipfile raise many types for a damaged file
        raise UserError(f"{path} is not a readable atari-dqn checkpoint ({type(e).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise UserError(f"{path} is not an atari-dqn checkpoint")
    return state


def save_model(path: Path, network: torch.nn.Module, config: Config, num_actions: int, *,
               frames: int | None = None, updates: int | None = None) -> None:
    """Atomically write the online network's weights as safetensors, with the config it needs."""
    save_weights(path, network.state_dict(), config, num_actions, frames=frames, updates=updates)


def save_weights(path: Path, weights: dict[str, torch.Tensor], config: Config, num_actions: int, *,
                 frames: int | None = None, updates: int | None = None) -> None:
    """Atomically write Q-network weights as safetensors, with the config, the action count and,
    when known, the frames and updates they were trained for."""
    tensors = {k: v.detach().cpu().contiguous() for k, v in weights.items()}
    metadata = {"format": MODEL_FORMAT, "config": json.dumps(config.to_dict()), "num_actions": str(num_actions)}
    metadata.update({k: str(v) for k, v in (("frames", frames), ("updates", updates)) if v is not None})
    metadata[CHECKSUM_KEY] = _checksum(tensors, metadata)
    # serialised in memory and written by Python, so that a full disk is an OSError (ENOSPC), as
    # everywhere else, not a SafetensorError
    data = save_safetensors(tensors, metadata=metadata)
    atomic_write(path, lambda tmp: tmp.write_bytes(data))


CHECKSUM_KEY = "sha256"


def _checksum(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> str:
    """SHA-256 over the metadata (but this key) and every tensor's name, dtype, shape and bytes:
    safetensors has no checksum of its own, and a flipped bit in a weight would load silently."""
    import hashlib

    digest = hashlib.sha256(json.dumps({k: v for k, v in sorted(metadata.items()) if k != CHECKSUM_KEY}).encode())
    for name in sorted(tensors):
        tensor = tensors[name]
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def model_training(path: Path) -> tuple[int | None, int | None]:
    """(frames, updates) a model file records; None for what it does not (files of 0.1.0)."""
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
        return (int(metadata["frames"]) if "frames" in metadata else None,
                int(metadata["updates"]) if "updates" in metadata else None)
    except (SafetensorError, OSError, ValueError):
        return None, None


def load_model(path: Path) -> tuple[dict[str, torch.Tensor], Config, int]:
    """Weights, config and action count of a model file; bad files raise UserError."""
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
        tensors = load_file(str(path))
    except FileNotFoundError:
        raise UserError(f"no model file at {path}") from None
    except (SafetensorError, OSError, ValueError) as e:
        raise UserError(f"{path} is not a readable safetensors model ({type(e).__name__})") from None
    if metadata.get("format") != MODEL_FORMAT:
        raise UserError(f"{path} is not an atari-dqn model file")
    # Files of atari-dqn 0.1.0 have no checksum; every later one must match its own.
    if CHECKSUM_KEY in metadata and metadata[CHECKSUM_KEY] != _checksum(tensors, metadata):
        raise UserError(f"{path} is damaged (its checksum does not match its contents)")
    try:
        config = config_from_dict(json.loads(metadata["config"]), older_versions=True)
        num_actions = int(metadata["num_actions"])
        if not 1 <= num_actions <= 18:  # the ALE's full action set has 18
            raise ValueError(f"num_actions {num_actions} is not in 1..18")
        for key in ("frames", "updates"):
            if key in metadata and not 0 <= int(metadata[key]):
                raise ValueError(f"{key} {metadata[key]} is negative")
        if not all(t.is_floating_point() for t in tensors.values()):
            raise ValueError("the weights are not floating point")
    except (KeyError, ValueError) as e:
        raise UserError(f"{path} has damaged metadata ({e})") from None
    except UserError as e:  # the config: an unknown setting, a value out of range
        raise UserError(f"{path}: {e}") from None
    return tensors, config, num_actions


# --------------------------------------------------------------------------- run checkpoints
STATE_FILE = "state.pt"
REPLAY_FILE = "replay.npz"


def complete_checkpoints(run_dir: Path) -> list[Path]:
    """The run's complete checkpoint directories, oldest first (named by their frame count)."""
    root = Path(run_dir) / CHECKPOINTS_DIR
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and p.name.isdigit())


MANIFEST_FILE = "manifest.json"


def _sha256(path: Path) -> str:
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 22):
            digest.update(chunk)
    return digest.hexdigest()


def _write_manifest(directory: Path) -> None:
    """Record the SHA-256 of every file in a checkpoint directory: torch.load checks no checksum
    and the zip headers carry fields nobody reads, so only this catches every flipped bit."""
    sums = {p.name: _sha256(p) for p in sorted(directory.iterdir()) if p.name != MANIFEST_FILE}
    (directory / MANIFEST_FILE).write_text(json.dumps(sums, indent=2) + "\n")
    fsync_file(directory / MANIFEST_FILE)


def verify_checkpoint_dir(directory: Path) -> None:
    """Raise UserError if a file of the checkpoint directory differs from its manifest (checkpoints
    written before manifests existed have none and are not checked)."""
    manifest = Path(directory) / MANIFEST_FILE
    if not manifest.exists():
        return
    try:
        sums = json.loads(manifest.read_text())
        if not isinstance(sums, dict):
            raise ValueError("not a mapping")
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise UserError(f"{manifest} is damaged ({type(e).__name__})") from None
    for name, expected in sums.items():
        path = Path(directory) / str(name)
        if name not in (STATE_FILE, REPLAY_FILE):
            raise UserError(f"{manifest} names an unexpected file {name!r}")
        if not path.is_file():
            raise UserError(f"{path} is missing (its checkpoint's manifest lists it)")
        if _sha256(path) != expected:
            raise UserError(f"{path} is damaged: its SHA-256 differs from the one in {MANIFEST_FILE} beside it")


def save_run_checkpoint(run_dir: Path, frames: int, state: dict[str, Any],
                        write_replay: Callable[[Path], None] | None, keep: int | None) -> Path:
    """Write `checkpoints/<frames>/` (state.pt, and replay.npz if `write_replay`) atomically.

    Everything goes into a hidden temporary directory that is fsynced and then renamed into
    place, so a kill at any moment leaves only complete checkpoints. Older checkpoints beyond
    the newest `keep` (None: none; a seed batch prunes once every seed has saved) are deleted only
    after the new one is in place; a failure (a full disk)
    removes the partial directory and leaves every earlier checkpoint as it was.
    """
    root = Path(run_dir) / CHECKPOINTS_DIR
    root.mkdir(parents=True, exist_ok=True)
    for stale in root.glob(".tmp-*"):  # left by a process that was killed while saving
        shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=root))
    final = root / f"{frames:015d}"
    try:
        os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp's 700 would make the checkpoint private, unlike the run
        save_checkpoint(tmp / STATE_FILE, state)
        if write_replay is not None:
            write_replay(tmp / REPLAY_FILE)
            fsync_file(tmp / REPLAY_FILE)
        _write_manifest(tmp)
        fsync_dir(tmp)
        if final.exists():  # saved twice at the same frame count (a stop right after a checkpoint)
            shutil.rmtree(final)
        os.replace(tmp, final)
        fsync_dir(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if keep is not None:
        prune_checkpoints(run_dir, keep)
    return final


def prune_checkpoints(run_dir: Path, keep: int) -> None:
    """Delete the run's complete checkpoints beyond the newest `keep` (at least one stays)."""
    for old in complete_checkpoints(run_dir)[:-max(1, keep)]:
        shutil.rmtree(old, ignore_errors=True)


def load_run_checkpoint(run_dir: Path, warn: Callable[[str], None] = print) -> tuple[dict[str, Any], Path | None, Path]:
    """The newest checkpoint of `run_dir` that loads: (state, replay file or None, its directory).

    A damaged newest checkpoint is reported through `warn` and the one before it is tried.
    """
    candidates = complete_checkpoints(run_dir)
    if not candidates:
        raise UserError(f"{run_dir} holds no checkpoint to resume from; start the run again with "
                        f"atari-dqn train --force --run-dir {run_dir} (and its settings), or choose another --run-dir")
    skipped: list[str] = []
    for directory in reversed(candidates):
        try:
            verify_checkpoint_dir(directory)
            state = load_checkpoint(directory / STATE_FILE)
        except UserError as e:
            skipped.append(f"{directory.name}: {e}")
            continue
        for reason in skipped:
            warn(f"skipped a damaged checkpoint, {reason}")
        replay = directory / REPLAY_FILE
        return state, (replay if replay.exists() else None), directory
    raise UserError(f"no checkpoint in {Path(run_dir) / CHECKPOINTS_DIR} could be loaded (newest {skipped[0]})")


def is_model_file(path: Path) -> bool:
    """Whether `path` is an atari-dqn model file: safetensors whose header says so (only the header is read)."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return (f.metadata() or {}).get("format") == MODEL_FORMAT
    except (SafetensorError, OSError, ValueError):
        return False


def write_failed(run_dir: Path, what: str, error: OSError) -> UserError:
    """The one line for a file of the run that could not be written (a full disk, most often):
    what failed and why, which checkpoint is intact, and how to go on once there is room."""
    import errno

    full = error.errno in (errno.ENOSPC, errno.EDQUOT)
    cause = "the disk is full" if full else (error.strerror or str(error))
    last = complete_checkpoints(run_dir)
    if last:
        kept = (f"the checkpoint at {int(last[-1].name):,} frames ({last[-1]}) is intact; "
                f"{'free some space' if full else 'fix that'}, then resume with: "
                f"atari-dqn train --resume {run_dir}")
    else:
        kept = (f"no checkpoint had been saved yet, so the run cannot be resumed; "
                f"{'free some space' if full else 'fix that'} and start it again")
    return UserError(f"cannot write {what}: {cause}; {kept}")


def replay_fits(run_dir: Path, replay) -> tuple[bool, str]:
    """Whether the disk could hold `replay`'s frames in a checkpoint even uncompressed (plus 1 GB),
    and the warning to give once when it could not."""
    import shutil

    filled = int(min(replay.written.max(), replay.slots_per_stream))
    need = filled * replay.num_streams * replay.frames[0, 0].nbytes + 2**30
    free = shutil.disk_usage(run_dir).free
    return free >= need, (f"warning: {free / 2**30:.1f} GB free in {run_dir}, the replay memory may need "
                          f"{need / 2**30:.1f} GB: checkpoints are saved without it (a resume will refill it)")
