"""DQN's successors as switches (atari_dqn.learning.agent targets, networks, samplers, presets):
hand-computed targets, the weighted loss, gradient clipping, noisy acting, and every preset
learning Catch and surviving a stop and resume on a real ROM bit for bit."""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch

from atari_dqn.config import AGENT_SUMMARIES, PRESETS, make_config
from atari_dqn.envs import ale as envs
from atari_dqn.envs.toy import CatchVectorEnv
from atari_dqn.errors import UserError
from atari_dqn.learning.agent import Agent
from atari_dqn.learning.replay import Batch
from atari_dqn.runs.evaluate import evaluate
from atari_dqn.runs.train import Trainer

CPU = torch.device("cpu")
SUCCESSORS = ["double", "dueling", "prioritized", "noisy", "mdqn", "c51", "qrdqn", "iqn", "rainbow", "dopamine-rainbow",
              "der"]


def agent_with_values(preset: str, online_bias, target_bias, **overrides) -> Agent:
    """An agent whose networks output exactly the given biases whatever the state (zero output weights):
    one bias per action, so not the tuned Double DQN's single shared one."""
    agent = Agent(len(online_bias), make_config(preset, {"precision": "fp32", "shared_action_bias": False,
                                                         **overrides}), CPU)
    for net, bias in ((agent.online, online_bias), (agent.target, target_bias)):
        with torch.no_grad():
            net.head.out.weight.zero_()
            net.head.out.bias.copy_(torch.tensor(bias))
    return agent


def frames(n: int, seed: int = 0) -> torch.Tensor:
    return torch.as_tensor(np.random.default_rng(seed).integers(0, 256, (n, 4, 84, 84), dtype=np.uint8))


def targets(agent: Agent, returns, discounts, actions) -> torch.Tensor:
    n = len(returns)
    with torch.no_grad():
        return agent.targets(frames(n), torch.tensor(actions), torch.tensor(returns, dtype=torch.float32),
                             torch.tensor(discounts, dtype=torch.float32), frames(n, 1))[:, 0]


# --------------------------------------------------------------------------- the target rules
def test_double_target_takes_the_online_argmax_and_the_target_networks_value():
    online = [0.0, 5.0, 0.0, 0.0, 0.0, 0.0]  # the online network prefers action 1
    target = [0.0, 2.0, -1.0, 0.5, 3.0, -2.0]  # the target network's max is 3 (action 4); its action 1 is 2
    double = agent_with_values("double", online, target)
    plain = agent_with_values("nature", online, target)
    torch.testing.assert_close(targets(double, [1.0, 0.5], [0.99, 0.0], [0, 0]), torch.tensor([1.0 + 0.99 * 2.0, 0.5]))
    torch.testing.assert_close(targets(plain, [1.0, 0.5], [0.99, 0.0], [0, 0]), torch.tensor([1.0 + 0.99 * 3.0, 0.5]))


def test_munchausen_target_on_a_worked_example():
    """Q_target = (1, 2, 0) everywhere, tau 0.5, alpha 0.9, clip -1, gamma^n 0.99:
    q / tau = (2, 4, 0); log-sum-exp = log(e^2 + e^4 + 1); log pi = q / tau - that;
    soft value = sum pi (q - tau log pi); bonus = alpha * clip(tau log pi(a), -1, 0)."""
    q, tau, alpha, gamma = [1.0, 2.0, 0.0], 0.5, 0.9, 0.99
    lse = math.log(math.exp(2) + math.exp(4) + math.exp(0))
    log_pi = [v / tau - lse for v in q]  # -2.1429, -0.1429, -4.1429
    pi = [math.exp(v) for v in log_pi]
    soft = sum(p * (v - tau * lp) for p, v, lp in zip(pi, q, log_pi))  # 2.0714
    bonus = [alpha * min(0.0, max(-1.0, tau * lp)) for lp in log_pi]  # -0.9 (clipped), -0.0643, -0.9
    assert soft == pytest.approx(2.0714, abs=1e-4) and bonus[0] == pytest.approx(-0.9)
    assert bonus[1] == pytest.approx(-0.0643, abs=1e-4)
    agent = agent_with_values("mdqn", [0.0, 0.0, 0.0], q, munchausen_tau=tau)
    got = targets(agent, [1.0, 0.0, -1.0], [gamma, gamma, 0.0], [0, 1, 1])
    expected = [1.0 + bonus[0] + gamma * soft, 0.0 + bonus[1] + gamma * soft, -1.0 + bonus[1]]
    torch.testing.assert_close(got, torch.tensor(expected, dtype=torch.float32), atol=1e-5, rtol=1e-5)


