"""Tests for atari_dqn.cli: every expected error is one line on stderr and exit code 2.

Nothing here trains, evaluates or benchmarks: Trainer, evaluate and run_bench are replaced by
stand-ins that fail the test if reached, so a regression in an early check cannot start a run.
"""

import argparse
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

import atari_dqn
import atari_dqn.api
import atari_dqn.runs.bench
import atari_dqn.runs.evaluate
import atari_dqn.runs.start
import atari_dqn.runs.train
from atari_dqn.cli import main
from atari_dqn.config import make_config, save_config
from atari_dqn.runs.checkpoint import MODEL_FORMAT


class ReachedRealWork(Exception):
    """Raised by the stand-ins for training, evaluation and benchmarking."""


def _refuse(*args, **kwargs):
    raise ReachedRealWork("the CLI got past its checks and would have started real work")


@pytest.fixture(autouse=True)
def no_real_work(monkeypatch, tmp_path):
    monkeypatch.setattr(atari_dqn.runs.start, "Trainer", _refuse)
    monkeypatch.setattr(atari_dqn.runs.evaluate, "evaluate", _refuse)
    monkeypatch.setattr(atari_dqn.runs.bench, "run_bench", _refuse)
    monkeypatch.chdir(tmp_path)  # the default run directory runs/... lands here


def run_error(capsys, *argv: str) -> str:
    """Run the CLI, assert a clean usage error, and return its one stderr line."""
    code = main(list(argv))
    out, err = capsys.readouterr()
    assert code == 2, f"exit code {code}; stderr {err!r}"
    assert "Traceback" not in err
    assert err.endswith("\n")
    lines = err.splitlines()
    assert len(lines) == 1, f"stderr must be exactly one line: {err!r}"
    assert lines[0].startswith("atari-dqn: error: ")
    assert out == "", f"nothing on stdout for an error: {out!r}"
    return lines[0]


def _snapshot(directory: Path) -> dict[str, tuple[bytes, int]]:
    return {str(p.relative_to(directory)): (p.read_bytes() if p.is_file() else b"<dir>", p.stat().st_mtime_ns)
            for p in sorted(directory.rglob("*"))}


# --- parsing ------------------------------------------------------------------------------------------

def test_no_command(capsys):
    line = run_error(capsys)
    assert "command" in line


def test_unknown_command(capsys):
    line = run_error(capsys, "fly")
    assert "'fly'" in line
    assert "train" in line and "eval" in line


def test_unknown_option(capsys):
    line = run_error(capsys, "train", "--game", "catch", "--turbo")
    assert "--turbo" in line


# --- train --------------------------------------------------------------------------------------------

def test_train_unknown_game_names_the_closest(capsys):
    line = run_error(capsys, "train", "--game", "demon_atack")
    assert "demon_atack" in line
    assert "demon_attack" in line.split("closest:", 1)[1]


def test_train_unknown_preset(capsys):
    line = run_error(capsys, "train", "--game", "catch", "--preset", "natur")
    assert "natur" in line and "nature" in line and "report" in line


def test_train_mistyped_set_key(capsys):
    line = run_error(capsys, "train", "--game", "catch", "--set", "batch_sise=64")
    assert "batch_sise" in line and "did you mean batch_size" in line
    assert "learning_rate" in line  # the valid keys are listed


def test_train_set_without_equals(capsys):
    line = run_error(capsys, "train", "--game", "catch", "--set", "batch_size")
    assert "key=value" in line


@pytest.mark.parametrize("pair, field", [("batch_size=abc", "batch_size"), ("gamma=high", "gamma"),
                                         ("clip_rewards=maybe", "clip_rewards"), ("total_frames=1.5", "total_frames")])
def test_train_set_wrong_type(capsys, pair, field):
    line = run_error(capsys, "train", "--game", "catch", "--set", pair)
    assert field in line


