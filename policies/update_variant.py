"""How the agent's updates run on this CPU: precision, memory format, torch threads, the subnormal sweep.

None of these changes what is learned beyond float rounding (tests/test_policies_update_variant.py), but
each can change an update's time several-fold from one CPU to another: bfloat16 autocast is ~30 %
faster than float32 where bfloat16 is native (AMX) and ~8x slower where it is emulated (AVX2 only);
channels_last beats NCHW by ~30 % on both of those x86 CPUs, not necessarily elsewhere. So each is
chosen for the CPU the agent runs on:

1. by capability where it is decisive: bfloat16 is left out where the CPU emulates it (policies.cpu);
2. otherwise by a timed trial: a few DQN-shaped updates (the config's network and batch size: three
   forward passes, one backward, a fused Adam step) per candidate, the fastest kept (~1-2 s);
3. explicit settings (AgentConfig fields not None) are kept as given, with a warning where the CPU runs
   them badly, and replaced, with the fallback named, where this torch cannot run them at all.

A trial's result is cached per CPU, torch version and request (`UpdateVariantCache`, a JSON file in the
user's cache folder), so it runs once per machine, and remembered per process, so runs started in one
process compute alike; one timed while other work loaded the machine is timed again by the first start
that finds the machine idle (other work favours fewer threads than an idle machine does). Delete the
cache file to time anew; pass the fields explicitly for runs that must compute bit for bit alike anywhere.
A corrupt cache file is ignored with a warning and rebuilt. The subnormal sweep is on where subnormal
arithmetic is measured slow (policies.cpu).
"""

from __future__ import annotations

import copy
import functools
import json
import logging
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from policies.cpu import CpuInfo, probe_cpu
from policies.networks import get_network, scaled_pixels
from policies.observation import OBSERVATION_SPEC, ObservationSpec
from robots.files import atomic_write_text

log = logging.getLogger(__name__)

CACHE_ENV = "REACH_STACK_CACHE_DIR"
CACHE_FILE = "update-variants.json"
CACHE_FORMAT = "reach-stack-update-variants"
CACHE_VERSION = 1
MAX_TRIAL_THREADS = 16
TRIAL_WARMUP = 2
TRIAL_ITERS = 5
BUSY_LOAD_PER_CORE = 0.25  # a trial taken while other work keeps this share of the CPUs busy is timed again
LOAD_WINDOW_S = 0.2  # how long machine_load watches the other work [s]
PROC_STAT = Path("/proc/stat")
TRIAL_ABANDON_RATIO = 3.0  # a candidate whose warm-up is this much slower than the best so far is not timed further


@dataclass(frozen=True)
class UpdateVariant:
    """How one update runs: bfloat16 autocast or float32, channels_last or NCHW, torch threads."""

    bf16: bool
    channels_last: bool
    threads: int

    @property
    def name(self) -> str:
        """E.g. "cl-fp32" (the names of `reach-stack bench updates`)."""
        return f"{'cl' if self.channels_last else 'nchw'}-{'bf16' if self.bf16 else 'fp32'}"

    def describe(self) -> str:
        """In words: "channels_last float32, 2 threads"."""
        return (f"{'channels_last' if self.channels_last else 'NCHW'} {'bfloat16 autocast' if self.bf16 else 'float32'}"
                f", {self.threads} thread{'s' if self.threads != 1 else ''}")


@dataclass(frozen=True)
class VariantRequest:
    """What the agent asks for: None in a field means "choose for this CPU".

    The network, action count, observation (its frames and joint inputs) and batch size shape the trial's
    updates.
    """

    network: str
    n_actions: int
    batch_size: int
    observation: ObservationSpec = OBSERVATION_SPEC
    aux_dim: int = 0
    bf16: bool | None = None
    channels_last: bool | None = None
    threads: int | None = None
    sweep_subnormals: bool | None = None

    @property
    def cache_key(self) -> str:
        """The request's part of a cache key (explicit fields narrow the candidates, so they count)."""
        return (f"{self.network}|{self.n_actions} actions|{self.observation.joint_count} joints|{self.aux_dim} aux|"
                f"batch {self.batch_size}|bf16={self.bf16}|channels_last={self.channels_last}|threads={self.threads}")