def batch_of(n: int, weights=None) -> Batch:
    rng = np.random.default_rng(3)
    return Batch(states=frames(n).numpy(), actions=rng.integers(0, 6, n), returns=rng.normal(size=n).astype(np.float32),
                 discounts=np.full(n, 0.99, np.float32), next_states=frames(n, 1).numpy(),
                 streams=np.zeros(n, np.int64), slots=np.arange(n), weights=weights)


def test_the_loss_is_the_importance_weighted_sum_of_per_sample_huber_losses():
    weights = np.array([1.0, 0.5, 0.25, 0.0], np.float32)
    agent = Agent(6, make_config("nature", {"precision": "fp32"}), CPU)
    batch = batch_of(4, weights)
    with torch.no_grad():
        q = agent.online(torch.as_tensor(batch.states)).gather(1, torch.as_tensor(batch.actions)[:, None]).squeeze(1)
        y = agent.targets(torch.as_tensor(batch.states), torch.as_tensor(batch.actions),
                          torch.as_tensor(batch.returns), torch.as_tensor(batch.discounts),
                          torch.as_tensor(batch.next_states))[:, 0]
    td = (y - q).abs()
    per_sample = torch.where(td <= 1, 0.5 * td ** 2, td - 0.5)
    learned = agent.learn(batch)
    torch.testing.assert_close(learned.loss, (torch.as_tensor(weights) * per_sample).sum())
    torch.testing.assert_close(learned.priorities, td)  # the new priorities: each sample's |TD error|


def test_max_grad_norm_clips_the_gradient_that_reaches_the_optimizer():
    agent = Agent(6, make_config("nature", {"precision": "fp32", "max_grad_norm": 0.01}), CPU)
    agent.learn(batch_of(8))
    norm = torch.sqrt(sum((p.grad ** 2).sum() for p in agent.online.parameters()))
    assert norm.item() == pytest.approx(0.01, rel=1e-3)  # clipped from well above
    free = Agent(6, make_config("nature", {"precision": "fp32"}), CPU)
    free.learn(batch_of(8))
    assert torch.sqrt(sum((p.grad ** 2).sum() for p in free.online.parameters())).item() > 0.1


def test_noisy_agent_draws_fresh_noise_each_step_from_its_own_generator():
    agent = Agent(6, make_config("noisy", {"precision": "fp32"}), CPU)
    obs = frames(3).numpy()
    with torch.no_grad():
        agent.act(obs, 0.0)
        first = agent.online(torch.as_tensor(obs))
        agent.act(obs, 0.0)
        second = agent.online(torch.as_tensor(obs))
    assert not torch.equal(first, second)  # new noise per acting step
    saved = copy.deepcopy(agent.state_dict())
    actions = [agent.act(obs, 0.0) for _ in range(5)]
    agent.load_state_dict(saved)
    assert all(np.array_equal(a, agent.act(obs, 0.0)) for a in actions)  # the generator is restored too
    torch.manual_seed(123)  # the global RNG plays no part
    agent.load_state_dict(saved)
    assert np.array_equal(actions[0], agent.act(obs, 0.0))


