"""AgentConfig validation and the preset registry."""

import dataclasses

import pytest

from policies.errors import ConfigError, PolicyError, UnknownPresetError
from policies.presets import AgentConfig, get_preset, list_presets, register_preset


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
    with pytest.raises(UnknownPresetError, match="fast, paper") as info:
        get_preset("quick")
    assert isinstance(info.value, PolicyError)


def test_overrides_via_replace_are_validated() -> None:
    assert dataclasses.replace(get_preset("fast"), lr=1e-4).lr == 1e-4
    with pytest.raises(ConfigError, match="gamma"):
        dataclasses.replace(get_preset("fast"), gamma=0.0)


@pytest.mark.parametrize(("field", "value", "match"), [
    ("network", "resnet", "drl1, drl2"), ("n_step", 0, "n_step"), ("batch_size", 0, "batch_size"),
    ("update_mode", "sometimes", "update_mode"), ("tau", 1.5, "tau"), ("epsilon_end", -0.1, "epsilon_end"),
    ("learning_starts", 200_000, "replay_capacity"), ("num_threads", 0, "num_threads"),
])
def test_bad_values_name_the_field(field: str, value: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        AgentConfig(**{field: value})


def test_registered_preset_is_listed() -> None:
    register_preset("test-tiny", AgentConfig(replay_capacity=500, learning_starts=10))
    assert "test-tiny" in list_presets()
    assert get_preset("test-tiny").replay_capacity == 500
