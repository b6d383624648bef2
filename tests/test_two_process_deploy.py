"""The real-arm path across processes: `reach-stack mock-arm` stands in for a real arm in its own process
(motors on a udp_multicast bus, its camera an MJPEG stream, its truth at /truth), and `reach-stack deploy
--backend can --interface udp_multicast --joint-map FILE --camera URL` drives it as it drives a real arm.

Each test draws its own multicast group and port, so parallel tests (pytest -n 2) never share a bus.
"""

from __future__ import annotations

import json
import random
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest

from hal.camera import OpenCVCamera
from hal.camera_stream import MjpegServer
from hal.can.bus import open_bus
from hal.can.codec import Special, get_codec
from hal.can.errors import CanBusError
from hal.can.joint_map import JointMap
from hal.can.udp import EchoFreeUdpMulticastBus, parse_channel
from hal.open_arm import MOCK_FEEDBACK_TIMEOUT_S
from robots.catalogue import get_robot

ORACLE_PUMA = str(Path(__file__).parent / "policies" / "puma560-oracle.pt")  # tests/policies/README.md

PUMA = get_robot("puma560")
TARGET = ("0.6761", "0.0864", "0.568")  # the shipped puma560 policy's fixed target [m]
SUCCESS_TOLERANCE = 0.05  # the "within 5 points" of the in-process mock
STOP_MARGIN_S = 0.1
"""What the kill test allows beyond the watchdog time for the stop frames to appear on the bus: 25 control
periods of scheduling on a loaded 2-core machine and the listener's own receive latency."""


def _fresh_channel() -> str:
    """A multicast group and port of this test only (administratively scoped 239.255.0.0/16)."""
    rng = random.SystemRandom()
    return f"239.255.{rng.randint(1, 254)}.{rng.randint(1, 254)}:{rng.randint(40000, 60000)}"


def _cli(*argv: str) -> list[str]:
    return [sys.executable, "-m", "reach_stack.cli", *argv]


# -- the bus ----------------------------------------------------------------------------------------------

def test_a_udp_multicast_bus_never_receives_its_own_frames_but_every_other_bus_does() -> None:
    channel = _fresh_channel()
    group, port = parse_channel(channel)
    bare = can.Bus(interface="udp_multicast", channel=group, port=port)  # python-can's own: it echoes
    ours, other = open_bus("udp_multicast", channel), open_bus("udp_multicast", channel)
    try:
        assert isinstance(ours, EchoFreeUdpMulticastBus)
        bare.send(can.Message(arbitration_id=0x11, data=b"\x01", is_extended_id=False))
        echoed = bare.recv(1.0)
        assert echoed is not None and echoed.arbitration_id == 0x11 and echoed.is_rx  # why the filter exists
        assert ours.recv(0.5).arbitration_id == 0x11 and other.recv(0.5).arbitration_id == 0x11  # others' frames
        ours.send(can.Message(arbitration_id=0x22, data=b"\x02", is_extended_id=False))
        got = other.recv(1.0)
        assert got is not None and got.arbitration_id == 0x22 and bytes(got.data) == b"\x02" and got.channel == group
        assert bare.recv(1.0).arbitration_id == 0x22
        assert ours.recv(0.3) is None  # its own frame never comes back
        assert abs(time.time() - got.timestamp) < 1.0  # wall-clock stamps: CanArm's age check reads them so
    finally:
        for bus in (bare, ours, other):
            bus.shutdown()


def test_a_failed_udp_send_names_the_os_error(monkeypatch) -> None:
    import errno

    bus = open_bus("udp_multicast", _fresh_channel())
    try:
        class Refusing:  # python-can's socket, whose sendto fails as the OS may fail it
            def __init__(self, real) -> None:
                self.real = real

            def sendto(self, *args):
                raise OSError(errno.ENOBUFS, "No buffer space available")

            def __getattr__(self, name: str):
                return getattr(self.real, name)

        monkeypatch.setattr(bus._multicast, "_socket", Refusing(bus._multicast._socket))
        with pytest.raises(can.CanOperationError, match="failed to send via socket: OSError: .*No buffer space"):
            bus.send(can.Message(arbitration_id=1, data=b"", is_extended_id=False), timeout=0.01)
    finally:
        bus.shutdown()


