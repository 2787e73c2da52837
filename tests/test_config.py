"""Tests for atari_dqn.config: defaults, presets, unit naming, parsing, validation, save/load."""

import dataclasses
import json
import typing

import pytest

import atari_dqn
from atari_dqn.config import (
    FIELDS,
    PRESETS,
    Config,
    config_from_dict,
    load_config,
    make_config,
    save_config,
)
from atari_dqn.errors import UserError
from atari_dqn.overrides import parse_count, parse_overrides


def _one_line(error: pytest.ExceptionInfo) -> str:
    message = str(error.value)
    assert message, "the error must say something"
    assert "\n" not in message, f"error message must be one line: {message!r}"
    return message


# --- defaults: the Nature DQN table (Mnih et al. 2015, Extended Data Table 1) ---------------------

NATURE = {
    "batch_size": 32,
    "replay_capacity_steps": 1_000_000,
    "history_frames": 4,
    "target_update_period_steps": 10_000,
    "gamma": 0.99,
    "action_repeat_frames": 4,
    "update_period_steps": 4,
    "learning_rate": 0.00025,
    "rmsprop_gradient_momentum": 0.95,
    "rmsprop_squared_gradient_momentum": 0.95,
    "rmsprop_min_squared_gradient": 0.01,
    "epsilon_schedule": "linear",
    "epsilon_start": 1.0,
    "epsilon_end": 0.1,
    "epsilon_decay_after_replay_start_steps": 1_000_000,  # 4M frames, counted from the replay start
    "replay_start_steps": 50_000,
    "noop_max_steps": 30,
    "eval_epsilon": 0.05,
    "eval_episodes": 30,
    "clip_rewards": True,
    "total_frames": 200_000_000,  # the paper's "50 million frames" are agent steps
    "fire_reset": False,  # the paper's agent pressed FIRE itself
    "protocol": "nature",
    "preset": "nature",
}


@pytest.mark.parametrize("name, value", sorted(NATURE.items()))
def test_defaults_are_the_nature_table(name, value):
    config = Config()
    assert getattr(config, name) == value
    assert type(getattr(config, name)) is type(value)


def test_the_paper_trains_50m_agent_steps_and_decays_epsilon_over_the_first_4m_frames_of_learning():
    config = Config()
    assert config.total_frames // config.action_repeat_frames == 50_000_000
    decay_end_frames = (config.replay_start_steps + config.epsilon_decay_after_replay_start_steps) \
        * config.action_repeat_frames
    assert decay_end_frames == 4_200_000


def test_target_period_in_updates_is_2500():
    config = Config()
    assert config.target_update_period_updates == 2_500
    assert Config(target_update_period_steps=30_000).target_update_period_updates == 7_500
    assert Config(update_period_steps=1).target_update_period_updates == 10_000
    # never 0, even when the target period is shorter than the update period
    assert Config(target_update_period_steps=2).target_update_period_updates == 1


def test_nature_preset_is_the_defaults():
    assert PRESETS["nature"] == {}
    assert make_config().to_dict() == Config().to_dict()
    assert make_config("nature").to_dict() == Config().to_dict()


def test_report_preset_changes_exactly_its_deviations():
    nature = make_config("nature").to_dict()
    report = make_config("report").to_dict()
    assert nature.keys() == report.keys()
    changed = {key: report[key] for key in nature if report[key] != nature[key]}
    assert changed == {
        "preset": "report",
        "batch_size": 64,
        "rmsprop_squared_gradient_momentum": 0.99,
        "rmsprop_min_squared_gradient": 1e-8,
        "rmsprop_centered": False,  # the report used plain (torch) RMSprop
        "epsilon_schedule": "exponential",
        "eval_episodes": 10,
        "eval_epsilon": 0.01,
    }


def test_overrides_apply_on_top_of_the_preset():
    config = make_config("report", {"batch_size": 128, "gamma": 0.9})
    assert config.batch_size == 128
    assert config.gamma == 0.9
    assert config.epsilon_schedule == "exponential"  # the rest of the preset stays
    assert config.preset == "report"


