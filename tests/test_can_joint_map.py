"""Joint-map calibration files: validated on load, written atomically, joint<->motor mapping."""

from __future__ import annotations

import json
import os
from dataclasses import replace

import numpy as np
import pytest

from hal.can.errors import CalibrationFileError
from hal.can.joint_map import SCHEMA_VERSION, JointMap
from robots.catalogue import get_robot


@pytest.fixture()
def puma_map() -> JointMap:
    return JointMap.default_for(get_robot("puma560"))


def _mutated(jmap: JointMap, **changes) -> dict:
    data = jmap.to_dict()
    for key, value in changes.items():
        index, field = key.split("__")
        data["joints"][int(index[1:])][field] = value
    return data


def test_save_then_load_gives_the_same_map(tmp_path, puma_map: JointMap) -> None:
    path = puma_map.save(tmp_path / "sub" / "calib.json")
    assert JointMap.load(path) == puma_map
    assert json.loads(path.read_text())["schema_version"] == SCHEMA_VERSION
    assert [p.name for p in path.parent.iterdir()] == ["calib.json"]  # no temporary file left behind


def test_a_failed_write_leaves_the_old_file_intact(tmp_path, puma_map: JointMap, monkeypatch) -> None:
    path = puma_map.save(tmp_path / "calib.json")
    before = path.read_text()

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        puma_map.save(path)
    assert path.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["calib.json"]


def test_mapping_applies_direction_gear_and_offset_and_inverts(puma_map: JointMap) -> None:
    data = _mutated(puma_map, j0__direction=-1, j1__gear_ratio=2.0, j2__zero_offset_rad=0.5)
    jmap = JointMap.from_dict(data)
    q = np.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.0])
    v = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    p_m, v_m = jmap.to_motor(q, v)
    np.testing.assert_allclose(p_m[:3], [-0.1, 0.4, 0.8])
    np.testing.assert_allclose(v_m[:3], [-1.0, 2.0, 1.0])
    q_back, v_back = jmap.to_joint(p_m, v_m)
    np.testing.assert_allclose(q_back, q)
    np.testing.assert_allclose(v_back, v)


@pytest.mark.parametrize(("change", "message"), [
    ({"j1__motor_id": 1}, "duplicate motor ids"),
    ({"j0__direction": 2}, "direction must be 1 or -1"),
    ({"j0__gear_ratio": 0.0}, "gear_ratio must be a positive"),
    ({"j0__gear_ratio": float("nan")}, "finite number"),
    ({"j0__zero_offset_rad": float("inf")}, "finite number"),
    ({"j0__motor_id": 0x800}, "motor_id 2048 must be in 1..2047"),
    ({"j0__motor_id": "1"}, "'motor_id' must be an integer"),
    ({"j0__motor_model": "dm9999"}, "unknown motor model 'dm9999'"),
    ({"j1__motor_id": 0x21, "j1__feedback_id": 17}, "shared by several joints"),  # same low nibble
    ({"j0__feedback_id": 2}, "both as a command id and a feedback id"),
    ({"j0__colour": "red"}, "unknown keys \\['colour'\\]"),
])
def test_invalid_entries_are_refused_naming_the_problem(puma_map: JointMap, change, message) -> None:
    with pytest.raises(CalibrationFileError, match=message):
        JointMap.from_dict(_mutated(puma_map, **change))


def test_schema_version_and_required_keys_are_checked(puma_map: JointMap) -> None:
    data = puma_map.to_dict()
    with pytest.raises(CalibrationFileError, match="schema_version 99 is not supported"):
        JointMap.from_dict({**data, "schema_version": 99})
    with pytest.raises(CalibrationFileError, match="missing key 'robot'"):
        JointMap.from_dict({k: v for k, v in data.items() if k != "robot"})
    with pytest.raises(CalibrationFileError, match="non-empty list"):
        JointMap.from_dict({**data, "joints": []})


