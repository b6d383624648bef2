"""What the CPU this process runs on can do, as far as the agent's updates care.

`probe_cpu()` reads the model name and torch's view of the instruction set, and decides whether
bfloat16 arithmetic is native: x86 has it with AVX512-BF16 or AMX (torch's own probes), aarch64 with
the `bf16` feature (`/proc/cpuinfo`). Without it torch emulates bfloat16 in float32 with conversions,
and an autocast update is several times slower than float32 (an AVX2-only AMD EPYC: 225 ms against
28 ms, `reach-stack bench updates`). `native_bf16` is None where nothing tells (another
architecture, or a torch without the probes): a timed trial decides there (policies.update_variant).

It also measures whether subnormal floats are slow here (x86 takes a microcode path for them; how
slow depends on the core): the agent's subnormal sweep (policies.numerics) is worth it only then.
"""

from __future__ import annotations

import functools
import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from policies.numerics import SMALLEST_NORMAL

CPUINFO = Path("/proc/cpuinfo")
SUBNORMAL_SLOW_RATIO = 2.0
"""An Adam step on subnormal moments this many times slower than on normal ones turns the sweep on. A sweep
costs ~0.13 ms per update; subnormals cost a late run's Adam step ~5 ms on an AMX-capable x86 (~9x), and
a few tenths of a ms on an AMD EPYC, where the probe measures 1.2-1.6x from one process to the next: the
threshold sits well clear of both, so the decision does not flip between runs on one machine."""
_PROBE_ELEMENTS = 1 << 18
_PROBE_WARMUP = 2
_PROBE_STEPS = 15


@dataclass(frozen=True)
class CpuInfo:
    """The CPU as the update-variant choice sees it.

    model: the vendor's model name ("AMD EPYC", "Intel(R) Xeon(R) Platinum 8480+"), or the machine type.
    capability: torch.backends.cpu.get_cpu_capability() ("AVX2", "AVX512", "DEFAULT", ...).
    native_bf16: True / False, or None when unknown (a timed trial decides).
    bf16_detail: why native_bf16 is what it is, in words.
    cores: CPUs this process may run on.
    subnormal_ratio: Adam-step time on subnormal moments over that on normal ones (measured).
    """

    model: str
    machine: str
    capability: str
    native_bf16: bool | None
    bf16_detail: str
    cores: int
    torch_version: str
    subnormal_ratio: float

    @property
    def slow_subnormals(self) -> bool:
        """Whether subnormal arithmetic is slow enough here to sweep the optimizer state."""
        return self.subnormal_ratio >= SUBNORMAL_SLOW_RATIO

    @property
    def cache_key(self) -> str:
        """What a cached choice is valid for: this CPU, its core count and this torch."""
        return f"{self.model}|{self.machine}|{self.capability}|{self.cores} cores|torch {self.torch_version}"

    def describe(self) -> str:
        """One line for logs and benchmark headers."""
        return f"{self.model} ({self.machine}, {self.capability}, {self.cores} cores; {self.bf16_detail})"

    def to_dict(self) -> dict[str, Any]:
        """Plain form, as run folders and benchmark records keep it."""
        return {**asdict(self), "subnormal_ratio": round(self.subnormal_ratio, 2)}


@functools.cache
def probe_cpu() -> CpuInfo:
    """The CPU this process runs on (measured once per process: ~10 ms)."""
    machine = platform.machine() or "unknown"
    native, detail = native_bf16(machine)
    return CpuInfo(model=cpu_model(), machine=machine, capability=torch.backends.cpu.get_cpu_capability(),
                   native_bf16=native, bf16_detail=detail, cores=usable_cores(),
                   torch_version=torch.__version__, subnormal_ratio=measure_subnormal_ratio())


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else what the platform module says."""
    fields = _cpuinfo_fields()
    for key in ("model name", "Model", "Hardware", "cpu model"):
        if fields.get(key):
            return fields[key]
    return platform.processor() or platform.machine() or "unknown CPU"


def usable_cores() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def native_bf16(machine: str) -> tuple[bool | None, str]:
    """(whether bfloat16 arithmetic is native on this CPU, or None when unknown; why, in words)."""
    arch = machine.lower()
    if arch in ("x86_64", "amd64", "i686", "x86"):
        try:
            avx512_bf16 = bool(torch.cpu._is_avx512_bf16_supported())
            amx = bool(torch.cpu._is_amx_tile_supported())
        except AttributeError:
            return None, "this torch cannot tell whether bfloat16 is native"
        if amx or avx512_bf16:
            return True, "native bfloat16: " + " and ".join(n for n, on in (("AMX", amx), ("AVX512-BF16", avx512_bf16))
                                                            if on)
        return False, "bfloat16 emulated: no AVX512-BF16 or AMX"
    if arch in ("aarch64", "arm64"):
        features = _cpuinfo_fields().get("Features")
        if features is None:
            return None, "the CPU's features are not readable"
        if "bf16" in features.split():
            return True, "native bfloat16: the Arm BF16 extension"
        return False, "bfloat16 emulated: no Arm BF16 extension"
    return None, f"no bfloat16 probe for {machine}"


def measure_subnormal_ratio() -> float:
    """Median time of a fused Adam step whose first moments are subnormal over one whose first moments are
    normal (the two take turns, so a passing load slows both alike)."""
    subnormal, normal = _adam_step(SMALLEST_NORMAL * 0.25), _adam_step(1e-3)
    times: tuple[list[float], list[float]] = ([], [])
    for i in range(_PROBE_WARMUP + _PROBE_STEPS):
        for step, kept in zip((subnormal, normal), times, strict=True):
            start = time.perf_counter()
            step()
            if i >= _PROBE_WARMUP:
                kept.append(time.perf_counter() - start)
    sub, norm = (sorted(t)[len(t) // 2] for t in times)
    return sub / max(norm, 1e-9)


def _adam_step(first_moment: float) -> Callable[[], None]:
    """A call of one fused Adam step on zero gradients whose first moments are all `first_moment`."""
    param = torch.nn.Parameter(torch.ones(_PROBE_ELEMENTS))
    optimizer = torch.optim.Adam([param], fused=True)
    param.grad = torch.zeros(_PROBE_ELEMENTS)
    optimizer.step()  # creates the state
    state = optimizer.state[param]

    def step() -> None:
        state["exp_avg"].fill_(first_moment)
        state["exp_avg_sq"].fill_(1e-6)
        optimizer.step()

    return step


def _cpuinfo_fields() -> dict[str, str]:
    """The first processor's `key: value` lines of /proc/cpuinfo ({} where there is none)."""
    try:
        text = CPUINFO.read_text(errors="replace")
    except OSError:
        return {}
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            if fields:
                break  # the end of the first processor's block
            continue
        fields.setdefault(key.strip(), value.strip())
    return fields
