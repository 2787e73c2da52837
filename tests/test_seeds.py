"""Seeds as a batch (atari_dqn.runs.seeds): S runs in one process are the S single runs, resume as a
batch bit for bit, stop together, and leave ordinary run directories."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys

import pytest
import torch

from atari_dqn.config import make_config
from atari_dqn.envs.toy import CatchVectorEnv
from atari_dqn.errors import UserError
from atari_dqn.runs import checkpoint
from atari_dqn.runs.evaluate import evaluate
from atari_dqn.runs.seeds import SeedBatch, load_batch_checkpoints, parse_seeds
from atari_dqn.runs.train import Trainer

CPU = torch.device("cpu")


def catch(seed: int, steps: int = 600, **change):
    """Catch with DER's small torso: the batch's loop at a test's cost (the networks are tested in test_stacked)."""
    values = dict(game="catch", num_envs=2, total_frames=4 * steps, replay_capacity_steps=5_000,
                  replay_start_steps=200, update_period_steps=1, target_update_period_steps=100,
                  learning_rate=0.001, epsilon_end=0.05, epsilon_decay_after_replay_start_steps=200,
                  eval_period_frames=0, log_period_steps=100, heldout_states=32, checkpoint_period_frames=10**9,
                  precision="fp32", seed=seed, torso="data-efficient", hidden_units=64, batch_size=8)
    values.update(change)
    return make_config("nature", values)


def text(path):
    return path.read_text()


def test_a_batch_in_float64_is_its_seeds_single_runs(tmp_path, float64):
    seeds = (0, 1)
    configs = [catch(s, replay="prioritized", noisy=True) for s in seeds]  # weights, priorities, noise
    batch = SeedBatch.start(configs, [tmp_path / f"batch{s}" for s in seeds], CPU, progress=False, tensorboard=False)
    batch.run()
    for s, config in zip(seeds, configs):
        alone = Trainer(config, tmp_path / f"alone{s}", CPU, progress=False, tensorboard=False)
        alone.run()
        mine = batch.trainers[s].agent
        for p, q in zip(mine.online.parameters(), alone.agent.online.parameters()):
            torch.testing.assert_close(p, q, rtol=0, atol=1e-10)
        # the same episodes, step for step: the same actions from the same exploration and networks
        assert text(tmp_path / f"batch{s}" / "episodes.csv") == text(tmp_path / f"alone{s}" / "episodes.csv")
        assert len(text(tmp_path / f"alone{s}" / "episodes.csv").splitlines()) > 10
    first = next(batch.trainers[0].agent.online.parameters())
    assert not torch.equal(first, next(batch.trainers[1].agent.online.parameters()))


def test_a_seeds_run_directory_from_a_batch_is_a_single_runs(tmp_path):
    batch = SeedBatch.start([catch(0, 300), catch(1, 300)], [tmp_path / "b0", tmp_path / "b1"], CPU,
                            progress=False, tensorboard=False)
    batch.run()
    Trainer(catch(1, 300), tmp_path / "single", CPU, progress=False, tensorboard=False).run()

    def files(root):
        return sorted(str(p.relative_to(root)) for p in root.rglob("*"))

    assert files(tmp_path / "b1") == files(tmp_path / "single")
    assert json.loads(text(tmp_path / "b1" / "config.json")) == json.loads(text(tmp_path / "single" / "config.json"))
    state, _, _ = checkpoint.load_run_checkpoint(tmp_path / "b1")
    single, _, _ = checkpoint.load_run_checkpoint(tmp_path / "single")
    assert state.keys() == single.keys()
    for key, value in single["agent"]["online"].items():  # each seed's own weights, not the stack
        assert state["agent"]["online"][key].shape == value.shape
    # and the run resumes alone, as any run does
    resumed = Trainer.resume(tmp_path / "b1", CPU, total_frames=4 * 340, progress=False, tensorboard=False)
    assert resumed.run().steps == 340