# --- unit naming ------------------------------------------------------------------------------------

UNIT_SUFFIXES = ("_frames", "_steps", "_updates")
# int fields that count something other than frames, agent steps or updates (or are not counts)
UNITLESS_INTS = {
    "seed",  # an identifier, not a count
    "n_step",  # transitions per return (agent steps): the literature's name, whose unit it already says
    "num_envs",  # environments
    "cpu_threads",  # threads
    "batch_size",  # transitions per minibatch
    "eval_episodes",  # episodes
    "periodic_eval_episodes",  # episodes
    "c51_atoms", "qr_quantiles",  # points of a return distribution
    "pqn_epochs", "pqn_minibatches",  # passes over a rollout, and the minibatches of each pass
    "iqn_tau_samples", "iqn_target_tau_samples", "iqn_acting_tau_samples",  # fractions tau per state
    "iqn_embedding_dim",  # cosine features
    "hidden_units",  # units of a layer
    "heldout_states",  # states
    "keep_checkpoints",  # checkpoints
}


def _int_fields() -> list[str]:
    hints = typing.get_type_hints(Config)
    return [f.name for f in dataclasses.fields(Config) if hints[f.name] is int]


def test_every_count_field_names_its_unit():
    ints = _int_fields()
    assert "history_frames" in ints and "total_frames" in ints  # the type lookup works
    unnamed = [name for name in ints if not name.endswith(UNIT_SUFFIXES) and name not in UNITLESS_INTS]
    assert unnamed == [], f"int fields without a unit suffix (add _frames/_steps/_updates): {unnamed}"


def test_unitless_list_is_accurate():
    ints = set(_int_fields())
    assert UNITLESS_INTS <= ints, f"stale entries: {UNITLESS_INTS - ints}"
    assert not any(name.endswith(UNIT_SUFFIXES) for name in UNITLESS_INTS)


def test_unit_suffixes_only_on_int_fields():
    hints = typing.get_type_hints(Config)
    for f in dataclasses.fields(Config):
        if f.name.endswith(UNIT_SUFFIXES):
            assert hints[f.name] is int, f"{f.name} has a unit suffix but is {hints[f.name]}"


# --- parse_count ------------------------------------------------------------------------------------

@pytest.mark.parametrize("text, value", [
    ("50M", 50_000_000),
    ("50m", 50_000_000),
    ("1.5m", 1_500_000),
    ("10k", 10_000),
    ("10K", 10_000),
    ("1_000_000", 1_000_000),
    ("1e6", 1_000_000),
    ("1E6", 1_000_000),
    ("7", 7),
    ("0", 0),
    (" 250k ", 250_000),
    ("2.5k", 2_500),
])
def test_parse_count_accepts(text, value):
    result = parse_count(text)
    assert result == value
    assert type(result) is int


@pytest.mark.parametrize("text", ["1.5", "abc", "", "  ", "10x", "k", "1.5.2", "1e", "0.0001k", "--5"])
def test_parse_count_rejects(text):
    with pytest.raises(ValueError):
        parse_count(text)


@pytest.mark.parametrize("text, value", [("4.1m", 4_100_000), ("1.005k", 1_005)])
def test_parse_count_decimal_fractions_with_suffix(text, value):
    assert parse_count(text) == value


@pytest.mark.parametrize("text", ["1e400", "1e19", "-2e18", "1000000000000000001"])
def test_parse_count_refuses_counts_past_1e18(text):
    with pytest.raises(ValueError, match="too large"):
        parse_count(text)
    assert parse_count("1e18") == 10**18


def test_a_huge_count_in_set_is_one_line_naming_the_field():
    with pytest.raises(UserError) as error:
        parse_overrides(["total_frames=1e400"])
    message = _one_line(error)
    assert "total_frames" in message and "too large" in message and len(message) < 100


# --- parse_overrides --------------------------------------------------------------------------------

