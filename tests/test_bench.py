"""`atari-dqn bench` measures every part on a real ROM and reports them together."""

import json

import pytest

from atari_dqn.cli import main

KEYS = ("env_steps_per_s", "updates_per_s", "train_steps_per_s", "replay_bytes_per_transition",
        "replay_sample_us", "act_us", "predicted_train_steps_per_s", "loop_efficiency",
        "overlap_bound_steps_per_s", "loop_efficiency_overlap")


def test_bench_reports_every_part_and_the_whole(capsys):
    assert main(["bench", "--game", "Pong", "--seconds", "0.3", "--envs", "2", "--device", "cpu", "--json"]) == 0
    out, err = capsys.readouterr()
    report = json.loads(out)  # stdout is the one JSON object; what it measures, as it goes, is on stderr
    said = err.splitlines()
    assert said[0] == "bench: the nature agent on pong, 2 envs, cpu; about 0.3 s a measurement"
    for what in ("the env alone", "the replay memory", "gradient updates", "the action choice",
                 "the whole training loop"):
        assert sum(line.startswith(f"  measuring {what}: ") for line in said[1:]) == 1, (what, said)
    # where the update runs in bf16 (a CPU with AMX or AVX-512 BF16), the fp32 update too, for the ratio
    assert sum("gradient updates in fp32" in line for line in said) == int(report["precision"] == "bf16"), said
    assert report["game"] == "pong" and report["num_envs"] == 2 and report["device"] == "cpu"
    assert report["torch"] and report["torch_threads"] >= 1
    for key in KEYS:
        assert report[key] > 0, key
    # Frames stored once: the Nature-size memory costs one 84x84 frame plus a few bytes per transition.
    assert 84 * 84 <= report["replay_bytes_per_transition"] <= 7_200
    predicted = 1 / (1 / report["env_steps_per_s"] + 1 / (4 * report["updates_per_s"]))
    assert abs(report["predicted_train_steps_per_s"] - predicted) < 1e-6 * predicted
    assert report["loop_efficiency"] == pytest.approx(report["train_steps_per_s"]
                                                      / report["predicted_train_steps_per_s"], rel=1e-3)
    # the overlapped bound: the slower of env and learner, never below the serial one
    assert report["overlap_bound_steps_per_s"] == pytest.approx(
        min(report["env_steps_per_s"], 4 * report["updates_per_s"]), rel=1e-9)
    assert report["overlap_bound_steps_per_s"] > report["predicted_train_steps_per_s"]
    assert report["loop_efficiency_overlap"] == pytest.approx(
        report["train_steps_per_s"] / report["overlap_bound_steps_per_s"], rel=1e-9)
    assert report["train_frames_per_s"] == pytest.approx(4 * report["train_steps_per_s"], rel=1e-6)
    # The fp32 figure is there exactly when bf16 was measured, to compare the two in one run.
    assert ("updates_per_s_fp32" in report) == (report["precision"] == "bf16")
    if report["precision"] == "bf16":
        assert report["updates_per_s_fp32"] > 0


def test_bench_text_report_is_one_aligned_line_per_number(capsys):
    assert main(["bench", "--game", "pong", "--seconds", "0.2", "--envs", "1", "--device", "cpu"]) == 0
    lines = capsys.readouterr().out.splitlines()
    names = [line.split()[0] for line in lines]
    for key in KEYS:
        assert key in names
    assert len(names) == len(set(names)) and all(len(line.split()) == 2 for line in lines)
    starts = {line.index(line.split()[1], len(line.split()[0])) for line in lines}
    assert len(starts) == 1, "every value starts in the same column"


