"""Reading a run directory back: its config and the columns of its CSV files.

What `plot` and `report` draw from. A run may still be training (its last CSV line half
written), may have stopped before its first episode (a header, or nothing), or may be a copy
someone cut short: every row that does not parse whole is left out, and a missing file reads as
no rows. Only a directory without `config.json` is not a run.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from atari_dqn.config import Config, config_from_dict
from atari_dqn.errors import UserError
from atari_dqn.runs.metrics import EPISODE_FIELDS, EVAL_FIELDS, TRAIN_FIELDS
from atari_dqn.runs.rundir import CONFIG_FILE, log_path


@dataclass
class RunData:
    """One run: where it is, its settings, and each CSV as numeric columns (NaN where a cell is empty)."""

    path: Path
    config: Config
    episodes: dict[str, np.ndarray] = field(default_factory=dict)
    train: dict[str, np.ndarray] = field(default_factory=dict)
    evals: dict[str, np.ndarray] = field(default_factory=dict)
    skipped_rows: int = 0  # rows left out: half written, or damaged

    @property
    def name(self) -> str:
        return self.path.name


def read_columns(path: Path, fields: tuple[str, ...]) -> tuple[dict[str, np.ndarray], int]:
    """The CSV at `path` as float columns, and how many rows were left out. A row counts only when
    it ends in a newline and every cell is a number (or empty, for a value not measured yet)."""
    columns: dict[str, list[float]] = {name: [] for name in fields}
    skipped = 0
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        text = ""
    except OSError as e:
        raise UserError(f"cannot read {path}: {e.strerror or e}") from None
    lines = text.split("\n")
    if lines and lines[-1]:
        skipped += 1  # the row being written when we read
    body = [line for line in lines[:-1] if line]
    if not body:
        return {name: np.array([], dtype=float) for name in fields}, skipped
    header = next(csv.reader([body[0]]))
    if header != list(fields):
        raise UserError(f"{path} does not have the columns atari-dqn writes ({', '.join(fields)})")
    for row in csv.reader(body[1:]):
        try:
            if len(row) != len(fields):
                raise ValueError
            values = [float(cell) if cell != "" else math.nan for cell in row]
        except ValueError:
            skipped += 1
            continue
        for name, value in zip(fields, values):
            columns[name].append(value)
    return {name: np.asarray(values, dtype=float) for name, values in columns.items()}, skipped


def load_run(path: str | Path) -> RunData:
    """Read the run in `path`; UserError (one line) if it is not a run directory."""
    path = Path(path)
    config_file = path / CONFIG_FILE
    if not path.is_dir():
        raise UserError(f"{path} is not a run directory")
    try:
        config = config_from_dict(json.loads(config_file.read_text()), older_versions=True)
    except FileNotFoundError:
        raise UserError(f"{path} is not a run directory (it has no config.json)") from None
    except (OSError, ValueError) as e:
        raise UserError(f"{config_file} is not a readable run config ({type(e).__name__})") from None
    except UserError as e:
        raise UserError(f"{config_file}: {e}") from None
    run = RunData(path, config)
    for name, fields in (("episodes", EPISODE_FIELDS), ("train", TRAIN_FIELDS), ("evals", EVAL_FIELDS)):
        columns, skipped = read_columns(log_path(path, name), fields)
        setattr(run, name, columns)
        run.skipped_rows += skipped
    return run
