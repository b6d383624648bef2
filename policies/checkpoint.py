"""Checkpoints: policy weights with metadata and a checksum, full training state, replay data.

Files are written atomically (temp file in the same folder, fsync, os.replace), so a crash or
SIGKILL leaves either the old file or the new one, never a partial one. Loading uses
`torch.load(..., weights_only=True)`: files hold only tensors and plain python types.

A policy checkpoint is `{"format", "format_version", "metadata", "weights", "checksum"}` where
checksum is the SHA-256 of the format, its version, the metadata and the weights' names, dtypes,
shapes and bytes. A training-state file (for --resume) holds the agent's `training_state()` the same
way, with "state" for "weights"; the replay buffer, being large, goes to a separate .npz file.
Every metadata field is also checked against its range on load (`validate_metadata`).

Format version 1 files (the checksum covers the weights or state only) are still read: their
metadata is checked by range only, and a WARNING says so. `upgrade_checkpoint` re-saves one in the
current format with the same weights.

The metadata holds the policy's `ObservationSpec` (`CheckpointMetadata.observation`), stored as its plain
table: frames, height, width, dtype, color and, for a policy that reads joint angles, joints. Every readable
file of either version, the shipped `reach_stack/pretrained/*.pt` among them, gives its spec from that table
as it is stored (no joints key: pixels only), so none needs re-saving; the checksum covers the table as stored.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import logging
import math
import os
import pickle
import re
import shutil
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

from policies.agent import DQNAgent
from policies.errors import CheckpointError, ObservationError, ReplayError
from policies.networks import QNetwork, get_network, list_networks
from policies.observation import OBSERVATION_SPEC, ObservationSpec
from policies.replay import ReplayBuffer
from robots.catalogue import list_robots
from robots.files import atomic_write as _atomic_write
from robots.user_robot import NAME_PATTERN  # user robots' names; action sets, presets, rewards alike ('fine+noop')

log = logging.getLogger(__name__)

POLICY_FORMAT = "reach-stack-policy"
TRAINING_FORMAT = "reach-stack-training-state"
REPLAY_FORMAT = "reach-stack-replay"
FORMAT_VERSION = 2
"""Version 2: the checksum covers the format, version and metadata as well as the weights (or state)."""
WEIGHTS_ONLY_VERSION = 1
"""The older version still read: its checksum covers the weights (or state) only."""
READABLE_VERSIONS = (WEIGHTS_ONLY_VERSION, FORMAT_VERSION)
DISTRIBUTION = "reach-stack"
UNKNOWN_VERSION = "0+unknown"


def code_version() -> str:
    """The installed reach-stack version (robots, hal, policies, reach_stack ship together)."""
    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        return UNKNOWN_VERSION


@dataclass(frozen=True)
class CheckpointMetadata:
    """What a policy was trained for; `load_checkpoint(expect=...)` compares these fields.

    observation: the spec of what the policy reads (a plain table is read with `ObservationSpec.from_dict`).
    Raises CheckpointError for an observation table that is not a spec.
    """

    robot: str
    action_set: str
    n_actions: int
    network: str
    preset: str = ""
    link_scale: float = 1.0  # link-length factor of the robot description (1 = nominal)
    env_steps: int = 0
    observation: ObservationSpec = OBSERVATION_SPEC
    code_version: str = field(default_factory=code_version)
    extra: dict[str, Any] = field(default_factory=dict)  # free-form: tensors and plain python types

    def __post_init__(self) -> None:
        if isinstance(self.observation, ObservationSpec):
            return
        try:
            object.__setattr__(self, "observation", ObservationSpec.from_dict(self.observation))
        except ObservationError as exc:
            raise CheckpointError(f"metadata field 'observation' is {_shown(self.observation)}, expected "
                                  f"{_OBSERVATION_RULE} ({exc})") from None

    def to_dict(self) -> dict[str, Any]:
        """Plain-python form, as stored (the observation as `ObservationSpec.to_dict`)."""
        return {**asdict(self), "observation": self.observation.to_dict()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CheckpointMetadata:
        """Rebuild from `to_dict()` and `validate_metadata` it.

        Raises CheckpointError for missing or unknown fields, or a field out of its range.
        """
        if not isinstance(data, Mapping):
            raise CheckpointError(f"checkpoint metadata is a {type(data).__name__}, not a table of fields")
        names = {f.name for f in fields(cls)}
        unknown = sorted(map(str, set(data) - names))
        if unknown:
            raise CheckpointError(f"checkpoint metadata has unknown fields {unknown}; fields are "
                                  f"{', '.join(sorted(names))}")
        try:
            metadata = cls(**data)
        except TypeError as exc:
            raise CheckpointError(f"checkpoint metadata is incomplete ({exc})") from exc
        validate_metadata(metadata)
        return metadata


@dataclass(frozen=True)
class Checkpoint:
    """A loaded policy: weights (a state dict) and metadata."""

    weights: dict[str, torch.Tensor]
    metadata: CheckpointMetadata

    def build_network(self) -> QNetwork:
        """The network named in the metadata with these weights, in eval mode.

        Raises CheckpointError when the weights do not fit that network (another n_actions or joints).
        """
        net = get_network(self.metadata.network, self.metadata.n_actions, self.metadata.observation)
        try:
            net.load_state_dict(self.weights)
        except RuntimeError as exc:  # missing/unexpected keys, shape mismatches
            raise CheckpointError(
                f"the weights do not fit a {self.metadata.network} network with n_actions="
                f"{self.metadata.n_actions} and {self.metadata.observation.joint_count} joint inputs, as the "
                "metadata says "
                f"({(str(exc).splitlines() or [''])[0][:200]}); the file is damaged: use an intact copy"
            ) from exc
        return net.eval()


# -- metadata ranges -----------------------------------------------------------------------------

LINK_SCALE_RANGE = (0.25, 4.0)  # link-length factors; the sensitivity study spans a few percent
MAX_SUCCESS_THRESHOLD_M = 5.0
"""[m] Past the catalogue arms' ~1 m reach every pose counts as reached, so larger is no distance on an arm
(a threshold of metres makes every episode a success, which tests use). Within the range, a changed threshold
is caught by the checksum, not by the range."""
MAX_ACTIONS = 1024
MAX_JOINT_INPUTS = 64
MAX_ENV_STEPS = 10**12
SHA256_HEX = re.compile(r"[0-9a-f]{64}")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_real(value: Any) -> bool:
    """A finite int or float (not a bool)."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _is_name(value: Any) -> bool:
    return isinstance(value, str) and NAME_PATTERN.fullmatch(value) is not None