@pytest.mark.parametrize("pair, field, detail", [
    ("gamma=1.5", "gamma", "[0.0, 1.0]"),
    ("batch_size=0", "batch_size", "[1, 65536]"),
    ("epsilon_schedule=cubic", "epsilon_schedule", "linear, exponential"),
    ("protocol=foo", "protocol", "nature, sticky"),
])
def test_train_set_out_of_range_or_bad_choice(capsys, pair, field, detail):
    line = run_error(capsys, "train", "--game", "catch", "--set", pair)
    assert field in line and detail in line


def test_train_cross_field_check(capsys):
    line = run_error(capsys, "train", "--game", "catch", "--set", "replay_start_steps=2M")
    assert "replay_start_steps" in line and "replay_capacity_steps" in line


def test_train_negative_seed(capsys):
    line = run_error(capsys, "train", "--game", "catch", "--seed", "-1")
    assert "seed" in line


@pytest.mark.parametrize("value", ["garbage", "0", "1.5", "", "-5"])
def test_train_bad_frames(capsys, value):
    line = run_error(capsys, "train", "--game", "catch", "--frames", value)
    assert "--frames" in line


@pytest.mark.parametrize("value", ["0", "many"])
def test_train_bad_envs(capsys, value):
    line = run_error(capsys, "train", "--game", "catch", "--envs", value)
    assert "--envs" in line


@pytest.mark.parametrize("value", ["1e400", "2e12", "1000000000001"])
def test_train_frames_past_the_bound_are_refused(capsys, value):
    line = run_error(capsys, "train", "--game", "catch", "--device", "cpu", "--frames", value)
    assert "--frames" in line and len(line) < 200


def test_train_frames_at_the_bound_are_accepted(recorded, tmp_path):
    with pytest.raises(_Recorded):
        main(["train", "--game", "catch", "--device", "cpu", "--frames", "1e12", "--run-dir", str(tmp_path / "r")])
    assert recorded["config"].total_frames == 10**12


def test_train_without_frames_trains_the_paper_s_200m(recorded, tmp_path):
    with pytest.raises(_Recorded):
        main(["train", "--device", "cpu", "--run-dir", str(tmp_path / "r")])
    config = recorded["config"]
    assert config.total_frames == 200_000_000 and config.game == "demon_attack"
    assert config.epsilon_decay_after_replay_start_steps == 1_000_000


no_gpu = pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a CUDA GPU")
needs_gpu = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@no_gpu
def test_train_device_cuda_without_gpu(capsys):
    line = run_error(capsys, "train", "--game", "catch", "--device", "cuda")
    assert "--device cuda" in line


@needs_gpu
def test_train_device_cuda_with_a_gpu_reaches_the_trainer(recorded, tmp_path):
    with pytest.raises(_Recorded):
        main(["train", "--game", "catch", "--device", "cuda", "--run-dir", str(tmp_path / "r")])
    assert recorded["device"].type == "cuda"


def test_train_device_auto_picks_what_the_machine_has(recorded, tmp_path):
    with pytest.raises(_Recorded):
        main(["train", "--game", "catch", "--run-dir", str(tmp_path / "r")])
    assert recorded["device"].type == ("cuda" if torch.cuda.is_available() else "cpu")


def test_train_bad_device_name(capsys):
    line = run_error(capsys, "train", "--game", "catch", "--device", "tpu")
    assert "--device" in line and "tpu" in line


def test_train_existing_run_dir_without_force(capsys, tmp_path):
    run_dir = tmp_path / "myrun"
    (run_dir / "sub").mkdir(parents=True)
    (run_dir / "model.safetensors").write_bytes(b"precious weights")
    (run_dir / "sub" / "metrics.csv").write_text("frames,score\n1,2\n")
    before = _snapshot(run_dir)
    line = run_error(capsys, "train", "--game", "catch", "--device", "cpu", "--run-dir", str(run_dir))
    # not a run atari-dqn wrote (the model file is not one of its models): no advice to --force it
    assert f"{run_dir} is not an atari-dqn run directory" in line and "--force" not in line
    assert _snapshot(run_dir) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["myrun"]


