"""Writes into a run directory never follow a link: a link left at a run file's name is replaced
(whole files) or refused (the CSVs that are appended to), and what it points to stays as it was."""


import pytest
from test_resume import small_config

from atari_dqn.cli import main
from atari_dqn.config import make_config
from atari_dqn.errors import UserError
from atari_dqn.files import open_append, write_text
from atari_dqn.learning.networks import QNetwork
from atari_dqn.runs.checkpoint import save_model
from atari_dqn.runs.rundir import eval_path
from atari_dqn.runs.train import Trainer

PRECIOUS = "a file the user cares about\n"


def _precious(tmp_path):
    target = tmp_path / "elsewhere" / "precious.txt"
    target.parent.mkdir()
    target.write_text(PRECIOUS)
    return target


def test_write_text_replaces_a_link_and_leaves_its_target(tmp_path):
    target = _precious(tmp_path)
    link = tmp_path / "out.json"
    link.symlink_to(target)
    write_text(link, "{}\n")
    assert not link.is_symlink() and link.read_text() == "{}\n"
    assert target.read_text() == PRECIOUS


def test_open_append_refuses_a_link_even_to_truncate(tmp_path):
    target = _precious(tmp_path)
    link = tmp_path / "episodes.csv"
    link.symlink_to(target)
    with pytest.raises(UserError, match="episodes.csv is a symbolic link"):
        open_append(link, truncate_to=0)
    assert target.read_text() == PRECIOUS


def test_a_resume_does_not_truncate_the_target_of_a_linked_csv(tmp_path, cpu):
    trainer = Trainer(small_config(), tmp_path, cpu, progress=False, tensorboard=False)
    trainer.run(until_steps=400)
    trainer.save_checkpoint()
    trainer.metrics.close()
    target = _precious(tmp_path)
    (tmp_path / "episodes.csv").unlink()
    (tmp_path / "episodes.csv").symlink_to(target)
    with pytest.raises(UserError, match="episodes.csv is a symbolic link"):
        Trainer.resume(tmp_path, cpu, progress=False, tensorboard=False)
    assert target.read_text() == PRECIOUS


@pytest.mark.parametrize("name", ["config.json", "summary.json", "model.safetensors"])
def test_training_replaces_linked_run_files_without_touching_their_targets(tmp_path, cpu, name):
    target = _precious(tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    (run / name).symlink_to(target)
    Trainer(small_config(total_frames=4 * 400), run, cpu, progress=False, tensorboard=False).run()
    assert not (run / name).is_symlink() and (run / name).stat().st_size > 0
    assert target.read_text() == PRECIOUS


@pytest.mark.parametrize("name", ["checkpoints", "tensorboard"])
def test_a_linked_run_subdirectory_is_refused(tmp_path, cpu, name):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    run = tmp_path / "run"
    run.mkdir()
    (run / name).symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(UserError, match=f"{name} is a symbolic link"):
        Trainer(small_config(), run, cpu, progress=False)
    assert list(elsewhere.iterdir()) == []


def test_eval_replaces_a_linked_result_file_and_leaves_its_target(tmp_path, capsys):
    config = make_config("nature", {"game": "catch", "eval_episodes": 1})
    model = tmp_path / "m.safetensors"
    save_model(model, QNetwork(3), config, 3)
    target = _precious(tmp_path)
    out = eval_path(model, "nature", config.eval_epsilon, 1, 0)
    out.symlink_to(target)
    assert main(["eval", str(model), "--device", "cpu"]) == 0
    assert not out.is_symlink() and '"scores"' in out.read_text()
    assert target.read_text() == PRECIOUS
