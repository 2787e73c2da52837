"""What a run directory is: one atari-dqn wrote (its config.json says so), or a run of the previous
version (recognised by its atari-dqn checkpoint or model file). A folder of the user's own files is
not one: train, --force and --resume refuse it and touch nothing. And a run's weights must be of
the run: a model of another game, agent or action count is refused, not evaluated as the run's."""

import json
import shutil
from pathlib import Path

import pytest

import atari_dqn
import atari_dqn.api
import atari_dqn.runs.start
from atari_dqn import api
from atari_dqn.cli import main
from atari_dqn.config import RUN_FORMAT, config_from_dict, load_config, make_config, save_config
from atari_dqn.errors import UserError
from atari_dqn.runs.checkpoint import complete_checkpoints
from atari_dqn.runs.rundata import load_run
from atari_dqn.runs.runlock import LOCK_NAME


class _Started(Exception):
    """Raised by the stand-in Trainer: the command got as far as starting a run."""


def _tiny_config(**overrides):
    values = dict(game="catch", total_frames=4 * 400, num_envs=2, replay_start_steps=300, replay_capacity_steps=4_000,
                  batch_size=8, checkpoint_period_frames=10**9, eval_period_frames=0, heldout_states=32,
                  checkpoint_replay=False)
    values.update(overrides)
    return api.make_config("nature", **values)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One real finished run of the toy game: config.json, CSVs, a checkpoint and model.safetensors."""
    run = tmp_path_factory.mktemp("trained") / "run"
    api.train(_tiny_config(), run, device="cpu", progress=False, tensorboard=False)
    return run


@pytest.fixture
def run(trained, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(trained, copy)
    return copy


@pytest.fixture
def no_training(monkeypatch):
    class Stand_in:
        def __init__(self, *args, **kwargs):
            raise _Started

        @classmethod
        def resume(cls, *args, **kwargs):
            raise _Started

    monkeypatch.setattr(atari_dqn.runs.start, "Trainer", Stand_in)


def _snapshot(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): (p.read_bytes() if p.is_file() else b"<dir>")
            for p in sorted(directory.rglob("*"))}


def _error(capsys, *argv) -> str:
    assert main(list(argv)) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


USER_FOLDERS = {
    "project": {"config.json": '{"name": "my project", "lr": 0.1}\n', "train.csv": "epoch,loss\n1,0.5\n",
                "README.md": "# my project\n"},
    "one file": {"important.txt": "do not lose\n"},
    "a config.json atari-dqn could read": {"config.json": "{}\n", "train.csv": "frames\n"},
    "a foreign checkpoints folder": {"checkpoints/000000000001000/state.pt": "not a checkpoint",
                                     "model.safetensors": "not a model"},
}


@pytest.mark.parametrize("files", USER_FOLDERS.values(), ids=USER_FOLDERS.keys())
@pytest.mark.parametrize("force", [[], ["--force"]])
def test_a_folder_of_the_user_s_files_is_not_a_run_and_force_does_not_touch_it(tmp_path, capsys, no_training,
                                                                                 files, force):
    proj = tmp_path / "proj"
    for name, text in files.items():
        (proj / name).parent.mkdir(parents=True, exist_ok=True)
        (proj / name).write_text(text)
    before = _snapshot(proj)
    line = _error(capsys, "train", "--game", "catch", "--device", "cpu", "--run-dir", str(proj), *force)
    assert f"{proj} is not an atari-dqn run directory" in line
    assert "--force" not in line and "saved no checkpoint" not in line
    line = _error(capsys, "train", "--resume", str(proj), "--device", "cpu")
    assert f"{proj} is not an atari-dqn run directory" in line and "--force" not in line
    assert _snapshot(proj) == before  # not even a lock file was left, or written and removed over one


def test_the_api_refuses_a_folder_that_is_not_a_run_too(tmp_path, no_training):
    proj = tmp_path / "proj"
    proj.mkdir()
    (proj / "train.csv").write_text("mine\n")
    for call in (lambda: api.train(_tiny_config(), proj, device="cpu", force=True), lambda: api.resume(proj)):
        with pytest.raises(UserError, match="is not an atari-dqn run directory"):
            call()
    assert sorted(p.name for p in proj.iterdir()) == ["train.csv"]


@pytest.mark.parametrize("contents", [[], [LOCK_NAME], ["sweep-attempts.jsonl"]])
def test_an_empty_folder_or_one_with_only_the_lock_is_fine_to_train_into(tmp_path, no_training, contents):
    folder = tmp_path / "empty"
    folder.mkdir()
    for name in contents:
        (folder / name).write_text("1234\n")
    with pytest.raises(_Started):
        main(["train", "--game", "catch", "--device", "cpu", "--run-dir", str(folder)])


def test_resume_of_a_file_says_it_is_a_file(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("mine\n")
    line = _error(capsys, "train", "--resume", str(afile), "--device", "cpu")
    assert f"{afile} is a file, not a run directory" in line and "no such" not in line
    assert afile.read_text() == "mine\n"
    line = _error(capsys, "train", "--resume", str(tmp_path / "nowhere"), "--device", "cpu")
    assert "no such run directory" in line


def test_config_json_says_atari_dqn_wrote_it_with_the_version_and_reads_back(run, tmp_path):
    data = json.loads((run / "config.json").read_text())
    assert data["format"] == RUN_FORMAT and data["atari_dqn_version"] == atari_dqn.__version__
    assert load_config(run / "config.json") == _tiny_config()
    assert config_from_dict(data) == _tiny_config()
    assert load_run(run).config == _tiny_config()
    path = tmp_path / "config.json"
    save_config(make_config("nature"), path)
    assert load_config(path) == make_config("nature") and "num_actions" not in json.loads(path.read_text())
    save_config(make_config("nature"), path, num_actions=6)
    assert load_config(path) == make_config("nature") and json.loads(path.read_text())["num_actions"] == 6
    with pytest.raises(UserError, match="num_actions"):  # the marker's keys are known only beside the marker
        config_from_dict({**make_config("nature").to_dict(), "num_actions": 3})
    path.write_text(json.dumps({**data, "format": "atari-dqn-run-99"}))
    with pytest.raises(UserError, match="atari-dqn-run-99"):
        load_config(path)


def test_a_run_says_it_exists_and_force_removes_only_what_atari_dqn_wrote(run, capsys, no_training):
    (run / "notes.txt").write_text("mine\n")
    (run / "eval-nature-eps0.05-30ep-seed0.json").write_text("{}\n")
    (run / "eval-of-my-own.json").write_text("mine\n")
    line = _error(capsys, "train", "--game", "catch", "--device", "cpu", "--run-dir", str(run))
    assert "already exists" in line and f"--resume {run}" in line
    with pytest.raises(_Started):
        main(["train", "--game", "catch", "--device", "cpu", "--run-dir", str(run), "--force"])
    assert sorted(p.name for p in run.iterdir()) == ["eval-of-my-own.json", "notes.txt"]


def _as_previous_version(run: Path) -> None:
    """What the previous version wrote: config.json as the bare settings, no marker."""
    config = load_config(run / "config.json")
    (run / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")


@pytest.mark.parametrize("keep", ["checkpoint and model", "checkpoint", "model"])
def test_a_run_of_the_previous_version_is_still_a_run(run, capsys, no_training, keep):
    _as_previous_version(run)
    if keep == "checkpoint":
        (run / "model.safetensors").unlink()
    if keep == "model":
        shutil.rmtree(run / "checkpoints")
    line = _error(capsys, "train", "--game", "catch", "--device", "cpu", "--run-dir", str(run))
    assert "not an atari-dqn run" not in line and "--force" in line
    if keep != "model":
        with pytest.raises(_Started):
            main(["train", "--resume", str(run), "--device", "cpu"])
    with pytest.raises(_Started):
        main(["train", "--game", "catch", "--device", "cpu", "--run-dir", str(run), "--force"])
    assert not any(run.iterdir())


def test_a_run_of_the_previous_version_resumes_for_real(run):
    _as_previous_version(run)
    result = api.resume(run, total_frames=4 * 500, device="cpu", progress=False, tensorboard=False)
    assert result.frames == 2_000
    assert json.loads((run / "config.json").read_text())["format"] == RUN_FORMAT


def test_a_run_killed_before_its_first_checkpoint_can_be_started_again_with_force(tmp_path, capsys, no_training):
    run = tmp_path / "run"
    run.mkdir()
    save_config(_tiny_config(), run / "config.json", num_actions=3)
    (run / "train.csv").write_text("frames\n")
    line = _error(capsys, "train", "--game", "catch", "--device", "cpu", "--run-dir", str(run))
    assert "saved no checkpoint" in line and "--force" in line
    with pytest.raises(_Started):
        main(["train", "--game", "catch", "--device", "cpu", "--run-dir", str(run), "--force"])
    assert not any(run.iterdir())


# ----------------------------------------------------------------- a run's weights are the run's
def _other_run(tmp_path: Path, trained: Path, config, num_actions: int | None, weights: str = "model") -> Path:
    """A run whose config.json says `config`, holding the toy run's model (or its checkpoint)."""
    other = tmp_path / "other"
    other.mkdir()
    save_config(config, other / "config.json", num_actions=num_actions)
    if weights == "model":
        shutil.copy(trained / "model.safetensors", other / "model.safetensors")
    else:
        shutil.copytree(trained / "checkpoints", other / "checkpoints")
    return other


