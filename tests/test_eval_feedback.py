"""`eval` and `inspect` show each episode as it ends and keep the finished ones on Ctrl-C;
`bench` says what it measures as it goes (its own tests are in test_bench.py)."""

import io
import json
import re
import signal
import subprocess
import sys
import time

import pytest

from atari_dqn.cli import main
from atari_dqn.config import make_config
from atari_dqn.learning.networks import QNetwork
from atari_dqn.runs.checkpoint import save_model

EPISODE_LINE = re.compile(r"^  episode +(\d+): score +(-?\d+\.\d)  \((\d[\d,]*) (frames|agent steps)")


@pytest.fixture
def catch_run(tmp_path):
    """A run directory holding an untrained catch network (3 actions): its episodes take milliseconds."""
    import torch

    run = tmp_path / "run"
    run.mkdir()
    torch.manual_seed(0)
    save_model(run / "model.safetensors", QNetwork(3), make_config("nature", {"game": "catch"}), 3)
    return run


def _interrupted(argv, env, *, after_lines=1):
    """Start `atari-dqn ARGV` with its stdout on a pipe, wait (at most 120 s) for its first
    `after_lines` episode lines, press Ctrl-C; returns (exit code, every stdout line, stderr)."""
    import queue
    import threading

    proc = subprocess.Popen([sys.executable, "-m", "atari_dqn.cli", *argv], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    stdout: queue.Queue = queue.Queue()
    reader = threading.Thread(target=lambda: [stdout.put(line) for line in proc.stdout] + [stdout.put(None)],
                              daemon=True)
    reader.start()
    lines = []
    try:
        deadline = time.monotonic() + 120
        while sum(bool(EPISODE_LINE.match(line)) for line in lines) < after_lines:
            try:
                line = stdout.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                line = None
            assert line is not None, f"no episode line on stdout while it played: {lines}"
            lines.append(line.rstrip("\n"))
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)
        reader.join(timeout=10)
        while (line := stdout.get()) is not None:
            lines.append(line.rstrip("\n"))
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, lines, err


def _episodes(lines):
    return {int(m[1]): (float(m[2]), int(m[3].replace(",", ""))) for m in map(EPISODE_LINE.match, lines) if m}


def test_eval_shows_each_episode_as_it_ends_and_ctrl_c_keeps_the_finished_ones(catch_run, cli_env):
    code, lines, err = _interrupted(["eval", str(catch_run), "--episodes", "100000", "--epsilon", "0.5",
                                     "--device", "cpu"], cli_env, after_lines=3)
    assert code == 130, err
    assert lines[0].startswith(f"weights: {catch_run / 'model.safetensors'}")
    assert lines[1] == "Catch: 100,000 episodes, epsilon 0.5, protocol nature, seed 0"
    shown = _episodes(lines)
    assert len(shown) >= 3 and all(EPISODE_LINE.match(line) for line in lines[2:])  # no mean: not finished
    partial = catch_run / "partial-eval-nature-eps0.5-100000ep-seed0.json"
    assert err.strip().splitlines() == [f"atari-dqn: interrupted after {len(shown)} of 100,000 episodes; "
                                        f"wrote {partial}"]
    data = json.loads(partial.read_text())
    assert data["partial"] is True and data["episodes_requested"] == 100_000
    assert data["episodes_finished"] == len(shown) and "mean" not in data
    assert data["epsilon"] == 0.5 and data["seed"] == 0 and data["protocol"]["name"] == "nature"
    assert data["weights"]["path"] == str(catch_run / "model.safetensors")
    assert dict(zip(data["episode_numbers"], zip(data["scores"], data["lengths_frames"]))) == shown
    assert data["episode_numbers"] == sorted(data["episode_numbers"])  # episode order, not the order they ended
    assert not list(catch_run.glob("eval-*.json"))  # nothing that `report` or a sweep takes for a result


