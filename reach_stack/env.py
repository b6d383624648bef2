"""`ReachEnv`: the reaching task as a gymnasium environment over any arm (`hal.arm.ArmFront`).

Observation: 4 stacked 84x84 grayscale uint8 frames from the arm's camera (the
`policies.observation` pipeline, the same for sim and hardware frames), with `zoom` the camera's window around
the target beside each (found by the target's colour in the camera's own frame: `reach_stack.target_window`),
and with `joint_input` the arm's joint angles; `ReachEnv.observation_spec` says which (module docstring below).
Actions: a discrete set of joint-angle changes of the policy joints (`reach_stack.actions`).
Reward: `reach_stack.rewards` by name. Episodes last at most 75 steps (the paper).

How an episode ends before the step limit:
- the policy's own stop: with an action set that has a `stop` action, taking it ends the episode and the
  arm holds where it is (nothing is sent; the HAL holds its setpoint). The episode succeeds when the
  distance d at the stop is below the threshold t. The stop earns max(-false_stop_penalty,
  stop_bonus * (1 - d / t)): up to `stop_bonus` at the target, falling linearly to 0 at the threshold and
  to the penalty beyond it (3 cm for the defaults and t = 2 cm), so a stop closer in is worth more and the
  value of stopping is a graded function of the distance rather than a step. Nothing else ends the episode:
  the policy decides when it has arrived.
- the simulator oracle (`terminate_on_success`, the paper's protocol): the episode ends, and succeeds, the
  moment the distance falls below the threshold. The policy never says "here"; a real arm has no such signal.
With neither (no stop action, no oracle), an episode runs to the step limit and succeeds when it ends
within the threshold.

The env produces observations of its `observation_spec` (`policies.observation.ObservationSpec`): the frame
stack above and, with `joint_input`, the measured angles of the policy joints normalised to [-1, 1] over their
limits (float32), which the networks' optional joint input reads; the encoders give them on a real arm as in
simulation. The spec is made once here; the agent, the replay buffer and the networks are built from it, and a
policy file stores it.

`reset`, `step` and `observe` return gymnasium's form of an observation, the one `observation_space` describes
(a Box of the pixels; with `joint_input` a Dict of "pixels" and "joints"), because gymnasium's env checker,
wrappers and vector envs and stable-baselines3 read the env through that space and would refuse another
value. The project's own loops (`reach_stack.rollout`, training) turn it into the typed
`policies.observation.Observation` with `Observation.from_gym`, in one place each, before a policy, the
agent or the replay buffer reads it.

Domain randomisation (`ReachConfig.randomisation`, `reach_stack.randomisation`; training only, the default
changes nothing): each reset draws the episode's link lengths, camera pose, light, colours, target size and
joint-reading offset from the episode seed's own stream, puts them into the simulated scene, and places the
target by the episode's arm; observed joints then carry the offset and per-step noise. It needs a simulated
scene (the sim backend); eval and deploy build un-randomised envs.

Where the target is, the end effector and the distance between them, resets and recordings come from the
`reach_stack.world.World`: the sim backend (and the mock CAN arm's plant) know the end effector exactly; on a
real arm the distance is the nominal model's estimate. `info` carries distance_m, ground_truth (whether
distance_m is ground truth or a model estimate), ee_position_m, target_m, within_threshold (distance_m below
the threshold now), stopped (the policy took its stop action this step), declared (the stop, or a commander's
`done` command: the IK fallback's end of its reach), success (the episode's success under the rules above, as
of this step) and the applied (clamped) joint delta.

Besides the gym `step(action)`, `apply(command)` takes any `policies.command.Command` (an action, a joint delta,
a hold) through the same arm front and scoring, without reading the camera; `observe()` reads it.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import gymnasium as gym
import numpy as np

from hal.arm import ArmFront
from hal.camera import ImageWindow
from hal.open_arm import ArmSpec, OpenedArm, open_arm
from hal.types import ArmStatus
from policies.command import Command
from policies.observation import JOINT_RANGE, FrameStack, Observation, ObservationSpec
from reach_stack.actions import make_action_set
from reach_stack.errors import ReachError
from reach_stack.randomisation import EpisodeDraw, Randomisation, SceneRandomiser, episode_rng
from reach_stack.rewards import get_reward
from reach_stack.scene_objects import DEFAULT_RIG, rig_looks
from reach_stack.target_window import target_window, window_detector
from reach_stack.targets import TargetConfig, get_target_sampler
from reach_stack.world import SimWorld, World, world_for
from robots.description import RobotDescription
from robots.user_robot import resolve_robot

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StepOutcome:
    """One applied command scored (`ReachEnv.apply`): the reward, whether the episode ended (terminated: the
    stop, a declared end or the oracle; truncated: the step limit) and the step's info."""

    reward: float
    terminated: bool
    truncated: bool
    info: dict[str, Any]


