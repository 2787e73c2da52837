"""PQN (Gallici et al. 2024): the Q(lambda) targets, the rollout loop's invariants, LayerNorm, RAdam,
learning Catch, exact resume on a real ROM, and its runs in eval, inspect and report."""

from __future__ import annotations

import copy
import csv

import numpy as np
import pytest
import torch

from atari_dqn.config import make_config
from atari_dqn.envs.toy import CatchVectorEnv
from atari_dqn.errors import UserError
from atari_dqn.learning.networks import ConvNorm, build_network
from atari_dqn.learning.pqn import PQNLearner, learning_rate_at, q_lambda_targets
from atari_dqn.runs.evaluate import evaluate
from atari_dqn.runs.rollouts import RolloutTrainer

CPU = torch.device("cpu")


# --------------------------------------------------------------------------- Q(lambda)
def reference_targets(rewards, terminals, ends, next_q, gamma, lam):
    """The formula of Gallici et al. written out as plainly as possible, one env at a time: the
    lambda-return that follows an episode only while it goes on, bootstrapping from the state after
    each step, cut at every terminal; an episode that ends by truncation bootstraps from its own final
    state and the next episode's steps never reach back across the reset."""
    steps, envs = rewards.shape
    out = np.zeros((steps, envs))
    for k in range(envs):
        for t in range(steps):
            # G_t^lambda = sum over n of (1-lambda) lambda^(n-1) G_t^(n), truncated where the episode or
            # the rollout ends (the remaining weight goes to the longest return available)
            returns = []  # the n-step returns G_t^(n), n = 1, 2, ...
            discounted, scale = 0.0, 1.0
            for u in range(t, steps):
                discounted += scale * rewards[u, k]
                if terminals[u, k]:
                    returns.append(discounted)
                    break
                scale *= gamma
                returns.append(discounted + scale * next_q[u, k])
                if ends[u, k]:
                    break
            value, weight = 0.0, 1.0
            for g in returns[:-1]:
                value += weight * (1 - lam) * g
                weight *= lam
            out[t, k] = value + weight * returns[-1]
    return out


def random_rollout(rng, steps=12, envs=5):
    rewards = rng.normal(size=(steps, envs))
    terminals = rng.random((steps, envs)) < 0.15  # terminals, and lost lives under the pqn protocol
    truncated = (rng.random((steps, envs)) < 0.1) & ~terminals
    lives_lost = (rng.random((steps, envs)) < 0.1) & ~terminals & ~truncated  # a terminal that is no episode end
    ends = terminals | truncated
    terminals = terminals | lives_lost
    truncated[-1, 0] = True  # a truncation at the rollout's last step, and one inside it
    terminals[-1, 0] = ends[-1, 0] = True
    terminals[-1, 0] = False
    truncated[3, 1], terminals[3, 1], ends[3, 1] = True, False, True
    return rewards, terminals, ends, rng.normal(size=(steps, envs))


def targets_of(rewards, terminals, ends, next_q, gamma, lam):
    t = torch.as_tensor
    return q_lambda_targets(t(rewards), t(terminals), t(ends), t(next_q), gamma, lam).numpy()


@pytest.mark.parametrize("lam", [0.0, 0.3, 0.65, 1.0])
def test_q_lambda_targets_match_the_formula_with_terminals_lives_and_truncations(lam):
    rng = np.random.default_rng(int(lam * 100))
    for _ in range(5):
        rollout = random_rollout(rng)
        np.testing.assert_allclose(targets_of(*rollout, 0.97, lam), reference_targets(*rollout, 0.97, lam),
                                   rtol=1e-12, atol=1e-12)


def test_lambda_zero_gives_one_step_targets_and_one_the_monte_carlo_return():
    rng = np.random.default_rng(5)
    rewards, terminals, ends, next_q = random_rollout(rng)
    gamma = 0.9
    one_step = rewards + gamma * (1 - terminals) * next_q
    np.testing.assert_allclose(targets_of(rewards, terminals, ends, next_q, gamma, 0.0), one_step, rtol=1e-12)
    # lambda 1 inside an episode that reaches its terminal in the rollout: the discounted sum of its
    # rewards, with no bootstrap at all
    rewards = np.array([[1.0], [2.0], [3.0], [4.0]])
    terminals = np.array([[False], [False], [True], [False]])
    ends = terminals.copy()
    next_q = np.full((4, 1), 100.0)
    g = targets_of(rewards, terminals, ends, next_q, gamma, 1.0)
    assert g[0, 0] == pytest.approx(1 + gamma * 2 + gamma**2 * 3)
    assert g[2, 0] == pytest.approx(3.0)
    assert g[3, 0] == pytest.approx(4 + gamma * 100)  # the rollout's last step bootstraps from s_T


