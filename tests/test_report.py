"""`atari-dqn report`: one page per run that opens with no network and shows what it claims."""

import html
import json
import shutil
import subprocess
import time

import numpy as np
import pytest
import torch
from test_plots import _fake_run
from test_resume import small_config

from atari_dqn.cli import main
from atari_dqn.runs.train import Trainer
from atari_dqn.runs.rundata import load_run
from atari_dqn.views.statistics import duration, iqm, median_of_game_means, stratified_bootstrap_ci, training_seconds


@pytest.fixture(scope="module")
def reported(tmp_path_factory):
    """A short real Catch run, evaluated and inspected, and its report."""
    root = tmp_path_factory.mktemp("report")
    run = root / "run"
    config = small_config(total_frames=4 * 800, batch_size=16)
    trainer = Trainer(config, run, torch.device("cpu"), progress=False, tensorboard=False)
    started = time.monotonic()
    trainer.run()
    (root / "run-seconds").write_text(str(time.monotonic() - started))
    assert main(["eval", str(run), "--episodes", "3", "--device", "cpu"]) == 0
    assert main(["inspect", str(run), "--device", "cpu"]) == 0
    assert main(["report", str(run)]) == 0
    return run, run / "report" / "index.html"


def test_the_page_says_what_was_trained_and_how_it_scored(reported):
    run, page = reported
    text = page.read_text()
    assert "Catch" in text and "nature preset" in text and "3,200 frames" in text
    assert "<td>batch_size</td><td>16</td><td>32</td>" in text  # a setting changed from the preset
    evaluation = json.loads(next(run.glob("eval-*.json")).read_text())
    assert f"{evaluation['mean']:.1f} ± {evaluation['std']:.1f}" in text and "3 episodes" in text
    for name in ("extremes.png", "value-trace.png", "saliency.png", "episode.mp4"):
        assert f'run1/{name}"' in text and (page.parent / "run1" / name).is_file()
    assert "Inspected: 1 episode(s)" in text and "(3,200 frames)" in text
    assert 'src="curves/Catch-score.png"' in text and (page.parent / "curves" / "Catch-score.png").is_file()
    assert "http://" not in text and "https://" not in text  # nothing to fetch


def test_the_page_says_how_long_the_run_trained(reported):
    run, page = reported
    seconds = training_seconds(**{k: v for k, v in load_run(run).train.items() if k in ("frames", "frames_per_s")})
    elapsed = float((run.parent / "run-seconds").read_text())
    # the logged windows cover the loop from its first step to its last row: most of run(), never more
    assert 0.5 * elapsed <= seconds <= elapsed
    assert f"<td>training time</td><td>about {duration(seconds)} of wall time" in page.read_text()


def test_training_seconds_sums_each_row_s_frames_over_its_rate():
    frames, rates = np.array([10.0, 20, 30, 40]), np.array([10.0, 5, np.nan, 10])
    assert training_seconds(frames, rates) == pytest.approx(1 + 2 + 1)  # a row without a rate is left out
    assert training_seconds(np.array([]), np.array([])) is None
    assert duration(600) == "10 min" and duration(5 * 3600) == "5.0 h"


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium here (.ci/run installs it: apt-get install -y chromium)")
def test_the_page_renders_in_a_real_browser_with_every_picture_and_the_video(reported, tmp_path):
    _, page = reported
    common = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--hide-scrollbars",
              f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run(common + ["--virtual-time-budget=20000", "--dump-dom", page.as_uri()],
                         capture_output=True, text=True, timeout=180).stdout
    check = json.loads(dom.split('<pre id="page-check" hidden="">')[1].split("</pre>")[0])
    assert check["images"] >= 8 and check["broken"] == [], check
    assert check["videos"] == 1 and check["badVideos"] == [], check
    assert check["errors"] == "", check
    shot = tmp_path / "report.png"
    subprocess.run(common + ["--window-size=1200,2000", f"--screenshot={shot}", page.as_uri()],
                   capture_output=True, timeout=180)
    assert shot.read_bytes()[:4] == b"\x89PNG" and shot.stat().st_size > 20_000


def _evaluated(path, game, mean):
    run = _fake_run(path, game=game)
    (run / "eval-nature-eps0.05-30ep-seed0.json").write_text(json.dumps({
        "protocol": {"name": "nature"}, "scores": [mean] * 30, "mean": mean, "std": 0.0, "epsilon": 0.05}))
    return run


def test_runs_of_several_games_get_the_aggregate_table(tmp_path, capsys):
    runs = [_evaluated(tmp_path / "d1", "demon_attack", 1971.0), _evaluated(tmp_path / "d2", "demon_attack", 152.1),
            _evaluated(tmp_path / "p1", "pong", 14.6)]
    assert main(["report", *map(str, runs), "--out", str(tmp_path / "page")]) == 0
    text = (tmp_path / "page" / "index.html").read_text()
    assert "Across games" in text and "100.0%" in text and "0.0%" in text
    assert "interquartile mean (IQM)" in text and "stratified bootstrap" in text


