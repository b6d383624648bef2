"""Value ranges of MIT-mode motor models: what the 16/12-bit fields of a frame span.

A model's ranges are the drive's PMAX/VMAX/TMAX (and KP/KD) settings: the codec maps
[min, max] linearly onto the unsigned field. They are drive *configuration*, so the
built-in defaults below can be overridden or extended from a JSON file
(`load_models_file`) or inline in a joint-map calibration file.

Sources of the defaults (rad, rad/s, N·m at the motor output):
- Damiao DM-J4310/J4340/J8009: Damiao/Seeed Studio spec table, "default PMAX/VMAX/TMAX"
  (12.5/30/10, 12.5/8/28, 12.5/45/54); feedback with error nibble and two temperatures.
- CubeMars AK80-9/AK70-10/AK10-9: CubeMars AK-series driver manual, MIT-mode table
  (P ±12.5, V ±50, T ±18/±25/±65); feedback with temperature and error byte.
- Xiaomi CyberGear (and Robstride-style drives in MIT mode): P ±4π, V ±30, T ±12;
  plain 6-byte MIT feedback (id, p, v, t).
KP 0..500 and KD 0..5 for all of them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from hal.can.errors import MotorModelError


@dataclass(frozen=True)
class MotorModel:
    """Field ranges of one motor model and the layout of its feedback frame.

    `feedback_layout` names a layout of the codec (for MIT: "mit", "damiao", "cubemars").
    """

    name: str
    p_min_rad: float
    p_max_rad: float
    v_min_rad_s: float
    v_max_rad_s: float
    t_min_nm: float
    t_max_nm: float
    kp_min: float = 0.0
    kp_max: float = 500.0
    kd_min: float = 0.0
    kd_max: float = 5.0
    feedback_layout: str = "mit"
    source: str = ""

    def __post_init__(self) -> None:
        for lo, hi in (
            ("p_min_rad", "p_max_rad"),
            ("v_min_rad_s", "v_max_rad_s"),
            ("t_min_nm", "t_max_nm"),
            ("kp_min", "kp_max"),
            ("kd_min", "kd_max"),
        ):
            a, b = getattr(self, lo), getattr(self, hi)
            if not (
                isinstance(a, int | float)
                and isinstance(b, int | float)
                and math.isfinite(a)
                and math.isfinite(b)
            ):
                raise MotorModelError(
                    f"motor model '{self.name}': {lo}/{hi} must be finite numbers, got {a!r}/{b!r}"
                )
            if a >= b:
                raise MotorModelError(f"motor model '{self.name}': {lo} ({a}) must be below {hi} ({b})")

    def range_of(self, field_name: str) -> tuple[float, float]:
        """(min, max) of a command field: 'p', 'v', 't', 'kp' or 'kd'."""
        return _RANGE_KEYS[field_name](self)

    @property
    def speed_limit_rad_s(self) -> float:
        """Largest |velocity| the frame can carry [rad/s]."""
        return min(abs(self.v_min_rad_s), abs(self.v_max_rad_s))


_RANGE_KEYS = {
    "p": lambda m: (m.p_min_rad, m.p_max_rad),
    "v": lambda m: (m.v_min_rad_s, m.v_max_rad_s),
    "t": lambda m: (m.t_min_nm, m.t_max_nm),
    "kp": lambda m: (m.kp_min, m.kp_max),
    "kd": lambda m: (m.kd_min, m.kd_max),
}


def _symmetric(name: str, p: float, v: float, t: float, layout: str, source: str) -> MotorModel:
    return MotorModel(name, -p, p, -v, v, -t, t, feedback_layout=layout, source=source)


_DAMIAO = "Damiao/Seeed Studio DM-J series spec table (default PMAX/VMAX/TMAX)"
_CUBEMARS = "CubeMars AK-series driver manual, MIT mode ranges"
_CYBERGEAR = "Xiaomi CyberGear micromotor manual (Robstride-style MIT ranges)"

_BUILTIN: tuple[MotorModel, ...] = (
    _symmetric("dm4310", 12.5, 30.0, 10.0, "damiao", _DAMIAO),
    _symmetric("dm4340", 12.5, 8.0, 28.0, "damiao", _DAMIAO),
    _symmetric("dm8009", 12.5, 45.0, 54.0, "damiao", _DAMIAO),
    _symmetric("ak80-9", 12.5, 50.0, 18.0, "cubemars", _CUBEMARS),
    _symmetric("ak70-10", 12.5, 50.0, 25.0, "cubemars", _CUBEMARS),
    _symmetric("ak10-9", 12.5, 50.0, 65.0, "cubemars", _CUBEMARS),
    _symmetric("cybergear", 4.0 * math.pi, 30.0, 12.0, "mit", _CYBERGEAR),
)

_REGISTRY: dict[str, MotorModel] = {m.name: m for m in _BUILTIN}


def register_model(model: MotorModel) -> None:
    """Add (or replace) a motor model under its name."""
    _REGISTRY[model.name] = model


def list_models() -> list[str]:
    """Names of all registered motor models, sorted."""
    return sorted(_REGISTRY)


def get_model(name: str, extra: Mapping[str, MotorModel] | None = None) -> MotorModel:
    """The model called `name`, looked up first in `extra`, then in the registry.

    Raises MotorModelError listing the known names.
    """
    if extra and name in extra:
        return extra[name]
    try:
        return _REGISTRY[name]
    except KeyError:
        known = sorted(set(_REGISTRY) | set(extra or ()))
        raise MotorModelError(
            f"unknown motor model '{name}'; known models: {', '.join(known)} "
            "(add one with hal.can.motor_models.register_model or a 'motor_models' file section)"
        ) from None


def model_from_dict(data: Mapping[str, Any]) -> MotorModel:
    """Build a MotorModel from a JSON-like mapping; raises MotorModelError naming bad keys."""
    if not isinstance(data, Mapping):
        raise MotorModelError(f"a motor model must be a JSON object, got {type(data).__name__}")
    allowed = {f.name for f in fields(MotorModel)}
    unknown = set(data) - allowed
    if unknown:
        raise MotorModelError(
            f"motor model {data.get('name', '?')!r}: unknown keys {sorted(unknown)}; "
            f"valid keys: {sorted(allowed)}"
        )
    try:
        return MotorModel(**data)
    except TypeError as exc:
        raise MotorModelError(f"motor model {data.get('name', '?')!r}: {exc}") from None


def model_to_dict(model: MotorModel) -> dict[str, Any]:
    """A JSON-ready mapping of a model (inverse of `model_from_dict`)."""
    return asdict(model)


def load_models_file(path: str | Path, register: bool = True) -> dict[str, MotorModel]:
    """Read models from a JSON file `{"motor_models": [{...}, ...]}`; register them if asked.

    Raises MotorModelError when the file is missing, not JSON, or a model is invalid.
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise MotorModelError(f"motor model file '{p}' does not exist") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise MotorModelError(f"motor model file '{p}' cannot be read as JSON: {exc}") from None
    entries = data.get("motor_models") if isinstance(data, dict) else None
    if not isinstance(entries, list):
        raise MotorModelError(f"motor model file '{p}' needs a list under the key 'motor_models'")
    models = {m.name: m for m in map(model_from_dict, entries)}
    if register:
        for model in models.values():
            register_model(model)
    return models
