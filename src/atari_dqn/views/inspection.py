"""Inside the network: what it valued, where, and why, over evaluation episodes.

`atari-dqn inspect RUN` plays the evaluation episodes `eval` plays (the run's protocol and epsilon;
for the same --seed, the actions `eval` chooses), recording at every agent step the Q of every
action, the action taken, the reward and the screen, and writes into RUN/inspect (or --out):
- `steps.csv`: one row per agent step of every episode (episode, step, action, reward, V, each Q);
- `extremes.png` / `extremes.json`: the steps with the highest and the lowest max-Q, each with
  the full-colour screen, the four 84x84 frames the network saw and every action's Q by name
  (the report's two frames);
- `value-trace.png` / `value-trace.csv`: V(s) = max_a Q(s, a) at every step of the first
  episode, with the screens at its three highest peaks and three deepest dips and the rewards
  marked on the time axis (Nature Figure 3);
- `tsne.png` / `tsne.csv`: a t-SNE map of the last hidden layer (512 units) over the visited
  states, coloured by V, with screens of a few of them (Nature Figure 4);
- `saliency.png` / `saliency.json`: perturbation saliency (Greydanus et al. 2018) of the two
  extreme states: how much blurring each spot of the newest frame changes the Q values;
- `episode.mp4`: the first episode at the game's speed (15 agent steps a second), each action's
  Q drawn as a bar beside the screen and the chosen action marked.

Each episode is printed as it ends. Ctrl-C keeps the episodes that had ended: their steps go to
`partial-steps.csv` and `partial-inspect.json` (the figures need every episode).
"""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from atari_dqn.envs.ale import PROTOCOLS, ScreenTwin, action_names, make_env
from atari_dqn.envs.games import display_name
from atari_dqn.errors import UserError
from atari_dqn.files import atomic_write, write_text
from atari_dqn.runs.evaluate import EpisodeStreams, choose_actions, episode_seed
from atari_dqn.runs.policy import Policy
from atari_dqn.runs.progress import sigint_deferred

FPS = 15  # 60 emulator frames a second, 4 frames an agent step


@dataclass
class Extreme:
    """One recorded step kept whole: where it was, its Q values, the frames it was seen in."""

    episode: int
    step: int
    q: np.ndarray
    action: int
    stack: np.ndarray  # (history, 84, 84) uint8, what the network saw
    screen: np.ndarray  # (H, W, 3) uint8, what a person saw

    @property
    def value(self) -> float:
        return float(self.q.max())


@dataclass
class Recording:
    """Every agent step of the inspected episodes, and the few kept whole."""

    game: str
    action_names: list[str]
    protocol: str
    epsilon: float
    episode: list[int] = field(default_factory=list)
    step: list[int] = field(default_factory=list)
    q: list[np.ndarray] = field(default_factory=list)
    action: list[int] = field(default_factory=list)
    reward: list[float] = field(default_factory=list)
    scores: list[float] = field(default_factory=list)
    highest: Extreme | None = None
    lowest: Extreme | None = None
    first_screens: list[np.ndarray] = field(default_factory=list)  # every screen of episode 0
    features: list[np.ndarray] = field(default_factory=list)  # the last hidden layer (512) at each step

    def values(self) -> np.ndarray:
        return np.array([q.max() for q in self.q], dtype=np.float32)

    def keep_finished(self) -> None:
        """Drop the steps of the episode still being played (after an interrupt)."""
        done = len(self.scores)
        steps = sum(e < done for e in self.episode)
        for name in ("episode", "step", "q", "action", "reward", "features"):
            del getattr(self, name)[steps:]
        if not done:
            self.first_screens.clear()
        for name in ("highest", "lowest"):
            if getattr(self, name) is not None and getattr(self, name).episode >= done:
                setattr(self, name, None)


class RecordingInterrupted(KeyboardInterrupt):
    """Ctrl-C during `record`: a KeyboardInterrupt that carries the episodes that had ended."""

    def __init__(self, recording: Recording) -> None:
        super().__init__()
        self.recording = recording


def _screen_of(stack: np.ndarray) -> np.ndarray:
    """The toy game has no colour screen: its newest frame, grey, is what a person sees."""
    return np.repeat(stack[-1][:, :, None], 3, axis=2)


