"""`--set key=value`: each value parsed to its setting's type (counts as `50M`, `1.5m`, `10k`, `1e6`),
unknown keys and bad values refused in one line naming the setting."""

from __future__ import annotations

import dataclasses
import decimal
import re
from typing import Any

from atari_dqn.config import FIELDS, unknown_key_error
from atari_dqn.errors import UserError

_SUFFIXES = {"": 1, "k": 10**3, "m": 10**6, "g": 10**9, "b": 10**9}
MAX_COUNT = 10**18  # parse_count refuses anything larger: no setting counts that far


def parse_count(text: str) -> int:
    """Parse a count such as `50M`, `1.5m`, `10k`, `1_000_000` or `1e6` into an int."""
    s = text.strip().lower().replace("_", "").replace(",", "")
    m = re.fullmatch(r"([+-]?[0-9]*\.?[0-9]+(?:e[0-9]{1,3})?)([kmgb]?)", s)
    if not m:
        raise ValueError(f"not a count: {text!r}")
    value = decimal.Decimal(m.group(1)) * _SUFFIXES[m.group(2)]
    if abs(value) > MAX_COUNT:
        raise ValueError(f"too large: {text!r} (at most 1e18)")
    if value != value.to_integral_value():
        raise ValueError(f"not a whole number: {text!r}")
    return int(value)


def _parse_value(f: dataclasses.Field, text: str) -> Any:
    kind = f.type if isinstance(f.type, str) else f.type.__name__
    try:
        if kind == "bool":
            low = text.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if kind == "int":
            return parse_count(text)
        if kind == "float":
            return float(text)
        return text.strip()
    except ValueError as e:
        what = "is too large" if str(e).startswith("too large") else \
            f"is not {dict(int='a whole number', float='a number', bool='true or false').get(kind, 'a valid ' + kind)}"
        raise UserError(f"--set {f.name}: {text!r} {what}") from None


# Settings that have a command-line flag of their own; `--set` refuses them so two sources never disagree.
FLAG_KEYS = {"preset": "--preset", "game": "--game", "seed": "--seed"}


def parse_overrides(pairs: list[str]) -> dict[str, Any]:
    """Turn `["batch_size=64", ...]` into typed values; unknown keys and bad values raise UserError."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip()
        if not sep:
            raise UserError(f"--set expects key=value, got {pair!r}")
        if key not in FIELDS:
            raise unknown_key_error(key)
        if key in FLAG_KEYS:
            raise UserError(f"--set {key}: use {FLAG_KEYS[key]} instead")
        out[key] = _parse_value(FIELDS[key], text)
    return out