def _is_robot(value: Any) -> bool:
    return isinstance(value, str) and (value in list_robots() or _is_name(value))


def _is_sources(value: Any) -> bool:
    """`averaged_from`: [{"env_steps": int >= 0, "checksum": SHA-256 hex}, ...]."""
    return isinstance(value, list) and all(
        isinstance(item, Mapping) and set(item) == {"env_steps", "checksum"} and _is_int(item["env_steps"])
        and item["env_steps"] >= 0 and isinstance(item["checksum"], str)
        and SHA256_HEX.fullmatch(item["checksum"]) is not None for item in value)


MAX_ZOOM = 16.0
"""The largest magnification of a zoomed view a policy file may hold."""

_OBSERVATION_RULE = (f"the observation the networks read, {OBSERVATION_SPEC.to_dict()}, with joints an integer "
                     f"count of joint inputs in [1, {MAX_JOINT_INPUTS}] or absent, and zoom a magnification in "
                     f"(1, {MAX_ZOOM:g}] or absent")


def _observation_problem(value: Any) -> str | None:
    """Why `value` is not an observation spec the networks read (None: it is one)."""
    if not isinstance(value, ObservationSpec):
        return _OBSERVATION_RULE
    if replace(value, joints=None, zoom=None) != OBSERVATION_SPEC:
        differ = [k for k, v in OBSERVATION_SPEC.to_dict().items() if value.to_dict().get(k) != v]
        return f"{_OBSERVATION_RULE} (differs in {', '.join(differ)})"
    if value.joint_count > MAX_JOINT_INPUTS or (value.zoom is not None and value.zoom > MAX_ZOOM):
        return _OBSERVATION_RULE
    return None


_Rule = tuple[Callable[[Any], bool], str]

