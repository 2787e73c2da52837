"""`atari-dqn sweep` (atari_dqn.sweep.driver): games x agents x seeds through real Ray on this machine.

Catch runs of 500 agent steps keep each Ray sweep to seconds of training; Ray's own start costs
a few seconds more. Every test stops the Ray processes it started.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from atari_dqn.cli import main
from atari_dqn.errors import UserError
from atari_dqn.runs.checkpoint import complete_checkpoints, load_run_checkpoint
from atari_dqn.sweep import driver as sweep
from atari_dqn.sweep import runstore

ray = pytest.importorskip("ray", reason="ray is installed by `make test` (the test extra)")

SMALL = dict(replay_capacity_steps=2_000, replay_start_steps=100, batch_size=8, eval_period_frames=0,
             heldout_states=20, eval_episodes=3, log_period_steps=100, checkpoint_period_frames=10**9)
SMALL_ARGS = [arg for key, value in SMALL.items() for arg in ("--set", f"{key}={value}")]


def small_specs(out: Path, agents=("nature", "double"), seeds=(0, 1), frames=2_000, **extra) -> list[sweep.RunSpec]:
    return [spec.inside(out) for spec in
            sweep.plan(out, ["catch"], list(agents), list(seeds), frames=frames, overrides={**SMALL, **extra})]


# ----------------------------------------------------------------- the command line
def test_seed_ranges_and_suites():
    assert sweep.parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert sweep.parse_seeds("5,0,2-3") == [0, 2, 3, 5]
    for bad in ("", "a", "3-1", "-2", "1,,x"):
        with pytest.raises(UserError):
            sweep.parse_seeds(bad)
    assert sweep.suite_games("atari5") == ["battle_zone", "double_dunk", "name_this_game", "phoenix", "qbert"]
    assert len(sweep.suite_games("atari100k")) == 26 and "demon_attack" in sweep.suite_games("atari100k")
    assert len(set(sweep.suite_games("atari57"))) == 57 and "montezuma_revenge" in sweep.suite_games("atari57")
    specs = sweep.plan(Path("/tmp/x"), ["Pong"], ["nature"], [0], suite="atari100k")
    assert specs[0].overrides["protocol"] == "atari100k"


@pytest.mark.parametrize("args, message", [
    (["--games", "NoSuchGame", "--agents", "nature"], "NoSuchGame"),
    (["--games", "Pong", "--agents", "nature,nosuch"], "unknown agent 'nosuch'"),
    (["--games", "Pong", "--seeds", "1-x"], "--seeds"),
    (["--games", "Pong", "--set", "no_such_key=1"], "no_such_key"),
    (["--games", "Pong", "--suite", "atari5"], "either --games or --suite"),
    (["--games", "Pong", "--ray", "127.0.0.1:9"], "cannot start or reach Ray"),
])
def test_bad_input_is_one_line_before_anything_starts(tmp_path, capsys, args, message):
    code = main(["sweep", "--out", str(tmp_path / "s"), "--frames", "400", *args])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and message in err, err
    assert not any(p.is_dir() for p in (tmp_path / "s").glob("*")), "no run was started"


def test_another_sweep_in_the_same_directory_is_refused(tmp_path):
    sweep.save_spec(tmp_path, small_specs(tmp_path))
    sweep.save_spec(tmp_path, small_specs(tmp_path))  # the same sweep: fine (a restart)
    with pytest.raises(UserError, match="another sweep"):
        sweep.save_spec(tmp_path, small_specs(tmp_path, seeds=(0, 1, 2)))


# ----------------------------------------------------------------- real Ray
def test_a_sweep_through_in_process_ray_writes_every_run_and_one_report(tmp_path, capfd, monkeypatch, request):
    """...and nothing outside SWEEP_DIR: no Ray session in the temp folder, no ~/.ray/auth_token,
    no empty torch compiler cache, no Ray log line in the output."""
    import shutil
    import tempfile

    for name in ("here", "home"):
        (tmp_path / name).mkdir()
    temp = Path(tempfile.mkdtemp(prefix="t", dir="/tmp"))  # short, as Ray's socket paths inside need
    monkeypatch.chdir(tmp_path / "here")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("TMPDIR", str(temp))  # the Ray workers' temp folder
    monkeypatch.setattr(tempfile, "tempdir", str(temp))  # this process's
    monkeypatch.delenv("RAY_AUTH_TOKEN", raising=False)
    request.addfinalizer(lambda: shutil.rmtree(temp, ignore_errors=True))
    out = tmp_path / "here" / "sw" / "catch"
    code = main(["sweep", "--games", "catch", "--agents", "nature,double", "--seeds", "0-1", "--frames", "2000",
                 *SMALL_ARGS, "--out", "sw/catch", "--max-parallel", "2"])  # a relative SWEEP_DIR
    printed, errors = capfd.readouterr()
    assert code == 0, printed + errors
    assert errors == "", errors  # Ray's own log lines (its C++ ones too) stay out of the output
    assert sorted(os.listdir(temp)) == []
    home = tmp_path / "home"  # matplotlib's font cache for the report, and nothing of Ray's (~/.ray/auth_token)
    assert {str(p.relative_to(home)) for p in home.glob("*/*")} <= {".cache/matplotlib", ".config/matplotlib"}
    assert not (home / ".ray").exists()
    assert sorted(os.listdir(tmp_path / "here")) == ["sw"]
    assert "4 runs done" in printed and "sweep: 4/4 done" in printed
    assert not (out / runstore.TOKEN_FILE).exists(), "one machine: the runs write into SWEEP_DIR themselves"
    names = sorted(p.name for p in out.iterdir() if p.is_dir() and p.name != "report")
    assert names == ["catch-double-seed0", "catch-double-seed1", "catch-nature-seed0", "catch-nature-seed1"]
    by_hand = {}
    for name in names:
        run = out / name
        for required in ("config.json", "train.csv", "episodes.csv", "model.safetensors", sweep.DONE_FILE):
            assert (run / required).exists(), (name, required)
        state, _, _ = load_run_checkpoint(run)
        assert state["counters"]["steps"] * 4 == 2_000
        (evaluation,) = run.glob("eval-nature-*.json")
        by_hand[name] = json.loads(evaluation.read_text())["mean"]
        assert json.loads((run / sweep.DONE_FILE).read_text())["score"] == by_hand[name]
    page = (out / "report" / "index.html").read_text()
    table = page[page.index("<h2>Across games</h2>"):]
    for name, score in by_hand.items():  # the report's table: each run's final score, as its eval file has it
        row = table[table.index(f"<td>{name}</td>"):]
        assert row.split("</tr>")[0].count(f"<td>{score:.1f}</td>") == 1, name

    # The driver again, from a sibling folder: every run is finished, none is redone, nothing is
    # written outside SWEEP_DIR (sweep.json names the runs relative to SWEEP_DIR, not to where it began).
    assert {spec["run_dir"] for spec in json.loads((out / sweep.SPEC_FILE).read_text())} == set(names)
    before = {name: (out / name / "model.safetensors").stat().st_mtime_ns for name in names}
    (tmp_path / "sibling").mkdir()
    monkeypatch.chdir(tmp_path / "sibling")
    code = main(["sweep", "--resume", "../here/sw/catch", "--max-parallel", "1"])
    assert code == 0 and "4 of 4 runs already finished" in capfd.readouterr().out
    assert {name: (out / name / "model.safetensors").stat().st_mtime_ns for name in names} == before
    assert not any((tmp_path / "sibling").iterdir()), "the resume wrote outside SWEEP_DIR"
    assert (out / "report" / "index.html").read_text() == page


def test_a_sweep_file_naming_runs_outside_its_directory_is_refused(tmp_path, capsys):
    out = tmp_path / "sweep"
    sweep.save_spec(out, small_specs(out, agents=("nature",), seeds=(0,)))
    records = json.loads((out / sweep.SPEC_FILE).read_text())
    assert [r["run_dir"] for r in records] == ["catch-nature-seed0"]
    for elsewhere in ("../catch-nature-seed0x", str(tmp_path / "other"), "..", ""):
        (out / sweep.SPEC_FILE).write_text(json.dumps([{**records[0], "run_dir": elsewhere}]))
        assert main(["sweep", "--resume", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "a sweep writes only into its own subfolders" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sweep"] and not any(p.is_dir() for p in out.iterdir())


def test_a_sweep_file_of_0_2_0_with_runs_relative_to_the_start_folder_still_resumes_in_place(tmp_path):
    out = tmp_path / "sweep"
    (spec,) = sweep.plan(out, ["catch"], ["nature"], [0], frames=2_000, overrides=SMALL)
    legacy = {**spec.__dict__, "run_dir": "sw/catch/catch-nature-seed0"}  # as 0.2.0 wrote it, started from ~
    out.mkdir()
    (out / sweep.SPEC_FILE).write_text(json.dumps([legacy]))
    (loaded,) = sweep.load_spec(out)
    assert loaded.inside(out).run_dir == str((out / "catch-nature-seed0").resolve())
    sweep.save_spec(out, [spec])  # the same sweep: accepted, not "another sweep"


def test_a_run_that_fails_for_its_own_reason_is_marked_and_the_others_go_on(tmp_path):
    specs = small_specs(tmp_path, agents=("nature",), seeds=(0, 1))
    broken = sweep.RunSpec(**{**specs[1].__dict__, "overrides": {**specs[1].overrides, "learning_rate": 1e30}})
    result = sweep.run_sweep([specs[0], broken], tmp_path, report=False, log=lambda line: None)
    assert [o["run"] for o in result.done] == ["catch-nature-seed0"]
    (failed,) = result.failed
    assert failed["run"] == "catch-nature-seed1" and "learning_rate" in failed["reason"]
    assert "\n" not in failed["reason"] and not (tmp_path / "catch-nature-seed1" / sweep.DONE_FILE).exists()


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    """The killed run's spec, trained straight through (outside Ray)."""
    (spec,) = small_specs(tmp_path_factory.mktemp("straight"), agents=("nature",), seeds=(0,), frames=4_800,
                          checkpoint_period_frames=1_600)
    assert sweep.run_one(spec)["status"] == "done"
    return Path(spec.run_dir)


