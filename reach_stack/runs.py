"""Run folders: resolved config, metrics CSVs, checkpoints and plots of one training run.

Layout of a run folder:

    config.json            the resolved training, agent and env config (what --resume reuses)
    metrics.csv            one row per 500-step epoch (average reward, success, loss, speed)
    eval.csv               one row per evaluation (success rate, final distances)
    checkpoints/latest.pt  the newest policy; best.pt the best evaluated one
    state/                 training state + the replay buffer saved with it, for --resume (each written
                           atomically; the state names its replay file, replay-<env steps>.npz)
    reward_curve.png       average reward per epoch (the paper's Fig. 1), success rate
    eval_summary.json      the final evaluation
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import re
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from policies.errors import PolicyError
from reach_stack.errors import ReachError
from robots.files import atomic_write_text


def replay_name(env_steps: int) -> str:
    """The file name of the replay buffer saved with the training state of `env_steps`."""
    return f"replay-{env_steps}.npz"


LEGACY_REPLAY = "replay.npz"
"""The replay file of runs saved before the training state named its replay file."""

REPLAY_NAME = re.compile(r"replay(-\d+)?\.npz")
"""The names a run's replay files have (`replay_name`, LEGACY_REPLAY): nothing else is read or removed."""


class RunFolder:
    """A training run's folder; `create` refuses to reuse one unless resuming."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)

    @classmethod
    def create(cls, path: str | os.PathLike[str], resume: bool) -> RunFolder:
        """Open `path` for a new run (must be new or empty) or for `resume` (must hold a run).

        Raises ReachError with what to do when the folder exists, is not writable, or lacks a run.
        """
        run = cls(path)
        if resume:
            if not run.config_path.is_file():
                raise ReachError(f"cannot resume: {run.path} holds no run (no config.json); "
                                 "drop --resume to start a new run there")
            return run
        if run.path.exists() and any(run.path.iterdir()):
            raise ReachError(f"run folder {run.path} already exists and is not empty; "
                             "pass --resume to continue it or choose another --out")
        try:
            (run.path / "checkpoints").mkdir(parents=True, exist_ok=True)
            (run.path / "state").mkdir(exist_ok=True)
        except OSError as exc:
            raise ReachError(f"cannot create run folder {run.path}: {exc.strerror}; "
                             "choose a writable --out") from exc
        if not os.access(run.path, os.W_OK):
            raise ReachError(f"run folder {run.path} is not writable; choose another --out")
        return run

    # paths
    @property
    def config_path(self) -> Path:
        return self.path / "config.json"

    @property
    def latest_checkpoint(self) -> Path:
        return self.path / "checkpoints" / "latest.pt"

    @property
    def best_checkpoint(self) -> Path:
        return self.path / "checkpoints" / "best.pt"

    @property
    def training_state(self) -> Path:
        return self.path / "state" / "training.pt"

    def replay_file(self, name: object) -> Path:
        """The replay file `name` in the state folder (`replay_name` gives the one saved at a step).
        Raises ReachError for anything but a replay file name (a state file that was edited)."""
        if not isinstance(name, str) or not REPLAY_NAME.fullmatch(name):
            raise ReachError(f"the training state in {self.path / 'state'} names the replay file {name!r}, "
                             "which is not a replay file name; the state was altered: delete the state "
                             "folder to train this run again from its start")
        return self.path / "state" / name

    def replay_files(self) -> list[Path]:
        """Every replay file in the state folder (the current one and any left by an interrupted save)."""
        folder = self.path / "state"
        return sorted(p for p in folder.glob("replay*.npz") if REPLAY_NAME.fullmatch(p.name))

    # config
    def write_config(self, config: Mapping[str, Any]) -> None:
        """Write config.json atomically. Raises ReachError, writing nothing, for a NaN/inf value (JSON has none)."""
        where = _non_finite(config)
        if where is not None:
            raise ReachError(f"cannot write {self.config_path}: {where} is not a finite number, which JSON cannot "
                             "hold; give it a finite value")
        atomic_write_text(self.config_path,
                          json.dumps(config, indent=2, sort_keys=True, default=str, allow_nan=False))

    def read_config(self, sections: Mapping[str, type] | None = None,
                    upgrade: Callable[[dict[str, Any]], dict[str, Any]] | None = None) -> dict[str, Any]:
        """The stored config.json, checked: strict JSON (no NaN/Infinity), an object, and each of `sections`
        (name -> dataclass, e.g. {"train": TrainConfig}) an object that builds that dataclass with values of
        its fields' types, after `upgrade` (e.g. `reach_stack.train.stored_run_config`) has mapped an older
        layout to this version's. Reads only.

        Raises ReachError naming the file and what is wrong in it.
        """
        path = self.config_path
        try:
            config = json.loads(path.read_text(encoding="utf-8"), parse_constant=_refuse_constant)
        except OSError as exc:
            raise _bad_config(path, f"it cannot be read ({exc.strerror or exc})") from None
        except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, a NaN/Infinity token
            raise _bad_config(path, f"it is not JSON ({exc})" if path.stat().st_size else "it is empty") from None
        if not isinstance(config, dict):
            raise _bad_config(path, f"it holds a JSON {type(config).__name__}, not an object")
        if upgrade is not None:
            try:
                config = upgrade(config)
            except (ValueError, PolicyError) as exc:
                raise _bad_config(path, str(exc)) from None
        for name, cls in (sections or {}).items():
            problem = _section_problem(config.get(name), cls)
            if problem is not None:
                raise _bad_config(path, f"its \"{name}\" section {problem}")
        return config

    def write_json(self, name: str, data: Mapping[str, Any]) -> Path:
        """Write `name` (e.g. eval_summary.json) atomically; NaN/inf values are written as null."""
        path = self.path / name
        return atomic_write_text(path, json.dumps(_finite_or_null(data), indent=2, default=str, allow_nan=False))


def _refuse_constant(token: str) -> Any:
    raise ValueError(f"{token} is not a JSON number")


def _bad_config(path: Path, problem: str) -> ReachError:
    return ReachError(f"cannot resume from {path}: {problem}. It is not a run config this reach-stack wrote; "
                      f"nothing in {path.parent} was changed: restore its config.json, or start a new run "
                      "with another --out")


def _non_finite(data: Any, where: str = "") -> str | None:
    """The dotted key of the first NaN/inf float in nested dicts and lists (None: there is none)."""
    if isinstance(data, float) and not math.isfinite(data):
        return f"{where or 'the value'} = {data}"
    items = data.items() if isinstance(data, Mapping) else enumerate(data) if isinstance(data, list | tuple) else ()
    for key, value in items:
        found = _non_finite(value, f"{where}.{key}" if where else str(key))
        if found is not None:
            return found
    return None


def _finite_or_null(data: Any) -> Any:
    if isinstance(data, float) and not math.isfinite(data):
        return None
    if isinstance(data, Mapping):
        return {key: _finite_or_null(value) for key, value in data.items()}
    if isinstance(data, list | tuple):
        return [_finite_or_null(value) for value in data]
    return data


def _section_problem(section: Any, cls: type) -> str | None:
    """Why `section` cannot build the dataclass `cls` (None: it can)."""
    if not isinstance(section, dict):
        return "is missing" if section is None else f"is a JSON {type(section).__name__}, not an object"
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(section) - set(names))
    if unknown:
        return f"has keys this reach-stack does not know: {', '.join(unknown)}"
    for key, value in section.items():
        if not _has_type(value, hints[key]):
            return f"has {key} = {value!r}, expected {_type_name(hints[key])}"
    try:
        cls(**section)
    except (TypeError, ValueError, ReachError, PolicyError) as exc:
        return f"is not valid: {exc}"
    return None


def _has_type(value: Any, hint: Any) -> bool:
    """Whether a JSON value fits a field annotation (int, float, bool, str, None, unions and Literals of
    these; other annotations are left to the dataclass's own checks)."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_has_type(value, arg) for arg in typing.get_args(hint))
    if origin is typing.Literal:
        return value in typing.get_args(hint)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    return True


def _type_name(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(arg) for arg in typing.get_args(hint))
    if origin is typing.Literal:
        return "one of " + ", ".join(map(repr, typing.get_args(hint)))
    return "null" if hint is type(None) else getattr(hint, "__name__", None) or str(hint)


class CsvLog:
    """Append-only CSV with a fixed header; `truncate_after` drops rows past a resumed step."""

    def __init__(self, path: Path, fields: list[str]) -> None:
        self.path, self.fields = path, fields
        if not path.exists():
            with path.open("w", newline="") as f:
                csv.writer(f).writerow(fields)
        elif (header := self._header()) != fields:
            if not set(header) <= set(fields):
                raise ReachError(f"{path} has columns this version does not write "
                                 f"({', '.join(sorted(set(header) - set(fields)))}): resume it with the version "
                                 "that made it, or start a new run")
            # a run of an older version resumed: rewrite its rows under today's header (new columns empty),
            # so that appended rows line up with the header
            self._rewrite(self.rows())

    def _header(self) -> list[str]:
        with self.path.open(newline="") as f:
            return next(csv.reader(f), [])

    def _rewrite(self, rows: list[dict[str, str]]) -> None:
        text = io.StringIO(newline="")
        writer = csv.DictWriter(text, self.fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_text(self.path, text.getvalue())

    def append(self, row: Mapping[str, Any]) -> None:
        """Add one row (missing fields empty) and flush it to disk."""
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, self.fields, extrasaction="ignore").writerow(row)

    def rows(self) -> list[dict[str, str]]:
        """All rows as dicts of strings."""
        with self.path.open(newline="") as f:
            return list(csv.DictReader(f))

    def truncate_after(self, step: int) -> None:
        """Keep only rows with `step` <= step (after a resume from an older checkpoint)."""
        self._rewrite([r for r in self.rows() if int(float(r["step"])) <= step])
