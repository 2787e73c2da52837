"""Metrics: CSV files and TensorBoard events in the run directory.

- `episodes.csv`: one row per training episode: raw score and length.
- `train.csv`: every `log_period_steps`: loss, mean Q, epsilon, frames/s, the held-out average max-Q.
- `evals.csv`: one row per periodic evaluation.
Every row carries `frames`, `steps` and `updates`, so curves can be drawn against any unit.
"""

from __future__ import annotations

import contextlib
import csv
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from atari_dqn.files import open_append
from atari_dqn.runs.rundir import TENSORBOARD_DIR, log_path

EPISODE_FIELDS = ("frames", "steps", "updates", "env", "score", "length_frames")
TRAIN_FIELDS = ("frames", "steps", "updates", "loss", "mean_q", "heldout_max_q", "epsilon", "frames_per_s")
EVAL_FIELDS = ("frames", "steps", "updates", "episodes", "epsilon", "mean", "std", "min", "max")


class _Csv:
    def __init__(self, path: Path, fields: tuple[str, ...], truncate_to: int | None = None) -> None:
        self.path = path
        # A resume drops the rows written after its checkpoint; a link at `path` is refused.
        self._file = open_append(path, truncate_to)
        new = self._file.tell() == 0
        self._writer = csv.DictWriter(self._file, fieldnames=fields)
        if new:
            self._writer.writeheader()

    def write(self, row: dict[str, Any]) -> None:
        with self._naming_errors():
            self._writer.writerow(row)

    def flush(self) -> None:
        with self._naming_errors():
            self._file.flush()

    def offset(self) -> int:
        self.flush()
        return self._file.tell()

    @contextlib.contextmanager
    def _naming_errors(self) -> Iterator[None]:
        """A failed write (a full disk) says which file it was: Python's error names none."""
        try:
            yield
        except OSError as e:
            raise OSError(e.errno, e.strerror or str(e), str(self.path)) from None

    def close(self) -> None:
        self._file.close()


class MetricsWriter:
    """Appends rows to the run's CSV files and mirrors them as TensorBoard scalars."""

    def __init__(self, run_dir: Path, tensorboard: bool = True, resume_from: dict[str, Any] | None = None) -> None:
        """With `resume_from` (a checkpoint's `offsets()` and frame count), rows logged after that
        checkpoint are removed first, so a resumed run appends exactly where the checkpoint was."""
        offsets = (resume_from or {}).get("offsets", {})
        self._files = {name: _Csv(log_path(run_dir, name), fields, offsets.get(name))
                       for name, fields in (("episodes", EPISODE_FIELDS), ("train", TRAIN_FIELDS),
                                            ("evals", EVAL_FIELDS))}
        self._episodes, self._train, self._evals = self._files.values()
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            purge = None if resume_from is None else int(resume_from["frames"])
            self._tb = SummaryWriter(str(run_dir / TENSORBOARD_DIR), purge_step=purge)

    def _scalars(self, prefix: str, row: dict[str, Any], skip: tuple[str, ...]) -> None:
        if self._tb is not None:
            for key, value in row.items():
                if key not in skip and value is not None and value != "":
                    self._tb.add_scalar(f"{prefix}/{key}", float(value), int(row["frames"]))

    def episode(self, row: dict[str, Any]) -> None:
        self._episodes.write(row)
        self._scalars("episode", {"frames": row["frames"], "score": row["score"],
                                  "length_frames": row["length_frames"]}, ("frames",))

    def train(self, row: dict[str, Any]) -> None:
        self._train.write(row)
        self._scalars("train", row, ("frames", "steps"))

    def evaluation(self, row: dict[str, Any]) -> None:
        self._evals.write(row)
        self._scalars("eval", row, ("frames", "steps", "updates", "episodes"))

    def flush(self) -> None:
        for f in self._files.values():
            f.flush()
        if self._tb is not None:
            self._tb.flush()

    def offsets(self) -> dict[str, int]:
        """The size of each CSV file now, for a checkpoint to record."""
        return {name: f.offset() for name, f in self._files.items()}

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        if self._tb is not None:
            self._tb.close()
