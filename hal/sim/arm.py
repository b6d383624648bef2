"""`SimArm`: the pybullet backend of `hal.Arm`.

Only the driver part lives here; checks, clamping and ruckig smoothing are the front's.
Two ways to move, chosen by `ArmConfig.motion`:

- "direct": the kinematic fast path for training — the goal is written at once
  (joints teleported), one call per policy step;
- "smooth": the deployment path — the front streams ruckig set-points at the control
  rate and each `_advance()` applies one as a position-control target and steps the
  physics by one control period (simulated time, so it runs faster than real time).
"""

from __future__ import annotations

import numpy as np

from hal.arm import Arm, ArmConfig
from hal.camera import ImageWindow, SimCamera
from hal.errors import NotConnectedError
from hal.monitor import Tracking
from hal.sim.scene import SceneConfig, SimScene
from hal.types import ArmState, ArmStatus
from robots.description import RobotDescription

# How long pybullet's position servo (gains 1.0, 500 N·m) may trail a streamed setpoint [s].
SIM_TRACKING_LAG_S = 0.05


class SimArm(Arm):
    """An arm simulated in pybullet, with its camera rendering the scene."""

    def __init__(
        self,
        description: RobotDescription,
        config: ArmConfig | None = None,
        scene_config: SceneConfig | None = None,
    ) -> None:
        self._scene_config = scene_config or SceneConfig()
        self._scene: SimScene | None = None
        self._sim_time_s = 0.0
        super().__init__(description, config, camera=SimCamera(self._render, clock=self._clock,
                                                                    render_window=self._render_window))

    # ------------------------------------------------------------------ sim-only access
    @property
    def scene(self) -> SimScene:
        """The pybullet scene (privileged, sim-only). Raises NotConnectedError before connect()."""
        if self._scene is None:
            raise NotConnectedError("the sim arm is not connected: call connect() first")
        return self._scene

    def ee_position(self) -> np.ndarray:
        """End-effector position [m] (privileged)."""
        return self.scene.ee_position()

    def teleport(self, q_rad: np.ndarray) -> None:
        """Put the joints at `q_rad` at rest and make it the goal (episode resets, sim only).

        Raises InvalidCommandError (wrong length, NaN/inf) and NotConnectedError.
        """
        q = np.clip(self._validated(q_rad, "teleport positions"), self.lower_rad, self.upper_rad)
        self.scene.set_joint_positions(q)
        if self.status is ArmStatus.ACTIVE:  # goal and smoother restart from the new measured pose
            self._resync()

    # ------------------------------------------------------------------ driver hooks
    def _clock(self) -> float:
        return self._sim_time_s

    def _render(self) -> np.ndarray:
        return self.scene.render()

    def _render_window(self, window: ImageWindow) -> np.ndarray:
        return self.scene.render(window=window)

    def _driver_connect(self) -> None:
        self._scene = SimScene(self.description, self._scene_config)
        self._sim_time_s = 0.0

    def _driver_close(self) -> None:
        if self._scene is not None:
            self._scene.close()
            self._scene = None

    def _driver_enable(self) -> None:
        q, _ = self.scene.joint_state()
        self.scene.set_position_targets(q, np.zeros_like(q))

    def _driver_disable(self) -> None:
        self._driver_stop()

    def _driver_write(self, positions_rad: np.ndarray, velocities_rad_s: np.ndarray) -> None:
        if self.config.motion == "direct":
            self.scene.set_joint_positions(positions_rad)
        else:
            self.scene.set_position_targets(positions_rad, velocities_rad_s)

    def _driver_read(self) -> ArmState:
        q, qd = self.scene.joint_state()
        return ArmState(positions_rad=q, velocities_rad_s=qd, timestamp_s=self._sim_time_s)

    def _driver_stop(self) -> None:
        if self._scene is None:
            return
        q, _ = self._scene.joint_state()
        self._scene.set_position_targets(q, np.zeros_like(q))

    def _driver_tracking(self) -> Tracking:
        # "direct" teleports: the measured pose is the setpoint. "smooth": pybullet's position servo
        # reaches a setpoint over a few physics steps (SIM_TRACKING_LAG_S, measured on the catalogue arms)
        return Tracking() if self.config.motion == "direct" else Tracking(lag_s=SIM_TRACKING_LAG_S)

    def _advance(self) -> None:
        dt = 1.0 / self.config.control_rate_hz
        self.control_step()
        if self.config.motion != "direct":
            self.scene.step(dt)
        self._sim_time_s += dt
