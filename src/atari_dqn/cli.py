"""The `atari-dqn` command: train, eval, games, bench.

Every expected error (bad input, an unusable file) becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NoReturn

from atari_dqn.errors import UserError

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line, not the usage text plus a line."""

    def error(self, message: str) -> NoReturn:
        command = self.prog.partition(" ")[2]
        raise UserError(f"{command + ': ' if command else ''}{message} (see '{self.prog} --help')")


def _device(name: str):
    from atari_dqn.api import resolve_device

    return resolve_device(name)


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
    p.add_argument("--game", help="any ALE game, e.g. DemonAttack, pong, ALE/Breakout-v5 (default DemonAttack)")
    p.add_argument("--agent", "--preset", dest="preset", metavar="AGENT",
                   help="the settings to start from: nature (Mnih et al. 2015, the default); report (the student "
                        "report 'Playing ATARI with Reinforcement Learning' on DemonAttack); "
                        f"{', '.join(name for name in PRESETS if name not in ('nature', 'report'))} "
                        "('atari-dqn agents' says what each is)")
    p.add_argument("--frames", type=_frame_count,
                   help="training length in emulator frames, e.g. 10M (default: the paper's 200M)")
    p.add_argument("--seed", type=_seed, help="seed of every random number generator of the run (default 0)")
    p.add_argument("--resume", type=Path, metavar="RUN_DIR",
                   help="continue this run from its newest checkpoint (--frames may extend it)")
    p.add_argument("--envs", type=_positive_count, help="K environments stepped together (default: the preset's)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help=DEVICE_HELP)
    p.add_argument("--run-dir", type=Path, help="where the run is written (default: runs/GAME-PRESET-seedN)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override any setting, e.g. --set batch_size=64 (repeatable)")
    p.add_argument("--force", action="store_true", help="start afresh even if the run directory exists")
    p.add_argument("--no-progress", action="store_true", help="no progress bar or progress lines")

    p = sub.add_parser("sweep", help="train and evaluate games x agents x seeds on Ray, then one report",
                       epilog="Each run is an ordinary run directory SWEEP_DIR/GAME-AGENT-seedN; run the same command "
                              "again (or --resume SWEEP_DIR) to continue a stopped sweep, skipping finished runs.")
    p.add_argument("--games", help="comma-separated games, e.g. Breakout,Pong")
    p.add_argument("--suite", choices=("atari5", "atari100k", "atari57"),
                   help="a named set of games (atari100k also trains under its protocol)")
    p.add_argument("--agents", default="nature", help="comma-separated agents (default nature)")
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
    p.add_argument("--game", default="DemonAttack", help="the game whose env is timed (default DemonAttack)")
    p.add_argument("--envs", type=_positive_count, help="K environments (default: the nature preset's, 4)")
    p.add_argument("--agent", "--preset", dest="preset", metavar="AGENT", default="nature",
                   help="the agent whose update, sampler and replay memory are measured (default nature)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help=DEVICE_HELP)
    p.add_argument("--seconds", type=_positive_seconds, default=10.0,
                   help="seconds spent on each measurement (default 10)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    for action in sub._choices_actions:  # each command's --help opens with what it does
        sub.choices[action.dest].description = sub.choices[action.dest].description or action.help[0].upper() + \
            action.help[1:] + "."
    return parser


def cmd_train(args: argparse.Namespace) -> int:
    from atari_dqn import api
    from atari_dqn.config import parse_overrides

    if args.resume is not None:
        return _resume(args)
    overrides = parse_overrides(args.overrides)
    overrides["game"] = "DemonAttack" if args.game is None else args.game
    overrides["seed"] = 0 if args.seed is None else args.seed
    for flag, key, value in (("--frames", "total_frames", args.frames), ("--envs", "num_envs", args.envs)):
        if value is None:
            continue
        if key in overrides and overrides[key] != value:
            raise UserError(f"{flag} {value:,} and --set {key}={overrides[key]:,} disagree; give one of them")
        overrides[key] = value
    config = api.make_config("nature" if args.preset is None else args.preset, **overrides)
    device = _device(args.device)
    run_dir = args.run_dir or api.default_run_dir(config)
    return _done(api.train(config, run_dir, device=device, force=args.force, progress=not args.no_progress,
                           log=lambda line: print(line, flush=True)))


def _resume(args: argparse.Namespace) -> int:
    from atari_dqn import api

    given = [flag for flag, value in (("--game", args.game), ("--agent", args.preset), ("--seed", args.seed),
                                      ("--envs", args.envs), ("--run-dir", args.run_dir), ("--set", args.overrides),
                                      ("--force", args.force or None)) if value not in (None, [])]
    if given:
        raise UserError(f"--resume continues a run with its own settings; drop {', '.join(given)} "
                        f"(only --frames, --device and --no-progress may be given)")
    return _done(api.resume(args.resume, total_frames=args.frames, device=_device(args.device),
                            progress=not args.no_progress))


def _done(result) -> int:
    """0 for a run that reached its frames; 130 (SIGINT) or 143 (SIGTERM) for one stopped early with a
    checkpoint, so that `atari-dqn train ... && atari-dqn eval ...` does not evaluate a half-trained run."""
    if not result.stopped_early:
        print(f"done: {result.frames:,} frames, {result.updates:,} updates, {result.episodes:,} episodes; "
              f"model in {result.run_dir / 'model.safetensors'}", flush=True)
    return result.exit_code


def cmd_eval(args: argparse.Namespace) -> int:
    from atari_dqn import api
    from atari_dqn.envs.games import display_name
    from atari_dqn.envs.scores import DER_PUBLISHED, atari100k_reference, comparison_lines, human_normalized
    from atari_dqn.files import check_writable
    from atari_dqn.runs.evaluate import EvalInterrupted, evaluate_run
    from atari_dqn.runs.progress import EpisodeLines
    from atari_dqn.runs.rundir import eval_path

    path: Path = args.run
    policy = api.load_policy(path, device=_device(args.device), game=args.game)
    config = policy.config
    episodes = args.episodes or config.eval_episodes
    epsilon = config.eval_epsilon if args.epsilon is None else args.epsilon
    protocol = args.protocol or config.protocol
    out_path = args.out or eval_path(path, protocol, epsilon, episodes, args.seed)
    check_writable(out_path)  # before the first line: a result that cannot be written is all it says
    trained = ", ".join(f"{v:,} {unit}" for v, unit in ((policy.frames, "frames"), (policy.updates, "updates"))
                        if v is not None) or "training length not recorded"
    print(f"weights: {policy.source} ({trained})")
    if policy.note:
        print(f"  ({policy.note})")
    print(f"{display_name(config.game)}: {episodes:,} episode{'s' if episodes != 1 else ''}, epsilon {epsilon}, "
          f"protocol {protocol}, seed {args.seed}", flush=True)
    lines = EpisodeLines(episodes)
    try:
        result, out_path = evaluate_run(
            path, policy, episodes=episodes, epsilon=epsilon, protocol=protocol, seed=args.seed, out=out_path,
            on_episode=lambda i, score, frames: lines.line(f"  episode {i + 1:3d}: score {score:10.1f}  "
                                                           f"({frames:,} frames)"))
    except EvalInterrupted as stop:
        lines.close()
        if not stop.finished:
            said = f"interrupted before any of the {episodes:,} episodes ended; nothing written"
        else:
            said = f"{stop}; " + (f"wrote {stop.partial}" if stop.partial else stop.error)
        print(f"atari-dqn: {said}", file=sys.stderr)
        return 130
    finally:
        lines.close()
    print(f"mean {result.mean:.1f} ± {result.std:.1f}")
    for line in comparison_lines(result.mean, config.game):
        print(line)
    if result.protocol["name"] == "atari100k" and (der := atari100k_reference(config.game)) is not None:
        print(f"{DER_PUBLISHED} after 100k agent steps: {der.der:g} (mean of {der.der_runs} runs); "
              f"human-normalized {human_normalized(der.der, der):.1f}%")
    print(f"wrote {out_path}")
    return 0


def cmd_games(args: argparse.Namespace) -> int:
    from atari_dqn.envs.games import TOY_GAME, all_games, display_name
    from atari_dqn.envs.scores import reference_scores

    for rom_id in all_games():
        mark = "" if reference_scores(rom_id) else "   (no reference scores)"
        print(f"{display_name(rom_id):24s} {rom_id}{mark}")
    print(f"{'Catch':24s} {TOY_GAME}   (built-in toy game for tests)")
    return 0


def _runs_and_out(args: argparse.Namespace, name: str):
    """The runs `plot` and `report` read, and where they write: --out, else RUN/NAME for one run
    and NAME/ here for several."""
    from atari_dqn.runs.rundata import load_run

    runs = [load_run(path) for path in args.runs]
    return runs, args.out or (args.runs[0] / name if len(args.runs) == 1 else Path(name))


def cmd_plot(args: argparse.Namespace) -> int:
    from atari_dqn.views.plots import plot_runs

    runs, out = _runs_and_out(args, "plots")
    try:
        written = plot_runs(runs, out, warn=lambda message: print(message, file=sys.stderr))
    except OSError as e:
        raise UserError(f"cannot write the figures to {out}: {e.strerror or e}") from None
    for run in runs:
        if run.skipped_rows:
            print(f"note: {run.path}: {run.skipped_rows} CSV row(s) left out (half written or damaged)",
                  file=sys.stderr)
    for path in written:
        print(f"wrote {path}")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from atari_dqn import api
    from atari_dqn.files import check_writable
    from atari_dqn.runs.progress import EpisodeLines
    from atari_dqn.views.inspection import RecordingInterrupted, record, write_outputs, write_partial

    policy = api.load_policy(args.run, device=_device(args.device), game=args.game)
    out = args.out or (args.run / "inspect" if args.run.is_dir() else args.run.with_name(f"{args.run.stem}.inspect"))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot write to {out}: {e.strerror or e}; pass --out DIR in a writable place") from None
    check_writable(out / "inspect.json", "--out DIR")
    episodes = args.episodes
    print(f"weights: {policy.source}", flush=True)
    lines = EpisodeLines(episodes)
    frames_per_step = policy.config.action_repeat_frames

    def ended(index: int, score: float, steps: int) -> None:
        lines.line(f"  episode {index + 1:3d}: score {score:10.1f}  ({steps:,} agent steps, "
                   f"{steps * frames_per_step:,} frames)")

    try:
        rec = record(policy, episodes=episodes, epsilon=args.epsilon, seed=args.seed, protocol=args.protocol,
                     on_episode=ended)
    except RecordingInterrupted as stop:
        lines.close()
        done = len(stop.recording.scores)
        if not done:
            print(f"atari-dqn: interrupted before the first of {episodes:,} episodes ended; nothing written",
                  file=sys.stderr)
            return 130
        try:
            steps, summary = write_partial(stop.recording, policy, out, episodes)
        except OSError as e:
            print(f"atari-dqn: interrupted after {done:,} of {episodes:,} episodes; cannot write to {out}: "
                  f"{e.strerror or e}", file=sys.stderr)
            return 130
        print(f"atari-dqn: interrupted after {done:,} of {episodes:,} episodes; wrote {steps} and {summary} "
              f"(their steps; the figures need every episode: run again with --episodes {done} for them)",
              file=sys.stderr)
        return 130
    finally:
        lines.close()
    count = len(rec.scores)
    print(f"{count:,} episode{'s' if count != 1 else ''}, {len(rec.q):,} agent steps, scores "
          f"{', '.join(f'{s:g}' for s in rec.scores)}; highest max-Q {rec.highest.value:.3f}, "
          f"lowest {rec.lowest.value:.3f}")
    print(f"drawing the figures{'' if args.no_video else ' and the video'} into {out}", flush=True)
    try:
        written = write_outputs(rec, policy, out, video=not args.no_video)
    except OSError as e:
        raise UserError(f"cannot write to {out}: {e.strerror or e}") from None
    for path in written:
        print(f"wrote {path}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from atari_dqn.views.report import write_report

    runs, out = _runs_and_out(args, "report")
    try:
        page = write_report(runs, out, warn=lambda message: print(message, file=sys.stderr))
    except OSError as e:
        raise UserError(f"cannot write the report to {out}: {e.strerror or e}") from None
    print(f"wrote {page} (open it in a browser; it needs no network)")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from atari_dqn.config import parse_overrides
    from atari_dqn.sweep import driver as sweep

    if args.ray is not None:
        sweep.check_address(args.ray)
    if args.resume is not None:
        if args.games or args.suite or args.out:
            raise UserError("--resume SWEEP_DIR takes the sweep's runs from its sweep.json; give no --games, "
                            "--suite or --out with it")
        out = args.resume
        specs = sweep.load_spec(out)
    else:
        if args.out is None:
            raise UserError("give the sweep's directory with --out SWEEP_DIR")
        if bool(args.games) == bool(args.suite):
            raise UserError("give the games with either --games or --suite")
        games = sweep.suite_games(args.suite) if args.suite else [g for g in args.games.split(",") if g.strip()]
        device = args.device or ("cuda" if args.gpus_per_run > 0 else "cpu")
        out = args.out
        specs = sweep.plan(out, games, [a.strip() for a in args.agents.split(",") if a.strip()],
                           sweep.parse_seeds(args.seeds), frames=args.frames,
                           overrides=parse_overrides(args.overrides), device=device, suite=args.suite)
        sweep.save_spec(out, specs)
    print(f"sweep of {len(specs)} run{'s' if len(specs) != 1 else ''} into {out}", flush=True)
    result = sweep.run_sweep(specs, out, ray_address=args.ray, cpus_per_run=args.cpus_per_run,
                             gpus_per_run=args.gpus_per_run, max_parallel=args.max_parallel, files=args.files,
                             log=lambda line: print(line, flush=True))
    for line in sweep.summary_lines(result):
        print(line)
    if result.stopped:
        return 130
    return 1 if result.failed else 0


def cmd_settings(args: argparse.Namespace) -> int:
    from atari_dqn.config import PRESETS, settings_listing

    if args.preset not in PRESETS:
        raise UserError(f"unknown agent {args.preset!r}; choose one of {', '.join(PRESETS)}")
    print(settings_listing(args.preset), end="")
    return 0


def cmd_agents(args: argparse.Namespace) -> int:
    from atari_dqn.config import AGENT_SUMMARIES

    width = max(map(len, AGENT_SUMMARIES))
    for name, summary in AGENT_SUMMARIES.items():
        print(f"{name:<{width}}  {summary}")
    print("train one with: atari-dqn train --agent NAME --game GAME; its settings: atari-dqn settings --agent NAME")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from atari_dqn.envs.games import normalize_game
    from atari_dqn.runs.bench import format_report, run_bench

    report = run_bench(normalize_game(args.game), device=_device(args.device), num_envs=args.envs,
                       seconds=args.seconds, preset=args.preset,
                       log=lambda line: print(line, file=sys.stderr, flush=True))  # stdout: the report alone
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from atari_dqn.runs.checkpoint import is_model_file, save_weights
    from atari_dqn.runs.policy import load_weights

    if not args.run.is_dir():
        raise UserError(f"export: {args.run} is not a run directory")
    if args.out.is_symlink() or (args.out.exists() and not (args.out.is_file() and is_model_file(args.out))):
        raise UserError(f"export: {args.out} exists and is not an atari-dqn model file; nothing was written "
                        f"(choose another file name, or remove it first)")
    tensors, config, num_actions, _, frames, updates, _ = load_weights(args.run)
    try:
        save_weights(args.out, tensors, config, num_actions, frames=frames, updates=updates)
    except OSError as e:
        raise UserError(f"cannot write {args.out}: {e.strerror or e}") from None
    print(f"wrote {args.out} ({num_actions} actions, {config.game}); evaluate it with: atari-dqn eval {args.out}")
    return 0


COMMANDS = {"train": cmd_train, "eval": cmd_eval, "plot": cmd_plot, "inspect": cmd_inspect, "report": cmd_report, "sweep": cmd_sweep, "games": cmd_games, "settings": cmd_settings, "agents": cmd_agents,
            "bench": cmd_bench, "export": cmd_export}


def main(argv: list[str] | None = None) -> int:
    with _no_empty_torch_cache():
        return _main(argv)


@contextlib.contextmanager
def _no_empty_torch_cache() -> Iterator[None]:
    """Leave no empty `torchinductor_USER/` in the temp folder. torch imports torch._dynamo when the
    first optimizer is made (its methods are wrapped to keep the compiler out), and that import
    creates the compiler's cache folder, though nothing here is ever compiled (a sweep's Ray workers
    make it too). A folder that was not there when the command started and is empty at its end is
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