@pytest.mark.parametrize("files", ["shared", "ray"])
def test_a_killed_worker_is_retried_and_resumes_to_the_uninterrupted_runs_numbers(tmp_path, files, uninterrupted):
    """SIGKILL of the task's process after its first checkpoint: Ray reruns the task, which resumes
    from that checkpoint; the run ends with the counters and weights of a run never interrupted.
    With the files sent through Ray, the node's scratch directory is taken away with the process (a
    lost node and its disk): the retry fetches the checkpoint the driver received, and the driver's
    SWEEP_DIR ends with the same run."""
    out = tmp_path / "killed"
    (spec,) = small_specs(out, agents=("nature",), seeds=(0,), frames=4_800, checkpoint_period_frames=1_600)
    run_dir, scratch = Path(spec.run_dir), tmp_path / "node"
    killed = []

    def node_dir() -> Path:
        if files == "shared":
            return run_dir
        token = out / runstore.TOKEN_FILE
        return runstore.node_run_dir(str(scratch), token.read_text().strip(), spec.name) if token.exists() else None

    def kill_after_first_checkpoint() -> None:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and not killed:
            where = node_dir()
            attempts = where / sweep.ATTEMPTS_FILE if where else None
            if complete_checkpoints(run_dir) and attempts and attempts.exists():  # the driver has one
                pid = json.loads(attempts.read_text().splitlines()[0])["pid"]
                os.kill(pid, signal.SIGKILL)
                if files == "ray":
                    where.rename(tmp_path / "lost-with-its-node")
                killed.append(pid)
            time.sleep(0.05)

    killer = threading.Thread(target=kill_after_first_checkpoint)
    killer.start()
    result = sweep.run_sweep([spec], out, files=files, node_scratch=str(scratch), report=False, log=lambda line: None)
    killer.join()
    assert killed, "the run finished before it could be killed"
    assert [o["status"] for o in result.done] == ["done"], result
    attempts = [json.loads(line) for line in (run_dir / sweep.ATTEMPTS_FILE).read_text().splitlines()]
    assert len(attempts) == 2 and attempts[1]["pid"] != killed[0]
    assert 1_600 <= attempts[1]["resumed_from_frames"] < 4_800, "killed mid-run, resumed from a checkpoint"
    assert result.done[0]["frames_redone"] == attempts[1]["frames_redone"]
    ours, _, _ = load_run_checkpoint(run_dir)
    theirs, _, _ = load_run_checkpoint(uninterrupted)
    assert ours["counters"] == theirs["counters"]
    for key, value in ours["agent"]["online"].items():
        assert torch.equal(value, theirs["agent"]["online"][key]), key
    for name in ("model.safetensors", sweep.DONE_FILE, "config.json"):
        assert (run_dir / name).exists(), name
    assert not (out / runstore.INCOMING_DIR).exists()
    if files == "ray":  # the node keeps nothing: the run directory is the driver's
        assert not any(scratch.rglob("*.pt")) and not node_dir().exists()