MISMATCHES = {
    "another game": (dict(game="demon_attack"), 6, ("Catch", "DemonAttack")),
    "another agent": (dict(game="catch", preset="double"), 3, ("nature", "double")),
    "another action count": (dict(game="catch"), 4, ("3 actions", "4 actions")),
}


@pytest.mark.parametrize("weights", ["model", "checkpoint"])
@pytest.mark.parametrize("change", MISMATCHES.values(), ids=MISMATCHES.keys())
def test_weights_of_another_game_agent_or_action_count_are_refused(trained, tmp_path, capsys, change, weights):
    settings, num_actions, named = change
    settings = dict(settings)
    preset = settings.pop("preset", "nature")
    other = _other_run(tmp_path, trained, make_config(preset, settings), num_actions, weights)
    before = _snapshot(other)
    with pytest.raises(UserError) as error:
        api.load_policy(other, device="cpu")
    assert all(word in str(error.value) for word in named), error.value
    line = _error(capsys, "eval", str(other), "--device", "cpu", "--episodes", "1")
    assert all(word in line for word in named)
    _error(capsys, "export", str(other), str(tmp_path / "out.safetensors"))
    assert _snapshot(other) == before and not (tmp_path / "out.safetensors").exists()  # no eval file either


def test_the_run_s_own_weights_load(trained):
    policy = api.load_policy(trained, device="cpu")
    assert policy.config.game == "catch" and policy.num_actions == 3


