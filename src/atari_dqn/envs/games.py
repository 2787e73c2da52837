"""Atari game names: the ROM ids that ale-py ships, and the spellings users type for them."""

from __future__ import annotations

import difflib
import re
from functools import cache

from ale_py import roms

from atari_dqn.errors import UserError

_PREFIX = re.compile(r"^ale/", re.IGNORECASE)
_VERSION = re.compile(r"-v\d+$", re.IGNORECASE)
_VARIANTS = ("noframeskip", "deterministic")
TOY_GAME = "catch"  # the built-in pixel game of toy.py, for tests and quick checks


def _key(name: str) -> str:
    """Lowercase `name` and drop everything that is not a letter or a digit."""
    return re.sub(r"[^a-z0-9]", "", name.lower())


@cache
def _rom_ids() -> tuple[str, ...]:
    return tuple(sorted(roms.get_all_rom_ids()))


@cache
def _ids_by_key() -> dict[str, str]:
    return {_key(rom_id): rom_id for rom_id in _rom_ids()}


def all_games() -> list[str]:
    """The sorted snake_case ROM ids of the installed ale-py, e.g. 'demon_attack'."""
    return list(_rom_ids())


def normalize_game(name: str) -> str:
    """The ROM id for any common spelling of a game ('ALE/DemonAttack-v5', 'demonattack', ...).

    Raises UserError, with the closest ROM ids, for a name that matches none.
    """
    key = _key(_VERSION.sub("", _PREFIX.sub("", name.strip())))
    for variant in _VARIANTS:
        key = key.removesuffix(variant)
    if key == TOY_GAME:
        return TOY_GAME
    ids_by_key = _ids_by_key()
    if key in ids_by_key:
        return ids_by_key[key]
    closest = [_respell(name, ids_by_key[k]) for k in difflib.get_close_matches(key, ids_by_key, n=3)]
    hint = f"closest: {', '.join(closest)}" if closest else "no close match"
    raise UserError(f"unknown game {name!r}; {hint} (run 'atari-dqn games' for the full list)")


def _respell(typed: str, rom_id: str) -> str:
    """`rom_id` spelt the way the user spelt `typed`: 'DemonAtack' -> 'DemonAttack',
    'demon_atack' and 'demonatack' -> 'demon_attack', 'ALE/DemonAtack-v5' ->
    'ALE/DemonAttack-v5', 'DemonAtackNoFrameskip-v4' -> 'DemonAttackNoFrameskip-v4'."""
    text = typed.strip()
    prefix = text[:4] if _PREFIX.match(text) else ""
    core = text[len(prefix):]
    version = _VERSION.search(core)
    suffix = version.group(0) if version else ""
    core = core[:len(core) - len(suffix)]
    for variant in _VARIANTS:
        if core.lower().endswith(variant):
            suffix = core[len(core) - len(variant):] + suffix
            core = core[:len(core) - len(variant)]
            break
    name = display_name(rom_id) if any(c.isupper() for c in core) else rom_id
    return f"{prefix}{name}{suffix}"


def display_name(rom_id: str) -> str:
    """The CamelCase name that gymnasium ids and score tables use: 'demon_attack' -> 'DemonAttack'."""
    return rom_id.title().replace("_", "")