def record(policy: Policy, *, episodes: int, epsilon: float | None = None, seed: int = 0,
           protocol: str | None = None, on_episode: Callable[[int, float, int], None] | None = None
           ) -> Recording:
    """Play `episodes` evaluation episodes one after another and record every step.

    `on_episode(index, score, agent_steps)` is called as each episode ends (index 0-based). On
    Ctrl-C, RecordingInterrupted carries the recording of the episodes that ended.

    The actions are eval's: episode i has eval's env seed and its actions come from eval's
    `choose_actions` with eval's `EpisodeStreams(seed, i)`, so for the same seed and epsilon inspect
    and `eval --seed` choose the same actions, a noisy network (or IQN) with fresh noise (acting
    fractions) at every step as eval draws them. What is recorded at each step (the Q values, the
    last hidden layer, and later the saliency) is one value function for the whole recording: the
    network as it held when the recording started (a loaded policy: its mean weights, IQN's evenly
    spaced acting fractions), read by a forward pass of its own that draws nothing. So a noisy
    network's greedy action is the argmax of that step's noisy Q, which may not be the recorded Q's."""
    config = policy.config
    network = policy.network
    proto = PROTOCOLS[protocol or config.protocol]
    epsilon = config.eval_epsilon if epsilon is None else epsilon
    env = make_env(config, 1, evaluation=True, protocol=proto.name)
    twin = None if config.game == "catch" else ScreenTwin(config, proto)
    rec = Recording(config.game, action_names(config.game), proto.name, epsilon)
    was_training = network.training
    network.eval()  # as `evaluate` plays it
    held = _HeldValues(network)
    try:
        for index in range(episodes):
            seed_of_episode = episode_seed(seed, index)
            streams = [EpisodeStreams(seed, index, policy.device)]  # eval's episode `index`, draw for draw
            obs, _ = env.reset(np.array([seed_of_episode]))
            screen = twin.reset(seed_of_episode) if twin else _screen_of(obs[0])
            score, t = 0.0, 0
            while True:
                held.restore()
                features, q = policy.features_and_q_values(obs)
                q = q[0]
                rec.features.append(features[0].astype(np.float16))
                action = int(choose_actions(network, obs, epsilon, _ONE_ENV, streams, policy.device)[0])
                value = float(q.max())  # the frames are copied only for a new extreme, not every step
                if rec.highest is None or value > rec.highest.value:
                    rec.highest = Extreme(index, t, q, action, obs[0].copy(), screen)
                if rec.lowest is None or value < rec.lowest.value:
                    rec.lowest = Extreme(index, t, q, action, obs[0].copy(), screen)
                if index == 0:
                    rec.first_screens.append(screen)
                obs, reward, terminated, truncated, _ = env.step(np.array([action]))
                screen = twin.step(action) if twin else _screen_of(obs[0])
                rec.episode.append(index)
                rec.step.append(t)
                rec.q.append(q)
                rec.action.append(action)
                rec.reward.append(float(reward[0]))
                score += float(reward[0])
                t += 1
                if terminated[0] or truncated[0]:
                    break
            with sigint_deferred():  # a Ctrl-C keeps exactly the episodes it reported
                rec.scores.append(score)
                if on_episode is not None:
                    on_episode(index, score, t)
    except KeyboardInterrupt:
        rec.keep_finished()
        raise RecordingInterrupted(rec) from None
    finally:
        held.restore()  # the saliency (and the caller) see the value function that was recorded
        network.train(was_training)
        env.close()
        if twin:
            twin.close()
    return rec


_ONE_ENV = np.array([0])  # record plays its episodes one after another in one env


class _HeldValues:
    """The buffers acting redraws (noisy layers' noise, IQN's acting fractions) as they were when
    the recording started, put back before each recorded forward pass and at the end."""

    def __init__(self, network: torch.nn.Module) -> None:
        self._buffers = [(b, b.clone()) for b in network.buffers()] if getattr(network, "stochastic", False) else []

    @torch.no_grad()
    def restore(self) -> None:
        for buffer, held in self._buffers:
            buffer.copy_(held)