def test_seed_batches_group_the_runs_that_differ_in_their_seed_alone(tmp_path):
    def names(tasks):
        return [[f"{s.agent}-{s.seed}" for s in task] for task in tasks]

    specs = small_specs(tmp_path, agents=("double", "c51"), seeds=(0, 1, 2, 3), torso="data-efficient")
    assert names(sweep.seed_batches(specs, mode="on")) == [["double-0", "double-1", "double-2", "double-3"],
                                                           ["c51-0", "c51-1", "c51-2", "c51-3"]]
    assert names(sweep.seed_batches(specs, mode="off")) == [[name] for name in
                                                            names(sweep.seed_batches(specs, mode="on"))[0] +
                                                            names(sweep.seed_batches(specs, mode="on"))[1]]
    # auto on a GPU: 8 runs in 2 slots are 2 batches of 4; in 4 slots, 4 batches of 2; in 8, each run alone
    gpu = [replace(spec, device="cuda") for spec in specs]
    assert names(sweep.seed_batches(gpu, slots=2)) == names(sweep.seed_batches(specs, mode="on"))
    assert names(sweep.seed_batches(gpu, slots=4)) == [["double-0", "double-1"], ["double-2", "double-3"],
                                                       ["c51-0", "c51-1"], ["c51-2", "c51-3"]]
    assert all(len(task) == 1 for task in sweep.seed_batches(gpu, slots=8))
    assert [len(t) for t in sweep.seed_batches(gpu[:3], slots=1)] == [3]  # seeds 0-2 of double
    # auto on the CPU: one-thread runs side by side were as fast as batches (bench --seeds), so each alone
    assert all(len(task) == 1 for task in sweep.seed_batches(specs, slots=1))
    # runs of other settings are other groups; what cannot be a batch goes alone, saying why when asked for
    lines = []
    other = small_specs(tmp_path, agents=("double",), seeds=(0,), torso="data-efficient", learning_rate=0.01)
    pqn = small_specs(tmp_path / "p", agents=("pqn",), seeds=(0, 1), num_envs=4, pqn_rollout_steps=8,
                      pqn_minibatches=2)
    tasks = sweep.seed_batches(specs[:2] + other + pqn, mode="on", log=lines.append)
    assert [len(t) for t in tasks] == [2, 1, 1, 1]
    assert len(lines) == 1 and "pqn: one run per seed" in lines[0] and "loop of its own" in lines[0]
    started = {specs[0].name}
    tasks = sweep.seed_batches(specs[:2], mode="on", started=lambda s: s.name in started, log=lines.append)
    assert [len(t) for t in tasks] == [1, 1] and "some of its runs go on from checkpoints" in lines[-1]
    with pytest.raises(UserError, match="--batch-seeds"):
        sweep.seed_batches(specs, mode="always")