def test_a_truncation_bootstraps_and_never_leaks_the_next_episode():
    gamma, lam = 0.9, 0.5
    rewards = np.array([[1.0], [5.0]])
    next_q = np.array([[7.0], [11.0]])  # step 0's next state is the truncated episode's final state
    ends = np.array([[True], [False]])
    terminals = np.zeros((2, 1), dtype=bool)
    g = targets_of(rewards, terminals, ends, next_q, gamma, lam)
    assert g[0, 0] == pytest.approx(1 + gamma * 7)  # no lambda-term from the next episode's 5 + 0.9 * 11
    # the same step as a terminal: no bootstrap at all (CleanRL #494 let G_{t+1} through here)
    g = targets_of(rewards, np.array([[True], [False]]), ends, next_q, gamma, lam)
    assert g[0, 0] == pytest.approx(1.0)


def test_the_learning_rate_schedules():
    config = make_config("pqn-minatar")
    assert learning_rate_at(config, 0, 100) == pytest.approx(5e-4)
    assert learning_rate_at(config, 50, 100) == pytest.approx(2.5e-4)
    assert learning_rate_at(config, 100, 100) == 0.0
    assert learning_rate_at(make_config("pqn"), 99, 100) == pytest.approx(2.5e-4)


# --------------------------------------------------------------------------- settings
def test_pqn_presets_are_the_published_settings():
    c = make_config("pqn")
    assert (c.algorithm, c.num_envs, c.pqn_rollout_steps, c.pqn_epochs, c.pqn_minibatches) == ("pqn", 128, 32, 2, 32)
    assert c.pqn_minibatch_size == 128 and c.q_lambda == 0.65 and c.gamma == 0.99
    assert (c.optimizer, c.learning_rate, c.max_grad_norm, c.layer_norm) == ("radam", 2.5e-4, 10.0, "channels")
    assert (c.epsilon_end, c.epsilon_decay_fraction, c.total_frames) == (0.001, 0.1, 200_000_000)
    assert (c.protocol, c.fire_reset, c.noop_max_steps, c.max_episode_frames) == ("pqn", True, 30, 108_000)
    m = make_config("pqn-minatar")
    assert (m.learning_rate, m.learning_rate_schedule, m.epsilon_end, m.torso, m.hidden_units) == \
        (5e-4, "linear", 0.05, "minatar-same", 128)


def test_pqn_epsilon_decays_over_a_tenth_of_the_run_from_step_zero():
    from atari_dqn.learning.schedules import training_epsilon

    c = make_config("pqn", {"total_frames": 40_960_000})  # 2,500 rollouts, 10,240,000 agent steps
    assert c.run_steps == 10_240_000
    assert training_epsilon(c, 0) == 1.0
    assert training_epsilon(c, 512_000) == pytest.approx(0.5005)
    assert training_epsilon(c, 1_024_000) == pytest.approx(0.001)
    assert training_epsilon(c, 1_000_000) > 0.001


@pytest.mark.parametrize("change, words", [
    ({"double": True}, "double"), ({"replay": "prioritized"}, "replay"), ({"n_step": 3}, "n_step"),
    ({"distribution": "c51"}, "distribution"), ({"munchausen": True}, "munchausen"), ({"noisy": True}, "noisy"),
    ({"pqn_minibatches": 7}, "equal minibatches"),
])
def test_pqn_refuses_what_lives_in_a_replay_memory_or_a_target_network(change, words):
    with pytest.raises(UserError, match=words):
        make_config("pqn", change)


def test_a_learning_rate_schedule_is_refused_on_the_dqn_loop():
    with pytest.raises(UserError, match="pqn loop"):
        make_config("nature", {"learning_rate_schedule": "linear"})