# ----------------------------------------------------------------- saliency
def perturbation_saliency(network: torch.nn.Module, stack: np.ndarray, device: torch.device, *,
                          stride: int = 4, sigma: float = 5.0) -> np.ndarray:
    """Greydanus et al. 2018: blur a Gaussian spot (sigma pixels) at each point of a grid over the
    frames and measure 0.5 * ||Q(s) - Q(s')||^2. Returns (84 // stride, 84 // stride) scores."""
    frames = torch.as_tensor(stack, dtype=torch.float32)
    size = frames.shape[-1]
    blurred = _gaussian_blur(frames, sigma=3.0)
    centres = np.arange(stride // 2, size, stride)
    ys, xs = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    masks = [np.exp(-((ys - cy) ** 2 + (xs - cx) ** 2) / (2 * sigma ** 2)) for cy in centres for cx in centres]
    mask = torch.as_tensor(np.stack(masks), dtype=torch.float32)[:, None]  # (P, 1, H, W)
    perturbed = frames[None] * (1 - mask) + blurred[None] * mask
    with torch.no_grad():
        base = network(torch.as_tensor(stack[None], device=device)).float()
        out = []
        for chunk in torch.split(perturbed.round().clamp(0, 255).to(torch.uint8), 64):
            out.append(network(chunk.to(device)).float())
        q = torch.cat(out)
    scores = 0.5 * ((q - base) ** 2).sum(dim=1)
    return scores.reshape(len(centres), len(centres)).cpu().numpy()


def _gaussian_blur(frames: torch.Tensor, sigma: float) -> torch.Tensor:
    radius = int(3 * sigma)
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    kernel = torch.exp(-x ** 2 / (2 * sigma ** 2))
    kernel = kernel / kernel.sum()
    c = frames.shape[0]
    f = frames[None]
    f = torch.nn.functional.conv2d(torch.nn.functional.pad(f, (radius, radius, 0, 0), mode="replicate"),
                                   kernel.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
    f = torch.nn.functional.conv2d(torch.nn.functional.pad(f, (0, 0, radius, radius), mode="replicate"),
                                   kernel.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)
    return f[0]


# ----------------------------------------------------------------- outputs
def peaks_and_dips(values: np.ndarray, count: int = 3) -> tuple[list[int], list[int]]:
    """The steps of the `count` highest and lowest values, at least len/20 steps apart."""
    gap = max(1, len(values) // 20)

    def pick(order: np.ndarray) -> list[int]:
        chosen: list[int] = []
        for i in order:
            if all(abs(int(i) - j) >= gap for j in chosen):
                chosen.append(int(i))
            if len(chosen) == count:
                break
        return sorted(chosen)

    order = np.argsort(values, kind="stable")
    return pick(order[::-1]), pick(order)


def write_outputs(rec: Recording, policy: Policy, out: Path, *, video: bool = True) -> list[Path]:
    """Every figure, data file and the video of `rec` into `out`; returns the files written."""
    out.mkdir(parents=True, exist_ok=True)
    written = [_steps_csv(rec, out / "steps.csv"), *_extremes(rec, out), *_value_trace(rec, out),
               *_saliency(rec, policy, out), *_tsne(rec, out)]
    if video:
        written.append(_video(rec, out / "episode.mp4"))
    summary = {"game": rec.game, "protocol": rec.protocol, "epsilon": rec.epsilon, "episodes": len(rec.scores),
               "scores": rec.scores, "steps": len(rec.q), "action_names": rec.action_names,
               "weights": {"path": str(policy.source), "frames": policy.frames, "updates": policy.updates}}
    path = out / "inspect.json"
    write_text(path, json.dumps(summary, indent=2) + "\n")
    return written + [path]


def write_partial(rec: Recording, policy: Policy, out: Path, episodes: int) -> list[Path]:
    """After an interrupt: the steps of the episodes that ended, as partial-steps.csv and
    partial-inspect.json (marked partial, so neither is taken for a whole inspection)."""
    out.mkdir(parents=True, exist_ok=True)
    steps = _steps_csv(rec, out / "partial-steps.csv")
    summary = {"partial": True, "game": rec.game, "protocol": rec.protocol, "epsilon": rec.epsilon,
               "episodes_requested": episodes, "episodes": len(rec.scores), "scores": rec.scores,
               "steps": len(rec.q), "action_names": rec.action_names,
               "weights": {"path": str(policy.source), "frames": policy.frames, "updates": policy.updates}}
    path = out / "partial-inspect.json"
    write_text(path, json.dumps(summary, indent=2) + "\n")
    return [steps, path]


def _steps_csv(rec: Recording, path: Path) -> Path:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["episode", "step", "action", "action_name", "reward", "v", *[f"q_{n}" for n in rec.action_names]])
    for e, t, a, r, q in zip(rec.episode, rec.step, rec.action, rec.reward, rec.q):
        writer.writerow([e, t, a, rec.action_names[a], r, f"{q.max():.6g}", *[f"{v:.6g}" for v in q]])
    write_text(path, buffer.getvalue())
    return path


def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=110, layout="constrained")


def _save(fig, path: Path) -> Path:
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    return path


def _q_bars(ax, rec: Recording, q: np.ndarray, action: int) -> None:
    colours = ["tab:orange" if i == action else "tab:blue" for i in range(len(q))]
    ax.barh(range(len(q)), q, color=colours)
    ax.set_yticks(range(len(q)), rec.action_names, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("Q(s, a)  (orange: the action taken)", fontsize=7)
    ax.tick_params(axis="x", labelsize=7)


def _extremes(rec: Recording, out: Path) -> list[Path]:
    name = display_name(rec.game)
    fig = _figure(11, 5)
    rows = fig.subplots(2, 6, gridspec_kw={"width_ratios": [1.6, 1, 1, 1, 1, 1.8]})
    data = {}
    for row, (label, extreme) in zip(rows, (("highest", rec.highest), ("lowest", rec.lowest))):
        row[0].imshow(extreme.screen)
        row[0].set_title(f"{label} max-Q {extreme.value:.3f}\nepisode {extreme.episode + 1}, step {extreme.step}",
                         fontsize=8)
        for i, frame in enumerate(extreme.stack):
            row[1 + i].imshow(frame, cmap="gray", vmin=0, vmax=255)
            row[1 + i].set_title(f"frame t-{len(extreme.stack) - 1 - i}" if i < len(extreme.stack) - 1 else "frame t",
                                 fontsize=7)
        for ax in row[:5]:
            ax.set_xticks([])
            ax.set_yticks([])
        _q_bars(row[5], rec, extreme.q, extreme.action)
        data[label] = {"episode": extreme.episode, "step": extreme.step, "max_q": extreme.value,
                       "q": {n: float(v) for n, v in zip(rec.action_names, extreme.q)},
                       "action": rec.action_names[extreme.action]}
    fig.suptitle(f"{name}: the states the network valued most and least over {len(rec.scores)} episode(s) "
                 f"({rec.protocol} protocol, ε = {rec.epsilon:g})", fontsize=9)
    figure = _save(fig, out / "extremes.png")
    json_path = out / "extremes.json"
    write_text(json_path, json.dumps(data, indent=2) + "\n")
    arrays = out / "extremes.npz"  # the frames themselves, to check or redraw
    atomic_write(arrays, lambda tmp: np.savez_compressed(
        open(tmp, "wb"), highest_stack=rec.highest.stack, highest_screen=rec.highest.screen,
        lowest_stack=rec.lowest.stack, lowest_screen=rec.lowest.screen))
    return [figure, json_path, arrays]


def _value_trace(rec: Recording, out: Path) -> list[Path]:
    first = np.array(rec.episode) == 0
    values = rec.values()[first]
    rewards = np.array(rec.reward)[first]
    peaks, dips = peaks_and_dips(values)
    fig = _figure(11, 5.5)
    grid = fig.add_gridspec(3, 6, height_ratios=[1, 2.2, 1])
    ax = fig.add_subplot(grid[1, :])
    steps = np.arange(len(values))
    ax.plot(steps, values, color="tab:blue", linewidth=1.0)
    for step in np.flatnonzero(rewards):
        ax.axvline(step, color="tab:green" if rewards[step] > 0 else "tab:red", alpha=0.35, linewidth=0.8)
    ax.scatter(peaks, values[peaks], color="tab:orange", zorder=3, label="peaks")
    ax.scatter(dips, values[dips], color="tab:purple", zorder=3, label="dips")
    ax.set_xlabel("agent step of the episode (green/red lines: a reward was received)")
    ax.set_ylabel("V(s) = max_a Q(s, a)")
    ax.legend(fontsize=7)
    for row, chosen, colour in ((0, peaks, "tab:orange"), (2, dips, "tab:purple")):
        for i, step in enumerate(chosen):
            thumb = fig.add_subplot(grid[row, i * 2:(i + 1) * 2] if len(chosen) == 3 else grid[row, i])
            thumb.imshow(rec.first_screens[step])
            thumb.set_title(f"step {step}: V {values[step]:.3f}", fontsize=7, color=colour)
            thumb.set_xticks([])
            thumb.set_yticks([])
    fig.suptitle(f"{display_name(rec.game)}: the value of each state over one episode (score "
                 f"{rec.scores[0]:g}, {rec.protocol} protocol, ε = {rec.epsilon:g}; Nature Fig. 3)", fontsize=9)
    figure = _save(fig, out / "value-trace.png")
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["step", "v", "reward", "marked"])
    for step, (v, r) in enumerate(zip(values, rewards)):
        writer.writerow([step, f"{v:.6g}", r, "peak" if step in peaks else "dip" if step in dips else ""])
    data = out / "value-trace.csv"
    write_text(data, buffer.getvalue())
    return [figure, data]


TSNE_MAX_STATES = 2000  # t-SNE's cost grows faster than the states; more are subsampled evenly


def tsne_map(features: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(indices of the states embedded, their 2-D t-SNE coordinates): scikit-learn's TSNE,
    perplexity 30 (or fewer states' worth), PCA initialisation, on at most TSNE_MAX_STATES states."""
    from sklearn.manifold import TSNE

    chosen = np.unique(np.linspace(0, len(features) - 1, min(len(features), TSNE_MAX_STATES)).astype(int))
    x = features[chosen].astype(np.float32)
    perplexity = float(min(30, max(2, (len(chosen) - 1) // 3)))
    return chosen, TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(x)


def _tsne(rec: Recording, out: Path) -> list[Path]:
    if len(rec.features) < 5:
        return []
    chosen, xy = tsne_map(np.stack(rec.features))
    values = rec.values()[chosen]
    episodes = np.array(rec.episode)[chosen]
    steps = np.array(rec.step)[chosen]
    fig = _figure(9, 7)
    grid = fig.add_gridspec(3, 4, width_ratios=[1, 1, 1, 1], height_ratios=[1, 3, 1])
    ax = fig.add_subplot(grid[1, :])
    points = ax.scatter(xy[:, 0], xy[:, 1], c=values, cmap="viridis", s=6)
    fig.colorbar(points, ax=ax, label="V(s) = max_a Q(s, a)")
    ax.set_xticks([])
    ax.set_yticks([])
    # Thumbnails: states of the first episode (whose screens are kept) at the map's four edges and
    # at its highest and lowest value, linked to their points.
    first = np.flatnonzero(episodes == 0)
    picks = []
    if len(first):
        for order in (xy[first, 0], -xy[first, 0], xy[first, 1], -xy[first, 1], -values[first], values[first]):
            i = int(first[np.argmin(order)])
            if i not in picks:
                picks.append(i)
    for slot, i in enumerate(picks[:8]):
        thumb = fig.add_subplot(grid[0 if slot < 4 else 2, slot % 4])
        thumb.imshow(rec.first_screens[steps[i]])
        thumb.set_title(f"step {steps[i]}: V {values[i]:.3f}", fontsize=7)
        thumb.set_xticks([])
        thumb.set_yticks([])
        ax.scatter(xy[i, 0], xy[i, 1], s=60, facecolors="none", edgecolors="red")
        ax.annotate(str(slot + 1), xy[i], fontsize=8, color="red")
        thumb.set_xlabel(f"({slot + 1})", fontsize=7, color="red")
    fig.suptitle(f"{display_name(rec.game)}: t-SNE map of the last hidden layer (512 units) over "
                 f"{len(chosen):,} visited states, coloured by V (Nature Fig. 4)", fontsize=9)
    figure = _save(fig, out / "tsne.png")
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["episode", "step", "x", "y", "v", "thumbnail"])
    for n, i in enumerate(range(len(chosen))):
        writer.writerow([episodes[i], steps[i], f"{xy[i, 0]:.4f}", f"{xy[i, 1]:.4f}", f"{values[i]:.6g}",
                         picks.index(i) + 1 if i in picks[:8] else ""])
    data = out / "tsne.csv"
    write_text(data, buffer.getvalue())
    return [figure, data]


def _saliency(rec: Recording, policy: Policy, out: Path) -> list[Path]:
    fig = _figure(8, 4.2)
    axes = fig.subplots(1, 2)
    data = {}
    for ax, (label, extreme) in zip(axes, (("highest", rec.highest), ("lowest", rec.lowest))):
        scores = perturbation_saliency(policy.network, extreme.stack, policy.device)
        ax.imshow(extreme.stack[-1], cmap="gray", vmin=0, vmax=255)
        size = extreme.stack.shape[-1]
        ax.imshow(scores, cmap="inferno", alpha=0.55, extent=(0, size, size, 0), interpolation="bilinear")
        ax.set_title(f"{label} max-Q state (episode {extreme.episode + 1}, step {extreme.step})", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
        data[label] = {"episode": extreme.episode, "step": extreme.step, "stride_pixels": size // len(scores),
                       "scores": scores.tolist()}
    fig.suptitle("where the network looks: perturbation saliency on the newest 84x84 frame "
                 "(Greydanus et al. 2018; bright: blurring there changes Q most)", fontsize=8)
    figure = _save(fig, out / "saliency.png")
    path = out / "saliency.json"
    write_text(path, json.dumps(data) + "\n")
    return [figure, path]


def _video(rec: Recording, path: Path) -> Path:
    """The first episode: the screen (scaled 2x) with every action's Q as a bar beside it."""
    import imageio.v2 as imageio

    first = np.array(rec.episode) == 0
    qs = np.stack([q for q, f in zip(rec.q, first) if f])
    actions = np.array(rec.action)[first]
    low, high = float(qs.min()), float(qs.max())
    panel = _bar_panel_background(rec.action_names, low, high)
    span = max(high - low, 1e-6)

    def frames():
        for screen, q, action in zip(rec.first_screens, qs, actions):
            big = np.repeat(np.repeat(screen, 2, axis=0), 2, axis=1)
            canvas = np.full((432, big.shape[1] + panel.shape[1], 3), 255, dtype=np.uint8)
            canvas[:big.shape[0], :big.shape[1]] = big
            canvas[:panel.shape[0], big.shape[1]:] = panel
            for i, value in enumerate(q):
                top = 40 + i * 360 // len(q)
                width = int(8 + (value - low) / span * (panel.shape[1] - 130))
                colour = (255, 140, 0) if i == action else (31, 119, 180)
                canvas[top:top + 12, big.shape[1] + 110:big.shape[1] + 110 + width] = colour
            yield canvas

    partial = path.with_name(f".{path.stem}.partial{path.suffix}")  # ffmpeg picks the format by the suffix
    try:
        with imageio.get_writer(partial, format="FFMPEG", fps=FPS, codec="libx264", quality=7,
                                macro_block_size=2, ffmpeg_log_level="error") as writer:
            for frame in frames():
                writer.append_data(frame)
        os.replace(partial, path)
    except Exception as e:  # ffmpeg's failures come as several types
        partial.unlink(missing_ok=True)
        if isinstance(e, OSError):
            raise
        raise UserError(f"cannot write the video {path} ({type(e).__name__}: {str(e).splitlines()[0]}); "
                        f"--no-video skips it") from None
    return path


def _bar_panel_background(names: list[str], low: float, high: float) -> np.ndarray:
    """The action names beside where the bars go, and the scale, drawn once (432 x 256 pixels)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = _figure(256 / 110, 432 / 110)
    fig.set_layout_engine(None)
    canvas = FigureCanvasAgg(fig)
    fig.text(0.05, 0.97, "Q(s, a), chosen in orange", fontsize=7, va="top")
    for i, name in enumerate(names):
        fig.text(0.03, 1 - (40 + i * 360 // len(names) + 6) / 432, name, fontsize=7, va="center")
    fig.text(0.05, 0.04, f"bars from Q = {low:.3f} (shortest)\nto {high:.3f} (longest) over the episode",
             fontsize=6, va="bottom")
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[:, :, :3].copy()
