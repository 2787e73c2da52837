"""Tests for the built-in Catch game (atari_dqn.envs.toy)."""

from __future__ import annotations

import numpy as np
import pytest

from atari_dqn.envs.toy import CatchVectorEnv

GRID = 8
CELL = 10
BORDER = 2
STAY, LEFT, RIGHT = 0, 1, 2


def read_state(frame: np.ndarray) -> tuple[int, int, int | None]:
    """(ball_row, ball_col, paddle_col) read off one 84x84 frame; paddle None when the ball hides it."""
    ys, xs = np.nonzero(frame == 255)
    assert len(ys) == CELL * CELL, "exactly one ball cell is drawn"
    ball_row, ball_col = (ys.min() - BORDER) // CELL, (xs.min() - BORDER) // CELL
    ys, xs = np.nonzero(frame == 128)
    if len(ys) == 0:
        return int(ball_row), int(ball_col), None
    assert len(ys) == CELL * CELL, "exactly one paddle cell is drawn"
    assert (ys.min() - BORDER) // CELL == GRID - 1, "the paddle lives in the bottom row"
    return int(ball_row), int(ball_col), int((xs.min() - BORDER) // CELL)


def perfect_actions(obs: np.ndarray) -> np.ndarray:
    """Move the paddle toward the ball's column, from the newest frame only."""
    actions = np.zeros(len(obs), dtype=np.int64)
    for k, frame in enumerate(obs[:, -1]):
        _, ball_col, paddle_col = read_state(frame)
        if paddle_col is not None and ball_col != paddle_col:
            actions[k] = LEFT if ball_col < paddle_col else RIGHT
    return actions


def run_episodes(env: CatchVectorEnv, policy, episodes: int, seed: int = 0) -> list[list[float]]:
    """Per env, the returns of its first ``episodes`` complete episodes."""
    obs, _ = env.reset(seed)
    returns: list[list[float]] = [[] for _ in range(env.num_envs)]
    running = np.zeros(env.num_envs)
    while min(len(r) for r in returns) < episodes:
        obs, reward, terminated, truncated, _ = env.step(policy(obs))
        running += reward
        for k in np.nonzero(terminated | truncated)[0]:
            returns[k].append(float(running[k]))
            running[k] = 0.0
    return [r[:episodes] for r in returns]


def test_attributes_shapes_and_dtypes() -> None:
    env = CatchVectorEnv(3, balls_per_episode=4)
    assert (env.num_envs, env.num_actions, env.best_return) == (3, 3, 4.0)
    obs, info = env.reset(0)
    assert obs.shape == (3, 4, 84, 84) and obs.dtype == np.uint8
    assert info["lives"].dtype == np.int32 and info["lives"].shape == (3,)
    obs, reward, terminated, truncated, info = env.step(np.array([0, 1, 2]))
    assert obs.shape == (3, 4, 84, 84) and obs.dtype == np.uint8
    assert reward.shape == (3,) and reward.dtype == np.float32
    assert terminated.shape == (3,) and terminated.dtype == np.bool_
    assert truncated.shape == (3,) and truncated.dtype == np.bool_
    assert info["lives"].shape == (3,) and info["lives"].dtype == np.int32
    env.close()
    assert CatchVectorEnv(2, history_frames=2).reset(0)[0].shape == (2, 2, 84, 84)


def test_reset_frame_layout() -> None:
    env = CatchVectorEnv(5)
    obs, info = env.reset(3)
    assert np.all(obs[:, :-1] == 0), "older stack slots are black at reset"
    np.testing.assert_array_equal(info["lives"], 5)
    for frame in obs[:, -1]:
        assert set(np.unique(frame)) == {0, 128, 255}
        ball_row, _, paddle_col = read_state(frame)
        assert ball_row == 0 and paddle_col == GRID // 2
        border = np.ones((84, 84), dtype=bool)
        border[BORDER : BORDER + GRID * CELL, BORDER : BORDER + GRID * CELL] = False
        assert np.all(frame[border] == 0), "the 2-pixel border stays black"


def test_ball_falls_one_row_and_paddle_moves_and_clamps() -> None:
    env = CatchVectorEnv(1)
    obs, _ = env.reset(0)
    row, col, paddle = read_state(obs[0, -1])
    for action, expected in [(LEFT, 3), (LEFT, 2), (RIGHT, 3), (STAY, 3)]:
        obs, *_ = env.step(np.array([action]))
        new_row, new_col, paddle = read_state(obs[0, -1])
        assert (new_row, new_col, paddle) == (row + 1, col, expected)
        row = new_row
    env = CatchVectorEnv(1)
    obs, _ = env.reset(0)
    for _ in range(GRID - 2):  # more left moves than there are columns to the left
        obs, *_ = env.step(np.array([LEFT]))
    assert read_state(obs[0, -1])[2] == 0


def test_stack_shifts_by_one_except_on_reset_step() -> None:
    env = CatchVectorEnv(3, balls_per_episode=2)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(1)
    ended = np.zeros(3, dtype=bool)
    resets_seen = 0
    for _ in range(40):
        new_obs, _, terminated, truncated, _ = env.step(rng.integers(0, 3, size=3))
        for k in range(3):
            if ended[k]:
                resets_seen += 1
                assert np.all(new_obs[k, :-1] == 0)
            else:
                np.testing.assert_array_equal(new_obs[k, :-1], obs[k, 1:])
                assert not np.array_equal(new_obs[k, -1], obs[k, -1]), "the ball moved"
        ended = terminated | truncated
        obs = new_obs
    assert resets_seen >= 3


def test_perfect_policy_gets_best_return_every_episode() -> None:
    env = CatchVectorEnv(3)
    returns = run_episodes(env, perfect_actions, episodes=6, seed=7)
    assert returns == [[env.best_return] * 6] * 3


def test_always_stay_gets_less() -> None:
    env = CatchVectorEnv(3)
    returns = np.array(run_episodes(env, lambda obs: np.zeros(len(obs), dtype=np.int64), episodes=6))
    assert returns.max() <= env.best_return
    assert returns.mean() < env.best_return - 3
    assert np.all(returns >= -env.best_return)


def test_lives_count_down_and_last_landing_terminates() -> None:
    env = CatchVectorEnv(2, balls_per_episode=3)
    obs, info = env.reset(5)
    np.testing.assert_array_equal(info["lives"], 3)
    lives = info["lives"].copy()
    for t in range(1, 3 * (GRID - 1) + 1):
        obs, reward, terminated, truncated, info = env.step(perfect_actions(obs))
        landed = t % (GRID - 1) == 0
        np.testing.assert_array_equal(reward, 1.0 if landed else 0.0)
        np.testing.assert_array_equal(info["lives"], lives - landed)
        lives = info["lives"].copy()
        assert not truncated.any()
        np.testing.assert_array_equal(terminated, t == 3 * (GRID - 1))
    np.testing.assert_array_equal(info["lives"], 0)


def test_missed_ball_gives_minus_one() -> None:
    env = CatchVectorEnv(16, balls_per_episode=1)
    obs, _ = env.reset(2)
    cols = np.array([read_state(f)[1] for f in obs[:, -1]])
    for _ in range(GRID - 1):
        obs, reward, terminated, _, _ = env.step(np.zeros(16, dtype=np.int64))
    assert terminated.all()
    np.testing.assert_array_equal(reward, np.where(cols == GRID // 2, 1.0, -1.0))
    assert (cols != GRID // 2).any()


def test_reset_step_returns_zero_reward_and_fresh_stack() -> None:
    env = CatchVectorEnv(2, balls_per_episode=1)
    obs, _ = env.reset(0)
    for _ in range(GRID - 1):
        obs, reward, terminated, truncated, info = env.step(perfect_actions(obs))
    assert terminated.all() and np.all(reward == 1.0)
    np.testing.assert_array_equal(info["lives"], 0)
    obs, reward, terminated, truncated, info = env.step(np.array([LEFT, RIGHT]))
    np.testing.assert_array_equal(reward, 0.0)
    assert not terminated.any() and not truncated.any()
    np.testing.assert_array_equal(info["lives"], 1)
    assert np.all(obs[:, :-1] == 0)
    for frame in obs[:, -1]:
        ball_row, _, paddle_col = read_state(frame)
        assert ball_row == 0 and paddle_col == GRID // 2


def test_truncation_sets_truncated_not_terminated() -> None:
    limit = GRID + 2  # one ball has landed by then
    env = CatchVectorEnv(2, max_episode_steps=limit)
    obs, _ = env.reset(0)
    for t in range(1, limit + 1):
        obs, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.int64))
        assert not terminated.any()
        np.testing.assert_array_equal(truncated, t == limit)
    np.testing.assert_array_equal(info["lives"], 4)
    obs, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.int64))
    assert not terminated.any() and not truncated.any()
    np.testing.assert_array_equal(info["lives"], 5)
    assert np.all(obs[:, :-1] == 0)
    # An episode whose last ball lands exactly at the limit is terminated, not truncated.
    env = CatchVectorEnv(1, balls_per_episode=1, max_episode_steps=GRID - 1)
    env.reset(0)
    for _ in range(GRID - 1):
        _, _, terminated, truncated, _ = env.step(np.zeros(1, dtype=np.int64))
    assert terminated.all() and not truncated.any()