@pytest.mark.parametrize("protocol", ["mit", "cia402"])
def test_arm_and_drives_on_one_udp_multicast_group_are_not_confused_by_their_own_frames(protocol: str) -> None:
    from hal.open_arm import ArmSpec, open_arm
    from hal.types import ArmStatus

    opened = open_arm(PUMA, ArmSpec(backend="can", mock=True, protocol=protocol, interface="udp_multicast",
                                    channel=_fresh_channel()))
    try:
        arm = opened.arm
        arm.enable()
        goal = PUMA.home + np.deg2rad([5.0, -5.0, 5.0, 0.0, 5.0, 0.0])
        arm.send_joint_positions(goal)
        state = arm.settle(timeout_s=10.0)
        assert arm.status is ArmStatus.ACTIVE, arm.fault_reason
        assert np.max(np.abs(state.positions_rad - goal)) < np.deg2rad(0.5)
        assert np.max(np.abs(opened.plant_pose() - goal)) < np.deg2rad(0.5)  # the drives moved there
        if protocol == "mit":  # the MIT arm would count an echo of its own command frames, and fault on it
            assert arm.stats.own_echoes == 0 and arm.stats.foreign_commands == 0 and arm.stats.feedback_accepted > 0
    finally:
        opened.close()


@pytest.mark.parametrize(("channel", "message"), [
    ("10.1.2.3", "is not a multicast group"),
    ("239.1.2.3:70000", "port must be 1..65535"),
    ("not-an-address:1", "is not a multicast group"),
])
def test_a_bad_udp_multicast_channel_is_refused_saying_what_to_give(channel: str, message: str) -> None:
    with pytest.raises(CanBusError, match=message):
        open_bus("udp_multicast", channel)


def test_an_ipv6_group_with_a_port_and_the_default_group_are_understood() -> None:
    assert parse_channel("[ff15::1]:45000") == ("ff15::1", 45000)
    assert parse_channel("239.74.163.2") == ("239.74.163.2", 43113)
    assert parse_channel(None) == ("239.74.163.2", 43113)


# -- the camera stream ------------------------------------------------------------------------------------

def test_the_mjpeg_stream_opens_by_url_in_an_opencv_camera_and_serves_json_routes() -> None:
    count = {"n": 0}

    def render() -> np.ndarray:
        count["n"] += 1
        image = np.zeros((84, 84, 3), np.uint8)
        image[:, :42] = (200, 30, 30)  # red left half, blue right half: the colour order survives
        image[:, 42:] = (30, 30, 200)
        return image

    with MjpegServer(render, fps=40, json_routes={"/truth": lambda: {"n": count["n"]}}) as server:
        camera = OpenCVCamera(server.url, timeout_s=5.0)
        with camera:
            frames = [camera.read().image for _ in range(3)]
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/truth", timeout=2) as response:
            served = json.loads(response.read())
    assert all(f.shape == (84, 84, 3) for f in frames)
    left, right = frames[-1][:, :30].mean(axis=(0, 1)), frames[-1][:, 54:].mean(axis=(0, 1))
    assert left[0] > 150 > left[2] and right[2] > 150 > right[0]
    assert served["n"] >= 3 and server.frames_rendered >= served["n"]


# -- two processes ----------------------------------------------------------------------------------------

@dataclass
class StandIn:
    """A running `reach-stack mock-arm` stand-in: its process, bus channel, joint map and URLs."""

    process: subprocess.Popen
    channel: str
    joint_map: Path
    stream_url: str
    truth_url: str

    def truth(self) -> dict:
        with urllib.request.urlopen(self.truth_url, timeout=2) as response:
            return json.loads(response.read())


