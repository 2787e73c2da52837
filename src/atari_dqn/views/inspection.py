"""Inside the network: what it valued, where, and why, over evaluation episodes.

`atari-dqn inspect RUN` plays the evaluation episodes `eval` plays (the run's protocol and epsilon;
for the same --seed, the actions `eval` chooses), recording at every agent step the Q of every
action, the action taken, the reward and the screen (`views.recording`), and writes into
RUN/inspect (or --out), from this module:
- `steps.csv`: one row per agent step of every episode (episode, step, action, reward, V, each Q);
- `extremes.png` / `extremes.json`: the steps with the highest and the lowest max-Q, each with
  the full-colour screen, the four 84x84 frames the network saw and every action's Q by name
  (the report's two frames); `extremes.npz` holds those frames and screens;
- `value-trace.png` / `value-trace.csv`: V(s) = max_a Q(s, a) at every step of the first
  episode, with the screens at its three highest peaks and three deepest dips and the rewards
  marked on the time axis (Nature Figure 3);
- `tsne.png` / `tsne.csv`: a t-SNE map of the last hidden layer (what the output layer reads: the
  config's hidden_units, 512, 256 for `der`; a dueling head's two streams side by side, twice
  that) over the visited states, coloured by V, with screens of a few of them (Nature Figure 4);
- `saliency.png` / `saliency.json`: perturbation saliency (Greydanus et al. 2018) of the two
  extreme states: how much blurring each spot of the newest frame changes the Q values;
- `episode.mp4`: the first episode at the game's speed (15 agent steps a second), each action's
  Q drawn as a bar beside the screen and the chosen action marked.

On MinAtar's games (10x10 states of C boolean channels, no screen of their own) the same files
are written, with the state drawn in colour (`envs.minatar.render`: one colour per channel, 160x160)
as the screen of the value trace's and the t-SNE map's thumbnails and of the video:
- `extremes.png` shows, beside that screen, the C channels the network saw, each a 10x10 image in
  its screen colour titled by the channel's name (`extremes.npz`: the (1, C, 10, 10) states);
- `saliency.png` / `saliency.json` are occlusion saliency (`views.saliency.occlusion_saliency`):
  how much clearing every channel of each cell changes the Q values, a 10x10 grid over the screen;
- `episode.mp4` plays at 10 agent steps a second (a MinAtar step is one game step; at 10 a
  second the ball, cars and fish can be followed by eye).

Each episode is printed as it ends. Ctrl-C keeps the episodes that had ended: their steps go to
`partial-steps.csv` and `partial-inspect.json` (the figures need every episode).
"""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from atari_dqn.config import is_minatar
from atari_dqn.envs.games import display_name
from atari_dqn.envs.minatar import CELL_PIXELS, PALETTE, channel_names, render
from atari_dqn.errors import UserError
from atari_dqn.files import atomic_write, write_text
from atari_dqn.runs.policy import Policy
from atari_dqn.runs.rundir import INSPECT_FILE, PARTIAL_PREFIX
from atari_dqn.views.recording import Extreme, Recording, RecordingInterrupted, record
from atari_dqn.views.saliency import perturbation_saliency

__all__ = ["RecordingInterrupted", "peaks_and_dips", "record", "tsne_map", "write_outputs", "write_partial"]

FPS = 15  # 60 emulator frames a second, 4 frames an agent step
MINATAR_FPS = 10  # a MinAtar agent step is one game step: 10 a second is slow enough to follow


def video_fps(game: str) -> int:
    """Agent steps a second in `game`'s video: the game's speed on Atari, MINATAR_FPS on MinAtar."""
    return MINATAR_FPS if is_minatar(game) else FPS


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
    path = out / INSPECT_FILE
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
    path = out / (PARTIAL_PREFIX + INSPECT_FILE)
    write_text(path, json.dumps(summary, indent=2) + "\n")
    return [steps, path]