def test_a_stopped_batch_resumes_as_a_batch_bit_for_bit(tmp_path):
    seeds = (3, 4, 5)
    configs = [catch(s, 500, checkpoint_period_frames=4 * 160) for s in seeds]
    straight = SeedBatch.start(configs, [tmp_path / f"straight{s}" for s in seeds], CPU, progress=False,
                               tensorboard=False)
    straight.run()
    dirs = [tmp_path / f"split{s}" for s in seeds]
    first = SeedBatch.start(configs, dirs, CPU, progress=False, tensorboard=False)
    first.run(until_steps=250)
    first.save_checkpoints()
    first.close()
    resumed = SeedBatch.resume(dirs, CPU, progress=False, tensorboard=False)
    assert all(t.counters.steps == 250 for t in resumed.trainers)
    resumed.run()
    for a, b in zip(straight.trainers, resumed.trainers):
        for p, q in zip(a.agent.online.parameters(), b.agent.online.parameters()):
            assert torch.equal(p, q)
        assert torch.equal(a.agent.generator.get_state(), b.agent.generator.get_state())
    for s in seeds:
        assert text(tmp_path / f"straight{s}" / "episodes.csv") == text(tmp_path / f"split{s}" / "episodes.csv")


def test_a_batch_killed_between_two_seeds_checkpoints_resumes_from_the_one_they_share(tmp_path):
    dirs = [tmp_path / "a", tmp_path / "b"]
    batch = SeedBatch.start([catch(0, 200, keep_checkpoints=1), catch(1, 200, keep_checkpoints=1)], dirs, CPU,
                            progress=False, tensorboard=False)
    batch.run(until_steps=100)
    batch.save_checkpoints()
    batch.run(until_steps=150)
    batch.stacked.unstack_optimizers()
    batch.trainers[0].save_checkpoint()  # the kill came before seed 1 saved at 150 steps
    batch.close()
    assert [p.name for p in checkpoint.complete_checkpoints(dirs[0])] == [f"{400:015d}", f"{600:015d}"]
    loaded = load_batch_checkpoints(dirs)
    assert [directory.name for _, _, directory in loaded] == [f"{400:015d}"] * 2
    resumed = SeedBatch.resume(dirs, CPU, progress=False, tensorboard=False)
    assert [t.counters.steps for t in resumed.trainers] == [100, 100]
    resumed.run()
    assert [p.name for p in checkpoint.complete_checkpoints(dirs[1])] == [f"{800:015d}"]  # pruned once all saved


def test_sigterm_stops_every_seed_with_a_checkpoint_and_says_how_to_resume_the_batch(tmp_path, capsys):
    dirs = [tmp_path / "a", tmp_path / "b"]
    batch = SeedBatch.start([catch(0, 400), catch(1, 400)], dirs, CPU, progress=False, tensorboard=False)
    lead = batch.trainers[0]
    store = lead._store

    def store_then_signal(actions, stepped):
        store(actions, stepped)
        if lead.counters.steps == 220:
            os.kill(os.getpid(), signal.SIGTERM)

    lead._store = store_then_signal
    results = batch.run()
    assert all(r.stopped_early and r.exit_code == 143 and r.steps == 220 for r in results)
    assert f"Resume the batch with: atari-dqn train --resume {dirs[0]} {dirs[1]}" in capsys.readouterr().out
    resumed = SeedBatch.resume(dirs, CPU, progress=False, tensorboard=False)
    assert [t.counters.steps for t in resumed.trainers] == [220, 220]