@contextmanager
def stand_in(tmp_path: Path, protocol: str, *extra: str, target: tuple[str, ...] = TARGET) -> Iterator[StandIn]:
    """Start `mock-arm` as a stand-in arm in its own process, its target ball at `target` (`extra`: more
    mock-arm options); killed when the block ends."""
    channel, joint_map = _fresh_channel(), tmp_path / f"{protocol}_joint_map.json"
    process = subprocess.Popen(
        _cli("mock-arm", "--protocol", protocol, "--interface", "udp_multicast", "--channel", channel,
             "--camera-port", "0", "--target", *target, "--serve-truth", "--write-joint-map", str(joint_map),
             "--duration", "300", *extra),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 60
        while not lines or "Ctrl-C stops" not in lines[-1]:
            line = process.stdout.readline()
            assert line and time.monotonic() < deadline, f"mock-arm did not come up: {''.join(lines)}"
            lines.append(line)
        threading.Thread(target=lambda: process.stdout.read(), daemon=True).start()  # keep its pipe drained
        text = "".join(lines)
        stream = next(w for w in text.split() if w.endswith("/stream.mjpg"))
        truth = next(w for w in text.split() if w.endswith("/truth"))
        yield StandIn(process, channel, joint_map, stream, truth)
    finally:
        process.kill()
        process.wait(timeout=10)


def _real_arm_deploy(arm: StandIn, protocol: str, out: Path, *extra: str,
                     target: tuple[str, ...] | None = TARGET) -> list[str]:
    """The command line of a deploy to a real arm, pointed at the stand-in (as mock-arm prints it); `target`
    None: deploy is not told where the target is."""
    return _cli("deploy", "--policy", ORACLE_PUMA, "--robot", "puma560", "--backend", "can", "--protocol", protocol,
                "--interface", "udp_multicast", "--channel", arm.channel, "--joint-map", str(arm.joint_map),
                "--camera", arm.stream_url, *(("--target", *target) if target else ()), "--oracle-stop",
                "--feedback-timeout", str(MOCK_FEEDBACK_TIMEOUT_S), "--record", "0", "--json", "--out", str(out),
                *extra)


def _json_of(proc: subprocess.CompletedProcess) -> dict:
    lines = proc.stdout.strip().splitlines()
    assert lines, f"deploy printed no JSON (exit {proc.returncode}); stderr: {proc.stderr[-3000:]}"
    return json.loads(lines[-1])


@pytest.mark.parametrize("protocol", ["mit", "cia402"])
def test_a_two_process_deploy_reaches_as_the_in_process_mock_does(tmp_path: Path, capsys, protocol: str,
                                                                  quick_target: tuple[str, ...]) -> None:
    from reach_stack.cli import main

    with stand_in(tmp_path, protocol, target=quick_target) as arm:
        two = subprocess.run(_real_arm_deploy(arm, protocol, tmp_path / "two", "--episodes", "1",
                                              "--score-truth", arm.truth_url, target=quick_target),
                             capture_output=True, text=True, timeout=240)
        final_truth = arm.truth()
    # the in-process mock (motors and controller in one process) runs in this test's process: the comparison
    # needs its result, not a process of its own
    argv = ["deploy", "--policy", ORACLE_PUMA, "--robot", "puma560", "--backend", "can", "--mock",
            "--protocol", protocol, "--target", *quick_target, "--oracle-stop", "--episodes", "1", "--record", "0",
            "--json", "--out", str(tmp_path / "one")]
    code = main(argv)
    printed = capsys.readouterr()
    one = subprocess.CompletedProcess(argv, code, printed.out, printed.err)
    two_summary, one_summary = _json_of(two), _json_of(one)
    assert two.returncode == 0 and one.returncode == 0, (two.stderr[-3000:], one.stderr[-3000:])
    assert not two_summary["faulted"] and two_summary["episodes"] == 1
    assert two_summary["distance_source"].startswith("stand-in simulator truth")
    assert two_summary["estimated"]["success_rate"] is not None  # the run's own (FK) figures are kept
    assert one_summary["distance_source"] == "simulator ground truth"
    assert abs(two_summary["success_rate"] - one_summary["success_rate"]) <= SUCCESS_TOLERANCE, (two_summary,
                                                                                               one_summary)
    assert final_truth["distance_m"] * 100 == pytest.approx(two_summary["final_distance_cm_mean"], abs=0.5)
    # the deploying process talked to the stand-in over the bus: its CAN log holds the stand-in's answers
    log = list(can.LogReader(str(tmp_path / "two" / "can_log.asc")))
    answers = ({0x180 + n for n in range(1, 7)} if protocol == "cia402"
               else {j.feedback_id for j in JointMap.default_for(PUMA).joints})
    assert sum(m.arbitration_id in answers for m in log) > 100


@pytest.fixture(scope="module")
def sim_camera_calibration(tmp_path_factory) -> Path:
    """Calibration files of puma560's simulated camera at 640x480, made as docs/camera-target.md shows."""
    from reach_stack.cli import main

    folder = tmp_path_factory.mktemp("calibration")
    intrinsics = str(folder / "intrinsics.json")
    assert main(["calibrate", "camera", "--sim", "--robot", "puma560", "-o", intrinsics, "--json"]) == 0
    assert main(["calibrate", "extrinsics", "--sim", "--robot", "puma560", "--intrinsics", intrinsics,
                 "-o", str(folder / "extrinsics.json"), "--json"]) == 0
    return folder


@pytest.mark.parametrize("protocol", ["mit"])
def test_the_real_arm_path_takes_the_target_from_its_own_640x480_camera(tmp_path: Path, sim_camera_calibration: Path,
                                                                       protocol: str, quick_target) -> None:
    """Deploy is not told where the target is: its camera, a stream of the stand-in's at a real camera's size,
    finds the ball the stand-in placed; the control loop runs in a process of its own; the stand-in's truth
    scores the run and the localisation."""
    with stand_in(tmp_path, protocol, "--camera-size", "640x480", target=quick_target) as arm:
        run = subprocess.run(_real_arm_deploy(arm, protocol, tmp_path / "camera", "--episodes", "1",
                                              "--control-process", "--calibration", str(sim_camera_calibration),
                                              "--camera-name", "sim:puma560", "--score-truth", arm.truth_url,
                                              target=None), capture_output=True, text=True, timeout=240)
        placed = arm.truth()["target_m"]
    summary = _json_of(run)
    assert run.returncode == 0 and not summary["faulted"], run.stderr[-3000:]
    assert summary["target_source"] == "camera" and summary["distance_source"].startswith("stand-in simulator truth")
    target = summary["target"]
    assert target["calibration_check"]["reprojection_px"] < target["calibration_check"]["max_px"]
    episode = target["episodes"][0]
    assert episode["truth_m"] == pytest.approx(placed, abs=1e-4) and episode["lost_ticks"] == 0
    assert target["error_against"] == "the stand-in's target (--score-truth)"
    assert target["error_cm_median"] == episode["error_cm"] < 2.0  # the p90 goal, for one target
    # the episode ends on the model's distance to the camera's estimate (--oracle-stop on a real arm), so the
    # tool ends within the threshold of the estimate: of the true target, within the threshold plus the
    # localisation error (a policy shown a squashed 640x480 frame ends 4.7-13 cm away)
    assert summary["final_distance_cm_mean"] <= 2.0 + episode["error_cm"] + 0.3, summary


def _stop_frame_test(protocol: str):
    """Whether a frame on the bus is the deploying side's stop frame for `protocol` (stop_mode "disable")."""
    if protocol == "mit":
        jmap = JointMap.default_for(PUMA)
        disables = {j.motor_id: get_codec(jmap.codec, j.motor_model).special_frame(Special.DISABLE)
                    for j in jmap.joints}
        return lambda m: disables.get(m.arbitration_id) == bytes(m.data)
    rpdo1 = {0x200 + n for n in range(1, 7)}
    return lambda m: m.arbitration_id in rpdo1 and int.from_bytes(bytes(m.data[:2]), "little") & 0x0F == 0


@pytest.mark.parametrize("protocol", ["mit", "cia402"])
def test_a_stand_in_killed_mid_episode_faults_the_deploying_side_which_stops_within_the_watchdog_time(
        tmp_path: Path, protocol: str) -> None:
    is_stop = _stop_frame_test(protocol)
    with stand_in(tmp_path, protocol) as arm:
        listener = open_bus("udp_multicast", arm.channel)
        heard: list[can.Message] = []
        listening = threading.Event()
        listening.set()

        def listen() -> None:
            while listening.is_set():
                msg = listener.recv(0.05)
                if msg is not None:
                    heard.append(msg)

        thread = threading.Thread(target=listen, daemon=True)
        thread.start()
        deploy = subprocess.Popen(_real_arm_deploy(arm, protocol, tmp_path / "killed", "--episodes", "1"),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            start = np.array(arm.truth()["tool_m"])
            deadline = time.monotonic() + 120
            while np.linalg.norm(np.array(arm.truth()["tool_m"]) - start) < 0.01:  # until the policy moves the arm
                assert deploy.poll() is None and time.monotonic() < deadline, "the episode never moved the arm"
                time.sleep(0.05)
            arm.process.send_signal(signal.SIGKILL)
            killed_at = time.time()
            out, err = deploy.communicate(timeout=60)
        finally:
            deploy.kill()
            listening.clear()
            thread.join(timeout=2)
            listener.shutdown()
    summary = json.loads(out.strip().splitlines()[-1])
    assert deploy.returncode == 1 and summary["faulted"] and summary["stops"]["fault"] == 1, err[-3000:]
    stops = [m.timestamp for m in heard if m.timestamp > killed_at and is_stop(m)]
    assert stops, f"no stop frame on the bus after the kill; deploy's log: {err[-2000:]}"
    delay_s = stops[0] - killed_at
    print(f"{protocol}: stop frames {delay_s * 1e3:.0f} ms after the kill (watchdog {MOCK_FEEDBACK_TIMEOUT_S} s)")
    assert delay_s <= MOCK_FEEDBACK_TIMEOUT_S + STOP_MARGIN_S
    # what ended it names what was lost: the drives' feedback (or heartbeat), or the stand-in's camera stream
    # when a frame was due before the watchdog's time
    reason = next((line for line in err.splitlines() if "episode stopped" in line), "")
    assert re.search(r"feedback watchdog|heartbeat consumer|camera", reason), err[-3000:]


# -- scoring by the stand-in's truth: refused where it does not apply, before anything connects ----------

@pytest.fixture
def no_backend(monkeypatch):
    """Fails the test if a backend is opened (input that should have been refused)."""
    import reach_stack.deploy as deploy_module

    def spy(*args, **kwargs):
        raise AssertionError("a backend was opened for input that should have been refused")

    monkeypatch.setattr(deploy_module, "open_backend", spy)


def _scored_deploy(tmp_path: Path, *extra: str) -> int:
    from reach_stack.cli import main

    return main(["deploy", "--policy", ORACLE_PUMA, "--robot", "puma560", "--backend", "can", "--oracle-stop",
                 "--episodes", "1", "--record", "0", "--out", str(tmp_path), *extra])


REAL = ("--interface", "udp_multicast", "--channel", "239.255.1.1:45001", "--joint-map", "map.json",
        "--camera", "http://127.0.0.1:1/stream.mjpg")


@pytest.mark.parametrize(("extra", "message"), [
    (("--mock", "--target", *TARGET), "sim and --mock score by their own simulator"),
    (REAL, "give deploy the same --target"),
    ((*REAL, "--target", *TARGET), "cannot read the stand-in's truth"),
])
def test_score_truth_is_refused_without_a_real_arm_a_target_or_a_stand_in(tmp_path, capsys, no_backend, extra,
                                                                            message) -> None:
    assert _scored_deploy(tmp_path, "--score-truth", "http://127.0.0.1:1/truth", *extra) == 1
    assert message in capsys.readouterr().err


def test_score_truth_refuses_a_target_other_than_the_stand_ins(tmp_path, capsys, no_backend) -> None:
    from reach_stack.stand_in import TruthReading

    elsewhere = TruthReading(np.zeros(3), np.array([0.5, 0.2, 0.4]), 0.6).to_json()
    with MjpegServer(lambda: np.zeros((8, 8, 3), np.uint8), json_routes={"/truth": lambda: elsewhere}) as server:
        code = _scored_deploy(tmp_path, *REAL, "--target", *TARGET,
                              "--score-truth", f"http://127.0.0.1:{server.port}/truth")
    assert code == 1
    err = capsys.readouterr().err
    assert "is not the stand-in's target [0.5, 0.2, 0.4]" in err
