"""The `atari-dqn` command: train, eval, games, bench.

Every expected error (bad input, an unusable file) becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from atari_dqn.errors import UserError
from atari_dqn.runlock import LOCK_NAME, RunLock

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line, not the usage text plus a line."""

    def error(self, message: str) -> NoReturn:
        command = self.prog.partition(" ")[2]
        raise UserError(f"{command + ': ' if command else ''}{message} (see '{self.prog} --help')")


def _device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA GPU is available on this machine (use --device cpu or auto)")
    return torch.device(name)


def _positive_count(text: str) -> int:
    from atari_dqn.config import parse_count

    try:
        value = parse_count(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text!r}")
    return value


def _frame_count(text: str) -> int:
    """A training length: a positive count no larger than the config allows."""
    from atari_dqn.config import MAX_FRAMES

    value = _positive_count(text)
    if value > MAX_FRAMES:
        raise argparse.ArgumentTypeError(f"at most {MAX_FRAMES:.0e} frames, got {text!r}")
    return value


def _number(accept: Callable[[float], bool], wanted: str) -> Callable[[str], float]:
    """An argparse type: a float for which `accept` holds, else an error saying what is `wanted`."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not accept(value):
            raise argparse.ArgumentTypeError(f"must be {wanted}, got {text!r}")
        return value
    return parse


def _seed(text: str) -> int:
    """A seed: a whole number in [0, 2**31 - 1], the range every generator here takes."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if not 0 <= value <= 2**31 - 1:
        raise argparse.ArgumentTypeError(f"must be in [0, 2147483647], got {text!r}")
    return value


_positive_seconds = _number(lambda v: math.isfinite(v) and v > 0, "a positive number of seconds")
_probability = _number(lambda v: 0.0 <= v <= 1.0, "in [0, 1]")


DEVICE_HELP = "where the networks run: cpu, cuda, or auto (a CUDA GPU when there is one; default auto)"


