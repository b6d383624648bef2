"""Finding and loading policies: a checkpoint path, or `pretrained` (shipped in the package)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from policies.checkpoint import Checkpoint, CheckpointMetadata, load_checkpoint
from policies.policy import QNetworkPolicy, QPolicy
from policies.revisit import JointKey, RevisitGuard, frame_key
from reach_stack.actions import make_action_set
from reach_stack.env import ReachConfig, ReachEnv
from reach_stack.errors import ReachError
from reach_stack.scene_objects import DEFAULT_RIG
from reach_stack.seeds import training_overlap

PRETRAINED_DIR = Path(__file__).parent / "pretrained"


def pretrained_path(robot: str) -> Path:
    """The shipped policy file of `robot`. Raises ReachError naming the robots that have one."""
    path = PRETRAINED_DIR / f"{robot}.pt"
    if not path.is_file():
        have = sorted(p.stem for p in PRETRAINED_DIR.glob("*.pt"))
        raise ReachError(f"no pretrained policy for '{robot}' (shipped: {', '.join(have) or 'none'}); "
                         "train one with `reach-stack train` and pass --policy PATH")
    return path


def resolve_policy(spec: str, robot: str) -> Path:
    """`spec` is 'pretrained' or a checkpoint path."""
    if spec == "pretrained":
        return pretrained_path(robot)
    path = Path(spec)
    if path.is_dir():  # a run folder: its best checkpoint, else its latest
        for name in ("best.pt", "latest.pt"):
            if (path / "checkpoints" / name).is_file():
                return path / "checkpoints" / name
        raise ReachError(f"{path} holds no checkpoints/best.pt or latest.pt; pass a checkpoint file")
    return path


def load_policy(spec: str, robot: str) -> Checkpoint:
    """Load and verify a policy for `robot` (refused with what differs when it is for another)."""
    return load_checkpoint(resolve_policy(spec, robot), expect={"robot": robot})


def policy_env_config(metadata: CheckpointMetadata, targets: str, oracle_stop: bool = False) -> ReachConfig:
    """The task settings a policy acts in: its action set, observation (joint input, zoomed view), its rig and the
    success threshold it was trained to (the env's default for files without one), with `targets`.

    Episodes end on the policy's own stop (or at the step limit), never on a distance; `oracle_stop` ends them
    also, as successes, when the simulator's true distance falls below the threshold (the paper's protocol).
    Raises ReachError for a policy without a stop action unless `oracle_stop`: it cannot say when it has
    arrived.
    """
    trained = metadata.extra.get("success_threshold_m")
    threshold = {} if trained is None else {"success_threshold_m": float(trained)}
    if not oracle_stop and not make_action_set(metadata.action_set).has_stop:
        raise ReachError(
            f"this policy's action set {metadata.action_set!r} has no stop action: it cannot declare that it has "
            "arrived, so nothing but the step limit would end an episode. Evaluate or deploy it with --oracle-stop "
            "(episodes end, as successes, when the simulator's true distance falls below the threshold: a signal a "
            "real arm does not have), or train a policy with a stop (`reach-stack train`, the default)")
    return ReachConfig(action_set=metadata.action_set, targets=targets,
                       joint_input=metadata.observation.joints is not None, zoom=metadata.observation.zoom,
                       terminate_on_success=oracle_stop,
                       rig=policy_rig(metadata), **threshold)


def policy_rig(metadata: CheckpointMetadata) -> str:
    """The rig a policy was trained in (its file's record; files without one: the default rig), which eval and
    deploy draw."""
    return str(metadata.extra.get("rig", DEFAULT_RIG))


def training_seed_overlap(metadata: CheckpointMetadata, seeds: list[int]) -> str | None:
    """A warning when episode `seeds` replay episodes the policy was trained on (None when they do not):
    its run's TRAIN stream, or for a file that drew episodes as `seed + episode` (no `seed_stream` in its
    metadata), the seeds from its run seed up to its env steps (an upper bound on its episodes)."""
    run_seed = metadata.extra.get("seed")
    if not isinstance(run_seed, int):
        return None
    legacy = None if "seed_stream" in metadata.extra else metadata.env_steps
    hits = training_overlap(seeds, run_seed, legacy)
    if not hits:
        return None
    stream = metadata.extra.get("seed_stream", f"seeds {run_seed}..{run_seed + metadata.env_steps} "
                                                "(seed + episode, as this file was trained)")
    return (f"{len(hits)} of {len(seeds)} episode seeds (first {hits[0]}) may be training episodes of this policy "
            f"(its training stream: {stream}); the figures would not be held out. Leave --seed out (the CLI's "
            f"own stream) or pick other seeds")


def checkpoint_policy(checkpoint: Checkpoint, threads: int | None = None) -> QNetworkPolicy:
    """The greedy policy of a loaded policy file (its network, built for the file's observation spec); `threads`
    sets torch's thread count first (None: as it is).

    Acting raises NonFiniteError on NaN/inf Q-values, ObservationError for an observation of another spec.
    """
    if threads is not None:
        torch.set_num_threads(threads)
    return QNetworkPolicy(checkpoint.build_network())


def revisit_guarded(policy: QPolicy, env: ReachEnv) -> RevisitGuard:
    """`policy` behind a `policies.revisit.RevisitGuard`: in a state of the episode it has already left,
    it takes the best action not yet taken from there.

    States are the policy joints' poses in smallest action steps from the episode's start (`JointKey`)
    for a joint-input policy; the newest camera frame otherwise (exact: simulation only). `rollout`
    resets it at each episode start.
    """
    if env.observation_spec.joints is None:
        return RevisitGuard(policy, frame_key)
    return RevisitGuard(policy, JointKey(observed_joint_step(env)))


def observed_joint_step(env: ReachEnv) -> np.ndarray:
    """The smallest action step of each policy joint in the units of the observed joints (which span
    [-1, 1] over [lower, upper]: a step of d rad is 2 d / (upper - lower))."""
    joints = list(env.description.policy_joints)
    span = env.description.upper[joints] - env.description.lower[joints]
    steps = np.abs(env.action_set.deltas_rad)
    smallest = np.min(np.where(steps > 0, steps, np.inf), axis=0)
    return np.where(np.isfinite(smallest), 2.0 * smallest / span, 1.0)