def test_a_seed_batch_in_a_sweep_is_one_process_and_a_killed_one_resumes_to_the_uninterrupted_batch(tmp_path):
    """`--batch-seeds on`: the two seeds of one agent train in one Ray task (their first attempts
    share a pid). SIGKILL of that process after the checkpoint both runs share: Ray reruns the task,
    which resumes the batch from it, and each run ends with the weights of the batch trained straight
    through (outside Ray)."""
    extra = dict(frames=3_200, checkpoint_period_frames=1_600, torso="data-efficient")
    straight = small_specs(tmp_path / "straight", agents=("double",), seeds=(0, 1), **extra)
    assert [o["status"] for o in sweep.run_batch(straight)] == ["done", "done"]
    out = tmp_path / "killed"
    specs = small_specs(out, agents=("double",), seeds=(0, 1), **extra)
    run_dirs = [Path(s.run_dir) for s in specs]
    killed = []

    def kill_after_the_first_shared_checkpoint() -> None:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and not killed:
            attempts = run_dirs[0] / sweep.ATTEMPTS_FILE
            if all(complete_checkpoints(d) for d in run_dirs) and attempts.exists():
                pid = json.loads(attempts.read_text().splitlines()[0])["pid"]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
            time.sleep(0.05)

    killer = threading.Thread(target=kill_after_the_first_shared_checkpoint)
    killer.start()
    lines = []
    result = sweep.run_sweep(specs, out, batch_seeds="on", report=False, log=lines.append)
    killer.join()
    assert killed, "the batch finished before it could be killed"
    assert any("seed batches: catch double seeds 0,1" in line for line in lines), lines
    assert sorted(o["run"] for o in result.done) == ["catch-double-seed0", "catch-double-seed1"], result
    for run_dir, reference in zip(run_dirs, straight):
        attempts = [json.loads(line) for line in (run_dir / sweep.ATTEMPTS_FILE).read_text().splitlines()]
        assert [a["pid"] for a in attempts] == [killed[0], attempts[1]["pid"]] and attempts[1]["pid"] != killed[0]
        assert 1_600 <= attempts[1]["resumed_from_frames"] < 3_200, "killed mid-run, resumed from a checkpoint"
        ours, _, _ = load_run_checkpoint(run_dir)
        theirs, _, _ = load_run_checkpoint(Path(reference.run_dir))
        assert ours["counters"] == theirs["counters"]
        for key, value in ours["agent"]["online"].items():
            assert torch.equal(value, theirs["agent"]["online"][key]), key
        assert json.loads((run_dir / sweep.DONE_FILE).read_text())["score"] == \
            json.loads((Path(reference.run_dir) / sweep.DONE_FILE).read_text())["score"]


