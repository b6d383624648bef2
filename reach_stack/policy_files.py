"""Finding and loading policies: a checkpoint path, or `pretrained` (shipped in the package)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policies.checkpoint import Checkpoint, CheckpointMetadata, load_checkpoint
from policies.errors import NonFiniteError
from policies.observation import split_observation
from policies.revisit import JointKey, RevisitGuard, frame_key
from reach_stack.env import ReachConfig, ReachEnv
from reach_stack.errors import ReachError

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


def policy_env_config(metadata: CheckpointMetadata, targets: str) -> ReachConfig:
    """The task settings a policy acts in: its action set, observation (joint input or not) and the
    success threshold it was trained to (episodes end there; the env's default for files without one),
    with `targets`."""
    trained = metadata.extra.get("success_threshold_m")
    threshold = {} if trained is None else {"success_threshold_m": float(trained)}
    return ReachConfig(action_set=metadata.action_set, targets=targets, joint_input=metadata.joint_dim > 0,
                       **threshold)


def greedy_policy(checkpoint: Checkpoint, threads: int | None = None) -> Callable[[Any], int]:
    """obs (4, 84, 84) uint8 (or {"pixels", "joints"} for a joint-input policy) -> greedy action.

    Raises NonFiniteError on NaN/inf Q-values, ObservationError for an observation of another kind.
    """
    if threads is not None:
        torch.set_num_threads(threads)
    network = checkpoint.build_network()
    joint_dim = checkpoint.metadata.joint_dim

    def policy(obs: Any) -> int:
        return int(q_values(obs).argmax())

    def q_values(obs: Any) -> np.ndarray:
        pixels, joints = split_observation(obs, joint_dim)
        with torch.inference_mode():
            q = network(torch.from_numpy(pixels), joints=None if joints is None else torch.from_numpy(joints))[0]
        if not torch.isfinite(q).all():
            raise NonFiniteError("the policy produced NaN/inf Q-values")
        return q.numpy()

    policy.q_values = q_values  # type: ignore[attr-defined]
    return policy


def revisit_guarded(q_values: Callable[[Any], np.ndarray], env: ReachEnv) -> RevisitGuard:
    """A greedy policy on `q_values(obs)` (e.g. `greedy_policy(...).q_values`) behind a
    `policies.revisit.RevisitGuard`: in a state of the episode it has already left, it takes the best
    action not yet taken from there.

    States are the policy joints' poses in smallest action steps from the episode's start (`JointKey`)
    for a joint-input policy; the newest camera frame otherwise (exact: simulation only). The caller
    resets it at each episode start (`evaluate` and `deploy.run_episode` do).
    """
    if not env.config.joint_input:
        return RevisitGuard(q_values, frame_key)
    return RevisitGuard(q_values, JointKey(observed_joint_step(env)))


def observed_joint_step(env: ReachEnv) -> np.ndarray:
    """The smallest action step of each policy joint in the units of the observed joints (which span
    [-1, 1] over [lower, upper]: a step of d rad is 2 d / (upper - lower))."""
    joints = list(env.description.policy_joints)
    span = env.description.upper[joints] - env.description.lower[joints]
    steps = np.abs(env.action_set.deltas_rad)
    smallest = np.min(np.where(steps > 0, steps, np.inf), axis=0)
    return np.where(np.isfinite(smallest), 2.0 * smallest / span, 1.0)


def reset_policy(policy: Callable[[Any], int]) -> None:
    """Start a new episode for a policy with per-episode memory (a RevisitGuard); others have none."""
    reset = getattr(policy, "reset", None)
    if reset is not None:
        reset()


def epsilon_policy(policy: Callable[[np.ndarray], int], n_actions: int, epsilon: float,
                   seed: int = 0) -> Callable[[np.ndarray], int]:
    """`policy`, replaced by a uniformly random action with probability `epsilon` each step.

    The DQN evaluation protocol (Mnih et al. 2015 evaluate at epsilon = 0.05): an occasional
    random step breaks the two-action oscillations a greedy pixel policy can fall into near the
    target (docs/tuning.md). Random actions are ordinary actions: the arm's limits still apply.
    Raises ReachError for epsilon outside [0, 1] or n_actions < 1.
    """
    if not 0.0 <= epsilon <= 1.0 or n_actions < 1:
        raise ReachError(f"epsilon must be in [0, 1] and n_actions >= 1, got {epsilon}, {n_actions}")
    if epsilon == 0.0:
        return policy
    rng = np.random.default_rng(seed)

    def exploring(obs: np.ndarray) -> int:
        action = policy(obs)  # always evaluated: a NaN network still stops the episode
        if rng.random() >= epsilon:
            return action
        random_action = int(rng.integers(n_actions))
        taken_instead = getattr(policy, "taken_instead", None)  # a RevisitGuard records what was done
        if taken_instead is not None:
            taken_instead(random_action)
        return random_action

    exploring.reset = lambda: reset_policy(policy)  # type: ignore[attr-defined]
    return exploring
