"""A disk that fills up while a run writes: one line that says so, the checkpoint that is intact and
how to go on, a non-zero exit, no temporary file left, and every earlier checkpoint kept.

The disk is real: a small tmpfs mounted for each test (which needs root, as the tests run here and
in CI), filled with a filler file to leave a chosen number of bytes, so each write fails with the
kernel's own ENOSPC wherever it happens to fall."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from test_resume import small_config

from atari_dqn.errors import UserError
from atari_dqn.runs import checkpoint
from atari_dqn.runs.checkpoint import complete_checkpoints, load_run_checkpoint
from atari_dqn.runs.train import Trainer

PAGE = 4096


class SmallDisk:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.filler = root / "filler"

    def free(self) -> int:
        stats = os.statvfs(self.root)
        return stats.f_bavail * stats.f_frsize

    def leave(self, free_bytes: int) -> None:
        """Fill the disk until only `free_bytes` (rounded down to pages) are left."""
        self.filler.unlink(missing_ok=True)
        size = max(0, self.free() - free_bytes) // PAGE * PAGE
        with open(self.filler, "wb") as f:
            f.write(b"\0" * size)

    def empty(self) -> None:
        self.filler.unlink(missing_ok=True)

    def leftovers(self) -> list[str]:
        """Temporary files of an atomic write or a checkpoint in progress."""
        return [str(p) for p in self.root.rglob("*") if p.name.endswith(".tmp") or p.name.startswith(".tmp-")]


@pytest.fixture
def disk(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root (the tests run as root here and in CI)")
    root = tmp_path / "disk"
    root.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=128m", "tmpfs", str(root)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    try:
        yield SmallDisk(root)
    finally:
        subprocess.run(["umount", "-l", str(root)], capture_output=True)


def _trainer(run: Path, **overrides) -> Trainer:
    trainer = Trainer(small_config(**overrides), run, torch.device("cpu"), progress=False, tensorboard=False)
    trainer.run(until_steps=400)  # 1,600 frames
    return trainer


def _refused(call) -> str:
    with pytest.raises(UserError) as error:
        call()
    message = str(error.value)
    assert "\n" not in message
    return message


def test_the_command_says_the_disk_is_full_and_which_checkpoint_is_intact(disk, cli_env):
    run = disk.root / "run"
    disk.leave(45 * 2**20)  # room for one checkpoint of about 28 MB, and not for a second
    proc = subprocess.run([sys.executable, "-m", "atari_dqn.cli", "train", "--game", "catch", "--frames", "8000",
                           "--envs", "2", "--run-dir", str(run), "--no-progress", "--device", "cpu",
                           "--set", "checkpoint_period_frames=1600", "--set", "replay_start_steps=300",
                           "--set", "batch_size=4", "--set", "replay_capacity_steps=4000"],
                          capture_output=True, text=True, env=cli_env, timeout=300)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    (good,) = complete_checkpoints(run)
    assert proc.stderr.strip() == (
        f"atari-dqn: error: cannot write the checkpoint at 3,200 frames: the disk is full; the checkpoint at "
        f"1,600 frames ({good}) is intact; free some space, then resume with: atari-dqn train --resume {run}")
    assert "checkpoints are saved without" in proc.stdout  # the start-up warning about the replay memory
    assert disk.leftovers() == []
    disk.empty()
    state, _, _ = load_run_checkpoint(run)
    assert state["counters"]["steps"] * 4 == 1_600


def test_a_checkpoint_state_that_does_not_fit(disk):
    trainer = _trainer(disk.root / "run")
    good = trainer.save_checkpoint()
    trainer.run(until_steps=600)
    disk.leave(PAGE)
    message = _refused(trainer.save_checkpoint)
    assert message.startswith("cannot write the checkpoint at 2,400 frames: the disk is full; the checkpoint at "
                              f"1,600 frames ({good}) is intact; free some space, then resume with")
    assert complete_checkpoints(trainer.run_dir) == [good] and disk.leftovers() == []


def test_a_replay_memory_that_does_not_fit_after_its_state(disk, monkeypatch):
    trainer = _trainer(disk.root / "run")
    good = trainer.save_checkpoint()
    trainer.run(until_steps=600)
    monkeypatch.setattr(checkpoint, "replay_fits", lambda *a: (True, ""))  # as on a disk that seemed big enough
    failed = []
    save = trainer.replay.save

    def save_replay(path):
        try:
            save(path)
        except OSError as e:
            failed.append(e)
            raise

    monkeypatch.setattr(trainer.replay, "save", save_replay)
    disk.leave((good / "state.pt").stat().st_size + 2 * PAGE)  # the state fits, its replay memory (24 KB) not
    message = _refused(trainer.save_checkpoint)
    assert failed and "the disk is full" in message and f"({good}) is intact" in message
    assert complete_checkpoints(trainer.run_dir) == [good] and disk.leftovers() == []
    disk.empty()
    assert load_run_checkpoint(trainer.run_dir)[2] == good


def test_a_model_file_that_does_not_fit(disk):
    trainer = _trainer(disk.root / "run")
    good = trainer.save_checkpoint()
    disk.leave(PAGE)
    message = _refused(trainer.save_model)
    assert message.startswith(f"cannot write {trainer.run_dir / 'model.safetensors'}: the disk is full; "
                              f"the checkpoint at 1,600 frames ({good}) is intact")
    assert not (trainer.run_dir / "model.safetensors").exists() and disk.leftovers() == []


def test_the_csv_logs_on_a_full_disk(disk):
    trainer = _trainer(disk.root / "run", total_frames=10**6, log_period_steps=10)
    good = trainer.save_checkpoint()
    disk.leave(0)
    message = _refused(lambda: trainer.run(until_steps=20_000))  # rows until the files' last pages are full
    assert message.startswith(f"cannot write {trainer.run_dir}") and ".csv: the disk is full" in message
    assert f"({good}) is intact" in message and "--resume" in message
    assert complete_checkpoints(trainer.run_dir) == [good] and disk.leftovers() == []


def test_an_eval_file_on_a_full_disk(disk, tmp_path, capsys):
    from atari_dqn.cli import main

    trainer = _trainer(tmp_path / "run")  # the run on a disk with room, its result to a full one
    trainer.save_model()
    out = disk.root / "eval.json"
    disk.leave(0)
    code = main(["eval", str(trainer.run_dir), "--episodes", "1", "--device", "cpu", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and str(out) in err[0] and "No space left on device" in err[0], err
    assert not out.exists() and disk.leftovers() == []


def test_a_read_only_run_is_refused_naming_the_run_file_not_a_temporary_or_the_lock(disk, capsys):
    from atari_dqn.cli import main

    trainer = _trainer(disk.root / "run")
    trainer.save_checkpoint()
    trainer.metrics.close()
    trainer.env.close()
    remounted = subprocess.run(["mount", "-o", "remount,ro", str(disk.root)], capture_output=True, text=True)
    assert remounted.returncode == 0, remounted.stderr
    assert main(["train", "--resume", str(trainer.run_dir), "--frames", "3200", "--no-progress",
                 "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"atari-dqn: error: Read-only file system ({trainer.run_dir / 'config.json'})"]


def test_checkpoint_folders_take_the_umask_like_every_other_file_of_the_run(tmp_path):
    trainer = _trainer(tmp_path / "run")
    directory = trainer.save_checkpoint()
    mask = os.umask(0)
    os.umask(mask)
    assert directory.stat().st_mode & 0o777 == 0o777 & ~mask  # not mkdtemp's private 700
    assert (directory / "state.pt").stat().st_mode & 0o777 == 0o666 & ~mask
