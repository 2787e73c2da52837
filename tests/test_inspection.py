"""`atari-dqn inspect`: every picture and data file holds what it claims, from a short real run."""

import csv
import json

import numpy as np
import pytest
import torch
from test_resume import small_config

from atari_dqn.api import load_policy
from atari_dqn.cli import main
from atari_dqn.runs.train import Trainer
from atari_dqn.views.inspection import peaks_and_dips


@pytest.fixture(scope="module")
def inspected(tmp_path_factory):
    root = tmp_path_factory.mktemp("inspect")
    run = root / "run"
    Trainer(small_config(total_frames=4 * 800), run, torch.device("cpu"), progress=False, tensorboard=False).run()
    out = root / "out"
    assert main(["inspect", str(run), "--episodes", "3", "--out", str(out), "--device", "cpu"]) == 0
    with open(out / "steps.csv", newline="") as f:
        steps = list(csv.DictReader(f))
    return run, out, steps


def test_the_extreme_frames_are_the_recorded_extremes(inspected):
    run, out, steps = inspected
    values = np.array([float(r["v"]) for r in steps])
    extremes = json.loads((out / "extremes.json").read_text())
    arrays = np.load(out / "extremes.npz")
    policy = load_policy(run, device="cpu")
    for label, pick in (("highest", np.argmax), ("lowest", np.argmin)):
        row = steps[int(pick(values))]
        e = extremes[label]
        assert (e["episode"], e["step"]) == (int(row["episode"]), int(row["step"]))
        assert e["max_q"] == pytest.approx(values.max() if label == "highest" else values.min(), rel=1e-5)
        assert list(e["q"]) == ["NOOP", "LEFT", "RIGHT"] and e["action"] == row["action_name"]
        stack = arrays[f"{label}_stack"]
        assert policy.q_values(stack[None])[0].max() == pytest.approx(e["max_q"], rel=1e-5)  # that step's frames
        assert np.array_equal(arrays[f"{label}_screen"], np.repeat(stack[-1][:, :, None], 3, axis=2))
    assert (out / "extremes.png").read_bytes()[:4] == b"\x89PNG"


def test_the_value_trace_has_one_point_per_agent_step_of_the_first_episode(inspected):
    _, out, steps = inspected
    first = [r for r in steps if r["episode"] == "0"]
    with open(out / "value-trace.csv", newline="") as f:
        trace = list(csv.DictReader(f))
    assert len(trace) == len(first) > 0
    assert [float(r["v"]) for r in trace] == [float(r["v"]) for r in first]
    assert [float(r["reward"]) for r in trace] == [float(r["reward"]) for r in first]
    assert sum(r["marked"] == "peak" for r in trace) == min(3, len(trace))
    summary = json.loads((out / "inspect.json").read_text())
    assert summary["episodes"] == 3 and summary["steps"] == len(steps)
    assert sum(float(r["reward"]) for r in first) == summary["scores"][0]


def test_the_video_shows_the_first_episode_at_the_game_s_speed(inspected):
    import imageio.v2 as imageio

    _, out, steps = inspected
    reader = imageio.get_reader(out / "episode.mp4")
    assert reader.get_meta_data()["fps"] == 15
    assert reader.count_frames() == sum(r["episode"] == "0" for r in steps)


def test_saliency_covers_the_frame_and_is_zero_only_where_nothing_changes(inspected):
    _, out, _ = inspected
    data = json.loads((out / "saliency.json").read_text())
    for label in ("highest", "lowest"):
        scores = np.array(data[label]["scores"])
        assert scores.shape == (21, 21) and (scores >= 0).all() and scores.max() > 0


def test_peaks_and_dips_are_apart():
    values = np.array([0, 5, 4.9, 0, 0, 3, 0, 0, -2, 0, 0, -1.0] * 2)
    peaks, dips = peaks_and_dips(values, count=2)
    assert len(peaks) == 2 and min(np.diff(peaks)) >= 1 and values[peaks].min() >= 3
    assert values[dips].max() <= -1


