"""A sweep's runs, planned before anything starts: `RunSpec` (one run, what `atari-dqn train` would
be given), `plan` (games x agents x seeds, every name and setting checked), the command line's
`--seeds` and `--suite`, and SWEEP_DIR/sweep.json, which keeps the runs for `--resume` (sweeps of
atari-dqn 0.2.0 included)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from atari_dqn.errors import UserError

SPEC_FILE = "sweep.json"
# Aitchison et al. 2022, "Atari-5": the five games whose scores best predict the 57-game median.
ATARI5 = ("battle_zone", "double_dunk", "name_this_game", "phoenix", "qbert")


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: what `atari-dqn train` would be given. `run_dir` is the run's folder
    inside SWEEP_DIR, by its name alone (GAME-AGENT-seedN) as sweep.json stores it, so that the
    sweep means the same runs from whatever folder it is resumed; `run_sweep` makes it absolute."""

    game: str
    agent: str
    seed: int
    run_dir: str
    frames: int | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    device: str = "cpu"

    @property
    def name(self) -> str:
        return Path(self.run_dir).name

    def config(self) -> Any:
        """The run's Config, as `atari-dqn train` builds it from the same game, agent, seed and settings."""
        from atari_dqn.config import make_config

        values = {**self.overrides, "game": self.game, "seed": self.seed}
        if self.frames is not None:
            values["total_frames"] = self.frames
        return make_config(self.agent, values)

    def inside(self, sweep_dir: Path) -> "RunSpec":
        """This run with `run_dir` the absolute path of its folder in `sweep_dir`; a run that would
        lie anywhere else (a sweep.json edited to name `../x` or `/elsewhere`) is refused."""
        sweep_dir = Path(sweep_dir).resolve()
        if Path(self.run_dir) == sweep_dir / run_name(self.game, self.agent, self.seed):
            return self  # already there
        if self.run_dir != run_name(self.game, self.agent, self.seed):
            raise UserError(f"{sweep_dir / SPEC_FILE}: run {self.run_dir!r} is not the folder "
                            f"{run_name(self.game, self.agent, self.seed)} of SWEEP_DIR (a sweep writes only "
                            f"into its own subfolders); use another --out")
        return replace(self, run_dir=str(sweep_dir / self.run_dir))


def run_name(game: str, agent: str, seed: int) -> str:
    """A sweep's run folder, inside SWEEP_DIR: GAME-AGENT-seedN (a MinAtar game's 'minatar/breakout'
    as minatar-breakout)."""
    return f"{game.replace('/', '-')}-{agent}-seed{seed}"


# ----------------------------------------------------------------- parsing the command line
def parse_seeds(text: str) -> list[int]:
    """`0-4`, `0,2,5` or `3` (ranges inclusive) to a sorted list of distinct seeds."""
    seeds: set[int] = set()
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                low, high = (int(x) for x in part.split("-", 1))
                if high < low:
                    raise ValueError
                seeds.update(range(low, high + 1))
            else:
                seeds.add(int(part))
    except ValueError:
        raise UserError(f"--seeds {text!r}: give seeds as 0-4, 0,2,5 or 3") from None
    if not seeds or min(seeds) < 0:
        raise UserError(f"--seeds {text!r}: seeds are non-negative integers")
    return sorted(seeds)


def suite_games(suite: str) -> list[str]:
    """The game ids of a named suite: atari5, atari100k (26 games), atari57 or minatar (its five)."""
    import csv

    from atari_dqn.envs.scores import _atari100k

    if suite == "atari5":
        return list(ATARI5)
    if suite == "atari100k":
        return sorted(_atari100k())
    if suite == "atari57":
        from importlib import resources

        from atari_dqn.envs.games import normalize_game

        with resources.files("atari_dqn").joinpath("data", "atari_scores.csv").open(newline="") as f:
            return sorted(normalize_game(row["game"]) for row in csv.DictReader(f) if "57-game" in row["source_notes"])
    if suite == "minatar":
        from atari_dqn.envs.games import minatar_games

        return minatar_games()
    raise UserError(f"--suite {suite!r}: choose atari5, atari100k, atari57 or minatar")


def default_agents(suite: str | None) -> str:
    """The agents a sweep trains when --agents is not given: MinAtar's own DQN on its suite, else Nature DQN."""
    return "minatar-dqn" if suite == "minatar" else "nature"


def plan(out: Path, games: list[str], agents: list[str], seeds: list[int], *, frames: int | None = None,
         overrides: dict[str, Any] | None = None, device: str = "cpu", suite: str | None = None) -> list[RunSpec]:
    """The sweep's runs, every name and setting checked before anything starts."""
    from atari_dqn.config import PRESETS, make_config
    from atari_dqn.envs.games import normalize_game

    overrides = dict(overrides or {})
    unknown = [a for a in agents if a not in PRESETS]
    if unknown:
        raise UserError(f"--agents: unknown agent {unknown[0]!r}; choose from {', '.join(PRESETS)}")
    roms = [g if g == "catch" else normalize_game(g) for g in games]
    if not roms or not agents:
        raise UserError("a sweep needs at least one game (--games or --suite) and one agent (--agents)")
    specs = []
    for game in roms:
        for agent in agents:
            values = {**overrides, "game": game}
            if suite == "atari100k":
                values.setdefault("protocol", "atari100k")
            if frames is not None:
                values["total_frames"] = frames
            make_config(agent, values)  # a bad --set or frame count is refused here, once
            for seed in seeds:
                specs.append(RunSpec(game, agent, seed, run_name(game, agent, seed), frames,
                                     {k: v for k, v in values.items() if k not in ("game", "total_frames")}, device))
    return specs