def build_parser() -> argparse.ArgumentParser:
    from atari_dqn import __version__

    parser = _Parser(prog="atari-dqn", description="Nature DQN and its successors on Atari 2600 games.")
    parser.add_argument("--version", action="version", version=f"atari-dqn {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("train", help="train an agent, or resume a run",
                       epilog="Every setting, with its default and unit: 'atari-dqn settings' or docs/settings.md; "
                              "change any with --set KEY=VALUE.")
    p.add_argument("--game", help="any ALE game, e.g. DemonAttack, pong, ALE/Breakout-v5 (default DemonAttack)")
    p.add_argument("--preset", help="nature (Extended Data Table 1, the default) or report (the DemonAttack report)")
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

    p = sub.add_parser("eval", help="evaluate a trained agent")
    p.add_argument("run", type=Path, help="a run directory, one checkpoint folder, or a model file (.safetensors)")
    p.add_argument("--episodes", type=_positive_count, help="default: the run's preset (nature 30, report 10)")
    p.add_argument("--epsilon", type=_probability, help="default: the run's preset (nature 0.05, report 0.01)")
    p.add_argument("--protocol", choices=("nature", "sticky"), help="default: the protocol the run trained under")
    p.add_argument("--seed", type=_seed, default=0,
                   help="seed of the evaluation episodes (default 0); the same seed plays the same episodes")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help=DEVICE_HELP)
    p.add_argument("--out", type=Path, metavar="FILE",
                   help="write the result here (default: eval-PROTOCOL-epsE-Nep-seedS.json in the run directory)")

    sub.add_parser("games", help="list the games (ROM ids and the names they are shown by)")

    p = sub.add_parser("export", help="write a run's weights and config as one safetensors file")
    p.add_argument("run", type=Path, help="a run directory")
    p.add_argument("out", type=Path, help="the file to write, e.g. model.safetensors")

    p = sub.add_parser("settings", help="list every setting with its default and unit")
    p.add_argument("--preset", default="nature", help="whose defaults to show: nature or report (default nature)")

    p = sub.add_parser("bench", help="measure speed and memory on this machine")
    p.add_argument("--game", default="DemonAttack", help="the game whose env is timed (default DemonAttack)")
    p.add_argument("--envs", type=_positive_count, help="K environments (default: the nature preset's, 4)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help=DEVICE_HELP)
    p.add_argument("--seconds", type=_positive_seconds, default=10.0,
                   help="seconds spent on each measurement (default 10)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def cmd_train(args: argparse.Namespace) -> int:
    from atari_dqn.config import make_config, parse_overrides
    from atari_dqn.games import display_name, normalize_game
    from atari_dqn.replay import memory_bytes
    from atari_dqn.train import Trainer

    if args.resume is not None:
        return _resume(args)
    overrides = parse_overrides(args.overrides)
    overrides["game"] = normalize_game("DemonAttack" if args.game is None else args.game)
    overrides["seed"] = 0 if args.seed is None else args.seed
    for flag, key, value in (("--frames", "total_frames", args.frames), ("--envs", "num_envs", args.envs)):
        if value is None:
            continue
        if key in overrides and overrides[key] != value:
            raise UserError(f"{flag} {value:,} and --set {key}={overrides[key]:,} disagree; give one of them")
        overrides[key] = value
    config = make_config("nature" if args.preset is None else args.preset, overrides)
    device = _device(args.device)
    run_dir = args.run_dir or Path("runs") / f"{display_name(config.game)}-{config.preset}-seed{config.seed}"
    if run_dir.exists() and not run_dir.is_dir():
        raise UserError(f"--run-dir {run_dir} is a file, not a directory")
    created = not run_dir.exists()
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create run directory {run_dir}: {e.strerror}") from None
    with RunLock(run_dir):  # refuses while another process trains here
        if not created and any(p.name != LOCK_NAME for p in run_dir.iterdir()):
            if not args.force:
                raise UserError(_existing_run_message(run_dir))
            _clear_run_dir(run_dir)
        print(f"training {display_name(config.game)} ({config.preset} preset, {config.protocol} protocol) for "
              f"{config.total_frames:,} frames ({config.total_frames // config.action_repeat_frames:,} agent "
              f"steps) on {device}, {config.num_envs} envs, replay memory {config.replay_capacity_steps:,} transitions "
              f"({memory_bytes(config.replay_capacity_steps, config.num_envs) / 1e9:.2f} GB); run directory {run_dir}",
              flush=True)
        return _train(Trainer(config, run_dir, device, progress=not args.no_progress), run_dir)


def _existing_run_message(run_dir: Path) -> str:
    from atari_dqn.checkpoint import complete_checkpoints

    if complete_checkpoints(run_dir):
        return (f"run directory {run_dir} already exists; continue it with --resume {run_dir}, "
                f"or pass --force to start it again from scratch")
    return (f"run directory {run_dir} holds a run that saved no checkpoint (it cannot be resumed); "
            f"pass --force to start it again from scratch, or choose another --run-dir")


def _resume(args: argparse.Namespace) -> int:
    from atari_dqn.train import Trainer

    given = [flag for flag, value in (("--game", args.game), ("--preset", args.preset), ("--seed", args.seed),
                                      ("--envs", args.envs), ("--run-dir", args.run_dir), ("--set", args.overrides),
                                      ("--force", args.force or None)) if value not in (None, [])]
    if given:
        raise UserError(f"--resume continues a run with its own settings; drop {', '.join(given)} "
                        f"(only --frames, --device and --no-progress may be given)")
    run_dir: Path = args.resume
    if not run_dir.is_dir():
        raise UserError(f"--resume {run_dir}: no such run directory")
    device = _device(args.device)
    with RunLock(run_dir):
        trainer = Trainer.resume(run_dir, device, total_frames=args.frames, progress=not args.no_progress)
        return _train(trainer, run_dir)


def _train(trainer, run_dir: Path) -> int:
    result = trainer.run()
    if not result.stopped_early:
        print(f"done: {result.frames:,} frames, {result.updates:,} updates, {result.episodes:,} episodes; "
              f"model in {run_dir / 'model.safetensors'}", flush=True)
    return 0


def _clear_run_dir(run_dir: Path) -> None:
    """--force: remove what an earlier run left (only the files a run writes), completely or not at all
    started: a file that cannot be removed ends the command before the new run writes anything."""
    import shutil

    from atari_dqn.checkpoint import CHECKPOINTS_DIR

    names = ["config.json", "episodes.csv", "train.csv", "evals.csv", "summary.json", "model.safetensors",
             CHECKPOINTS_DIR, "tensorboard"]
    paths = [run_dir / name for name in names] + sorted(run_dir.glob("eval-*.json"))
    for path in paths:
        try:
            if path.is_symlink() or path.is_file():
                path.unlink()  # a link goes, never what it points to
            elif path.is_dir():
                shutil.rmtree(path)
        except OSError as e:
            raise UserError(f"--force: cannot remove {path}: {e.strerror or e}; the old run is not fully "
                            f"removed, so no new run was started in {run_dir}") from None


@dataclass
class _Weights:
    """A Q-network's weights with what they are: where they came from and how long they trained."""

    tensors: dict
    config: object
    num_actions: int
    source: Path
    frames: int | None
    updates: int | None
    note: str | None = None


def _from_checkpoint(state: dict, directory: Path) -> _Weights:
    from atari_dqn.checkpoint import STATE_FILE
    from atari_dqn.config import config_from_dict
    from atari_dqn.train import check_state

    source = directory / STATE_FILE
    try:
        config = config_from_dict(state["config"], older_versions=True)
    except (KeyError, TypeError, ValueError) as e:
        raise UserError(f"{source} does not hold a usable atari-dqn training config ({e})") from None
    except UserError as e:
        raise UserError(f"{source}: {e}") from None
    check_state(state, config, source, weights_only=True)
    return _Weights(state["agent"]["online"], config, state["num_actions"], directory,
                    state["counters"]["steps"] * config.action_repeat_frames, state["counters"]["updates"])


def _load_weights(path: Path) -> _Weights:
    """The weights of a model file, of one checkpoint folder, or of a run directory: its
    model.safetensors, unless the run's newest checkpoint is newer (a resumed run killed with -9)."""
    from atari_dqn.checkpoint import (STATE_FILE, complete_checkpoints, load_checkpoint, load_model,
                                      load_run_checkpoint, model_training, verify_checkpoint_dir)
    from atari_dqn.train import MODEL_NAME

    if path.is_dir() and (path / STATE_FILE).is_file():
        verify_checkpoint_dir(path)
        return _from_checkpoint(load_checkpoint(path / STATE_FILE), path)
    if path.is_dir():
        model, checkpoints = path / MODEL_NAME, complete_checkpoints(path)
        newest = int(checkpoints[-1].name) if checkpoints and checkpoints[-1].name.isdigit() else None
        if model.exists():
            frames, updates = model_training(model)
            if newest is None or frames is None or frames >= newest:
                return _Weights(*load_model(model), model, frames, updates)
            note = (f"the newest checkpoint ({newest:,} frames) is newer than {MODEL_NAME} ({frames:,} frames): "
                    f"the run went on after the model was written, so the checkpoint is evaluated")
        elif checkpoints:
            note = f"no {MODEL_NAME} yet: the newest checkpoint is evaluated"
        else:
            raise UserError(f"{path} holds neither {MODEL_NAME} nor a checkpoint")
        state, _, directory = load_run_checkpoint(path, warn=lambda m: print(m, file=sys.stderr))
        weights = _from_checkpoint(state, directory)
        weights.note = note
        return weights
    if path.exists():
        return _Weights(*load_model(path), path, *model_training(path))
    raise UserError(f"no run directory or model file at {path}")


def _check_writable(path: Path) -> None:
    """Before a long evaluation: fail now, not after it, if its result cannot be written."""
    import os

    parent = path.parent
    if path.is_dir() or not parent.is_dir() or not os.access(parent, os.W_OK) \
            or (path.exists() and not os.access(path, os.W_OK)):
        raise UserError(f"cannot write the result to {path}; pass --out FILE in a writable place")


def eval_path(path: Path, protocol: str, epsilon: float, episodes: int, seed: int) -> Path:
    """Where `eval` writes its result: one file per protocol, epsilon, episode count and seed, in the
    run directory or beside the model file, so that no evaluation overwrites another."""
    name = f"eval-{protocol}-eps{epsilon:g}-{episodes}ep-seed{seed}.json"
    return path / name if path.is_dir() else path.with_name(f"{path.stem}.{name}")


def cmd_eval(args: argparse.Namespace) -> int:
    import torch

    from atari_dqn.evaluate import evaluate
    from atari_dqn.files import write_text
    from atari_dqn.games import display_name, normalize_game
    from atari_dqn.networks import QNetwork, use_bf16
    from atari_dqn.scores import comparison, comparison_lines

    path: Path = args.run
    weights = _load_weights(path)
    tensors, config, num_actions = weights.tensors, weights.config, weights.num_actions
    try:  # a model of a game this ale-py does not ship: one line, not a crash
        config = config.replace(game=normalize_game(config.game))
    except UserError as e:
        raise UserError(f"{weights.source}: {e}") from None
    device = _device(args.device)
    network = QNetwork(num_actions, config.history_frames, bf16=use_bf16(config.precision, device))
    try:
        network.load_state_dict(tensors)
    except (RuntimeError, TypeError, AttributeError, KeyError, ValueError):
        raise UserError(f"{weights.source}: the weights do not fit a Nature Q-network with {num_actions} actions") from None
    network.to(device)
    episodes = args.episodes or config.eval_episodes
    epsilon = config.eval_epsilon if args.epsilon is None else args.epsilon
    out_path = args.out or eval_path(path, args.protocol or config.protocol, epsilon, episodes, args.seed)
    _check_writable(out_path)
    result = evaluate(network, config, episodes=episodes, epsilon=epsilon, seed=args.seed,
                      protocol=args.protocol, device=device)
    name = display_name(config.game)
    trained = ", ".join(f"{v:,} {unit}" for v, unit in ((weights.frames, "frames"), (weights.updates, "updates"))
                        if v is not None) or "training length not recorded"
    print(f"weights: {weights.source} ({trained})")
    if weights.note:
        print(f"  ({weights.note})")
    print(f"{name}: {episodes} episodes, epsilon {epsilon}, protocol {result.protocol['name']}, seed {args.seed}")
    for i, (score, length) in enumerate(zip(result.scores, result.lengths_frames), 1):
        print(f"  episode {i:3d}: score {score:10.1f}  ({length:,} frames)")
    print(f"mean {result.mean:.1f} ± {result.std:.1f}")
    for line in comparison_lines(result.mean, config.game):
        print(line)
    try:
        write_text(out_path, json.dumps({
            **result.to_dict(),
            "weights": {"path": str(weights.source), "frames": weights.frames, "updates": weights.updates,
                        "note": weights.note},
            "comparison": comparison(result.mean, config.game)}, indent=2) + "\n")
    except OSError as e:
        raise UserError(f"cannot write {out_path}: {e.strerror}") from None
    print(f"wrote {out_path}")
    return 0


def cmd_games(args: argparse.Namespace) -> int:
    from atari_dqn.games import TOY_GAME, all_games, display_name
    from atari_dqn.scores import reference_scores

    for rom_id in all_games():
        mark = "" if reference_scores(rom_id) else "   (no reference scores)"
        print(f"{display_name(rom_id):24s} {rom_id}{mark}")
    print(f"{'Catch':24s} {TOY_GAME}   (built-in toy game for tests)")
    return 0


def cmd_settings(args: argparse.Namespace) -> int:
    from atari_dqn.config import settings_listing

    print(settings_listing(args.preset), end="")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from atari_dqn.bench import format_report, run_bench
    from atari_dqn.games import normalize_game

    report = run_bench(normalize_game(args.game), device=_device(args.device), num_envs=args.envs,
                       seconds=args.seconds)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from atari_dqn.checkpoint import save_weights

    if not args.run.is_dir():
        raise UserError(f"export: {args.run} is not a run directory")
    weights = _load_weights(args.run)
    tensors, config, num_actions = weights.tensors, weights.config, weights.num_actions
    try:
        save_weights(args.out, tensors, config, num_actions, frames=weights.frames, updates=weights.updates)
    except OSError as e:
        raise UserError(f"cannot write {args.out}: {e.strerror or e}") from None
    print(f"wrote {args.out} ({num_actions} actions, {config.game}); evaluate it with: atari-dqn eval {args.out}")
    return 0


COMMANDS = {"train": cmd_train, "eval": cmd_eval, "games": cmd_games, "settings": cmd_settings,
            "bench": cmd_bench, "export": cmd_export}


def main(argv: list[str] | None = None) -> int:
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
