"""`atari-dqn plot`: the figures are drawn from the run's own files and hold what they claim."""

import csv
import gzip
import json
import math
from importlib import resources

import numpy as np
import pytest
import torch
from test_resume import small_config

from atari_dqn.cli import main
from atari_dqn.config import make_config, save_config
from atari_dqn.runs.train import Trainer
from atari_dqn.views.statistics import GRID_POINTS, moving_average, t975

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    """Three real Catch runs that differ only in their seed, and one with another batch size."""
    root = tmp_path_factory.mktemp("plots")
    runs = []
    for seed, batch in ((0, 8), (1, 8), (2, 8), (0, 16)):
        run = root / f"seed{seed}-batch{batch}"
        config = small_config(seed=seed, batch_size=batch, total_frames=4 * 800, log_period_steps=100)
        Trainer(config, run, torch.device("cpu"), progress=False, tensorboard=False).run()
        runs.append(run)
    return runs


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _plot(capsys, *argv):
    assert main(["plot", *map(str, argv)]) == 0
    return capsys.readouterr()


def test_the_curves_are_the_run_s_own_numbers(seeds, tmp_path, capsys):
    out = _plot(capsys, seeds[0], "--out", tmp_path).out
    for suffix in ("score", "avg-q", "eval", "loss", "epsilon"):
        path = tmp_path / f"Catch-{suffix}.png"
        assert f"wrote {path}" in out and path.read_bytes()[:8] == PNG_MAGIC
    data = json.loads((tmp_path / "Catch-curves.json").read_text())
    (group,) = data["groups"]
    (run,) = group["runs"]
    episodes, train = _rows(seeds[0] / "episodes.csv"), _rows(seeds[0] / "train.csv")
    assert len(episodes) > 10 and len(train) > 5
    assert run["frames"] == [float(r["frames"]) for r in episodes]
    assert run["score"] == [float(r["score"]) for r in episodes]
    scores = np.array(run["score"])
    assert run["moving_average"][-1] == pytest.approx(scores[-100:].mean())
    assert run["heldout_max_q"]["values"] == [float(r["heldout_max_q"]) if r["heldout_max_q"] else None
                                              for r in train]
    assert run["epsilon"]["frames"] == [float(r["frames"]) for r in train]
    assert data["x_unit"] == "emulator frames" and data["protocol"] == ["nature"]


def test_seeds_are_drawn_as_their_mean_with_the_95_percent_interval(seeds, tmp_path, capsys):
    _plot(capsys, *seeds[:3], "--out", tmp_path)
    data = json.loads((tmp_path / "Catch-curves.json").read_text())
    (group,) = data["groups"]
    band = group["bands"]["moving_average"]
    curves = []
    for run in seeds[:3]:
        rows = _rows(run / "episodes.csv")
        frames = np.array([float(r["frames"]) for r in rows])
        scores = np.array([float(r["score"]) for r in rows])
        trailing = np.array([scores[max(0, i - 99):i + 1].mean() for i in range(len(scores))])  # by hand
        curves.append((frames, trailing))
    grid = np.linspace(max(f[0] for f, _ in curves), min(f[-1] for f, _ in curves), GRID_POINTS)
    values = np.stack([np.interp(grid, f, v) for f, v in curves])
    half = 4.303 * values.std(axis=0, ddof=1) / math.sqrt(3)  # Student's t, 2 degrees of freedom
    assert band["seeds"] == 3
    assert np.allclose(band["frames"], grid)
    assert np.allclose(band["mean"], values.mean(axis=0))
    assert np.allclose(band["low"], values.mean(axis=0) - half) and np.allclose(band["high"], values.mean(axis=0) + half)
    assert "seeds 0, 1, 2" in group["label"]


def test_different_settings_get_a_legend_that_says_what_differs(seeds, tmp_path, capsys):
    _plot(capsys, seeds[0], seeds[1], seeds[3], "--out", tmp_path)
    labels = [g["label"] for g in json.loads((tmp_path / "Catch-curves.json").read_text())["groups"]]
    assert labels == ["batch_size=8 (seeds 0, 1)", "batch_size=16 (seed 0)"]


def _fake_run(path, game="demon_attack", episodes="frames,steps,updates,env,score,length_frames\n"):
    path.mkdir()
    save_config(make_config("nature", {"game": game}), path / "config.json")
    (path / "episodes.csv").write_text(episodes)
    return path