def test_train_existing_default_run_dir_without_force(capsys, tmp_path):
    run_dir = tmp_path / "runs" / "Catch-nature-seed3"  # cwd is tmp_path
    run_dir.mkdir(parents=True)
    (run_dir / "checkpoint.pt").write_bytes(b"old")
    before = _snapshot(run_dir)
    line = run_error(capsys, "train", "--game", "catch", "--device", "cpu", "--seed", "3")
    assert "Catch-nature-seed3" in line
    assert _snapshot(run_dir) == before


def test_train_run_dir_is_a_file(capsys, tmp_path):
    path = tmp_path / "notadir"
    path.write_text("keep me")
    try:
        line = run_error(capsys, "train", "--game", "catch", "--device", "cpu", "--run-dir", str(path))
        assert "is a file, not a directory" in line
    finally:
        assert path.read_text() == "keep me"


class _Recorded(Exception):
    pass


@pytest.fixture
def recorded(monkeypatch):
    """Replace Trainer by a stand-in that records the config and stops before any work."""
    seen = {}

    def trainer(config, run_dir, device, progress=True, tensorboard=True):
        seen.update(config=config, run_dir=run_dir, device=device, progress=progress)
        raise _Recorded

    import atari_dqn.api

    monkeypatch.setattr(atari_dqn.runs.start, "Trainer", trainer)
    return seen


def test_train_builds_the_config_from_the_flags(recorded, tmp_path, capsys):
    run_dir = tmp_path / "run"
    with pytest.raises(_Recorded):
        main(["train", "--game", "ALE/Pong-v5", "--preset", "report", "--frames", "10k", "--seed", "3",
              "--envs", "2", "--device", "cpu", "--run-dir", str(run_dir), "--no-progress",
              "--set", "batch_size=16", "--set", "gamma=0.9"])
    config = recorded["config"]
    assert config.to_dict() == make_config("report", {"game": "pong", "total_frames": 10_000, "seed": 3,
                                                      "num_envs": 2, "batch_size": 16, "gamma": 0.9}).to_dict()
    assert recorded["run_dir"] == run_dir and run_dir.is_dir()
    assert recorded["device"] == torch.device("cpu")
    assert recorded["progress"] is False


def test_train_force_clears_what_a_run_wrote_and_nothing_else(recorded, tmp_path):
    run_dir = tmp_path / "run"
    (run_dir / "checkpoints" / "frames-000004000").mkdir(parents=True)
    (run_dir / "tensorboard").mkdir()
    written = ["train.csv", "episodes.csv", "evals.csv", "summary.json", "model.safetensors",
               "eval-nature-eps0.05-30ep-seed0.json", "partial-eval-nature-eps0.05-30ep-seed0.json",
               "sweep-done.json"]
    for name in written:
        (run_dir / name).write_text("old")
    save_config(make_config("nature", {"game": "catch"}), run_dir / "config.json")  # says atari-dqn wrote it
    (run_dir / "notes.txt").write_text("mine")
    with pytest.raises(_Recorded):
        main(["train", "--game", "catch", "--device", "cpu", "--run-dir", str(run_dir), "--force"])
    assert recorded["run_dir"] == run_dir
    assert sorted(p.name for p in run_dir.iterdir()) == ["notes.txt"]