def test_bench_of_the_prioritized_agent_prices_its_sampler(capsys):
    """--agent measures that agent: prioritized replay adds its sum tree's bytes and reports what
    drawing a minibatch and writing its priorities costs against one update (the issue's bar: 10%)."""
    assert main(["bench", "--agent", "prioritized", "--game", "pong", "--seconds", "0.3", "--envs", "2",
                 "--device", "cpu", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["agent"] == "prioritized"
    tree_bytes_per_transition = 2 * 2**20 * 8 / 1_000_000  # 2^20 leaves for 1M transitions, two float64 per leaf
    assert report["replay_bytes_per_transition"] == pytest.approx(
        84 * 84 + 8 + 16 / 1_000_000 + tree_bytes_per_transition, rel=1e-6)
    assert report["sampler_us"] > 0
    assert report["sampler_share_of_update"] == pytest.approx(report["sampler_us"] * report["updates_per_s"] / 1e6)
    assert report["sampler_share_of_update"] < 0.10
    assert main(["bench", "--agent", "nosuch", "--seconds", "0.1"]) == 2


def test_bench_of_a_minatar_agent_times_its_own_game_and_sets_the_update_against_its_floor(capsys):
    pytest.importorskip("minatar", reason="minatar is installed by `make test` (the test extra)")
    assert main(["bench", "--agent", "minatar-dqn", "--seconds", "0.2", "--device", "cpu", "--json"]) == 0
    out, err = capsys.readouterr()
    report = json.loads(out)
    assert err.splitlines()[0] == "bench: the minatar-dqn agent on minatar/breakout, 1 env, cpu; about 0.2 s a measurement"
    assert report["replay_bytes_per_transition"] == pytest.approx(4 * 10 * 10 + 8 + 8 / 100_000)  # each state once, bytes
    assert report["train_frames_per_s"] == pytest.approx(report["train_steps_per_s"])  # a frame is an agent step
    assert report["update_us"] == pytest.approx(1e6 / report["updates_per_s"])
    assert report["update_floor_us"] > 0
    assert report["update_over_floor"] == pytest.approx(report["update_us"] / report["update_floor_us"])


def test_bench_of_pqn_sets_its_loop_against_its_rollout_bound_and_the_nature_loop(capsys):
    assert main(["bench", "--agent", "pqn", "--game", "pong", "--seconds", "0.2", "--envs", "4", "--device", "cpu",
                 "--json"]) == 0
    out, err = capsys.readouterr()
    report = json.loads(out)
    assert err.splitlines()[0].startswith("bench: the pqn agent on pong, 4 envs x 32-step rollouts, cpu")
    assert (report["rollout_steps"], report["updates_per_rollout"], report["minibatch_size"]) == (32, 64, 4)
    rollout_s = (32 * 4 / report["env_steps_per_s"] + 32 * report["act_us"] / 1e6 + 64 * report["update_us"] / 1e6)
    assert report["rollout_bound_steps_per_s"] == pytest.approx(4 * 32 / rollout_s, rel=1e-9)
    shares = [report[f"{part}_share_of_rollout"] for part in ("env", "act", "update")]
    assert sum(shares) == pytest.approx(1.0) and all(0 < s < 1 for s in shares)
    assert report["loop_efficiency"] == pytest.approx(report["train_steps_per_s"] / report["rollout_bound_steps_per_s"])
    assert report["train_frames_per_s"] == pytest.approx(4 * report["train_steps_per_s"])
    assert report["train_frames_per_s_over_nature"] == pytest.approx(
        report["train_frames_per_s"] / report["nature_train_frames_per_s"])


def test_bench_of_seed_batches_sets_each_batch_against_one_run(capsys, monkeypatch):
    pytest.importorskip("minatar", reason="the MinAtar extra (pip install atari-dqn[minatar])")
    from atari_dqn.runs import cpu

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(cpu, "TORCH_DEFAULT_THREADS", 2)  # each part timed on the threads it trains with
    assert main(["bench", "--agent", "minatar-dqn", "--seeds", "1,2", "--seconds", "0.2", "--device", "cpu",
                 "--json"]) == 0
    out, err = capsys.readouterr()
    report = json.loads(out)
    assert err.splitlines()[0].startswith("bench: minatar-dqn on minatar/breakout, seeds as a batch of 1, 2")
    assert report["torch_threads"] == 1 and report["seeds_1_torch_threads"] == 1  # a run alone: one thread
    assert report["seeds_2_torch_threads"] == 2  # a batch: torch's default
    for count in (1, 2):
        assert report[f"seeds_{count}_update_over_single"] == pytest.approx(
            count * report[f"seeds_{count}_updates_per_s_per_seed"] / report["single_updates_per_s"])
        assert report[f"seeds_{count}_train_over_single"] == pytest.approx(
            count * report[f"seeds_{count}_train_frames_per_s_per_seed"] / report["single_train_frames_per_s"])
        assert report[f"seeds_{count}_train_frames_per_s_per_seed"] > 0


def test_bench_of_seeds_refuses_what_cannot_be_a_batch(capsys):
    assert main(["bench", "--agent", "pqn", "--game", "pong", "--seeds", "2", "--seconds", "0.2"]) != 0
    assert "--seeds trains the replay agents only" in capsys.readouterr().err
    assert main(["bench", "--agent", "minatar-dqn", "--seeds", "0", "--seconds", "0.2"]) != 0
    assert "expected batch sizes" in capsys.readouterr().err
