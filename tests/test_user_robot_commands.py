"""A third-party URDF arm through the commands: render, train, resume, eval and deploy (mock CAN), and the
refusals of a config whose camera cannot see the tool, of policy joints that cannot move it, and of an
unknown robot. The arm is written here, not taken from the catalogue."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from hal.errors import HalError
from hal.sim.scene import SimScene, camera_matrices, check_camera_sees_home, default_camera_pose, project_point
from policies.checkpoint import load_checkpoint
from reach_stack.cli import main
from reach_stack.scene_objects import TargetBodies
from robots.catalogue import get_robot, list_robots
from robots.errors import RobotConfigError, UnknownRobotError
from robots.user_robot import load_user_robot, resolve_robot, robot_spec
from robots.workspace import ee_positions

INERTIAL = ('<inertial><mass value="0.5"/><inertia ixx="0.001" iyy="0.001" izz="0.001" ixy="0" ixz="0" iyz="0"/>'
            "</inertial>")


def desk_arm_urdf(upper_m: float = 0.3, fore_m: float = 0.25, hand_m: float = 0.08) -> str:
    """A four-joint arm (yaw, shoulder, elbow, wrist pitch) of cylinders, tool link 'tool'; lengths [m]."""
    def link(name: str, length: float, radius: float) -> str:
        visual = (f'<visual><origin xyz="0 0 {length / 2}"/><geometry><cylinder radius="{radius}" '
                  f'length="{max(length, 0.01)}"/></geometry></visual>')
        return f'<link name="{name}">{visual}{INERTIAL}</link>'

    def joint(name: str, parent: str, child: str, z: float, axis: str, limit: float) -> str:
        return (f'<joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
                f'<origin xyz="0 0 {z}"/><axis xyz="{axis}"/>'
                f'<limit lower="{-limit}" upper="{limit}" velocity="2" effort="50"/></joint>')

    return "\n".join([
        '<?xml version="1.0"?>', '<robot name="desk_arm">',
        link("base", 0.1, 0.06), link("turret", 0.1, 0.05), link("upper", upper_m, 0.035),
        link("fore", fore_m, 0.03), link("hand", hand_m, 0.025), f'<link name="tool">{INERTIAL}</link>',
        joint("yaw", "base", "turret", 0.1, "0 0 1", 2.6),
        joint("shoulder", "turret", "upper", 0.1, "0 1 0", 1.8),
        joint("elbow", "upper", "fore", upper_m, "0 1 0", 2.4),
        joint("wrist", "fore", "hand", fore_m, "0 1 0", 1.8),
        f'<joint name="tool_fixed" type="fixed"><parent link="hand"/><child link="tool"/>'
        f'<origin xyz="0 0 {hand_m}"/></joint>',
        "</robot>",
    ])


CONFIG = """name = "desk_arm"
urdf = "desk_arm.urdf"
ee_link = "tool"
policy_joints = ["yaw", "shoulder", "elbow"]

[joints.shoulder]
home_deg = 30

[joints.elbow]
home_deg = 60
"""


def write_arm(folder: Path, config: str = CONFIG, **lengths: float) -> Path:
    """The URDF and its TOML config in `folder`; returns the config's path."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "desk_arm.urdf").write_text(desk_arm_urdf(**lengths))
    path = folder / "desk_arm.toml"
    path.write_text(config)
    return path


@pytest.fixture()
def arm_config(tmp_path: Path) -> Path:
    return write_arm(tmp_path / "arm")


def _json_line(text: str) -> dict:
    return json.loads(text.strip().splitlines()[-1])


TINY = ["--targets", "fixed", "--eval-every", "60", "--eval-episodes", "1", "--checkpoint-every", "60",
        "--heldout-episodes", "1",
        "--set", "learning_starts=30", "--set", "batch_size=8", "--set", "replay_capacity=500",
        "--set", "epsilon_decay_steps=100", "--threads", "1", "--precision", "fp32", "--memory-format", "nchw",
        "--no-progress", "--json"]


