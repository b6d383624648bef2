"""Deploying a trained policy through the HAL: to the sim backend or to a CAN arm (real or mock).

The policy sees the same observations as in training (the env's camera pipeline), and its
actions go through the same `hal.Arm` front (limits, step cap, ruckig smoothing). Every episode is one
`rollout`: of the policy (behind the revisit guard by default), or with `fallback="ik"` of the IK supervisor,
which returns a command each tick (the policy's action, the fallback's joint delta, or a hold) that the env
applies through the same front. The arm comes from
`hal.open_arm(description, ArmSpec)`: `sim` (pybullet, physics path) or `can` (python-can; `mock=True`
puts simulated motors with a pybullet plant on a private virtual bus).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from hal.open_arm import ArmSpec, OpenedArm, open_arm
from policies.checkpoint import Checkpoint, CheckpointMetadata
from policies.command import Commander
from policies.fallback import IKFallback
from policies.policy import Policy
from policies.supervisor import PolicyFn, Supervisor
from reach_stack.camera_target import (
    CameraTargetSpec,
    CameraTargetWorld,
    TargetGate,
    check_target_visible,
    open_camera_target,
)
from reach_stack.env import ReachEnv
from reach_stack.errors import ReachError, unknown
from reach_stack.policy_files import checkpoint_policy, policy_env_config, policy_rig, revisit_guarded
from reach_stack.randomisation import trained_randomisation
from reach_stack.rollout import STEP_LIMIT, STOP, Episode, rollout
from reach_stack.scene_objects import DEFAULT_RIG, rig_looks
from reach_stack.seeds import Purpose, SeedStream
from reach_stack.stand_in import StandInTruth
from reach_stack.targets import fixed_target
from reach_stack.world import GroundTruth, World, world_for
from robots.description import RobotDescription, scaled
from robots.kinematics import Kinematics

log = logging.getLogger(__name__)


def stand_in_truth(spec: ArmSpec, run: DeployRun) -> StandInTruth | None:
    """The reader of the stand-in's truth `run.score_truth` names (None without one), checked before anything
    connects: the arm is opened as a real one, the stand-in has a target placed, and a target the run is given
    is the stand-in's (with `run.camera_target` the camera finds it, and none need be given). Raises
    ReachError."""
    if run.score_truth is None:
        return None
    if not spec.is_real:
        raise ReachError("--score-truth reads a stand-in arm's truth (reach-stack mock-arm --serve-truth) and scores "
                         "a CAN arm opened as a real one (--backend can without --mock); sim and --mock score by their "
                         "own simulator: drop --score-truth")
    if run.target_m is None and run.camera_target is None:
        raise ReachError("--score-truth scores episodes at the stand-in's target: give deploy the same --target X Y Z "
                         "as `mock-arm --target`, or let the camera find it (--calibration DIR)")
    truth = StandInTruth(run.score_truth)
    truth.check_target(run.target_m)
    return truth


def open_backend(model: RobotDescription, spec: ArmSpec, truth: GroundTruth | None = None,
                 rig: str = DEFAULT_RIG) -> tuple[OpenedArm, World]:
    """A connected arm (`hal.open_arm`) and the world the reaching env reads (`world_for`: the simulated one
    where there is one, drawing the target bodies of `rig` (the policy's: `policy_rig(metadata)`) and posed
    from the mock motors before each read, else the real arm's, without ground truth, or with `truth`: a
    stand-in arm's, for scoring). Raises ArmSpecError for a spec that misses what its backend needs, HalError
    when the arm does not come up, ReachError for a truth beside a plant or an unknown rig."""
    looks = rig_looks(rig)
    if truth is not None and not spec.is_real:
        raise ReachError("a stand-in's truth (--score-truth) scores a CAN arm opened as a real one (--backend can "
                         "without --mock); sim and --mock have their own simulator: drop it")
    opened = open_arm(model, spec)
    try:
        return opened, world_for(opened, looks=looks, truth=truth)
    except BaseException:
        opened.close()
        raise


@contextlib.contextmanager
def can_logger(opened: OpenedArm, path: Path | None) -> Iterator[Path | None]:
    """Record every frame on a CAN arm's bus to `path` (.asc/.blf/.log, python-can's Logger); nothing for
    another backend or without a path."""
    bus_args = opened.can_config
    if path is None or bus_args is None:
        yield None
        return
    from hal.can.bus import open_bus

    path.parent.mkdir(parents=True, exist_ok=True)
    listener_bus = open_bus(interface=bus_args.interface, channel=bus_args.channel, bitrate=bus_args.bitrate)
    writer = can.Logger(str(path))
    notifier = can.Notifier(listener_bus, [writer])
    try:
        yield path
    finally:
        notifier.stop()
        writer.stop()
        listener_bus.shutdown()


RECORD_SIZE_PX = 240


def recording_frame(env: ReachEnv, info: dict[str, Any]) -> np.ndarray | None:
    """A deployment video frame: the world's recording view, RECORD_SIZE_PX square (None without one; the
    policy's camera is never read for it)."""
    return env.world.record(RECORD_SIZE_PX, RECORD_SIZE_PX)


def run_episode(env: ReachEnv, policy: Policy | Commander, seed: int, target_m: np.ndarray | None = None,
                record: bool = False, status: Callable[[str], None] | None = None,
                driver: Callable[[], str] | None = None) -> Episode:
    """One deployed episode of `policy` (a Policy, or a Commander: the IK supervisor) on `env` (`rollout`): a
    HAL fault or a camera failure the policy cannot take stops the arm and ends it. `status` gets a line per
    step (step, `driver()` when given: who commanded it, distance)."""
    def show(steps: int, info: dict[str, Any]) -> None:
        if status is not None:
            who = f"{driver():8s} " if driver is not None else ""
            status(f"step {steps:3d}  {who}distance {info['distance_m'] * 100:6.2f} cm")

    return rollout(env, policy, seed, target_m=target_m, frame=recording_frame if record else None, status=show)


class CameraCut:
    """Fault injection: a camera that stops delivering after `after_reads` frames (a cut cable).

    Wraps any camera; reads past the cut raise CameraNotFoundError, as a vanished device does.
    """

    def __init__(self, camera: Any, after_reads: int) -> None:
        self._camera, self.after_reads, self.reads = camera, after_reads, 0

    def read(self, max_age_s: float | None = None):
        self.reads += 1
        if self.reads > self.after_reads:
            from hal.errors import CameraNotFoundError

            raise CameraNotFoundError(f"camera cut after {self.after_reads} frames (fault injection)")
        return self._camera.read(max_age_s)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._camera, name)


