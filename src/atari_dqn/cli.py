"""The `atari-dqn` command line: its parser (every subcommand, flag and help text) and `main`, where
every expected error (bad input, an unusable file, a full disk) becomes one line on stderr and
exit code 2. What each subcommand then does is in atari_dqn.commands.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NoReturn

from atari_dqn import commands
from atari_dqn.errors import UserError

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line, not the usage text plus a line."""

    def error(self, message: str) -> NoReturn:
        command = self.prog.partition(" ")[2]
        raise UserError(f"{command + ': ' if command else ''}{message} (see '{self.prog} --help')")


def _argument_type(check: Callable[..., object], text: str) -> object:
    """`check` (one of atari_dqn.checks, shared with the API) on the text typed, its UserError as
    argparse's error: the same line the API raises, after argparse's `argument --flag:`."""
    try:
        return check(text, text=True)
    except UserError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _positive_count(text: str) -> int:
    from atari_dqn import checks

    return _argument_type(checks.positive_count, text)


def _frame_count(text: str) -> int:
    """A training length: a positive count no larger than the config allows."""
    from atari_dqn import checks

    return _argument_type(checks.frame_count, text)


def _seed(text: str) -> int:
    """A seed: a whole number in [0, 2**31 - 1], the range every generator here takes."""
    from atari_dqn import checks

    return _argument_type(checks.seed, text)


def _positive_seconds(text: str) -> float:
    from atari_dqn import checks

    return _argument_type(checks.positive_seconds, text)


def _probability(text: str) -> float:
    from atari_dqn import checks

    return _argument_type(checks.probability, text)


GAME_CHECK_HELP = ("refuse weights of any other game (any spelling, e.g. Pong): the check a lone model file "
                   "needs; a run directory's weights are always checked against its config.json")
DEVICE_HELP = "where the networks run: cpu, cuda, or auto (a CUDA GPU when there is one; default auto)"


