"""policies.runtime: the RuntimeConfig beside AgentConfig, and reading it out of an older stored agent config."""

import dataclasses

import pytest

from policies.errors import ConfigError
from policies.presets import AgentConfig
from policies.runtime import AGENT_RUNTIME_FIELDS, RuntimeConfig, split_agent_fields


def test_agent_config_holds_no_runtime_setting() -> None:
    names = {f.name for f in dataclasses.fields(AgentConfig)}
    assert names & set(AGENT_RUNTIME_FIELDS) == set()
    with pytest.raises(TypeError):
        AgentConfig(num_threads=1)  # type: ignore[call-arg]


@pytest.mark.parametrize(("changes", "match"), [
    ({"threads": 0}, "threads"), ({"threads": 1.5}, "threads"), ({"threads": True}, "threads"),
    ({"precision": "fp16"}, "precision.*fp32, bf16"), ({"memory_format": "nhwc"}, "memory_format.*nchw"),
])
def test_bad_values_name_the_field_and_what_is_valid(changes: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        RuntimeConfig(**changes)


def test_flags_follow_the_fields() -> None:
    assert (RuntimeConfig().bf16, RuntimeConfig().channels_last) == (None, None)
    config = RuntimeConfig(precision="bf16", memory_format="nchw")
    assert (config.bf16, config.channels_last) == (True, False)
    assert RuntimeConfig.of(threads=2, bf16=False, channels_last=True) == RuntimeConfig(2, "fp32", "channels_last")


def test_plain_form_round_trips_and_refuses_unknown_keys() -> None:
    config = RuntimeConfig(threads=3, precision="fp32")
    assert RuntimeConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ConfigError, match="num_threads"):
        RuntimeConfig.from_dict({"num_threads": 1})


def test_updated_takes_only_the_fields_the_other_sets() -> None:
    stored = RuntimeConfig(threads=1, precision="fp32", memory_format="nchw")
    assert stored.updated(RuntimeConfig(threads=2)) == RuntimeConfig(2, "fp32", "nchw")
    assert stored.updated(RuntimeConfig()) == stored


def test_an_older_agent_dict_splits_into_its_hyper_parameters_and_runtime() -> None:
    stored = {**AgentConfig().to_dict(), "num_threads": 2, "bf16_autocast": False, "channels_last": True}
    agent, runtime = split_agent_fields(stored)
    assert AgentConfig(**agent) == AgentConfig()
    assert runtime == RuntimeConfig(threads=2, precision="fp32", memory_format="channels_last")
    assert split_agent_fields(AgentConfig().to_dict()) == (AgentConfig().to_dict(), RuntimeConfig())
    with pytest.raises(ConfigError, match="bf16_autocast"):
        split_agent_fields({"bf16_autocast": "yes"})
