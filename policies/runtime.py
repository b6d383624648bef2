"""`RuntimeConfig`: how the agent's updates compute (torch threads, precision, memory format).

None of these changes what is learned beyond float rounding, so they are not hyper-parameters: they sit
beside `policies.presets.AgentConfig`, not in it, and a resumed run may set them anew. A field left None is
chosen for the CPU the agent runs on (`policies.update_variant.choose_update_tuning`, from what
`policies.cpu` reads and measures: bfloat16 only where it is native, the rest by a timed trial, cached per
machine). There is no compile setting: the updates run eagerly (`reach-stack bench updates --compile` only
measures what torch.compile would give).

Agent configs in older run folders, training states and experiment results hold the same settings as
`num_threads`, `bf16_autocast` and `channels_last`; `split_agent_fields` reads them out of such a dict.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from policies.errors import ConfigError

Precision = Literal["fp32", "bf16"]
MemoryFormat = Literal["nchw", "channels_last"]
PRECISIONS: tuple[str, ...] = ("fp32", "bf16")
MEMORY_FORMATS: tuple[str, ...] = ("nchw", "channels_last")

AGENT_RUNTIME_FIELDS: tuple[str, ...] = ("num_threads", "bf16_autocast", "channels_last")
"""The names these settings have inside an older stored agent config."""


@dataclass(frozen=True)
class RuntimeConfig:
    """How updates compute; None in a field: chosen for this CPU.

    threads: torch threads (torch.set_num_threads, process-wide), >= 1.
    precision: "bf16" (bfloat16 autocast of the conv trunk and hidden layer, head in float32) or "fp32".
    memory_format: "channels_last" (NHWC) or "nchw" for the convolutions.
    Raises ConfigError (naming the field and its valid values) from the constructor.
    """

    threads: int | None = None
    precision: Precision | None = None
    memory_format: MemoryFormat | None = None

    def __post_init__(self) -> None:
        if self.threads is not None and not (type(self.threads) is int and self.threads >= 1):
            raise ConfigError(f"RuntimeConfig.threads = {self.threads!r} is invalid; it must be an integer >= 1, "
                              "or None (chosen for this CPU)")
        if self.precision is not None and self.precision not in PRECISIONS:
            raise ConfigError(f"RuntimeConfig.precision = {self.precision!r} is invalid; it must be one of "
                              f"{', '.join(PRECISIONS)}, or None (chosen for this CPU)")
        if self.memory_format is not None and self.memory_format not in MEMORY_FORMATS:
            raise ConfigError(f"RuntimeConfig.memory_format = {self.memory_format!r} is invalid; it must be one of "
                              f"{', '.join(MEMORY_FORMATS)}, or None (chosen for this CPU)")

    @property
    def bf16(self) -> bool | None:
        """Whether updates autocast to bfloat16 (None: chosen for this CPU)."""
        return None if self.precision is None else self.precision == "bf16"

    @property
    def channels_last(self) -> bool | None:
        """Whether the convolutions run channels_last (None: chosen for this CPU)."""
        return None if self.memory_format is None else self.memory_format == "channels_last"

    def updated(self, other: RuntimeConfig) -> RuntimeConfig:
        """This config with each field that `other` sets (not None) taken from `other`."""
        return RuntimeConfig(threads=self.threads if other.threads is None else other.threads,
                             precision=self.precision if other.precision is None else other.precision,
                             memory_format=self.memory_format if other.memory_format is None else other.memory_format)

    def to_dict(self) -> dict[str, Any]:
        """Plain form (config.json's "runtime", experiment budgets)."""
        return {"threads": self.threads, "precision": self.precision, "memory_format": self.memory_format}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RuntimeConfig:
        """Inverse of `to_dict`. Raises ConfigError for a key it does not know or a bad value."""
        unknown = sorted(set(data) - {"threads", "precision", "memory_format"})
        if unknown:
            raise ConfigError(f"a runtime config has keys this version does not know: {', '.join(unknown)}; "
                              "it takes threads, precision and memory_format")
        return cls(**dict(data))

    @classmethod
    def of(cls, *, threads: int | None = None, bf16: bool | None = None,
           channels_last: bool | None = None) -> RuntimeConfig:
        """From the flags of an update variant (`policies.update_variant.UpdateVariant`) or an old agent config."""
        return cls(threads=threads, precision=None if bf16 is None else ("bf16" if bf16 else "fp32"),
                   memory_format=None if channels_last is None else ("channels_last" if channels_last else "nchw"))


AUTO_RUNTIME = RuntimeConfig()
"""Every setting chosen for this CPU."""


def split_agent_fields(agent: Mapping[str, Any]) -> tuple[dict[str, Any], RuntimeConfig]:
    """A stored agent config dict without its runtime fields, and those fields as a RuntimeConfig (all None
    for a dict that has none). Raises ConfigError for a runtime field of a bad value."""
    fields = dict(agent)
    legacy = {name: fields.pop(name) for name in AGENT_RUNTIME_FIELDS if name in fields}
    for name in ("bf16_autocast", "channels_last"):
        if legacy.get(name) is not None and not isinstance(legacy[name], bool):
            raise ConfigError(f"the stored agent config has {name} = {legacy[name]!r}; it must be true, false or null")
    return fields, RuntimeConfig.of(threads=legacy.get("num_threads"), bf16=legacy.get("bf16_autocast"),
                                    channels_last=legacy.get("channels_last"))
