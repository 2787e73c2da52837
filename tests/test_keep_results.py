"""scripts/keep_results.py: a run kept in results/ carries its newest checkpoint, and resumes from a copy
of that folder on another machine as if it had never moved; a finished run keeps its model instead."""

import importlib.util
import shutil
from pathlib import Path

import numpy as np
import torch

from atari_dqn.config import make_config
from atari_dqn.runs.checkpoint import complete_checkpoints
from atari_dqn.runs.train import Trainer

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("keep_results", ROOT / "scripts" / "keep_results.py")
keep_results = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(keep_results)


def _config():
    return make_config("nature", dict(game="catch", num_envs=2, total_frames=4 * 1_600, replay_capacity_steps=4_000,
                                      replay_start_steps=300, batch_size=8, target_update_period_steps=200,
                                      epsilon_decay_after_replay_start_steps=700, eval_period_frames=0,
                                      log_period_steps=200, heldout_states=32, checkpoint_period_frames=4 * 300))


def test_a_kept_run_resumes_from_a_copy_of_its_folder_exactly_and_a_finished_one_keeps_its_model(tmp_path, cpu):
    config = _config()
    straight = Trainer(config, tmp_path / "straight", cpu, progress=False, tensorboard=False)
    straight.run()

    first = Trainer(config, tmp_path / "machine-a" / "run", cpu, progress=False)
    first.run(until_steps=850)
    first.save_checkpoint()
    first.metrics.close()
    first.env.close()
    assert len(complete_checkpoints(tmp_path / "machine-a" / "run")) >= 2

    repo = tmp_path / "repo"
    kept = keep_results.keep(tmp_path / "machine-a" / "run", "minatar", root=repo)
    assert kept == repo / "results" / "minatar" / "Catch-nature-seed0"
    assert [int(p.name) for p in complete_checkpoints(kept)] == [4 * 850]  # the newest only
    assert not (kept / "tensorboard").exists() and not (kept / ".lock").exists()
    cells = keep_results.row(kept, root=repo).split(" | ")
    assert cells[2] == "0" and 3_000 < int(cells[4].replace(",", "")) <= 4 * 850
    assert cells[5].endswith("so far") and cells[6].startswith("`results/minatar/")

    logs = keep_results.keep(tmp_path / "machine-a" / "run", "logs-only", root=repo, logs_only=True)
    assert not (logs / "checkpoints").exists() and not (logs / "model.safetensors").exists()
    assert keep_results.row(logs, root=repo).split(" | ")[2:5] == cells[2:5]  # the same numbers from the logs alone
    shutil.rmtree(repo / "results" / "logs-only")

    shutil.copytree(kept, tmp_path / "machine-b" / "run")
    resumed = Trainer.resume(tmp_path / "machine-b" / "run", cpu, progress=False, tensorboard=False)
    assert resumed.counters.steps == 850
    resumed.run()
    for x, y in zip(straight.agent.online.state_dict().values(), resumed.agent.online.state_dict().values()):
        assert torch.equal(x, y)
    assert np.array_equal(straight.replay.frames, resumed.replay.frames)

    resumed.metrics.close()
    resumed.env.close()
    kept = keep_results.keep(tmp_path / "machine-b" / "run", "minatar", root=repo)
    assert (kept / "model.safetensors").is_file() and not (kept / "checkpoints").exists()
    assert " (done)" in keep_results.row(kept, root=repo)
    assert sorted(p.name for p in (repo / "results" / "minatar").iterdir()) == ["Catch-nature-seed0"]


def test_paused_rows_count_at_the_run_s_median_rate():
    frames = np.array([100.0, 200.0, 300.0, 400.0])
    # the third row held a SIGSTOP pause: 100 frames at 1 frame/s would add 100 s
    assert keep_results.running_seconds(frames, np.array([10.0, 10.0, 1.0, 10.0])) == 40.0
    assert keep_results.running_seconds(frames, np.array([10.0, 20.0, 10.0, 20.0])) == 30.0
