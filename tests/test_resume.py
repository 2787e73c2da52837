"""Runs that survive: exact resume, crash-safe checkpoints, and the failure paths around them."""

import csv
import errno
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from atari_dqn.config import make_config
from atari_dqn.errors import UserError
from atari_dqn.learning.networks import cpu_has_bf16
from atari_dqn.runs import checkpoint
from atari_dqn.runs.checkpoint import complete_checkpoints, load_run_checkpoint
from atari_dqn.runs.state import capture
from atari_dqn.runs.train import Trainer


def small_config(game="catch", **overrides):
    values = dict(game=game, num_envs=2, total_frames=4 * 1_600, replay_capacity_steps=4_000,
                  replay_start_steps=300, batch_size=8, target_update_period_steps=200,
                  epsilon_decay_after_replay_start_steps=700, eval_period_frames=0, log_period_steps=200,
                  heldout_states=32, checkpoint_period_frames=10**9)
    values.update(overrides)
    return make_config("nature", values)


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def same_state(a: Trainer, b: Trainer):
    for x, y in zip(a.agent.online.state_dict().values(), b.agent.online.state_dict().values()):
        assert torch.equal(x, y)
    for x, y in zip(a.agent.target.state_dict().values(), b.agent.target.state_dict().values()):
        assert torch.equal(x, y)
    ox, oy = a.agent.optimizer.state_dict()["state"], b.agent.optimizer.state_dict()["state"]
    assert ox.keys() == oy.keys()
    for key in ox:
        for name in ox[key]:
            assert torch.equal(ox[key][name], oy[key][name])
    assert a.counters == b.counters
    for name in ("frames", "actions", "rewards", "terminal", "valid", "final", "written"):
        assert np.array_equal(getattr(a.replay, name), getattr(b.replay, name)), name
    assert np.array_equal(a.obs, b.obs)


def without_timing(table):
    return [{k: v for k, v in r.items() if k != "frames_per_s"} for r in table]


@pytest.mark.parametrize("game, precision, overlap", [("catch", "fp32", "off"), ("catch", "bf16", "off"),
                                                     ("demon_attack", "auto", "off"), ("demon_attack", "fp32", "on")])
def test_stopped_and_resumed_run_equals_an_uninterrupted_one_bit_for_bit(tmp_path, cpu, game, precision, overlap):
    """Also with the envs stepping (ale-py's send/recv) while the learner updates; and with the run
    directory moved before it resumes (to another disk, or another machine): nothing in it names
    where it was."""
    config = small_config(game, precision=precision, overlap_env=overlap)
    if precision == "bf16" and not cpu_has_bf16():  # emulated bf16 is slow: 40 updates on each side of the stop
        config = small_config(game, precision=precision, total_frames=4 * 1_010, replay_start_steps=690)
    straight = Trainer(config, tmp_path / "straight", cpu, progress=False, tensorboard=False)
    straight.run()

    first = Trainer(config, tmp_path / "split", cpu, progress=False, tensorboard=False)
    first.run(until_steps=850)  # mid-episode, mid-log-period, after learning started
    first.save_checkpoint()
    first.metrics.close()
    first.env.close()
    shutil.move(tmp_path / "split", tmp_path / "moved")
    resumed = Trainer.resume(tmp_path / "moved", cpu, progress=False, tensorboard=False)
    assert resumed.counters.steps == 850
    resumed.run()

    same_state(straight, resumed)
    for name in ("episodes.csv", "train.csv"):
        assert without_timing(rows(tmp_path / "moved" / name)) == without_timing(rows(tmp_path / "straight" / name))
    assert not (tmp_path / "split").exists()  # nothing was written where the run used to be


def test_resume_without_a_saved_replay_memory_refills_it_first(tmp_path, cpu, capsys):
    config = small_config(checkpoint_replay=False)
    first = Trainer(config, tmp_path, cpu, progress=False, tensorboard=False)
    first.run(until_steps=800)
    first.save_checkpoint()
    first.metrics.close()
    assert not (complete_checkpoints(tmp_path)[-1] / checkpoint.REPLAY_FILE).exists()
    updates_before = first.counters.updates

    resumed = Trainer.resume(tmp_path, cpu, progress=False, tensorboard=False)
    assert "refilling" in capsys.readouterr().out
    resumed.run(until_steps=800 + 300 - 2)  # still refilling: no update yet
    assert resumed.counters.updates == updates_before
    resumed.run()
    # After the refill, one update per 4 steps again, with no burst of missed updates.
    assert resumed.counters.updates == updates_before + (1_600 - 800 - 300) // 4


