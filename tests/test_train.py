"""The training loop end to end: learning on the toy game, the replay ratio, the run directory,
a smoke run on a real ROM through the command line, and a clean stop on SIGINT."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from atari_dqn.config import make_config
from atari_dqn.envs.toy import CatchVectorEnv
from atari_dqn.learning.networks import cpu_has_bf16
from atari_dqn.runs.checkpoint import complete_checkpoints, model_training
from atari_dqn.runs.evaluate import evaluate
from atari_dqn.runs.train import Trainer


def catch_config(**overrides):
    """Catch at a test-sized budget: the Nature algorithm, with a faster replay ratio, lr and target
    period. At 4,000 agent steps (3,500 updates) it plays perfectly from about step 3,000 (seeds 0 and 1)."""
    steps = overrides.pop("steps", 4_000)
    values = dict(game="catch", num_envs=4, total_frames=4 * steps, replay_capacity_steps=20_000,
                  replay_start_steps=500, update_period_steps=1, target_update_period_steps=250,
                  learning_rate=0.001, epsilon_end=0.05,
                  eval_period_frames=0, log_period_steps=1_000, heldout_states=100,
                  checkpoint_period_frames=10**9)
    values.update(overrides)
    # epsilon reaches its end half-way through the run
    values.setdefault("epsilon_decay_after_replay_start_steps", max(1, steps // 2 - values["replay_start_steps"]))
    return make_config("nature", values)


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("precision", [
    "fp32",
    pytest.param("bf16", marks=pytest.mark.skipif(
        not cpu_has_bf16(), reason="this CPU has no native bfloat16: emulated bf16 is too slow for the suite")),
])
@pytest.mark.slow
def test_dqn_solves_catch(tmp_path, cpu, precision):
    """DQN must reach at least 90% of the best possible return on the built-in pixel game, in fp32
    and in the bf16 that `precision=auto` picks on CPUs with native bfloat16."""
    # bf16 keeps the budget it was seen to pass at on AMX machines (6,000 steps, target every 500):
    # the shorter fp32 budget was measured on a CPU without native bf16, where bf16 cannot be run in time
    budget = {} if precision == "fp32" else dict(steps=6_000, target_update_period_steps=500)
    config = catch_config(precision=precision, **budget)
    trainer = Trainer(config, tmp_path, cpu, progress=False, tensorboard=False)
    trainer.run()
    result = evaluate(trainer.agent.online, config, episodes=20, epsilon=0.0, seed=123)
    best = CatchVectorEnv(1).best_return
    assert result.mean >= 0.9 * best, f"mean return {result.mean} < 90% of {best}"
    # The held-out average max-Q (Nature Fig. 2) rose from its start as the agent learned to catch.
    q = [float(r["heldout_max_q"]) for r in rows(tmp_path / "train.csv") if r["heldout_max_q"]]
    assert q[-1] > q[0] + 0.3


@pytest.mark.parametrize("num_envs", [1, 3, 8])
def test_one_update_per_four_agent_steps_whatever_k(tmp_path, cpu, num_envs):
    config = catch_config(steps=1_200, num_envs=num_envs, batch_size=4, replay_start_steps=100,
                          update_period_steps=4, target_update_period_steps=200)
    trainer = Trainer(config, tmp_path, cpu, progress=False, tensorboard=False)
    syncs = []
    original = trainer.agent.sync_target
    trainer.agent.sync_target = lambda: (syncs.append(trainer.counters.updates), original())[1]
    result = trainer.run()
    assert result.steps >= 1_200
    assert result.updates == (result.steps - 100) // 4
    # The target period is in agent steps: 200 steps = 50 updates.
    assert syncs == list(range(50, result.updates + 1, 50))


def test_overlapped_envs_make_the_same_updates_one_vector_step_later(tmp_path, cpu):
    """overlap_env=on: the updates due after step t run while the envs make step t + 1, so the action
    of step t + 1 is chosen before them; the updates themselves are the same, each from the memory
    as it stood (steps up to t), and at a cut the count trails by one vector step's updates."""
    config = catch_config(steps=1_200, num_envs=4, batch_size=4, replay_start_steps=100,
                          update_period_steps=4, target_update_period_steps=200)
    sampled_sizes = {}
    for mode in ("off", "on"):
        trainer = Trainer(config.replace(overlap_env=mode), tmp_path / mode, cpu, progress=False, tensorboard=False)
        assert trainer.overlap_env == (mode == "on")
        sizes = sampled_sizes[mode] = []
        sample = trainer.replay.sample
        trainer.replay.sample = lambda *a, **k: (sizes.append(int(trainer.replay.written.sum())), sample(*a, **k))[1]
        events = []
        for name in ("send", "recv", "step"):
            method = getattr(trainer.env, name)
            setattr(trainer.env, name, lambda *a, _m=method, _n=name: (events.append(_n), _m(*a))[1])
        learn = trainer.agent.learn
        trainer.agent.learn = lambda batch: (events.append("learn"), learn(batch))[1]
        trainer.run(until_steps=600)
        text = " ".join(events)
        # on: the updates run between handing the envs their actions and collecting the step
        assert "send learn recv" in text if mode == "on" else ("step learn" in text and "send" not in text)
        k = trainer.num_envs
        due = lambda steps: (steps - 100) // 4  # noqa: E731
        assert trainer.counters.updates == (due(600) if mode == "off" else due(600 - k))
    # every update sampled the memory at the size it had without the overlap: one fewer at the cut
    off, on = sampled_sizes["off"], sampled_sizes["on"]
    assert on == off[:-1] and len(on) > 100
    assert Trainer(config, tmp_path / "cpu-auto", cpu, progress=False, tensorboard=False).overlap_env is False