def test_the_score_plot_carries_the_published_scores_and_dopamine_s_curve(tmp_path, capsys):
    rows = "".join(f"{f},{f // 4},0,0,{150 + f / 1e4},{4000}\n" for f in range(100_000, 3_000_001, 100_000))
    run = _fake_run(tmp_path / "demon", episodes="frames,steps,updates,env,score,length_frames\n" + rows)
    _plot(capsys, run)
    data = json.loads((run / "plots" / "DemonAttack-curves.json").read_text())
    assert data["references"] == {"random": 152.1, "human": 1971.0,
                                  "Nature DQN (Mnih et al. 2015, 200M frames)": 9711.0}
    table = resources.files("atari_dqn").joinpath("data", "dopamine_curves.csv.gz")
    with table.open("rb") as raw, gzip.open(raw, "rt") as f:
        published = [r for r in csv.DictReader(f) if r["game"] == "demon_attack" and r["agent"] == "DQN"]
    dopamine = data["dopamine"]["DQN"]
    assert "sticky actions" in dopamine["label"] and "training returns" in dopamine["label"]
    assert dopamine["frames"] == [float(r["frames"]) for r in published[:3]]  # up to the run's 3M frames
    assert dopamine["mean"] == [float(r["mean"]) for r in published[:3]]


def test_a_run_still_training_or_cut_short_is_read_as_far_as_it_goes(tmp_path, capsys):
    header = "frames,steps,updates,env,score,length_frames\n"
    run = _fake_run(tmp_path / "r", episodes=header + "400,100,0,0,5.0,400\n800,200,0,1,7.0,400\n1200,30")
    (run / "train.csv").write_bytes(b"")  # created, nothing written yet
    captured = _plot(capsys, run)
    data = json.loads((run / "plots" / "DemonAttack-curves.json").read_text())
    assert data["groups"][0]["runs"][0]["score"] == [5.0, 7.0]
    assert "1 CSV row(s) left out" in captured.err


def test_a_game_without_published_scores_is_drawn_with_a_note(tmp_path, capsys):
    run = _fake_run(tmp_path / "c", game="catch")
    err = _plot(capsys, run).err
    assert "no published scores for Catch" in err
    assert json.loads((run / "plots" / "Catch-curves.json").read_text())["references"] is None


