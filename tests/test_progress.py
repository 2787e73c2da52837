"""Progress: a plain line every so often when not on a terminal, a tqdm bar on one."""

import io

from atari_dqn.progress import Progress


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