@dataclass(frozen=True)
class ReachConfig:
    """Task settings. Distances in metres."""

    action_set: str = "paper"
    reward: str = "distance"
    reward_scale_m: float = 0.05
    success_bonus: float = 0.0
    targets: str = "random"
    target: TargetConfig = field(default_factory=TargetConfig)
    max_steps: int = 75
    success_threshold_m: float = 0.02
    terminate_on_success: bool = True  # the simulator oracle ends the episode (module docstring)
    stop_bonus: float = 2.0  # reward of a stop at the target (action sets with `stop`; module docstring)
    false_stop_penalty: float = 1.0  # the most a stop outside the threshold costs
    frame_stack: int = 4
    rig: str = DEFAULT_RIG  # how target and tool marker look (reach_stack.scene_objects.RIGS)
    joint_input: bool = False  # observations also hold the policy joints' angles (module docstring)
    zoom: float | None = None  # a second view, the window around the target magnified this much (module docstring)
    randomisation: Randomisation = field(default_factory=Randomisation)  # per episode (module docstring)

    def __post_init__(self) -> None:
        if isinstance(self.randomisation, Mapping):  # a stored config's plain form (config.json "env")
            object.__setattr__(self, "randomisation", Randomisation.from_dict(self.randomisation))

    def validate(self) -> None:
        """Resolve every name once, so a typo fails at construction with the valid choices."""
        make_action_set(self.action_set)
        rig_looks(self.rig)
        get_reward(self.reward)
        get_target_sampler(self.targets)
        if self.max_steps <= 0 or self.success_threshold_m <= 0 or self.reward_scale_m <= 0:
            raise ReachError("max_steps, success_threshold_m and reward_scale_m must be positive")
        if not (np.isfinite(self.stop_bonus) and self.stop_bonus > 0 and np.isfinite(self.false_stop_penalty)
                and self.false_stop_penalty >= 0):
            raise ReachError(f"stop_bonus must be positive and false_stop_penalty >= 0 (both finite), got "
                             f"{self.stop_bonus}, {self.false_stop_penalty}")


def gym_space(spec: ObservationSpec) -> gym.spaces.Box | gym.spaces.Dict:
    """The gymnasium space of observations of `spec`: a uint8 Box of the pixels, or where the spec reads joints a
    Dict of that Box ("pixels") and a float32 Box in [-1, 1] ("joints")."""
    pixels = gym.spaces.Box(0, 255, spec.shape, dtype=np.uint8)
    if spec.joints is None:
        return pixels
    return gym.spaces.Dict({"pixels": pixels, "joints": gym.spaces.Box(*JOINT_RANGE, (spec.joints,), dtype=np.float32)})