# ----------------------------------------------------------------- seeds as batches
BATCH_MODES = ("auto", "on", "off")


def seed_batches(specs: list[RunSpec], *, mode: str = "auto", slots: int = 1,
                 started: Callable[[RunSpec], bool] = lambda spec: False,
                 log: Callable[[str], None] = lambda line: None) -> list[list[RunSpec]]:
    """The sweep's tasks: lists of runs, each list trained in one process (a seed batch, `train
    --seeds`) or, where it holds one run, alone.

    A group is the runs of one game, agent and settings that differ in their seed alone. `off`: one
    run per task. `on`: each group one batch. `auto`: batches on a GPU only, and only where the runs
    outnumber the `slots` the sweep runs at once, each group split into batches of at most
    ceil(runs / slots) seeds. On this project's 2-core CPU a batch does not pay in a sweep: two
    one-thread `minatar-dqn` batches of 4 side by side made 579 frames/s, of 8 727, where two
    one-thread single runs made 654 to 697 (`bench --seeds`, README); the Nature CNN loses 20% in a
    batch. A GPU, where a small update is a few kernel launches, is where a batch is expected to pay
    (not yet measured). A group that cannot be a batch (`refuse`: PQN, bf16, overlap_env), or whose
    runs are not all at the same start (some resumed from checkpoints, some new), runs one by one,
    with a line to `log` where `on` asked for it."""
    from atari_dqn.runs.seeds import refuse

    if mode not in BATCH_MODES:
        raise UserError(f"--batch-seeds {mode!r}: choose {', '.join(BATCH_MODES)}")
    groups: dict[str, list[RunSpec]] = {}
    for spec in specs:
        key = json.dumps([spec.game, spec.agent, spec.frames, spec.overrides, spec.device], sort_keys=True)
        groups.setdefault(key, []).append(spec)
    size = len(specs) if mode == "on" else -(-len(specs) // max(1, slots))
    tasks: list[list[RunSpec]] = []
    for group in groups.values():
        why = None
        if mode == "off" or len(group) < 2 or size < 2:
            why = ""
        else:
            import torch

            first = group[0]
            config = first.config()
            try:
                refuse(config, torch.device(first.device), len(group))
            except UserError as e:
                why = str(e)
            if why is None and mode == "auto" and first.device == "cpu":
                why = ""
            if why is None and len({started(spec) for spec in group}) > 1:
                why = "some of its runs go on from checkpoints and some start anew"
        if why is not None:
            if why and mode == "on":
                log(f"{group[0].game} {group[0].agent}: one run per seed ({why})")
            tasks += [[spec] for spec in group]
            continue
        count = -(-len(group) // size)  # batches of this group, their sizes as equal as they can be
        bounds = [round(i * len(group) / count) for i in range(count + 1)]
        tasks += [group[a:b] for a, b in zip(bounds, bounds[1:])]
    return tasks


# ----------------------------------------------------------------- the sweep's file, SWEEP_DIR/sweep.json
def save_spec(out: Path, specs: list[RunSpec]) -> None:
    """The sweep's runs in SWEEP_DIR/sweep.json, for --resume; a different sweep there is refused."""
    path = out / SPEC_FILE
    record = [asdict(replace(s.inside(out), run_dir=s.name)) for s in specs]  # names, relative to SWEEP_DIR
    if path.exists():
        try:
            old = [asdict(s) for s in _specs_of(json.loads(path.read_text()))]
        except (OSError, ValueError, TypeError, AttributeError):
            raise UserError(f"{path} is not a sweep file; use another --out") from None
        if old != record:
            raise UserError(f"{out} holds another sweep (other games, agents, seeds or settings); "
                            f"use another --out, or --resume {out} to continue that one")
        return
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1) + "\n")


def _specs_of(records: Any) -> list[RunSpec]:
    """sweep.json's records as RunSpecs. Sweeps of atari-dqn 0.2.0 stored each run directory as the
    path it had from the folder the sweep was started in (`sw/catch/catch-nature-seed0`); a run's
    folder was always SWEEP_DIR/NAME, so the name alone is what it means."""
    if not isinstance(records, list):
        raise ValueError("not a list of runs")
    specs = [RunSpec(**record) for record in records]
    return [replace(s, run_dir=Path(s.run_dir).name)
            if Path(s.run_dir).name == run_name(s.game, s.agent, s.seed) else s for s in specs]


def load_spec(out: Path) -> list[RunSpec]:
    path = out / SPEC_FILE
    try:
        return _specs_of(json.loads(path.read_text()))
    except FileNotFoundError:
        raise UserError(f"--resume {out}: no sweep there ({SPEC_FILE} is missing)") from None
    except (OSError, ValueError, TypeError, AttributeError):
        raise UserError(f"--resume {out}: {path} is not a sweep file") from None