def test_parse_overrides_types_values():
    values = parse_overrides([
        "batch_size=64",
        "total_frames=10M",
        "gamma=0.9",
        "learning_rate=1e-4",
        "clip_rewards=false",
        "epsilon_schedule=exponential",
        "protocol= sticky ",
    ])
    assert values == {
        "batch_size": 64,
        "total_frames": 10_000_000,
        "gamma": 0.9,
        "learning_rate": 1e-4,
        "clip_rewards": False,
        "epsilon_schedule": "exponential",
        "protocol": "sticky",
    }
    assert type(values["batch_size"]) is int
    assert type(values["total_frames"]) is int
    assert type(values["gamma"]) is float
    assert type(values["clip_rewards"]) is bool


@pytest.mark.parametrize("text, value", [
    ("true", True), ("True", True), ("1", True), ("yes", True), ("on", True),
    ("false", False), ("0", False), ("no", False), ("off", False),
])
def test_parse_overrides_bool(text, value):
    assert parse_overrides([f"clip_rewards={text}"]) == {"clip_rewards": value}


def test_parse_overrides_float_field_accepts_an_integer_spelling():
    values = parse_overrides(["gamma=1"])
    assert values == {"gamma": 1.0} and type(values["gamma"]) is float


def test_parse_overrides_later_pair_wins():
    assert parse_overrides(["batch_size=16", "batch_size=64"]) == {"batch_size": 64}


def test_parse_overrides_empty():
    assert parse_overrides([]) == {}


def test_unknown_key_names_the_close_key_and_lists_valid_keys():
    with pytest.raises(UserError) as error:
        parse_overrides(["batch_sise=64"])
    message = _one_line(error)
    assert "batch_sise" in message
    assert "did you mean batch_size" in message
    assert "valid keys" in message
    for name in FIELDS:
        assert name in message


def test_unknown_key_without_close_match_still_lists_keys():
    with pytest.raises(UserError) as error:
        parse_overrides(["zzzzzzzz=1"])
    message = _one_line(error)
    assert "did you mean" not in message
    assert "learning_rate" in message and "batch_size" in message


@pytest.mark.parametrize("pair", ["batch_size", "batch_size:64", ""])
def test_pair_without_equals_raises(pair):
    with pytest.raises(UserError) as error:
        parse_overrides([pair])
    assert "key=value" in _one_line(error)


@pytest.mark.parametrize("pair, field", [
    ("batch_size=abc", "batch_size"),
    ("batch_size=1.5", "batch_size"),
    ("batch_size=", "batch_size"),
    ("total_frames=lots", "total_frames"),
    ("gamma=abc", "gamma"),
    ("learning_rate=", "learning_rate"),
    ("clip_rewards=maybe", "clip_rewards"),
])
def test_bad_value_type_raises_naming_the_field(pair, field):
    with pytest.raises(UserError) as error:
        parse_overrides([pair])
    message = _one_line(error)
    assert field in message
    assert repr(pair.partition("=")[2]) in message  # the offending text


@pytest.mark.parametrize("pair, field, bounds", [
    ("gamma=1.5", "gamma", "[0.0, 1.0]"),
    ("gamma=-0.1", "gamma", "[0.0, 1.0]"),
    ("eval_epsilon=2", "eval_epsilon", "[0.0, 1.0]"),
    ("learning_rate=inf", "learning_rate", "[0.0, 1.0]"),
    ("batch_size=0", "batch_size", "[1, 65536]"),
    ("batch_size=100k", "batch_size", "[1, 65536]"),
    ("num_envs=0", "num_envs", "[1, 256]"),
    ("num_envs=257", "num_envs", "[1, 256]"),
    ("batch_size=-1", "batch_size", "[1, 65536]"),
    ("total_frames=0", "total_frames", "[1, 1000000000000]"),
    ("total_frames=2e12", "total_frames", "[1, 1000000000000]"),
    ("history_frames=17", "history_frames", "[1, 16]"),
])
def test_out_of_range_raises_naming_the_field_and_range(pair, field, bounds):
    with pytest.raises(UserError) as error:
        make_config("nature", parse_overrides([pair]))
    message = _one_line(error)
    assert message.startswith(field)
    assert "out of range" in message
    assert bounds in message


