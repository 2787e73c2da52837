"""A trained network ready to act (`Policy`), loaded from a model file, a checkpoint folder or a
run directory (`load_policy`), the weights checked against the run they claim to be of."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from atari_dqn import checks
from atari_dqn import config as _config
from atari_dqn.config import Config, is_minatar
from atari_dqn.errors import UserError
from atari_dqn.runs.rundir import CONFIG_FILE, MODEL_FILE


@dataclass
class Policy:
    """A trained Q-network ready to act, with what it is: where its weights came from and how
    long they trained (`frames`, `updates`; None where the file does not record it)."""

    network: torch.nn.Module
    config: Config
    num_actions: int
    source: Path
    frames: int | None
    updates: int | None
    device: torch.device
    note: str | None = None  # why these weights were chosen, when a run directory offered two

    def _checked(self, observations: np.ndarray) -> np.ndarray:
        """A batch of this game's observations (its history and frame shape), as `checks.observations` takes it."""
        return checks.observations(observations, self.config.history_frames,
                                   frame_shape=_config.frame_shape(self.config.game))

    @torch.no_grad()
    def q_values(self, observations: np.ndarray) -> np.ndarray:
        """Q(s, a) for every action: (K, history, 84, 84) uint8 -> (K, num_actions) float32 (a MinAtar
        game's observations: (K, 1, channels, 10, 10) of 0/1, as its env gives them).

        uint8 is the documented type (`history` is the config's history_frames, 4 for every preset);
        a list, or an integer or float array whose values are all whole numbers in [0, 255], is
        converted without loss. Any other batch (one observation without its batch axis, frames
        scaled to [0, 1], another screen size) raises UserError: see `checks.observations`."""
        observations = self._checked(observations)
        return self.network(torch.as_tensor(observations, device=self.device)).float().cpu().numpy()

    @torch.no_grad()
    def features_and_q_values(self, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The last hidden layer (K, H: the config's hidden_units, 512, or 256 for der; a dueling head's
        two streams side by side, twice that) and Q(s, a) (K, num_actions) of a batch of observations
        (taken as `q_values` takes them)."""
        observations = self._checked(observations)
        features, q = self.network.features_and_q(torch.as_tensor(observations, device=self.device))
        return features.float().cpu().numpy(), q.float().cpu().numpy()

    def act(self, observations: np.ndarray, epsilon: float = 0.0, rng: np.random.Generator | None = None
            ) -> np.ndarray:
        """One action per observation (taken as `q_values` takes them): greedy, or epsilon-greedy
        with `rng` (a fresh one if None); `epsilon` is a probability, in [0, 1]."""
        from atari_dqn.learning.agent import epsilon_greedy

        observations = self._checked(observations)
        epsilon, rng = checks.probability(epsilon, "epsilon"), checks.rng(rng)
        return epsilon_greedy(self.network, observations, epsilon, rng or np.random.default_rng(), self.device)


def load_policy(path: str | Path, device: str | torch.device = "auto", *, game: str | None = None) -> Policy:
    """The network of a model file (.safetensors), of one checkpoint folder, or of a run directory
    (its model.safetensors, or its newest checkpoint when that is newer: a resumed run killed
    with -9). Damaged or foreign files raise UserError naming them; nothing in them is run.

    A run directory's weights must be the run's: of the game, agent and action count its config.json
    names. With `game` (any spelling), the weights must be of that game too, wherever they come from:
    the check a lone model file gets, since it has no config.json beside it."""
    from atari_dqn.envs.games import display_name, normalize_game
    from atari_dqn.learning.networks import build_network

    path = checks.path(path, "path")
    wanted = None if game is None else normalize_game(checks.text(game, "game"))
    device = checks.device(device)
    weights = load_weights(path)
    tensors, config, num_actions, source = weights.tensors, weights.config, weights.num_actions, weights.source
    try:  # a model of a game this ale-py does not ship: one line, not a crash
        config = config.replace(game=normalize_game(config.game))
    except UserError as e:
        raise UserError(f"{source}: {e}") from None
    if wanted is not None and config.game != wanted:
        raise UserError(f"{source} holds weights of {display_name(config.game)}, not of {display_name(wanted)}, "
                        f"the game asked for (game={game!r})")
    network = build_network(config, num_actions, device)
    try:
        network.load_state_dict(tensors)
    except (RuntimeError, TypeError, AttributeError, KeyError, ValueError):
        raise UserError(f"{source}: the weights do not fit the {describe_network(config)} its config describes, "
                        f"with {num_actions} actions") from None
    network.eval()
    return Policy(network, config, num_actions, source, weights.frames, weights.updates, device, weights.note)


def describe_network(config: Config) -> str:
    """`Nature Q-network`, `dueling noisy C51 Q-network`, ...: what build_network makes of `config`."""
    kinds = [name for name, on in (("dueling", config.dueling), ("noisy", config.noisy)) if on]
    if config.distribution != "none":
        kinds.append(config.distribution.upper())
    family = "MinAtar" if is_minatar(config.game) else "Nature"
    return f"{' '.join(kinds) or family} Q-network"


@dataclass(frozen=True)
class Weights:
    """A network's weights as a file holds them, with what they are and how long they trained."""

    tensors: dict[str, torch.Tensor]
    config: Config
    num_actions: int
    source: Path  # the model file or checkpoint folder they were read from
    frames: int | None  # None where the file does not record it
    updates: int | None
    note: str | None = None  # why these weights were chosen, when a run directory offered two

    def noted(self, note: str | None) -> Weights:
        return replace(self, note=note)


def load_weights(path: Path) -> Weights:
    """The weights of a model file, a checkpoint folder or a run directory; a run directory's are
    checked against its config.json."""
    from atari_dqn.runs.checkpoint import (
        STATE_FILE,
        complete_checkpoints,
        load_checkpoint,
        load_model,
        load_run_checkpoint,
        model_training,
        verify_checkpoint_dir,
    )

    if path.is_dir() and (path / STATE_FILE).is_file():
        verify_checkpoint_dir(path)
        return _from_checkpoint(load_checkpoint(path / STATE_FILE), path)
    if path.is_dir():
        model, checkpoints = path / MODEL_FILE, complete_checkpoints(path)
        newest = int(checkpoints[-1].name) if checkpoints else None
        if model.exists():
            frames, updates = model_training(model)
            if newest is None or frames is None or frames >= newest:
                return _of_the_run(path, Weights(*load_model(model), model, frames, updates))
            note = (f"the newest checkpoint ({newest:,} frames) is newer than {MODEL_FILE} ({frames:,} frames): "
                    f"the run went on after the model was written, so the checkpoint is evaluated")
        elif checkpoints:
            note = f"no {MODEL_FILE} yet: the newest checkpoint is evaluated"
        else:
            raise UserError(f"{path} holds neither {MODEL_FILE} nor a checkpoint")
        import sys

        state, _, directory = load_run_checkpoint(path, warn=lambda m: print(m, file=sys.stderr))
        return _of_the_run(path, _from_checkpoint(state, directory).noted(note))
    if path.exists():
        return Weights(*load_model(path), path, *model_training(path))
    raise UserError(f"no run directory or model file at {path}")


def _of_the_run(run_dir: Path, loaded: Weights) -> Weights:
    """`loaded` if its weights are of the run in `run_dir`: the game,
    agent and (where config.json records it) action count of the run's config.json. A directory
    without config.json has nothing to check them against; one with a config.json that cannot be
    read is refused, since what is evaluated here is reported as that run's."""
    import json

    from atari_dqn.envs.games import display_name, normalize_game

    weights, num_actions, source = loaded.config, loaded.num_actions, loaded.source
    file = run_dir / CONFIG_FILE
    if not file.exists():
        return loaded
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
        run = _config.config_from_dict(data, older_versions=True)
    except (OSError, ValueError) as e:
        raise UserError(f"{file} is not a readable run config ({type(e).__name__}), so the weights in {source} "
                        f"cannot be checked against the run") from None
    except UserError as e:
        raise UserError(f"{file}: {e}") from None

    def game(name: str) -> str:
        try:
            return normalize_game(name)
        except UserError:
            return name

    recorded = data.get("num_actions") if data.get("format") == _config.RUN_FORMAT else None
    if isinstance(recorded, bool) or not isinstance(recorded, int):
        recorded = None  # config.json of a version before the marker does not record it
    if (game(weights.game), weights.preset) != (game(run.game), run.preset) or recorded not in (None, num_actions):
        actions = f", {recorded} actions" if recorded is not None else ""
        raise UserError(f"{source} is not the run's: its weights are of {display_name(game(weights.game))} "
                        f"({weights.preset} agent, {num_actions} actions), the run's config.json says "
                        f"{display_name(game(run.game))} ({run.preset} agent{actions}); were they copied in "
                        f"from another run?")
    return loaded


def _from_checkpoint(state: dict, directory: Path) -> Weights:
    from atari_dqn.runs.checkpoint import STATE_FILE
    from atari_dqn.runs.state import check_state, state_config

    source = directory / STATE_FILE
    config = state_config(state, source, older_versions=True)
    check_state(state, config, source, weights_only=True)
    return Weights(state["agent"]["online"], config, state["num_actions"], directory,
                   state["counters"]["steps"] * config.action_repeat_frames, state["counters"]["updates"])