# --------------------------------------------------------------------------- LayerNorm and RAdam
def test_layer_norm_normalizes_the_channels_at_each_position_or_the_whole_map():
    x = torch.randn(3, 8, 5, 5) * 4 + 2
    by_channel = ConvNorm("channels", 8, 5, 5)(x)
    assert torch.allclose(by_channel.mean(dim=1), torch.zeros(3, 5, 5), atol=1e-5)
    assert torch.allclose(by_channel.var(dim=1, unbiased=False), torch.ones(3, 5, 5), atol=1e-3)
    whole = ConvNorm("chw", 8, 5, 5)(x)
    assert torch.allclose(whole.mean(dim=(1, 2, 3)), torch.zeros(3), atol=1e-5)
    assert not torch.allclose(whole.mean(dim=1), torch.zeros(3, 5, 5), atol=1e-2)
    # channels-last memory (the CPU's layout for convolutions) gives the same numbers
    last = ConvNorm("channels", 8, 5, 5)(x.contiguous(memory_format=torch.channels_last))
    assert torch.allclose(last, by_channel)


def test_layer_norm_adds_a_scale_and_an_offset_per_normalized_element():
    def count(**change):
        return sum(p.numel() for p in build_network(make_config("nature", change), 6).parameters())

    plain = count()
    assert count(layer_norm="channels") - plain == 2 * (32 + 64 + 64) + 2 * 512
    assert count(layer_norm="chw") - plain == 2 * (32 * 20 * 20 + 64 * 9 * 9 + 64 * 7 * 7) + 2 * 512
    config = make_config("pqn")
    network = build_network(config, 6)
    hidden = network.head.hidden_layer
    assert isinstance(hidden[1], torch.nn.LayerNorm) and hidden[1].normalized_shape == (512,)


@pytest.mark.parametrize("mode", ["channels", "chw"])
@pytest.mark.parametrize("torso", ["minatar", "minatar-same"])
def test_the_minatar_torsos_layer_norm_equals_the_plain_convolution_s(mode, torso):
    """The patch-product convolution (position-major features) normalizes as Conv2d + ConvNorm would."""
    config = make_config("minatar-dqn", {"torso": torso, "layer_norm": mode})
    network = build_network(config, 6)
    with torch.no_grad():
        for p in network.parameters():
            p.uniform_(-1, 1)
    torso_module = network.torso
    x = (torch.rand(4, 1, *config.frame_shape) < 0.3).to(torch.uint8)
    conv, norm = torso_module.convs[0], torso_module.convs[1]
    expected = torch.relu(norm(conv(x.reshape(4, *torso_module.input_shape).float())))  # (B, C, H, W)
    got = torso_module(x).view(4, expected.shape[2], expected.shape[3], expected.shape[1]).permute(0, 3, 1, 2)
    assert torch.allclose(got, expected, atol=1e-5)


def small_catch(**change):
    values = dict(game="catch", protocol="nature", fire_reset=False, num_envs=16, pqn_rollout_steps=8,
                  pqn_minibatches=2, pqn_epochs=4, total_frames=4 * 16 * 8 * 4, eval_period_frames=0,
                  log_period_steps=128, heldout_states=32, checkpoint_period_frames=10**9, precision="fp32")
    values.update(change)
    return make_config("pqn", values)


def test_radam_state_round_trips_through_the_learners_state():
    config = small_catch()
    a = PQNLearner(3, config, CPU)
    states = torch.randint(0, 255, (8, 4, 84, 84), dtype=torch.uint8)
    actions, targets = torch.randint(0, 3, (8,)), torch.randn(8)
    for _ in range(3):
        a.learn(states, actions, targets, 1e-3)
    b = PQNLearner(3, config.replace(seed=9), CPU)
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    assert isinstance(b.optimizer, torch.optim.RAdam)
    assert int(b.optimizer.state[next(iter(b.online.parameters()))]["step"]) == 3
    a.learn(states, actions, targets, 1e-3)
    b.learn(states, actions, targets, 1e-3)
    for p, q in zip(a.online.parameters(), b.online.parameters()):
        assert torch.equal(p, q)
    assert np.array_equal(a.epoch_minibatches(16), b.epoch_minibatches(16))