def test_train_empty_existing_run_dir_is_fine(recorded, tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    with pytest.raises(_Recorded):
        main(["train", "--game", "catch", "--device", "cpu", "--run-dir", str(run_dir)])


@pytest.mark.parametrize("pair, flag", [("seed=5", "--seed"), ("game=pong", "--game"), ("preset=report", "--preset")])
def test_train_set_of_a_flag_setting_points_at_the_flag(recorded, tmp_path, capsys, pair, flag):
    line = run_error(capsys, "train", "--device", "cpu", "--run-dir", str(tmp_path / "run"), "--set", pair)
    assert f"use {flag} instead" in line
    assert recorded == {}


# --- eval ---------------------------------------------------------------------------------------------

def test_eval_missing_path(capsys, tmp_path):
    missing = tmp_path / "nothing-here"
    line = run_error(capsys, "eval", str(missing))
    assert str(missing) in line
    assert not missing.exists()


def test_eval_without_path(capsys):
    line = run_error(capsys, "eval")
    assert "run" in line


@pytest.mark.parametrize("contents", [{}, {"notes.txt": b"hello", "config.json": b"{}"}])
def test_eval_directory_without_model(capsys, tmp_path, contents):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    for name, data in contents.items():
        (run_dir / name).write_bytes(data)
    before = _snapshot(run_dir)
    line = run_error(capsys, "eval", str(run_dir))
    assert str(run_dir) in line and "model.safetensors" in line
    assert _snapshot(run_dir) == before


@pytest.mark.parametrize("data", [
    b"",
    b"this is not a safetensors file",
    bytes(range(256)) * 16,
    b"\xff\xff\xff\xff\xff\xff\xff\x00abc",  # a header length far past the end of the file
    b"\x10\x00\x00\x00\x00\x00\x00\x00{not json here!}",  # a header that is not JSON
])
def test_eval_corrupt_model_file(capsys, tmp_path, data):
    path = tmp_path / "model.safetensors"
    path.write_bytes(data)
    line = run_error(capsys, "eval", str(path))
    assert str(path) in line
    assert path.read_bytes() == data
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.safetensors"]  # no eval file written


def test_eval_corrupt_model_in_run_dir(capsys, tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "model.safetensors").write_bytes(b"garbage" * 10)
    line = run_error(capsys, "eval", str(run_dir))
    assert "model.safetensors" in line
    assert not list(run_dir.glob("eval*.json"))


def test_eval_foreign_safetensors_file(capsys, tmp_path):
    path = tmp_path / "other.safetensors"
    save_file({"weight": torch.zeros(3, 2), "bias": torch.ones(3)}, str(path))
    line = run_error(capsys, "eval", str(path))
    assert str(path) in line and "not an atari-dqn model" in line


def test_eval_safetensors_with_foreign_metadata(capsys, tmp_path):
    path = tmp_path / "other.safetensors"
    save_file({"weight": torch.zeros(2)}, str(path), metadata={"format": "pt", "author": "someone"})
    line = run_error(capsys, "eval", str(path))
    assert "not an atari-dqn model" in line


@pytest.mark.parametrize("metadata", [
    {"format": MODEL_FORMAT, "config": "{not json", "num_actions": "6"},
    {"format": MODEL_FORMAT, "num_actions": "6"},
    {"format": MODEL_FORMAT, "config": "{}", "num_actions": "six"},
])
def test_eval_model_with_damaged_metadata(capsys, tmp_path, metadata):
    path = tmp_path / "model.safetensors"
    save_file({"weight": torch.zeros(2)}, str(path), metadata=metadata)
    line = run_error(capsys, "eval", str(path))
    assert str(path) in line and "damaged metadata" in line


def test_eval_model_with_unknown_setting_in_metadata(capsys, tmp_path):
    path = tmp_path / "model.safetensors"
    config = {**make_config().to_dict(), "warp_drive": True}
    save_file({"weight": torch.zeros(2)}, str(path),
              metadata={"format": MODEL_FORMAT, "config": json.dumps(config), "num_actions": "6"})
    line = run_error(capsys, "eval", str(path))
    assert "warp_drive" in line


def test_eval_writes_one_file_per_protocol_epsilon_episodes_and_seed_with_the_comparison(
        monkeypatch, capsys, tmp_path):
    from atari_dqn.envs.ale import PROTOCOLS
    from atari_dqn.learning.networks import QNetwork
    from atari_dqn.runs.checkpoint import save_model
    from atari_dqn.runs.evaluate import EvalResult

    def fake_evaluate(network, config, *, episodes, epsilon, seed, protocol=None, device=None, on_episode=None):
        proto = PROTOCOLS[protocol or config.protocol]
        return EvalResult(game=config.game, protocol=proto.to_dict(), epsilon=epsilon, seed=seed,
                          scores=[1000.0 + 100 * epsilon] * episodes, lengths_frames=[400] * episodes)

    monkeypatch.setattr(atari_dqn.runs.evaluate, "evaluate", fake_evaluate)
    model = tmp_path / "demon.safetensors"
    save_model(model, QNetwork(6), make_config(), 6)
    assert main(["eval", str(model), "--episodes", "3", "--device", "cpu"]) == 0
    assert main(["eval", str(model), "--episodes", "3", "--epsilon", "1", "--device", "cpu"]) == 0
    assert main(["eval", str(model), "--episodes", "3", "--protocol", "sticky", "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    assert "Nature DQN (Mnih et al. 2015, 200M frames): 9711 ± 2406" in out
    files = sorted(p.name for p in tmp_path.glob("demon.eval-*.json"))
    assert files == ["demon.eval-nature-eps0.05-3ep-seed0.json", "demon.eval-nature-eps1-3ep-seed0.json",
                     "demon.eval-sticky-eps0.05-3ep-seed0.json"]
    result = json.loads((tmp_path / files[0]).read_text())
    assert result["mean"] == 1005.0 and result["epsilon"] == 0.05 and result["protocol"]["name"] == "nature"
    comparison = result["comparison"]
    assert comparison["random"] == 152.1 and comparison["human"] == 1971.0
    assert comparison["nature_dqn"] == {"label": "Nature DQN (Mnih et al. 2015, 200M frames)",
                                        "mean": 9711.0, "std": 2406.0}
    assert comparison["human_normalized_percent"] == pytest.approx(100 * (1005 - 152.1) / (1971 - 152.1))
    assert "atari_scores.csv" in comparison["source"]
    assert json.loads((tmp_path / files[1]).read_text())["mean"] == 1100.0  # the first one was not overwritten


def test_eval_model_whose_weights_do_not_fit(capsys, tmp_path):
    path = tmp_path / "model.safetensors"
    save_file({"weight": torch.zeros(2)}, str(path),
              metadata={"format": MODEL_FORMAT, "config": json.dumps(make_config().to_dict()),
                        "num_actions": "6"})
    line = run_error(capsys, "eval", str(path), "--device", "cpu")
    assert "do not fit" in line and "6 actions" in line


def test_eval_corrupt_checkpoint_in_run_dir(capsys, tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "checkpoints" / "000000000001000").mkdir(parents=True)
    (run_dir / "checkpoints" / "000000000001000" / "state.pt").write_bytes(b"PK not really a zip archive")
    line = run_error(capsys, "eval", str(run_dir))
    assert "state.pt" in line and "could be loaded" in line


def test_eval_foreign_checkpoint_in_run_dir(capsys, tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "checkpoints" / "000000000001000").mkdir(parents=True)
    torch.save({"weights": torch.zeros(2)}, run_dir / "checkpoints" / "000000000001000" / "state.pt")
    line = run_error(capsys, "eval", str(run_dir))
    assert "not an atari-dqn checkpoint" in line


@pytest.mark.parametrize("value", ["2", "-0.1", "abc", "nan"])
def test_eval_bad_epsilon(capsys, tmp_path, value):
    line = run_error(capsys, "eval", str(tmp_path), "--epsilon", value)
    assert "--epsilon" in line


def test_eval_bad_episodes(capsys, tmp_path):
    line = run_error(capsys, "eval", str(tmp_path), "--episodes", "0")
    assert "--episodes" in line


# --- bench --------------------------------------------------------------------------------------------

def test_bench_unknown_game(capsys):
    line = run_error(capsys, "bench", "--game", "demon_atack")
    assert "demon_attack" in line


@no_gpu
def test_bench_device_cuda_without_gpu(capsys):
    line = run_error(capsys, "bench", "--game", "pong", "--device", "cuda")
    assert "--device cuda" in line


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_bench_non_finite_seconds_rejected(capsys, value):
    assert "--seconds" in run_error(capsys, "bench", "--game", "pong", "--seconds", value)


# --- games --------------------------------------------------------------------------------------------

def test_games_lists_the_games(capsys):
    assert main(["games"]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    lines = out.splitlines()
    headings = [line for line in lines if line.endswith(":") or line.startswith(("Atari", "MinAtar ("))]
    assert [h.split()[0] for h in headings] == ["Atari", "MinAtar", "built"]
    rows = {line.split()[1]: line.split()[0] for line in lines if line.strip() and line not in headings}
    assert rows["demon_attack"] == "DemonAttack"
    assert rows["pong"] == "Pong"
    assert rows["catch"] == "Catch"
    assert {game: rows[game] for game in rows if game.startswith("minatar/")} == {
        "minatar/asterix": "MinAtar-Asterix", "minatar/breakout": "MinAtar-Breakout",
        "minatar/freeway": "MinAtar-Freeway", "minatar/seaquest": "MinAtar-Seaquest",
        "minatar/space_invaders": "MinAtar-SpaceInvaders"}
    assert len(rows) > 50


# --- one real process -----------------------------------------------------------------------------------

class _ClosedPipe(io.StringIO):
    """A stdout whose reader has gone: writes are buffered, the flush fails as a dead pipe does."""

    def flush(self):
        raise BrokenPipeError(32, "Broken pipe")


def test_a_short_output_into_a_closed_pipe_ends_quietly_too(monkeypatch, capsys):
    """Output smaller than the buffer reaches the pipe only at the flush: main flushes it itself."""
    monkeypatch.setattr(sys, "stdout", _ClosedPipe())
    assert main(["games"]) == 141


def test_games_into_a_closed_pipe_ends_quietly(tmp_path, cli_env):
    """`atari-dqn games | head`: the reader leaves before the output is written; no 'Broken pipe'."""
    proc = subprocess.Popen([sys.executable, "-m", "atari_dqn.cli", "games"], cwd=tmp_path, env=cli_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # long before the child has imported anything
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141
    assert err == ""


def test_subprocess_exit_code_and_no_traceback(tmp_path, cli_env):
    env = cli_env
    proc = subprocess.run([sys.executable, "-m", "atari_dqn.cli", "train", "--game", "demon_atack"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("atari-dqn: error:"), proc.stderr
    assert "demon_attack" in lines[0]
    assert proc.stdout == ""
    assert list(tmp_path.iterdir()) == []  # no run directory was created


def test_version(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    assert capsys.readouterr().out.strip() == f"atari-dqn {atari_dqn.__version__}"


@pytest.mark.parametrize("flag, what", [("--game", "unknown game ''"), ("--preset", "unknown preset ''")])
def test_an_empty_game_or_preset_is_refused_not_defaulted(capsys, flag, what):
    line = run_error(capsys, "train", flag, "", "--device", "cpu")
    assert what in line


def _fake_evaluate(network, config, *, episodes, epsilon, seed, protocol=None, device=None, on_episode=None):
    from atari_dqn.envs.ale import PROTOCOLS
    from atari_dqn.runs.evaluate import EvalResult

    return EvalResult(game=config.game, protocol=PROTOCOLS[protocol or config.protocol].to_dict(), epsilon=epsilon,
                      seed=seed, scores=[100.0] * episodes, lengths_frames=[400] * episodes)


def _run_with_model_and_checkpoint(tmp_path, model_frames, checkpoint_frames):
    from atari_dqn.learning.networks import QNetwork
    from atari_dqn.runs.checkpoint import save_model, save_run_checkpoint

    run, config = tmp_path / "run", make_config()
    run.mkdir()
    save_model(run / "model.safetensors", QNetwork(6), config, 6, frames=model_frames, updates=model_frames // 16)
    state = {"config": config.to_dict(), "num_actions": 6, "agent": {"online": QNetwork(6).state_dict()},
             "counters": {"steps": checkpoint_frames // 4, "updates": checkpoint_frames // 16}}
    save_run_checkpoint(run, checkpoint_frames, state, None, keep=3)
    return run


def test_eval_names_the_weights_and_takes_a_checkpoint_newer_than_the_model(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(atari_dqn.runs.evaluate, "evaluate", _fake_evaluate)
    run = _run_with_model_and_checkpoint(tmp_path, model_frames=1_000_000, checkpoint_frames=2_000_000)
    assert main(["eval", str(run), "--episodes", "2", "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    assert "weights: " + str(run / "checkpoints") in out and "2,000,000 frames, 125,000 updates" in out
    assert "newer than model.safetensors (1,000,000 frames)" in out
    saved = json.loads((run / "eval-nature-eps0.05-2ep-seed0.json").read_text())["weights"]
    assert saved["frames"] == 2_000_000 and saved["updates"] == 125_000 and "newer" in saved["note"]


def test_eval_takes_the_model_when_it_is_as_new_as_the_newest_checkpoint(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(atari_dqn.runs.evaluate, "evaluate", _fake_evaluate)
    run = _run_with_model_and_checkpoint(tmp_path, model_frames=2_000_000, checkpoint_frames=2_000_000)
    assert main(["eval", str(run), "--episodes", "2", "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    assert f"weights: {run / 'model.safetensors'} (2,000,000 frames, 125,000 updates)" in out and "newer" not in out


def test_eval_of_one_checkpoint_folder(monkeypatch, capsys, tmp_path):
    from atari_dqn.runs.checkpoint import complete_checkpoints

    monkeypatch.setattr(atari_dqn.runs.evaluate, "evaluate", _fake_evaluate)
    run = _run_with_model_and_checkpoint(tmp_path, model_frames=2_000_000, checkpoint_frames=1_000_000)
    (folder,) = complete_checkpoints(run)
    out_file = tmp_path / "result.json"
    assert main(["eval", str(folder), "--episodes", "2", "--device", "cpu", "--out", str(out_file)]) == 0
    assert f"weights: {folder} (1,000,000 frames" in capsys.readouterr().out
    assert json.loads(out_file.read_text())["weights"]["path"] == str(folder)


@pytest.mark.parametrize("where", ["missing/dir/result.json", "."])
def test_eval_checks_that_it_can_write_before_it_plays(capsys, tmp_path, where):
    from atari_dqn.learning.networks import QNetwork
    from atari_dqn.runs.checkpoint import save_model

    save_model(tmp_path / "m.safetensors", QNetwork(6), make_config(), 6)
    line = run_error(capsys, "eval", str(tmp_path / "m.safetensors"), "--out", str(tmp_path / where))
    assert "cannot write the result" in line  # and the autouse stand-in shows no episode was played


@pytest.mark.parametrize("command", [["eval", "somewhere"], ["train", "--game", "catch"]])
@pytest.mark.parametrize("value", ["-1", "2147483648", "x"])
def test_a_seed_out_of_range_is_one_line(capsys, command, value):
    assert "--seed" in run_error(capsys, *command, "--seed", value)


# ----------------------------------------------------------------- the CLI explains itself
def _subparsers():
    from atari_dqn.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices


def test_every_flag_has_help_that_states_its_real_default():
    for command, parser in _subparsers().items():
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help, f"{command} {action.dest} has no help"
            default = action.default
            if default not in (None, False, [], argparse.SUPPRESS):
                shown = f"{default:g}" if isinstance(default, float) else str(default)
                assert f"default {shown}" in action.help, f"{command} {action.dest}: help omits 'default {shown}'"


def test_every_command_says_what_it_does_in_its_own_help_and_optional_counts_name_their_default():
    for command, parser in _subparsers().items():
        assert parser.description and len(parser.description) > 20, f"{command} --help has no description"
        for action in parser._actions:
            if action.default is None and action.type is not None and action.option_strings and \
                    getattr(action.type, "__name__", "") in ("_frame_count", "_positive_count"):
                assert "default" in action.help, f"{command} {action.dest}: help names no default"


def test_a_setting_of_the_wrong_type_names_the_type_in_words(capsys, tmp_path):
    from atari_dqn import api

    with pytest.raises(api.UserError, match=r"^batch_size: expected a whole number \(int\), got '32'$"):
        api.make_config("nature", batch_size="32")
    line = run_error(capsys, "train", "--set", "batch_size=1.5", "--run-dir", str(tmp_path / "r"))
    assert line.endswith("--set batch_size: '1.5' is not a whole number")


def test_train_help_points_to_the_settings_and_the_listing_has_every_one(capsys):
    import dataclasses

    from atari_dqn.config import Config, make_config

    with pytest.raises(SystemExit):
        main(["train", "--help"])
    assert "docs/settings.md" in capsys.readouterr().out and "atari-dqn settings" in _subparsers()["train"].epilog
    assert main(["settings", "--preset", "report"]) == 0
    lines = capsys.readouterr().out.splitlines()[1:]
    report = make_config("report")
    assert [line.split()[0] for line in lines] == [f.name for f in dataclasses.fields(Config)]
    by_name = {line.split()[0]: line.split() for line in lines}
    assert by_name["learning_rate"][1] == str(report.learning_rate)
    assert by_name["target_update_period_steps"][1:4] == [f"{report.target_update_period_steps:_}", "agent", "steps"]
    assert by_name["total_frames"][2] == "frames"


@pytest.mark.parametrize("flag, key", [("--frames", "total_frames"), ("--envs", "num_envs")])
def test_a_flag_and_a_set_that_disagree_are_refused(capsys, tmp_path, flag, key):
    line = run_error(capsys, "train", flag, "8", "--set", f"{key}=16", "--run-dir", str(tmp_path / "r"))
    assert flag in line and key in line and "disagree" in line
    assert not (tmp_path / "r").exists()


_LOADED_COMPILER = """
import sys
from atari_dqn.cli import main
code = main(sys.argv[1:])
print("compiler loaded:", "torch._dynamo" in sys.modules)
sys.exit(code)
"""


def test_the_command_line_trains_the_rmsprop_agents_without_loading_torch_s_compiler(tmp_path, cli_env):
    """`atari-dqn train` of an RMSProp agent never imports torch._dynamo (2 s of a short command);
    the library imported by another program leaves torch's wrappers as they are (they load it)."""
    import subprocess
    import sys

    command = ["train", "--game", "catch", "--frames", "800", "--envs", "2", "--run-dir", str(tmp_path / "run"),
               "--no-progress", "--device", "cpu", "--set", "replay_start_steps=100", "--set", "batch_size=4",
               "--set", "replay_capacity_steps=2000"]
    proc = subprocess.run([sys.executable, "-c", _LOADED_COMPILER, *command], capture_output=True, text=True,
                          env=cli_env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "compiler loaded: False" in proc.stdout and "updates" in proc.stdout  # it made updates
    library = ("import sys, torch\nfrom atari_dqn.learning.optimizers import DeepMindRMSprop\n"
               "p = torch.nn.Parameter(torch.ones(3))\nDeepMindRMSprop([p]).zero_grad()\n"
               "print('compiler loaded:', 'torch._dynamo' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", library], capture_output=True, text=True, env=cli_env, timeout=300)
    assert "compiler loaded: True" in proc.stdout, proc.stderr


def test_methods_without_the_compiler_wrapper_behave_as_torch_s():
    """After `without_compiler_import` the four wrapped methods are the plain ones: a step, a state
    round trip and zero_grad give what they gave before."""
    import subprocess
    import sys

    script = """
import sys, torch
from atari_dqn.learning import optimizers
changed = optimizers.without_compiler_import() if sys.argv[1] == "on" else 0
torch.manual_seed(0)
net = torch.nn.Linear(4, 2)
opt = optimizers.DeepMindRMSprop(net.parameters(), lr=0.01)
for _ in range(3):
    opt.zero_grad()
    net(torch.randn(8, 4)).square().mean().backward()
    opt.step()
opt.zero_grad()
state = opt.state_dict()
opt.load_state_dict(state)
print(changed, all(p.grad is None for p in net.parameters()), 'torch._dynamo' in sys.modules)
print(repr([round(float(v), 12) for v in torch.cat([p.detach().flatten() for p in net.parameters()])]))
"""
    outs = {mode: subprocess.run([sys.executable, "-c", script, mode], capture_output=True, text=True, timeout=300)
            for mode in ("on", "off")}
    on, off = (outs[m].stdout.splitlines() for m in ("on", "off"))
    assert on[0] == "4 True False" and off[0] == "0 True True", (on, off, outs["on"].stderr)
    assert on[1] == off[1]