@dataclass(frozen=True)
class UpdateTuning:
    """The chosen variant, whether the agent sweeps subnormals, and why (for logs and run folders).

    source: "given" (nothing was left to choose), "trial" (timed now) or "cache" (timed before here).
    trial_ms: median ms per trial update of each timed candidate, by "name/threads".
    """

    variant: UpdateVariant
    sweep_subnormals: bool
    reasons: tuple[str, ...]
    source: str
    cpu: CpuInfo
    trial_ms: Mapping[str, float] = field(default_factory=dict)

    def describe(self) -> str:
        """One line: what was chosen, on which CPU, and why."""
        return (f"updates: {self.variant.describe()}, subnormal sweep {'on' if self.sweep_subnormals else 'off'} "
                f"on {self.cpu.model} [{self.cpu.capability}] ({'; '.join(self.reasons)})")

    def to_dict(self) -> dict[str, Any]:
        """Plain form for config.json and benchmark records."""
        return {"variant": self.variant.name, "bf16": self.variant.bf16,
                "channels_last": self.variant.channels_last, "threads": self.variant.threads,
                "sweep_subnormals": self.sweep_subnormals, "source": self.source, "reasons": list(self.reasons),
                "trial_ms": {k: round(v, 3) for k, v in self.trial_ms.items()}, "cpu": self.cpu.to_dict()}


_CHOSEN: dict[str, tuple[UpdateVariant, dict[str, float]]] = {}
"""This process's choices by cache file and key."""


@dataclass(frozen=True)
class CachedTrial:
    """A cached trial: the chosen variant, its timings [ms], and how busy other work kept the CPUs (0..1)."""

    variant: UpdateVariant
    trial_ms: dict[str, float]
    load_per_core: float


Measure = Callable[[VariantRequest, list[UpdateVariant]], dict[UpdateVariant, float]]
"""(request, candidates) -> seconds of one trial update of each candidate timed (one abandoned as far
slower than the others may be missing)."""


# -- the choice ------------------------------------------------------------------------------------

def choose_update_tuning(request: VariantRequest, *, cpu: CpuInfo | None = None, measure: Measure | None = None,
                         cache: UpdateVariantCache | None = None) -> UpdateTuning:
    """The update variant for `request` on this CPU (see the module docstring for the rules).

    `cpu`, `measure` and `cache` default to this process's probe, the real trial and the user's cache
    file; tests pass stubs. Never raises for a cache problem (it warns and goes on).
    """
    cpu = cpu or probe_cpu()
    reasons: list[str] = []
    precisions = _precisions(request.bf16, cpu, reasons)
    formats = [request.channels_last] if request.channels_last is not None else [True, False]
    threads = [request.threads] if request.threads is not None else _thread_candidates(cpu.cores)
    sweep = cpu.slow_subnormals if request.sweep_subnormals is None else request.sweep_subnormals
    reasons.append(_sweep_reason(request.sweep_subnormals, cpu))
    if len(precisions) * len(formats) * len(threads) == 1:
        variant = UpdateVariant(precisions[0], formats[0], threads[0])
        return UpdateTuning(variant, sweep, ("as configured", *reasons), "given", cpu)
    cache = cache if cache is not None else UpdateVariantCache.default()
    key = f"{cpu.cache_key}|{request.cache_key}|bf16 candidates {precisions}"
    memo_key = f"{cache.path}|{key}"
    if memo_key in _CHOSEN:  # one choice per process: runs started in it compute alike
        variant, trial_ms = _CHOSEN[memo_key]
        return UpdateTuning(variant, sweep, ("chosen earlier in this process", *reasons), "cache", cpu, trial_ms)
    load = machine_load(cpu.cores)
    hit = cache.get(key)
    if hit is not None and (hit.load_per_core <= BUSY_LOAD_PER_CORE or load > BUSY_LOAD_PER_CORE):
        _CHOSEN[memo_key] = hit.variant, hit.trial_ms
        return UpdateTuning(hit.variant, sweep, (f"timed trial cached in {cache.path}", *reasons), "cache", cpu,
                            hit.trial_ms)
    variant, trial_ms = _timed_trial(request, precisions, formats, threads, measure or time_trial_updates)
    reason = _trial_reason(variant, trial_ms)
    if load > BUSY_LOAD_PER_CORE:  # other work skews the thread count most: an idle start times it again
        reason += f"; timed while other work kept {100 * load:.0f} % of the CPUs busy"
    cache.put(key, variant, trial_ms, load)
    _CHOSEN[memo_key] = variant, trial_ms
    return UpdateTuning(variant, sweep, (reason, *reasons), "trial", cpu, trial_ms)


