"""argparse value types shared by the sub-commands: bad values fail with a message saying what is valid."""

from __future__ import annotations

import argparse
import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from policies.runtime import RuntimeConfig


def _int_at_least(text: str, minimum: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"must be {what}, got {value}")
    return value


def positive_int(text: str) -> int:
    """An integer > 0."""
    return _int_at_least(text, 1, "a positive integer")


def finite_float(text: str) -> float:
    """A finite float."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text}")
    return value


def nonneg_int(text: str) -> int:
    """An integer >= 0 (seeds, counts that may be zero)."""
    return _int_at_least(text, 0, "an integer >= 0")


def rt_priority(text: str) -> int:
    """A SCHED_FIFO priority, 1..99."""
    value = _int_at_least(text, 1, "a SCHED_FIFO priority 1..99")
    if value > 99:
        raise argparse.ArgumentTypeError(f"must be a SCHED_FIFO priority 1..99, got {value}")
    return value


def positive_float(text: str) -> float:
    """A finite float > 0 (lengths, scales, timeouts)."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def magnification(text: str) -> float:
    """A finite float > 1 (a zoomed view's magnification)."""
    value = finite_float(text)
    if value <= 1:
        raise argparse.ArgumentTypeError(f"must be a magnification above 1 (e.g. 4), got {text}")
    return value


def nonneg_float(text: str) -> float:
    """A finite float >= 0 (noise levels)."""
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def fraction(text: str) -> float:
    """A finite float in (0, 1] (success rates)."""
    value = finite_float(text)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], e.g. 0.95, got {text}")
    return value


def unit_float(text: str) -> float:
    """A finite float in [0, 1] (probabilities that may be zero)."""
    value = finite_float(text)
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], e.g. 0.05, got {text}")
    return value


def image_size(text: str) -> tuple[int, int]:
    """An image size WIDTHxHEIGHT in pixels, e.g. 640x480, as (width, height), both 1..8192."""
    parts = text.lower().split("x")
    try:
        width, height = (int(v) for v in parts) if len(parts) == 2 else (0, 0)
    except ValueError:
        width, height = 0, 0
    if not (1 <= width <= 8192 and 1 <= height <= 8192):
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in pixels (each 1..8192), e.g. 640x480, got {text!r}")
    return width, height


PRECISIONS = {"auto": None, "fp32": "fp32", "bf16": "bf16"}
MEMORY_FORMATS = {"auto": None, "nchw": "nchw", "channels_last": "channels_last"}


def add_update_variant_options(parser: argparse.ArgumentParser) -> None:
    """--precision and --memory-format: how the agent's updates run (default: chosen for this CPU)."""
    parser.add_argument("--precision", choices=list(PRECISIONS), default=None,
                        help="update precision: auto (default: bfloat16 only where the CPU has it natively and a "
                             "timed trial finds it faster), fp32, or bf16 (autocast; slow where emulated)")
    parser.add_argument("--memory-format", choices=list(MEMORY_FORMATS), default=None,
                        help="convolution memory format of the updates: auto (default: a timed trial on this CPU, "
                             "cached), nchw or channels_last")


def runtime_config(args: argparse.Namespace) -> RuntimeConfig:
    """The `policies.runtime.RuntimeConfig` that --threads, --precision and --memory-format ask for (a flag
    not given, or auto: chosen for this CPU)."""
    from policies.runtime import RuntimeConfig

    return RuntimeConfig(threads=args.threads,
                         precision=PRECISIONS[args.precision] if args.precision is not None else None,
                         memory_format=MEMORY_FORMATS[args.memory_format] if args.memory_format is not None else None)


def parse_agent_overrides(items: list[str]) -> dict[str, object]:
    """`KEY=VALUE` pairs for AgentConfig fields, converted to each field's type.

    Raises ReachError naming the valid fields for an unknown key or a malformed value.
    """
    import dataclasses

    from policies.presets import AgentConfig
    from reach_stack.errors import ReachError

    fields = {f.name: f for f in dataclasses.fields(AgentConfig)}
    out: dict[str, object] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or key not in fields:
            raise ReachError(f"--set takes KEY=VALUE with KEY one of: {', '.join(sorted(fields))}; got {item!r}")
        out[key] = _field_value(key, str(fields[key].type), text)
    return out


def _field_value(key: str, kind: str, text: str) -> object:
    """`text` as a value of the AgentConfig field `key` of annotated type `kind` ("bool | None", "float", ...):
    none/auto for an optional field, true/false/1/0 for a flag, finite numbers only. Raises ReachError."""
    from reach_stack.errors import ReachError

    if "None" in kind and text.lower() in ("none", "auto"):
        return None
    try:
        if "bool" in kind:
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError(text)
            return text.lower() in ("true", "1")
        if "int" in kind:
            return int(text)
        if "float" in kind:
            value = float(text)
            if not math.isfinite(value):
                raise ReachError(f"--set {key}: {text!r} is not a finite number")
            return value
        return text
    except ValueError:
        expected = kind.replace(" | None", " (or none/auto: chosen for this CPU)")
        raise ReachError(f"--set {key}: cannot read {text!r} as {expected}") from None