# --------------------------------------------------------------------------- the loop
def test_every_transition_is_used_once_per_epoch_with_targets_fixed_across_epochs(tmp_path):
    config = small_catch(total_frames=4 * 16 * 8 * 2)
    trainer = RolloutTrainer(config, tmp_path, CPU, progress=False, tensorboard=False)
    splits, seen = [], []
    split, learn = trainer.agent.epoch_minibatches, trainer.agent.learn

    def recording_split(transitions):
        picks = split(transitions)
        splits.append(np.concatenate(picks))
        return picks

    def recording_learn(states, actions, targets, lr):
        seen.append((states.clone(), actions.clone(), targets.clone()))
        return learn(states, actions, targets, lr)

    trainer.agent.epoch_minibatches, trainer.agent.learn = recording_split, recording_learn
    trainer._collect()
    trainer._learn()
    assert len(splits) == config.pqn_epochs and len(seen) == config.pqn_epochs * config.pqn_minibatches
    for order in splits:
        assert sorted(order) == list(range(16 * 8))  # each transition exactly once per epoch
    assert not np.array_equal(splits[0], splits[1])
    # the same transition gets the same target in every epoch, though the network changed in between
    per_epoch = config.pqn_minibatches
    first = {int(i): float(g) for i, g in zip(splits[0], torch.cat([s[2] for s in seen[:per_epoch]]))}
    for epoch in range(1, config.pqn_epochs):
        targets = torch.cat([s[2] for s in seen[epoch * per_epoch:(epoch + 1) * per_epoch]])
        assert all(first[int(i)] == float(g) for i, g in zip(splits[epoch], targets))
    trainer.env.close()
    trainer.metrics.close()


def test_a_time_limit_bootstraps_from_the_episodes_final_state(tmp_path):
    """With 10-step episodes every env truncates inside a 16-step rollout: the next state's value of
    that step is max Q of the final state, not of the next episode's first state."""
    config = make_config("pqn", dict(game="demon_attack", num_envs=2, pqn_rollout_steps=16, pqn_minibatches=2,
                                     total_frames=4 * 2 * 16, max_episode_frames=40, noop_max_steps=0,
                                     eval_period_frames=0, heldout_states=8, checkpoint_period_frames=10**9))
    trainer = RolloutTrainer(config, tmp_path, CPU, progress=False, tensorboard=False)
    finals = []
    max_q = trainer.agent.max_q
    trainer.agent.max_q = lambda obs: (finals.append(obs.copy()), max_q(obs))[1]
    trainer._collect()
    r = trainer.rollout
    truncations = np.argwhere(r.ends & ~r.terminals)
    assert len(truncations) >= 2  # each env's episode hit the limit
    network = trainer.agent.online
    final_values = [max_q(obs) for obs in finals[:-1]]  # the last call values s_T
    flat = torch.cat(final_values)
    for (t, k), value in zip(truncations, flat):
        assert float(r.next_max_q[t, k]) == pytest.approx(float(value))
        if t + 1 < len(r.ends):  # and differs from the next episode's first state's value
            assert float(r.next_max_q[t, k]) != pytest.approx(float(r.acted_max_q[t + 1, k]))
    with torch.no_grad():
        assert float(r.next_max_q[-1, 0]) == pytest.approx(float(network(torch.as_tensor(trainer.obs)).max(1).values[0])) \
            or bool(r.ends[-1, 0])
    trainer.env.close()
    trainer.metrics.close()


@pytest.mark.slow
def test_pqn_solves_catch(tmp_path):
    """The bar of test_dqn_solves_catch: 90% of the best return, greedy, over 20 episodes, with
    LayerNorm on. About 3,000 updates (8 epochs of each 128-step rollout, 12,288 agent steps; about
    2.5 minutes on one thread), with the learning rate annealed to 0 as CleanRL's PQN anneals it. At
    a constant rate the greedy policy still wavered at the end (4.5 and 3.9 of 5 for seeds 0 and 1,
    4.3 for seed 1 at twice the length); annealed, seeds 0-4 reached 5.0, 4.8, 4.9, 5.0 and 4.9.
    purejaxql's 2 epochs (and 4: -2.0 and 0.2 for seeds 0 and 3) left Catch unsolved at this length."""
    config = small_catch(total_frames=4 * 12_288, pqn_epochs=8, pqn_minibatches=4, learning_rate=0.001,
                         epsilon_end=0.05, epsilon_decay_fraction=0.5, learning_rate_schedule="linear")
    trainer = RolloutTrainer(config, tmp_path, CPU, progress=False, tensorboard=False)
    trainer.run()
    result = evaluate(trainer.agent.online, config, episodes=20, epsilon=0.0, seed=123)
    best = CatchVectorEnv(1).best_return
    assert result.mean >= 0.9 * best, f"mean return {result.mean} < 90% of {best}"


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_pqn_resumes_bit_for_bit_on_a_real_rom(tmp_path):
    values = dict(game="pong", num_envs=4, pqn_rollout_steps=8, pqn_minibatches=2, total_frames=4 * 4 * 8 * 6,
                  eval_period_frames=0, log_period_steps=64, heldout_states=16, checkpoint_period_frames=10**9,
                  learning_rate_schedule="linear")
    config = make_config("pqn", values)
    straight = RolloutTrainer(config, tmp_path / "straight", CPU, progress=False, tensorboard=False)
    straight.run()
    first = RolloutTrainer(config, tmp_path / "split", CPU, progress=False, tensorboard=False)
    first.run(until_steps=4 * 8 * 3)
    first.save_checkpoint()
    first.metrics.close()
    first.env.close()
    resumed = RolloutTrainer.resume(tmp_path / "split", CPU, progress=False, tensorboard=False)
    assert resumed.counters.steps == 4 * 8 * 3
    resumed.run()
    for p, q in zip(straight.agent.online.state_dict().values(), resumed.agent.online.state_dict().values()):
        assert torch.equal(p, q)
    for name in ("train.csv", "episodes.csv"):
        a, b = rows(tmp_path / "straight" / name), rows(tmp_path / "split" / name)
        assert [r for r in a] == [r for r in b] or name == "train.csv" and \
            [{k: v for k, v in r.items() if k != "frames_per_s"} for r in a] == \
            [{k: v for k, v in r.items() if k != "frames_per_s"} for r in b]


