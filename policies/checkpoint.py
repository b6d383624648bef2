"""Checkpoints: policy weights with metadata and a checksum, full training state, replay data.

Files are written atomically (temp file in the same folder, fsync, os.replace), so a crash or
SIGKILL leaves either the old file or the new one, never a partial one. Loading uses
`torch.load(..., weights_only=True)`: files hold only tensors and plain python types.

A policy checkpoint is `{"format", "format_version", "metadata", "weights", "checksum"}` where
checksum is the SHA-256 of the weights' names, dtypes, shapes and bytes. A training-state file
(for --resume) holds the agent's `training_state()` with a checksum over all of it; the replay
buffer, being large, goes to a separate compressed .npz file.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import math
import os
import shutil
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

from policies.agent import DQNAgent
from policies.errors import CheckpointError, ReplayError
from policies.networks import QNetwork, get_network
from policies.observation import OBSERVATION_SPEC
from policies.replay import ReplayBuffer
from robots.files import atomic_write as _atomic_write

POLICY_FORMAT = "reach-stack-policy"
TRAINING_FORMAT = "reach-stack-training-state"
REPLAY_FORMAT = "reach-stack-replay"
FORMAT_VERSION = 1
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
    """What a policy was trained for; `load_checkpoint(expect=...)` compares these fields."""

    robot: str
    action_set: str
    n_actions: int
    network: str
    preset: str = ""
    link_scale: float = 1.0  # link-length factor of the robot description (1 = nominal)
    env_steps: int = 0
    observation: dict[str, Any] = field(default_factory=OBSERVATION_SPEC.to_dict)
    code_version: str = field(default_factory=code_version)
    extra: dict[str, Any] = field(default_factory=dict)  # free-form: tensors and plain python types

    @property
    def joint_dim(self) -> int:
        """Joint angles the policy reads beside the pixels (0: pixels only; `observation["joints"]`)."""
        return int(self.observation.get("joints", 0))

    def to_dict(self) -> dict[str, Any]:
        """Plain-python form, as stored."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CheckpointMetadata:
        """Rebuild from `to_dict()`. Raises CheckpointError for missing or unknown fields."""
        names = {f.name for f in fields(cls)}
        try:
            return cls(**{k: v for k, v in data.items() if k in names})
        except TypeError as exc:
            raise CheckpointError(f"checkpoint metadata is incomplete ({exc})") from exc


@dataclass(frozen=True)
class Checkpoint:
    """A loaded policy: weights (a state dict) and metadata."""

    weights: dict[str, torch.Tensor]
    metadata: CheckpointMetadata

    def build_network(self) -> QNetwork:
        """The network named in the metadata with these weights, in eval mode."""
        net = get_network(self.metadata.network, self.metadata.n_actions, self.metadata.joint_dim)
        net.load_state_dict(self.weights)
        return net.eval()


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


def _torch_load(path: str | os.PathLike[str], expected_format: str) -> dict[str, Any]:
    """Load a reach-stack torch file of `expected_format`. Raises CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint file at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, EOFError, UnpicklingError, ... for bad files
        raise CheckpointError(
            f"{path} is not a readable reach-stack checkpoint: truncated, corrupted or not made by "
            f"reach-stack ({type(exc).__name__}: {(str(exc).splitlines() or [''])[0][:200]})"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != expected_format:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"{path} is not a {expected_format} file (found {found!r})")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has format version {payload.get('format_version')}; this reach-stack reads "
            f"version {FORMAT_VERSION} (use the reach-stack version that wrote it)"
        )
    return payload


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
    """Write policy `weights` (a state dict) with `metadata` atomically; returns the path."""
    weights = {k: v.detach().cpu().contiguous().clone() for k, v in weights.items()}
    payload = {"format": POLICY_FORMAT, "format_version": FORMAT_VERSION, "metadata": metadata.to_dict(),
               "weights": weights, "checksum": checksum(weights)}
    return _torch_save(path, payload)


def load_checkpoint(path: str | os.PathLike[str], expect: Mapping[str, Any] | None = None) -> Checkpoint:
    """Load a policy checkpoint, verifying its checksum and the `expect`ed metadata fields.

    Raises CheckpointError for a missing, truncated, altered or foreign file, or one whose
    metadata differs from `expect` (e.g. `{"robot": "rv6sl", "action_set": "paper"}`).
    """
    path = Path(path)
    payload = _torch_load(path, POLICY_FORMAT)
    weights = payload.get("weights")
    if not isinstance(weights, dict) or payload.get("checksum") != checksum(weights):
        raise CheckpointError(f"{path} was altered: the weights' SHA-256 checksum does not match; "
                              "use an intact copy")
    metadata = CheckpointMetadata.from_dict(payload.get("metadata") or {})
    _check_expected(path, metadata, expect)
    return Checkpoint(weights=weights, metadata=metadata)


# -- training state and replay --------------------------------------------------------------------

def save_training_state(path: str | os.PathLike[str], agent: DQNAgent, metadata: CheckpointMetadata) -> Path:
    """Write everything for --resume except replay data (optimizer, target, counters, RNGs)."""
    state = agent.training_state()
    payload = {"format": TRAINING_FORMAT, "format_version": FORMAT_VERSION, "metadata": metadata.to_dict(),
               "state": state, "checksum": checksum(state)}
    return _torch_save(path, payload)


def read_training_metadata(path: str | os.PathLike[str]) -> CheckpointMetadata:
    """The metadata of a `save_training_state` file, without restoring an agent (e.g. to find the replay
    file saved with it before `load_training_state`). Raises CheckpointError for a bad file."""
    return CheckpointMetadata.from_dict(_torch_load(path, TRAINING_FORMAT).get("metadata") or {})


def load_training_state(path: str | os.PathLike[str], agent: DQNAgent,
                        expect: Mapping[str, Any] | None = None) -> CheckpointMetadata:
    """Restore `agent` from `save_training_state`; returns the stored metadata.

    Load the replay buffer (if any) *before* this call: the state restores the sampling RNG.
    Raises CheckpointError (bad file, checksum, `expect` mismatch) or PolicyError (other setup).
    """
    path = Path(path)
    payload = _torch_load(path, TRAINING_FORMAT)
    state = payload.get("state")
    if not isinstance(state, dict) or payload.get("checksum") != checksum(state):
        raise CheckpointError(f"{path} was altered: the training state's checksum does not match")
    metadata = CheckpointMetadata.from_dict(payload.get("metadata") or {})
    _check_expected(path, metadata, expect)
    agent.load_training_state(state)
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
