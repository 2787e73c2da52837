"""Published reference scores per game, and how a measured score compares with them: Atari's
57-game table, Atari 100k, and MinAtar's published returns (Young & Tian 2019)."""

from __future__ import annotations

import csv
import statistics
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

from atari_dqn.config import MINATAR_PREFIX, is_minatar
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
    if is_minatar(rom_id):
        return minatar_comparison(mean_score, rom_id)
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
    if is_minatar(rom_id):
        return minatar_comparison_lines(c)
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



# ----------------------------------------------------------------- MinAtar
MINATAR_SOURCE = "src/atari_dqn/data/minatar_scores.csv (see data/SOURCES.md)"
MINATAR_AGENT_LABELS = {"dqn": "Young & Tian 2019 DQN", "dqn-no-replay": "Young & Tian 2019 DQN without replay",
                        "ac-0.8": "Young & Tian 2019 AC(0.8)", "ac-0": "Young & Tian 2019 AC(0)",
                        "random": "uniform random actions"}


@dataclass(frozen=True)
class MinAtarScore:
    """One row of `data/minatar_scores.csv`: a published (or, for `random`, measured) return."""

    game: str  # MinAtar's name: 'breakout', 'space_invaders'
    agent: str  # dqn, dqn-no-replay, ac-0.8, ac-0, random
    frames: int | None  # where on the training curve (None: random play)
    value: float
    statistic: str
    seeds: int
    source: str
    approximate: str  # how it was read (from a figure), or empty

    @property
    def label(self) -> str:
        where = f" at {self.frames / 1e6:g}M frames" if self.frames else ""
        return f"{MINATAR_AGENT_LABELS.get(self.agent, self.agent)}{where}"


@cache
def _minatar() -> tuple[MinAtarScore, ...]:
    path = resources.files("atari_dqn").joinpath("data", "minatar_scores.csv")
    with path.open(encoding="utf-8", newline="") as file:
        return tuple(MinAtarScore(row["game"], row["agent"], int(row["frames"]) if row["frames"] else None,
                                  float(row["value"]), row["statistic"], int(row["seeds"]), row["source"],
                                  row["approximate"]) for row in csv.DictReader(file))


def minatar_scores(game: str) -> list[MinAtarScore]:
    """Every published (and the measured random) return of a MinAtar game ('minatar/breakout' or 'breakout')."""
    name = game[len(MINATAR_PREFIX):] if is_minatar(game) else game
    return [row for row in _minatar() if row.game == name]


def minatar_reference(game: str, agent: str = "dqn") -> MinAtarScore | None:
    """One agent's published return on a MinAtar game; None where the table has none."""
    return next((row for row in minatar_scores(game) if row.agent == agent), None)


def minatar_comparison(mean_score: float, game: str) -> dict[str, Any] | None:
    """A mean score beside Young & Tian's published DQN return and random play, for a MinAtar game.

    The published values are training returns (the mean of the last 100 training episodes, with the
    agent's exploration on), not evaluation scores: the comparison says so."""
    dqn, random = minatar_reference(game, "dqn"), minatar_reference(game, "random")
    if dqn is None or random is None:
        return None
    return {"game": display_name(game), "mean_score": mean_score, "random": random.value,
            "published": {"label": dqn.label, "value": dqn.value, "statistic": dqn.statistic,
                          "seeds": dqn.seeds, "approximate": dqn.approximate, "source": dqn.source},
            "note": "the published value is a training return (exploration on), not an evaluation score",
            "source": MINATAR_SOURCE}


def minatar_comparison_lines(c: dict[str, Any]) -> list[str]:
    published = c["published"]
    return [f"{c['game']}: mean score {c['mean_score']:.1f}",
            f"random {_num(c['random'])}; {published['label']}: about {_num(published['value'])} "
            f"({published['statistic']}, {published['seeds']} seeds; {published['approximate']})",
            f"({c['note']})"]


def minatar_table(results: dict[str, dict[str, list[float]]],
                  frames: dict[tuple[str, str], int] | None = None) -> str:
    """A markdown table of MinAtar training returns: per game, each agent's mean over its seeds with the
    standard error (results: game -> agent -> one final training return per seed), where they were read
    (frames: (game, agent) -> the fewest frames its seeds reached), beside random play and Young &
    Tian's published DQN."""
    lines = ["| game | random | " + MINATAR_AGENT_LABELS["dqn"] + " (5M frames, 30 seeds) | agent | seeds | "
             "frames | training return (mean ± s.e.) |", "| --- | ---: | ---: | --- | ---: | ---: | ---: |"]
    for game in sorted(results):
        dqn, random = minatar_reference(game, "dqn"), minatar_reference(game, "random")
        for agent, values in sorted(results[game].items()):
            mean = statistics.fmean(values)
            error = statistics.stdev(values) / len(values) ** 0.5 if len(values) > 1 else float("nan")
            spread = f"{mean:.2f} ± {error:.2f}" if len(values) > 1 else f"{mean:.2f}"
            at = (frames or {}).get((game, agent))
            lines.append(f"| {display_name(game)} | {_num(random.value) if random else ''} | "
                         f"{'≈' + _num(dqn.value) if dqn else ''} | {agent} | {len(values)} | "
                         f"{'' if at is None else f'{at:,}'} | {spread} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- PQN (CleanRL's results)
PQN_SOURCE = "src/atari_dqn/data/pqn_scores.csv (see data/SOURCES.md)"


@dataclass(frozen=True)
class PQNScore:
    """One row of `data/pqn_scores.csv`: CleanRL's PQN training return at a point of its run."""

    game: str  # ROM id
    agent_steps: int
    frames: int
    score: float
    std: float | None  # over its seeds, where the table gives it
    seeds: int
    approximate: bool  # read from a learning curve
    source: str

    @property
    def label(self) -> str:
        how = "about " if self.approximate else ""
        return f"CleanRL PQN at {self.agent_steps / 1e6:g}M agent steps: {how}{self.score:g}"


@cache
def _pqn() -> tuple[PQNScore, ...]:
    path = resources.files("atari_dqn").joinpath("data", "pqn_scores.csv")
    with path.open(encoding="utf-8", newline="") as file:
        return tuple(PQNScore(row["game"], int(row["agent_steps"]), int(row["frames"]), float(row["score"]),
                              _optional(row["std"]), int(row["seeds"]), row["approximate"] == "true", row["source"])
                     for row in csv.DictReader(file))


def pqn_scores(rom_id: str) -> list[PQNScore]:
    """CleanRL's published PQN returns for a ROM id, earliest first (empty where it has none)."""
    return sorted((row for row in _pqn() if row.game == rom_id), key=lambda row: row.frames)
