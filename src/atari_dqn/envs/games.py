"""Game names: the ROM ids that ale-py ships, MinAtar's five games ('minatar/breakout'), the
built-in toy game, and the spellings users type for them."""

from __future__ import annotations

import difflib
import re
from functools import cache

from ale_py import roms

from atari_dqn.config import MINATAR_CHANNELS, MINATAR_PREFIX, is_minatar
from atari_dqn.errors import UserError

_PREFIX = re.compile(r"^ale/", re.IGNORECASE)
_VERSION = re.compile(r"-v\d+$", re.IGNORECASE)
_VARIANTS = ("noframeskip", "deterministic")
_MINATAR = re.compile(r"^\s*minatar\s*[/:_\- ]?\s*(?P<game>.*?)\s*$", re.IGNORECASE)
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


def minatar_games() -> list[str]:
    """MinAtar's five game ids, e.g. 'minatar/space_invaders'."""
    return [MINATAR_PREFIX + name for name in MINATAR_CHANNELS]


def _normalize_minatar(name: str, typed: str) -> str:
    """The id of MinAtar game `name` ('Breakout-v0', 'space_invaders', ...), typed as `typed`."""
    version = _VERSION.search(name)
    if version and version.group(0).lower() == "-v1":
        raise UserError(f"{typed!r} is MinAtar's minimal action set: give MinAtar/{name[:version.start()]} with "
                        f"--set minatar_minimal_actions=true")
    if version and version.group(0).lower() != "-v0":
        raise UserError(f"{typed!r}: MinAtar's games are -v0 (all 6 actions) or -v1 (the minimal set)")
    key = _key(_VERSION.sub("", name))
    keys = {_key(game): game for game in MINATAR_CHANNELS}
    if key in keys:
        return MINATAR_PREFIX + keys[key]
    closest = [f"MinAtar/{display_name(MINATAR_PREFIX + keys[k]).split('-', 1)[1]}"
               for k in difflib.get_close_matches(key, keys, n=3, cutoff=0.4)]
    hint = f"closest: {', '.join(closest)}" if closest else f"MinAtar has {', '.join(MINATAR_CHANNELS)}"
    raise UserError(f"unknown MinAtar game {typed!r}; {hint} (run 'atari-dqn games' for the full list)")


def normalize_game(name: str) -> str:
    """The game id for any common spelling of a game ('ALE/DemonAttack-v5', 'demonattack',
    'MinAtar/Breakout-v0', 'minatar:breakout', ...): an ALE ROM id or 'minatar/<game>'.

    Raises UserError, with the closest names, for a name that matches none.
    """
    minatar = _MINATAR.match(name)
    if minatar:
        return _normalize_minatar(minatar.group("game"), name)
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
    """The CamelCase name that gymnasium ids and score tables use: 'demon_attack' -> 'DemonAttack';
    'minatar/space_invaders' -> 'MinAtar-SpaceInvaders' (a name for files as well)."""
    if is_minatar(rom_id):
        return "MinAtar-" + rom_id[len(MINATAR_PREFIX):].title().replace("_", "")
    return rom_id.title().replace("_", "")