@pytest.mark.parametrize("pair, field, choices", [
    ("epsilon_schedule=cubic", "epsilon_schedule", ("linear", "exponential")),
    ("protocol=foo", "protocol", ("nature", "sticky")),
    ("protocol=Sticky", "protocol", ("nature", "sticky")),
])
def test_bad_choice_raises_listing_the_choices(pair, field, choices):
    with pytest.raises(UserError) as error:
        make_config("nature", parse_overrides([pair]))
    message = _one_line(error)
    assert message.startswith(field)
    assert repr(pair.partition("=")[2]) in message
    for choice in choices:
        assert choice in message


def test_range_boundaries_are_inclusive():
    config = make_config("nature", parse_overrides(["gamma=1", "eval_epsilon=0", "batch_size=65536",
                                                    "replay_start_steps=65536", "noop_max_steps=0"]))
    assert (config.gamma, config.eval_epsilon, config.batch_size, config.noop_max_steps) == (1.0, 0.0, 65536, 0)


@pytest.mark.parametrize("pair", ["gamma=nan", "learning_rate=nan", "epsilon_end=nan"])
def test_nan_is_rejected(pair):
    with pytest.raises(UserError):
        make_config("nature", parse_overrides([pair]))


def test_the_preset_label_cannot_be_set_apart_from_its_settings():
    """`preset` names the settings a run started from, so neither --set nor an override may relabel it."""
    with pytest.raises(UserError) as error:
        parse_overrides(["preset=report"])
    assert "--preset" in _one_line(error)
    with pytest.raises(UserError) as error:
        make_config("nature", {"preset": "report"})
    assert "preset" in _one_line(error)


# --- Config / make_config validation ----------------------------------------------------------------

def test_make_config_unknown_preset():
    with pytest.raises(UserError) as error:
        make_config("natur")
    message = _one_line(error)
    assert "natur" in message and "nature" in message and "report" in message


def test_make_config_unknown_override_key():
    with pytest.raises(UserError) as error:
        make_config("nature", {"lerning_rate": 0.1})
    assert "did you mean learning_rate" in _one_line(error)


def test_replay_start_may_not_exceed_capacity():
    with pytest.raises(UserError) as error:
        make_config("nature", {"replay_start_steps": 2_000_000})
    message = _one_line(error)
    assert "replay_start_steps" in message and "replay_capacity_steps" in message
    with pytest.raises(UserError):
        make_config("nature", {"replay_capacity_steps": 10_000})  # below the default start of 50,000
    # equal is allowed
    assert make_config("nature", {"replay_capacity_steps": 50_000}).replay_capacity_steps == 50_000


def test_batch_may_not_exceed_replay_start():
    with pytest.raises(UserError) as error:
        make_config("nature", {"batch_size": 64, "replay_start_steps": 32})
    message = _one_line(error)
    assert "batch_size" in message and "replay_start_steps" in message
    assert make_config("nature", {"batch_size": 32, "replay_start_steps": 32}).batch_size == 32


def test_replay_capacity_must_fit_the_streams_by_the_memory_s_own_rule():
    """One capacity rule: the smallest capacity the config accepts is one the memory can be built with."""
    from atari_dqn.learning.replay import ReplayMemory

    small = {"replay_start_steps": 8, "batch_size": 8, "num_envs": 4}
    with pytest.raises(UserError) as error:
        make_config("nature", {"replay_capacity_steps": 23, **small})  # 5 slots a stream; 6 are needed
    assert "replay_capacity_steps" in _one_line(error)
    config = make_config("nature", {"replay_capacity_steps": 24, **small})
    memory = ReplayMemory(config.replay_capacity_steps, config.num_envs, history=config.history_frames)
    assert memory.slots_per_stream == 6
    with pytest.raises(ValueError):
        ReplayMemory(23, 4, history=4)