class ReachEnv(gym.Env):
    """Reach a target with the end effector, seeing camera pixels (and, optionally, its joint angles)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        arm: OpenedArm | ArmFront | None = None,
        robot: str | RobotDescription = "puma560",
        config: ReachConfig | None = None,
        world: World | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        base = config or ReachConfig()
        self.config = ReachConfig(**{**asdict(base), "target": base.target, "randomisation": base.randomisation,
                                     **overrides})
        self.config.validate()
        if arm is None:
            description = resolve_robot(robot) if isinstance(robot, str) else robot
            arm = open_arm(description, ArmSpec(backend="sim", motion="direct"))
        opened = arm if isinstance(arm, OpenedArm) else OpenedArm(arm)
        self.arm = opened.arm
        if self.arm.status is ArmStatus.DISCONNECTED:
            self.arm.connect()
        if self.arm.status is not ArmStatus.ACTIVE:
            self.arm.enable()
        self.world: World = world if world is not None else world_for(opened, looks=rig_looks(self.config.rig))
        self.description = self.arm.description
        self.action_set = make_action_set(self.config.action_set, len(self.description.policy_joints))
        self._reward_fn = get_reward(self.config.reward)
        self._sample_target = get_target_sampler(self.config.targets)
        n_policy = len(self.description.policy_joints)
        self.observation_spec = ObservationSpec(frames=self.config.frame_stack,
                                                joints=n_policy if self.config.joint_input else None,
                                                zoom=self.config.zoom)
        self._window_detector = window_detector(rig_looks(self.config.rig))
        self._window: ImageWindow | None = None  # where the zoomed view looks this episode (None: not found yet)
        self._warned_small_window = False
        self._stack = FrameStack(self.observation_spec)
        self.render_mode = render_mode
        self.action_space = gym.spaces.Discrete(self.action_set.n_actions)
        self.observation_space = gym_space(self.observation_spec)
        self._target = np.zeros(3)
        self._distance = 0.0
        self._steps = 0
        self._randomiser = self._scene_randomiser()
        self._episode_rng = np.random.default_rng()  # reseeded by each seeded reset (reach_stack.randomisation)
        self._episode_arm = self.description  # the arm of this episode (another where link lengths vary)
        self._joint_offset = np.zeros(n_policy)  # this episode's offset of the observed joints [rad]
        self.episode_draw: EpisodeDraw | None = None  # this episode's randomised values (None: not randomised)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode at the home pose; `options={"target_m": (x, y, z)}` places the target."""
        super().reset(seed=seed)
        if self._randomiser is not None:
            self._randomise(self._randomiser, seed)
        given = (options or {}).get("target_m")
        if given is not None:
            self._target = self._checked_target(given)
        else:
            self._target = self._sample_target(self._episode_arm, self.config.target, self.np_random)
        self.world.place_target(self._target)
        self.world.reset_pose(self.description.home)
        self._steps = 0
        self._distance = self._measure_distance()
        self._window = None
        obs = self._observation(self._stack.reset(*self._frames()))
        return obs.to_gym(), self._info(applied=np.zeros(len(self.description.policy_joints)))

    def step(self, action):
        """Take discrete `action` (gym): `apply(Command.act(action))`, then read the next observation.

        Raises ReachError for an action outside the action set, hal errors of the arm and the camera.
        """
        if not self.action_space.contains(action):
            raise ReachError(f"action {action!r} is not in 0..{self.action_set.n_actions - 1}")
        outcome = self.apply(Command.act(int(action)))
        return self.observe(), outcome.reward, outcome.terminated, outcome.truncated, outcome.info

    def apply(self, command: Command) -> StepOutcome:
        """Apply one tick's `command` through the arm front and score it; the camera is not read (`observe`).

        ACTION: the action's joint delta, or for the stop nothing (the arm holds; the episode ends).
        JOINT_DELTA: the delta [rad] as given (the arm caps and clamps it); its `done` ends the episode, as the
        stop does. HOLD: nothing is sent. Every command is one step of the episode. Raises ReachError for an
        action outside the action set, the hal errors of `send_joint_delta` / `settle`.
        """
        joints = list(self.description.policy_joints)
        stopped = command.action is not None and self.is_stop(command.action)
        applied = np.zeros(self.description.n_joints)
        if command.action is not None and not stopped:
            if not self.action_space.contains(command.action):
                raise ReachError(f"action {command.action!r} is not in 0..{self.action_set.n_actions - 1}")
            applied = self.arm.send_joint_delta(self.action_delta(command.action))
            self.arm.settle()
        elif command.delta_rad is not None:
            applied = self.arm.send_joint_delta(command.delta_rad)
            self.arm.settle()
        self._steps += 1
        d_prev, self._distance = self._distance, self._measure_distance()
        reward = self._reward_fn(d_prev, self._distance, self.config.reward_scale_m)
        within = self._distance < self.config.success_threshold_m
        if within:
            reward += self.config.success_bonus
        if stopped:
            reward += self._stop_value(self._distance)
        declared = stopped or command.done
        terminated = declared or bool(within and self.config.terminate_on_success)
        truncated = bool(self._steps >= self.config.max_steps and not terminated)
        info = self._info(applied=np.asarray(applied)[joints], stopped=stopped, declared=declared)
        return StepOutcome(float(reward), terminated, truncated, info)

    def stop_reward(self, info: dict[str, Any]) -> float:
        """The reward the stop action would earn in the state `info` describes (as `step` pays it: no
        motion, the success bonus within the threshold and the stop's own reward): what training learns the
        stop's value from in every state, without taking it there."""
        bonus = self.config.success_bonus if info["within_threshold"] else 0.0
        return bonus + self._stop_value(float(info["distance_m"]))

    def _stop_value(self, distance_m: float) -> float:
        """The stop's own reward at `distance_m` (module docstring)."""
        graded = self.config.stop_bonus * (1.0 - distance_m / self.config.success_threshold_m)
        return max(-self.config.false_stop_penalty, graded)

    def is_stop(self, action: int) -> bool:
        """Whether `action` is the policy's stop (declared arrival)."""
        return self.action_set.stop_index is not None and action == self.action_set.stop_index

    def action_delta(self, action: int) -> np.ndarray:
        """The joint delta [rad] (one value per joint) of discrete `action`."""
        delta = np.zeros(self.description.n_joints)
        delta[list(self.description.policy_joints)] = self.action_set.deltas_rad[action]
        return delta

    def observe(self) -> np.ndarray | dict[str, np.ndarray]:
        """Read the camera and push the frame: the next observation, in gymnasium's form (module docstring;
        `Observation.from_gym` reads it). Raises hal CameraError.
        """
        return self._observation(self._stack.push(*self._frames())).to_gym()

    def normalised_joints(self) -> np.ndarray:
        """The policy joints' measured angles mapped from [lower, upper] to [-1, 1], float32 (n_policy,)."""
        joints = list(self.description.policy_joints)
        return self._normalised(self.arm.read_state().positions_rad[joints])

    def _normalised(self, q_rad: np.ndarray) -> np.ndarray:
        joints = list(self.description.policy_joints)
        lower, upper = self.description.lower[joints], self.description.upper[joints]
        return np.clip(2.0 * (q_rad - lower) / (upper - lower) - 1.0, -1.0, 1.0).astype(np.float32)

    def observed_joints(self) -> np.ndarray:
        """What the policy reads of its joints: `normalised_joints`, with a randomised env's episode offset and
        per-step noise on the angles first (exactly `normalised_joints` without randomisation)."""
        if self._randomiser is None:
            return self.normalised_joints()
        joints = list(self.description.policy_joints)
        noise = self._episode_rng.normal(0.0, self.config.randomisation.joint_noise_rad, len(joints))
        return self._normalised(self.arm.read_state().positions_rad[joints] + self._joint_offset + noise)

    def set_success_threshold(self, threshold_m: float) -> None:
        """Change where success starts [m] (a threshold curriculum); the next step uses it.

        Raises ReachError for a threshold that is not positive and finite.
        """
        if not np.isfinite(threshold_m) or threshold_m <= 0:
            raise ReachError(f"success threshold must be a positive distance in metres, got {threshold_m}")
        self.config = replace(self.config, success_threshold_m=float(threshold_m))

    def distance_m(self) -> float:
        """Current end-effector-to-target distance [m] (the world's: ground truth where it has one)."""
        return self._measure_distance()

    def render(self) -> np.ndarray | None:
        """A larger RGB view of the world's recording view (render_mode 'rgb_array'; None without one)."""
        if self.render_mode != "rgb_array":
            return None
        return self.world.record(320, 320)

    def close(self) -> None:
        self.arm.close()

    # ------------------------------------------------------------------ helpers
    def _scene_randomiser(self) -> SceneRandomiser | None:
        """The randomiser of this env's scene (None without randomisation). Raises ReachError where the world
        has no simulated scene, or link lengths vary on an arm without DH rows."""
        randomisation = self.config.randomisation
        if randomisation.is_none:
            return None
        if not isinstance(self.world, SimWorld):
            raise ReachError("domain randomisation needs a simulated scene (backend sim); this arm has none: "
                             "leave randomisation at none for a real arm")
        return SceneRandomiser(self.world.scene, self.world.bodies, self.description, randomisation)

    def _randomise(self, randomiser: SceneRandomiser, seed: int | None) -> None:
        """Draw this episode's values (from the seed's stream; without a seed, continuing the last one) and set
        the scene to them."""
        if seed is not None:
            self._episode_rng = episode_rng(seed)
        n_policy = len(self.description.policy_joints)
        self.episode_draw = self.config.randomisation.draw(self._episode_rng, self.description.n_joints, n_policy)
        self._episode_arm = randomiser.apply(self.episode_draw)
        self._joint_offset = np.asarray(self.episode_draw.joint_offset_rad)

    def _checked_target(self, target_m: object) -> np.ndarray:
        try:
            target = np.asarray(target_m, dtype=float)
        except (TypeError, ValueError):
            raise ReachError(f"target must be 3 finite numbers X Y Z in metres, got {target_m!r}") from None
        if target.shape != (3,) or not np.all(np.isfinite(target)):
            raise ReachError(f"target must be 3 finite numbers X Y Z in metres, got {target_m!r}")
        return target

    def _observation(self, pixels: np.ndarray) -> Observation:
        """The observation of the env's spec for the frame stack `pixels` (and, where the spec reads them, the
        joints read at this step)."""
        return Observation(pixels, self.observed_joints() if self.observation_spec.joints else None)

    def _frames(self) -> tuple[np.ndarray, np.ndarray | None]:
        """The camera's frame and, for a zoomed view, its window around the target (None while the target is not
        found: the window is looked for in each frame until it is, then kept, since the target stands still)."""
        zoom = self.observation_spec.zoom
        if zoom is None:
            return self.arm.camera.read().image, None
        if self._window is None:
            frame = self.arm.camera.read().image
            self._window = target_window(frame, self._window_detector, zoom)
            if self._window is None:
                return frame, None
        frame, zoomed = self.arm.camera.read_window(self._window)
        if not self._warned_small_window and min(zoomed.shape[:2]) < self.observation_spec.height:
            self._warned_small_window = True
            log.warning("camera %s: the %gx window around the target is %d px of its %dx%d frame, fewer than the "
                        "%d px the policy's view has, so it is upsampled and blurrier than in training; give the "
                        "camera frames with a square of at least %d px (e.g. 640x480)", self.arm.camera.name, zoom,
                        min(zoomed.shape[:2]), frame.image.shape[1], frame.image.shape[0],
                        self.observation_spec.height, int(np.ceil(self.observation_spec.height * zoom)))
        return frame.image, zoomed

    @property
    def zoom_window(self) -> ImageWindow | None:
        """Where this episode's zoomed view looks (None: no zoomed view, or the target not found yet)."""
        return self._window

    def _measure_distance(self) -> float:
        return self.world.distance().metres

    def _info(self, applied: np.ndarray, stopped: bool = False, declared: bool = False) -> dict[str, Any]:
        within = self._distance < self.config.success_threshold_m
        return {
            "distance_m": self._distance,
            "ground_truth": self.world.distance().truth,
            "ee_position_m": self.world.ee_position().position_m,
            "target_m": self.world.target_estimate(),
            "within_threshold": within,
            "stopped": stopped,
            "declared": declared,
            "success": self._success(within, declared),
            "applied_delta_rad": applied,
            "steps": self._steps,
        }

    def _success(self, within: bool, declared: bool) -> bool:
        """The episode's success as of this step (module docstring): at the policy's stop (or a commander's
        declared end) where it can stop, on entry where the oracle ends episodes, else where the episode
        ends."""
        if self.action_set.has_stop and not self.config.terminate_on_success:
            return within and declared
        return within