def test_period_updates_makes_several_updates_per_period(tmp_path, cpu):
    """A replay ratio above one update per agent step (SPR's two, say): period 1, 2 updates each."""
    config = catch_config(steps=600, num_envs=2, batch_size=4, replay_start_steps=100, update_period_steps=1,
                          period_updates=2, target_update_period_steps=100)
    assert config.target_update_period_updates == 200  # 100 agent steps at 2 updates per step
    trainer = Trainer(config, tmp_path, cpu, progress=False, tensorboard=False)
    syncs = []
    original = trainer.agent.sync_target
    trainer.agent.sync_target = lambda: (syncs.append(trainer.counters.updates), original())[1]
    result = trainer.run()
    assert result.updates == 2 * (result.steps - 100)
    assert syncs == list(range(200, result.updates + 1, 200))


def test_run_directory_holds_config_metrics_checkpoint_and_model(tmp_path, cpu):
    config = catch_config(steps=1_500, batch_size=8, replay_start_steps=200, log_period_steps=500,
                          checkpoint_period_frames=2_000, update_period_steps=4)
    Trainer(config, tmp_path, cpu, progress=False, tensorboard=True).run()
    written = json.loads((tmp_path / "config.json").read_text())
    assert written.pop("format") == "atari-dqn-run-1" and written.pop("atari_dqn_version")  # atari-dqn wrote it
    assert written.pop("num_actions") == 3 and written == config.to_dict()
    episodes = rows(tmp_path / "episodes.csv")
    assert len(episodes) >= 1_500 // 35 - 4  # Catch episodes are 35 agent steps
    assert all(-5 <= float(e["score"]) <= 5 and int(e["length_frames"]) == 35 * 4 for e in episodes)
    train = rows(tmp_path / "train.csv")
    assert [int(r["steps"]) for r in train] == [500, 1000, 1500]
    assert train[-1]["loss"] and train[-1]["mean_q"] and train[-1]["heldout_max_q"]
    # Past the 200-step random warm-up, epsilon falls linearly, counted in agent steps from the replay start.
    decay = config.epsilon_decay_after_replay_start_steps
    assert decay == 550
    assert float(train[0]["epsilon"]) == pytest.approx(1.0 - 0.95 * (500 - 200) / decay)
    assert any((tmp_path / "tensorboard").iterdir())
    assert [p.name for p in complete_checkpoints(tmp_path)] == ["000000000002000", "000000000004000", "000000000006000"]
    assert (tmp_path / "model.safetensors").stat().st_size > 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["steps"] >= 1_500 and summary["protocol"]["name"] == "nature"
    # The model file records how long its weights trained.
    assert model_training(tmp_path / "model.safetensors") == (summary["frames"], summary["updates"])


def _cli(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "atari_dqn.cli", *args], capture_output=True, text=True,
                          **kwargs)


def test_real_rom_smoke_train_checkpoint_and_eval(tmp_path):
    run = tmp_path / "run"
    train = _cli("train", "--game", "ALE/DemonAttack-v5", "--frames", "8000", "--envs", "2", "--run-dir", str(run),
                 "--set", "replay_start_steps=1000", "--set", "batch_size=8", "--set", "log_period_steps=500",
                 "--set", "checkpoint_period_frames=4000", "--set", "eval_period_frames=0", timeout=600)
    assert train.returncode == 0, train.stderr
    assert "Traceback" not in train.stderr
    assert "frames 8,000/8,000" in train.stderr  # plain progress lines when not on a terminal
    train_rows = rows(run / "train.csv")
    assert int(train_rows[-1]["updates"]) == (2000 - 1000) // 4
    assert (run / "model.safetensors").exists() and complete_checkpoints(run)

    evaluation = _cli("eval", str(run), "--episodes", "2", "--epsilon", "0.5", timeout=600)
    assert evaluation.returncode == 0, evaluation.stderr
    assert "human-normalized" in evaluation.stdout
    result = json.loads((run / "eval-nature-eps0.5-2ep-seed0.json").read_text())
    assert len(result["scores"]) == 2 and result["protocol"]["name"] == "nature"
    assert result["epsilon"] == 0.5 and all(s >= 0 for s in result["scores"])
    assert all(0 < n <= 18_000 for n in result["lengths_frames"])