def test_missing_or_broken_files_are_clear_errors(tmp_path) -> None:
    with pytest.raises(CalibrationFileError, match="does not exist"):
        JointMap.load(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CalibrationFileError, match="not valid JSON"):
        JointMap.load(bad)


def test_a_map_must_fit_its_robot(puma_map: JointMap) -> None:
    puma = get_robot("puma560")
    puma_map.check_fits(puma)
    with pytest.raises(CalibrationFileError, match="is for robot 'puma560'"):
        puma_map.check_fits(get_robot("rv6sl"))
    geared = JointMap.from_dict(_mutated(puma_map, j0__gear_ratio=50.0))
    with pytest.raises(CalibrationFileError, match="outside motor model 'dm4340' range"):
        geared.check_fits(puma)
    short = JointMap(robot="puma560", codec="mit", joints=puma_map.joints[:3])
    with pytest.raises(CalibrationFileError, match="3 joints, robot 'puma560' has 6"):
        short.check_fits(puma)


def test_inline_motor_models_are_used_for_that_file_only(puma_map: JointMap) -> None:
    data = puma_map.to_dict()
    data["motor_models"].append({"name": "wide-inline", "p_min_rad": -100.0, "p_max_rad": 100.0,
                                 "v_min_rad_s": -5.0, "v_max_rad_s": 5.0, "t_min_nm": -1.0, "t_max_nm": 1.0})
    data["joints"][0]["motor_model"] = "wide-inline"
    data["joints"][0]["gear_ratio"] = 20.0
    jmap = JointMap.from_dict(data)
    jmap.check_fits(get_robot("puma560"))
    assert jmap.joints[0].motor_model.p_max_rad == 100.0


def _swapped(jmap: JointMap, a: int, b: int) -> dict:
    data = jmap.to_dict()
    data["joints"][a], data["joints"][b] = data["joints"][b], data["joints"][a]
    return data


def test_entries_in_another_order_than_the_robot_are_refused_showing_both_orders(puma_map: JointMap,
                                                                                 tmp_path) -> None:
    path = tmp_path / "swapped.json"
    path.write_text(json.dumps(_swapped(puma_map, 0, 1)))
    before = path.read_text()
    jmap = JointMap.load(path)  # a valid file on its own ...
    with pytest.raises(CalibrationFileError, match="another order") as info:
        jmap.check_fits(get_robot("puma560"))  # ... but not for this robot
    message = str(info.value)
    assert "['joint2', 'joint1', 'joint3'" in message and "['joint1', 'joint2', 'joint3'" in message
    assert path.read_text() == before


def test_unknown_missing_or_duplicated_joint_names_are_refused(puma_map: JointMap) -> None:
    renamed = JointMap(robot="puma560", codec="mit",
                       joints=(replace(puma_map.joints[0], joint="joint9"), *puma_map.joints[1:]))
    with pytest.raises(CalibrationFileError, match=r"unknown joint\(s\) \['joint9'\]; missing joint\(s\) "
                                                   r"\['joint1'\]"):
        renamed.check_fits(get_robot("puma560"))
    data = puma_map.to_dict()
    data["joints"][0]["joint"] = "joint2"
    with pytest.raises(CalibrationFileError, match=r"duplicate joint names: \['joint2'\]"):
        JointMap.from_dict(data)


def test_a_swapped_map_never_reaches_a_can_arm(puma_map: JointMap) -> None:
    from hal.can.arm import CanArm, CanArmConfig

    with pytest.raises(CalibrationFileError, match="another order"):
        CanArm(get_robot("puma560"), can_config=CanArmConfig(joint_map=JointMap.from_dict(_swapped(puma_map, 0, 1))))


def test_a_missing_feedback_id_has_its_own_message(puma_map: JointMap) -> None:
    data = puma_map.to_dict()
    del data["joints"][2]["feedback_id"]
    with pytest.raises(CalibrationFileError, match=r"joints\[2\] \(joint 'joint3', motor id 3\): missing "
                                                   r"'feedback_id'") as info:
        JointMap.from_dict(data)
    assert "used both" not in str(info.value)
