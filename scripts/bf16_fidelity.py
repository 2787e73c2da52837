"""Does bf16 change what a trained agent does? Compare bf16 and fp32 forward passes of one network.

    python scripts/bf16_fidelity.py runs/DemonAttack-2M [--replay-states 10000] [--json out.json]

Reads the run's newest checkpoint: the online and target networks, the 500 held-out states
(random policy, Nature Fig. 2) and the replay memory, from which it samples transitions with a
fixed seed. On every state it runs the same weights in fp32 and under bf16 autocast (the way
`precision=bf16` runs the torso) and reports:

- greedy actions that differ (what acting would do differently), on held-out and replay states;
- the target network's max over next states: how often its argmax differs and by how much the
  maximum moves (what the TD target would see);
- |dQ| against the action gap (best minus second-best fp32 value);
- how much the TD error of the loss moves, against its own size.

It needs no GPU and writes nothing but the optional JSON file.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from atari_dqn.config import config_from_dict
from atari_dqn.learning.networks import QNetwork
from atari_dqn.learning.replay import ReplayMemory
from atari_dqn.runs.checkpoint import load_run_checkpoint


def forward(network: QNetwork, states: np.ndarray, chunk: int = 256) -> np.ndarray:
    with torch.no_grad():
        return torch.cat([network(torch.as_tensor(states[i:i + chunk])).float()
                          for i in range(0, len(states), chunk)]).numpy().astype(np.float64)


def pair(weights: dict[str, torch.Tensor], num_actions: int, history: int) -> tuple[QNetwork, QNetwork]:
    fp32, bf16 = QNetwork(num_actions, history), QNetwork(num_actions, history, bf16=True)
    fp32.load_state_dict(weights)
    bf16.load_state_dict(weights)
    return fp32.eval(), bf16.eval()


def quantiles(x: np.ndarray) -> dict[str, float]:
    return {"min": float(x.min()), "mean": float(x.mean()), "median": float(np.median(x)), "p90": float(np.quantile(x, 0.9)),
            "p99": float(np.quantile(x, 0.99)), "max": float(x.max())}


def compare(q32: np.ndarray, q16: np.ndarray) -> dict[str, object]:
    """Greedy flips, |dQ| and the action gap for one set of states."""
    order = np.sort(q32, axis=1)
    gap = order[:, -1] - order[:, -2]
    dq = np.abs(q16 - q32)
    flips = q16.argmax(axis=1) != q32.argmax(axis=1)
    # Ties in fp32 (gap 0) can flip under any rounding: count how many flips come from them.
    return {
        "states": len(q32),
        "greedy_flip_fraction": float(flips.mean()),
        "flips_with_fp32_tie": int((flips & (gap == 0)).sum()),
        "abs_q_fp32": quantiles(np.abs(q32)),
        "abs_dq": quantiles(dq),
        "action_gap": quantiles(gap),
        "gap_below_max_dq_fraction": float((gap < dq.max(axis=1)).mean()),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--replay-states", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)

    state, replay_file, directory = load_run_checkpoint(args.run)
    config = config_from_dict(state["config"], older_versions=True)
    num_actions = int(state["num_actions"])
    if replay_file is None:
        sys.exit(f"{directory} holds no replay memory")
    memory = ReplayMemory(config.replay_capacity_steps, config.num_envs, history=config.history_frames,
                          gamma=config.gamma, seed=args.seed)
    memory.load(replay_file)
    batch = memory.sample(args.replay_states)
    heldout = state["heldout"].numpy()

    online32, online16 = pair(state["agent"]["online"], num_actions, config.history_frames)
    target32, target16 = pair(state["agent"]["target"], num_actions, config.history_frames)
    report: dict[str, object] = {
        "checkpoint": str(directory),
        "frames": int(state["counters"]["steps"]) * config.action_repeat_frames,
        "torch": torch.__version__,
        "heldout": compare(forward(online32, heldout), forward(online16, heldout)),
        "replay": compare(forward(online32, batch.states), forward(online16, batch.states)),
    }
    t32, t16 = forward(target32, batch.next_states), forward(target16, batch.next_states)
    dmax = np.abs(t16.max(axis=1) - t32.max(axis=1))
    report["target_max"] = {
        "states": len(t32),
        "argmax_flip_fraction": float((t16.argmax(axis=1) != t32.argmax(axis=1)).mean()),
        "abs_max_fp32": quantiles(np.abs(t32.max(axis=1))),
        "abs_dmax": quantiles(dmax),
        "abs_dtarget_gamma_dmax": quantiles(config.gamma * dmax),
    }
    # The TD error the loss sees: all fp32, all bf16, and bf16 only for the online network's pass.
    q32, q16 = forward(online32, batch.states), forward(online16, batch.states)
    rows = np.arange(len(batch.actions))
    y32 = batch.returns + batch.discounts * t32.max(axis=1)
    y16 = batch.returns + batch.discounts * t16.max(axis=1)
    td32 = y32 - q32[rows, batch.actions]
    report["td_error"] = {
        "abs_td_fp32": quantiles(np.abs(td32)),
        "abs_change_all_bf16": quantiles(np.abs((y16 - q16[rows, batch.actions]) - td32)),
        "abs_change_online_pass_bf16_target_fp32": quantiles(np.abs((y32 - q16[rows, batch.actions]) - td32)),
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
