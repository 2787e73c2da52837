"""MinAtar in training: game names, the agents' settings and their refusals, the 10x10xn states
through the replay memory and the networks, the patch convolution and torch's RMSProp rule, exact
resume, and every MinAtar agent training, resuming and evaluating on a short run."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from atari_dqn.config import MINATAR_AGENTS, MINATAR_TORSOS, PRESETS, make_config
from atari_dqn.envs.ale import make_env
from atari_dqn.envs.games import display_name, normalize_game
from atari_dqn.errors import UserError
from atari_dqn.learning.agent import Agent
from atari_dqn.learning.optimizers import DeepMindRMSprop
from atari_dqn.learning.patches import conv_hwc, unfold
from atari_dqn.learning.replay import ReplayMemory, memory_bytes
from atari_dqn.runs.train import Trainer

pytest.importorskip("minatar", reason="minatar is installed by `make test` (the test extra)")


def small(agent="minatar-dqn", **overrides):
    values = dict(total_frames=1_600, replay_start_steps=300, batch_size=8, target_update_period_steps=200,
                  epsilon_decay_after_replay_start_steps=700, eval_period_frames=0, log_period_steps=200,
                  heldout_states=32, checkpoint_period_frames=10**9, replay_capacity_steps=4_000)
    values.update(overrides)
    return make_config(agent, values)


# ----------------------------------------------------------------- names and settings
@pytest.mark.parametrize("typed", ["MinAtar/Breakout", "minatar:breakout", "MinAtar/Breakout-v0", "minatar/breakout",
                                   "MinAtar-Breakout", "minatar breakout"])
def test_the_spellings_users_type_name_one_game(typed):
    assert normalize_game(typed) == "minatar/breakout"
    assert display_name("minatar/space_invaders") == "MinAtar-SpaceInvaders"
    assert normalize_game("MinAtar/SpaceInvaders") == "minatar/space_invaders"
    assert normalize_game("Breakout") == "breakout"  # the Atari game stays the Atari game


@pytest.mark.parametrize("typed, message", [
    ("MinAtar/Brekout", "closest: MinAtar/Breakout"),
    ("MinAtar/Breakout-v1", "--set minatar_minimal_actions=true"),
    ("MinAtar/Pong", "MinAtar has asterix, breakout, freeway, seaquest, space_invaders"),
])
def test_a_misspelt_minatar_game_is_one_line_with_the_closest(typed, message):
    with pytest.raises(UserError, match=message) as error:
        normalize_game(typed)
    assert "\n" not in str(error.value)


@pytest.mark.parametrize("agent, overrides, message", [
    ("nature", {"game": "minatar/breakout"}, "is a MinAtar game, and agent 'nature' is built for Atari's 84x84"),
    ("minatar-dqn", {"game": "pong"}, "pong is not a MinAtar game"),
    ("minatar-dqn", {"torso": "nature"}, "torso nature reads 84x84 frames"),
    ("minatar-dqn", {"history_frames": 4}, "history_frames=4: a MinAtar game is played with history_frames=1"),
])
def test_an_agent_of_the_other_family_is_refused_in_one_line(agent, overrides, message):
    with pytest.raises(UserError, match=message) as error:
        make_config(agent, overrides)
    assert "\n" not in str(error.value)


@pytest.mark.parametrize("component", [{"double": True}, {"dueling": True}, {"replay": "prioritized"}, {"n_step": 3},
                                       {"noisy": True, "epsilon_start": 0.0, "epsilon_end": 0.0},
                                       {"distribution": "c51"}])
def test_each_rainbow_component_is_one_set_on_revisiting_dqn(component):
    c = make_config("revisiting-dqn", component)
    assert all(getattr(c, key) == value for key, value in component.items())
    if "distribution" in component:  # the paper's support, from the preset
        assert (c.c51_atoms, c.c51_v_min, c.c51_v_max) == (51, -100.0, 100.0)
    if "replay" in component:  # Dopamine's prioritized replay
        assert (c.priority_alpha, c.priority_beta_start, c.priority_beta_end) == (0.5, 0.5, 0.5)
    assert c.warnings() == []


def test_the_minatar_dqn_preset_is_young_and_tian_s_table():
    c = make_config("minatar-dqn")
    assert (c.game, c.protocol, c.total_frames, c.action_repeat_frames, c.history_frames) == \
        ("minatar/breakout", "minatar", 5_000_000, 1, 1)
    assert (c.replay_capacity_steps, c.replay_start_steps, c.batch_size, c.update_period_steps) == (100_000, 5_000, 32, 1)
    assert c.target_update_period_updates == 1_000 and (c.gamma, c.epsilon_end) == (0.99, 0.1)
    assert c.epsilon_decay_after_replay_start_steps == 100_000
    assert (c.optimizer, c.learning_rate, c.rmsprop_squared_gradient_momentum, c.rmsprop_gradient_momentum,
            c.rmsprop_min_squared_gradient, c.rmsprop_centered, c.rmsprop_epsilon_outside) == \
        ("rmsprop", 0.00025, 0.95, 0.95, 0.01, True, True)
    assert (c.torso, c.hidden_units, c.td_loss, c.loss_reduction, c.max_episode_frames) == \
        ("minatar", 128, "huber", "mean", 0)
    r = make_config("revisiting-dqn")
    assert (r.total_frames, r.update_period_steps, r.target_update_period_steps, r.replay_start_steps) == \
        (10_000_000, 4, 1_000, 1_000)
    assert (r.optimizer, r.learning_rate, r.adam_epsilon, r.td_loss, r.torso, r.hidden_units) == \
        ("adam", 0.00025, 3.125e-4, "mse", "minatar-same", 0)
    assert (r.epsilon_end, r.epsilon_decay_after_replay_start_steps, r.eval_epsilon) == (0.01, 250_000, 0.001)


def test_the_cli_trains_a_minatar_agent_on_its_own_game_and_refuses_a_mixup_in_one_line(tmp_path, capsys):
    from atari_dqn.cli import main

    run, atari = str(tmp_path / "r"), str(tmp_path / "a")
    assert main(["train", "--agent", "minatar-dqn", "--frames", "600", "--set", "replay_start_steps=200",
                 "--set", "batch_size=8", "--run-dir", run, "--no-progress"]) == 0
    assert "training MinAtar-Breakout (minatar-dqn agent, minatar protocol) for 600 frames" in capsys.readouterr().out
    assert main(["train", "--game", "catch", "--frames", "800", "--set", "replay_start_steps=100", "--set",
                 "batch_size=8", "--run-dir", atari, "--no-progress"]) == 0
    capsys.readouterr()
    for args, message in (
            (("eval", atari, "--game", "MinAtar/Breakout"), "holds weights of Catch, not of MinAtar-Breakout"),
            (("eval", atari, "--protocol", "minatar"), "the minatar protocol is for MinAtar's games, not catch"),
            (("train", "--game", "MinAtar/Breakout", "--run-dir", str(tmp_path / "n")),
             "is a MinAtar game, and agent 'nature'"),
            (("eval", run, "--game", "pong"), "holds weights of MinAtar-Breakout, not of Pong"),
            (("eval", run, "--protocol", "nature"), "is played under the minatar protocol, not nature")):
        assert main(list(args)) != 0, args
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (args, err)


# ----------------------------------------------------------------- states in the memory and the network
def test_the_memory_holds_each_state_once_and_gives_back_the_env_s_states_across_wrap_around_and_episode_ends():
    """Real Breakout states through a small memory (it wraps around several times): every sampled
    state and next state is the one the env gave at that step, from the same episode."""
    k = 2
    env = make_env(make_config("minatar-dqn"), k)
    memory = ReplayMemory(300, k, (4, 10, 10), history=1, gamma=0.99, n_step=1, seed=0)
    assert memory.frames.shape == (k, 150, 4, 10, 10) and memory.frames.nbytes == 300 * 400
    assert memory_bytes(300, k, (4, 10, 10)) == 300 * (400 + 8) + k * 8  # 400 bytes a state, uint8 0/1
    rng = np.random.default_rng(0)
    written = [[] for _ in range(k)]  # per stream: (state, episode) of every frame written, in order
    obs, _ = env.reset(np.array([11, 12]))
    episode = np.zeros(k, dtype=int)
    memory.add_first(np.arange(k), obs)
    for s in range(k):
        written[s].append((obs[s, 0].copy(), 0))
    ends = 0
    for _ in range(1_000):
        actions = rng.integers(0, 6, k)
        obs, reward, terminated, truncated, _ = env.step(actions)
        done = terminated | truncated
        memory.add_step(np.arange(k), actions, reward, terminated, done, obs[:, -1])
        for s in range(k):
            written[s].append((obs[s, 0].copy(), episode[s]))
        if done.any():
            ends += int(done.sum())
            episode[done] += 1
            obs, _ = env.reset(np.array([100 + int(e) for e in episode[done]]), mask=done)
            memory.add_first(np.flatnonzero(done), obs[done])
            for s in np.flatnonzero(done):
                written[s].append((obs[s, 0].copy(), episode[s]))
    assert ends >= 10 and memory.written.min() > 3 * memory.slots_per_stream
    batch = memory.sample(256)
    for i in range(256):
        s, slot = int(batch.streams[i]), int(batch.slots[i])
        last = int(memory.written[s]) - 1
        position = last - (last - slot) % memory.slots_per_stream
        state, ep = written[s][position]
        next_state, next_ep = written[s][position + 1]
        assert np.array_equal(batch.states[i, 0], state) and np.array_equal(batch.next_states[i, 0], next_state)
        assert ep == next_ep  # never a state of the next episode


@pytest.mark.parametrize("torso", MINATAR_TORSOS)
@pytest.mark.parametrize("agent", list(PRESETS))
def test_every_agent_learns_on_every_minatar_torso(agent, torso):
    """The value heads, dueling, noisy layers and the samplers on the small torsos, unchanged."""
    config = make_config(agent, {"game": "minatar/seaquest", "protocol": "minatar", "torso": torso,
                                 "history_frames": 1, "action_repeat_frames": 1, "batch_size": 8,
                                 "replay_start_steps": 8, "precision": "fp32", "num_envs": 1})
    a = Agent(6, config, torch.device("cpu"))
    rng = np.random.default_rng(0)
    states = (rng.random((8, 1, 10, 10, 10)) < 0.1).astype(np.uint8)
    from atari_dqn.learning.replay import Batch

    batch = Batch(states=states, actions=rng.integers(0, 6, 8), returns=rng.random(8).astype(np.float32),
                  discounts=np.full(8, 0.99, np.float32), next_states=states[::-1].copy(),
                  streams=np.zeros(8, np.int64), slots=np.arange(8), weights=None if config.replay == "uniform"
                  else np.ones(8, np.float32))
    before = [p.detach().clone() for p in a.online.parameters()]
    learned = a.learn(batch)
    assert torch.isfinite(learned.loss) and learned.priorities.shape == (8,)
    assert any(not torch.equal(p, q) for p, q in zip(before, a.online.parameters()))
    assert a.act(states[:3], 0.0).shape == (3,)
    features = a.online.torso.out_features
    assert features == (1_024 if torso == "minatar" else 1_600)


def test_the_patch_convolution_is_torch_s_convolution_position_major():
    rng = np.random.default_rng(0)
    for channels, padding in ((4, 0), (10, 1), (7, 0)):
        x = torch.from_numpy((rng.random((5, channels, 10, 10)) < 0.3).astype(np.uint8))
        weight = torch.randn(16, channels, 3, 3, requires_grad=True)
        bias = torch.randn(16, requires_grad=True)
        fast = conv_hwc(x, weight, bias, padding, 1.0)  # the gathered patches, one matrix product
        (fast ** 2).sum().backward()
        fast_grad = weight.grad.clone()
        weight.grad = None
        reference = torch.nn.functional.conv2d(x.float(), weight, bias, padding=padding)
        reference = reference.permute(0, 2, 3, 1).reshape(5, -1)
        (reference ** 2).sum().backward()
        assert torch.allclose(fast, reference, atol=1e-5) and torch.allclose(fast_grad, weight.grad, atol=1e-4)
    patches = unfold(np.arange(9, dtype=np.uint8).reshape(1, 1, 3, 3), 3, 1)
    assert patches.shape == (9, 9) and patches[0].tolist() == [0, 0, 0, 0, 0, 1, 0, 3, 4]  # zeros in the padding


@pytest.mark.parametrize("fused", [True, False])
def test_epsilon_outside_is_torch_s_centred_rmsprop(fused):
    torch.manual_seed(0)
    ours = [torch.randn(128, 64), torch.randn(64)]
    theirs = [p.clone() for p in ours]
    ours = [torch.nn.Parameter(p) for p in ours]
    theirs = [torch.nn.Parameter(p) for p in theirs]
    a = DeepMindRMSprop(ours, lr=0.00025, gradient_momentum=0.95, squared_gradient_momentum=0.95,
                        min_squared_gradient=0.01, centered=True, epsilon_outside=True, fused=fused)
    b = torch.optim.RMSprop(theirs, lr=0.00025, alpha=0.95, eps=0.01, centered=True)
    inside = DeepMindRMSprop([torch.nn.Parameter(p.detach().clone()) for p in ours], lr=0.00025, fused=fused)
    for step in range(20):
        grads = [torch.randn_like(p) for p in ours]
        for params, optimizer in ((ours, a), (theirs, b), (inside.param_groups[0]["params"], inside)):
            for p, g in zip(params, grads):
                p.grad = g.clone()
            optimizer.step()
    for p, q in zip(ours, theirs):
        assert torch.allclose(p, q, rtol=0, atol=1e-6)
    assert not torch.allclose(inside.param_groups[0]["params"][0], theirs[0], rtol=0, atol=1e-6)


# ----------------------------------------------------------------- runs
def rows(path):
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k != "frames_per_s"} for r in csv.DictReader(f)]


def test_a_stopped_and_resumed_minatar_run_equals_an_uninterrupted_one_bit_for_bit(tmp_path, cpu):
    config = small("minatar-dqn", num_envs=2, update_period_steps=2)
    straight = Trainer(config, tmp_path / "straight", cpu, progress=False, tensorboard=False)
    straight.run()
    first = Trainer(config, tmp_path / "split", cpu, progress=False, tensorboard=False)
    first.run(until_steps=850)
    first.save_checkpoint()
    first.metrics.close()
    first.env.close()
    resumed = Trainer.resume(tmp_path / "split", cpu, progress=False, tensorboard=False)
    assert resumed.counters.steps == 850
    resumed.run()
    for x, y in zip(straight.agent.online.state_dict().values(), resumed.agent.online.state_dict().values()):
        assert torch.equal(x, y)
    for name in ("frames", "actions", "rewards", "terminal", "valid", "final", "written"):
        assert np.array_equal(getattr(straight.replay, name), getattr(resumed.replay, name)), name
    assert np.array_equal(straight.obs, resumed.obs)
    for name in ("episodes.csv", "train.csv"):
        assert rows(tmp_path / "split" / name) == rows(tmp_path / "straight" / name)
    assert len(rows(tmp_path / "split" / "episodes.csv")) > 20


@pytest.mark.parametrize("agent", MINATAR_AGENTS)
def test_every_minatar_agent_trains_resumes_and_evaluates(tmp_path, cpu, agent):
    from atari_dqn import api
    from atari_dqn.runs.start import loop_class

    rollouts = dict(num_envs=4, pqn_rollout_steps=16, pqn_minibatches=2) if agent == "pqn-minatar" else {}
    config = small(agent, total_frames=700, replay_start_steps=200, **rollouts)
    loop = loop_class(config)  # PQN's agent trains in its rollout loop
    loop(config, tmp_path / "run", cpu, progress=False, tensorboard=False).run()
    resumed = loop.resume(tmp_path / "run", cpu, total_frames=900, progress=False, tensorboard=False)
    resumed.run()
    assert resumed.counters.steps == config.replace(total_frames=900).run_steps and resumed.counters.updates > 0
    policy = api.load_policy(tmp_path / "run")
    result = api.evaluate(policy, episodes=2)
    assert len(result.scores) == 2 and all(np.isfinite(result.scores))
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["protocol"]["name"] == "minatar"


@pytest.mark.learning
def test_minatar_dqn_learns_breakout(tmp_path, cpu):
    """Young & Tian's DQN on MinAtar Breakout: the mean of the last 100 training episodes at 100K
    frames (2% of the paper's run) is well above random play's 0.49. Measured here: seed 0 reaches
    3.4 at 100K frames (5.1 at 150K, 6.1 at 200K; the published curve levels off near 10 by 1M)."""
    config = make_config("minatar-dqn", {"total_frames": 100_000, "eval_period_frames": 0,
                                         "checkpoint_period_frames": 10**9})
    Trainer(config, tmp_path / "run", cpu, progress=False, tensorboard=False).run()
    with open(tmp_path / "run" / "episodes.csv", newline="") as f:
        scores = [float(r["score"]) for r in csv.DictReader(f)][-100:]
    assert len(scores) == 100 and np.mean(scores) >= 1.5, np.mean(scores)


def test_plot_and_report_set_minatar_runs_against_the_published_returns(tmp_path, cpu):
    from atari_dqn.runs.rundata import load_run
    from atari_dqn.views.report import write_report

    for seed in (0, 1):
        Trainer(small("minatar-dqn", total_frames=700, replay_start_steps=200, seed=seed), tmp_path / f"s{seed}", cpu,
                progress=False, tensorboard=False).run()
    runs = [load_run(tmp_path / f"s{seed}") for seed in (0, 1)]
    page = write_report(runs, tmp_path / "report", warn=lambda message: None).read_text()
    returns = []
    for run in runs:
        scores = run.episodes["score"][-100:]
        returns.append(float(np.mean(scores)))
    mean, error = np.mean(returns), np.std(returns, ddof=1) / np.sqrt(2)
    assert "MinAtar: run against paper" in page and "≈10" in page and "Training return against the paper" in page
    assert f"{mean:.2f} ± {error:.2f}" in page  # the seeds' mean and standard error, per game and agent
    # a finished run set shorter than the paper's is not called unfinished
    assert page.count("(the run ended at 700 frames, short of the paper&#x27;s 5,000,000)") == 2, page
    assert "has not reached" not in page
    Trainer(small("minatar-dqn", total_frames=1_000, replay_start_steps=200), tmp_path / "cut", cpu,
            progress=False, tensorboard=False).run(until_steps=700)
    cut = write_report([load_run(tmp_path / "cut")], tmp_path / "cut-report", warn=lambda message: None).read_text()
    assert "(the run has not reached its 1,000 frames yet; the paper&#x27;s run is 5,000,000)" in cut
    assert "human-normalized" not in page.split("MinAtar: run against paper")[1].split("</table>")[0]
    # a run that trained the paper's 5M frames is read there, though its last episode ended before them
    shutil.copytree(tmp_path / "s0", tmp_path / "full")
    summary = json.loads((tmp_path / "full" / "summary.json").read_text())
    (tmp_path / "full" / "summary.json").write_text(json.dumps({**summary, "frames": 5_000_000}))
    full = write_report([load_run(tmp_path / "full")], tmp_path / "full-report", warn=lambda m: None).read_text()
    assert "training episodes by 5,000,000 frames</td>" in full and "has not reached" not in full
    curves = json.loads((tmp_path / "report" / "curves" / "MinAtar-Breakout-curves.json").read_text())
    assert curves["references"] == {"Young & Tian 2019 DQN at 5M frames": 10.0,
                                    "Young & Tian 2019 DQN without replay at 5M frames": 4.2,
                                    "uniform random actions": 0.49}


def test_eval_compares_with_the_published_training_return_and_says_it_is_one():
    from atari_dqn.envs.scores import comparison, comparison_lines

    c = comparison(3.0, "minatar/freeway")
    assert (c["random"], c["published"]["value"], c["published"]["seeds"]) == (0.15, 50.0, 30)
    lines = comparison_lines(3.0, "minatar/freeway")
    assert lines[0] == "MinAtar-Freeway: mean score 3.0" and "training return" in lines[-1]


def test_td_loss_mse_is_the_squared_td_error_and_huber_the_default():
    from atari_dqn.learning.values import make_value

    predicted, targets = torch.tensor([[0.0], [1.0], [5.0]]), torch.tensor([[0.5], [-2.0], [5.0]])
    mse = make_value(make_config("revisiting-dqn")).loss(predicted, targets)
    huber = make_value(make_config("minatar-dqn")).loss(predicted, targets)
    assert mse.tolist() == [0.25, 9.0, 0.0]  # (y - Q)^2, Dopamine's mse_loss (no 1/2)
    assert huber.tolist() == [0.125, 2.5, 0.0]


def test_a_minatar_sweep_plans_the_five_games_with_minatar_dqn_by_default(tmp_path):
    from atari_dqn.sweep import driver as sweep

    games = sweep.suite_games("minatar")
    assert games == ["minatar/asterix", "minatar/breakout", "minatar/freeway", "minatar/seaquest",
                     "minatar/space_invaders"]
    assert sweep.default_agents("minatar") == "minatar-dqn" and sweep.default_agents(None) == "nature"
    specs = sweep.plan(tmp_path, games, ["minatar-dqn", "revisiting-dqn"], [0, 1])
    assert len(specs) == 20 and specs[0].run_dir == "minatar-asterix-minatar-dqn-seed0"
    assert all("/" not in spec.run_dir and spec.inside(tmp_path).run_dir.startswith(str(tmp_path)) for spec in specs)
    with pytest.raises(UserError, match="is not a MinAtar game"):
        sweep.plan(tmp_path, ["pong"], ["minatar-dqn"], [0])


def test_a_minatar_run_killed_with_sigkill_resumes_from_its_last_checkpoint(tmp_path, cli_env):
    import signal
    import time

    from atari_dqn.runs.checkpoint import load_run_checkpoint

    run = tmp_path / "run"
    base = [sys.executable, "-m", "atari_dqn.cli", "train"]
    settings = ["--set", "replay_start_steps=300", "--set", "batch_size=8", "--set", "checkpoint_period_frames=500",
                "--set", "log_period_steps=250", "--no-progress"]
    env = {**cli_env, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([*base, "--agent", "minatar-dqn", "--frames", "2500", "--run-dir", str(run), *settings],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.monotonic() + 240
    while not (run / "checkpoints").exists() or len(list((run / "checkpoints").iterdir())) < 2:
        assert proc.poll() is None, proc.communicate()[1]
        assert time.monotonic() < deadline, "no second checkpoint"
        time.sleep(0.05)
    time.sleep(0.3)  # anywhere: mid-step, mid-update, mid-save
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    state, replay_file, directory = load_run_checkpoint(run)  # a complete checkpoint, its replay memory with it
    assert state["counters"]["steps"] == int(directory.name) >= 1_000 and replay_file is not None
    resumed = subprocess.run([*base, "--resume", str(run), "--no-progress"], capture_output=True, text=True,
                             env=env, timeout=300)
    assert resumed.returncode == 0 and "Traceback" not in resumed.stderr, resumed.stderr
    assert f"resuming {run} from {int(directory.name):,} frames" in resumed.stdout
    frames = [int(r["frames"]) for r in rows(run / "train.csv")]
    assert frames == sorted(set(frames)) and frames[-1] == 2_500