def test_runs_that_were_not_one_batch_are_refused_in_one_line(tmp_path):
    Trainer(catch(0, 100, checkpoint_period_frames=200), tmp_path / "a", CPU, progress=False, tensorboard=False).run()
    Trainer(catch(1, 100, learning_rate=0.01, checkpoint_period_frames=200), tmp_path / "b", CPU, progress=False,
            tensorboard=False).run()
    with pytest.raises(UserError, match="share their settings"):
        SeedBatch.resume([tmp_path / "a", tmp_path / "b"], CPU, progress=False, tensorboard=False)
    Trainer(catch(2, 90, checkpoint_period_frames=10**9), tmp_path / "c", CPU, progress=False, tensorboard=False).run()
    with pytest.raises(UserError, match="share no checkpoint"):
        load_batch_checkpoints([tmp_path / "a", tmp_path / "c"])


@pytest.mark.parametrize("text_, seeds", [("0-3", [0, 1, 2, 3]), ("0,2,5", [0, 2, 5]), ("7", [7]),
                                          ("0-2,9,1", [0, 1, 2, 9])])
def test_seed_lists_parse(text_, seeds):
    assert parse_seeds(text_) == seeds


@pytest.mark.parametrize("bad", ["", "a", "3-1", "-2", "0-"])
def test_bad_seed_lists_are_one_line(bad):
    with pytest.raises(UserError, match="--seeds"):
        parse_seeds(bad)


def cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "atari_dqn.cli", *args], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})


@pytest.mark.slow
def test_the_cli_trains_a_minatar_batch_and_every_command_reads_its_runs(tmp_path):
    pytest.importorskip("minatar", reason="the MinAtar extra (pip install atari-dqn[minatar])")
    out = tmp_path / "runs"
    done = cli("train", "--agent", "minatar-dqn", "--game", "MinAtar/Breakout", "--seeds", "0-1", "--frames", "1500",
               "--run-dir", str(out), "--no-progress", "--set", "replay_start_steps=500", "--set",
               "checkpoint_period_frames=1000")
    assert done.returncode == 0, done.stderr
    assert "2 seeds as one batch (0, 1)" in done.stdout
    dirs = [out / f"MinAtar-Breakout-minatar-dqn-seed{s}" for s in (0, 1)]
    assert all((d / "model.safetensors").is_file() for d in dirs)
    assert json.loads(text(dirs[1] / "config.json"))["seed"] == 1
    more = cli("train", "--resume", *map(str, dirs), "--frames", "2000", "--no-progress")
    assert more.returncode == 0, more.stderr
    assert "resuming 2 runs as a batch from 1,500 frames" in more.stdout
    assert more.stdout.count("done: 2,000 frames") == 2
    shown = cli("eval", str(dirs[1]), "--episodes", "1")
    assert shown.returncode == 0, shown.stderr
    report = cli("report", *map(str, dirs), "--out", str(tmp_path / "report"))
    assert report.returncode == 0, report.stderr


@pytest.mark.parametrize("args, message", [
    (["--agent", "pqn", "--game", "catch", "--seeds", "0-1"], "--seeds trains the replay agents only"),
    (["--game", "catch", "--seed", "1", "--seeds", "0-1"], "--seed and --seeds"),
    (["--game", "catch", "--seeds", "two"], "--seeds 'two'"),
])
def test_what_cannot_be_a_batch_is_refused_in_one_line(tmp_path, args, message):
    done = cli("train", *args, "--run-dir", str(tmp_path / "x"), "--frames", "1000", timeout=120)
    assert done.returncode != 0 and message in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "x").exists() or not any((tmp_path / "x").iterdir())


@pytest.mark.learning
def test_every_seed_of_a_batch_solves_catch(tmp_path):
    """test_dqn_solves_catch's bar and budget, for each seed of a batch of two (about 4 minutes)."""
    sys.path.insert(0, os.path.dirname(__file__))
    from test_train import catch_config

    configs = [catch_config(seed=s, precision="fp32") for s in (0, 1)]
    batch = SeedBatch.start(configs, [tmp_path / "a", tmp_path / "b"], CPU, progress=False, tensorboard=False)
    batch.run()
    best = CatchVectorEnv(1).best_return
    for trainer, config in zip(batch.trainers, configs):
        result = evaluate(trainer.agent.online, config, episodes=20, epsilon=0.0, seed=123)
        assert result.mean >= 0.9 * best, f"seed {config.seed}: mean return {result.mean} < 90% of {best}"
    shutil.rmtree(tmp_path, ignore_errors=True)