def machine_load(cores: int) -> float:
    """How busy the other work keeps this machine now: the busy share of all CPUs over a short window
    while this process sleeps, in cores (0 .. cores) per core, i.e. 0..1. From /proc/stat (Linux); else the
    1-minute load average per core, which counts this process's own recent work too."""
    first = _cpu_jiffies()
    if first is None:
        try:
            return os.getloadavg()[0] / max(cores, 1)
        except (AttributeError, OSError):
            return 0.0
    time.sleep(LOAD_WINDOW_S)
    second = _cpu_jiffies()
    if second is None or second[0] <= first[0]:
        return 0.0
    return (second[1] - first[1]) / (second[0] - first[0])


def _cpu_jiffies() -> tuple[int, int] | None:
    """(all, busy) CPU time of the whole machine in clock ticks since boot, from /proc/stat's "cpu" line."""
    try:
        fields = PROC_STAT.read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if not fields or fields[0] != "cpu":
        return None
    ticks = [int(v) for v in fields[1:]]
    idle = ticks[3] + (ticks[4] if len(ticks) > 4 else 0)  # idle + iowait
    return sum(ticks[:8]), sum(ticks[:8]) - idle


def _precisions(requested: bool | None, cpu: CpuInfo, reasons: list[str]) -> list[bool]:
    """Candidate bf16 settings, with the reason for leaving one out or keeping a bad one."""
    if requested is None:
        if cpu.native_bf16 is False:
            reasons.append(f"float32: {cpu.bf16_detail}")
            return [False]
        return [True, False]
    if requested and not bf16_runs():
        log.warning("bfloat16 autocast was asked for, but this torch build cannot run it on the CPU: using "
                    "float32 instead (set RuntimeConfig.precision to None or fp32, --precision auto or fp32, to "
                    "silence this)")
        reasons.append("float32: bfloat16 autocast asked for, but this torch cannot run it on the CPU")
        return [False]
    if requested and cpu.native_bf16 is False:
        log.warning("bfloat16 autocast as configured, on a CPU without native bfloat16 (%s): updates run several "
                    "times slower than in float32 (leave RuntimeConfig.precision unset, or pass --precision auto, "
                    "to let the CPU choose)", cpu.bf16_detail)
        reasons.append(f"bfloat16 as configured ({cpu.bf16_detail})")
    return [requested]


def _thread_candidates(cores: int) -> list[int]:
    """1, 2, 4, ... up to this CPU's cores (at most MAX_TRIAL_THREADS), and the core count itself."""
    limit = max(1, min(cores, MAX_TRIAL_THREADS))
    candidates = [n for n in (1, 2, 4, 8, 16) if n <= limit]
    return sorted({*candidates, limit})


def _sweep_reason(requested: bool | None, cpu: CpuInfo) -> str:
    if requested is not None:
        return f"subnormal sweep {'on' if requested else 'off'} as configured"
    return (f"subnormal Adam steps {cpu.subnormal_ratio:.1f}x slower here: sweep "
            f"{'on' if cpu.slow_subnormals else 'off'}")


