"""Every agent's `atari-dqn bench` figures in one sitting, as the README's markdown table.

    python scripts/bench_table.py [--seconds 3] [--device cpu] [--json all.json]

Runs `run_bench` for each agent one after another in this process (nothing else should run:
two torch processes on two cores slow each other down), then prints one table row per agent.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from atari_dqn.config import PRESETS
from atari_dqn.runs.bench import run_bench

COLUMNS = ("updates/s", "train agent steps/s", "train frames/s", "loop efficiency (serial / overlapped)",
           "replay bytes per transition", "minibatch sample µs", "act µs")


def row(agent: str, r: dict) -> str:
    cells = [f"{r['updates_per_s']:.1f}", f"{r['train_steps_per_s']:.1f}", f"{r['train_frames_per_s']:.0f}",
             f"{r['loop_efficiency']:.2f} / {r['loop_efficiency_overlap']:.2f}",
             f"{r['replay_bytes_per_transition']:,.1f}", f"{r['replay_sample_us']:.0f}",
             f"{r['act_us']:,.0f}" + ("" if r["num_envs"] == 4 else f" ({r['num_envs']} env{'s' * (r['num_envs'] > 1)})")]
    return f"| `{agent}` | " + " | ".join(cells) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--game", default="demon_attack")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    reports = {}
    for agent in [name for name in PRESETS if name != "report"]:
        reports[agent] = run_bench(args.game, device=torch.device(args.device), seconds=args.seconds, preset=agent)
        print(f"{agent}: {reports[agent]['updates_per_s']:.1f} updates/s", flush=True)
    print("| agent | " + " | ".join(COLUMNS) + " |")
    print("| --- |" + " --- |" * len(COLUMNS))
    for agent, report in reports.items():
        print(row(agent, report))
    if args.json:
        args.json.write_text(json.dumps(reports, indent=1) + "\n")


if __name__ == "__main__":
    main()