def test_a_user_arm_renders_trains_resumes_evaluates_and_deploys_to_the_mock_can_arm(arm_config, tmp_path, capsys,
                                                                                      monkeypatch):
    monkeypatch.chdir(arm_config.parent)  # the config is given relative, as a user in its folder would
    t0 = time.perf_counter()
    view = tmp_path / "view.png"
    assert main(["render", "--robot", arm_config.name, "--targets", "fixed", "-o", str(view)]) == 0
    picture = cv2.cvtColor(cv2.imread(str(view)), cv2.COLOR_BGR2RGB).astype(int)
    colour = picture[:, picture.shape[1] // 2:]  # right half: the colour view
    r, g, b = colour[..., 0], colour[..., 1], colour[..., 2]
    assert colour.std() > 20  # not blank
    assert ((b - r > 40) & (b > 80)).sum() > 500  # the arm (blue-grey links) fills part of the view
    assert ((g > 150) & (r < 100) & (b < 120)).sum() > 50  # the green tool marker: the end effector in view
    assert ((r > 200) & (g > 200) & (b < 100)).sum() > 50  # the yellow target

    run = tmp_path / "run"
    # trained to a 5 m threshold: its mock CAN deployment below (oracle ends) ends at its first step, where the
    # untrained policy would walk the mock arm to the step limit
    assert main(["train", "--robot", arm_config.name, "--steps", "60", "--out", str(run), *TINY,
                 "--success-threshold-cm", "500"]) == 0
    assert _json_line(capsys.readouterr().out)["env_steps"] == 60
    stored = json.loads((run / "config.json").read_text())
    assert stored["train"]["robot"] == str(arm_config.resolve())  # absolute: the run resumes from anywhere
    assert stored["metadata"]["robot"] == "desk_arm"
    monkeypatch.chdir(tmp_path)  # resume from another folder, without --robot
    assert main(["train", "--out", str(run), "--resume", "--steps", "120", *TINY]) == 0
    assert _json_line(capsys.readouterr().out)["env_steps"] == 120
    meta = load_checkpoint(run / "checkpoints" / "latest.pt").metadata
    assert (meta.robot, meta.env_steps, meta.n_actions) == ("desk_arm", 120, 7)  # 3 policy joints, paper set + stop

    assert main(["eval", "--policy", str(run), "--robot", str(arm_config), "--targets", "fixed", "--episodes", "1",
                 "--record", "0", "--out", str(tmp_path / "eval"), "--json"]) == 0
    evaluated = _json_line(capsys.readouterr().out)
    assert evaluated["episodes"] == 1 and 0 <= evaluated["final_distance_cm_mean"] < 200

    assert main(["deploy", "--policy", str(run), "--robot", str(arm_config), "--backend", "can", "--mock",
                 "--target", "fixed", "--episodes", "1", "--record", "0", "--out", str(tmp_path / "deploy"),
                 "--oracle-stop", "--feedback-timeout", "5", "--json"]) == 0  # a generous watchdog: shared machine
    deployed = _json_line(capsys.readouterr().out)
    assert deployed["backend"] == "can+mock" and deployed["episodes"] == 1 and not deployed["faulted"]
    assert deployed["stops"]["step_limit"] == 0
    assert deployed["final_distance_cm_mean"] is not None and Path(deployed["can_log"]).stat().st_size > 0

    # the policy of this arm is refused for another one, saying which robot it is for
    assert main(["deploy", "--policy", str(run), "--robot", "puma560", "--backend", "sim", "--out",
                 str(tmp_path / "other")]) == 1
    err = capsys.readouterr().err
    assert "checkpoint has 'desk_arm', expected 'puma560'" in err and not (tmp_path / "other").exists()
    assert time.perf_counter() - t0 < 90


def test_the_derived_camera_sees_the_user_arm_where_the_projection_says(arm_config):
    desc = load_user_robot(arm_config)
    assert desc.camera is None
    eye, look_at = default_camera_pose(desc)
    home_ee = ee_positions(desc, desc.home[None])[0]
    assert np.linalg.norm(np.subtract(eye, look_at)) > 0.5  # framed from the reach, well away from the tool
    scene = SimScene(desc)
    TargetBodies(scene)  # the task's bodies: the target ball and the green tool marker
    try:
        ndc = project_point(*camera_matrices(scene.camera, scene.camera.eye_m, scene.camera.look_at_m), home_ee)
        image = scene.render().astype(int)
    finally:
        scene.close()
    green = (image[..., 1] > 150) & (image[..., 0] < 100) & (image[..., 2] < 120)
    rows, cols = np.nonzero(green)
    assert rows.size > 5
    h, w = green.shape
    expected = ((1 - ndc[1]) / 2 * h, (ndc[0] + 1) / 2 * w)  # image row down, column right
    assert abs(rows.mean() - expected[0]) < 3 and abs(cols.mean() - expected[1]) < 3


def test_catalogue_framing_is_unchanged():
    """The catalogue arms keep the framing their shipped policies were trained on, within 1 nm: the last bits
    differ between CPUs (AVX2 and AVX-512 machines disagree by ~3e-14 m), a changed framing would not."""
    for robot, (eye, look_at) in {
            "puma560": ((1.4685861591116334, -0.9411623314005598, 1.5085780637424726),
                        (0.44722736143096176, -0.09003000000000001, 0.657445732341913)),
            "rv6sl": ((1.625009877990745, -0.875004300869331, 1.3856964946858616),
                      (0.5750047169475477, 1.2833360602793093e-17, 0.5106921938165306))}.items():
        got_eye, got_look_at = default_camera_pose(get_robot(robot))
        assert np.allclose(got_eye, eye, rtol=0, atol=1e-9) and np.allclose(got_look_at, look_at, rtol=0, atol=1e-9)


def test_an_own_camera_in_the_config_is_used_and_one_that_misses_the_tool_is_refused(tmp_path, capsys):
    good = write_arm(tmp_path / "good", CONFIG + "\n[camera]\neye_m = [1.5, -1.2, 1.2]\nlook_at_m = [0.4, 0, 0.4]\n")
    assert default_camera_pose(load_user_robot(good)) == ((1.5, -1.2, 1.2), (0.4, 0.0, 0.4))

    away = write_arm(tmp_path / "away", CONFIG + "\n[camera]\neye_m = [1.5, 0, 0.5]\nlook_at_m = [3, 0, 0.5]\n")
    with pytest.raises(HalError, match="does not see the end effector 'tool' at home.*behind the camera"):
        check_camera_sees_home(load_user_robot(away))
    view, run = tmp_path / "view.png", tmp_path / "run"
    assert main(["render", "--robot", str(away), "-o", str(view)]) == 1
    err = capsys.readouterr().err
    assert "does not see the end effector" in err and "[camera] eye_m / look_at_m" in err and str(away) in err
    assert main(["train", "--robot", str(away), "--steps", "10", "--out", str(run), "--no-progress"]) == 1
    assert "does not see the end effector" in capsys.readouterr().err
    assert not view.exists() and not run.exists()  # nothing written

    aside = write_arm(tmp_path / "aside", CONFIG + "\n[camera]\neye_m = [0, -3, 0.5]\nlook_at_m = [3, -3, 0.5]\n")
    with pytest.raises(HalError, match="field of view"):
        check_camera_sees_home(load_user_robot(aside))
    bad = write_arm(tmp_path / "bad", CONFIG + "\n[camera]\neye_m = [1, 2]\nlook_at_m = [0, 0, 0]\n")
    with pytest.raises(RobotConfigError, match=r"\[camera\].*three finite numbers"):
        load_user_robot(bad)


def test_policy_joints_that_cannot_move_the_tool_are_refused_before_anything_is_written(tmp_path, capsys):
    flat = write_arm(tmp_path / "flat", upper_m=0.0, fore_m=0.0, hand_m=0.0)  # every link of zero length
    with pytest.raises(RobotConfigError, match="no target to reach") as info:
        load_user_robot(flat)
    assert "policy joints ['yaw', 'shoulder', 'elbow']" in str(info.value) and str(flat) in str(info.value)
    run = tmp_path / "run"
    assert main(["train", "--robot", str(flat), "--targets", "fixed", "--steps", "10", "--out", str(run),
                 "--no-progress"]) == 1
    assert "no target to reach" in capsys.readouterr().err and not run.exists()
    # a yaw joint alone cannot move a tool that sits on its axis (straight up at home)
    on_axis = write_arm(tmp_path / "axis", CONFIG.replace('["yaw", "shoulder", "elbow"]', '["yaw"]')
                        .split("[joints.shoulder]")[0])
    with pytest.raises(RobotConfigError, match="no target to reach"):
        load_user_robot(on_axis)


def test_an_unknown_robot_that_is_no_file_lists_the_catalogue_and_says_a_config_works(tmp_path, capsys):
    with pytest.raises(UnknownRobotError) as info:
        resolve_robot("my_arm")
    message = str(info.value)
    assert all(name in message for name in list_robots()) and "config" in message and ".toml" in message
    for command in (["render", "--robot", "my_arm", "-o", str(tmp_path / "v.png")],
                    ["train", "--robot", "my_arm", "--steps", "10", "--out", str(tmp_path / "run"), "--no-progress"],
                    ["eval", "--robot", "my_arm", "--out", str(tmp_path / "e")],
                    ["deploy", "--robot", "my_arm", "--out", str(tmp_path / "d")]):
        assert main(command) == 1
        err = capsys.readouterr().err
        assert "unknown robot 'my_arm'" in err and "puma560" in err and "user robot config" in err, command
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RobotConfigError, match="not found"):
        resolve_robot(str(tmp_path / "missing.toml"))