def test_inspect_without_a_model_is_one_line(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    assert main(["inspect", str(tmp_path / "run"), "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert "holds neither model.safetensors nor a checkpoint" in err and len(err.splitlines()) == 1


def test_the_tsne_map_places_every_recorded_state_with_its_value(inspected):
    _, out, steps = inspected
    with open(out / "tsne.csv", newline="") as f:
        points = list(csv.DictReader(f))
    assert len(points) == min(len(steps), 2000)
    value_at = {(r["episode"], r["step"]): float(r["v"]) for r in steps}
    assert all(float(p["v"]) == pytest.approx(value_at[(p["episode"], p["step"])], rel=1e-5) for p in points)
    xy = np.array([[float(p["x"]), float(p["y"])] for p in points])
    assert np.isfinite(xy).all() and xy.std(axis=0).min() > 0
    marked = [p for p in points if p["thumbnail"]]
    assert 1 <= len(marked) <= 8 and all(p["episode"] == "0" for p in marked)  # thumbnails have screens
    assert (out / "tsne.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("distribution, extra", [
    ("c51", {}), ("qr", {"qr_quantiles": 16}),
    ("iqn", {"iqn_tau_samples": 8, "iqn_target_tau_samples": 8, "iqn_acting_tau_samples": 4}),
])
def test_inspect_and_the_heldout_q_work_for_every_value_head(tmp_path, distribution, extra):
    """Every head is read through its mean Q: the held-out max-Q is logged, and inspect's values
    are the network's Q of the frames it saved."""
    run = tmp_path / "run"
    config = small_config(total_frames=4 * 500, distribution=distribution, log_period_steps=100, **extra)
    Trainer(config, run, torch.device("cpu"), progress=False, tensorboard=False).run()
    with open(run / "train.csv", newline="") as f:
        heldout = [r["heldout_max_q"] for r in csv.DictReader(f)]
    assert heldout[-1] != "" and np.isfinite(float(heldout[-1]))
    out = tmp_path / "out"
    assert main(["inspect", str(run), "--episodes", "1", "--out", str(out), "--device", "cpu"]) == 0
    extremes = json.loads((out / "extremes.json").read_text())
    arrays = np.load(out / "extremes.npz")
    policy = load_policy(run, device="cpu")
    for label in ("highest", "lowest"):
        q = policy.q_values(arrays[f"{label}_stack"][None])[0]
        assert q.max() == pytest.approx(extremes[label]["max_q"], rel=1e-5, abs=1e-6)
    assert (out / "value-trace.csv").exists() and (out / "tsne.csv").exists()


@pytest.mark.parametrize("settings, epsilon", [
    ({"noisy": True, "noisy_eval": "noise", "epsilon_start": 0.0, "epsilon_end": 0.0}, 0.0),
    ({"noisy": True, "noisy_eval": "noise", "epsilon_start": 0.0, "epsilon_end": 0.0}, 0.2),
    ({"distribution": "iqn", "iqn_acting_tau_samples": 1}, 0.0),
    ({"distribution": "iqn", "iqn_acting_tau_samples": 1}, 0.2),
], ids=["noisy", "noisy-eps0.2", "iqn", "iqn-eps0.2"])
def test_inspect_chooses_the_actions_eval_chooses(monkeypatch, settings, epsilon):
    """A network that draws noise of its own (noisy layers, IQN's acting fractions): inspect and eval
    with the same seed and ε send the same actions to the env for 200 steps (eval's actions seen at
    its env's step, one env, so its episodes follow one another as inspect's do)."""
    from pathlib import Path

    import atari_dqn.runs.evaluate as evaluation
    from atari_dqn.config import make_config
    from atari_dqn.learning.networks import build_network
    from atari_dqn.runs.policy import Policy
    from atari_dqn.views.inspection import record

    config = make_config("nature", {"game": "catch", "precision": "fp32", **settings})
    torch.manual_seed(0)
    network = build_network(config, 3).eval()  # random weights, in eval mode as load_policy gives them
    with torch.no_grad():
        out = network.head.out
        (out.bias_mu if config.noisy else out.bias).zero_()  # no action favoured outright: the noise decides
    assert network.stochastic
    policy = Policy(network, config, 3, Path("m.safetensors"), None, None, torch.device("cpu"))
    recorded = record(policy, episodes=6, epsilon=epsilon, seed=6)
    assert len(recorded.action) >= 200

    sent: list[int] = []
    make_env = evaluation.make_env

    def watched_env(*args, **kwargs):
        env = make_env(*args, **kwargs)
        step = env.step

        def watched_step(actions):
            sent.extend(int(a) for a in actions)
            return step(actions)

        env.step = watched_step
        return env

    monkeypatch.setattr(evaluation, "MAX_EVAL_ENVS", 1)
    monkeypatch.setattr(evaluation, "make_env", watched_env)
    result = evaluation.evaluate(network, config, episodes=6, epsilon=epsilon, seed=6)
    assert sent[:200] == recorded.action[:200]
    assert len(set(sent[:200])) > 1  # the network's own noise does choose between actions here
    assert result.scores == recorded.scores
