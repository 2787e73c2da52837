"""How a run stops: the flag SIGINT and SIGTERM set (the loop stops at the end of its step with a
checkpoint), and what the run returns, with the exit code a shell reports for it."""

from __future__ import annotations

import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass
class TrainResult:
    frames: int
    steps: int
    updates: int
    episodes: int
    stopped_early: bool
    run_dir: Path
    stop_signal: str | None = None  # SIGINT or SIGTERM when `stopped_early`

    @property
    def exit_code(self) -> int:
        """What the command exits with: 0 for a run that reached its frames, 128 + the signal's
        number for one stopped early (130 for SIGINT, 143 for SIGTERM), as shells report."""
        if not self.stopped_early:
            return 0
        return 128 + int(getattr(signal, self.stop_signal or "SIGINT"))


class StopFlag:
    """Set by SIGINT/SIGTERM; the loop checks it once per iteration and stops cleanly."""

    def __init__(self, saving: str = "a checkpoint (replay memory included, which can take a minute)") -> None:
        self.saving = saving  # what the first signal's line says is saved
        self.signal_name: str | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> "StopFlag":
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        if self.signal_name is None:
            # on a terminal the progress bar holds the cursor: start a line of our own
            print(f"{chr(10) if sys.stderr.isatty() else ''}{name}: stopping at the end of this step and saving {self.saving}; "
                  f"a second {name} is safe", file=sys.stderr, flush=True)
        else:
            print(f"{name}: still saving the checkpoint; the run ends as soon as it is written "
                  f"(nothing is lost by waiting)", file=sys.stderr, flush=True)
        self.signal_name = name

    def __exit__(self, *exc: Any) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def __bool__(self) -> bool:
        return self.signal_name is not None
