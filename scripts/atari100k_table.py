"""The Atari 100k table of the README: each run's final evaluation beside DER's published score.

Reads each run directory's final evaluation (the eval-*.json of its own protocol with the most
episodes, as `atari-dqn report` picks it: run `atari-dqn eval RUN` first), groups the runs by
game, and prints a markdown table with random, human, DER (van Hasselt et al. 2019) and this
package's mean, human-normalized, with their mean and median over the games.
Usage: python scripts/atari100k_table.py RUN [RUN ...]
"""

import argparse
import sys
from pathlib import Path

from atari_dqn.envs.scores import atari100k_table
from atari_dqn.runs.rundata import load_run
from atari_dqn.views.report import summarize


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", metavar="RUN", help="run directories")
    args = parser.parse_args()
    results: dict[str, list[float]] = {}
    for path in args.runs:
        summary = summarize(load_run(path))
        if summary.evaluation is None:
            print(f"{path}: no evaluation yet (run: atari-dqn eval {path})", file=sys.stderr)
            return 1
        if summary.run.config.protocol != "atari100k":
            print(f"{path}: trained under the {summary.run.config.protocol} protocol, not atari100k", file=sys.stderr)
            return 1
        results.setdefault(summary.run.config.game, []).append(float(summary.evaluation["mean"]))
    print(atari100k_table(results), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