def test_iqm_median_and_their_intervals():
    games = [np.array([0.0, 10.0, 20.0, 30.0]), np.array([100.0, 200.0, 300.0, 400.0])]
    pooled = np.sort(np.concatenate(games))  # 8 scores: trim 2 from each end
    assert iqm(games) == pytest.approx(pooled[2:6].mean())
    assert median_of_game_means(games) == pytest.approx(np.median([15.0, 250.0]))
    low, high = stratified_bootstrap_ci(games, iqm, reps=500)
    assert low < iqm(games) < high
    same = [np.full(5, 7.0), np.full(3, 9.0)]  # nothing to resample: the interval is the point
    assert stratified_bootstrap_ci(same, median_of_game_means, reps=50) == (8.0, 8.0)


def test_a_report_of_something_that_is_not_a_run_is_one_line(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "is not a run directory" in err and len(err.splitlines()) == 1


# ----------------------------------------------------------------- damaged and partial evaluation files
EVAL_NAME = "eval-nature-eps0.05-30ep-seed0.json"
GOOD_EVAL = {"protocol": {"name": "nature"}, "scores": [3.0] * 30, "mean": 3.0, "std": 0.0, "epsilon": 0.05}


def _report(run, tmp_path, capsys):
    assert main(["report", str(run), "--out", str(tmp_path / "page")]) == 0
    return html.unescape((tmp_path / "page" / "index.html").read_text()), capsys.readouterr().err


@pytest.mark.parametrize("content, why", [
    ('{"protocol": {"name": "nature"}, "scores": [1.0, 2', "not valid JSON"),  # cut short
    ("", "empty"),
    ("[1, 2]", "not an evaluation result"),
    (json.dumps({"protocol": {"name": "nature"}, "epsilon": 0.05}), "no 'scores', 'mean', 'std'"),
    (json.dumps({**GOOD_EVAL, "mean": "high"}), "'mean' is not a number"),
    (json.dumps({**GOOD_EVAL, "scores": []}), "'scores' is not a list of numbers"),
    (json.dumps({**GOOD_EVAL, "protocol": "nature"}), "'protocol' has no name"),
])
def test_a_damaged_evaluation_is_named_as_damaged_not_as_missing(tmp_path, capsys, content, why):
    run = _fake_run(tmp_path / "r", game="catch")
    (run / EVAL_NAME).write_text(content)
    text, err = _report(run, tmp_path, capsys)
    assert "No final evaluation yet" not in text
    assert EVAL_NAME in text and "damaged" in text and why in text
    (line,) = [line for line in err.splitlines() if EVAL_NAME in line]
    assert "damaged" in line and why in line and str(run / EVAL_NAME) in line


def test_a_damaged_evaluation_beside_a_readable_one_shows_the_readable_one_and_says_so(tmp_path, capsys):
    run = _fake_run(tmp_path / "r", game="catch")
    (run / "eval-nature-eps0.05-10ep-seed0.json").write_text(json.dumps({**GOOD_EVAL, "scores": [3.0] * 10}))
    (run / EVAL_NAME).write_text('{"protocol": {"name": "nat')  # the newer, longer one: cut short
    text, err = _report(run, tmp_path, capsys)
    assert "3.0 ± 0.0" in text and "10 episodes" in text and "From eval-nature-eps0.05-10ep-seed0.json" in text
    assert f"{EVAL_NAME} is damaged" in text
    (line,) = [line for line in err.splitlines() if EVAL_NAME in line]
    assert "damaged" in line and "eval-nature-eps0.05-10ep-seed0.json instead" in line


def test_an_interrupted_evaluation_is_not_taken_for_a_final_one(tmp_path, capsys):
    run = _fake_run(tmp_path / "r", game="catch")
    (run / f"partial-{EVAL_NAME}").write_text(json.dumps({
        "partial": True, "protocol": {"name": "nature"}, "epsilon": 0.05, "seed": 0, "episodes_requested": 30,
        "episodes_finished": 2, "episode_numbers": [1, 2], "scores": [777.0, 778.0], "lengths_frames": [4, 4]}))
    text, err = _report(run, tmp_path, capsys)
    assert "No final evaluation yet" in text and "777" not in text and "damaged" not in text + err


def test_an_evaluation_marked_partial_is_not_taken_for_a_final_one(tmp_path, capsys):
    run = _fake_run(tmp_path / "r", game="catch")
    (run / EVAL_NAME).write_text(json.dumps({**GOOD_EVAL, "partial": True, "mean": 777.0}))
    text, err = _report(run, tmp_path, capsys)
    assert "777" not in text and "partial" in text and any("partial" in line and EVAL_NAME in line
                                                            for line in err.splitlines())


def test_a_log_row_left_out_is_said_as_plot_says_it(tmp_path, capsys):
    """A half-written last row of a run still training is left out of the page, and the report says so
    on stderr (as `plot` does), so that the missing episode is not read as the run's data."""
    header = "frames,steps,updates,env,score,length_frames\n"
    run = _fake_run(tmp_path / "r", game="catch", episodes=header + "400,100,0,0,5.0,400\n800,20")
    _, err = _report(run, tmp_path, capsys)
    assert f"note: {run}: 1 CSV row(s) left out (half written or damaged)" in err