def test_sigint_stops_cleanly_with_a_checkpoint(tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "atari_dqn.cli", "train", "--game", "catch", "--frames", "10M",
                             "--run-dir", str(run), "--set", "replay_start_steps=200", "--set", "batch_size=4",
                             "--set", "log_period_steps=100"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (run / "train.csv").exists() or len(rows(run / "train.csv")) < 2:
        assert proc.poll() is None and time.monotonic() < deadline, "training did not start"
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err  # a stopped run is not a finished one: `train && eval` must not go on
    assert "done:" not in out
    assert "stopped by SIGINT" in out and "Traceback" not in err
    assert complete_checkpoints(run) and (run / "model.safetensors").exists()


def test_train_leaves_nothing_in_the_temp_folder(tmp_path, cli_env):
    """torch makes its compiler's cache folder (TMP/torchinductor_USER) when Adam first steps (it
    imports the compiler), though nothing is compiled: the command removes it again when it made it
    empty. (`der` on Catch: an Adam agent whose updates start at once.)"""
    import shutil
    import tempfile

    temp = Path(tempfile.mkdtemp(prefix="t", dir=tmp_path))
    env = {key: value for key, value in cli_env.items() if key != "TORCHINDUCTOR_CACHE_DIR"}
    try:
        proc = subprocess.run([sys.executable, "-m", "atari_dqn.cli", "train", "--agent", "der", "--game", "catch",
                               "--frames", "800", "--run-dir", str(tmp_path / "run"), "--no-progress", "--device", "cpu",
                               "--set", "replay_start_steps=100", "--set", "batch_size=4",
                               "--set", "replay_capacity_steps=2000"],
                              capture_output=True, text=True, env={**env, "TMPDIR": str(temp)}, timeout=300)
        assert proc.returncode == 0, proc.stderr
        assert os.listdir(temp) == []
        (temp / f"torchinductor_{os.environ.get('USER', 'x')}").mkdir()  # one that was there before stays
        kept = sorted(os.listdir(temp))
        proc = subprocess.run([sys.executable, "-m", "atari_dqn.cli", "train", "--resume", str(tmp_path / "run"),
                               "--frames", "1600", "--no-progress", "--device", "cpu"],
                              capture_output=True, text=True, env={**env, "TMPDIR": str(temp)}, timeout=300)
        assert proc.returncode == 0, proc.stderr
        assert sorted(os.listdir(temp)) == kept
    finally:
        shutil.rmtree(temp, ignore_errors=True)


def test_frames_that_are_not_whole_steps_of_the_envs_say_they_round_up(tmp_path, capsys):
    from atari_dqn.cli import main

    code = main(["train", "--game", "catch", "--frames", "2.5k", "--run-dir", str(tmp_path / "r"), "--no-progress",
                 "--device", "cpu", "--set", "replay_start_steps=100", "--set", "batch_size=4",
                 "--set", "replay_capacity_steps=2000", "--set", "eval_period_frames=0"])
    out = capsys.readouterr().out
    assert code == 0
    assert ("for 2,512 frames (--frames 2,500 rounded up to whole steps of the 4 envs together, 16 frames each) "
            "(628 agent steps)") in out
    assert "done: 2,512 frames" in out


def test_eval_and_inspect_refuse_a_model_of_another_game_than_game(tmp_path, capsys):
    import torch

    from atari_dqn.cli import main
    from atari_dqn.learning.networks import build_network
    from atari_dqn.runs.checkpoint import save_model

    config = make_config("nature", {"game": "catch"})
    model = tmp_path / "m.safetensors"
    save_model(model, build_network(config, 3, torch.device("cpu")), config, 3)
    for command in ("eval", "inspect"):
        assert main([command, str(model), "--game", "Pong", "--episodes", "1", "--device", "cpu"]) == 2
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert "holds weights of Catch, not of Pong" in line, line
    assert not any(p.name != "m.safetensors" for p in tmp_path.iterdir())
    assert main(["eval", str(model), "--game", "catch", "--episodes", "1", "--device", "cpu"]) == 0
