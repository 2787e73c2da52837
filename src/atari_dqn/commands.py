"""What each `atari-dqn` subcommand does, once the parser (atari_dqn.cli) has read its arguments:
`cmd_NAME(args)` returns the exit code; an expected error is raised as UserError (cli prints it)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from atari_dqn.checks import device
from atari_dqn.errors import UserError
from atari_dqn.runs import rundir


def cmd_train(args: argparse.Namespace) -> int:
    from atari_dqn import api
    from atari_dqn.overrides import parse_overrides

    if args.resume is not None:
        return _resume(args)
    overrides = parse_overrides(args.overrides)
    if args.game is not None:  # else the agent's own game: DemonAttack, or MinAtar's Breakout for its agents
        overrides["game"] = args.game
    seeds = None
    if args.seeds is not None:
        from atari_dqn.runs.seeds import parse_seeds

        if args.seed is not None:
            raise UserError("--seed and --seeds: give one of them")
        seeds = parse_seeds(args.seeds)
    overrides["seed"] = seeds[0] if seeds else 0 if args.seed is None else args.seed
    for flag, key, value in (("--frames", "total_frames", args.frames), ("--envs", "num_envs", args.envs)):
        if value is None:
            continue
        if key in overrides and overrides[key] != value:
            raise UserError(f"{flag} {value:,} and --set {key}={overrides[key]:,} disagree; give one of them")
        overrides[key] = value
    config = api.make_config("nature" if args.preset is None else args.preset, **overrides)
    where = device(args.device)  # checked before the run directory is touched
    if seeds is not None:
        results = api.train_seeds(config, seeds, args.run_dir, device=where, force=args.force,
                                  progress=not args.no_progress, log=lambda line: print(line, flush=True))
        return _done_all(results)
    run_dir = args.run_dir or api.default_run_dir(config)
    return _done(api.train(config, run_dir, device=where, force=args.force, progress=not args.no_progress,
                           log=lambda line: print(line, flush=True)))


def _resume(args: argparse.Namespace) -> int:
    from atari_dqn import api

    given = [flag for flag, value in (("--game", args.game), ("--agent", args.preset), ("--seed", args.seed),
                                      ("--seeds", args.seeds),
                                      ("--envs", args.envs), ("--run-dir", args.run_dir), ("--set", args.overrides),
                                      ("--force", args.force or None)) if value not in (None, [])]
    if given:
        raise UserError(f"--resume continues a run with its own settings; drop {', '.join(given)} "
                        f"(only --frames, --device and --no-progress may be given)")
    if len(args.resume) > 1:
        return _done_all(api.resume_seeds(args.resume, total_frames=args.frames, device=device(args.device),
                                          progress=not args.no_progress))
    return _done(api.resume(args.resume[0], total_frames=args.frames, device=device(args.device),
                            progress=not args.no_progress))


def _done(result) -> int:
    """0 for a run that reached its frames; 130 (SIGINT) or 143 (SIGTERM) for one stopped early with a
    checkpoint, so that `atari-dqn train ... && atari-dqn eval ...` does not evaluate a half-trained run."""
    if not result.stopped_early:
        print(f"done: {result.frames:,} frames, {result.updates:,} updates, {result.episodes:,} episodes; "
              f"model in {result.run_dir / 'model.safetensors'}", flush=True)
    return result.exit_code


def _done_all(results) -> int:
    """`_done` for each run of a seed batch; the batch's exit code (they stop together)."""
    codes = [_done(result) for result in results]
    return max(codes)