def _trial_reason(variant: UpdateVariant, trial_ms: Mapping[str, float]) -> str:
    timed = ", ".join(f"{name} {ms:.1f}" for name, ms in sorted(trial_ms.items(), key=lambda kv: kv[1]))
    return f"fastest in a timed trial, ms per update: {timed}"


def _timed_trial(request: VariantRequest, precisions: list[bool], formats: list[bool], threads: list[int],
                 measure: Measure) -> tuple[UpdateVariant, dict[str, float]]:
    """Precision and format at the most threads first, then the thread count for the fastest of those."""
    before = torch.get_num_threads()
    trial_ms: dict[str, float] = {}
    try:
        most = max(threads)
        best = _fastest(request, [UpdateVariant(p, f, most) for p in precisions for f in formats], measure, trial_ms)
        if len(threads) > 1:
            others = [UpdateVariant(best.bf16, best.channels_last, n) for n in threads]
            best = _fastest(request, others, measure, trial_ms)
    finally:
        torch.set_num_threads(before)
    return best, trial_ms


def _fastest(request: VariantRequest, candidates: list[UpdateVariant], measure: Measure,
             trial_ms: dict[str, float]) -> UpdateVariant:
    if len(candidates) == 1:
        return candidates[0]
    seconds = measure(request, candidates)
    trial_ms.update({f"{v.name}/{v.threads}": 1e3 * s for v, s in seconds.items()})
    return min(seconds, key=seconds.__getitem__)


# -- the trial update ------------------------------------------------------------------------------

