"""Bad input to the Python API raises api.UserError with the line the command gives for the same
mistake: one set of checks (atari_dqn.checks) behind both. Each case of the issue, walked."""

import numpy as np
import pytest
import torch

import atari_dqn.runs.evaluate
from atari_dqn import api, checks
from atari_dqn.cli import main
from atari_dqn.errors import UserError
from atari_dqn.learning.networks import build_network
from atari_dqn.runs.checkpoint import save_weights


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    """A toy-game model file (untrained weights: what is checked here is the input, not the play)."""
    config = api.make_config("nature", game="catch")
    path = tmp_path_factory.mktemp("model") / "model.safetensors"
    save_weights(path, build_network(config, 3, "cpu").state_dict(), config, 3)
    return path


@pytest.fixture
def policy(model):
    return api.load_policy(model, device="cpu")


@pytest.fixture
def nothing_played(monkeypatch):
    monkeypatch.setattr(atari_dqn.runs.evaluate, "evaluate", lambda *a, **k: pytest.fail("played episodes"))


def frames(count=2, dtype=np.uint8):
    return np.random.default_rng(0).integers(0, 256, (count, 4, 84, 84)).astype(dtype)


def cli_line(capsys, *argv) -> str:
    assert main(list(argv)) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1
    return err


@pytest.mark.parametrize("kwargs, message", [
    (dict(episodes=0), "episodes: must be positive, got 0"),
    (dict(episodes=-3), "episodes: must be positive, got -3"),
    (dict(episodes="10"), "episodes: expected a whole number (int), got str '10'"),
    (dict(episodes=2.5), "episodes: expected a whole number (int), got float 2.5"),
    (dict(episodes=True), "episodes: expected a whole number (int), got bool True"),
    (dict(epsilon=2.0), "epsilon: must be in [0, 1], got 2.0"),
    (dict(epsilon=-1.0), "epsilon: must be in [0, 1], got -1.0"),
    (dict(epsilon=float("nan")), "epsilon: must be in [0, 1], got nan"),
    (dict(epsilon="0.1"), "epsilon: expected a number, got str '0.1'"),
    (dict(seed=-1), "seed: must be in [0, 2147483647], got -1"),
    (dict(seed="1"), "seed: expected a whole number (int), got str '1'"),
    (dict(protocol="nature2"), "protocol: 'nature2' is not one of nature, sticky, atari100k, minatar, pqn"),
    (dict(on_episode="print"), "on_episode: expected a function of (index, score, length_frames), got str"),
])
def test_evaluate_refuses_bad_settings_before_playing(policy, nothing_played, kwargs, message):
    with pytest.raises(UserError) as error:
        api.evaluate(policy, **kwargs)
    assert str(error.value) == message


@pytest.mark.parametrize("flag, value, keyword, given, core", [
    ("--episodes", "0", "episodes", 0, "must be positive, got 0"),
    ("--epsilon", "2", "epsilon", 2.0, "must be in [0, 1], got 2.0"),
    ("--epsilon", "-1", "epsilon", -1.0, "must be in [0, 1], got -1.0"),
    ("--seed", "-1", "seed", -1, "must be in [0, 2147483647], got -1"),
])
def test_the_api_and_the_command_say_the_same_line(policy, model, nothing_played, capsys, flag, value, keyword,
                                                   given, core):
    assert f"argument {flag}: {core}" in cli_line(capsys, "eval", str(model), flag, value)
    with pytest.raises(UserError) as error:
        api.evaluate(policy, **{keyword: given})
    assert str(error.value) == f"{keyword}: {core}"


def test_evaluate_plays_the_episodes_asked_for(policy):
    result = api.evaluate(policy, episodes=np.int64(1), epsilon=1, seed=np.int32(3))
    assert len(result.scores) == 1 and result.epsilon == 1.0 and result.seed == 3


def test_evaluate_reports_each_episode_as_it_ends(policy):
    ended = []
    result = api.evaluate(policy, episodes=3, epsilon=1, on_episode=lambda *episode: ended.append(episode))
    assert sorted(ended) == [(i, score, length) for i, (score, length)
                             in enumerate(zip(result.scores, result.lengths_frames))]


