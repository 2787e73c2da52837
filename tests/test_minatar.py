"""MinAtar's games behind the vector interface (atari_dqn.envs.minatar): shapes, seeded episodes that
replay exactly, resets and autoreset as ale-py's vector env does them, and the GPL extra's absence
said in one line. The minatar package is in the test extra, so these run in `make test` and CI."""

from __future__ import annotations

import builtins

import numpy as np
import pytest

from atari_dqn.envs.minatar import GAMES, MinAtarVectorEnv
from atari_dqn.errors import UserError

pytest.importorskip("minatar", reason="minatar is installed by `make test` (the test extra)")

CHANNELS = {"asterix": 4, "breakout": 4, "freeway": 7, "seaquest": 10, "space_invaders": 6}


def play(env: MinAtarVectorEnv, seeds, actions: np.ndarray):
    """Observations, rewards and ends of `actions` (T, K) from reset(seeds)."""
    obs, _ = env.reset(seeds)
    seen, rewards, ends = [obs], [], []
    for a in actions:
        obs, reward, terminated, truncated, _ = env.step(a)
        assert not truncated.any()
        seen.append(obs)
        rewards.append(reward)
        ends.append(terminated)
    return np.stack(seen), np.stack(rewards), np.stack(ends)


@pytest.mark.parametrize("game", GAMES)
def test_each_game_is_k_uint8_states_of_its_channels_with_six_actions(game):
    env = MinAtarVectorEnv(game, 3)
    obs, info = env.reset(0)
    assert obs.shape == (3, 1, CHANNELS[game], 10, 10) and obs.dtype == np.uint8 and set(np.unique(obs)) <= {0, 1}
    assert env.num_actions == 6 and info["lives"].tolist() == [1, 1, 1]
    minimal = MinAtarVectorEnv(game, 1, minimal_actions=True)
    assert 0 < minimal.num_actions <= 6 and minimal.action_set[0] == 0


@pytest.mark.parametrize("game", ["breakout", "seaquest"])
def test_an_episode_is_its_seed_and_its_actions(game):
    """The same seeds and actions give the same states, rewards and ends (sticky actions included),
    whatever was played before in those envs; other seeds give other episodes."""
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 6, (300, 2))
    a = MinAtarVectorEnv(game, 2)
    first = play(a, np.array([11, 12]), actions)
    play(a, np.array([5, 6]), rng.integers(0, 6, (50, 2)))  # something else in between
    again = play(a, np.array([11, 12]), actions)
    fresh = play(MinAtarVectorEnv(game, 2), np.array([11, 12]), actions)
    for x, y, z in zip(first, again, fresh):
        assert np.array_equal(x, y) and np.array_equal(x, z)
    other = play(MinAtarVectorEnv(game, 2), np.array([13, 14]), actions)
    assert not np.array_equal(first[0], other[0])


def test_sticky_actions_reach_minatar():
    """With the sticky probability at 1 every action repeats the first one, 0: the same as playing 0."""
    actions = np.random.default_rng(1).integers(1, 6, (200, 1))
    stuck = play(MinAtarVectorEnv("space_invaders", 1, sticky_action_prob=1.0), np.array([3]), actions)
    noop = play(MinAtarVectorEnv("space_invaders", 1, sticky_action_prob=1.0), np.array([3]), 0 * actions)
    free = play(MinAtarVectorEnv("space_invaders", 1, sticky_action_prob=0.0), np.array([3]), actions)
    assert np.array_equal(stuck[0], noop[0]) and not np.array_equal(stuck[0], free[0])


def test_a_masked_reset_starts_only_those_envs_and_an_ended_env_restarts_on_the_next_step():
    env = MinAtarVectorEnv("breakout", 2, sticky_action_prob=0.0)
    env.reset(np.array([1, 2]))
    for _ in range(5):
        before, *_ = env.step(np.array([1, 1]))
    after, _ = env.reset(np.array([9]), mask=np.array([False, True]))
    assert np.array_equal(after[0], before[0])
    assert np.array_equal(after[1], MinAtarVectorEnv("breakout", 1).reset(np.array([9]))[0][0])
    # play env 0 to its end: the next step ignores its action and starts a new episode with reward 0
    for _ in range(10_000):
        obs, reward, terminated, _, _ = env.step(np.array([0, 0]))
        if terminated[0]:
            break
    assert terminated[0]
    obs, reward, terminated, _, _ = env.step(np.array([2, 0]))
    assert reward[0] == 0 and not terminated[0] and obs[0].any()


def test_send_and_recv_are_one_step():
    actions = np.random.default_rng(2).integers(0, 6, (100, 3))
    a, b = MinAtarVectorEnv("asterix", 3), MinAtarVectorEnv("asterix", 3)
    a.reset(4)
    b.reset(4)
    for act in actions:
        b.send(act)
        for x, y in zip(a.step(act), b.recv()):
            assert np.array_equal(x, y) if not isinstance(x, dict) else x.keys() == y.keys()


def test_bad_input_is_refused():
    with pytest.raises(UserError, match="unknown MinAtar game 'pong'"):
        MinAtarVectorEnv("pong", 1)
    env = MinAtarVectorEnv("freeway", 2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([0, 0]))
    env.reset(0)
    with pytest.raises(ValueError, match="integers in"):
        env.step(np.array([0, 6]))


def test_without_the_extra_a_minatar_game_is_one_line_naming_the_install(monkeypatch):
    real_import = builtins.__import__

    def no_minatar(name, *args, **kwargs):
        if name == "minatar" or name.startswith("minatar."):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_minatar)
    with pytest.raises(UserError) as error:
        MinAtarVectorEnv("breakout", 1)
    message = str(error.value)
    assert "\n" not in message and "GPL" in message and "pip install 'atari-dqn[minatar]'" in message