def hold_drift_m(env: ReachEnv, hold_s: float) -> float:
    """How far the end effector moves [m] while the arm holds its setpoint for `hold_s` seconds after a stop
    (the world's position: the simulator's truth, or the nominal model's FK of the measured joints)."""
    before = env.world.ee_position().position_m
    time.sleep(hold_s)
    return float(np.linalg.norm(env.world.ee_position().position_m - before))


def make_supervisor(env: ReachEnv, q_values: PolicyFn) -> Supervisor:
    """A Supervisor over the policy's Q-values and an IK fallback on the arm's model: a Commander `rollout`
    drives (it returns commands; the env applies them)."""
    return Supervisor(q_values, IKFallback(env.arm.description))


def deploy_env(arm: OpenedArm, world: World, metadata: CheckpointMetadata, targets: str,
               oracle_stop: bool = False) -> ReachEnv:
    """The reaching env a policy needs (its action set, observation and rig) over an already connected arm
    (smooth motion: real-time on CAN). Episodes end on the policy's stop (`oracle_stop`: also on the
    world's distance). Raises ReachError for a policy without a stop action unless `oracle_stop`."""
    return ReachEnv(arm=arm, world=world, config=policy_env_config(metadata, targets, oracle_stop))


def check_deploy_target(model: RobotDescription, spec: ArmSpec, metadata: CheckpointMetadata,
                        target_m: np.ndarray) -> str | None:
    """Refuse a given target the policy cannot reach, before anything moves; a note when it lies outside
    what the policy was trained on (None when inside).

    The policy moves its policy joints only, the others stay at home, so its reach is what IK over those
    joints, within their limits, gets for the arm's links (the model scaled by `spec.link_scale`). Raises
    ReachError when the closest tool position is farther from `target_m` [m] than the success threshold.
    """
    arm = model if spec.link_scale == 1.0 else scaled(model, spec.link_scale)
    config = policy_env_config(metadata, "random", oracle_stop=True)  # its threshold and targets only
    joints = list(arm.policy_joints)
    kinematics = Kinematics(arm)
    result = kinematics.ik(target_m, joints=joints, tol_m=config.success_threshold_m / 10)
    where = f"target {np.round(target_m, 3).tolist()} m"
    if result.residual_m > config.success_threshold_m:
        raise ReachError(
            f"{where} is out of the policy's reach: its joints {[j + 1 for j in joints]} (the others at home) "
            f"get the tool no closer than {result.residual_m * 100:.1f} cm, and it succeeds within "
            f"{config.success_threshold_m * 100:.1f} cm; pick a point inside the arm's workspace, or --target random")
    if metadata.extra.get("targets") == "fixed":
        trained = fixed_target(arm, config.target, np.random.default_rng(0))
        if np.linalg.norm(trained - target_m) <= config.success_threshold_m:
            return None
        return f"{where}: the policy was trained on one fixed target ({np.round(trained, 3).tolist()} m), not this one"
    # the branch nearest home (a random restart may have found a flipped one) says where the target lies
    near_home = kinematics.ik(target_m, joints=joints, tol_m=config.success_threshold_m / 10, restarts=0)
    q = near_home.q if near_home.residual_m <= config.success_threshold_m else result.q
    offsets_deg = np.degrees(q[joints] - arm.home[joints])
    span_deg = np.asarray(config.target.span_deg)
    if np.all(np.abs(offsets_deg) <= span_deg + 1e-6):
        return None
    offsets = np.round(offsets_deg, 1).tolist()
    return (f"{where} is outside the region the policy was trained on (joint offsets {offsets} deg from home, "
            f"trained within +-{span_deg.tolist()} deg): it may not reach it")


