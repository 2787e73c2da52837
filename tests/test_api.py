"""The Python API: the README's example runs as written, and each function does what the command does."""

import re
from pathlib import Path

import numpy as np
import pytest

from atari_dqn import api
from atari_dqn.errors import UserError

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_python_blocks():
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_the_readme_example_runs_as_written(tmp_path, monkeypatch, capsys):
    blocks = readme_python_blocks()
    assert blocks, "the README shows no Python example"
    monkeypatch.chdir(tmp_path)
    for block in blocks:
        exec(compile(block, "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert (tmp_path / "runs" / "catch-api" / "model.safetensors").exists()
    assert re.search(r"trained \d[\d,]* frames, \d[\d,]* updates; mean score -?\d", out), out


def test_train_resume_load_and_act(tmp_path):
    config = api.make_config("nature", game="Catch", total_frames=4 * 600, num_envs=2,
                                   replay_start_steps=300, replay_capacity_steps=4_000, batch_size=8,
                                   checkpoint_period_frames=10**9, eval_period_frames=0)
    assert config.game == "catch"
    run = tmp_path / "run"
    first = api.train(config, run, device="cpu", progress=False, tensorboard=False)
    assert first.frames == 2_400 and first.updates > 0 and not first.stopped_early
    with pytest.raises(UserError, match="already exists"):
        api.train(config, run, device="cpu", progress=False)
    longer = api.resume(run, total_frames=4 * 800, device="cpu", progress=False, tensorboard=False)
    assert longer.frames == 3_200 and longer.updates > first.updates
    policy = api.load_policy(run, device="cpu")
    assert policy.frames == 3_200 and policy.updates == longer.updates and policy.num_actions == 3
    observations = np.random.default_rng(0).integers(0, 256, (5, 4, 84, 84), dtype=np.uint8)
    q = policy.q_values(observations)
    assert q.shape == (5, 3) and q.dtype == np.float32
    assert np.array_equal(policy.act(observations), q.argmax(axis=1))
    explored = policy.act(observations, epsilon=1.0, rng=np.random.default_rng(1))
    assert explored.shape == (5,) and set(explored) <= {0, 1, 2}
    result = api.evaluate(policy, episodes=3, epsilon=0.0)
    assert len(result.scores) == 3 and result.epsilon == 0.0


def test_bad_input_raises_user_error():
    with pytest.raises(UserError, match="unknown game"):
        api.make_config(game="pongg")
    with pytest.raises(UserError, match="batch_sise"):
        api.make_config(batch_sise=3)
    with pytest.raises(UserError, match="no run directory or model file"):
        api.load_policy("/nonexistent/model.safetensors")
    with pytest.raises(UserError, match="unknown device"):
        api.resolve_device("tpu")
