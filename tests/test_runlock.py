"""One process per run directory (atari_dqn.runs.runlock), and what train does around it."""

import os
import signal
import subprocess
import sys

import pytest

import atari_dqn
import atari_dqn.api
import atari_dqn.runs.start
import atari_dqn.runs.train
from atari_dqn.cli import main
from atari_dqn.config import make_config, save_config
from atari_dqn.errors import UserError
from atari_dqn.runs.runlock import LOCK_NAME, RunLock


def test_a_second_lock_on_the_same_directory_is_refused_until_the_first_is_released(tmp_path):
    first = RunLock(tmp_path).acquire()
    assert (tmp_path / LOCK_NAME).read_text().strip() == str(os.getpid())
    with pytest.raises(UserError, match=f"in use by another atari-dqn process \\(pid {os.getpid()}\\)"):
        RunLock(tmp_path).acquire()
    first.release()
    assert not (tmp_path / LOCK_NAME).exists()
    with RunLock(tmp_path):
        pass


def test_a_link_left_as_the_pid_file_is_not_written_through(tmp_path):
    target = tmp_path / "precious"
    target.write_text("keep")
    run = tmp_path / "run"
    run.mkdir()
    (run / LOCK_NAME).symlink_to(target)
    with RunLock(run):
        assert target.read_text() == "keep"


class _Recorded(Exception):
    pass


def _mark_as_run(run):
    """The config.json a run writes first, which says atari-dqn wrote the folder."""
    save_config(make_config("nature", {"game": "catch"}), run / "config.json")


@pytest.fixture
def holder(tmp_path, cli_env):
    """Another process that holds the lock on tmp_path/run, as a training run would."""
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "train.csv").write_text("frames\n1\n")
    _mark_as_run(run)
    code = ("import sys, time; from atari_dqn.runs.runlock import RunLock; RunLock(sys.argv[1]).acquire(); "
            "print('locked', flush=True); time.sleep(120)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(run)], env=cli_env, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    yield run, proc
    proc.kill()
    proc.wait()


@pytest.mark.parametrize("extra", [["--force"], []])
def test_train_refuses_a_run_directory_in_use_and_touches_nothing(holder, monkeypatch, capsys, extra):
    run, proc = holder
    monkeypatch.setattr(atari_dqn.runs.start, "Trainer", lambda *a, **k: pytest.fail("started a second run"))
    assert main(["train", "--game", "catch", "--device", "cpu", "--run-dir", str(run), *extra]) == 2
    err = capsys.readouterr().err
    assert f"in use by another atari-dqn process (pid {proc.pid})" in err and len(err.splitlines()) == 1
    assert (run / "train.csv").read_text() == "frames\n1\n" and (run / "checkpoints").is_dir()


def test_resume_refuses_a_run_directory_in_use(holder, capsys):
    run, proc = holder
    assert main(["train", "--resume", str(run), "--device", "cpu"]) == 2
    assert f"pid {proc.pid}" in capsys.readouterr().err


def test_a_killed_holder_leaves_no_stale_lock(holder, monkeypatch):
    run, proc = holder
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (run / LOCK_NAME).exists()  # the pid file stays behind; the lock does not

    def trainer(config, run_dir, device, progress=True, tensorboard=True):
        raise _Recorded

    monkeypatch.setattr(atari_dqn.runs.start, "Trainer", trainer)
    with pytest.raises(_Recorded):
        main(["train", "--game", "catch", "--device", "cpu", "--run-dir", str(run), "--force"])
    assert not (run / "train.csv").exists() and not (run / "checkpoints").exists()


def test_eval_works_beside_a_running_run(holder, capsys):
    run, _ = holder
    assert main(["eval", str(run), "--device", "cpu"]) == 2  # no model yet: an error about that, not the lock
    assert "in use" not in capsys.readouterr().err


def test_a_run_killed_before_its_first_checkpoint_says_what_to_do(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    _mark_as_run(run)
    (run / "train.csv").write_text("frames\n")
    assert main(["train", "--game", "catch", "--device", "cpu", "--run-dir", str(run)]) == 2
    line = capsys.readouterr().err
    assert "saved no checkpoint" in line and "--force" in line and "--resume" not in line.split(";")[1]
    assert main(["train", "--resume", str(run), "--device", "cpu"]) == 2
    line = capsys.readouterr().err
    assert "no checkpoint to resume from" in line and f"--force --run-dir {run}" in line


def test_force_removes_a_linked_checkpoints_dir_as_a_link_and_keeps_its_target(tmp_path, monkeypatch):
    elsewhere = tmp_path / "elsewhere"
    (elsewhere / "000000001000000").mkdir(parents=True)
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoints").symlink_to(elsewhere)
    _mark_as_run(run)

    def trainer(config, run_dir, device, progress=True, tensorboard=True):
        raise _Recorded

    monkeypatch.setattr(atari_dqn.runs.start, "Trainer", trainer)
    with pytest.raises(_Recorded):
        main(["train", "--game", "catch", "--device", "cpu", "--run-dir", str(run), "--force"])
    assert not (run / "checkpoints").exists() and (elsewhere / "000000001000000").is_dir()


def test_force_refuses_when_the_old_run_cannot_be_removed(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    (run / "checkpoints" / "000000001000000").mkdir(parents=True)
    _mark_as_run(run)
    import shutil

    def failing_rmtree(path, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(shutil, "rmtree", failing_rmtree)
    monkeypatch.setattr(atari_dqn.runs.start, "Trainer", lambda *a, **k: pytest.fail("started over a partly removed run"))
    assert main(["train", "--game", "catch", "--device", "cpu", "--run-dir", str(run), "--force"]) == 2
    err = capsys.readouterr().err
    assert "cannot remove" in err and "checkpoints" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("flag", [["--seed", "0"], ["--seed", "3"], ["--game", "pong"], ["--force"]])
def test_resume_refuses_settings_of_its_own_even_a_seed_of_zero(tmp_path, capsys, flag):
    (tmp_path / "run").mkdir()
    assert main(["train", "--resume", str(tmp_path / "run"), *flag]) == 2
    assert f"drop {flag[0]}" in capsys.readouterr().err