def cmd_eval(args: argparse.Namespace) -> int:
    from atari_dqn import api
    from atari_dqn.envs.games import display_name
    from atari_dqn.envs.scores import (PQN_SOURCE, DER_PUBLISHED, atari100k_reference, comparison_lines,
                                       human_normalized, pqn_scores)
    from atari_dqn.files import check_writable
    from atari_dqn.runs.evaluate import EvalInterrupted, eval_settings, evaluate_run
    from atari_dqn.runs.progress import EpisodeLines
    from atari_dqn.runs.rundir import eval_path

    path: Path = args.run
    policy = api.load_policy(path, device=device(args.device), game=args.game)
    config = policy.config
    episodes, epsilon, protocol = eval_settings(config, args.episodes, args.epsilon, args.protocol)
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
    if config.algorithm == "pqn":
        for row in pqn_scores(config.game):
            spread = f" ± {row.std:g}" if row.std is not None else ""
            print(f"{row.label}{spread} ({row.seeds} seeds, training returns, CleanRL's settings; {PQN_SOURCE})")
    if result.protocol["name"] == "atari100k" and (der := atari100k_reference(config.game)) is not None:
        print(f"{DER_PUBLISHED} after 100k agent steps: {der.der:g} (mean of {der.der_runs} runs); "
              f"human-normalized {human_normalized(der.der, der):.1f}%")
    print(f"wrote {out_path}")
    return 0


def cmd_games(args: argparse.Namespace) -> int:
    from atari_dqn.envs.games import TOY_GAME, all_games, display_name, minatar_games
    from atari_dqn.envs.minatar import INSTALL
    from atari_dqn.envs.scores import reference_scores

    print("Atari (ale-py's ROMs):")
    for rom_id in all_games():
        mark = "" if reference_scores(rom_id) else "   (no reference scores)"
        print(f"{display_name(rom_id):24s} {rom_id}{mark}")
    print(f"\nMinAtar (Young & Tian 2019; the GPL extra: {INSTALL}; agents: atari-dqn agents):")
    for game in minatar_games():
        print(f"{display_name(game):24s} {game}")
    print(f"\nbuilt in:\n{'Catch':24s} {TOY_GAME}   (built-in toy game for tests)")
    return 0


def _runs_and_out(args: argparse.Namespace, name: str):
    """The runs `plot` and `report` read, and where they write: --out, else RUN/NAME for one run
    and NAME/ here for several."""
    from atari_dqn.runs.rundata import load_run

    runs = [load_run(path) for path in args.runs]
    return runs, args.out or (args.runs[0] / name if len(args.runs) == 1 else Path(name))


def _note_skipped_rows(runs) -> None:
    """Say which runs' logs had rows that `plot` and `report` left out, so a gap is not read as data."""
    for run in runs:
        if run.skipped_rows:
            print(f"note: {run.path}: {run.skipped_rows} CSV row(s) left out (half written or damaged)",
                  file=sys.stderr)


def cmd_plot(args: argparse.Namespace) -> int:
    from atari_dqn.views.plots import plot_runs

    runs, out = _runs_and_out(args, rundir.PLOTS_DIR)
    try:
        written = plot_runs(runs, out, warn=lambda message: print(message, file=sys.stderr))
    except OSError as e:
        raise UserError(f"cannot write the figures to {out}: {e.strerror or e}") from None
    _note_skipped_rows(runs)
    for path in written:
        print(f"wrote {path}")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from atari_dqn import api
    from atari_dqn.files import check_writable
    from atari_dqn.runs.progress import EpisodeLines
    from atari_dqn.views.inspection import RecordingInterrupted, record, write_outputs, write_partial

    policy = api.load_policy(args.run, device=device(args.device), game=args.game)
    out = args.out or (args.run / rundir.INSPECT_DIR if args.run.is_dir()
                       else args.run.with_name(f"{args.run.stem}.{rundir.INSPECT_DIR}"))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot write to {out}: {e.strerror or e}; pass --out DIR in a writable place") from None
    check_writable(out / rundir.INSPECT_FILE, "--out DIR")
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

    runs, out = _runs_and_out(args, rundir.REPORT_DIR)
    try:
        page = write_report(runs, out, warn=lambda message: print(message, file=sys.stderr))
    except OSError as e:
        raise UserError(f"cannot write the report to {out}: {e.strerror or e}") from None
    _note_skipped_rows(runs)
    print(f"wrote {page} (open it in a browser; it needs no network)")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from atari_dqn.overrides import parse_overrides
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
        run_device = args.device or ("cuda" if args.gpus_per_run > 0 else "cpu")
        out = args.out
        agents = args.agents or sweep.default_agents(args.suite)
        specs = sweep.plan(out, games, [a.strip() for a in agents.split(",") if a.strip()],
                           sweep.parse_seeds(args.seeds), frames=args.frames,
                           overrides=parse_overrides(args.overrides), device=run_device, suite=args.suite)
        sweep.save_spec(out, specs)
    print(f"sweep of {len(specs)} run{'s' if len(specs) != 1 else ''} into {out}", flush=True)
    result = sweep.run_sweep(specs, out, ray_address=args.ray, cpus_per_run=args.cpus_per_run,
                             gpus_per_run=args.gpus_per_run, max_parallel=args.max_parallel, files=args.files,
                             batch_seeds=args.batch_seeds,
                             log=lambda line: print(line, flush=True))
    for line in sweep.summary_lines(result):
        print(line)
    if result.stopped:
        return 130
    return 1 if result.failed else 0


