"""`atari-dqn inspect` on MinAtar: the state drawn as a colour screen, occlusion saliency over its
10x10 grid, and every output of inspect from a short real MinAtar run."""

import csv
import json

import numpy as np
import pytest
import torch

from atari_dqn.api import load_policy
from atari_dqn.cli import main
from atari_dqn.config import frame_shape, make_config
from atari_dqn.envs.minatar import CELL_PIXELS, GAMES, PALETTE, channel_names, render
from atari_dqn.errors import UserError
from atari_dqn.runs.train import Trainer
from atari_dqn.views.saliency import occlusion_saliency, perturbation_saliency

pytest.importorskip("minatar", reason="minatar is installed by `make test` (the test extra)")

OUTPUTS = ("steps.csv", "extremes.png", "extremes.json", "extremes.npz", "value-trace.png", "value-trace.csv",
           "tsne.png", "tsne.csv", "saliency.png", "saliency.json", "episode.mp4", "inspect.json")


def cell_colour(image: np.ndarray, i: int, j: int) -> tuple[int, ...]:
    """The colour in the middle of cell (row i, column j) of a rendered screen (off the grid lines)."""
    return tuple(int(v) for v in image[i * CELL_PIXELS + CELL_PIXELS // 2, j * CELL_PIXELS + CELL_PIXELS // 2])


def test_render_gives_each_channel_its_own_colour_on_black():
    state = np.zeros((10, 10, 10), dtype=np.uint8)
    for c in range(10):
        state[c, c, 9 - c] = 1  # channel c alone in cell (c, 9 - c)
    state[2, 0, 0] = state[7, 0, 0] = 1  # two channels in one cell: the higher one shows
    image = render(state)
    assert image.shape == (10 * CELL_PIXELS, 10 * CELL_PIXELS, 3) and image.dtype == np.uint8
    colours = [cell_colour(image, c, 9 - c) for c in range(10)]
    assert colours == [tuple(int(v) for v in PALETTE[c]) for c in range(10)]
    assert len(set(colours)) == 10 and (0, 0, 0) not in colours
    assert cell_colour(image, 0, 0) == colours[7]
    empty = [(i, j) for i in range(10) for j in range(10) if not state[:, i, j].any()]
    assert len(empty) == 100 - 11 and all(cell_colour(image, i, j) == (0, 0, 0) for i, j in empty)
    inside = image[1:CELL_PIXELS, CELL_PIXELS + 1:2 * CELL_PIXELS]  # all of empty cell (0, 1) but its grid line
    assert not inside.any()


def test_render_refuses_what_is_not_one_state():
    with pytest.raises(ValueError, match="channels"):
        render(np.zeros((1, 4, 10, 10), dtype=np.uint8))  # a stack, not its state
    with pytest.raises(ValueError, match="channels"):
        render(np.zeros((11, 10, 10), dtype=np.uint8))  # more channels than colours


@pytest.mark.parametrize("game", GAMES)
def test_channel_names_are_the_package_s_one_per_channel(game):
    names = channel_names(f"minatar/{game}")
    assert len(names) == len(set(names)) == frame_shape(f"minatar/{game}")[0]
    assert not any(n.startswith("channel ") for n in names)
    if game == "breakout":
        assert names == ["paddle", "ball", "trail", "brick"]


class Linear(torch.nn.Module):
    """Q = W x over the flattened uint8 state: occluding a cell removes exactly its channels' columns
    of W, so every score is known. Counts its forward passes."""

    def __init__(self, weights: torch.Tensor) -> None:
        super().__init__()
        self.weights = weights
        self.calls: list[int] = []

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.calls.append(len(x))
        return x.float().flatten(1) @ self.weights.T


def test_occlusion_saliency_scores_each_cell_by_what_clearing_it_does_to_q():
    channels, actions = 4, 6
    generator = torch.Generator().manual_seed(0)
    weights = torch.randn(actions, channels * 100, generator=generator, dtype=torch.float64).float()
    state = np.zeros((1, channels, 10, 10), dtype=np.uint8)
    state[0, 0, 9, 2] = 1  # a paddle
    state[0, 1, 6, 7] = state[0, 2, 5, 8] = 1  # a ball and its trail
    state[0, 3, 1, :] = 1  # a row of bricks
    state[0, 1, 1, 3] = 1  # and a ball among them: two channels in one cell
    network = Linear(weights)
    scores = perturbation_saliency(network, state, torch.device("cpu"))  # four axes: occlusion
    assert network.calls == [101]  # s and the 100 occluded states in one forward pass
    assert scores.shape == (10, 10)
    w = weights.numpy().reshape(actions, channels, 10, 10)
    expected = np.zeros((10, 10))
    for i in range(10):
        for j in range(10):
            removed = (w[:, :, i, j] * state[0, :, i, j]).sum(axis=1)  # Q(s) - Q(s') of each action
            expected[i, j] = 0.5 * (removed ** 2).sum()
    np.testing.assert_allclose(scores, expected, rtol=1e-4, atol=1e-6)
    empty = ~state[0].any(axis=0)
    assert (scores[empty] == 0).all() and (scores[~empty] > 0).all()


class RoundsByRow(Linear):
    """A linear network whose rounding differs from row to row of a batch (as a batched matrix
    product's may, by 1e-7 here): an unoccluded row is then not bit-equal to s."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x) + 1e-7 * torch.arange(len(x), dtype=torch.float32)[:, None]


def test_occlusion_saliency_is_exactly_zero_on_an_empty_cell_whatever_the_rounding():
    state = np.zeros((1, 4, 10, 10), dtype=np.uint8)
    state[0, 1, 4, 4] = 1
    weights = torch.ones(6, 400)
    scores = occlusion_saliency(RoundsByRow(weights), state, torch.device("cpu"))
    assert scores[4, 4] == pytest.approx(0.5 * 6, rel=1e-5)
    assert np.count_nonzero(scores) == 1


def test_occlusion_saliency_of_a_real_network_is_zero_exactly_on_empty_cells():
    from atari_dqn.learning.networks import build_network

    config = make_config("minatar-dqn", {"game": "minatar/breakout"})
    torch.manual_seed(0)
    network = build_network(config, 6).eval()
    state = np.zeros((1, 4, 10, 10), dtype=np.uint8)
    state[0, 0, 9, 4] = state[0, 1, 7, 3] = state[0, 2, 6, 2] = 1
    state[0, 3, 1:4, :] = 1
    scores = occlusion_saliency(network, state, torch.device("cpu"))
    empty = ~state[0].any(axis=0)
    assert (scores[empty] == 0).all() and scores[~empty].max() > 0 and (scores >= 0).all()


def test_a_minatar_policy_refuses_atari_frames_in_one_line(inspected):
    run, _, _ = inspected
    policy = load_policy(run, device="cpu")
    with pytest.raises(UserError, match=r"\(K, 1, 4, 10, 10\)") as caught:
        policy.q_values(np.zeros((1, 4, 84, 84), dtype=np.uint8))
    assert "\n" not in str(caught.value)


@pytest.fixture(scope="module")
def inspected(tmp_path_factory):
    """A MinAtar Breakout DQN trained for 2,000 frames, inspected over 2 episodes (its episodes last
    a few dozen steps)."""
    root = tmp_path_factory.mktemp("inspect-minatar")
    run = root / "run"
    config = make_config("minatar-dqn", {"game": "minatar/breakout", "total_frames": 2_000,
                                         "replay_start_steps": 500, "replay_capacity_steps": 2_000,
                                         "eval_period_frames": 0, "log_period_steps": 500, "heldout_states": 32,
                                         "checkpoint_period_frames": 10**9})
    Trainer(config, run, torch.device("cpu"), progress=False, tensorboard=False).run()
    out = root / "out"
    assert main(["inspect", str(run), "--episodes", "2", "--out", str(out), "--device", "cpu"]) == 0
    with open(out / "steps.csv", newline="") as f:
        steps = list(csv.DictReader(f))
    return run, out, steps


def test_inspect_writes_every_output_on_minatar(inspected):
    _, out, steps = inspected
    assert all((out / name).is_file() and (out / name).stat().st_size > 0 for name in OUTPUTS)
    for name in ("extremes.png", "value-trace.png", "tsne.png", "saliency.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    summary = json.loads((out / "inspect.json").read_text())
    assert summary["game"] == "minatar/breakout" and summary["episodes"] == 2 and summary["steps"] == len(steps)
    assert summary["action_names"] == ["NOOP", "LEFT", "UP", "RIGHT", "DOWN", "FIRE"]


def test_the_minatar_extremes_are_the_states_the_network_saw_and_their_rendered_screens(inspected):
    run, out, steps = inspected
    extremes = json.loads((out / "extremes.json").read_text())
    arrays = np.load(out / "extremes.npz")
    policy = load_policy(run, device="cpu")
    values = np.array([float(r["v"]) for r in steps])
    for label, pick in (("highest", np.argmax), ("lowest", np.argmin)):
        stack = arrays[f"{label}_stack"]
        assert stack.shape == (1, 4, 10, 10) and set(np.unique(stack)) <= {0, 1}
        assert np.array_equal(arrays[f"{label}_screen"], render(stack[-1]))
        assert policy.q_values(stack[None])[0].max() == pytest.approx(extremes[label]["max_q"], rel=1e-5)
        row = steps[int(pick(values))]
        assert (extremes[label]["episode"], extremes[label]["step"]) == (int(row["episode"]), int(row["step"]))


def test_the_minatar_saliency_is_occlusion_over_the_grid(inspected):
    _, out, _ = inspected
    data = json.loads((out / "saliency.json").read_text())
    arrays = np.load(out / "extremes.npz")
    for label in ("highest", "lowest"):
        scores = np.array(data[label]["scores"])
        empty = ~arrays[f"{label}_stack"][0].any(axis=0)
        assert data[label]["method"] == "occlusion" and scores.shape == (10, 10)
        assert (scores[empty] == 0).all() and scores[~empty].max() > 0 and (scores >= 0).all()


def test_the_minatar_video_shows_the_first_episode_at_ten_steps_a_second(inspected):
    import imageio.v2 as imageio

    _, out, steps = inspected
    reader = imageio.get_reader(out / "episode.mp4")
    assert reader.get_meta_data()["fps"] == 10
    assert reader.count_frames() == sum(r["episode"] == "0" for r in steps)
    frame = reader.get_data(0)
    assert frame.shape[0] == 432 and frame.shape[1] == 2 * 10 * CELL_PIXELS + 256


def test_the_minatar_extremes_figure_shows_each_channel_by_name():
    from atari_dqn.views.inspection import _minatar_extreme_rows
    from atari_dqn.views.recording import Extreme, Recording

    state = np.zeros((1, 4, 10, 10), dtype=np.uint8)
    state[0, 1, 5, 5] = 1
    rec = Recording("minatar/breakout", ["NOOP", "LEFT", "UP", "RIGHT", "DOWN", "FIRE"], "minatar", 0.0)
    rec.highest = Extreme(0, 3, np.arange(6.0), 2, state, render(state[0]))
    rec.lowest = Extreme(0, 7, -np.arange(6.0), 0, state, render(state[0]))
    fig = _minatar_extreme_rows(rec)
    titles = [ax.get_title() for ax in fig.axes]
    assert all(titles.count(name) == 2 for name in ("paddle", "ball", "trail", "brick"))
    ball = next(ax for ax in fig.axes if ax.get_title() == "ball").get_images()[0].get_array()
    assert ball.shape == (10, 10) and ball[5, 5] == 1 and ball.sum() == 1  # the network's 10x10 channel itself