def _rollout(num_envs: int, seed: int, steps: int = 60) -> list[np.ndarray]:
    env = CatchVectorEnv(num_envs, balls_per_episode=2)
    rng = np.random.default_rng(123)
    obs, _ = env.reset(seed)
    frames = [obs]
    for _ in range(steps):
        obs, *_ = env.step(rng.integers(0, 3, size=num_envs))
        frames.append(obs)
    return frames


def test_seeding_is_reproducible_and_per_env() -> None:
    a, b, c = _rollout(3, seed=11), _rollout(3, seed=11), _rollout(3, seed=12)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, z) for x, z in zip(a, c))
    # Env k's ball columns do not depend on how many envs run beside it (actions differ, so
    # compare the ball column of every episode's first frame).
    def start_cols(frames: list[np.ndarray], k: int) -> list[int]:
        return [read_state(f[k, -1])[1] for f in frames if np.all(f[k, :-1] == 0)]

    for k in range(3):
        cols = start_cols(a, k)
        assert len(cols) >= 3
        assert cols == start_cols(_rollout(k + 1, seed=11), k)


def test_ball_columns_are_random_across_envs_and_balls() -> None:
    env = CatchVectorEnv(4, balls_per_episode=10)
    obs, _ = env.reset(0)
    cols = [[read_state(f)[1] for f in obs[:, -1]]]
    for t in range(1, 10 * (GRID - 1)):
        obs, reward, *_ = env.step(perfect_actions(obs))
        if t % (GRID - 1) == 0:
            rows_cols = [read_state(f)[:2] for f in obs[:, -1]]
            assert all(row == 0 for row, _ in rows_cols), "a new ball appears in row 0 on the landing step"
            cols.append([c for _, c in rows_cols])
    cols_arr = np.array(cols)  # (balls, envs)
    assert len({tuple(c) for c in cols_arr.T}) == 4, "envs draw different ball columns"
    assert all(len(set(c)) >= 3 for c in cols_arr.T), "ball columns vary within an episode"
    assert set(cols_arr.ravel()) == set(range(GRID))