def test_a_sweep_on_a_ray_cluster_started_apart(tmp_path):
    """`ray start --head` on 127.0.0.1 with 2 CPUs, the sweep pointed at its address with its files
    sent through Ray; then the cluster's processes are stopped."""
    ray_bin = Path(sys.executable).parent / "ray"
    port = 46_379 + os.getpid() % 1000
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    # this cluster's own session files (a short path: Ray's socket paths must fit 107 bytes), which
    # name its processes, so that the end of the test stops them and no other test's Ray
    temp = Path(f"/tmp/adqn-ray-{os.getpid()}")
    start = subprocess.run([str(ray_bin), "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port),
                            "--num-cpus", "2", "--include-dashboard", "false", "--temp-dir", str(temp)],
                           capture_output=True, text=True, env=env, timeout=120)
    try:
        assert start.returncode == 0, start.stderr[-2000:]
        specs = small_specs(tmp_path / "sweep", agents=("nature",), seeds=(0, 1))
        # the runs' files sent through Ray, as a cluster without a shared filesystem needs
        result = sweep.run_sweep(specs, tmp_path / "sweep", ray_address=f"127.0.0.1:{port}", report=False,
                                 files="ray", node_scratch=str(tmp_path / "node"), log=lambda line: None)
        assert sorted(o["run"] for o in result.done) == ["catch-nature-seed0", "catch-nature-seed1"]
        for spec in specs:
            state, _, _ = load_run_checkpoint(Path(spec.run_dir))
            assert state["counters"]["steps"] * 4 == 2_000
            assert (Path(spec.run_dir) / sweep.DONE_FILE).exists() and (Path(spec.run_dir) / "evals.csv").exists()
        assert not any((tmp_path / "node").iterdir()), "the node kept files"
    finally:  # not `ray stop`, which would stop every Ray on the machine (another test's too)
        stop_processes_mentioning(str(temp))
        subprocess.run(["rm", "-rf", str(temp)])