def time_trial_updates(request: VariantRequest, variants: list[UpdateVariant]) -> dict[UpdateVariant, float]:
    """Median seconds of a DQN-shaped update of each variant, as DQNAgent.update runs it: two batches of
    random uint8 frames (observations, next observations) put in the variant's memory format and scaled,
    the target and online passes on the next ones, the online pass on the first, the auxiliary head, the
    loss's backward, gradient-norm clipping and a fused Adam step (replay sampling and the DrQ shift, on
    uint8 before the format and the same for every variant, are left out). The variants take turns, so a
    passing load slows them all alike; one whose warm-up is TRIAL_ABANDON_RATIO times slower than the
    fastest warm-up is not timed further."""
    updates = {v: _trial_update(request, v) for v in variants}
    warm: dict[UpdateVariant, float] = {}
    for _ in range(TRIAL_WARMUP):
        for v, update in updates.items():
            warm[v] = _timed_call(update, v.threads)
    floor = min(warm.values())
    times: dict[UpdateVariant, list[float]] = {v: [] for v in updates if warm[v] <= TRIAL_ABANDON_RATIO * floor}
    for _ in range(TRIAL_ITERS):
        for v in times:
            times[v].append(_timed_call(updates[v], v.threads))
    medians = {v: sorted(t)[len(t) // 2] for v, t in times.items()}
    return {**{v: warm[v] for v in updates if v not in times}, **medians}


def _timed_call(call: Callable[[], None], threads: int) -> float:
    torch.set_num_threads(threads)
    start = time.perf_counter()
    call()
    return time.perf_counter() - start


def _trial_update(request: VariantRequest, variant: UpdateVariant) -> Callable[[], None]:
    """One trial update of `variant` as a call (its networks, optimizer and batch made once)."""
    fmt = torch.channels_last if variant.channels_last else torch.contiguous_format
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        online = get_network(request.network, request.n_actions, request.observation).to(memory_format=fmt)
        target = copy.deepcopy(online).requires_grad_(False)
        aux_head = torch.nn.Linear(online.feature_size, request.aux_dim) if request.aux_dim else None
        trained = [*online.parameters(), *(aux_head.parameters() if aux_head is not None else [])]
        optimizer = torch.optim.Adam(trained, lr=1e-4, fused=True)
        b = request.batch_size
        obs_u8, next_u8 = (torch.randint(0, 256, (b, *request.observation.shape), dtype=torch.uint8)
                           for _ in range(2))
        joints = torch.rand(b, request.observation.joints) if request.observation.joints else None
        actions = torch.randint(0, request.n_actions, (b, 1))
        aux = torch.randn(b, request.aux_dim) if request.aux_dim else None

    def update() -> None:
        obs = scaled_pixels(obs_u8.contiguous(memory_format=fmt), variant.bf16)
        next_obs = scaled_pixels(next_u8.contiguous(memory_format=fmt), variant.bf16)
        with torch.no_grad():
            y = target.q_of_pixels(next_obs, variant.bf16, joints)
            best = online.q_of_pixels(next_obs, variant.bf16, joints).argmax(dim=1, keepdim=True)
            y = y.gather(1, best)
        features = online.features_of_pixels(obs, variant.bf16, joints)
        loss = F.smooth_l1_loss(online.out(features).gather(1, actions), y)
        if aux_head is not None:
            loss = loss + F.mse_loss(aux_head(features), aux)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trained, 10.0)
        optimizer.step()

    return update


@functools.cache
def bf16_runs() -> bool:
    """Whether this torch build runs a bfloat16-autocast convolution on the CPU at all (probed once)."""
    try:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = F.conv2d(torch.ones(1, 1, 4, 4), torch.ones(1, 1, 2, 2))
    except (RuntimeError, TypeError):
        return False
    return out.dtype == torch.bfloat16


# -- the cache -------------------------------------------------------------------------------------

def default_cache_dir() -> Path:
    """$REACH_STACK_CACHE_DIR, else $XDG_CACHE_HOME/reach-stack, else ~/.cache/reach-stack."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "reach-stack"


class UpdateVariantCache:
    """Timed-trial results by key, in one JSON file. Read and write problems warn; they never raise."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    @classmethod
    def default(cls) -> UpdateVariantCache:
        """The user's cache file (default_cache_dir())."""
        return cls(default_cache_dir() / CACHE_FILE)

    def get(self, key: str) -> CachedTrial | None:
        """The cached trial for `key`, or None (not cached, or an unreadable entry)."""
        entry = self._entries().get(key)
        if entry is None:
            return None
        try:
            variant = UpdateVariant(bool(entry["bf16"]), bool(entry["channels_last"]), int(entry["threads"]))
            trial_ms = {str(k): float(v) for k, v in dict(entry.get("trial_ms", {})).items()}
            load = float(entry.get("load_per_core", 0.0))
        except (KeyError, TypeError, ValueError):
            log.warning("ignoring a malformed entry in the update-variant cache %s: it is timed again", self.path)
            return None
        if variant.threads < 1:
            return None
        return CachedTrial(variant, trial_ms, load)

    def put(self, key: str, variant: UpdateVariant, trial_ms: Mapping[str, float], load_per_core: float = 0.0) -> None:
        """Store `key`'s result (the whole file rewritten atomically; a corrupt one is replaced)."""
        entries = self._entries()
        entries[key] = {"bf16": variant.bf16, "channels_last": variant.channels_last, "threads": variant.threads,
                        "trial_ms": {k: round(v, 3) for k, v in trial_ms.items()},
                        "load_per_core": round(load_per_core, 3)}
        payload = {"format": CACHE_FORMAT, "version": CACHE_VERSION, "entries": entries}
        try:
            atomic_write_text(self.path, json.dumps(payload, indent=1, sort_keys=True))
        except OSError as exc:
            log.warning("could not write the update-variant cache %s (%s): the trial runs again next time",
                        self.path, exc)

    def _entries(self) -> dict[str, Any]:
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return {}
        except OSError as exc:
            log.warning("cannot read the update-variant cache %s (%s): ignoring it", self.path, exc)
            return {}
        try:
            data = json.loads(text)
            if data.get("format") != CACHE_FORMAT or data.get("version") != CACHE_VERSION:
                raise ValueError("not an update-variant cache of this version")
            entries = data["entries"]
            if not isinstance(entries, dict):
                raise ValueError("its entries are not a mapping")
            return entries
        except (ValueError, KeyError, AttributeError, TypeError) as exc:
            log.warning("the update-variant cache %s is corrupt (%s): ignoring it; it is rebuilt", self.path, exc)
            return {}
