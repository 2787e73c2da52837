"""Published reference scores per game, and how a measured score compares with them."""

from __future__ import annotations

import csv
import statistics
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

from atari_dqn.envs.games import display_name

BASELINES = "57-game no-op baselines"


@dataclass(frozen=True)
class ReferenceScores:
    """One game's row of `data/atari_scores.csv` (see `data/SOURCES.md`); None where the source has no score."""

    game: str
    random: float
    human: float
    dqn_nature_mean: float | None
    dqn_nature_std: float | None
    ddqn: float | None
    prioritized_ddqn: float | None
    dueling_ddqn: float | None
    c51: float | None
    rainbow: float | None


def _optional(cell: str) -> float | None:
    return float(cell) if cell.strip() else None


def _parse(row: dict[str, str]) -> ReferenceScores:
    return ReferenceScores(
        game=row["game"],
        random=float(row["random"]),
        human=float(row["human"]),
        dqn_nature_mean=_optional(row["dqn_nature_mean"]),
        dqn_nature_std=_optional(row["dqn_nature_std"]),
        ddqn=_optional(row["ddqn"]),
        prioritized_ddqn=_optional(row["prioritized_ddqn"]),
        dueling_ddqn=_optional(row["dueling_ddqn"]),
        c51=_optional(row["c51"]),
        rainbow=_optional(row["rainbow"]),
    )


@cache
def _table() -> dict[str, ReferenceScores]:
    path = resources.files("atari_dqn").joinpath("data", "atari_scores.csv")
    with path.open(encoding="utf-8", newline="") as file:
        return {row["game"]: _parse(row) for row in csv.DictReader(file)}


def reference_scores(rom_id: str) -> ReferenceScores | None:
    """The reference scores for a ROM id such as 'demon_attack'; None for a game the table lacks."""
    return _table().get(display_name(rom_id))


def human_normalized(score: float, ref: ReferenceScores) -> float:
    """The human-normalized score in percent: 0 is random play, 100 is the human baseline."""
    return 100 * (score - ref.random) / (ref.human - ref.random)


def _num(value: float) -> str:
    return f"{value:.10g}"


NATURE_DQN = "Nature DQN (Mnih et al. 2015, 200M frames)"
SOURCE = "src/atari_dqn/data/atari_scores.csv (see data/SOURCES.md)"


def comparison(mean_score: float, rom_id: str) -> dict[str, Any] | None:
    """A mean evaluation score beside the published ones for the game; None for a game the table lacks.

    This is what `atari-dqn eval` prints and writes to its JSON file.
    """
    ref = reference_scores(rom_id)
    if ref is None:
        return None
    return {
        "game": ref.game,
        "mean_score": mean_score,
        "random": ref.random,
        "human": ref.human,
        "baselines": BASELINES,
        "nature_dqn": {"label": NATURE_DQN, "mean": ref.dqn_nature_mean, "std": ref.dqn_nature_std},
        "human_normalized_percent": human_normalized(mean_score, ref),
        "source": SOURCE,
    }


def comparison_lines(mean_score: float, rom_id: str) -> list[str]:
    """Human-readable lines comparing a mean evaluation score with the published ones for the game."""
    c = comparison(mean_score, rom_id)
    if c is None:
        return [f"no reference scores for {rom_id}"]
    dqn = c["nature_dqn"]
    if dqn["mean"] is None or dqn["std"] is None:
        nature = f"{NATURE_DQN}: not reported"
    else:
        nature = f"{NATURE_DQN}: {_num(dqn['mean'])} ± {_num(dqn['std'])}"
    return [
        f"{c['game']}: mean score {mean_score:.1f}",
        f"random {_num(c['random'])}, human {_num(c['human'])} ({BASELINES})",
        nature,
        f"human-normalized: {c['human_normalized_percent']:.1f}% ({BASELINES})",
    ]


# ----------------------------------------------------------------- Atari 100k
DER_PUBLISHED = "DER (van Hasselt et al. 2019)"


@dataclass(frozen=True)
class Atari100kScores:
    """One game's row of `data/atari100k_scores.csv`: the baselines and Data-Efficient Rainbow's published mean."""

    game: str
    random: float
    human: float
    der: float
    der_runs: int


@cache
def _atari100k() -> dict[str, Atari100kScores]:
    path = resources.files("atari_dqn").joinpath("data", "atari100k_scores.csv")
    with path.open(encoding="utf-8", newline="") as file:
        return {row["game"]: Atari100kScores(row["game"], float(row["random"]), float(row["human"]),
                                             float(row["der_vanhasselt2019"]), int(row["der_vanhasselt2019_runs"]))
                for row in csv.DictReader(file)}


def atari100k_reference(rom_id: str) -> Atari100kScores | None:
    """The Atari 100k row of a ROM id such as 'demon_attack'; None for a game outside the 26."""
    return _atari100k().get(rom_id)


def atari100k_table(results: dict[str, list[float]]) -> str:
    """A markdown table of Atari 100k results: per game (ROM id -> the final scores of its runs,
    each a run's mean over its evaluation episodes) random, human, DER's published mean and this
    package's mean, with both human-normalized (0 random, 1 human, as the benchmark's papers
    write it), then the mean and median of the normalized scores over the games in the table."""
    lines = ["| game | random | human | " + DER_PUBLISHED + " | atari-dqn `der` (runs) | human-normalized: DER "
             "| human-normalized: atari-dqn |", "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    theirs, ours = [], []
    for game in sorted(results):
        ref = atari100k_reference(game)
        if ref is None:
            raise ValueError(f"{game} is not one of the 26 Atari 100k games")
        mean = sum(results[game]) / len(results[game])
        theirs.append(human_normalized(ref.der, ref) / 100)
        ours.append(human_normalized(mean, ref) / 100)
        lines.append(f"| {display_name(game)} | {_num(ref.random)} | {_num(ref.human)} | {_num(ref.der)} | "
                     f"{mean:.1f} ({len(results[game])}) | {theirs[-1]:.3f} | {ours[-1]:.3f} |")
    for label, statistic in (("mean", statistics.fmean), ("median", statistics.median)):
        lines.append(f"| **{label}** over these {len(results)} games | | | | | {statistic(theirs):.3f} | "
                     f"{statistic(ours):.3f} |")
    return "\n".join(lines) + "\n"

