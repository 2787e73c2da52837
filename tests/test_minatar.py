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


def test_freeway_ends_itself_after_2500_frames_and_no_other_limit_is_ours():
    env = MinAtarVectorEnv("freeway", 1)
    env.reset(3)
    for t in range(1, 2_600):
        _, _, terminated, truncated, _ = env.step(np.array([0]))
        assert not truncated[0]
        if terminated[0]:
            break
    assert t == 2_501  # 2,500 frames played, and the step that finds the time out


def test_an_episode_cap_truncates_and_the_next_step_starts_the_next_episode():
    env = MinAtarVectorEnv("freeway", 2, max_episode_steps=5)
    first, _ = env.reset(0)
    for t in range(1, 6):
        obs, _, terminated, truncated, _ = env.step(np.array([2, 2]))
        assert not terminated.any() and truncated.all() == (t == 5)
    obs, reward, terminated, truncated, _ = env.step(np.array([2, 2]))  # autoreset, from the next seeds
    assert not (terminated.any() or truncated.any()) and (reward == 0).all()


def test_sticky_actions_and_ramping_reach_minatar_s_environment():
    env = MinAtarVectorEnv("asterix", 2, sticky_action_prob=0.3, difficulty_ramping=False)
    assert all(e.sticky_action_prob == 0.3 and e.env.ramping is False for e in env._envs)
    default = MinAtarVectorEnv("seaquest", 1)
    assert default._envs[0].sticky_action_prob == 0.1 and default._envs[0].env.ramping is True


@pytest.mark.parametrize("game", ["breakout", "space_invaders"])
def test_k_envs_together_are_k_envs_alone_step_for_step(game):
    """Autoreset included: each env's episodes follow from its own seeds whatever its neighbours do."""
    rng = np.random.default_rng(1)
    actions = rng.integers(0, 6, size=(400, 3))
    seeds = np.array([5, 6, 7])
    together = play(MinAtarVectorEnv(game, 3), seeds, actions)
    for k in range(3):
        alone = play(MinAtarVectorEnv(game, 1), seeds[k:k + 1], actions[:, k:k + 1])
        for part_together, part_alone in zip(together, alone):
            assert np.array_equal(part_together[:, k], part_alone[:, 0])
    assert together[2].sum() >= 3  # episodes ended, and the autoresets were compared too