def test_a_user_arm_is_named_for_policy_files_and_not_as_a_catalogue_arm(tmp_path, arm_config):
    assert robot_spec("puma560") == "puma560"
    assert robot_spec(str(arm_config)) == str(arm_config.resolve())
    for name, why in (("puma560", "catalogue robot's"), ("my arm", "not a robot name")):
        path = write_arm(tmp_path / name.replace(" ", "_"), CONFIG.replace('name = "desk_arm"', f'name = "{name}"'))
        with pytest.raises(RobotConfigError, match=why):
            load_user_robot(path)


def test_an_experiment_sweeps_a_user_arm_named_by_its_name(arm_config, tmp_path, capsys):
    from reach_stack.experiments.sweep import resolve_robots

    assert resolve_robots(str(arm_config), ("puma560",)) == (str(arm_config.resolve()),)  # workers resolve it
    assert resolve_robots("rv6sl", ("puma560",)) == ("rv6sl",)
    out = tmp_path / "exp"
    assert main(["experiment", "robots", "--robot", str(arm_config), "--quick", "--seeds", "1", "--out", str(out),
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["jobs"] == {"done": 1, "skipped": 0, "failed": 0}, summary
    assert "desk_arm" in json.dumps(summary["summary"]) and str(arm_config) not in json.dumps(summary["summary"])
    checkpoints = list(out.rglob("best.pt"))
    assert checkpoints and all("desk_arm" in str(c.relative_to(out)) for c in checkpoints), checkpoints
    assert load_checkpoint(checkpoints[0]).metadata.robot == "desk_arm"
    with pytest.raises(RobotConfigError):
        resolve_robots(str(write_arm(tmp_path / "bad", CONFIG.replace('ee_link = "tool"', 'ee_link = "nope"'))),
                       ("puma560",))


@pytest.mark.parametrize("bench", [["kinematics", "--n", "5"], ["rig", "--poses", "2", "--distances-cm", "5"],
                                   ["localisation", "--n", "2"]], ids=lambda b: b[0])
def test_the_benchmarks_take_a_user_arm_config(bench, arm_config, capsys):
    assert main(["bench", *bench, "--robots", str(arm_config), "--json"]) == 0
    assert "desk_arm" in capsys.readouterr().out
    assert main(["bench", bench[0], "--robots", "my_arm", "--json"]) == 1
    assert "unknown robot 'my_arm'" in capsys.readouterr().err
