"""The package's direction: import-linter's contracts in pyproject.toml hold, and they bite.

The layers (cli, commands, api, sweep, views, runs, learning | envs, checks, overrides | settings,
config, presets, files, errors | streams) each import only those below; learning knows nothing of games, runs, views or sweeps; views never reach
the training loop; nothing imports the command line; no wing and no module of a wing is in an
import cycle. The second test plants an upward import in a copy of the package and checks that the
linter names it, so a contract that stopped checking anything would fail here too.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "atari_dqn"


def lint_imports(src: Path) -> subprocess.CompletedProcess:
    """`lint-imports` with this repository's contracts, on the package found in `src`."""
    exe = Path(sys.executable).with_name("lint-imports")
    if not exe.exists():
        pytest.fail(f"{exe} is missing: import-linter is in the test extra (`make test` installs it)")
    env = {**os.environ, "PYTHONPATH": str(src)}
    return subprocess.run([str(exe), "--config", str(ROOT / "pyproject.toml"), "--no-cache"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)


def test_the_package_keeps_every_import_contract():
    proc = lint_imports(ROOT / "src")
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "Contracts: 5 kept, 0 broken." in proc.stdout, proc.stdout[-2000:]


@pytest.mark.parametrize("file, planted, contract", [
    ("learning/agent.py", "from atari_dqn.runs import rundir", "learning knows nothing of games"),
    ("runs/train.py", "from atari_dqn.views import plots", "cli, commands and api on top"),
    ("views/report.py", "from atari_dqn.runs import train", "views read runs, never the training loops"),
    ("views/plots.py", "from atari_dqn.runs import rollouts", "views read runs, never the training loops"),
    ("runs/rundir.py", "from atari_dqn.runs import checkpoint", "no import cycle"),
])
def test_an_import_against_the_direction_breaks_a_contract(tmp_path, file, planted, contract):
    copy = tmp_path / "src" / "atari_dqn"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    target = copy / file
    target.write_text(target.read_text() + f"\n{planted}  # planted by the test\n")
    proc = lint_imports(tmp_path / "src")
    assert proc.returncode != 0, proc.stdout[-2000:]
    broken = proc.stdout[proc.stdout.index("Broken contracts"):]
    assert contract in broken, broken[-3000:]


def test_the_readme_s_file_map_names_every_module_and_only_those():
    import re

    text = (ROOT / "README.md").read_text()
    listed = set(re.findall(r"^\| `(src/atari_dqn/[\w/]+\.py)`", text, flags=re.M))
    modules = {str(p.relative_to(ROOT)) for p in PACKAGE.rglob("*.py") if p.name != "__init__.py"}
    assert listed == modules, {"not in the README": sorted(modules - listed), "gone": sorted(listed - modules)}


def test_the_api_keeps_every_public_name_it_had_before_the_move():
    """User code written against 0.2.0's atari_dqn.api keeps working: each name is still there, and is
    the one object the package uses (a re-export, not a copy)."""
    from atari_dqn import api
    from atari_dqn.config import Config
    from atari_dqn.errors import UserError
    from atari_dqn.runs import evaluate, policy, rundir, start, stopping

    before = {"Config": Config, "EvalResult": evaluate.EvalResult, "Policy": policy.Policy,
              "TrainResult": stopping.TrainResult, "UserError": UserError, "default_run_dir": rundir.default_run_dir,
              "load_policy": policy.load_policy, "describe_network": policy.describe_network,
              "train": start.train, "resume": start.resume, "start_line": start.start_line,
              "run_directory_kind": start.run_directory_kind}
    for name, thing in before.items():
        assert getattr(api, name) is thing, name
    for name in ("evaluate", "make_config", "resolve_device"):  # the API's own checked wrappers
        assert callable(getattr(api, name)), name
    assert set(before) | {"evaluate", "make_config", "resolve_device"} <= set(api.__all__)