def test_actions_of_resetting_env_are_ignored() -> None:
    results = []
    for reset_action in (STAY, LEFT, RIGHT):
        env = CatchVectorEnv(2, balls_per_episode=1)
        obs, _ = env.reset(4)
        for _ in range(GRID - 1):
            obs, *_ = env.step(np.array([STAY, STAY]))
        results.append(env.step(np.array([reset_action, reset_action])))
    for other in results[1:]:
        for x, y in zip(results[0][:4], other[:4]):
            np.testing.assert_array_equal(x, y)


def test_only_ended_envs_reset_others_step_normally() -> None:
    env = CatchVectorEnv(3)
    obs, _ = env.reset(0)
    obs, *_ = env.step(np.array([RIGHT, RIGHT, RIGHT]))
    env.needs_reset[1] = True  # as if env 1 had just ended
    new_obs, reward, terminated, truncated, info = env.step(np.array([RIGHT, RIGHT, RIGHT]))
    assert np.all(new_obs[1, :-1] == 0) and read_state(new_obs[1, -1])[::2] == (0, GRID // 2)
    for k in (0, 2):
        np.testing.assert_array_equal(new_obs[k, :-1], obs[k, 1:])
        assert read_state(new_obs[k, -1])[::2] == (2, GRID // 2 + 2)


def test_every_ball_catchable_on_small_grids() -> None:
    for grid in (2, 3, 5):
        env = CatchVectorEnv(4, grid=grid, balls_per_episode=6)
        obs, _ = env.reset(9)
        total = np.zeros(4)
        for _ in range(6 * (grid - 1)):
            actions = np.where(env.ball_col < env.paddle_col, LEFT, np.where(env.ball_col > env.paddle_col, RIGHT, STAY))
            obs, reward, terminated, *_ = env.step(actions)
            total += reward
        assert terminated.all()
        np.testing.assert_array_equal(total, 6.0)


def test_bad_calls_raise() -> None:
    env = CatchVectorEnv(2)
    with pytest.raises(RuntimeError):
        env.step(np.zeros(2, dtype=np.int64))
    env.reset(0)
    with pytest.raises(ValueError):
        env.step(np.zeros(3, dtype=np.int64))
    with pytest.raises(ValueError):
        env.step(np.array([0, 3]))
    with pytest.raises(ValueError):
        CatchVectorEnv(0)
