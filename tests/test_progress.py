"""Progress: a plain line every so often when not on a terminal, a tqdm bar on one."""

import io

import pytest

from atari_dqn.runs.progress import Progress


def test_plain_lines_show_frames_rate_time_left_score_and_epsilon():
    out = io.StringIO()
    progress = Progress(1_000_000, stream=out, tty=False, plain_interval_s=0.0)
    progress.update(250_000, 123.4, 0.5)
    progress.update(500_000, None, 0.25)
    lines = out.getvalue().splitlines()
    assert len(lines) == 2
    assert lines[0].startswith("frames 250,000/1,000,000 (25.0%)")
    assert "frames/s" in lines[0] and "left " in lines[0] and "score 123.4" in lines[0] and "eps 0.500" in lines[0]
    assert "score -" in lines[1]


def test_plain_lines_are_rate_limited_but_a_forced_update_always_prints():
    out = io.StringIO()
    progress = Progress(100, stream=out, tty=False, plain_interval_s=3600)
    for frames in range(0, 100, 10):
        progress.update(frames, None, 1.0)
    assert out.getvalue() == ""
    progress.update(100, 5.0, 0.1, force=True)
    assert out.getvalue().startswith("frames 100/100 (100.0%)")


def test_a_terminal_gets_a_tqdm_bar():
    out = io.StringIO()
    progress = Progress(1000, stream=out, tty=True)
    progress.update(500, 7.0, 0.3, force=True)
    progress.close()
    text = out.getvalue()
    assert "500/1" in text and "score 7.0" in text and "eps 0.300" in text and "\r" in text


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _left(line: str) -> str:
    return line.split("left ")[1].split("  ")[0]


def test_time_left_prices_the_learning_phase_not_the_fast_random_warm_up():
    """200M frames: a 200K-frame random warm-up at 10,000 frames/s, then learning that adds 1 ms a
    frame (1 / (1/10,000 + 0.001) = 909 frames/s). After 100K frames the time left is the rest of the
    warm-up plus 199.8M frames at 909/s (2 days 13 hours), not 199.9M frames at 10,000/s (5.5 hours)."""
    clock, out = FakeClock(), io.StringIO()
    progress = Progress(200_000_000, learn_start_frames=200_000, learn_seconds_per_frame=0.001,
                        stream=out, tty=False, plain_interval_s=0.0, clock=clock)
    clock.now = 10.0
    progress.update(100_000, None, 1.0)
    expected = 100_000 / 10_000 + 199_800_000 / (1 / (1 / 10_000 + 0.001))
    assert progress.seconds_left(100_000, clock.now) == pytest.approx(expected)
    assert _left(out.getvalue().splitlines()[-1]) == "2d 13:03:10"


def test_once_learning_has_run_a_while_its_measured_rate_takes_over():
    clock, out = FakeClock(), io.StringIO()
    progress = Progress(1_000_000, learn_start_frames=100_000, learn_seconds_per_frame=0.0001,
                        stream=out, tty=False, plain_interval_s=0.0, clock=clock)
    clock.now = 10.0
    progress.update(100_000, None, 1.0)  # 10,000 frames/s while random
    for second in range(11, 72):  # then 500 frames/s while learning
        clock.now = float(second)
        progress.update(100_000 + 500 * (second - 10), None, 0.9)
    frames = 100_000 + 500 * 61
    assert progress.seconds_left(frames, clock.now) == pytest.approx((1_000_000 - frames) / 500, rel=0.02)


def test_without_a_prediction_the_recent_rate_is_used():
    clock, out = FakeClock(), io.StringIO()
    progress = Progress(10_000, stream=out, tty=False, plain_interval_s=0.0, clock=clock)
    clock.now = 2.0
    progress.update(2_000, None, 1.0)
    assert _left(out.getvalue()) == "0:00:08"


def test_a_terminal_bar_shows_the_same_time_left():
    clock, out = FakeClock(), io.StringIO()
    progress = Progress(200_000_000, learn_start_frames=200_000, learn_seconds_per_frame=0.001,
                        stream=out, tty=True, clock=clock)
    clock.now = 10.0
    progress.update(100_000, None, 1.0, force=True)
    progress.close()
    assert "left 2d 13:03:10" in out.getvalue()


def test_the_first_line_after_the_warm_up_ended_between_two_lines_still_prices_learning():
    """Lines every 30 s; the warm-up (10,000 frames/s) ends at 20 s; the line at 30 s must not
    extrapolate the warm-up's rate to the whole run."""
    clock, out = FakeClock(), io.StringIO()
    progress = Progress(200_000_000, learn_start_frames=200_000, learn_seconds_per_frame=0.001,
                        stream=out, tty=False, plain_interval_s=30.0, clock=clock)
    for second in range(1, 31):
        clock.now = float(second)
        frames = 10_000 * second if second <= 20 else 200_000 + 909 * (second - 20)
        progress.update(frames, None, 1.0)
    (line,) = out.getvalue().splitlines()
    left = progress.seconds_left(frames, clock.now)
    assert left == pytest.approx((200_000_000 - frames) / (1 / (1 / 10_000 + 0.001)), rel=1e-6)
    assert _left(line).startswith("2d ")


def test_the_learning_estimate_of_a_seed_batch_times_the_stacked_update_and_leaves_the_run_alone(monkeypatch):
    """Before learning starts, a batch's time left prices S seeds' stacked update, not one agent's;
    the estimate runs on throwaway agents, so the run's networks and random streams do not move."""
    import numpy as np
    import torch

    from atari_dqn.config import make_config
    from atari_dqn.learning import stacked
    from atari_dqn.learning.agent import Agent
    from atari_dqn.runs.progress import learning_seconds_per_frame

    config = make_config("nature", {"game": "catch", "torso": "data-efficient", "batch_size": 4, "precision": "fp32",
                                     "hidden_units": 64})
    agent = Agent(3, config, torch.device("cpu"))
    before = {k: v.clone() for k, v in agent.online.state_dict().items()}
    rng_before = agent.rng.bit_generator.state
    widths = []
    learn = stacked.StackedAgents.learn

    def spy(self, batches):
        widths.append((len(self), len(batches)))
        return learn(self, batches)

    monkeypatch.setattr(stacked.StackedAgents, "learn", spy)
    single = learning_seconds_per_frame(agent, config, 1, (84, 84), weights=None, updates=2)
    assert single > 0 and widths == []  # one agent: no stacking
    batch = learning_seconds_per_frame(agent, config, 1, (84, 84), weights=None, updates=2, seeds=3)
    assert batch > 0 and widths and set(widths) == {(3, 3)}
    assert all(torch.equal(v, agent.online.state_dict()[k]) for k, v in before.items())
    assert agent.rng.bit_generator.state == rng_before
    assert np.isfinite(batch)
