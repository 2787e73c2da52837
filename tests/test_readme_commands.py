"""Every command the README and the docs show runs as shown, at a tiny budget.

The commands are read from the pages themselves: each line of a shell block (after `$ ` where
the block shows prompts), and each `make ...` written inline. They run in order, in one fresh
directory, as a user would type them, with only the budget cut: a training run gets `--frames
800` (a resume 800 more), `eval` one episode, `bench` a fifth of a second per measurement. A
`make` line runs the command `make -n` prints for it. Where a page shows the error a command
gives, it must give exactly that line. A run directory a command names that no earlier command
made (the README's 2M-frame example run) is first trained at the tiny budget.

Commands that are not the tool's are checked for what they are: `make test` is this suite
(`make test-learning` its learning runs),
`. .venv/bin/activate` must exist, `tensorboard` must start, an install command must name the
index it promises, and the measurement scripts must answer `--help`. Inline `atari-dqn ...` in
the prose must parse with the real parser.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = ["README.md", *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md"))]
TINY_FRAMES = 800
PLACEHOLDERS = {"NAME": "DemonAttack-nature-seed0", "KEY=VALUE": "batch_size=32", "FILE": "out.json"}


def shown_commands(page: str) -> list[tuple[str, str | None]]:
    """(command, the error line the page shows for it or None), in page order."""
    text = (ROOT / page).read_text()
    found: list[tuple[int, int, str, str | None]] = []  # (where the block starts, line in it, ...)
    for match in re.finditer(r"```(\w*)\n(.*?)```", text, flags=re.S):
        if match.group(1) not in ("", "sh", "shell", "console", "bash"):
            continue
        lines = match.group(2).splitlines()
        prompted = any(line.startswith("$ ") for line in lines)
        for i, line in enumerate(lines):
            if prompted and not line.startswith("$ "):
                continue
            command = re.split(r"\s+#", line.removeprefix("$ "), maxsplit=1)[0].strip()
            after = lines[i + 1] if prompted and i + 1 < len(lines) else ""
            if command:
                found.append((match.start(), i, command, after if after.startswith("atari-dqn: error:") else None))
    prose = re.sub(r"```.*?```", lambda m: " " * len(m.group(0)), text, flags=re.S)
    for match in re.finditer(r"`(make [^`]+)`", prose):
        found.append((match.start(), 0, match.group(1), None))
    return [(command, error) for _, _, command, error in sorted(found, key=lambda f: f[:2])]


def _make_expansion(argv: list[str]) -> list[str]:
    always = ["-B"] if "install" in argv else []  # what `make install` runs, even where it is up to date
    out = subprocess.run(["make", "-n", *always, "-C", str(ROOT), *argv[1:]], capture_output=True, text=True,
                         check=True)
    return [line for line in out.stdout.splitlines() if line.strip() and not line.startswith("make")]


class Session:
    """One fresh directory in which the pages' commands run one after another."""

    def __init__(self, cwd: Path, env: dict[str, str]) -> None:
        self.cwd, self.env = cwd, env
        self.frames: dict[str, int] = {}  # run directory -> frames it has trained
        self.log: list[str] = []

    def tool(self, args: list[str], expect_error: str | None = None) -> None:
        if args[0] == "sweep" and expect_error is None:  # hours of training: the command is checked, not run
            from atari_dqn.cli import build_parser
            from atari_dqn.overrides import parse_overrides
            from atari_dqn.sweep import driver as sweep

            parsed = build_parser().parse_args(args)
            games = sweep.suite_games(parsed.suite) if parsed.suite else parsed.games.split(",")
            agents = (parsed.agents or sweep.default_agents(parsed.suite)).split(",")
            specs = sweep.plan(self.cwd / parsed.out, games, agents, sweep.parse_seeds(parsed.seeds),
                               frames=parsed.frames, overrides=parse_overrides(parsed.overrides), suite=parsed.suite)
            assert specs, args
            self.log.append(f"atari-dqn {shlex.join(args)} -> planned {len(specs)} runs (not run)")
            return
        args = self._budget(args)
        started_s = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "atari_dqn.cli", *args], cwd=self.cwd, env=self.env,
                              capture_output=True, text=True, timeout=600)
        self.log.append(f"atari-dqn {shlex.join(args)} -> {proc.returncode} ({time.monotonic() - started_s:.1f} s)")
        if expect_error is not None:
            assert proc.returncode == 2 and proc.stderr.strip() == expect_error, (args, proc.stderr)
            return
        assert proc.returncode == 0, f"atari-dqn {shlex.join(args)} failed:\n{proc.stderr[-2000:]}"
        started = re.search(r"run directory (\S+)$", proc.stdout.splitlines()[0]) if proc.stdout else None
        if args[0] == "train" and "--resume" not in args and started:
            self.frames[started.group(1)] = TINY_FRAMES

    def _budget(self, args: list[str]) -> list[str]:
        command = args[0]
        if command == "train" and "--resume" in args:
            run = args[args.index("--resume") + 1]
            self._ensure_run(run)
            self.frames[run] += TINY_FRAMES
            return args + ["--frames", str(self.frames[run]), "--no-progress"]
        if command == "train":
            self._fresh(args)
            # a PQN run is whole rollouts (128 envs x 32 steps: 16,384 frames): a tiny one has 4 envs x 8 steps
            rollouts = ["--set", "num_envs=4", "--set", "pqn_rollout_steps=8", "--set", "pqn_minibatches=2"] \
                if "--agent" in args and args[args.index("--agent") + 1].startswith("pqn") else []
            return args + rollouts + ["--frames", str(TINY_FRAMES), "--no-progress"]
        if command in ("eval", "export"):
            if not args[1].endswith(".safetensors"):
                self._ensure_run(args[1])
            return args + (["--episodes", "1"] if command == "eval" else [])
        if command == "report":
            for run in (a for a in args[1:] if not a.startswith("-")):
                self._ensure_run(run)
            return args
        if command == "inspect":
            self._ensure_run(args[1])
            return args
        if command == "plot":
            for run in (a for a in args[1:] if not a.startswith("-")):
                self._ensure_run(run)
            return args
        if command == "bench":
            return args + ["--seconds", "0.2"]
        return args

    def _fresh(self, args: list[str]) -> None:
        """A new run starts in a fresh directory: one an earlier command of the pages made is removed."""
        import shutil

        from atari_dqn import api
        from atari_dqn.cli import build_parser
        from atari_dqn.errors import UserError

        try:
            parsed = build_parser().parse_args(["train", *args[1:]])
            config = api.make_config(parsed.preset or "nature", game=parsed.game or "DemonAttack",
                                     seed=parsed.seed or 0)
        except UserError:
            return  # a command the page shows failing
        run = str(parsed.run_dir or api.default_run_dir(config))
        if (self.cwd / run).exists() and not parsed.force:
            shutil.rmtree(self.cwd / run)
            self.frames.pop(run, None)

    def _ensure_run(self, run: str) -> None:
        """A run the page refers to but no earlier command made: train it at the tiny budget first."""
        if run not in self.frames and not (self.cwd / run).exists():
            self.tool(["train", "--game", "DemonAttack", "--run-dir", run])
            self.frames[run] = TINY_FRAMES

    def run(self, command: str, expect_error: str | None) -> None:
        argv = shlex.split(command)
        if argv[0] == "atari-dqn":
            self.tool(argv[1:], expect_error)
        elif argv[0] == "make":
            self._make(argv)
        elif argv[:2] == [".", ".venv/bin/activate"]:
            assert (Path(sys.prefix) / "bin" / "activate").is_file() or (ROOT / ".venv/bin/activate").is_file()
            self.log.append(f"{command} -> exists")
        elif argv[0] == "pip":
            assert "--index-url" in argv, command
            self.log.append(f"{command} -> not run (no network here), names its index")
        else:
            pytest.fail(f"the docs show a command this test does not know how to run: {command!r}")

    def _make(self, argv: list[str]) -> None:
        target = next((a for a in argv[1:] if "=" not in a), "all")
        lines = _make_expansion(argv)
        if target in ("test", "test-learning"):  # this suite, or its marked learning runs: not run again here
            marker = '-m "not learning"' if target == "test" else "-m learning"
            assert any("pytest" in line and marker in line for line in lines), lines
            self.log.append(f"make {target} -> this suite ({marker})")
            return
        if target == "install":
            index = next(a.split("=", 1)[1] for a in argv if a.startswith("TORCH_INDEX="))
            pip = [line for line in lines if "--index-url" in line]
            assert pip and index in pip[0], lines
            torch_pin = subprocess.run(["sh", "-c", "echo " + pip[0].split("--index-url " + index)[1].strip()],
                                       cwd=ROOT, capture_output=True, text=True).stdout.strip()
            assert torch_pin.startswith("torch=="), torch_pin
            self.log.append(f"{shlex.join(argv)} -> pip install {torch_pin} --index-url {index} (not run)")
            return
        tool = [line for line in lines if "/atari-dqn " in line or "/tensorboard " in line]
        assert len(tool) == 1, (argv, lines)
        words = shlex.split(tool[0])
        if words[0].endswith("/tensorboard"):
            assert words[1] == "--logdir", words
            exe = Path(sys.executable).with_name("tensorboard")
            proc = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=120)
            assert proc.returncode == 0, proc.stderr
            self.log.append(f"{shlex.join(argv)} -> tensorboard {proc.stdout.strip()} --logdir {words[2]}")
            return
        self.tool(words[1:])