def test_a_lone_model_file_is_checked_against_the_game_asked_for(trained):
    model = trained / "model.safetensors"
    for spelling in ("catch", "Catch"):
        assert api.load_policy(model, device="cpu", game=spelling).config.game == "catch"
    with pytest.raises(UserError) as error:
        api.load_policy(model, device="cpu", game="DemonAttack")
    assert "Catch" in str(error.value) and "DemonAttack" in str(error.value) and str(model) in str(error.value)
    with pytest.raises(UserError, match="unknown game"):
        api.load_policy(model, device="cpu", game="pongg")
    with pytest.raises(UserError, match="DemonAttack"):  # a run directory is checked against it too
        api.load_policy(trained, device="cpu", game="DemonAttack")
    assert complete_checkpoints(trained)


def test_export_never_writes_over_a_file_that_is_not_an_atari_dqn_model(trained, tmp_path, capsys):
    mine = tmp_path / "notes.txt"
    mine.write_text("mine\n")
    line = _error(capsys, "export", str(trained), str(mine))
    assert f"{mine} exists and is not an atari-dqn model file" in line
    assert mine.read_text() == "mine\n"
    out = tmp_path / "out.safetensors"
    assert main(["export", str(trained), str(out)]) == 0
    assert main(["export", str(trained), str(out)]) == 0  # a model written before is replaced
    assert api.load_policy(out, device="cpu", game="catch").num_actions == 3