def test_checkpoints_hold_the_replay_memory_compressed_and_keep_the_newest(tmp_path, cpu):
    config = small_config(checkpoint_period_frames=800, keep_checkpoints=2)
    trainer = Trainer(config, tmp_path, cpu, progress=False, tensorboard=False)
    trainer.run()
    dirs = complete_checkpoints(tmp_path)
    assert [int(d.name) for d in dirs] == [5_600, 6_400]
    replay_file = dirs[-1] / checkpoint.REPLAY_FILE
    assert replay_file.stat().st_size < trainer.replay.frames.nbytes / 5  # Catch frames compress well
    state, replay, directory = load_run_checkpoint(tmp_path)
    assert directory == dirs[-1] and replay == replay_file and state["counters"]["steps"] == 1_600


def test_a_damaged_newest_checkpoint_falls_back_to_the_previous_one(tmp_path, cpu):
    config = small_config(checkpoint_period_frames=1_600)
    Trainer(config, tmp_path, cpu, progress=False, tensorboard=False).run(until_steps=900)
    newest = complete_checkpoints(tmp_path)[-1]
    (newest / checkpoint.STATE_FILE).write_bytes((newest / checkpoint.STATE_FILE).read_bytes()[:1000])
    warnings = []
    state, _, directory = load_run_checkpoint(tmp_path, warn=warnings.append)
    assert directory == complete_checkpoints(tmp_path)[-2]
    assert len(warnings) == 1 and newest.name in warnings[0]


def test_a_full_disk_keeps_the_previous_checkpoint_and_leaves_no_partial_one(tmp_path, cpu, monkeypatch):
    trainer = Trainer(small_config(), tmp_path, cpu, progress=False, tensorboard=False)
    trainer.run(until_steps=400)
    good = trainer.save_checkpoint()
    before = sorted(p.name for p in good.iterdir())
    trainer.run(until_steps=600)

    def full(path):
        Path(path).write_bytes(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(trainer.replay, "save", full)
    with pytest.raises(UserError, match=f"the disk is full; the checkpoint at 1,600 frames .*{good.name}.* is intact"):
        trainer.save_checkpoint()
    assert complete_checkpoints(tmp_path) == [good]
    assert sorted(p.name for p in good.iterdir()) == before
    assert [p.name for p in (tmp_path / "checkpoints").iterdir()] == [good.name]  # no temporary left
    load_run_checkpoint(tmp_path)


def test_a_nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, cpu):
    trainer = Trainer(small_config(log_period_steps=100), tmp_path, cpu, progress=False, tensorboard=False)
    trainer.run(until_steps=500)
    good = trainer.save_checkpoint()
    learn = trainer.agent.learn
    trainer.agent.learn = lambda batch: learn(batch)._replace(loss=torch.tensor(float("nan")))
    with pytest.raises(UserError, match="NaN or infinite.*last good checkpoint is .*" + good.name):
        trainer.run()
    assert complete_checkpoints(tmp_path) == [good]


def test_a_checkpoint_of_another_game_is_refused_in_one_line(tmp_path, cpu):
    trainer = Trainer(small_config(), tmp_path, cpu, progress=False, tensorboard=False)
    trainer.run(until_steps=400)
    state = capture(trainer)
    state["num_actions"] = 18
    checkpoint.save_run_checkpoint(tmp_path, 9_999_999, state, None, keep=3)
    with pytest.raises(UserError) as error:
        Trainer.resume(tmp_path, cpu, progress=False, tensorboard=False)
    assert "18 actions" in str(error.value) and "\n" not in str(error.value)


# ----------------------------------------------------------------- real processes, real signals
TRAIN_FRAMES = 16_000  # the subprocess runs': 4 checkpoints' worth of kills fit well inside


def _train_cmd(run, *extra):
    return [sys.executable, "-m", "atari_dqn.cli", "train", *extra, "--no-progress"] + (
        [] if "--resume" in extra else [
            "--game", "catch", "--frames", str(TRAIN_FRAMES), "--envs", "2", "--run-dir", str(run),
            "--set", "replay_start_steps=300", "--set", "batch_size=4", "--set", "log_period_steps=200",
            "--set", "checkpoint_period_frames=1600", "--set", "replay_capacity_steps=4000"])


def _frames_in_checkpoints(run):
    return [int(d.name) for d in complete_checkpoints(run)]


