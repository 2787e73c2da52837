"""The Atari vector env behind the project's env interface, on a real ROM, and the protocols."""

import numpy as np
import pytest

import atari_dqn.envs.ale as envs
from atari_dqn.config import make_config
from atari_dqn.envs.ale import PROTOCOLS, AtariEnv, episode_seeds, make_env
from atari_dqn.envs.toy import CatchVectorEnv


def _random_steps(env, steps, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        yield env.step(rng.integers(0, env.num_actions, size=env.num_envs))


def test_protocols_are_the_published_ones():
    nature, sticky = PROTOCOLS["nature"], PROTOCOLS["sticky"]
    assert (nature.repeat_action_probability, nature.life_loss_terminal, nature.eval_max_episode_frames) == (
        0.0, True, 18_000)
    assert (sticky.repeat_action_probability, sticky.life_loss_terminal) == (0.25, False)
    atari100k = PROTOCOLS["atari100k"]  # Dopamine's labs/atari_100k (DER.gin): no sticky actions, 27,000 steps
    assert (atari100k.repeat_action_probability, atari100k.life_loss_terminal, atari100k.eval_max_episode_frames) \
        == (0.0, True, 108_000)


def test_atari_env_shapes_raw_rewards_and_lives():
    env = AtariEnv("demon_attack", 2, protocol=PROTOCOLS["nature"], max_episode_frames=108_000)
    obs, info = env.reset(seed=0)
    assert obs.shape == (2, 4, 84, 84) and obs.dtype == np.uint8
    assert env.num_actions == 6
    assert info["lives"].shape == (2,)
    rewards, lives = [], [info["lives"].copy()]
    previous, ended = obs, np.zeros(2, dtype=bool)
    for obs, reward, terminated, truncated, info in _random_steps(env, 600):
        assert reward.dtype == np.float32 and terminated.dtype == bool and truncated.dtype == bool
        rewards.append(reward)
        lives.append(info["lives"].copy())
        # The env's own frame stack: the newest frame last, shifted by one each step (the step after
        # an episode's end starts the next episode instead).
        going_on = ~ended
        assert np.array_equal(obs[going_on, :-1], previous[going_on, 1:])
        previous, ended = obs, terminated | truncated
    rewards = np.concatenate(rewards)
    assert rewards.max() > 1.0, "rewards must be raw game scores, not clipped"
    assert (np.diff(np.stack(lives), axis=0) < 0).any(), "a random policy loses a life within 600 steps"
    env.close()


def test_truncation_is_not_termination_and_next_step_resets():
    env = AtariEnv("demon_attack", 1, protocol=PROTOCOLS["nature"], max_episode_frames=400)
    obs, _ = env.reset(seed=1)
    steps = 0
    for obs, reward, terminated, truncated, info in _random_steps(env, 200):
        steps += 1
        if truncated[0]:
            break
    assert truncated[0] and not terminated[0]
    assert steps == 100, "400 frames at 4 frames an agent step (the start's no-ops are not counted)"
    before = obs
    obs, reward, terminated, truncated, _ = env.step(np.zeros(1, dtype=np.int64))
    assert reward[0] == 0 and not terminated[0] and not truncated[0]
    assert not np.array_equal(obs[:, :-1], before[:, 1:]), "the step after an episode end starts a new one"
    env.close()


def test_same_seed_same_frames():
    a = AtariEnv("pong", 1, protocol=PROTOCOLS["sticky"], max_episode_frames=108_000)
    b = AtariEnv("pong", 1, protocol=PROTOCOLS["sticky"], max_episode_frames=108_000)
    oa, _ = a.reset(seed=3)
    ob, _ = b.reset(seed=3)
    assert np.array_equal(oa, ob)
    for (xa, *_), (xb, *_) in zip(_random_steps(a, 50), _random_steps(b, 50)):
        assert np.array_equal(xa, xb)
    a.close()
    b.close()


@pytest.mark.parametrize("protocol, evaluation, cap, sticky", [
    ("nature", False, 108_000, 0.0), ("nature", True, 18_000, 0.0),
    ("sticky", False, 108_000, 0.25), ("sticky", True, 108_000, 0.25),
    ("atari100k", False, 108_000, 0.0), ("atari100k", True, 108_000, 0.0),
])
def test_make_env_applies_the_protocol_and_its_episode_cap(monkeypatch, protocol, evaluation, cap, sticky):
    seen = {}
    monkeypatch.setattr(envs, "AtariEnv", lambda game, k, **kwargs: seen.update(kwargs, game=game, k=k))
    make_env(make_config("nature", {"game": "pong", "protocol": protocol}), 3, evaluation=evaluation)
    assert (seen["game"], seen["k"], seen["max_episode_frames"]) == ("pong", 3, cap)
    assert seen["protocol"].repeat_action_probability == sticky
    assert seen["fire_reset"] is False and seen["noop_max_steps"] == 30


def test_fire_reset_setting_reaches_ale_py():
    """Off (the paper): the start state is ale-py's with use_fire_reset=False; on, with FIRE pressed."""
    from ale_py.vector_env import AtariVectorEnv

    def raw_first_obs(fire):
        env = AtariVectorEnv("breakout", 1, num_threads=1, use_fire_reset=fire)
        firsts = [env.reset(seed=s)[0] for s in range(1, 9)]
        env.close()
        return firsts

    for fire in (False, True):
        ours = AtariEnv("breakout", 1, protocol=PROTOCOLS["nature"], max_episode_frames=108_000, fire_reset=fire)
        mine = [ours.reset(seed=s)[0] for s in range(1, 9)]
        ours.close()
        assert all(np.array_equal(a, b) for a, b in zip(mine, raw_first_obs(fire)))
    assert any(not np.array_equal(a, b) for a, b in zip(raw_first_obs(False), raw_first_obs(True)))


def test_evaluation_seeds_never_coincide_with_training_seeds():
    """Eval seed 0 must not replay the no-op starts of the training episodes of run seed 0."""
    k, e = np.meshgrid(np.arange(8), np.arange(2_000))
    train = episode_seeds(0, k.ravel(), e.ravel())
    evaluation = episode_seeds(0, k.ravel(), e.ravel(), "eval")
    assert set(train.tolist()).isdisjoint(evaluation.tolist())
    assert train.min() >= 1 and train.max() < 2**30 <= evaluation.min() and evaluation.max() < 2**31
    assert len(set(train.tolist())) > 0.99 * len(train)  # still a hash: episodes differ
    np.testing.assert_array_equal(train, episode_seeds(0, k.ravel(), e.ravel()))  # and deterministic


@pytest.mark.parametrize("evaluation", [False, True])
def test_make_env_builds_the_configured_game(evaluation):
    env = make_env(make_config("nature", {"game": "breakout"}), 3, evaluation=evaluation)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3, 4, 84, 84) and env.num_actions == 4
    env.close()
    assert isinstance(make_env(make_config("nature", {"game": "catch"}), 2), CatchVectorEnv)


@pytest.mark.parametrize("game", ["demon_attack", "catch"])
def test_an_episode_is_determined_by_its_seed_and_actions(game):
    """The basis of exact resume: a masked reset with a seed, then the same actions, gives the same
    frames, whatever the other envs do (sticky actions included)."""
    config = make_config("nature", {"game": game, "protocol": "sticky"})
    rng = np.random.default_rng(7)
    a = make_env(config, 2)
    a.reset(np.array([1, 2]))
    for _ in range(30):
        a.step(rng.integers(0, a.num_actions, size=2))
    mask = np.array([False, True])
    first, _ = a.reset(np.array([99]), mask=mask)
    actions = rng.integers(0, a.num_actions, size=(120, 2))
    trajectory = [a.step(act)[0][1] for act in actions]

    b = make_env(config, 2)
    other, _ = b.reset(np.array([5, 99]))
    assert np.array_equal(other[1], first[1])
    partner = rng.integers(0, b.num_actions, size=120)
    for act, expected, p in zip(actions, trajectory, partner):
        obs = b.step(np.array([p, act[1]]))[0]
        assert np.array_equal(obs[1], expected)
    a.close()
    b.close()
