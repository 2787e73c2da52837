"""Tests for atari_dqn.learning.schedules: the linear (Nature) and exponential (report) epsilon decays, in agent steps."""

import math

import pytest

from atari_dqn.config import FIELDS, make_config
from atari_dqn.learning.schedules import SCHEDULES, epsilon_at, exponential_epsilon, linear_epsilon, training_epsilon

START, END, DECAY = 1.0, 0.1, 1_000_000
GRID = list(range(0, 2 * DECAY + 1, DECAY // 40))


# --- linear -----------------------------------------------------------------------------------------

def test_linear_starts_at_start():
    assert linear_epsilon(0, START, END, DECAY) == START
    assert linear_epsilon(0, 0.7, 0.2, 10) == 0.7


def test_linear_reaches_end_at_decay_steps_and_stays():
    for steps in (DECAY, DECAY + 1, 2 * DECAY, 50_000_000):
        assert linear_epsilon(steps, START, END, DECAY) == pytest.approx(END, abs=1e-12)
    assert linear_epsilon(DECAY, 1.0, 0.0, DECAY) == 0.0


def test_linear_midpoint_is_exact():
    assert linear_epsilon(DECAY // 2, START, END, DECAY) == pytest.approx(0.55, abs=1e-12)
    assert linear_epsilon(500, 1.0, 0.0, 1000) == 0.5
    assert linear_epsilon(250, 1.0, 0.0, 1000) == 0.75


def test_linear_is_linear_in_between():
    for steps in (1, 123_456, 700_000, 999_999):
        expected = START + (END - START) * steps / DECAY
        assert linear_epsilon(steps, START, END, DECAY) == pytest.approx(expected, abs=1e-12)


def test_linear_is_monotone():
    values = [linear_epsilon(f, START, END, DECAY) for f in GRID]
    assert all(a >= b for a, b in zip(values, values[1:]))
    decaying = [linear_epsilon(f, START, END, DECAY) for f in GRID if f <= DECAY]
    assert all(a > b for a, b in zip(decaying, decaying[1:])), "strictly decreasing during the decay"
    assert all(END - 1e-12 <= v <= START for v in values)


# --- exponential ------------------------------------------------------------------------------------

def test_exponential_starts_at_start():
    assert exponential_epsilon(0, START, END, DECAY) == START
    assert exponential_epsilon(0, 0.7, 0.2, 10) == 0.7


def test_exponential_reaches_end_exactly_and_stays():
    for steps in (DECAY, DECAY + 1, 2 * DECAY, 50_000_000):
        assert exponential_epsilon(steps, START, END, DECAY) == END
    assert exponential_epsilon(10, 0.7, 0.2, 10) == 0.2


def test_exponential_is_geometric():
    # log(epsilon) is linear in the frame count ...
    for steps in (1, 250_000, 500_000, 750_000, 999_999):
        expected = math.log(START) + (math.log(END) - math.log(START)) * steps / DECAY
        assert math.log(exponential_epsilon(steps, START, END, DECAY)) == pytest.approx(expected, abs=1e-12)
    # ... so the midpoint is the geometric mean, and equal steps multiply by the same ratio
    assert exponential_epsilon(DECAY // 2, START, END, DECAY) == pytest.approx(math.sqrt(START * END), rel=1e-12)
    step = DECAY // 10
    ratios = [exponential_epsilon(f + step, START, END, DECAY) / exponential_epsilon(f, START, END, DECAY)
              for f in range(0, DECAY - step + 1, step)]
    assert ratios == pytest.approx([(END / START) ** 0.1] * len(ratios), rel=1e-9)


def test_exponential_differs_from_linear():
    middle = exponential_epsilon(DECAY // 2, START, END, DECAY)
    assert middle == pytest.approx(0.31622776601683794, rel=1e-12)
    assert middle < linear_epsilon(DECAY // 2, START, END, DECAY)


def test_exponential_is_monotone():
    values = [exponential_epsilon(f, START, END, DECAY) for f in GRID]
    assert all(a >= b for a, b in zip(values, values[1:]))
    decaying = [exponential_epsilon(f, START, END, DECAY) for f in GRID if f <= DECAY]
    assert all(a > b for a, b in zip(decaying, decaying[1:]))
    assert all(END <= v <= START for v in values)


@pytest.mark.parametrize("start, end", [(1.0, 0.0), (0.0, 0.5), (0.0, 0.0)])
def test_exponential_with_a_zero_falls_back_to_linear(start, end):
    for steps in (0, 1, 250_000, 500_000, 999_999, DECAY, 3 * DECAY):
        value = exponential_epsilon(steps, start, end, DECAY)
        assert math.isfinite(value)
        assert value == pytest.approx(linear_epsilon(steps, start, end, DECAY), abs=1e-12)
    assert exponential_epsilon(DECAY // 2, 1.0, 0.0, DECAY) == pytest.approx(0.5)


def test_exponential_constant_when_start_equals_end():
    for steps in (0, 1, DECAY // 2, DECAY, 2 * DECAY):
        assert exponential_epsilon(steps, 0.3, 0.3, DECAY) == pytest.approx(0.3, abs=1e-15)


# --- dispatch -----------------------------------------------------------------------------------------

def test_schedules_match_the_config_choices():
    assert set(SCHEDULES) == set(FIELDS["epsilon_schedule"].metadata["choices"])


def test_epsilon_at_names_pick_different_curves():
    assert epsilon_at(DECAY // 2, "linear", START, END, DECAY) == pytest.approx(0.55)
    assert epsilon_at(DECAY // 2, "exponential", START, END, DECAY) == pytest.approx(math.sqrt(0.1))


def test_epsilon_at_unknown_schedule_raises():
    with pytest.raises((KeyError, ValueError)):
        epsilon_at(0, "cubic", START, END, DECAY)


# --- the behaviour policy of a training run ------------------------------------------------------------

def test_nature_epsilon_is_1_during_the_replay_start_then_linear_over_1m_agent_steps():
    """DeepMind's code: 1.0 while the random policy fills the memory (50,000 agent steps), then
    1.0 -> 0.1 over 1,000,000 agent steps counted from there (4M frames), then 0.1."""
    c = make_config("nature")
    assert training_epsilon(c, 0) == 1.0
    assert training_epsilon(c, 49_999) == 1.0
    assert training_epsilon(c, 50_000) == 1.0
    assert training_epsilon(c, 50_000 + 500_000) == pytest.approx(0.55, abs=1e-12)
    assert training_epsilon(c, 50_000 + 250_000) == pytest.approx(0.775, abs=1e-12)
    assert training_epsilon(c, 1_049_999) > 0.1
    assert training_epsilon(c, 1_050_000) == pytest.approx(0.1, abs=1e-12)
    assert training_epsilon(c, 50_000_000) == pytest.approx(0.1, abs=1e-12)
    # At 1M emulator frames (250,000 agent steps) epsilon is still 0.82; it reaches 0.1 at 4.2M frames.
    assert training_epsilon(c, 1_000_000 // 4) == pytest.approx(1.0 - 0.9 * 200_000 / 1_000_000)


def test_the_decay_counts_from_the_replay_start_whatever_its_length():
    c = make_config("nature", {"replay_start_steps": 200_000, "epsilon_decay_after_replay_start_steps": 100_000})
    assert training_epsilon(c, 199_999) == 1.0
    assert training_epsilon(c, 250_000) == pytest.approx(0.55)
    assert training_epsilon(c, 300_000) == pytest.approx(0.1)


def test_epsilon_start_applies_from_the_replay_start_not_before():
    c = make_config("nature", {"epsilon_start": 0.5, "epsilon_end": 0.5})
    assert training_epsilon(c, 10) == 1.0  # the uniform random policy fills the memory
    assert training_epsilon(c, 50_000) == 0.5


def test_report_epsilon_decays_geometrically_over_the_same_span():
    c = make_config("report")
    assert training_epsilon(c, 49_999) == 1.0
    assert training_epsilon(c, 50_000 + 500_000) == pytest.approx(math.sqrt(0.1), rel=1e-12)
    assert training_epsilon(c, 1_050_000) == 0.1


def test_priority_beta_rises_from_its_start_to_its_end_over_the_anneal_steps():
    from atari_dqn.learning.schedules import priority_beta

    config = make_config("prioritized", {"replay_start_steps": 1_000, "priority_beta_anneal_steps": 4_000})
    assert [priority_beta(config, s) for s in (0, 1_000, 3_000, 5_000, 9_000)] == pytest.approx([0.4, 0.4, 0.7, 1, 1])
    # 0: until the end of training (total_frames / 4 agent steps)
    whole = config.replace(priority_beta_anneal_steps=0, total_frames=4 * 11_000)
    assert priority_beta(whole, 6_000) == pytest.approx(0.7)
    fixed = make_config("dopamine-rainbow")  # Dopamine's fixed 0.5
    assert {priority_beta(fixed, s) for s in (0, 10**6, 10**8)} == {0.5}
