"""Evaluation refuses weights that do not fit the game, at once (ale-py would wait forever)."""

import subprocess
import sys

import pytest

from atari_dqn.cli import main
from atari_dqn.config import make_config
from atari_dqn.learning.networks import QNetwork
from atari_dqn.runs.checkpoint import MODEL_FORMAT, save_model


def test_eval_of_weights_for_another_action_count_is_one_line_not_a_hang(tmp_path, cli_env):
    model = tmp_path / "wrong.safetensors"
    save_model(model, QNetwork(18), make_config(), 18)  # DemonAttack has 6 actions
    proc = subprocess.run([sys.executable, "-m", "atari_dqn.cli", "eval", str(model), "--episodes", "1",
                           "--device", "cpu"], env=cli_env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and "18 actions" in lines[0] and "demon_attack has 6" in lines[0]


@pytest.mark.parametrize("count", ["-1", "0", "19"])
def test_a_model_file_with_an_impossible_action_count_is_refused(tmp_path, capsys, count):
    import json

    import torch
    from safetensors.torch import save_file

    path = tmp_path / "m.safetensors"
    save_file({"w": torch.zeros(1)}, str(path), metadata={"format": MODEL_FORMAT, "num_actions": count,
                                                          "config": json.dumps(make_config().to_dict())})
    assert main(["eval", str(path), "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert "damaged metadata" in err and len(err.splitlines()) == 1


# ----------------------------------------------------------------- episode i is episode i
def _catch_network(**settings):
    """A fixed, untrained network for catch (3 actions) and its config; eval mode, as a policy plays."""
    import torch

    from atari_dqn.learning.networks import build_network

    config = make_config("nature", {"game": "catch", "precision": "fp32", **settings})
    torch.manual_seed(11)
    return build_network(config, 3), config


def _played(network, config, episodes, seed, epsilon, monkeypatch=None, envs=None):
    import atari_dqn.runs.evaluate as evaluation

    if envs is not None:
        monkeypatch.setattr(evaluation, "MAX_EVAL_ENVS", envs)
    result = evaluation.evaluate(network, config, episodes=episodes, epsilon=epsilon, seed=seed)
    assert len(result.scores) == len(result.lengths_frames) == episodes
    return list(zip(result.scores, result.lengths_frames))


@pytest.mark.parametrize("seed", [0, 5])
def test_episode_i_is_the_same_whatever_the_episode_count(seed):
    """The user's report: `--episodes 2` and `--episodes 1` played different first episodes. Here 1, 3
    and 9 episodes (9 on 8 envs): the first episodes agree, score and length in frames."""
    network, config = _catch_network()
    one, three, nine = (_played(network, config, n, seed, epsilon=0.5) for n in (1, 3, 9))
    assert three[:1] == one and nine[:3] == three
    assert len(set(nine)) > 1  # the ε draws do decide the scores here


def test_episode_i_is_the_same_however_many_envs_play(monkeypatch):
    """Nine episodes on 8, 3 and 1 envs: the same nine, in episode order (not the order they ended)."""
    network, config = _catch_network()
    eight = _played(network, config, 9, 3, 0.5, monkeypatch, envs=8)
    assert _played(network, config, 9, 3, 0.5, monkeypatch, envs=3) == eight
    assert _played(network, config, 9, 3, 0.5, monkeypatch, envs=1) == eight


@pytest.mark.parametrize("settings", [{"noisy": True, "noisy_eval": "noise", "epsilon_start": 0.0,
                                       "epsilon_end": 0.0},
                                      {"distribution": "iqn", "iqn_acting_tau_samples": 2}],
                         ids=["noisy", "iqn"])
def test_a_stochastic_network_s_episode_i_is_the_same_whatever_the_count(monkeypatch, settings):
    """Fresh noise (or IQN's acting fractions) each step, drawn for each episode alone: episode i's
    noise does not depend on which other episodes share the forward pass."""
    network, config = _catch_network(**settings)
    assert network.stochastic
    one = _played(network, config, 1, 2, 0.0)
    nine = _played(network, config, 9, 2, 0.0)
    assert nine[:1] == one
    assert _played(network, config, 9, 2, 0.0, monkeypatch, envs=2) == nine
    assert len(set(nine)) > 1  # the noise does decide the scores here


def test_each_episode_is_reported_as_it_ends_with_its_index(monkeypatch):
    import atari_dqn.runs.evaluate as evaluation

    network, config = _catch_network()
    seen = []
    result = evaluation.evaluate(network, config, episodes=11, epsilon=0.5, seed=1,
                                 on_episode=lambda i, score, frames: seen.append((i, score, frames)))
    assert sorted(i for i, _, _ in seen) == list(range(11))
    assert [(s, f) for _, s, f in sorted(seen)] == list(zip(result.scores, result.lengths_frames))


def test_inspect_plays_the_episodes_eval_plays():
    """`inspect --seed S` and `eval --seed S` play the same episode i (a network without noise)."""
    from pathlib import Path

    import torch

    from atari_dqn.api import Policy
    from atari_dqn.views.inspection import record

    network, config = _catch_network()
    policy = Policy(network, config, 3, Path("m.safetensors"), None, None, torch.device("cpu"))
    rec = record(policy, episodes=3, epsilon=0.5, seed=4)
    assert rec.scores == [s for s, _ in _played(network, config, 3, 4, 0.5)]