def test_adam_state_survives_a_round_trip_and_a_foreign_state_is_refused():
    config = make_config("mdqn", {"precision": "fp32"})
    agent = Agent(6, config, CPU)
    assert isinstance(agent.optimizer, torch.optim.Adam)
    assert agent.optimizer.param_groups[0]["eps"] == pytest.approx(0.01 / 32)
    agent.learn(batch_of(4))
    state = copy.deepcopy(agent.state_dict())
    other = Agent(6, config, CPU)
    other.load_state_dict(state)
    a, b = agent.learn(batch_of(4)), other.learn(batch_of(4))
    assert torch.equal(a.loss, b.loss)
    rmsprop = Agent(6, make_config("nature", {"precision": "fp32"}), CPU)
    with pytest.raises(ValueError):
        rmsprop.load_state_dict(state)


def test_an_unfused_adam_checkpoint_resumes_fused_with_the_same_numbers():
    """Runs saved before Adam was fused hold `fused: None` in their param groups: they resume, the
    step stays fused, and it computes what the unfused step does. A changed lr is still refused."""
    config = make_config("mdqn", {"precision": "fp32"})
    agent = Agent(6, config, CPU)
    assert agent.optimizer.param_groups[0]["fused"] is True
    agent.learn(batch_of(4))
    state = copy.deepcopy(agent.state_dict())
    for group in state["optimizer"]["param_groups"]:
        group["fused"] = None  # what an older checkpoint holds
    resumed, unfused = Agent(6, config, CPU), Agent(6, config, CPU)
    resumed.load_state_dict(copy.deepcopy(state))
    assert resumed.optimizer.param_groups[0]["fused"] is True
    unfused.load_state_dict(copy.deepcopy(state))
    for group in unfused.optimizer.param_groups:
        group.update(fused=False, foreach=False)  # torch's plain per-tensor Adam
    resumed.learn(batch_of(4)), unfused.learn(batch_of(4))
    before = state["online"]
    for (name, x), y in zip(resumed.online.named_parameters(), unfused.online.parameters(), strict=True):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-7)
        assert not torch.equal(x, before[name]), name  # the step moved it
    state["optimizer"]["param_groups"][0]["lr"] = 2 * config.learning_rate
    with pytest.raises(ValueError, match="optimizer settings"):
        Agent(6, config, CPU).load_state_dict(state)


# --------------------------------------------------------------------------- settings
def test_every_agent_has_a_summary_and_its_own_settings():
    assert set(AGENT_SUMMARIES) == set(PRESETS)
    configs = {name: make_config(name) for name in PRESETS}
    assert configs["double"].double and configs["dueling"].dueling and configs["noisy"].noisy
    assert configs["prioritized"].replay == "prioritized" and configs["mdqn"].munchausen
    assert [configs[name].distribution for name in ("c51", "qrdqn", "iqn")] == ["c51", "qr", "iqn"]
    rainbow = configs["rainbow"]  # Hessel et al. 2018, Table 1
    assert (rainbow.double, rainbow.dueling, rainbow.noisy, rainbow.n_step, rainbow.replay, rainbow.distribution) \
        == (True, True, True, 3, "prioritized", "c51")
    assert rainbow.replay_start_steps * rainbow.action_repeat_frames == 80_000
    assert rainbow.target_update_period_steps * rainbow.action_repeat_frames == 32_000
    dopamine = configs["dopamine-rainbow"]
    assert (dopamine.double, dopamine.dueling, dopamine.noisy, dopamine.protocol) == (False, False, False, "sticky")
    assert dopamine.priority_beta_start == dopamine.priority_beta_end == 0.5
    assert all(configs[name].preset == name for name in PRESETS)  # the run's config records the agent


def test_mdqn_trains_and_is_evaluated_under_dopamine_s_protocol():
    """Vieillard et al. 2020 ran M-DQN on Dopamine's Atari setup: sticky actions 0.25, no life-loss
    terminal, no no-op starts, episodes cut at 27,000 agent steps (108,000 frames)."""
    mdqn = make_config("mdqn")
    protocol = envs.PROTOCOLS[mdqn.protocol]
    assert mdqn.protocol == "sticky"
    assert (protocol.repeat_action_probability, protocol.life_loss_terminal) == (0.25, False)
    assert mdqn.noop_max_steps == 0
    assert mdqn.max_episode_frames == protocol.eval_max_episode_frames == 27_000 * mdqn.action_repeat_frames