def test_the_memory_check_counts_every_seeds_replay_memory_and_says_how_many_fit(tmp_path, monkeypatch):
    from atari_dqn.learning import replay

    config = catch(0, replay_capacity_steps=1_000_000)
    one = replay.memory_bytes(1_000_000, 2)
    monkeypatch.setattr(replay, "available_memory_bytes", lambda: 3 * one + replay.HEADROOM_BYTES + 1)
    replay.check_memory(config, runs=3)  # three fit
    with pytest.raises(UserError, match=r"8 replay memories .* \(one per seed\) need .* 3 seeds at a time fit"):
        SeedBatch.start([catch(s, replay_capacity_steps=1_000_000) for s in range(8)],
                        [tmp_path / str(s) for s in range(8)], CPU, progress=False, tensorboard=False)
    assert not any(tmp_path.iterdir())  # refused before any run directory was written


def test_a_batch_of_one_seed_is_a_plain_run_in_the_batchs_layout(tmp_path):
    from atari_dqn import api

    results = api.train_seeds(catch(0, 120), [5], tmp_path, progress=False, tensorboard=False)
    assert len(results) == 1 and results[0].run_dir == tmp_path / "Catch-nature-seed5"
    assert json.loads(text(tmp_path / "Catch-nature-seed5" / "config.json"))["seed"] == 5
    assert (tmp_path / "Catch-nature-seed5" / "model.safetensors").is_file()


@pytest.mark.parametrize("seeds, message", [([], "one or more different seeds"), ([1, 1], "one or more different"),
                                            ("0-3", "expected a list of seeds"), ([-1], "seeds")])
def test_the_api_refuses_bad_seed_lists_in_one_line(tmp_path, seeds, message):
    from atari_dqn import api

    with pytest.raises(UserError, match=message):
        api.train_seeds(catch(0, 50), seeds, tmp_path, progress=False, tensorboard=False)
    assert not any(tmp_path.iterdir())


def test_when_one_seed_could_not_save_its_replay_memory_every_seed_refills_and_they_stay_in_step(
        tmp_path, monkeypatch, capsys):
    from atari_dqn.runs import train as train_module

    dirs = [tmp_path / "a", tmp_path / "b"]
    fits = checkpoint.replay_fits
    monkeypatch.setattr(train_module.checkpoint, "replay_fits",
                        lambda run_dir, replay: (False, "no room") if run_dir == dirs[1] else fits(run_dir, replay))
    batch = SeedBatch.start([catch(0, 400), catch(1, 400)], dirs, CPU, progress=False, tensorboard=False)
    batch.run(until_steps=250)
    batch.save_checkpoints()
    batch.close()
    resumed = SeedBatch.resume(dirs, CPU, progress=False, tensorboard=False)
    assert "so all of them refill first" in capsys.readouterr().out
    assert [t.counters.learn_start_steps for t in resumed.trainers] == [250 + 200] * 2
    assert [r.steps for r in resumed.run()] == [400, 400]


def test_a_batch_resolves_precision_auto_to_float32_and_refuses_bf16(tmp_path):
    from atari_dqn import api

    api.train_seeds(catch(0, 60, precision="auto"), [0, 1], tmp_path, progress=False, tensorboard=False)
    for seed in (0, 1):
        assert json.loads(text(tmp_path / f"Catch-nature-seed{seed}" / "config.json"))["precision"] == "fp32"
    with pytest.raises(UserError, match="bf16 inside vmap"):
        api.train_seeds(catch(0, 60, precision="bf16"), [0, 1], tmp_path / "bf16", progress=False, tensorboard=False)
