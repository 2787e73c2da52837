"""Tests for atari_dqn.envs.scores: the packaged reference table and comparisons with it."""

import dataclasses

import pytest

from atari_dqn.envs.games import all_games
from atari_dqn.envs.scores import comparison_lines, human_normalized, reference_scores


def test_demon_attack_matches_csv():
    ref = reference_scores("demon_attack")
    assert ref is not None
    assert ref.game == "DemonAttack"
    assert ref.random == 152.1
    assert ref.human == 1971.0
    assert ref.dqn_nature_mean == 9711
    assert ref.dqn_nature_std == 2406
    assert ref.ddqn == 58044.2
    assert ref.rainbow == 111185.2


def test_reference_scores_are_frozen():
    ref = reference_scores("pong")
    assert ref is not None
    with pytest.raises(dataclasses.FrozenInstanceError):
        ref.human = 0.0  # type: ignore[misc]


def test_table_covers_57_shipped_games():
    assert sum(reference_scores(game) is not None for game in all_games()) == 57


def test_unknown_game_is_none():
    assert reference_scores("adventure") is None
    assert reference_scores("not_a_game") is None


def test_blank_cells_are_none():
    berzerk = reference_scores("berzerk")
    assert berzerk is not None
    assert berzerk.dqn_nature_mean is None and berzerk.dqn_nature_std is None
    assert berzerk.ddqn == 1225.4
    jamesbond = reference_scores("jamesbond")
    assert jamesbond is not None
    assert jamesbond.prioritized_ddqn is None and jamesbond.c51 is None and jamesbond.rainbow is None
    assert jamesbond.dueling_ddqn == 1312.5


def test_human_normalized_endpoints():
    for game in ("demon_attack", "pong", "double_dunk", "skiing"):
        ref = reference_scores(game)
        assert ref is not None
        assert human_normalized(ref.human, ref) == pytest.approx(100)
        assert human_normalized(ref.random, ref) == pytest.approx(0)


def test_human_normalized_value():
    ref = reference_scores("demon_attack")
    assert ref is not None
    assert human_normalized(9711, ref) == pytest.approx(100 * (9711 - 152.1) / (1971.0 - 152.1))


def test_comparison_lines_for_known_game():
    text = "\n".join(comparison_lines(5000.0, "demon_attack"))
    assert "DemonAttack" in text
    assert "5000.0" in text
    assert "152.1" in text and "1971" in text
    assert "9711 ± 2406" in text
    assert "266.5%" in text
    assert "57-game no-op baselines" in text


def test_comparison_lines_without_nature_score():
    text = "\n".join(comparison_lines(1000.0, "berzerk"))
    assert "not reported" in text
    assert "%" in text


def test_comparison_lines_for_unknown_game():
    lines = comparison_lines(10.0, "adventure")
    assert len(lines) == 1
    assert "no reference scores" in lines[0] and "adventure" in lines[0]


def test_atari100k_table_against_the_published_der_by_hand():
    from atari_dqn.envs.scores import atari100k_reference, atari100k_table

    pong = atari100k_reference("pong")
    assert (pong.random, pong.human, pong.der, pong.der_runs) == (-20.7, 14.6, -19.3, 5)
    table = atari100k_table({"pong": [-21.0, -19.0], "krull": [2665.5]})
    rows = table.splitlines()
    # krull: ours is the human score (1.000); DER (2851.5 - 1598) / (2665.5 - 1598) = 1.174
    assert rows[2] == "| Krull | 1598 | 2665.5 | 2851.5 | 2665.5 (1) | 1.174 | 1.000 |"
    # pong: ours the mean -20 of two runs: (−20 + 20.7) / 35.3 = 0.020; DER 1.4 / 35.3 = 0.040
    assert rows[3] == "| Pong | -20.7 | 14.6 | -19.3 | -20.0 (2) | 0.040 | 0.020 |"
    assert rows[4].startswith("| **mean** over these 2 games |") and rows[4].endswith("| 0.607 | 0.510 |")
    assert rows[5].endswith("| 0.607 | 0.510 |")  # two games: the median is their mean
    # a third game, boxing, ours (6.1 - 0.1) / 12 = 0.500, DER 0.1 / 12 = 0.008: now the median is
    # the middle game's (ours 0.500, DER pong's 0.040), the mean (1.174 + 0.040 + 0.008) / 3 = 0.407
    rows = atari100k_table({"pong": [-21.0, -19.0], "krull": [2665.5], "boxing": [6.1]}).splitlines()
    assert rows[2] == "| Boxing | 0.1 | 12.1 | 0.2 | 6.1 (1) | 0.008 | 0.500 |"
    assert rows[5].endswith("| 0.407 | 0.507 |") and rows[6].endswith("| 0.040 | 0.500 |")
    with pytest.raises(ValueError, match="not one of the 26"):
        atari100k_table({"adventure": [0.0]})