def test_sigterm_stops_at_the_end_of_the_rollout_with_a_checkpoint_and_the_run_resumes(tmp_path):
    import os
    import signal

    from atari_dqn import api

    config = small_catch(total_frames=4 * 16 * 8 * 4)
    trainer = RolloutTrainer(config, tmp_path, CPU, progress=False, tensorboard=False)
    collect = trainer._collect

    def collect_then_signal():
        collect()
        if trainer.counters.steps == 16 * 8:  # during the first rollout's update
            os.kill(os.getpid(), signal.SIGTERM)

    trainer._collect = collect_then_signal
    result = trainer.run()
    assert result.stopped_early and result.stop_signal == "SIGTERM" and result.exit_code == 143
    assert result.steps == 16 * 8 and result.updates == config.pqn_epochs * config.pqn_minibatches
    assert (tmp_path / "checkpoints" / f"{4 * 16 * 8:015d}" / "state.pt").is_file()
    resumed = api.resume(tmp_path, device="cpu", progress=False, tensorboard=False)
    assert not resumed.stopped_early and resumed.steps == 4 * 16 * 8


def test_the_cli_trains_pqn_and_eval_plot_inspect_and_report_read_its_run(tmp_path, capsys):
    from atari_dqn.cli import main

    run = tmp_path / "pong"
    assert main(["train", "--agent", "pqn", "--game", "Pong", "--frames", "1000", "--set", "num_envs=4",
                 "--set", "pqn_rollout_steps=16", "--set", "pqn_minibatches=2", "--set", "heldout_states=16",
                 "--set", "log_period_steps=64", "--run-dir", str(run), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert ("training Pong (pqn agent, pqn protocol) for 1,024 frames (--frames 1,000 rounded up to whole "
            "rollouts of the 4 envs together, 256 frames each)") in out
    assert "rollouts of 16 steps, 2 epochs x 2 minibatches of 32" in out
    train_rows = rows(run / "train.csv")
    assert len(train_rows) == 4 and all(np.isfinite(float(r[key])) for r in train_rows
                                        for key in ("loss", "mean_q", "heldout_max_q"))
    assert main(["eval", str(run), "--episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "Pong: mean score" in out and "CleanRL PQN at 10M agent steps: 20.49 ± 0.11 (3 seeds" in out
    assert main(["plot", str(run), "--out", str(tmp_path / "plots")]) == 0
    import json

    curves = json.loads((tmp_path / "plots" / "Pong-curves.json").read_text())
    assert [p["score"] for p in curves["pqn_published"]] == [18.0, 20.49]  # CleanRL's points, for a PQN run
    assert main(["inspect", str(run), "--out", str(tmp_path / "inspect"), "--no-video"]) == 0
    assert (tmp_path / "inspect" / "inspect.json").is_file()
    assert main(["report", str(run), "--out", str(tmp_path / "report")]) == 0
    page = (tmp_path / "report" / "index.html").read_text()
    assert "pqn" in page and "Gallici et al. 2024" in page