_FIELD_RULES: dict[str, _Rule] = {
    "robot": (_is_robot, f"a robot name (catalogue: {', '.join(list_robots())}; or letters, digits, _ . + -)"),
    "action_set": (_is_name, "an action set name (letters, digits, _ . + -, e.g. 'fine+noop')"),
    "n_actions": (lambda v: _is_int(v) and 1 <= v <= MAX_ACTIONS, f"an integer in [1, {MAX_ACTIONS}]"),
    "network": (lambda v: v in list_networks(), f"one of the networks {', '.join(list_networks())}"),
    "preset": (lambda v: v == "" or _is_name(v), "a preset name or ''"),
    "link_scale": (lambda v: _is_real(v) and LINK_SCALE_RANGE[0] <= v <= LINK_SCALE_RANGE[1],
                   f"a link-length factor in [{LINK_SCALE_RANGE[0]}, {LINK_SCALE_RANGE[1]}]"),
    "env_steps": (lambda v: _is_int(v) and 0 <= v <= MAX_ENV_STEPS, f"an integer in [0, {MAX_ENV_STEPS}]"),
    "code_version": (lambda v: isinstance(v, str) and 0 < len(v) <= 64 and v.isprintable(),
                     "a version string of at most 64 printable characters"),
    "extra": (lambda v: isinstance(v, Mapping) and all(isinstance(k, str) for k in v),
              "a table with string keys"),
}

EXTRA_RULES: dict[str, _Rule] = {
    "success_threshold_m": (lambda v: _is_real(v) and 0 < v <= MAX_SUCCESS_THRESHOLD_M,
                            f"a distance [m] in (0, {MAX_SUCCESS_THRESHOLD_M}]"),
    "best_success": (lambda v: _is_real(v) and v >= -1, "a success rate, or -1 for none yet"),
    "seed": (_is_int, "an integer"),
    "targets": (_is_name, "a target mode name"),
    "reward": (_is_name, "a reward name"),
    "ema_decay": (lambda v: _is_real(v) and 0 <= v < 1, "a decay in [0, 1)"),
    "wall_s": (lambda v: _is_real(v) and v >= 0, "a duration [s] >= 0"),
    "train_wall_s": (lambda v: _is_real(v) and v >= 0, "a duration [s] >= 0"),
    "replay_file": (lambda v: v is None or isinstance(v, str), "a file name or None"),
    "averaged_from": (_is_sources, "a list of {env_steps, checksum} of the averaged checkpoints"),
}
"""The `extra` keys reach-stack writes, with their ranges; other keys are free-form."""


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def validate_metadata(metadata: CheckpointMetadata) -> None:
    """Check every field (and the known `extra` keys, EXTRA_RULES) against its range.

    Raises CheckpointError naming the first field out of range, its value and the range.
    """
    stored = {f.name: getattr(metadata, f.name) for f in fields(metadata)}
    problems = [(name, stored[name], rule) for name, (ok, rule) in _FIELD_RULES.items() if not ok(stored[name])]
    observation = _observation_problem(stored["observation"])
    if observation is not None:
        problems.append(("observation", stored["observation"], observation))
    if not problems:
        problems = [(f"extra.{key}", stored["extra"][key], rule) for key, (ok, rule) in EXTRA_RULES.items()
                    if key in stored["extra"] and not ok(stored["extra"][key])]
    if problems:
        name, value, rule = problems[0]
        raise CheckpointError(f"metadata field '{name}' is {_shown(value)}, expected {rule}")


# -- checksums -----------------------------------------------------------------------------------

def _digest(obj: Any, h: Any) -> None:
    """Feed a nested structure of tensors and plain values into hash `h` in a fixed order."""
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(obj, Mapping):
        h.update(b"{")
        for key in sorted(obj, key=repr):
            h.update(repr(key).encode())
            _digest(obj[key], h)
        h.update(b"}")
    elif isinstance(obj, list | tuple):
        h.update(b"[" if isinstance(obj, list) else b"(")
        for item in obj:
            _digest(item, h)
        h.update(b"]")
    else:
        h.update(f"{type(obj).__name__}:{obj!r};".encode())


def checksum(obj: Any) -> str:
    """SHA-256 (hex) of tensors' dtype/shape/bytes and plain values in a nested structure."""
    h = hashlib.sha256()
    _digest(obj, h)
    return h.hexdigest()


# -- atomic writes -------------------------------------------------------------------------------

def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], None]) -> Path:
    """Write a file via `write(fileobj)` atomically (robots.files.atomic_write).

    Missing folders are created. Raises CheckpointError if the path cannot be written.
    """
    try:
        return _atomic_write(path, write)
    except OSError as exc:
        raise CheckpointError(f"cannot write {path}: {exc.strerror or exc}; {_write_advice(path)}") from exc
    except RuntimeError as exc:
        if not any(sign in str(exc) for sign in _TORCH_SHORT_WRITE):
            raise
        raise CheckpointError(f"cannot write {path}: {exc}; {_write_advice(path)}") from exc


# How torch's zip writer reports a short write (a full disk); it may surface before the OSError of
# the write underneath does.
_TORCH_SHORT_WRITE = ("unexpected pos", "file write failed")


