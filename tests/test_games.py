"""Tests for atari_dqn.envs.games: ROM ids, spellings, display names."""

import csv
from importlib import resources

import pytest

from atari_dqn.envs.games import all_games, display_name, normalize_game
from atari_dqn.errors import UserError


def _csv_games() -> list[str]:
    path = resources.files("atari_dqn").joinpath("data", "atari_scores.csv")
    with path.open(encoding="utf-8", newline="") as file:
        return [row["game"] for row in csv.DictReader(file)]


def test_all_games_is_sorted_snake_case_and_copied():
    games = all_games()
    assert games == sorted(games)
    assert {"demon_attack", "pong", "ms_pacman", "breakout"} <= set(games)
    assert all(game == game.lower() and " " not in game for game in games)
    games.clear()
    assert all_games(), "mutating the returned list must not change the cache"


@pytest.mark.parametrize(
    "spelling",
    [
        "DemonAttack",
        "demon_attack",
        "demonattack",
        "DEMON-ATTACK",
        "ALE/DemonAttack-v5",
        "DemonAttackNoFrameskip-v4",
        "DemonAttack-v4",
        "DemonAttackDeterministic-v4",
        "  demon attack  ",
    ],
)
def test_spellings_normalize(spelling):
    assert normalize_game(spelling) == "demon_attack"


@pytest.mark.parametrize(
    ("spelling", "rom_id"),
    [("Pong", "pong"), ("MsPacman", "ms_pacman"), ("UpNDown", "up_n_down"), ("ALE/Breakout-v5", "breakout")],
)
def test_other_games_normalize(spelling, rom_id):
    assert normalize_game(spelling) == rom_id


def test_unknown_game_names_closest_on_one_line():
    with pytest.raises(UserError) as caught:
        normalize_game("demon_atack")
    message = str(caught.value)
    assert "\n" not in message
    assert message.startswith("unknown game 'demon_atack'; closest: demon_attack")
    assert "atari-dqn games" in message


@pytest.mark.parametrize("typed, suggested", [
    ("DemonAtack", "DemonAttack"),
    ("demon_atack", "demon_attack"),
    ("demonatack", "demon_attack"),
    ("ALE/DemonAtack-v5", "ALE/DemonAttack-v5"),
    ("ale/demon_atack-v5", "ale/demon_attack-v5"),
    ("DemonAtackNoFrameskip-v4", "DemonAttackNoFrameskip-v4"),
    ("SpaceInvadrs", "SpaceInvaders"),
])
def test_the_suggestion_is_spelt_the_way_the_user_spelt_the_name(typed, suggested):
    assert _closest(typed)[0] == suggested
    assert normalize_game(suggested) == normalize_game(suggested.lower())  # and it is accepted


def _closest(name: str) -> list[str]:
    with pytest.raises(UserError) as caught:
        normalize_game(name)
    return str(caught.value).split("closest: ")[1].split(" (run")[0].split(", ")


def test_unknown_game_offers_up_to_three_closest():
    assert _closest("pitfal") == ["pitfall", "pitfall2"]
    assert sorted(_closest("videoc")) == ["video_checkers", "video_chess", "video_cube"]


@pytest.mark.parametrize("name", ["", "   ", "zzzzqqqq", "line\nbreak"])
def test_unknowable_names_raise_one_line(name):
    with pytest.raises(UserError) as caught:
        normalize_game(name)
    message = str(caught.value)
    assert "\n" not in message
    assert "atari-dqn games" in message


def test_no_close_match_says_so():
    with pytest.raises(UserError, match="no close match"):
        normalize_game("zzzzqqqq")


@pytest.mark.parametrize(
    ("rom_id", "name"),
    [
        ("demon_attack", "DemonAttack"),
        ("pong", "Pong"),
        ("ms_pacman", "MsPacman"),
        ("kung_fu_master", "KungFuMaster"),
        ("montezuma_revenge", "MontezumaRevenge"),
        ("up_n_down", "UpNDown"),
    ],
)
def test_display_name(rom_id, name):
    assert display_name(rom_id) == name


def test_every_csv_game_is_shipped_and_round_trips():
    games = _csv_games()
    assert len(games) == 57
    shipped = set(all_games())
    for name in games:
        rom_id = normalize_game(name)
        assert rom_id in shipped
        assert display_name(rom_id) == name
