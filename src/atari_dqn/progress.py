"""Training progress: a tqdm bar on a terminal, a plain line every so often elsewhere."""

from __future__ import annotations

import sys
import time
from typing import TextIO


def _duration(seconds: float) -> str:
    seconds = int(max(0, seconds))
    h, rem = divmod(seconds, 3600)
    return f"{h}:{rem // 60:02d}:{rem % 60:02d}"


class Progress:
    """Shows frames done, frames/s, time left, the recent score and epsilon.

    `update` is cheap enough to call every loop iteration: it only draws every `interval_s`.
    """

    def __init__(self, total_frames: int, start_frames: int = 0, *, stream: TextIO | None = None,
                 tty: bool | None = None, plain_interval_s: float = 30.0) -> None:
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.total = total_frames
        self.interval_s = 0.5 if self.tty else plain_interval_s
        self._last = time.monotonic()
        self._last_frames = start_frames
        self._rate: float | None = None
        self._bar = None
        if self.tty:
            from tqdm import tqdm

            self._bar = tqdm(total=total_frames, initial=start_frames, unit="frame", unit_scale=True,
                             dynamic_ncols=True, file=self.stream, smoothing=0.05)
            self._shown = start_frames

    def update(self, frames: int, score: float | None, epsilon: float, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < self.interval_s:
            return
        if force and not self.tty and frames == self._last_frames and self._rate is not None:
            return  # that line was just printed
        score_text = "-" if score is None else f"{score:.1f}"
        if self._bar is not None:
            self._bar.update(frames - self._shown)
            self._shown = frames
            self._bar.set_postfix_str(f"score {score_text}  eps {epsilon:.3f}", refresh=True)
            self._last = now
            return
        recent = (frames - self._last_frames) / max(now - self._last, 1e-9)
        # A smoothed recent rate: the random warm-up runs several times faster than learning.
        rate = recent if self._rate is None else 0.5 * self._rate + 0.5 * recent
        self._rate, self._last, self._last_frames = rate, now, frames
        left = (self.total - frames) / rate if rate > 0 else float("inf")
        left_text = _duration(left) if left != float("inf") else "?"
        print(f"frames {frames:,}/{self.total:,} ({100 * frames / self.total:.1f}%)  {rate:,.0f} frames/s  "
              f"left {left_text}  score {score_text}  eps {epsilon:.3f}", file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