@pytest.mark.parametrize("changes, message", [
    ({"munchausen": True, "double": True}, "munchausen and double"),
    ({"munchausen": True, "n_step": 3}, "n_step"),
    ({"munchausen": True, "distribution": "c51"}, "distribution=c51"),
    ({"distribution": "c51", "c51_v_min": 1.0, "c51_v_max": 1.0}, "c51_v_min"),
])
def test_combinations_that_make_no_sense_are_refused(changes, message):
    with pytest.raises(UserError, match=message):
        make_config("nature", changes)


def test_noisy_with_epsilon_is_warned_about():
    assert make_config("noisy").warnings() == []
    [line] = make_config("noisy", {"epsilon_end": 0.1}).warnings()
    assert "epsilon" in line and "\n" not in line


# --------------------------------------------------------------------------- learning and resume
def catch_values(preset: str, steps: int = 6_000) -> dict:
    """The budget of test_train's Catch run (faster replay ratio and lr), on top of the preset."""
    values = dict(game="catch", num_envs=4, total_frames=4 * steps, replay_capacity_steps=20_000,
                  replay_start_steps=500, update_period_steps=1, target_update_period_steps=500,
                  learning_rate=0.001, epsilon_decay_after_replay_start_steps=steps // 2 - 500,
                  eval_period_frames=0, log_period_steps=1_000, heldout_states=100, checkpoint_period_frames=10**9,
                  precision="fp32")
    if not make_config(preset).noisy:
        values["epsilon_end"] = 0.05
    if make_config(preset).distribution == "iqn":  # 8 fractions, not 64 and 32: the same learning, 8x cheaper
        values.update(iqn_tau_samples=8, iqn_target_tau_samples=8, iqn_acting_tau_samples=8)
    return values


@pytest.mark.learning
@pytest.mark.parametrize("preset", SUCCESSORS)
def test_every_successor_solves_catch_like_dqn(tmp_path, preset):
    """The same bar as test_dqn_solves_catch: 90% of the best return, greedy, over 20 episodes."""
    config = make_config(preset, catch_values(preset))
    trainer = Trainer(config, tmp_path, CPU, progress=False, tensorboard=False)
    trainer.run()
    result = evaluate(trainer.agent.online, config, episodes=20, epsilon=0.0, seed=123)
    best = CatchVectorEnv(1).best_return
    print(f"{preset}: mean greedy return {result.mean} of {best}")
    assert result.mean >= 0.9 * best, f"{preset}: mean return {result.mean} < 90% of {best}"


@pytest.mark.parametrize("preset", SUCCESSORS)
def test_every_successor_trains_resumes_bit_for_bit_and_evaluates_on_a_real_rom(tmp_path, monkeypatch, preset):
    values = dict(game="demon_attack", num_envs=2, total_frames=4 * 850, replay_capacity_steps=4_000,
                  replay_start_steps=300, batch_size=8, target_update_period_steps=200,
                  epsilon_decay_after_replay_start_steps=500, eval_period_frames=0, log_period_steps=200,
                  heldout_states=32, checkpoint_period_frames=10**9)
    if make_config(preset).distribution == "iqn":  # fewer fractions: the same plumbing, at an eighth of the cost
        values.update(iqn_tau_samples=8, iqn_target_tau_samples=8, iqn_acting_tau_samples=4)
    if make_config(preset).update_period_steps < 4:  # der: its replay ratio has its own test in test_train
        values["update_period_steps"] = 4
    config = make_config(preset, values)
    straight = Trainer(config, tmp_path / "straight", CPU, progress=False, tensorboard=False)
    straight.run()
    first = Trainer(config, tmp_path / "split", CPU, progress=False, tensorboard=False)
    first.run(until_steps=600)
    first.save_checkpoint()
    first.metrics.close()
    first.env.close()
    resumed = Trainer.resume(tmp_path / "split", CPU, progress=False, tensorboard=False)
    resumed.run()
    for a, b in ((straight.agent.online, resumed.agent.online), (straight.agent.target, resumed.agent.target)):
        for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
            assert torch.equal(x, y)
    assert straight.counters == resumed.counters
    if config.replay == "prioritized":
        np.testing.assert_array_equal(straight.replay.sampler.tree.nodes, resumed.replay.sampler.tree.nodes)
    for name in ("train.csv", "episodes.csv"):
        drop = lambda text: [line.rsplit(",", 1)[0] if name == "train.csv" else line  # noqa: E731
                             for line in text.splitlines()]
        assert drop((tmp_path / "split" / name).read_text()) == drop((tmp_path / "straight" / name).read_text())
    assert (tmp_path / "split" / "model.safetensors").exists()
    from atari_dqn import api

    policy = api.load_policy(tmp_path / "split")
    assert policy.network.noisy is config.noisy
    # An episode cut at 2,000 frames: the same plumbing as the protocol's 18,000 (or 108,000), which an
    # agent this young plays to the end, at a ninth of the cost (the cap itself: test_envs, test_evaluate).
    proto = envs.PROTOCOLS[config.protocol]
    monkeypatch.setitem(envs.PROTOCOLS, config.protocol, dataclasses.replace(proto, eval_max_episode_frames=2_000))
    result = api.evaluate(policy, episodes=1, seed=0)
    assert len(result.scores) == 1 and 0 < result.lengths_frames[0] <= 2_000


