"""Checkpoint averaging: one policy whose weights are the mean of several checkpoints' weights.

Late checkpoints of one DQN run sit close together in weight space, and each greedy policy has its own
noisy Q-value errors near the goal (two-action cycles 2-3 cm from the target, docs/tuning.md). The
mean of their weights (a "model soup" of one run, as in stochastic weight averaging) smooths those
errors: on puma560 and rv6sl the mean of a run's best and last checkpoints reached the target more
often than the best checkpoint alone on 9 of 10 fresh seed sets, as often on the tenth
(docs/results/oracle-policies.md).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch

from policies.checkpoint import Checkpoint, CheckpointMetadata, checksum, code_version
from policies.errors import CheckpointError

MUST_MATCH: tuple[str, ...] = ("robot", "action_set", "n_actions", "network", "preset", "link_scale",
                               "observation")
"""Metadata fields that every averaged checkpoint must share: the mean is one policy for one setup."""

AVERAGED_KEY = "averaged_from"  # metadata.extra: [{"env_steps", "checksum"}] of the checkpoints averaged
PER_CHECKPOINT_EXTRA: tuple[str, ...] = ("best_success", "wall_s", "train_wall_s")
"""metadata.extra keys that describe one checkpoint (its evaluation, the time to it): not true of the mean."""

SAME_RUN_EXTRA: tuple[str, ...] = ("seed", "targets", "reward")
"""metadata.extra keys that checkpoints of one run share (where both have them): another seed's weights do
not line up with these."""

THRESHOLD_KEY = "success_threshold_m"
"""metadata.extra: the success threshold eval/deploy judge by. A threshold curriculum tightens it during a
run, so checkpoints of one run may differ: the mean keeps the tightest."""


def average_checkpoints(checkpoints: Sequence[Checkpoint]) -> Checkpoint:
    """The checkpoint whose floating-point weights are the element-wise mean of `checkpoints`' weights.

    Its metadata is the first checkpoint's, with `env_steps` the largest of them, this code version,
    extra["averaged_from"] naming each source (env steps, weights checksum) and no PER_CHECKPOINT_EXTRA.
    The success threshold is the tightest of theirs (a threshold curriculum tightens it within a run).
    Raises CheckpointError for fewer than two checkpoints, NaN/inf weights, the same weights twice, a
    MUST_MATCH field or SAME_RUN_EXTRA key that differs (another setup or run), or weights of other names,
    shapes or dtypes.
    """
    if len(checkpoints) < 2:
        raise CheckpointError(f"averaging needs at least two checkpoints, got {len(checkpoints)}")
    for i, c in enumerate(checkpoints, start=1):
        _check_finite(c, i)
    sums = [checksum(c.weights) for c in checkpoints]
    if len(set(sums)) < len(sums):
        raise CheckpointError("the same weights are named twice; average different checkpoints of one run")
    first = checkpoints[0]
    for i, other in enumerate(checkpoints[1:], start=2):
        _check_compatible(first, other, i)
    weights = {name: _mean([c.weights[name] for c in checkpoints]) for name in first.weights}
    sources = [{"env_steps": c.metadata.env_steps, "checksum": s} for c, s in zip(checkpoints, sums, strict=True)]
    extra = {k: v for k, v in first.metadata.extra.items() if k not in PER_CHECKPOINT_EXTRA}
    thresholds = [c.metadata.extra[THRESHOLD_KEY] for c in checkpoints if THRESHOLD_KEY in c.metadata.extra]
    if thresholds:
        extra[THRESHOLD_KEY] = min(thresholds)
    metadata = dataclasses.replace(first.metadata, env_steps=max(c.metadata.env_steps for c in checkpoints),
                                   code_version=code_version(), extra={**extra, AVERAGED_KEY: sources})
    return Checkpoint(weights=weights, metadata=metadata)


def _check_finite(checkpoint: Checkpoint, position: int) -> None:
    """Raise CheckpointError naming the first weight tensor of `checkpoint` with a NaN or inf."""
    bad = next((k for k, v in checkpoint.weights.items() if v.is_floating_point() and not torch.isfinite(v).all()),
               None)
    if bad is not None:
        raise CheckpointError(f"checkpoint {position} has NaN/inf weights ({bad!r}): it comes from a diverged "
                              "run; average finite checkpoints (e.g. an earlier latest.pt or best.pt)")


def _check_compatible(first: Checkpoint, other: Checkpoint, position: int) -> None:
    """Raise CheckpointError naming what differs between the first checkpoint and the one at `position`."""
    a, b = first.metadata.to_dict(), other.metadata.to_dict()
    differ = [f"{k}: {a[k]!r} against {b[k]!r}" for k in MUST_MATCH if a[k] != b[k]]
    ea, eb = first.metadata.extra, other.metadata.extra
    differ += [f"{k}: {ea[k]!r} against {eb[k]!r}" for k in SAME_RUN_EXTRA if k in ea and k in eb and ea[k] != eb[k]]
    if differ:
        raise CheckpointError(f"checkpoint {position} is not from the first one's run, so their weights cannot be "
                              f"averaged ({'; '.join(differ)}); average checkpoints of one run")
    shapes = {k: (tuple(v.shape), v.dtype) for k, v in first.weights.items()}
    other_shapes = {k: (tuple(v.shape), v.dtype) for k, v in other.weights.items()}
    if shapes != other_shapes:
        name = next(k for k in sorted({*shapes, *other_shapes}) if shapes.get(k) != other_shapes.get(k))
        raise CheckpointError(f"checkpoint {position} has other weights than the first (first difference: "
                              f"{name!r}, {shapes.get(name)} against {other_shapes.get(name)}); average "
                              "checkpoints of one network")


def _mean(tensors: list[torch.Tensor]) -> torch.Tensor:
    """The mean of same-shape tensors in float64, in their dtype; integer tensors (counters) must agree."""
    if not tensors[0].is_floating_point():
        if any(not torch.equal(tensors[0], t) for t in tensors[1:]):
            raise CheckpointError("integer-valued weights differ between the checkpoints; they cannot be averaged")
        return tensors[0].clone()
    return torch.stack([t.double() for t in tensors]).mean(dim=0).to(tensors[0].dtype)


def describe(metadata: CheckpointMetadata) -> str:
    """'the mean of N checkpoints (env steps a, b)', or '' for a checkpoint that is not an average."""
    sources = metadata.extra.get(AVERAGED_KEY) or []
    if not sources:
        return ""
    steps = ", ".join(str(s["env_steps"]) for s in sources)
    return f"the mean of {len(sources)} checkpoints (env steps {steps})"