def link_scale_note(metadata: CheckpointMetadata, arm_link_scale: float) -> str | None:
    """A note when the arm's links differ from those the policy was trained on (None when they match): within
    the link lengths its domain randomisation drew, what was measured there; outside, expect centimetres."""
    if abs(metadata.link_scale - arm_link_scale) < 1e-9:
        return None
    low, high = (metadata.link_scale * f for f in trained_randomisation(metadata.extra).link_scale)
    if low - 1e-9 <= arm_link_scale <= high + 1e-9 and high > low:
        return (f"the arm has links x{arm_link_scale:.2f}; the policy was trained on links drawn from x{low:.2f}-"
                f"x{high:.2f} per link (domain randomisation): docs/results/transfer/report.md has what it reaches "
                "there")
    return (f"the policy was trained on links x{metadata.link_scale:.2f}, the arm has x{arm_link_scale:.2f}: expect "
            "centimetres of error (docs/results/transfer/report.md); train a policy under domain randomisation "
            "(`reach-stack train --randomise robust-v1 --init-from POLICY`) or on the arm's links "
            "(`reach-stack train --link-scale`)")


@dataclass(frozen=True)
class DeployRun:
    """What to run once the arm is up: episodes from seed `seed` (+1 each; None: the CLI's seed stream,
    which no training run draws from), at `target_m` [m] or targets drawn by `targets` ("random", "fixed",
    "lattice"); the policy behind the revisit guard (the default of `eval` and `deploy`) or, with
    `fallback="ik"`, under the IK supervisor; the first `record` episodes recorded; the CAN traffic logged to
    `can_log` (CAN backends only). Episodes end at the policy's stop or the step limit; `oracle_stop` also
    ends them on the world's distance (the simulator's truth, or on a real arm the nominal model's FK).
    After a stop the arm holds for `hold_after_stop_s` and the drift is measured. `cut_camera_after`: fault
    injection. `score_truth`: the truth URL of a stand-in arm (`mock-arm --serve-truth`), read after each
    episode to score it, never during one; a real arm has none. `episode_seeds` / `episode_targets_m`: one seed
    and one target [m] per episode (an experiment's own draws), in place of `seed` and `target_m`."""

    episodes: int = 3
    seed: int | None = None
    target_m: np.ndarray | None = None
    targets: str = "random"
    revisit_guard: bool = True
    fallback: str = "none"
    record: int = 1
    can_log: Path | None = None
    cut_camera_after: int | None = None
    oracle_stop: bool = False
    hold_after_stop_s: float = 0.0
    camera_target: CameraTargetSpec | None = None  # the target from the camera (reach_stack.camera_target)
    score_truth: str | None = None
    episode_seeds: tuple[int, ...] | None = None
    episode_targets_m: tuple[np.ndarray, ...] | None = None

    @property
    def stream(self) -> SeedStream:
        """The episodes' seeds (without `episode_seeds`)."""
        return SeedStream(Purpose.CLI, 0) if self.seed is None else SeedStream.explicit(self.seed)

    def episode_seed(self, episode: int) -> int:
        """Episode `episode`'s seed: `episode_seeds`'s entry, else the stream's."""
        return self.episode_seeds[episode] if self.episode_seeds is not None else self.stream.seed(episode)

    def episode_target_m(self, episode: int) -> np.ndarray | None:
        """Episode `episode`'s target [m]: `episode_targets_m`'s entry, else `target_m` (None: the env draws it)."""
        return self.episode_targets_m[episode] if self.episode_targets_m is not None else self.target_m

    def __post_init__(self) -> None:
        for name in ("episode_seeds", "episode_targets_m"):
            given = getattr(self, name)
            if given is not None and len(given) < self.episodes:
                raise ReachError(f"{name} has {len(given)} entries for {self.episodes} episodes: give one per episode")
        if self.episode_seeds is not None and self.seed is not None:
            raise ReachError("give the episodes' seeds either as a first seed or one per episode, not both")
        if self.episode_targets_m is not None and self.target_m is not None:
            raise ReachError("give the target either once for every episode or one per episode, not both")
        if not 0.0 <= self.hold_after_stop_s <= 60.0:
            raise ReachError(f"the hold after a stop is 0..60 s, got {self.hold_after_stop_s}")
        if self.fallback not in ("none", "ik"):
            raise unknown("fallback", self.fallback, ["none", "ik"])
        if self.revisit_guard and self.fallback == "ik":
            raise ReachError("the revisit guard does not apply with the IK fallback (its supervisor drives greedily "
                             "and hands over when progress stops): use one of them")


