"""Supervisor: each trigger hands over to the fallback within one tick; never while the arm is stopped. The
supervisor only decides: the tests apply its commands to the arm, as the episode loop does."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from hal.arm import ArmConfig
from hal.errors import CameraError, StaleFrameError
from hal.sim.arm import SimArm
from policies.command import Command, CommandKind
from policies.fallback import IKFallback
from policies.policy import QFunctionPolicy
from policies.supervisor import Driver, Supervisor, SupervisorConfig
from reach_stack.targets import TargetConfig, random_target
from reach_stack.world import SimWorld
from robots.catalogue import get_robot

STEP_RAD = np.radians(5.0)


def _action_delta(action: int) -> np.ndarray:
    """The paper's six actions: +-5 deg on joints 1..3."""
    delta = np.zeros(6)
    delta[action // 2] = STEP_RAD if action % 2 == 0 else -STEP_RAD
    return delta


def _oracle(arm: SimArm, target: np.ndarray):
    """A stand-in for a trained policy: Q = minus the distance each action would leave (privileged)."""
    fb = IKFallback(arm.description)

    def q_values(_obs: np.ndarray) -> np.ndarray:
        q = arm.goal_rad
        return np.array([-fb.distance_m(q + _action_delta(a), target) for a in range(6)])

    return q_values


@pytest.fixture
def setup():
    desc = get_robot("puma560")
    arm = SimArm(desc, ArmConfig(motion="direct"))
    arm.connect()
    arm.enable()
    target = random_target(desc, TargetConfig(), np.random.default_rng(51))
    SimWorld(arm.scene, arm, arm.teleport).place_target(target)
    yield arm, target
    arm.close()


def _distance(arm, target):
    """The simulator's end-effector-to-target distance [m]."""
    return float(np.linalg.norm(arm.ee_position() - target))


def _obs(arm):
    return arm.camera.read().image


def _supervisor(policy, arm, **cfg):
    return Supervisor(policy, IKFallback(arm.description), SupervisorConfig(**cfg))


def _apply(arm, command: Command) -> None:
    """What the episode loop does with a command (ReachEnv.apply, without the scoring)."""
    if command.action is not None:
        arm.send_joint_delta(_action_delta(command.action))
        arm.settle()
    elif command.delta_rad is not None:
        arm.send_joint_delta(command.delta_rad)
        arm.settle()


def _tick(sup, seen, arm, target):
    """One supervised tick: decide, then apply the command to the arm."""
    decision = sup.tick(seen, arm, target)
    _apply(arm, decision.command)
    return decision


def test_policy_drives_while_healthy(setup):
    arm, target = setup
    sup = _supervisor(_oracle(arm, target), arm)
    d0 = _distance(arm, target)
    for _ in range(3):
        decision = _tick(sup, _obs(arm), arm, target)
        assert decision.driver is Driver.POLICY and decision.action is not None and not decision.switched
        assert decision.command.kind is CommandKind.ACTION and decision.command.source == "policy"
    assert _distance(arm, target) < d0
    assert sup.events == []


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_q_values_switch_in_the_same_tick(setup, bad, caplog):
    arm, target = setup
    q = np.zeros(6)
    q[2] = bad
    sup = _supervisor(lambda _o: q, arm)
    goal = arm.goal_rad
    with caplog.at_level(logging.WARNING, logger="policies.supervisor"):
        decision = sup.tick(_obs(arm), arm, target)
    assert decision.switched and decision.driver is Driver.FALLBACK and decision.fallback is not None
    assert decision.command.kind is CommandKind.JOINT_DELTA and decision.command.source == "fallback"
    assert np.any(decision.command.delta_rad)  # the fallback commands a move this very tick
    assert np.array_equal(arm.goal_rad, goal)  # ... and the supervisor sent none of it
    assert sup.events[0].tick == 1 and "non-finite Q-values" in sup.events[0].reason
    assert "policy -> fallback" in caplog.text


@pytest.mark.parametrize("error", [CameraError("camera sim is not open"), StaleFrameError("frame 0.5 s old"), None])
def test_missing_or_stale_frame_switches(setup, error):
    arm, target = setup
    sup = _supervisor(_oracle(arm, target), arm)
    _tick(sup, _obs(arm), arm, target)
    decision = sup.tick(error, arm, target)
    assert decision.switched and decision.driver is Driver.FALLBACK and decision.tick == 2
    assert "camera frame missing" in sup.events[0].reason


def test_no_progress_switches_after_the_configured_ticks(setup):
    arm, target = setup
    toggle = iter(range(1000))

    def dithering(_obs):  # +5 deg, -5 deg, +5 deg ...: never closer
        q = np.zeros(6)
        q[next(toggle) % 2] = 1.0
        return q

    sup = _supervisor(dithering, arm, no_progress_ticks=6)
    fb = IKFallback(arm.description)
    d_start = fb.distance_m(arm.goal_rad, target)
    d_moved = fb.distance_m(arm.goal_rad + _action_delta(0), target)
    # the best distance is set at tick 1 (start pose) or tick 2 (after the first +5 deg, if closer)
    last_best = 2 if d_moved < d_start - SupervisorConfig().min_progress_m else 1
    decisions = [_tick(sup, _obs(arm), arm, target) for _ in range(10)]
    switched = [d.tick for d in decisions if d.switched]
    assert switched == [last_best + 6]
    assert "no progress for 6 ticks" in sup.events[0].reason
    assert all(d.driver is Driver.FALLBACK for d in decisions[last_best + 5:])


def test_user_flag_switches_at_the_next_tick(setup):
    arm, target = setup
    sup = _supervisor(_oracle(arm, target), arm)
    assert not _tick(sup, _obs(arm), arm, target).switched
    sup.request_fallback("operator pressed F")
    decision = sup.tick(_obs(arm), arm, target)
    assert decision.switched and sup.events[-1].reason == "operator pressed F"


def test_never_switches_or_moves_while_stopped(setup):
    arm, target = setup
    sup = _supervisor(lambda _o: np.full(6, np.nan), arm)
    arm.stop("e-stop pressed")
    goal = arm.goal_rad
    for obs in (_obs(arm), CameraError("cut"), None):
        decision = sup.tick(obs, arm, target)
        assert decision.held and decision.driver is Driver.POLICY and "fault" in decision.reason
        assert decision.command.holds and "fault" in decision.command.reason
    sup.request_fallback()
    assert sup.tick(_obs(arm), arm, target).held
    assert sup.events == [] and np.array_equal(arm.goal_rad, goal)
    arm.reset_fault()
    arm.enable()
    decision = sup.tick(_obs(arm), arm, target)  # the pending request acts once the arm is active
    assert decision.switched and decision.driver is Driver.FALLBACK


def test_fallback_holds_without_a_target(setup):
    arm, target = setup
    sup = _supervisor(_oracle(arm, target), arm)
    sup.request_fallback()
    goal = arm.goal_rad
    decision = sup.tick(_obs(arm), arm, None)
    assert decision.switched and decision.held and np.array_equal(arm.goal_rad, goal)
    decision = sup.tick(_obs(arm), arm, None)
    assert decision.held and "no target" in decision.reason


def test_camera_cut_mid_episode_fallback_finishes_the_reach(setup):
    arm, target = setup
    sup = _supervisor(_oracle(arm, target), arm)
    decisions = []
    for tick in range(1, 76):  # one paper episode
        if tick == 4:
            arm.camera.close()  # the camera is cut
        try:
            obs = arm.camera.read().image
        except CameraError as exc:
            obs = exc
        decisions.append(_tick(sup, obs, arm, target))
        if decisions[-1].command.done:
            break
    assert [d.driver for d in decisions[:3]] == [Driver.POLICY] * 3
    assert decisions[3].switched and len(sup.events) == 1 and sup.events[0].tick == 4
    assert decisions[-1].fallback.ik_success
    assert _distance(arm, target) < 0.01


def test_non_finite_error_of_a_checking_policy_switches(setup):
    """A policy that checks its own output (QFunctionPolicy, QNetworkPolicy raise NonFiniteError) hands over too."""
    arm, target = setup
    sup = _supervisor(QFunctionPolicy(lambda _o: np.full(6, np.nan)).q_values, arm)
    decision = sup.tick(_obs(arm), arm, target)
    assert decision.switched and decision.driver is Driver.FALLBACK
    assert "non-finite Q-values" in sup.events[0].reason


class RecordingArm:
    """An arm double: reads come from a real arm, every command method called on it is recorded (and
    nothing is sent)."""

    def __init__(self, arm: SimArm) -> None:
        self._arm = arm
        self.calls: list[str] = []
        self.description, self.config = arm.description, arm.config

    @property
    def status(self):
        return self._arm.status

    @property
    def fault_reason(self):
        return self._arm.fault_reason

    @property
    def n_joints(self) -> int:
        return self._arm.n_joints

    @property
    def goal_rad(self) -> np.ndarray:
        return self._arm.goal_rad

    def read_state(self):
        return self._arm.read_state()

    def send_joint_delta(self, delta):
        self.calls.append("send_joint_delta")

    def send_joint_positions(self, positions):
        self.calls.append("send_joint_positions")

    def settle(self, timeout_s: float = 5.0):
        self.calls.append("settle")

    def stop(self, reason: str = ""):
        self.calls.append("stop")

    def fault(self, reason: str):
        self.calls.append("fault")

    def enable(self):
        self.calls.append("enable")

    def disable(self):
        self.calls.append("disable")


def test_the_supervisor_never_calls_the_arms_command_methods(setup):
    """Through every kind of tick (policy, each trigger, the fallback, holds), the supervisor only reads the
    arm; the commands it returns are applied here, to the real arm behind the double."""
    arm, target = setup
    double = RecordingArm(arm)
    toggle = iter(range(1000))

    def dithering(_obs):
        q = np.zeros(6)
        q[next(toggle) % 2] = 1.0
        return q

    kinds = set()
    for policy, seen_at in ((_oracle(arm, target), lambda t: _obs(arm)),
                            (dithering, lambda t: _obs(arm)),
                            (lambda _o: np.full(6, np.nan), lambda t: _obs(arm)),
                            (_oracle(arm, target), lambda t: CameraError("cut") if t >= 3 else _obs(arm))):
        arm.teleport(arm.description.home)
        sup = _supervisor(policy, arm, no_progress_ticks=4)
        for t in range(12):
            decision = sup.tick(seen_at(t), double, target)
            kinds.add(decision.command.kind)
            _apply(arm, decision.command)
        sup.request_fallback()
        kinds.add(sup.tick(_obs(arm), double, None).command.kind)  # the fallback holds without a target
    arm.stop("e-stop pressed")
    kinds.add(_supervisor(_oracle(arm, target), arm).tick(_obs(arm), double, target).command.kind)
    assert kinds == set(CommandKind)
    assert double.calls == []