def _write_csv(path: Path, header: list[str], rows: Iterable[list]) -> Path:
    """`header` and `rows` as CSV ("\\n" line ends) into `path`, written whole (write_text)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    write_text(path, buffer.getvalue())
    return path


def _steps_csv(rec: Recording, path: Path) -> Path:
    return _write_csv(path, ["episode", "step", "action", "action_name", "reward", "v",
                             *[f"q_{n}" for n in rec.action_names]],
                      ([e, t, a, rec.action_names[a], r, f"{q.max():.6g}", *[f"{v:.6g}" for v in q]]
                       for e, t, a, r, q in zip(rec.episode, rec.step, rec.action, rec.reward, rec.q)))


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
    draw = _minatar_extreme_rows if is_minatar(rec.game) else _atari_extreme_rows
    fig = draw(rec)
    data = {}
    for label, extreme in (("highest", rec.highest), ("lowest", rec.lowest)):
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


def _extreme_title(label: str, extreme: Extreme) -> str:
    return f"{label} max-Q {extreme.value:.3f}\nepisode {extreme.episode + 1}, step {extreme.step}"


def _no_ticks(ax) -> None:
    ax.set_xticks([])
    ax.set_yticks([])


def _atari_extreme_rows(rec: Recording):
    """The extremes figure on Atari: a row per extreme, its screen, the frames the network saw
    (its history of 84x84 grey frames) and every action's Q."""
    fig = _figure(11, 5)
    rows = fig.subplots(2, 6, gridspec_kw={"width_ratios": [1.6, 1, 1, 1, 1, 1.8]})
    for row, (label, extreme) in zip(rows, (("highest", rec.highest), ("lowest", rec.lowest))):
        row[0].imshow(extreme.screen)
        row[0].set_title(_extreme_title(label, extreme), fontsize=8)
        for i, frame in enumerate(extreme.stack):
            row[1 + i].imshow(frame, cmap="gray", vmin=0, vmax=255)
            row[1 + i].set_title(f"frame t-{len(extreme.stack) - 1 - i}" if i < len(extreme.stack) - 1 else "frame t",
                                 fontsize=7)
        for ax in row[:5]:
            _no_ticks(ax)
        _q_bars(row[5], rec, extreme.q, extreme.action)
    return fig