@dataclass(frozen=True)
class TruthScore:
    """One episode scored by a stand-in's simulator truth: its true final distance [m] (None after a fault: the
    stand-in may be gone), and whether it succeeded by it (it ended on its own, at a stop, the oracle or a
    commander's end, within the success threshold)."""

    final_distance_m: float | None
    success: bool


def score_by_truth(world: World, episode: Episode, threshold_m: float) -> TruthScore | None:
    """The episode's `TruthScore` from the world's ground truth now (None where it has none, or no target); a
    faulted episode failed, and its truth is not read. Raises ReachError when the truth cannot be read."""
    if episode.faulted:
        return TruthScore(None, False)
    distance = world.true_distance_m()
    if distance is None:
        return None
    return TruthScore(distance, episode.ended_by != STEP_LIMIT and distance < threshold_m)


@dataclass
class DeployResult:
    """The deployed episodes (a fault ends the run: no episode starts after one), what drove the arm,
    the switches to the fallback, and where the CAN log went."""

    episodes: list[Episode]
    driver: str
    revised_actions: int | None = None
    switches: list[dict[str, Any]] = field(default_factory=list)
    can_log: Path | None = None
    can_frames_sent: int | None = None  # command frames the CAN backend sent (None: not a CAN arm)
    hold_drifts_m: list[float] = field(default_factory=list)  # per stopped episode, over the hold [m]
    truth_scores: list[TruthScore] = field(default_factory=list)  # per episode, with DeployRun.score_truth
    camera_target: CameraTargetWorld | None = None  # where the target came from the camera: its record

    @property
    def faulted(self) -> bool:
        """Whether a fault ended an episode (the arm was stopped)."""
        return any(e.faulted for e in self.episodes)

    @property
    def ground_truth(self) -> bool:
        """Whether the distances are the simulator's truth (sim, mock plant), not a model's estimate."""
        return all(e.ground_truth for e in self.episodes)

    @property
    def success_rate(self) -> float:
        """Episodes that ended within the policy's threshold, as a fraction (0 without episodes)."""
        return float(np.mean([e.success for e in self.episodes])) if self.episodes else 0.0

    @property
    def frames(self) -> list[np.ndarray]:
        """The recorded episodes' frames, in order."""
        return [f for e in self.episodes for f in e.frames]