@pytest.mark.parametrize("name, value", [
    ("batch_size", 32.0),
    ("batch_size", True),  # a bool is not an int here
    ("batch_size", "32"),
    ("gamma", "0.99"),
    ("gamma", False),
    ("clip_rewards", 1),
    ("game", 5),
])
def test_config_rejects_wrong_python_types(name, value):
    with pytest.raises(UserError) as error:
        Config(**{name: value})
    assert _one_line(error).startswith(name)


def test_config_float_field_accepts_int():
    assert Config(gamma=1).gamma == 1


# --- save / load --------------------------------------------------------------------------------------

def test_save_load_round_trip(tmp_path):
    config = make_config("report", {"game": "pong", "seed": 7, "total_frames": 1_234_567,
                                    "clip_rewards": False, "protocol": "sticky", "gamma": 0.97})
    path = tmp_path / "config.json"
    save_config(config, path)
    data = json.loads(path.read_text())
    assert data.pop("format") == "atari-dqn-run-1" and data.pop("atari_dqn_version") == atari_dqn.__version__
    assert data == config.to_dict()
    loaded = load_config(path)
    assert loaded == config
    assert loaded.to_dict() == config.to_dict()
    assert type(loaded.rmsprop_min_squared_gradient) is float
    assert type(loaded.total_frames) is int


def test_round_trip_of_the_defaults(tmp_path):
    path = tmp_path / "config.json"
    save_config(Config(), path)
    assert load_config(path) == Config()


def test_load_config_unknown_key(tmp_path):
    data = Config().to_dict()
    data["future_setting"] = 3
    path = tmp_path / "config.json"
    path.write_text(json.dumps(data))
    with pytest.raises(UserError) as error:
        load_config(path)
    assert "future_setting" in _one_line(error)


@pytest.mark.parametrize("text", ["{not json", "", "\x00\x01garbage", '{"batch_size": 32'])
def test_load_config_garbage(tmp_path, text):
    path = tmp_path / "config.json"
    path.write_text(text)
    with pytest.raises(UserError) as error:
        load_config(path)
    assert str(path) in _one_line(error)


def test_load_config_binary_garbage(tmp_path):
    path = tmp_path / "config.json"
    path.write_bytes(bytes(range(256)))
    with pytest.raises(UserError):
        load_config(path)


def test_load_config_missing_file(tmp_path):
    with pytest.raises(UserError) as error:
        load_config(tmp_path / "absent.json")
    assert "absent.json" in _one_line(error)


@pytest.mark.parametrize("text", ["[1, 2]", "42", "null", '"config"'])
def test_load_config_not_a_mapping(tmp_path, text):
    path = tmp_path / "config.json"
    path.write_text(text)
    with pytest.raises(UserError):
        load_config(path)


def test_load_config_bad_value(tmp_path):
    data = Config().to_dict()
    data["batch_size"] = "32"
    path = tmp_path / "config.json"
    path.write_text(json.dumps(data))
    with pytest.raises(UserError) as error:
        load_config(path)
    assert "batch_size" in _one_line(error)



def _saved_by_0_1() -> dict:
    data = Config().to_dict()
    del data["epsilon_decay_after_replay_start_steps"], data["fire_reset"]
    return {**data, "epsilon_decay_frames": 1_000_000, "total_frames": 50_000_000}


def test_a_model_saved_by_0_1_can_still_be_played():
    config = config_from_dict(_saved_by_0_1(), older_versions=True)
    assert config.fire_reset is True  # 0.1.0 pressed FIRE at every reset: its model is played the same way
    assert config.epsilon_decay_after_replay_start_steps == 1_000_000 // 4 - 50_000
    assert config.total_frames == 50_000_000


def test_a_run_of_0_1_is_not_resumed_as_if_it_were_this_version_s():
    with pytest.raises(UserError) as error:
        config_from_dict(_saved_by_0_1())
    assert "0.1.0" in _one_line(error)
