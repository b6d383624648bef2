"""`reach-stack robots ...` and `reach-stack bench kinematics` through reach_stack.cli.main."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from reach_stack.cli import main
from robots.catalogue import get_robot
from robots.description import scaled
from robots.dh import dh_ee_position
from robots.urdf import to_urdf, write_urdf


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_robots_lists_the_catalogue(capsys) -> None:
    code, out, _ = _run(capsys, "robots")
    assert code == 0
    assert "puma560" in out and "rv6sl" in out and "0.9016" in out
    code, out, _ = _run(capsys, "robots", "--json")
    assert code == 0 and [r["name"] for r in json.loads(out)] == ["puma560", "rv6sl"]


def test_show_prints_dh_limits_in_degrees_and_reach(capsys) -> None:
    code, out, _ = _run(capsys, "robots", "show", "rv6sl")
    assert code == 0
    assert "0.4250" in out and "-92.000" in out and "267.000" in out and "0.9016 m" in out
    code, out, _ = _run(capsys, "robots", "show", "rv6sl", "--json")
    info = json.loads(out)
    assert info["lower_deg"][1] == pytest.approx(-92.0)
    assert info["dh"][4]["theta_offset_deg"] == pytest.approx(180.0)
    assert info["wrist_centre_reach_m"] == pytest.approx(0.9016, abs=1e-3)


def test_fk_takes_degrees_and_prints_metres(capsys) -> None:
    q_deg = [10, 20, 30, 40, 50, 60]
    code, out, _ = _run(capsys, "robots", "fk", "puma560", "--q", *map(str, q_deg), "--json")
    assert code == 0
    expected = dh_ee_position(get_robot("puma560"), np.deg2rad(q_deg))
    np.testing.assert_allclose(json.loads(out)["position_m"], expected, atol=1e-9)
    code, out, _ = _run(capsys, "robots", "fk", "puma560", "--q", *map(str, q_deg), "--scale", "1.1")
    assert code == 0 and "position_m" in out


def test_ik_solves_a_reachable_target(capsys) -> None:
    desc = get_robot("rv6sl")
    target = dh_ee_position(desc, desc.home + np.deg2rad([20, -10, 15, 0, 10, 0]))
    code, out, _ = _run(capsys, "robots", "ik", "rv6sl", "--target", *map(str, target), "--json")
    assert code == 0
    res = json.loads(out)
    assert res["success"] and res["residual_m"] <= 1e-4
    np.testing.assert_allclose(dh_ee_position(desc, np.deg2rad(res["q_deg"])), target, atol=2e-4)
    code, out, _ = _run(capsys, "robots", "ik", "rv6sl", "--target", *map(str, target), "--joints", "policy")
    assert code == 0 and "success: True" in out


def test_ik_unreachable_target_exits_nonzero_with_the_closest_distance(capsys) -> None:
    code, out, err = _run(capsys, "robots", "ik", "puma560", "--target", "3", "0", "0.5", "--json")
    assert code == 1
    res = json.loads(out)
    assert res["success"] is False
    assert "unreachable" in err and f"{res['residual_m']:.4f} m" in err
    lower, upper = np.array(get_robot("puma560").lower_rad), np.array(get_robot("puma560").upper_rad)
    q = np.deg2rad(res["q_deg"])
    assert np.all(q >= lower - 1e-6) and np.all(q <= upper + 1e-6)  # q_deg is rounded to 1e-6 deg


def test_urdf_writes_the_scaled_description(tmp_path: Path, capsys) -> None:
    path = tmp_path / "sub" / "puma.urdf"
    code, out, _ = _run(capsys, "robots", "urdf", "puma560", "--scale", *["1.1"] * 6, "-o", str(path))
    assert code == 0 and str(path) in out
    assert path.read_text() == to_urdf(scaled(get_robot("puma560"), [1.1] * 6))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["robots", "show", "ur5"], "known robots: puma560, rv6sl"),
        (["robots", "fk", "puma560", "--q", "0", "0", "0"], "needs 6 joint values"),
        (["robots", "fk", "puma560", "--q", "0", "0", "0", "0", "0", "nan"], "finite"),
        (["robots", "fk", "rv6sl", "--q", "0", "140", "0", "0", "0", "0"],
         r"joint2.*\[-92.000, 135.000\] deg"),
        (["robots", "urdf", "rv6sl", "--scale", "1", "2", "-o", "x.urdf"], "1 or 6 factors"),
        (["robots", "ik", "rv6sl", "--target", "0.5", "0", "0.5", "--q0", "0"], "needs 6 joint values"),
    ],
)
def test_bad_input_exits_nonzero_with_a_clear_message(argv, message: str, capsys, tmp_path,
                                                      monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    code, _, err = _run(capsys, *argv)
    assert code == 1
    assert err.startswith("error: ")
    assert re.search(message, err), err
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_a_user_config_path_works_as_a_robot_argument(tmp_path: Path, capsys) -> None:
    write_urdf(get_robot("puma560"), tmp_path / "arm.urdf")
    (tmp_path / "arm.toml").write_text('urdf = "arm.urdf"\nee_link = "ee"\npolicy_joints = ["joint1"]\n')
    code, out, _ = _run(capsys, "robots", "fk", str(tmp_path / "arm.toml"), "--q", *["5"] * 6, "--json")
    assert code == 0
    expected = dh_ee_position(get_robot("puma560"), np.deg2rad([5] * 6))
    np.testing.assert_allclose(json.loads(out)["position_m"], expected, atol=1e-9)
    code, out, _ = _run(capsys, "robots", "show", str(tmp_path / "arm.toml"))
    assert code == 0 and "n/a (URDF)" in out


@pytest.mark.parametrize("sub", ["show", "urdf", "fk", "ik"])
def test_every_robots_command_has_help(sub: str, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["robots", sub, "--help"])
    assert exc.value.code == 0
    assert "ROBOT" in capsys.readouterr().out


def test_bench_kinematics_reports_timings_and_success(capsys) -> None:
    code, out, _ = _run(capsys, "bench", "kinematics", "--n", "20", "--json")
    assert code == 0
    results = json.loads(out)
    assert [r["robot"] for r in results] == ["puma560", "rv6sl"]
    for r in results:
        assert r["fk_pinocchio_us"] > 0 and r["fk_dh_numpy_us"] > 0
        assert 0.0 <= r["ik_all_joints"]["success_rate"] <= 1.0
        assert r["ik_policy_joints"]["mean_us"] > 0
