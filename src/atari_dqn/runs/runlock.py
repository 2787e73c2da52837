"""One process per run directory: an exclusive OS lock held while a run trains there.

`fcntl.flock` on the directory itself: the kernel drops the lock when the process ends, however
it ends (kill -9 included), so a dead run never leaves a stale lock behind, and taking the lock
writes nothing (a refused command leaves the directory as it was). The holder writes its pid to
`RUN_DIR/.lock` for the message a second process gets, and removes it when it lets go. Reading
commands (`eval`, `export`) take no lock and work beside a running run.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from atari_dqn.errors import UserError
from atari_dqn.runs.rundir import LOCK_FILE as LOCK_NAME


class RunLock:
    """Held from `acquire()` until `release()` or the end of the process."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> "RunLock":
        """Take the lock, or raise UserError naming the process that holds it."""
        try:
            fd = os.open(self.run_dir, os.O_RDONLY | os.O_DIRECTORY)
        except OSError as e:
            raise UserError(f"cannot lock run directory {self.run_dir}: {e.strerror or e}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise UserError(f"run directory {self.run_dir} is in use by another atari-dqn process "
                            f"(pid {self.holder() or 'unknown'}); wait for it to end or stop it, "
                            f"or choose another --run-dir") from None
        self._fd = fd
        try:
            self.path.unlink(missing_ok=True)  # never write through a link someone left there
            self.path.write_text(f"{os.getpid()}\n")
        except OSError:
            pass  # the pid is only for the message; the lock itself holds
        return self

    def holder(self) -> str | None:
        """The pid the holder wrote, if it can be read."""
        try:
            return self.path.read_text(errors="replace").strip()[:20] or None
        except OSError:
            return None

    def release(self) -> None:
        if self._fd is not None:
            try:
                self.path.unlink(missing_ok=True)
            except OSError:  # a read-only run directory: the error that ended the run is the one to show
                pass
            os.close(self._fd)  # closing the descriptor drops the lock
            self._fd = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
