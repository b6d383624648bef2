"""AgentConfig validation and the preset registry."""

import dataclasses

import pytest

from policies.errors import ConfigError, PolicyError, UnknownPresetError
from policies.presets import (
    AgentConfig,
    get_preset,
    list_presets,
    preset_aliases,
    register_preset,
    resolve_preset_name,
    stored_preset_name,
)


def test_paper_preset_follows_the_paper() -> None:
    paper = get_preset("paper")
    assert paper.epsilon_start == paper.epsilon_end == 0.1
    assert paper.gamma == 0.95
    assert paper.update_mode == "episode"
    assert paper.n_step == 1 and paper.batch_size == 32 and paper.replay_capacity == 100_000


def test_fast_preset_is_the_default_double_dqn_n_step() -> None:
    fast = get_preset()
    assert fast == get_preset("fast")
    assert fast.double_dqn and fast.n_step == 3 and fast.gamma == 0.9 and fast.augment_shift_px == 4
    assert (fast.epsilon_start, fast.epsilon_end, fast.epsilon_decay_steps) == (1.0, 0.05, 10_000)
    assert fast.train_freq == 4 and fast.update_mode == "steps"
    assert 1e-4 <= fast.lr <= 5e-4


def test_unknown_preset_lists_the_valid_names() -> None:
    with pytest.raises(UnknownPresetError, match="fast, fast-v1, fast-v2, paper, paper-v1") as info:
        get_preset("quick")
    assert isinstance(info.value, PolicyError)


def test_overrides_via_replace_are_validated() -> None:
    assert dataclasses.replace(get_preset("fast"), lr=1e-4).lr == 1e-4
    with pytest.raises(ConfigError, match="gamma"):
        dataclasses.replace(get_preset("fast"), gamma=0.0)


@pytest.mark.parametrize(("field", "value", "match"), [
    ("network", "resnet", "drl1, drl2"), ("n_step", 0, "n_step"), ("batch_size", 0, "batch_size"),
    ("update_mode", "sometimes", "update_mode"), ("tau", 1.5, "tau"), ("epsilon_end", -0.1, "epsilon_end"),
    ("learning_starts", 200_000, "replay_capacity"),
])
def test_bad_values_name_the_field(field: str, value: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        AgentConfig(**{field: value})


def test_registered_preset_is_listed_by_version_and_alias() -> None:
    register_preset("test-tiny-v1", AgentConfig(replay_capacity=500, learning_starts=10))
    assert {"test-tiny", "test-tiny-v1"} <= set(list_presets())
    assert get_preset("test-tiny").replay_capacity == get_preset("test-tiny-v1").replay_capacity == 500


def test_a_registered_version_is_never_replaced() -> None:
    before = get_preset("fast-v1")
    with pytest.raises(ConfigError, match="already registered.*next version of 'fast'"):
        register_preset("fast-v1", dataclasses.replace(before, gamma=0.5))
    assert get_preset("fast-v1") is before and get_preset("fast-v1").gamma == 0.9
    with pytest.raises(dataclasses.FrozenInstanceError):
        before.gamma = 0.5  # type: ignore[misc]


@pytest.mark.parametrize("name", ["fast", "mine", "mine-v0", "mine-2", "Mine-v1"])
def test_a_preset_must_be_registered_under_a_versioned_name(name: str) -> None:
    with pytest.raises(ConfigError, match="FAMILY-vN"):
        register_preset(name, AgentConfig())
    assert name not in list_presets() or name == "fast"


def test_an_alias_names_its_newest_version() -> None:
    register_preset("test-family-v2", AgentConfig(lr=2e-4))
    assert resolve_preset_name("test-family") == "test-family-v2"
    register_preset("test-family-v10", AgentConfig(lr=10e-4))  # numbered, not sorted as text
    register_preset("test-family-v3", AgentConfig(lr=3e-4))  # an older version added later moves nothing
    assert resolve_preset_name("test-family") == "test-family-v10"
    assert get_preset("test-family").lr == 10e-4 and get_preset("test-family-v3").lr == 3e-4
    assert resolve_preset_name("test-family-v2") == "test-family-v2"


def test_fast_and_paper_alias_their_newest_versions() -> None:
    assert {k: preset_aliases()[k] for k in ("fast", "paper")} == {"fast": "fast-v2", "paper": "paper-v1"}
    assert get_preset() is get_preset("fast") is get_preset("fast-v2")
    assert get_preset("paper") is get_preset("paper-v1")


def test_fast_v1_is_fast_v2_without_the_auxiliary_loss_and_the_weight_average() -> None:
    v1, v2 = dataclasses.asdict(get_preset("fast-v1")), dataclasses.asdict(get_preset("fast-v2"))
    assert {k for k in v1 if v1[k] != v2[k]} == {"aux_weight", "ema_decay"}
    assert (v1["aux_weight"], v1["ema_decay"]) == (0.0, 0.0)
    assert (v2["aux_weight"], v2["ema_decay"]) == (1.0, 0.9998)


V1_STORED = {k: v for k, v in dataclasses.asdict(get_preset("fast-v1")).items() if k != "ema_decay"}


@pytest.mark.parametrize(("name", "agent", "version"), [
    ("fast", V1_STORED, "fast-v1"),  # written before ema_decay existed: it was 0
    ("fast", {**V1_STORED, "num_threads": 1, "bf16_autocast": True}, "fast-v1"),  # runtime fields count not
    ("fast", {**V1_STORED, "epsilon_start": 0.2}, "fast-v1"),  # an override of a field both versions share
    ("fast", dataclasses.asdict(get_preset("fast-v2")), "fast-v2"),
    ("fast", {**dataclasses.asdict(get_preset("fast-v2")), "lr": 1e-4}, "fast-v2"),
    ("fast", {**V1_STORED, "aux_weight": 1.0}, "fast-v1"),  # one field of each: the oldest
    ("fast", {**V1_STORED, "aux_weight": 1.0, "ema_decay": 0.9998, "network": "drl2"}, "fast-v2"),
    ("paper", {}, "paper-v1"),
    ("fast-v1", dataclasses.asdict(get_preset("fast-v2")), "fast-v1"),  # a versioned name is what it says
    ("turbo", {}, "turbo"),  # not a stored bare name: left to validation
])
def test_a_stored_bare_name_reads_as_the_version_its_settings_match(name: str, agent: dict, version: str) -> None:
    assert stored_preset_name(name, agent) == version