def _write_advice(path: str | os.PathLike[str]) -> str:
    """What to do after a failed write, with the free space of the disk that holds `path`."""
    folder = Path(path).parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        free_mb = shutil.disk_usage(folder).free / 1e6
    except OSError:
        return "check the folder is writable and its disk has free space, then run again"
    return (f"its disk has {free_mb:.0f} MB free: check the folder is writable, free some space "
            "(or choose another --out), then run again (a run continues with --resume; the files "
            "written before are intact)")


def _torch_save(path: str | os.PathLike[str], payload: dict[str, Any]) -> Path:
    return atomic_write(path, lambda f: torch.save(payload, f))


def _payload(file_format: str, metadata: CheckpointMetadata, body_key: str, body: Any,
             path: str | os.PathLike[str]) -> dict[str, Any]:
    """The stored form of a file, with its checksum over everything but the checksum itself.

    Raises CheckpointError (before anything is written) for metadata out of range.
    """
    try:
        validate_metadata(metadata)
    except CheckpointError as exc:
        raise CheckpointError(f"cannot write {path}: {exc}") from None
    payload = {"format": file_format, "format_version": FORMAT_VERSION, "metadata": metadata.to_dict(),
               body_key: body}
    return {**payload, "checksum": checksum(payload)}


def _torch_load(path: str | os.PathLike[str], expected_format: str) -> dict[str, Any]:
    """Load a reach-stack torch file of `expected_format` (any of READABLE_VERSIONS). Raises CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint file at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch's message goes on to suggest weights_only=False: never do that for a file from elsewhere
        found = re.search(r"GLOBAL ([\w.]+)", str(exc))
        raise CheckpointError(
            f"{path} is not a readable reach-stack checkpoint: it holds python objects other than tensors and "
            f"plain values{f' ({found.group(1)})' if found else ''}; reach-stack files never do, so it was not made by "
            "reach-stack or was altered. It was not loaded: do not load it with torch.load(weights_only=False) "
            "unless you trust where it came from (unpickling can run any code)"
        ) from exc
    except Exception as exc:  # torch raises RuntimeError, EOFError, ... for bad files
        raise CheckpointError(
            f"{path} is not a readable reach-stack checkpoint: truncated, corrupted or not made by "
            f"reach-stack ({type(exc).__name__}: {(str(exc).splitlines() or [''])[0][:200]})"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != expected_format:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"{path} is not a {expected_format} file (found {found!r})")
    if payload.get("format_version") not in READABLE_VERSIONS:
        raise CheckpointError(
            f"{path} has format version {payload.get('format_version')}; this reach-stack reads "
            f"versions {', '.join(map(str, READABLE_VERSIONS))} (use the reach-stack version that wrote it)"
        )
    return payload


def _verified(path: Path, payload: dict[str, Any], body_key: str, what: str) -> CheckpointMetadata:
    """The metadata of a loaded file whose checksum matches, validated. Raises CheckpointError."""
    body = payload.get(body_key)
    version = payload["format_version"]
    covered = body if version == WEIGHTS_ONLY_VERSION else {k: v for k, v in payload.items() if k != "checksum"}
    if not isinstance(body, dict) or payload.get("checksum") != checksum(covered):
        scope = what if version == WEIGHTS_ONLY_VERSION else f"metadata and {what}"
        raise CheckpointError(f"{path} was altered: the SHA-256 checksum over its {scope} does not match; "
                              "use an intact copy")
    try:
        metadata = CheckpointMetadata.from_dict(payload.get("metadata") or {})
    except CheckpointError as exc:
        raise CheckpointError(f"{path}: {exc}; the file is damaged or was not made by this reach-stack: use an "
                              "intact copy, or train the policy again") from None
    if version == WEIGHTS_ONLY_VERSION:
        log.warning("%s is a format version %d file: its checksum covers the %s only, so its metadata (robot, "
                    "action set, success threshold, ...) is checked against ranges but not protected; re-save it "
                    "in version %d with policies.checkpoint.upgrade_checkpoint", path, version, what, FORMAT_VERSION)
    return metadata


def _check_expected(path: Path, metadata: CheckpointMetadata, expect: Mapping[str, Any] | None) -> None:
    """Raise CheckpointError naming every `expect` field whose stored value differs."""
    if not expect:
        return
    stored = metadata.to_dict()
    unknown = sorted(set(expect) - set(stored))
    if unknown:
        raise CheckpointError(f"cannot check {unknown}: metadata fields are {', '.join(sorted(stored))}")
    differ = [f"{k}: checkpoint has {stored[k]!r}, expected {v!r}" for k, v in expect.items()
              if not _same(stored[k], v)]
    if differ:
        raise CheckpointError(f"{path} was made for another setup; " + "; ".join(differ))


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float | int) and isinstance(b, float | int) and not isinstance(a, bool):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
    return bool(a == b)


# -- policy checkpoints --------------------------------------------------------------------------

def save_checkpoint(path: str | os.PathLike[str], weights: Mapping[str, torch.Tensor],
                    metadata: CheckpointMetadata) -> Path:
    """Write policy `weights` (a state dict) with `metadata` atomically; returns the path.

    Raises CheckpointError for metadata out of range (nothing is written) or a failed write.
    """
    weights = {k: v.detach().cpu().contiguous().clone() for k, v in weights.items()}
    return _torch_save(path, _payload(POLICY_FORMAT, metadata, "weights", weights, path))


def load_checkpoint(path: str | os.PathLike[str], expect: Mapping[str, Any] | None = None) -> Checkpoint:
    """Load a policy checkpoint, verifying its checksum, its metadata's ranges and the `expect`ed fields.

    Raises CheckpointError for a missing, truncated, altered or foreign file, metadata out of range,
    or metadata that differs from `expect` (e.g. `{"robot": "rv6sl", "action_set": "paper"}`).
    """
    path = Path(path)
    payload = _torch_load(path, POLICY_FORMAT)
    metadata = _verified(path, payload, "weights", "weights")
    _check_expected(path, metadata, expect)
    return Checkpoint(weights=payload["weights"], metadata=metadata)


def upgrade_checkpoint(path: str | os.PathLike[str], out: str | os.PathLike[str] | None = None) -> Path:
    """Re-save a policy checkpoint of an older format version in FORMAT_VERSION (at `out`, default in
    place), with the same weights bit for bit. Raises CheckpointError as `load_checkpoint` does."""
    checkpoint = load_checkpoint(path)
    return save_checkpoint(path if out is None else out, checkpoint.weights, checkpoint.metadata)


# -- training state and replay --------------------------------------------------------------------

def save_training_state(path: str | os.PathLike[str], agent: DQNAgent, metadata: CheckpointMetadata) -> Path:
    """Write everything for --resume except replay data (optimizer, target, counters, RNGs).

    Raises CheckpointError for metadata out of range (nothing is written) or a failed write.
    """
    return _torch_save(path, _payload(TRAINING_FORMAT, metadata, "state", agent.training_state(), path))


def read_training_metadata(path: str | os.PathLike[str]) -> CheckpointMetadata:
    """The verified metadata of a `save_training_state` file, without restoring an agent (e.g. to find the
    replay file saved with it before `load_training_state`). Raises CheckpointError for a bad file."""
    path = Path(path)
    return _verified(path, _torch_load(path, TRAINING_FORMAT), "state", "training state")


def load_training_state(path: str | os.PathLike[str], agent: DQNAgent,
                        expect: Mapping[str, Any] | None = None) -> CheckpointMetadata:
    """Restore `agent` from `save_training_state`; returns the stored metadata.

    Load the replay buffer (if any) *before* this call: the state restores the sampling RNG.
    Raises CheckpointError (bad file, checksum, metadata out of range, `expect` mismatch) or
    PolicyError (other setup).
    """
    path = Path(path)
    payload = _torch_load(path, TRAINING_FORMAT)
    metadata = _verified(path, payload, "state", "training state")
    _check_expected(path, metadata, expect)
    agent.load_training_state(payload["state"])
    return metadata


def save_replay(path: str | os.PathLike[str], buffer: ReplayBuffer) -> Path:
    """Write the replay buffer (filled part) as an .npz, atomically."""
    arrays = {**buffer.state_dict(), "format": np.array(REPLAY_FORMAT)}
    # uncompressed: zlib took tens of seconds per save on 2 cores, stalling training
    return atomic_write(path, lambda f: np.savez(f, **arrays))


def load_replay(path: str | os.PathLike[str]) -> ReplayBuffer:
    """The buffer written by `save_replay`. Raises CheckpointError for a bad or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no replay file at {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            if "format" not in data or str(data["format"]) != REPLAY_FORMAT:
                raise CheckpointError(f"{path} is not a {REPLAY_FORMAT} file")
            return ReplayBuffer.from_state_dict({k: data[k] for k in data.files})
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, ReplayError) as exc:
        raise CheckpointError(f"{path} is truncated or corrupted ({exc}); delete it to resume with an "
                              "empty buffer") from exc