def _driver_of(supervisor: Supervisor | None) -> Callable[[], str] | None:
    """Who commands the supervisor's current tick, for the status line (None without a supervisor)."""
    if supervisor is None:
        return None

    def driver() -> str:
        return supervisor.driver.value

    return driver


EpisodeDone = Callable[[int, Episode], None]
"""(episode index, the episode) -> None: called after each episode (a CLI prints it)."""


def deploy(model: RobotDescription, checkpoint: Checkpoint, spec: ArmSpec, run: DeployRun,
           status: Callable[[int], Callable[[str], None] | None] | None = None,
           episode_done: EpisodeDone | None = None, threads: int | None = None) -> DeployResult:
    """Open the backend, run `run`'s episodes of the checkpoint's policy on it, close it.

    The one deployment path of `reach-stack deploy`, the demo and the sim-to-real and transfer experiments.
    `status(ep)` gives a per-step status line callback for episode `ep` (or None); `threads`: torch's thread
    count for the policy (None: as it is). Raises HalError when the arm does not come up, ReachError for a bad
    setup; a fault during an episode ends it and the run instead.
    """
    policy = checkpoint_policy(checkpoint, threads=threads)
    policy_env_config(checkpoint.metadata, run.targets, run.oracle_stop)  # refused before the arm comes up
    rig = policy_rig(checkpoint.metadata)
    truth = stand_in_truth(spec, run)
    opened, world = open_backend(model, spec, truth, rig)
    arm = opened.arm
    episodes: list[Episode] = []
    drifts: list[float] = []
    scores: list[TruthScore] = []
    camera = None
    try:
        if run.camera_target is not None:  # checked against the arm before the env enables it: nothing moves
            camera = open_camera_target(opened, world, run.camera_target, rig)
            if run.target_m is not None:
                check_target_visible(camera.calibration, run.target_m, camera.looks.radius_m)
        env = deploy_env(opened, camera if camera is not None else world, checkpoint.metadata, run.targets,
                         run.oracle_stop)
        guard = revisit_guarded(policy, env) if run.revisit_guard else None
        supervisor = make_supervisor(env, policy.q_values) if run.fallback == "ik" else None
        if run.cut_camera_after is not None:
            arm.camera = CameraCut(arm.camera, run.cut_camera_after)
        with can_logger(opened, run.can_log) as logged:
            for ep in range(run.episodes):
                line = status(ep) if status is not None else None
                record = ep < run.record
                seed = run.episode_seed(ep)
                decider = supervisor if supervisor is not None else guard or policy
                if camera is not None:
                    decider = TargetGate(decider, camera)
                episode = run_episode(env, decider, seed=seed, target_m=run.episode_target_m(ep),
                                      record=record, status=line, driver=_driver_of(supervisor))
                episodes.append(episode)
                if truth is not None:
                    score = score_by_truth(world, episode, env.config.success_threshold_m)
                    scores.extend([score] if score is not None else [])
                    if camera is not None and not episode.faulted:
                        camera.score_against(truth.read().target_m)
                if episode.ended_by == STOP and run.hold_after_stop_s > 0:
                    drifts.append(hold_drift_m(env, run.hold_after_stop_s))
                if episode_done is not None:
                    episode_done(ep, episode)
                if episode.faulted:
                    break
        stats = opened.read_can_stats() if opened.read_can_stats is not None else None
        frames_sent = stats.commands_sent if stats is not None else None
    finally:
        arm.close()
    driver = (f"revisit guard on ({guard.revised_total} actions revised)" if guard is not None
              else "IK fallback supervisor" if supervisor is not None else "plain greedy")
    switches = ([{"tick": e.tick, "to": e.target.value, "reason": e.reason} for e in supervisor.events]
                if supervisor is not None else [])
    result = DeployResult(episodes, driver, guard.revised_total if guard is not None else None, switches, logged,
                          frames_sent, drifts, scores)
    result.camera_target = camera
    return result
