"""Starting a run from a trained policy's weights (`train --init-from`): a fine-tune, e.g. of a shipped
policy under domain randomisation."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from policies.checkpoint import CheckpointMetadata, load_checkpoint
from reach_stack.errors import ReachError
from reach_stack.policy_files import resolve_policy

FINE_TUNE_EPSILON_START = 0.2
"""Exploration at the first step of a fine-tune (unless `--set epsilon_start=` says otherwise): the policy
already reaches, so it explores a little rather than from 1.0, which would fill the replay with random motion."""

_MUST_MATCH = ("robot", "action_set", "n_actions", "network", "observation")


@dataclass(frozen=True)
class WarmStart:
    """The weights a run starts from and where they came from (recorded in the run's checkpoints)."""

    weights: dict[str, torch.Tensor]
    path: Path
    sha256: str
    env_steps: int  # the steps the starting policy was trained for

    def record(self) -> dict[str, Any]:
        """The checkpoint metadata's `init_from` entry."""
        return {"path": str(self.path), "sha256": self.sha256, "env_steps": self.env_steps}


def warm_start(spec: str, run: CheckpointMetadata) -> WarmStart:
    """The weights of policy `spec` ('pretrained', a policy file or a run folder) for a run whose checkpoints
    will carry `run`'s metadata.

    Raises CheckpointError (a PolicyError) for an unreadable or altered file, ReachError when the policy was
    trained for another robot, action set, network or observation (naming each difference and what to pass).
    """
    path = resolve_policy(spec, run.robot)
    checkpoint = load_checkpoint(path)
    theirs = checkpoint.metadata
    differ = [f"{name}: the policy has {getattr(theirs, name)!r}, this run {getattr(run, name)!r}"
              for name in _MUST_MATCH if getattr(theirs, name) != getattr(run, name)]
    if differ:
        raise ReachError(f"--init-from {spec}: {path} does not fit this run ({'; '.join(differ)}). Train with the "
                         "policy's settings (its robot, --action-set, --arch, --joint-input, --zoom, as its "
                         "run's config.json records them) or start without --init-from")
    return WarmStart(weights=checkpoint.weights, path=path, sha256=hashlib.sha256(path.read_bytes()).hexdigest(),
                     env_steps=theirs.env_steps)