def cmd_settings(args: argparse.Namespace) -> int:
    from atari_dqn.config import PRESETS
    from atari_dqn.settings import settings_listing

    if args.preset not in PRESETS:
        raise UserError(f"unknown agent {args.preset!r}; choose one of {', '.join(PRESETS)}")
    print(settings_listing(args.preset), end="")
    return 0


def cmd_agents(args: argparse.Namespace) -> int:
    from atari_dqn.config import AGENT_SUMMARIES, MINATAR_AGENTS

    width = max(map(len, AGENT_SUMMARIES))
    for heading, names in (("Atari (84x84 frames, 4 stacked):", [n for n in AGENT_SUMMARIES if n not in MINATAR_AGENTS]),
                           ("MinAtar (10x10 states; --game MinAtar/Breakout and the other four):", MINATAR_AGENTS)):
        print(heading)
        for name in names:
            print(f"  {name:<{width}}  {AGENT_SUMMARIES[name]}")
    print("train one with: atari-dqn train --agent NAME --game GAME; its settings: atari-dqn settings --agent NAME")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from atari_dqn.config import make_config
    from atari_dqn.envs.games import normalize_game
    from atari_dqn.runs.cpu import cpu_setup

    game = normalize_game(args.game) if args.game is not None else make_config(args.preset).game
    with cpu_setup(make_config(args.preset, {"game": game}), device(args.device)):  # as training would
        return _bench(args, game)


def _bench(args: argparse.Namespace, game: str) -> int:
    from atari_dqn.config import make_config
    from atari_dqn.runs.bench import format_report, run_bench

    if args.seeds is not None:
        from atari_dqn.runs.bench import run_seeds_bench
        from atari_dqn.runs.seeds import refuse

        try:
            counts = [int(part) for part in args.seeds.split(",")]
        except ValueError:
            counts = []
        if not counts or min(counts) < 1:
            raise UserError(f"--seeds {args.seeds!r}: expected batch sizes like 8 or 1,2,4,8")
        where = device(args.device)
        config = make_config(args.preset, {"game": game})
        refuse(config, where, max(counts))
        report = run_seeds_bench(args.preset, game, counts, device=where, seconds=args.seconds,
                                 log=lambda line: print(line, file=sys.stderr, flush=True))
        print(json.dumps(report, indent=2) if args.json else format_report(report))
        return 0
    report = run_bench(game, device=device(args.device), num_envs=args.envs,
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
    weights = load_weights(args.run)
    config, num_actions = weights.config, weights.num_actions
    try:
        save_weights(args.out, weights.tensors, config, num_actions, frames=weights.frames, updates=weights.updates)
    except OSError as e:
        raise UserError(f"cannot write {args.out}: {e.strerror or e}") from None
    print(f"wrote {args.out} ({num_actions} actions, {config.game}); evaluate it with: atari-dqn eval {args.out}")
    return 0