@pytest.mark.parametrize("setup, message", [
    (lambda p: p.mkdir(), "is not a run directory (it has no config.json)"),
    (lambda p: None, "is not a run directory"),
    (lambda p: (p.mkdir(), (p / "config.json").write_text("{")), "is not a readable run config"),
    (lambda p: (p.mkdir(), (p / "config.json").write_text('{"gama": 1}')), "does not know: 'gama'"),
])
def test_bad_input_is_one_line(tmp_path, capsys, setup, message):
    path = tmp_path / "run"
    setup(path)
    assert main(["plot", str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.splitlines()) == 1


def test_moving_average_and_t_quantiles():
    assert moving_average(np.array([1.0, 3.0, 5.0]), window=2).tolist() == [1.0, 2.0, 4.0]
    assert t975(2) == 4.303 and t975(1000) == 1.96


def test_runs_of_different_agents_are_named_by_agent_and_what_each_changed():
    """nature and double with the same --set, and a plain rainbow: each legend names its agent and
    only the settings its run changed from that agent's preset, not every setting the presets differ in."""
    from types import SimpleNamespace

    from atari_dqn.config import make_config
    from atari_dqn.views.plots import group_labels

    change = {"epsilon_decay_after_replay_start_steps": 100_000}
    runs = [SimpleNamespace(config=make_config("nature", change)), SimpleNamespace(config=make_config("double", change)),
            SimpleNamespace(config=make_config("rainbow", {"seed": 3}))]
    assert group_labels([[run] for run in runs]) == [
        "nature, epsilon_decay_after_replay_start_steps=100000 (seed 0)",
        "double, epsilon_decay_after_replay_start_steps=100000 (seed 0)", "rainbow (seed 3)"]


def test_every_distributional_preset_has_its_dopamine_curve():
    from atari_dqn.views.plots import DOPAMINE_AGENT, dopamine_curve

    # each paper's agent beside Dopamine's own version of it (Dopamine has one Rainbow for both)
    counterpart = {"c51": "C51", "qrdqn": "QR-DQN", "iqn": "IQN", "rainbow": "Rainbow", "dopamine-rainbow": "Rainbow"}
    curves = {}
    for preset, agent in counterpart.items():
        assert DOPAMINE_AGENT[preset] == agent, preset
        curve = dopamine_curve("demon_attack", agent)
        assert curve is not None and len(curve["frames"]) == 200, preset  # 200 iterations of 1M frames
        curves[agent] = tuple(curve["mean"])
    assert len(set(curves.values())) == 4  # four different agents' curves, not one read four times


# ----------------------------------------------------------------- too little data to draw a curve
TRAIN_HEADER = "frames,steps,updates,loss,mean_q,heldout_max_q,epsilon,frames_per_s\n"
EPISODES_HEADER = "frames,steps,updates,env,score,length_frames\n"


def _catch_run(path, episodes="", train=""):
    """A Catch run directory written by hand: its config.json and the CSV rows given (after the headers)."""
    path.mkdir()
    save_config(make_config("nature", {"game": "catch"}), path / "config.json", num_actions=3)
    (path / "episodes.csv").write_text(EPISODES_HEADER + episodes)
    (path / "train.csv").write_text(TRAIN_HEADER + train)
    return path


def _drawn_figures(monkeypatch, runs, out):
    """Draw `runs` and keep each figure (by file name) as it is saved; and the warnings."""
    from atari_dqn.runs.rundata import load_run
    from atari_dqn.views import plots

    figures, warnings = {}, []
    save = plots._save
    monkeypatch.setattr(plots, "_save", lambda fig, path: figures.setdefault(path.name, fig) and save(fig, path))
    plots.plot_runs([load_run(run) for run in runs], out, warn=warnings.append)
    return figures, warnings


def _legend(fig) -> list[str]:
    legend = fig.axes[0].get_legend()
    return [] if legend is None else [t.get_text() for t in legend.get_texts()]


def _data_lines(fig):
    return [line for line in fig.axes[0].get_lines()
            if len(line.get_ydata()) and np.isfinite(np.asarray(line.get_ydata(), dtype=float)).any()]


def test_a_header_only_csv_draws_no_curve_and_says_not_enough_data_yet(tmp_path, monkeypatch):
    run = _catch_run(tmp_path / "r")
    figures, warnings = _drawn_figures(monkeypatch, [run], tmp_path / "out")
    for name in ("Catch-score.png", "Catch-avg-q.png", "Catch-loss.png", "Catch-epsilon.png", "Catch-eval.png"):
        fig = figures[name]
        assert _legend(fig) == [], name  # no legend naming a line that is not drawn
        assert _data_lines(fig) == [], name
        assert any("not enough data yet" in t.get_text() for t in fig.axes[0].texts), name
        said = [w for w in warnings if name in w]
        assert len(said) == 1 and "not enough data yet" in said[0] and str(run) in said[0], (name, warnings)
    assert all(len(w.splitlines()) == 1 for w in warnings)


def test_the_plot_command_says_not_enough_data_yet(tmp_path, capsys):
    run = _catch_run(tmp_path / "r", episodes="400,100,0,0,5.0,400\n800,200,0,0,6.0,400\n")
    err = _plot(capsys, run).err
    for name in ("Catch-avg-q.png", "Catch-loss.png", "Catch-epsilon.png"):
        assert f"{name}: not enough data yet" in err, err
    assert "Catch-score.png: not enough data yet" not in err


def test_a_column_logged_empty_so_far_is_not_enough_data(tmp_path, monkeypatch):
    """Before replay starts train.csv has rows, but no loss and no held-out max-Q in them."""
    run = _catch_run(tmp_path / "r", train="400,100,0,,,,1.0,100\n800,200,0,,,,1.0,100\n")
    figures, warnings = _drawn_figures(monkeypatch, [run], tmp_path / "out")
    for name in ("Catch-avg-q.png", "Catch-loss.png"):
        assert _legend(figures[name]) == [] and _data_lines(figures[name]) == [], name
        assert any(name in w and "not enough data yet" in w for w in warnings), name
    assert _legend(figures["Catch-epsilon.png"]) == ["nature (seed 0)"]
    assert not any("Catch-epsilon.png" in w for w in warnings)


def test_a_single_logged_point_is_drawn_with_a_marker(tmp_path, monkeypatch):
    run = _catch_run(tmp_path / "r", episodes="400,100,0,0,5.0,400\n", train="400,100,1,0.5,0.1,0.2,1.0,100\n")
    figures, warnings = _drawn_figures(monkeypatch, [run], tmp_path / "out")
    for name in ("Catch-score.png", "Catch-avg-q.png", "Catch-loss.png", "Catch-epsilon.png"):
        fig = figures[name]
        assert _legend(fig) == ["nature (seed 0)"], name
        (line,) = [line for line in _data_lines(fig) if line.get_label() == "nature (seed 0)"]
        assert line.get_marker() not in ("None", "", None, " "), name  # one point: a line alone draws nothing
        lo, hi = fig.axes[0].get_xlim()
        assert lo <= 0.0004 <= hi and hi - lo > 0.0004 / 2, (name, lo, hi)  # the point, on a span from 0
    assert not any("not enough data" in w and "Catch-eval.png" not in w for w in warnings), warnings


def test_a_seed_without_data_leaves_its_group_in_the_legend_and_is_named(tmp_path, monkeypatch):
    one = _catch_run(tmp_path / "s0", train="400,100,1,0.5,0.1,0.2,1.0,100\n800,200,2,0.4,0.1,0.2,0.9,100\n")
    two = _catch_run(tmp_path / "s1")
    config = json.loads((two / "config.json").read_text())
    (two / "config.json").write_text(json.dumps({**config, "seed": 1}))
    figures, warnings = _drawn_figures(monkeypatch, [one, two], tmp_path / "out")
    assert _legend(figures["Catch-loss.png"]) == ["nature (seeds 0, 1)"]
    assert any("Catch-loss.png" in w and str(two) in w and "not enough data yet" in w for w in warnings)
    assert not any("Catch-loss.png" in w and str(one) in w for w in warnings)
