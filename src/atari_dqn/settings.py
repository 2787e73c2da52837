"""The settings as people read them: the table of docs/settings.md (`settings_table`) and what
`atari-dqn settings` prints for a preset (`settings_listing`), each setting with its unit."""

from __future__ import annotations

import dataclasses
from typing import Any

from atari_dqn.config import AGENT_SUMMARIES, PRESETS, Config, make_config


def _format(value: Any) -> str:
    """A value as `--set` would take it: 50_000_000, 0.00025, true."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int):
        return f"{value:_}"
    return str(value)


def _allowed(meta: Any) -> str:
    """A setting's allowed values as the docs write them: ' (a / b)' or ' [lo, hi]' ('' if any)."""
    if meta.get("choices"):
        return f" ({' / '.join(meta['choices'])})"
    if meta.get("min") is not None or meta.get("max") is not None:
        lo = "-inf" if meta.get("min") is None else _format(meta["min"])
        hi = "inf" if meta.get("max") is None else _format(meta["max"])
        return f" [{lo}, {hi}]"
    return ""


def settings_table() -> str:
    """Every setting as a markdown table, then what each agent changes (docs/settings.md holds both;
    a test keeps them equal to this)."""
    lines = ["| setting | nature | meaning |", "| --- | --- | --- |"]
    for f in dataclasses.fields(Config):
        meta = f.metadata
        lines.append(f"| `{f.name}` | `{_format(f.default)}` | {meta['help']}{_allowed(meta)} |")
    lines += ["", "## What each agent changes", "",
              "`atari-dqn train --agent NAME` starts from these; `--set` overrides any of them.", "",
              "| agent | settings that differ from nature | what it is |", "| --- | --- | --- |"]
    for name, changes in PRESETS.items():
        listed = ", ".join(f"`{key}={_format(value)}`" for key, value in changes.items()) or "(none)"
        lines.append(f"| `{name}` | {listed} | {AGENT_SUMMARIES[name]} |")
    return "\n".join(lines) + "\n"


UNITS = {"_frames": "frames", "_steps": "agent steps", "_updates": "updates"}


def unit_of(name: str) -> str:
    """The unit a setting's name ends in: frames, agent steps or updates ('' for the rest)."""
    return next((unit for suffix, unit in UNITS.items() if name.endswith(suffix)), "")


def settings_listing(preset: str = "nature") -> str:
    """Every setting of `preset` as plain text: name, value (as --set takes it), unit, meaning."""
    config = make_config(preset)
    rows = []
    for f in dataclasses.fields(Config):
        meta = f.metadata
        allowed = _allowed(meta)
        rows.append((f.name, _format(getattr(config, f.name)), unit_of(f.name), meta["help"] + allowed))
    widths = [max(len(row[i]) for row in rows) for i in range(3)]
    head = f"settings of the {preset} preset (change any with --set KEY=VALUE; docs/settings.md has them all)\n"
    return head + "".join(f"{n:<{widths[0]}}  {v:<{widths[1]}}  {u:<{widths[2]}}  {m}\n" for n, v, u, m in rows)