@pytest.mark.slow
def test_sigkill_at_random_moments_always_leaves_a_resumable_run(tmp_path):
    run = tmp_path / "run"
    rng = random.Random(1234)
    proc = subprocess.Popen(_train_cmd(run), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    last_frames = 0
    for kill in range(4):
        deadline = time.monotonic() + 120
        while not _frames_in_checkpoints(run) or max(_frames_in_checkpoints(run)) <= last_frames:
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "no new checkpoint"
            time.sleep(0.05)
        time.sleep(rng.uniform(0.0, 1.5))  # anywhere: mid-step, mid-update, mid-save
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        state, _, directory = load_run_checkpoint(run)  # always a complete, loadable checkpoint
        assert state["counters"]["steps"] * 4 == int(directory.name) > last_frames
        last_frames = int(directory.name)
        proc = subprocess.Popen(_train_cmd(run, "--resume", str(run)), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert f"resuming {run} from {last_frames:,} frames" in out
    state, _, _ = load_run_checkpoint(run)
    assert state["counters"]["steps"] == TRAIN_FRAMES // 4
    # Metrics were appended, never restarted or duplicated: frames only grow.
    frames = [int(r["frames"]) for r in rows(run / "train.csv")]
    assert frames == sorted(set(frames)) and frames[-1] == TRAIN_FRAMES


def _training_process(run):
    """A training run in a subprocess, returned once it has logged three rows of train.csv."""
    proc = subprocess.Popen(_train_cmd(run), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (run / "train.csv").exists() or len(rows(run / "train.csv")) < 3:
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    return proc


def test_sigterm_saves_a_checkpoint_and_names_the_resume_command(tmp_path):
    run = tmp_path / "run"
    proc = _training_process(run)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err  # stopped, not finished: `train && eval` stops here
    assert f"Resume with: atari-dqn train --resume {run}" in out
    state, replay, _ = load_run_checkpoint(run)
    assert replay is not None and 0 < state["counters"]["steps"] < TRAIN_FRAMES // 4


def test_export_gives_a_weights_only_file_that_eval_accepts(tmp_path, cpu):
    from atari_dqn.cli import main

    t = Trainer(small_config(), tmp_path / "run", cpu, progress=False, tensorboard=False)
    t.run(until_steps=400)
    t.save_checkpoint()
    assert not (tmp_path / "run" / "model.safetensors").exists()  # only a checkpoint: export reads it
    main_args = ["export", str(tmp_path / "run")]
    out = tmp_path / "exported.safetensors"
    assert main([*main_args, str(out)]) == 0
    tensors, config, num_actions = checkpoint.load_model(out)
    assert num_actions == 3 and config.game == "catch"
    for name, value in t.agent.online.state_dict().items():
        assert torch.equal(tensors[name], value)
    assert main(["eval", str(out), "--episodes", "2", "--device", "cpu"]) == 0
    assert (tmp_path / "exported.eval-nature-eps0.05-2ep-seed0.json").exists()


@pytest.mark.parametrize("args, message", [
    (["--resume", "nowhere"], "no such run directory"),
    (["--resume", "{empty}"], "no checkpoint to resume from"),
    (["--resume", "{empty}", "--game", "pong"], "drop --game"),
    (["--resume", "{empty}", "--set", "batch_size=3"], "drop --set"),
])
def test_bad_resume_requests_end_in_one_line(tmp_path, capsys, args, message):
    from atari_dqn.cli import main

    (tmp_path / "empty").mkdir()
    args = [a.replace("{empty}", str(tmp_path / "empty")) for a in args]
    assert main(["train", "--device", "cpu", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_a_foreign_file_as_checkpoint_is_refused_without_running_it(tmp_path, cpu):
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    directory = tmp_path / "run" / "checkpoints" / "000000000000100"
    directory.mkdir(parents=True)
    torch.save({"x": Evil()}, directory / "state.pt")
    with pytest.raises(UserError):
        Trainer.resume(tmp_path / "run", cpu, progress=False, tensorboard=False)
    assert not marker.exists()


@pytest.mark.parametrize("setup, message", [
    ("missing", "is not a run directory"),
    ("empty", "holds neither model.safetensors nor a checkpoint"),
    ("garbage-model", "not a readable safetensors model"),
])
def test_bad_export_requests_end_in_one_line(tmp_path, capsys, setup, message):
    from atari_dqn.cli import main

    run = tmp_path / "run"
    if setup != "missing":
        run.mkdir()
    if setup == "garbage-model":
        (run / "model.safetensors").write_bytes(b"\x00" * 64)
    assert main(["export", str(run), str(tmp_path / "out.safetensors")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not (tmp_path / "out.safetensors").exists()


def test_export_to_an_unwritable_place_ends_in_one_line(tmp_path, cpu, capsys):
    from atari_dqn.cli import main

    t = Trainer(small_config(), tmp_path / "run", cpu, progress=False, tensorboard=False)
    t.run(until_steps=300)
    t.save_checkpoint()
    assert main(["export", str(tmp_path / "run"), str(tmp_path / "no" / "such" / "dir" / "m.safetensors")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot write" in err[0]


def test_python_rng_is_restored_too(tmp_path, cpu):
    trainer = Trainer(small_config(), tmp_path, cpu, progress=False, tensorboard=False)
    trainer.run(until_steps=300)
    random.seed(99)
    trainer.save_checkpoint()
    expected = random.random()
    random.seed(0)
    Trainer.resume(tmp_path, cpu, progress=False, tensorboard=False)
    assert random.random() == expected


def test_a_full_disk_outside_checkpoints_is_one_line_too(tmp_path, capsys, monkeypatch):
    from atari_dqn import cli

    def full(args):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "train.csv"))

    monkeypatch.setitem(cli.COMMANDS, "train", full)
    assert cli.main(["train"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"atari-dqn: error: No space left on device ({tmp_path / 'train.csv'})"]


def test_ctrl_c_says_at_once_that_it_saves_and_a_second_one_is_safe(tmp_path):
    run = tmp_path / "run"
    proc = _training_process(run)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.startswith("SIGINT: stopping"), err  # no stray blank line first when stderr is not a terminal
    assert "SIGINT: stopping at the end of this step and saving a checkpoint" in err
    assert "SIGINT: still saving the checkpoint" in err and "Traceback" not in err
    assert f"Resume with: atari-dqn train --resume {run}" in out
    state, replay, _ = load_run_checkpoint(run)
    assert replay is not None and state["counters"]["steps"] > 0


def test_a_full_disk_while_writing_metrics_names_the_file_and_the_intact_checkpoint(tmp_path, cpu, monkeypatch):
    import io

    class FullDisk(io.StringIO):
        def write(self, text):
            raise OSError(errno.ENOSPC, "No space left on device")  # as Python raises it: no file name

    trainer = Trainer(small_config(), tmp_path, cpu, progress=False, tensorboard=False)
    trainer.run(until_steps=400)
    good = trainer.save_checkpoint()
    for f in trainer.metrics._files.values():
        f._writer = csv.DictWriter(FullDisk(), fieldnames=f._writer.fieldnames)
    with pytest.raises(UserError) as error:
        trainer.run()
    message = str(error.value)
    assert "the disk is full" in message and ".csv" in message
    assert f"the checkpoint at 1,600 frames ({good}) is intact" in message and "--resume" in message
    assert complete_checkpoints(tmp_path) == [good]


def test_a_replay_memory_larger_than_the_free_memory_is_refused_with_the_fix(tmp_path, capsys, monkeypatch):
    from atari_dqn import cli
    from atari_dqn.learning import replay

    monkeypatch.setattr(replay, "available_memory_bytes", lambda: 3 * 2**30)
    code = cli.main(["train", "--game", "catch", "--run-dir", str(tmp_path / "r"), "--no-progress", "--device", "cpu",
                     "--frames", "400"])  # short, should the check ever let it start
    out, err = capsys.readouterr()
    assert code == 2 and len(err.splitlines()) == 1
    assert "replay memory 1,000,000 transitions (7.06 GB)" in out
    assert "needs 7.06 GB" in err and "3.22 GB available" in err and "--set replay_capacity_steps=" in err
    fits = int(err.split("replay_capacity_steps=")[1].split()[0].replace("_", ""))
    assert 0 < fits and replay.memory_bytes(fits, 4) + replay.HEADROOM_BYTES <= 3 * 2**30
    assert not (tmp_path / "r" / "config.json").exists()


def test_a_resume_that_is_refused_leaves_the_run_s_files_as_they_were(tmp_path, cpu):
    trainer = Trainer(small_config(), tmp_path, cpu, progress=False, tensorboard=False)
    trainer.run(until_steps=400)
    state = capture(trainer)
    state["episodes"]["obs"] = state["episodes"]["obs"] ^ 1  # no replay of the episodes can end there
    directory = checkpoint.save_run_checkpoint(tmp_path, 1_600, state, None, keep=3)
    trainer.run(until_steps=800)  # rows past the checkpoint, as a run killed later leaves them
    trainer.metrics.close()
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    with pytest.raises(UserError, match="could not be brought back"):
        Trainer.resume(tmp_path, cpu, progress=False, tensorboard=False)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()} == before
    assert directory.is_dir()


@pytest.mark.parametrize("frames", [800, 1_600])  # fewer than the run has, and exactly as many
def test_resume_to_no_more_frames_than_the_run_has_is_refused_and_rewrites_nothing(tmp_path, cpu, capsys, frames):
    from atari_dqn.cli import main

    run = tmp_path / "run"
    t = Trainer(small_config(), run, cpu, progress=False, tensorboard=False)
    t.run(until_steps=400)  # 1,600 frames
    t.save_checkpoint()
    t.metrics.close()
    t.env.close()
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    assert main(["train", "--resume", str(run), "--frames", str(frames), "--no-progress", "--device", "cpu"]) == 2
    out, err = capsys.readouterr()
    assert err.strip().splitlines() == [f"atari-dqn: error: {run} already has 1,600 frames; --frames must be more "
                                        f"(it is the run's new total, not frames to add)"]
    assert "frames 1,600/" not in out
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before  # config.json untouched