@pytest.mark.parametrize("page", PAGES)
@pytest.mark.slow
def test_every_command_the_page_shows_runs_as_shown(page, tmp_path, cli_env):
    commands = shown_commands(page)
    if page == "README.md":  # the page that must show them; a change that drops them should fail here
        assert {"make train", "make test", "atari-dqn train", "atari-dqn eval"} <= \
               {" ".join(c.split()[:2]) for c, _ in commands}, commands
    session = Session(tmp_path, {**cli_env, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{cli_env['PATH']}"})
    for command, error in commands:
        session.run(command, error)
    print("\n".join(session.log))


# Commands whose output depends on nothing but the code: where a page shows it, it must be theirs.
EXACT_OUTPUT = ("atari-dqn agents",)


def shown_output(page: str, command: str) -> list[str]:
    """Every output a page shows for `$ command` (the lines up to the next prompt or the block's end)."""
    outputs = []
    for block in re.findall(r"```\w*\n(.*?)```", (ROOT / page).read_text(), flags=re.S):
        lines = block.splitlines()
        for i, line in enumerate(lines):
            if line == f"$ {command}":
                rest = lines[i + 1:]
                end = next((j for j, later in enumerate(rest) if later.startswith("$ ")), len(rest))
                outputs.append("\n".join(rest[:end]).strip())
    return outputs


@pytest.mark.parametrize("command", EXACT_OUTPUT)
def test_the_output_the_pages_show_is_the_command_s_own(command, capsys):
    from atari_dqn.cli import main

    assert main(shlex.split(command)[1:]) == 0
    real = capsys.readouterr().out.strip()
    shown = [out for page in PAGES for out in shown_output(page, command)]
    assert shown, f"no page shows `{command}` any more: drop it from EXACT_OUTPUT"
    for out in shown:
        assert out == real


def test_commands_written_in_the_prose_parse_with_the_real_parser():
    from atari_dqn.cli import build_parser

    parser = build_parser()
    for page in PAGES:
        prose = re.sub(r"```.*?```", "", (ROOT / page).read_text(), flags=re.S)
        for command in re.findall(r"`atari-dqn ([^`]+)`", prose):
            words = [PLACEHOLDERS.get(w, w) for w in shlex.split(command)]
            if words[0] in ("train", "eval", "export") and len(words) == 1 and words[0] != "train":
                continue  # the name of a subcommand in a sentence ("`atari-dqn eval`'s output")
            parser.parse_args(words)  # a usage error raises UserError and fails the test


def test_the_scripts_the_docs_name_answer_help(cli_env):
    for page in PAGES:
        for script in re.findall(r"`python (scripts/[\w.]+\.py)", (ROOT / page).read_text()):
            proc = subprocess.run([sys.executable, str(ROOT / script), "--help"], env=cli_env,
                                  capture_output=True, text=True, timeout=120)
            assert proc.returncode == 0 and "usage" in proc.stdout, (script, proc.stderr[-500:])