def test_the_loop_wires_n_step_and_writes_each_minibatch_s_new_priorities(tmp_path):
    values = dict(game="catch", num_envs=2, total_frames=4 * 700, replay_capacity_steps=2_000,
                  replay_start_steps=300, batch_size=8, update_period_steps=4, eval_period_frames=0,
                  log_period_steps=200, heldout_states=16, checkpoint_period_frames=10**9, precision="fp32",
                  n_step=3)
    trainer = Trainer(make_config("prioritized", values), tmp_path, CPU, progress=False, tensorboard=False)
    assert trainer.replay.n_step == 3
    seen: list[np.ndarray] = []
    update = trainer.replay.update_priorities

    def recording(batch, priorities):
        seen.append(batch.streams * trainer.replay.slots_per_stream + batch.slots)
        update(batch, priorities)

    trainer.replay.update_priorities = recording
    trainer.run()
    assert len(seen) == trainer.counters.updates == (700 - 300) // 4
    sampler = trainer.replay.sampler
    leaves = sampler.tree.leaves
    touched = np.unique(np.concatenate(seen))
    still_valid = touched[trainer.replay.valid.reshape(-1)[touched]]
    assert len(still_valid) > 50
    assert (leaves[still_valid] != 1.0).mean() > 0.9  # written from the losses, no longer the entry priority
    assert sampler.max_priority != 1.0


def test_der_follows_the_data_efficient_rainbow_paper_on_the_atari100k_protocol():
    """van Hasselt, Hessel & Aslanides 2019 (arXiv 1906.05243), as Kaixhin/Rainbow's README runs the paper's
    settings (docs/deviations.md, the `der` row)."""
    der = make_config("der")
    assert der.total_frames // der.action_repeat_frames == 100_000 and der.protocol == "atari100k"
    assert (der.n_step, der.update_period_steps, der.period_updates, der.replay_start_steps) == (20, 1, 1, 1_600)
    assert der.target_update_period_updates == 2_000 and der.batch_size == 32 and der.num_envs == 1
    assert (der.optimizer, der.learning_rate, der.adam_epsilon, der.max_grad_norm) == ("adam", 1e-4, 1.5e-4, 10.0)
    assert (der.priority_alpha, der.priority_beta_start, der.priority_beta_end) == (0.5, 0.4, 1.0)
    assert (der.noisy, der.noisy_sigma0, der.dueling, der.double, der.distribution) == (True, 0.1, True, True, "c51")
    assert (der.torso, der.hidden_units, der.replay_capacity_steps) == ("data-efficient", 256, 100_000)
    # the benchmark's evaluation: 100 episodes, greedy, on the mean weights
    assert (der.eval_episodes, der.eval_epsilon, der.noisy_eval) == (100, 0.0, "mean")
    assert der.warnings() == []
