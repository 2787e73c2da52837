"""Evaluation refuses weights that do not fit the game, at once (ale-py would wait forever)."""

import subprocess
import sys

import pytest

from atari_dqn.checkpoint import MODEL_FORMAT, save_model
from atari_dqn.cli import main
from atari_dqn.config import make_config
from atari_dqn.networks import QNetwork


def test_eval_of_weights_for_another_action_count_is_one_line_not_a_hang(tmp_path, cli_env):
    model = tmp_path / "wrong.safetensors"
    save_model(model, QNetwork(18), make_config(), 18)  # DemonAttack has 6 actions
    proc = subprocess.run([sys.executable, "-m", "atari_dqn.cli", "eval", str(model), "--episodes", "1",
                           "--device", "cpu"], env=cli_env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and "18 actions" in lines[0] and "demon_attack has 6" in lines[0]


@pytest.mark.parametrize("count", ["-1", "0", "19"])
def test_a_model_file_with_an_impossible_action_count_is_refused(tmp_path, capsys, count):
    from safetensors.torch import save_file
    import json
    import torch

    path = tmp_path / "m.safetensors"
    save_file({"w": torch.zeros(1)}, str(path), metadata={"format": MODEL_FORMAT, "num_actions": count,
                                                          "config": json.dumps(make_config().to_dict())})
    assert main(["eval", str(path), "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert "damaged metadata" in err and len(err.splitlines()) == 1