def test_eval_of_one_episode_says_episode_and_prints_it_before_the_mean(catch_run, capsys):
    assert main(["eval", str(catch_run), "--episodes", "1", "--device", "cpu"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1] == "Catch: 1 episode, epsilon 0.05, protocol nature, seed 0"
    assert EPISODE_LINE.match(lines[2]) and lines[3].startswith("mean ")
    saved = json.loads((catch_run / "eval-nature-eps0.05-1ep-seed0.json").read_text())
    assert _episodes(lines) == {1: (saved["scores"][0], saved["lengths_frames"][0])}


def test_episode_lines_stay_plain_lines_beside_a_bar_on_a_terminal():
    from atari_dqn.runs.progress import EpisodeLines

    out, bar = io.StringIO(), io.StringIO()
    lines = EpisodeLines(2, out=out, bar_stream=bar, tty=True)
    lines.line("  episode   1: score 1.0")
    lines.line("  episode   2: score 2.0")
    lines.close()
    assert out.getvalue() == "  episode   1: score 1.0\n  episode   2: score 2.0\n"
    assert "2/2" in bar.getvalue()  # the bar counted them, on its own stream


def test_inspect_into_an_unwritable_place_asks_for_a_folder(catch_run, capsys):
    out = catch_run / "inspect"
    (out / "inspect.json").mkdir(parents=True)  # so even root cannot write it
    assert main(["inspect", str(catch_run), "--out", str(out), "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "--out DIR" in err and "--out FILE" not in err


def test_inspect_shows_each_episode_as_it_ends(catch_run, capsys):
    out = catch_run / "seen"
    assert main(["inspect", str(catch_run), "--episodes", "2", "--no-video", "--out", str(out),
                 "--device", "cpu"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"weights: {catch_run / 'model.safetensors'}"
    summary = json.loads((out / "inspect.json").read_text())
    assert _episodes(lines[1:3]) == {1: (summary["scores"][0], 35), 2: (summary["scores"][1], 35)}
    assert lines[3].startswith("2 episodes, 70 agent steps")


def test_inspect_ctrl_c_keeps_the_steps_of_the_finished_episodes(catch_run, cli_env):
    out = catch_run / "seen"
    code, lines, err = _interrupted(["inspect", str(catch_run), "--episodes", "100000", "--no-video",
                                     "--out", str(out), "--device", "cpu"], cli_env, after_lines=2)
    assert code == 130, err
    shown = _episodes(lines)
    assert len(shown) >= 2
    assert err.strip().splitlines() == [
        f"atari-dqn: interrupted after {len(shown)} of 100,000 episodes; wrote {out / 'partial-steps.csv'} and "
        f"{out / 'partial-inspect.json'} (their steps; the figures need every episode: run again with "
        f"--episodes {len(shown)} for them)"]
    data = json.loads((out / "partial-inspect.json").read_text())
    assert data["partial"] is True and data["episodes_requested"] == 100_000
    assert data["scores"] == [shown[n][0] for n in sorted(shown)]
    rows = (out / "partial-steps.csv").read_text().splitlines()[1:]
    assert len(rows) == data["steps"] == 35 * len(shown)  # catch: 35 agent steps an episode, all finished
    assert {int(r.split(",")[0]) for r in rows} == set(range(len(shown)))
    assert not (out / "inspect.json").exists() and not (out / "steps.csv").exists()


def test_a_ctrl_c_inside_sigint_deferred_acts_once_the_block_has_run():
    """An episode is kept and printed together, or neither: the Ctrl-C waits for both."""
    from atari_dqn.runs.progress import sigint_deferred

    # Python's own Ctrl-C handler, whatever another test left in this worker (Ray's start-up may
    # set SIGINT to SIG_IGN in its process)
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        handler = signal.getsignal(signal.SIGINT)
        ran = []
        with pytest.raises(KeyboardInterrupt):
            with sigint_deferred():
                signal.raise_signal(signal.SIGINT)
                ran.append("kept")
                ran.append("printed")
        assert ran == ["kept", "printed"] and signal.getsignal(signal.SIGINT) is handler
    finally:
        signal.signal(signal.SIGINT, outer)