def _minatar_extreme_rows(rec: Recording):
    """The extremes figure on MinAtar: a row per extreme, its rendered screen, the C channels the
    network saw (each 10x10, in its screen colour, titled by its name; in two rows) and every
    action's Q."""
    from matplotlib.colors import ListedColormap

    names = channel_names(rec.game)
    columns = (len(names) + 1) // 2
    fig = _figure(7.6 + 0.8 * columns, 5.6)
    grid = fig.add_gridspec(2, 3, width_ratios=[1.6, 0.55 * columns, 1.8])
    for r, (label, extreme) in enumerate((("highest", rec.highest), ("lowest", rec.lowest))):
        screen = fig.add_subplot(grid[r, 0])
        screen.imshow(extreme.screen)
        screen.set_title(_extreme_title(label, extreme), fontsize=8)
        _no_ticks(screen)
        cells = grid[r, 1].subgridspec(2, columns)
        for c, (channel, name) in enumerate(zip(extreme.stack[-1], names)):
            ax = fig.add_subplot(cells[c // columns, c % columns])
            ax.imshow(channel, cmap=ListedColormap([(0, 0, 0), PALETTE[c] / 255]), vmin=0, vmax=1,
                      interpolation="nearest")
            ax.set_title(name, fontsize=6)
            _no_ticks(ax)
        _q_bars(fig.add_subplot(grid[r, 2]), rec, extreme.q, extreme.action)
    return fig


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
    data = _write_csv(out / "value-trace.csv", ["step", "v", "reward", "marked"],
                      ([step, f"{v:.6g}", r, "peak" if step in peaks else "dip" if step in dips else ""]
                       for step, (v, r) in enumerate(zip(values, rewards))))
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
    fig.suptitle(f"{display_name(rec.game)}: t-SNE map of the last hidden layer ({len(rec.features[0])} units) over "
                 f"{len(chosen):,} visited states, coloured by V (Nature Fig. 4)", fontsize=9)
    figure = _save(fig, out / "tsne.png")
    data = _write_csv(out / "tsne.csv", ["episode", "step", "x", "y", "v", "thumbnail"],
                      ([episodes[i], steps[i], f"{xy[i, 0]:.4f}", f"{xy[i, 1]:.4f}", f"{values[i]:.6g}",
                        picks.index(i) + 1 if i in picks[:8] else ""] for i in range(len(chosen))))
    return [figure, data]


def _saliency(rec: Recording, policy: Policy, out: Path) -> list[Path]:
    """The saliency of the two extreme states, over the newest 84x84 frame (Atari: blurred spots)
    or over the rendered screen (MinAtar: occluded cells, `perturbation_saliency` picks by the stack)."""
    minatar = is_minatar(rec.game)
    fig = _figure(9.5, 4.4) if minatar else _figure(8, 4.2)  # MinAtar's: room for the colour bars
    axes = fig.subplots(1, 2)
    data = {}
    for ax, (label, extreme) in zip(axes, (("highest", rec.highest), ("lowest", rec.lowest))):
        scores = perturbation_saliency(policy.network, extreme.stack, policy.device)
        if minatar:
            _occlusion_panel(fig, ax, extreme.stack[-1], scores)
            entry = {"method": "occlusion", "scores": scores.tolist()}  # scores[i][j]: cell (row i, column j)
        else:
            ax.imshow(extreme.stack[-1], cmap="gray", vmin=0, vmax=255)
            size = extreme.stack.shape[-1]
            ax.imshow(scores, cmap="inferno", alpha=0.55, extent=(0, size, size, 0), interpolation="bilinear")
            entry = {"stride_pixels": size // len(scores), "scores": scores.tolist()}
        ax.set_title(f"{label} max-Q state (episode {extreme.episode + 1}, step {extreme.step})", fontsize=8)
        _no_ticks(ax)
        data[label] = {"episode": extreme.episode, "step": extreme.step, **entry}
    if minatar:
        fig.suptitle("where the network looks: occlusion saliency over the 10x10 grid (every channel of a cell "
                     "set to 0; bright ground: clearing that cell changes Q most;\nthe square inside a cell: "
                     "what it holds, in the screen's colours; an empty cell scores 0)", fontsize=8)
    else:
        fig.suptitle("where the network looks: perturbation saliency on the newest 84x84 frame "
                     "(Greydanus et al. 2018; bright: blurring there changes Q most)", fontsize=8)
    figure = _save(fig, out / "saliency.png")
    path = out / "saliency.json"
    write_text(path, json.dumps(data) + "\n")
    return [figure, path]


def _occlusion_panel(fig, ax, state: np.ndarray, scores: np.ndarray) -> None:
    """MinAtar's saliency over its screen: each cell's score as its ground (inferno, with a colour
    bar), and what the cell holds as a square in its middle, coloured as `render` colours it (the
    screen's own colours laid over the heat map would mix with it)."""
    height, width = scores.shape
    heat = ax.imshow(scores, cmap="inferno", vmin=0, extent=(0, width, height, 0), interpolation="nearest")
    cell = CELL_PIXELS
    inner = np.zeros((cell, cell), dtype=np.uint8)
    inner[cell // 4:cell - cell // 4, cell // 4:cell - cell // 4] = 255
    alpha = np.kron(state.any(axis=0).astype(np.uint8), inner)
    objects = np.dstack([render(state, cell), alpha])
    ax.imshow(objects, extent=(0, width, height, 0), interpolation="nearest")
    fig.colorbar(heat, ax=ax, shrink=0.8).set_label("0.5 ||Q(s) - Q(s')||²", fontsize=7)


def _video(rec: Recording, path: Path) -> Path:
    """The first episode: the screen (scaled 2x) with every action's Q as a bar beside it, at
    `video_fps` agent steps a second."""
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
        with imageio.get_writer(partial, format="FFMPEG", fps=video_fps(rec.game), codec="libx264", quality=7,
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
