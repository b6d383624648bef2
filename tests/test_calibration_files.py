"""Versioned calibration files: round trip, refusal of foreign files, atomic writes, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibration.errors import CalibrationFileError
from calibration.extrinsics import look_at_extrinsics
from calibration.files import load_extrinsics, load_intrinsics, load_kinematics, save_result
from calibration.intrinsics import CameraIntrinsics
from calibration.kinematic import KinematicCalibration
from reach_stack.cli import main
from robots.catalogue import get_robot


def _intr(camera="cam0"):
    return CameraIntrinsics(camera, 640, 480, 580.0, 581.0, 320.2, 239.1, (0.01, -0.02, 0.0, 0.0, 0.0))


def test_round_trip_of_each_kind(tmp_path):
    intr = _intr()
    extr = look_at_extrinsics("cam0", "puma560", (1.6, -1.2, 1.3), (0.4, 0.0, 0.3))
    kin = KinematicCalibration("puma560", "per_row", (1.1, 1.2, 1.05, 1.1, 1.0, 1.0), (0.001,) * 4 + (0.0,) * 2,
                               0.001, 20)
    save_result(tmp_path / "i.json", intr, {"rms_px": 0.3})
    save_result(tmp_path / "e.json", extr)
    save_result(tmp_path / "k.json", kin)
    assert load_intrinsics(tmp_path / "i.json", camera="cam0", image_size=(640, 480)) == intr
    got = load_extrinsics(tmp_path / "e.json", camera="cam0", robot="puma560")
    assert np.allclose(got.R, extr.R) and np.allclose(got.t, extr.t)
    assert load_kinematics(tmp_path / "k.json", robot=get_robot("puma560")) == kin


def test_files_for_another_camera_robot_or_size_are_refused(tmp_path):
    save_result(tmp_path / "i.json", _intr("cam0"))
    with pytest.raises(CalibrationFileError, match="made for camera 'cam0', not 'cam1'"):
        load_intrinsics(tmp_path / "i.json", camera="cam1")
    with pytest.raises(CalibrationFileError, match=r"image size \(640, 480\), not \(320, 240\)"):
        load_intrinsics(tmp_path / "i.json", image_size=(320, 240))
    save_result(tmp_path / "e.json", look_at_extrinsics("cam0", "puma560", (1, -1, 1), (0, 0, 0)))
    with pytest.raises(CalibrationFileError, match="made for robot 'puma560', not 'rv6sl'"):
        load_extrinsics(tmp_path / "e.json", robot="rv6sl")
    kin = KinematicCalibration("puma560", "global", (1.1,) * 6, (0.001,) * 6, 0.001, 20)
    save_result(tmp_path / "k.json", kin)
    with pytest.raises(CalibrationFileError, match="robot 'puma560', not 'rv6sl'"):
        load_kinematics(tmp_path / "k.json", robot=get_robot("rv6sl"))


def test_wrong_kind_version_or_garbage_is_refused(tmp_path):
    save_result(tmp_path / "i.json", _intr())
    with pytest.raises(CalibrationFileError, match="holds 'intrinsics' calibration, expected 'extrinsics'"):
        load_extrinsics(tmp_path / "i.json")
    doc = json.loads((tmp_path / "i.json").read_text())
    doc["version"] = 99
    (tmp_path / "v.json").write_text(json.dumps(doc))
    with pytest.raises(CalibrationFileError, match="version 99"):
        load_intrinsics(tmp_path / "v.json")
    (tmp_path / "g.json").write_text("{not json")
    with pytest.raises(CalibrationFileError, match="not readable JSON"):
        load_intrinsics(tmp_path / "g.json")
    with pytest.raises(CalibrationFileError, match="does not exist"):
        load_intrinsics(tmp_path / "missing.json")
    doc = json.loads((tmp_path / "i.json").read_text())
    del doc["data"]["fx_px"]
    (tmp_path / "m.json").write_text(json.dumps(doc))
    with pytest.raises(CalibrationFileError, match="malformed intrinsics"):
        load_intrinsics(tmp_path / "m.json")


def test_cli_kinematics_sim_writes_file_and_json_report(tmp_path, capsys):
    out = tmp_path / "kin.json"
    rc = main(["calibrate", "kinematics", "--sim", "--scale", "1.12", "--seed", "77", "-o", str(out), "--json"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report["truth_error"]["max_rel"] < 0.005
    assert load_kinematics(out, robot=get_robot("puma560")).factors[1] == pytest.approx(1.12, rel=0.005)


def test_cli_failed_camera_calibration_leaves_the_old_file_untouched(tmp_path, capsys):
    import cv2

    images = tmp_path / "imgs"
    images.mkdir()
    for i in range(3):
        cv2.imwrite(str(images / f"blank{i}.png"), np.full((240, 320, 3), 200, np.uint8))
    out = tmp_path / "intrinsics.json"
    save_result(out, _intr())
    before = out.read_bytes()
    rc = main(["calibrate", "camera", "--images", str(images), "-o", str(out)])
    assert rc == 1
    assert "board was found in none of the 3 images" in capsys.readouterr().err
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["imgs", "intrinsics.json"]  # no temp files left