def build_parser() -> argparse.ArgumentParser:
    from atari_dqn import __version__
    from atari_dqn.config import FIELDS, PRESETS

    parser = _Parser(prog="atari-dqn", description="Nature DQN and its successors on Atari 2600 games.")
    parser.add_argument("--version", action="version", version=f"atari-dqn {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("train", help="train an agent, or resume a run",
                       epilog="Every setting, with its default and unit: 'atari-dqn settings' or docs/settings.md; "
                              "change any with --set KEY=VALUE.")
    p.add_argument("--game", help="any ALE game, e.g. DemonAttack, pong, ALE/Breakout-v5, or a MinAtar game, e.g. "
                   "MinAtar/Breakout (default: the agent's, DemonAttack; MinAtar/Breakout for MinAtar agents)")
    p.add_argument("--agent", "--preset", dest="preset", metavar="AGENT",
                   help="the settings to start from: nature (Mnih et al. 2015, the default); report (the student "
                        "report 'Playing ATARI with Reinforcement Learning' on DemonAttack); "
                        f"{', '.join(name for name in PRESETS if name not in ('nature', 'report'))} "
                        "('atari-dqn agents' says what each is)")
    p.add_argument("--frames", type=_frame_count,
                   help="training length in emulator frames, e.g. 10M (default: the paper's 200M)")
    p.add_argument("--seed", type=_seed, help="seed of every random number generator of the run (default 0)")
    p.add_argument("--seeds", help="train several seeds as one batch in one process, e.g. 0-7 or 0,2,5: one run "
                   "directory each, RUN_DIR/GAME-PRESET-seedN (RUN_DIR: runs), one update for all of them")
    p.add_argument("--resume", type=Path, nargs="+", metavar="RUN_DIR",
                   help="continue this run from its newest checkpoint (--frames may extend it); several run "
                        "directories of one seed batch continue as a batch")
    p.add_argument("--envs", type=_positive_count, help="K environments stepped together (default: the preset's)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help=DEVICE_HELP)
    p.add_argument("--run-dir", type=Path, help="where the run is written (default: runs/GAME-PRESET-seedN); with "
                   "--seeds, the folder of the batch's runs")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override any setting, e.g. --set batch_size=64 (repeatable)")
    p.add_argument("--force", action="store_true", help="start afresh even if the run directory exists")
    p.add_argument("--no-progress", action="store_true", help="no progress bar or progress lines")

    p = sub.add_parser("sweep", help="train and evaluate games x agents x seeds on Ray, then one report",
                       epilog="Each run is an ordinary run directory SWEEP_DIR/GAME-AGENT-seedN; run the same command "
                              "again (or --resume SWEEP_DIR) to continue a stopped sweep, skipping finished runs.")
    p.add_argument("--games", help="comma-separated games, e.g. Breakout,Pong")
    p.add_argument("--suite", choices=("atari5", "atari100k", "atari57", "minatar"),
                   help="a named set of games (atari100k also trains under its protocol; minatar: MinAtar's five)")
    p.add_argument("--agents", help="comma-separated agents (default nature; minatar-dqn for --suite minatar)")
    p.add_argument("--seeds", default="0", help="seeds: 0-4, 0,2,5 or 3 (default 0)")
    p.add_argument("--frames", type=_frame_count, help="training length of every run in emulator frames, e.g. 10M "
                                                         "(default: each agent's own, 200M for nature)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a setting in every run (repeatable)")
    p.add_argument("--out", type=Path, help="the sweep's directory (SWEEP_DIR)")
    p.add_argument("--resume", type=Path, metavar="SWEEP_DIR", help="continue the sweep in SWEEP_DIR")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="an existing Ray cluster (host:port, or auto: the one Ray finds); default: Ray in this process")
    p.add_argument("--cpus-per-run", type=float, default=1.0, help="CPUs each run asks Ray for (default 1)")
    p.add_argument("--gpus-per-run", type=float, default=0.0, help="GPUs each run asks Ray for (default 0)")
    p.add_argument("--max-parallel", type=_positive_count, help="at most this many runs at once (default: what the "
                                                                "cluster's CPUs allow)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None,
                   help="where each run's networks run (default: cuda when --gpus-per-run > 0, else cpu)")
    p.add_argument("--batch-seeds", choices=("auto", "on", "off"), default="auto",
                   help="train the seeds of one game and agent together in one process, as train --seeds does: "
                        "on (every such group one batch), off (one run per seed), auto (batches on a GPU only, "
                        "where the runs outnumber the runs the sweep can run at once; on a CPU one-thread runs "
                        "side by side were as fast; default auto)")
    p.add_argument("--files", choices=("auto", "shared", "ray"), default="auto",
                   help="how the runs' files reach SWEEP_DIR: shared (every node writes into it: one machine, NFS), "
                        "ray (each run trains in its node's temp directory and sends its checkpoints and the "
                        "finished run to SWEEP_DIR through Ray), auto (ray from the nodes that do not see "
                        "SWEEP_DIR, shared from the others; default auto)")

    p = sub.add_parser("eval", help="evaluate a trained agent")
    p.add_argument("run", type=Path, help="a run directory, one checkpoint folder, or a model file (.safetensors)")
    p.add_argument("--episodes", type=_positive_count, help="default: the run's preset (nature 30, report 10)")
    p.add_argument("--epsilon", type=_probability, help="default: the run's preset (nature 0.05, report 0.01)")
    p.add_argument("--protocol", choices=FIELDS["protocol"].metadata["choices"],
                   help="default: the protocol the run trained under")
    p.add_argument("--seed", type=_seed, default=0,
                   help="seed of the evaluation episodes (default 0); the same seed plays the same episodes: "
                        "episode i is the same whatever --episodes is")
    p.add_argument("--game", help=GAME_CHECK_HELP)
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help=DEVICE_HELP)
    p.add_argument("--out", type=Path, metavar="FILE",
                   help="write the result here (default: eval-PROTOCOL-epsE-Nep-seedS.json in the run directory; "
                        "Ctrl-C writes the finished episodes to partial-eval-....json and exits 130)")

    sub.add_parser("games", help="list the games (ROM ids and the names they are shown by)")

    p = sub.add_parser("export", help="write a run's weights and config as one safetensors file")
    p.add_argument("run", type=Path, help="a run directory")
    p.add_argument("out", type=Path, help="the file to write, e.g. model.safetensors")

    p = sub.add_parser("plot", help="draw the training curves of one or more runs")
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN", help="run directories (seeds of one setting are "
                   "drawn as their mean with a 95%% confidence band)")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="where the figures go (default: RUN/plots for one run, plots/ for several)")

    p = sub.add_parser("inspect", help="what the network valued: extreme-Q frames, value trace, saliency, video")
    p.add_argument("run", type=Path, help="a run directory, one checkpoint folder, or a model file (.safetensors)")
    p.add_argument("--episodes", type=_positive_count, default=1,
                   help="evaluation episodes to play and record (default 1; the value trace and video show the first)")
    p.add_argument("--epsilon", type=_probability, help="default: the run's preset (nature 0.05, report 0.01)")
    p.add_argument("--protocol", choices=FIELDS["protocol"].metadata["choices"],
                   help="default: the protocol the run trained under")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the episodes (default 0)")
    p.add_argument("--game", help=GAME_CHECK_HELP)
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help=DEVICE_HELP)
    p.add_argument("--no-video", action="store_true", help="skip the mp4 of the first episode")
    p.add_argument("--out", type=Path, metavar="DIR", help="where it all goes (default: RUN/inspect, or beside a "
                   "model file)")

    p = sub.add_parser("report", help="one self-contained HTML page per run (or per set of runs)")
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN", help="run directories")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="where the page and its pictures go (default: RUN/report for one run, report/ for several)")

    p = sub.add_parser("settings", help="list every setting with its default and unit")
    p.add_argument("--agent", "--preset", dest="preset", metavar="AGENT", default="nature",
                   help="whose settings to show (default nature; 'atari-dqn agents' lists them)")

    sub.add_parser("agents", help="list the agents (presets): each one's paper and what differs from nature")

    p = sub.add_parser("bench", help="measure speed and memory on this machine")
    p.add_argument("--game", help="the game whose env is timed (default: the agent's, DemonAttack; MinAtar/Breakout "
                                  "for MinAtar agents)")
    p.add_argument("--envs", type=_positive_count, help="K environments (default: the nature preset's, 4)")
    p.add_argument("--agent", "--preset", dest="preset", metavar="AGENT", default="nature",
                   help="the agent whose update, sampler and replay memory are measured (default nature)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help=DEVICE_HELP)
    p.add_argument("--seconds", type=_positive_seconds, default=10.0,
                   help="seconds spent on each measurement (default 10)")
    p.add_argument("--seeds", metavar="S", help="seed batches to time against one run instead, e.g. 8 or 1,2,4,8: "
                   "updates/s and train frames/s of each seed, and the gain over single runs")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    for action in sub._choices_actions:  # each command's --help opens with what it does
        sub.choices[action.dest].description = sub.choices[action.dest].description or action.help[0].upper() + \
            action.help[1:] + "."
    return parser


# What each subcommand does: atari_dqn.commands, one function per subcommand.
COMMANDS = {name: getattr(commands, f"cmd_{name}") for name in
            ("train", "eval", "plot", "inspect", "report", "sweep", "games", "settings", "agents", "bench", "export")}


def main(argv: list[str] | None = None) -> int:
    with _no_empty_torch_cache():
        return _main(argv)


@contextlib.contextmanager
def _no_empty_torch_cache() -> Iterator[None]:
    """Leave no empty `torchinductor_USER/` in the temp folder. torch's Adam imports torch._dynamo in its
    first step (and without `optimizers.without_compiler_import`, every optimizer when it is made),
    and that import creates the compiler's cache folder, though nothing here is ever compiled (a
    sweep's Ray workers make it too). A folder that was not there when the command started and is empty at its end is
    removed; one that was there before, or holds anything, stays."""
    import getpass
    import os
    import tempfile

    if "TORCHINDUCTOR_CACHE_DIR" in os.environ:  # the user's own choice: not ours to touch
        yield
        return
    try:
        user = getpass.getuser()
    except (KeyError, OSError):
        user = f"uid_{os.getuid()}"
    default = Path(tempfile.gettempdir()) / f"torchinductor_{user}"
    existed = default.exists()
    try:
        yield
    finally:
        if not existed:
            with contextlib.suppress(OSError):
                default.rmdir()  # only if it is there and empty


def _main(argv: list[str] | None) -> int:
    try:
        args = build_parser().parse_args(argv)
        if args.command in ("train", "bench", "sweep"):  # the commands that make optimizers
            from atari_dqn.learning.optimizers import without_compiler_import

            without_compiler_import()
        code = COMMANDS[args.command](args)
        sys.stdout.flush()  # inside the try: a reader that left (`| head`) ends quietly below
        return code
    except UserError as e:
        print(f"atari-dqn: error: {' '.join(str(e).split())}", file=sys.stderr)  # one line, always
        return EXIT_USAGE
    except BrokenPipeError:  # `atari-dqn games | head`: the reader left; end quietly, as Unix tools do
        _silence_stdout()
        return 128 + 13  # what a shell reports for a process ended by SIGPIPE
    except OSError as e:  # a full disk or an unwritable file anywhere else: still one line
        where = f" ({e.filename})" if e.filename else ""
        print(f"atari-dqn: error: {e.strerror or e}{where}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("atari-dqn: interrupted", file=sys.stderr)
        return 130


def _silence_stdout() -> None:
    """Point stdout at /dev/null so that Python's final flush of the dead pipe cannot complain."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


if __name__ == "__main__":
    sys.exit(main())
