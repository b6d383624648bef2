"""Finding motors on a bus: which ids answer, in which protocol, firmware and control mode.

A `Prober` knows one protocol family's way of asking (the typed seam): probers are registered by
name with the joint-map codecs whose motors they find, lazily imported like the codecs:

- "damiao" (passive, hal.can.probers): Damiao register reads on 0x7FF; control mode, firmware and
  hardware version, PMAX/VMAX/TMAX (and so the motor model), feedback id. Read-only.
- "mit" (hal.can.probers): a disable frame to each id; every MIT drive answers with feedback, so
  it finds CubeMars and CyberGear drives too and gives the raw feedback (the position once the
  model is known). Not passive: a drive that answers goes limp.

- "cia402" (passive, hal.can.cia402.probe): SDO reads through canopen's SDO client: device type
  0x1000 (protocol "cia402", or "canopen" for another profile), device name 0x1008 (model),
  hardware / software version 0x1009 / 0x100A, mode of operation display 0x6061 ("csp" is 8).

A further protocol family plugs in the same way, with `register_prober(name, "module:Class",
codecs=(...), required_mode=...)`.

`scan` merges what the probers found per id; `check_modes` is the read-only mode check a CanArm
runs at connect (raises MotorModeError); the joint-map check is hal.can.check.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, fields, replace
from typing import Protocol

import can

from hal.can.errors import FrameError, MotorModeError, UnknownProberError
from hal.can.joint_map import JointMap
from hal.can.motor_models import MotorModel, get_model, list_models

log = logging.getLogger(__name__)

_RANGE_TOLERANCE = 1e-3  # relative tolerance when matching a drive's PMAX/VMAX/TMAX to a motor model


@dataclass(frozen=True)
class MotorInfo:
    """What the probers learnt of one motor id; None where its protocol does not say.

    protocol: the frames it answered ("mit", "cia402"); family: the maker's variant ("damiao").
    control_mode: the drive's mode ("mit", "pos_vel", "vel", "pos_force"; "csp" for CiA 402).
    model: registered motor model(s) whose ranges match what the drive reports ("dm4340").
    ranges: PMAX [rad], VMAX [rad/s], TMAX [N·m] read from the drive.
    feedback: the raw payload of its answer to an MIT frame; position_rad: motor side [rad].
    """

    motor_id: int
    protocol: str
    found_by: tuple[str, ...] = ()
    feedback_id: int | None = None
    family: str | None = None
    control_mode: str | None = None
    model: str | None = None
    firmware: str | None = None
    hardware: str | None = None
    ranges: tuple[float, float, float] | None = None
    feedback: bytes | None = None
    position_rad: float | None = None

    def merged(self, other: MotorInfo) -> MotorInfo:
        """This info with its None fields filled from `other` (same id); found_by joined."""
        if other.motor_id != self.motor_id:
            raise ValueError(f"cannot merge motor id {other.motor_id} into {self.motor_id}")
        filled = {f.name: getattr(other, f.name) for f in fields(self)
                  if getattr(self, f.name) is None and getattr(other, f.name) is not None}
        found = self.found_by + tuple(n for n in other.found_by if n not in self.found_by)
        return replace(self, **filled, found_by=found)


class Prober(Protocol):
    """One protocol family's way of finding motors on a bus.

    name: registry name. protocol: the protocol its motors speak. passive: probing changes no drive's
    state (read-only), so it may run at connect. how_to_switch: what to tell a user whose drive is in
    another mode.
    """

    name: str
    protocol: str
    passive: bool
    how_to_switch: str

    def reads_mode_of(self, model: MotorModel) -> bool:
        """True when drives of `model` tell this prober their control mode."""
        ...

    def probe(self, bus: can.BusABC, ids: Sequence[int], timeout_s: float, detail: bool = True) -> dict[int, MotorInfo]:
        """MotorInfo per id in `ids` that answered within `timeout_s` [s] (per request round).

        detail False: only what a mode check needs. Raises CanBusError when the bus refuses a frame.
        """
        ...


@dataclass(frozen=True)
class ProberEntry:
    """A registered prober: a factory (or 'module:Class') and the joint-map codecs it serves."""

    factory: str | Callable[[], Prober]
    codecs: tuple[str, ...]


_PROBERS: dict[str, ProberEntry] = {
    "damiao": ProberEntry("hal.can.probers:DamiaoProber", ("mit",)),
    "cia402": ProberEntry("hal.can.cia402.probe:Cia402Prober", ("cia402",)),
    "mit": ProberEntry("hal.can.probers:MitProber", ("mit",)),
}
REQUIRED_MODES: dict[str, str] = {"mit": "mit", "cia402": "csp"}
"""The control mode a joint-map codec drives its motors in."""


def register_prober(name: str, factory: str | Callable[[], Prober], codecs: Iterable[str],
                    required_mode: str | None = None) -> None:
    """Register a prober for the motors of `codecs`; `required_mode`: the mode those codecs need."""
    codecs = tuple(codecs)
    _PROBERS[name] = ProberEntry(factory, codecs)
    if required_mode is not None:
        for codec in codecs:
            REQUIRED_MODES[codec] = required_mode


def list_probers() -> list[str]:
    """Registered prober names, in probing order (passive register reads before frames that act)."""
    return list(_PROBERS)


def get_prober(name: str) -> Prober:
    """A new prober. Raises UnknownProberError listing the registered names."""
    try:
        entry = _PROBERS[name]
    except KeyError:
        raise UnknownProberError(f"unknown prober '{name}'; registered probers: {', '.join(_PROBERS)}") from None
    factory = entry.factory
    if isinstance(factory, str):
        module_name, class_name = factory.split(":")
        factory = getattr(importlib.import_module(module_name), class_name)
        _PROBERS[name] = replace(entry, factory=factory)
    return factory()


def probers_for(codec: str) -> list[Prober]:
    """The probers of a joint-map codec's motors, in probing order."""
    return [get_prober(name) for name, entry in _PROBERS.items() if codec in entry.codecs]