def stop_processes_mentioning(text: str) -> None:
    """SIGKILL every process whose command line holds `text` (the cluster's own temp directory)."""
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit() and int(proc.name) != os.getpid():
            try:
                if text in (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                    os.kill(int(proc.name), signal.SIGKILL)
            except (OSError, ProcessLookupError):
                pass


def test_stopping_the_driver_checkpoints_the_running_run_and_the_same_command_finishes_it(tmp_path):
    """SIGTERM (as Ctrl-C) on the driver: the running run stops with a checkpoint short of its end;
    `--resume` then finishes it from there."""
    out = tmp_path / "sweep"
    args = [sys.executable, "-c", "import sys; from atari_dqn.cli import main; sys.exit(main(sys.argv[1:]))",
            "sweep", "--games", "catch", "--agents", "nature", "--seeds", "0", "--frames", "12000", *SMALL_ARGS,
            "--set", "torso=data-efficient", "--out", str(out)]  # DER's small torso: the sweep's stop, not the network
    driver = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    run_dir = out / "catch-nature-seed0"
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and sweep._last_logged_frames(run_dir) < 1_200:
        time.sleep(0.2)
    driver.send_signal(signal.SIGTERM)
    printed = driver.communicate(timeout=180)[0]
    assert driver.returncode == 130, printed
    assert "every running run saves a checkpoint" in printed and "1 stopped" in printed
    state, _, _ = load_run_checkpoint(run_dir)
    stopped_at = state["counters"]["steps"] * 4
    assert 1_200 <= stopped_at < 12_000 and not (run_dir / sweep.DONE_FILE).exists()
    resumed = subprocess.run(args[:3] + ["sweep", "--resume", str(out)], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    attempts = [json.loads(line) for line in (run_dir / sweep.ATTEMPTS_FILE).read_text().splitlines()]
    assert attempts[-1]["resumed_from_frames"] == stopped_at
    assert json.loads((run_dir / sweep.DONE_FILE).read_text())["frames"] == 12_000


def test_a_train_csv_with_its_header_alone_has_no_last_row(tmp_path):
    """A run stopped before its first log row (a short MinAtar run, say) has train.csv's header alone,
    written by the csv module with \\r\\n line ends: no row, not the header read as one."""
    import csv as csv_module

    from atari_dqn.runs import rundir
    from atari_dqn.sweep import task

    path = rundir.log_path(tmp_path, "train")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        csv_module.writer(f).writerow(["frames", "steps", "frames_per_s"])
    assert task._last_row(tmp_path) is None and task._last_logged_frames(tmp_path) == 0
    with open(path, "a", newline="") as f:
        csv_module.writer(f).writerow([1200, 300, 55.5])
    assert task._last_row(tmp_path) == {"frames": "1200", "steps": "300", "frames_per_s": "55.5"}
    assert task._last_logged_frames(tmp_path) == 1200