def test_wrong_types_are_one_line_not_a_raw_exception(policy, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UserError, match=r"config: expected a Config \(from api.make_config\), got dict"):
        api.train({"game": "catch"}, "runs/x")
    assert not (tmp_path / "runs").exists()
    with pytest.raises(UserError, match="run_dir: expected a path"):
        api.train(api.make_config(game="catch"), 123)
    with pytest.raises(UserError, match="force: expected True or False"):
        api.train(api.make_config(game="catch"), "runs/x", force="no")
    assert not (tmp_path / "runs").exists()
    with pytest.raises(UserError, match=r"path: expected a path \(str or os.PathLike\), got int 123"):
        api.load_policy(123)
    with pytest.raises(UserError, match="run_dir: expected a path"):
        api.resume(None)
    with pytest.raises(UserError, match="total_frames: must be positive, got 0"):
        api.resume(tmp_path, total_frames=0)
    with pytest.raises(UserError, match="policy: expected a Policy or a path"):
        api.evaluate(3.5)
    with pytest.raises(UserError, match="preset: expected an agent name"):
        api.make_config(["nature"])
    with pytest.raises(UserError, match="game: expected a str"):
        api.make_config(game=123)
    with pytest.raises(UserError, match="game: expected a str"):
        api.load_policy(tmp_path, game=123)


@pytest.mark.parametrize("observations, message", [
    ([[0]], r"observations: expected a batch of shape \(K, 4, 84, 84\), got shape \(1, 1\)"),
    (frames()[0], r"got shape \(4, 84, 84\).*observations\[None\]"),
    (np.zeros((1, 4, 80, 80), np.uint8), r"expected a batch of shape \(K, 4, 84, 84\), got shape \(1, 4, 80, 80\)"),
    (np.zeros((1, 3, 84, 84), np.uint8), r"got shape \(1, 3, 84, 84\)"),
    (np.zeros((0, 4, 84, 84), np.uint8), "empty batch"),
    (frames() / 255.0, r"whole numbers in \[0, 255\]"),
    (frames(dtype=np.int16) + 1000, r"whole numbers in \[0, 255\]"),
    (np.full((1, 4, 84, 84), np.nan), r"whole numbers in \[0, 255\]"),
    (np.full((1, 4, 84, 84), "a"), "expected uint8 frames, got dtype <U1"),
    ([[[[0] * 84] * 84] * 4, [0]], "not an array of frames"),
    ("frames", r"got shape \(\)"),
])
@pytest.mark.parametrize("method", ["q_values", "features_and_q_values", "act"])
def test_bad_observations_are_named(policy, observations, message, method):
    with pytest.raises(UserError, match=message):
        getattr(policy, method)(observations)


def test_observations_that_convert_without_loss_are_accepted(policy):
    exact = frames()
    q = policy.q_values(exact)
    assert q.shape == (2, 3) and q.dtype == np.float32
    for same in (exact.astype(np.float32), exact.astype(np.int64), exact.tolist(), torch.from_numpy(exact),
                 exact[:, ::-1][:, ::-1]):
        assert np.array_equal(policy.q_values(same), q)
        assert np.array_equal(policy.act(same), q.argmax(axis=1))
    features, q2 = policy.features_and_q_values(exact.astype(np.float64))
    assert features.shape == (2, 512) and np.array_equal(q2, q)
    flipped = exact[:, :, ::-1]  # a view with a negative stride
    assert np.array_equal(policy.q_values(flipped), policy.q_values(np.ascontiguousarray(flipped)))


@pytest.mark.parametrize("epsilon, message", [
    (2, r"epsilon: must be in \[0, 1\], got 2.0"),
    (-0.5, r"epsilon: must be in \[0, 1\], got -0.5"),
    ("a", "epsilon: expected a number, got str 'a'"),
    (None, "epsilon: expected a number, got NoneType None"),
])
def test_act_refuses_a_bad_epsilon(policy, epsilon, message):
    with pytest.raises(UserError, match=message):
        policy.act(frames(), epsilon)


def test_act_refuses_a_bad_rng_and_explores_with_a_good_one(policy):
    with pytest.raises(UserError, match="rng: expected a numpy.random.Generator"):
        policy.act(frames(), 0.5, rng=7)
    actions = policy.act(frames(50), 1, rng=np.random.default_rng(1))
    assert actions.shape == (50,) and set(actions.tolist()) <= {0, 1, 2}


@pytest.mark.parametrize("text, message", [
    ("0", "must be positive, got 0"), ("-2", "must be positive, got -2"), ("x", "not a count: 'x'"),
    ("1.5", "not a whole number: '1.5'"),
])
def test_the_command_line_counts_go_through_the_shared_check(text, message):
    with pytest.raises(UserError, match=message):
        checks.positive_count(text, text=True)
    assert checks.positive_count("10k", text=True) == 10_000
    assert checks.frame_count("10M", text=True) == 10_000_000
    with pytest.raises(UserError, match="at most 1e\\+12 frames"):
        checks.frame_count(10**12 + 1)