def scan(bus: can.BusABC, ids: Sequence[int], probers: Sequence[Prober] | None = None,
         timeout_s: float = 0.05, passive_only: bool = False) -> list[MotorInfo]:
    """Every motor among `ids` that answered one of `probers` (default: all registered), by id.

    Positions are filled in where the motor model is known (from the drive's ranges).
    Raises CanBusError when the bus refuses a probe frame.
    """
    chosen = list(probers) if probers is not None else [get_prober(n) for n in list_probers()]
    found: dict[int, MotorInfo] = {}
    for prober in chosen:
        if passive_only and not prober.passive:
            continue
        for motor_id, info in prober.probe(bus, ids, timeout_s).items():
            found[motor_id] = found[motor_id].merged(info) if motor_id in found else info
        drain(bus)
    return [_with_position(found[i]) for i in sorted(found)]


def matching_models(ranges: tuple[float, float, float], feedback_layout: str) -> list[str]:
    """Registered motor models of `feedback_layout` whose PMAX/VMAX/TMAX equal `ranges`."""
    out = []
    for name in list_models():
        model = get_model(name)
        if model.feedback_layout == feedback_layout and ranges_match(ranges, model):
            out.append(name)
    return out


def ranges_match(ranges: tuple[float, float, float], model: MotorModel) -> bool:
    """True when a drive's (PMAX, VMAX, TMAX) are `model`'s upper range ends."""
    expected = (model.p_max_rad, model.v_max_rad_s, model.t_max_nm)
    return all(abs(a - b) <= _RANGE_TOLERANCE * max(1.0, abs(b)) for a, b in zip(ranges, expected, strict=True))


def decode_position(info: MotorInfo, model: MotorModel) -> float | None:
    """Motor-side position [rad] of an MIT answer decoded with `model` (None if it does not decode)."""
    from hal.can.codec import get_codec

    if info.feedback is None:
        return info.position_rad
    try:
        return get_codec("mit", model).decode_feedback(info.feedback).position_rad
    except FrameError:
        return None


def _with_position(info: MotorInfo) -> MotorInfo:
    if info.position_rad is not None or info.feedback is None or info.model is None:
        return info
    return replace(info, position_rad=decode_position(info, get_model(info.model.split(",")[0])))


def drain(bus: can.BusABC) -> int:
    """Read and drop every frame waiting on `bus` (late answers to probes); returns how many."""
    n = 0
    while bus.recv(timeout=0) is not None:
        n += 1
    return n


def check_modes(bus: can.BusABC, joint_map: JointMap, timeout_s: float, strict: bool = False,
                where: str = "the bus") -> dict[str, str]:
    """Read each mapped motor's control mode where its family tells it (passive probers only).

    Returns {joint: mode} of the motors that answered. Raises MotorModeError naming every motor in
    another mode than the codec needs, and, when `strict`, every motor whose family tells its mode
    but that did not answer (otherwise those are logged as a WARNING).
    """
    required = REQUIRED_MODES.get(joint_map.codec)
    if required is None:
        return {}
    modes: dict[str, str] = {}
    wrong, silent, hints = [], [], set()
    for prober in probers_for(joint_map.codec):
        readable = [jm for jm in joint_map.joints if prober.passive and prober.reads_mode_of(jm.motor_model)]
        if not readable:
            continue
        infos = prober.probe(bus, [jm.motor_id for jm in readable], timeout_s, detail=False)
        for jm in readable:
            info = infos.get(jm.motor_id)
            if info is None or info.control_mode is None:
                silent.append(f"motor id {jm.motor_id} (joint '{jm.joint}')")
                continue
            modes[jm.joint] = info.control_mode
            if info.control_mode != required:
                wrong.append(f"motor id {jm.motor_id} (joint '{jm.joint}') is in {info.control_mode} mode")
                hints.add(prober.how_to_switch)
        drain(bus)
    if wrong:
        raise MotorModeError(
            f"{'; '.join(wrong)} on {where}; this arm drives its motors in {required} mode, and a drive in another "
            f"mode misreads its frames. {' '.join(sorted(hints))} Then connect again "
            "(`reach-stack can check --joint-map FILE` checks every motor)")
    if silent:
        message = (f"{', '.join(silent)} did not say their control mode within {timeout_s} s on {where} (firmware "
                   "without register reads, or the drive is off)")
        if strict:
            raise MotorModeError(f"{message}; mode_check='strict' refuses to connect. Check the drives, or use "
                                 "mode_check='lenient' to connect anyway")
        log.warning("%s; connecting without knowing their mode", message)
    return modes
