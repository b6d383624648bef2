"""Generated URDFs: clean loads (pybullet, Pinocchio, check_urdf), limits, inertials, atomic writes."""

from __future__ import annotations

import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from robots.catalogue import get_robot
from robots.description import scaled
from robots.urdf import to_urdf, urdf_file, write_urdf

ROBOTS = ["puma560", "rv6sl"]
PYBULLET_BANNER = "pybullet build time"

LOADER = """
import sys
import pybullet as p
import pinocchio as pin
client = p.connect(p.DIRECT)
p.loadURDF(sys.argv[1], useFixedBase=True, physicsClientId=client)
p.disconnect(client)
pin.buildModelFromUrdf(sys.argv[1])
print("LOADED")
"""


def _load_output(path: Path) -> list[str]:
    """Every line pybullet (C stdout) and Pinocchio print while loading, banner dropped."""
    out = subprocess.run([sys.executable, "-c", LOADER, str(path)], capture_output=True, text=True,
                         timeout=60, check=True)
    lines = (out.stdout + out.stderr).splitlines()
    return [line for line in lines if line.strip() and not line.startswith(PYBULLET_BANNER)]


@pytest.mark.parametrize("name", ROBOTS)
def test_pybullet_and_pinocchio_load_without_warnings(name: str, tmp_path: Path) -> None:
    path = write_urdf(scaled(get_robot(name), (1.1, 0.9, 1.0, 1.2, 1.0, 1.0)), tmp_path / f"{name}.urdf")
    assert _load_output(path) == ["LOADED"]


def test_the_warning_check_sees_pybullet_warnings(tmp_path: Path) -> None:
    """Negative control: the same URDF without inertials makes pybullet warn, and the check sees it."""
    text = to_urdf(get_robot("rv6sl"))
    root = ET.fromstring(text)
    for link in root.findall("link"):
        link.remove(link.find("inertial"))
    path = tmp_path / "no_inertial.urdf"
    path.write_text(ET.tostring(root, encoding="unicode"))
    assert any("inertial" in line.lower() for line in _load_output(path))


@pytest.mark.skipif(shutil.which("check_urdf") is None, reason="check_urdf (liburdfdom-tools) not installed")
@pytest.mark.parametrize("name", ROBOTS)
def test_check_urdf_accepts_the_generated_urdf(name: str, tmp_path: Path) -> None:
    path = write_urdf(get_robot(name), tmp_path / f"{name}.urdf")
    out = subprocess.run(["check_urdf", str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "Successfully Parsed XML" in out.stdout


@pytest.mark.parametrize("name", ROBOTS)
def test_urdf_structure_limits_and_inertials_follow_the_description(name: str) -> None:
    desc = get_robot(name)
    root = ET.fromstring(to_urdf(desc))
    links = [link.get("name") for link in root.findall("link")]
    assert links == ["base_link"] + [f"link{i}" for i in range(1, 7)] + [desc.ee_frame]
    joints = root.findall("joint")
    assert [j.get("name") for j in joints] == list(desc.joint_names) + ["ee_joint"]
    assert joints[-1].get("type") == "fixed"
    for i, joint in enumerate(joints[:-1]):
        assert joint.get("type") == "revolute"
        limit = joint.find("limit")
        assert float(limit.get("lower")) == desc.lower_rad[i]
        assert float(limit.get("upper")) == desc.upper_rad[i]
        assert float(limit.get("velocity")) == desc.max_velocity_rad_s[i]
        assert float(limit.get("effort")) > 0
    for link in root.findall("link"):
        inertial = link.find("inertial")
        assert float(inertial.find("mass").get("value")) > 0
        moments = np.array([float(inertial.find("inertia").get(k)) for k in ("ixx", "iyy", "izz")])
        assert np.all(moments > 0)
        assert np.all(moments <= moments.sum() - moments + 1e-12)  # triangle inequality: physical
    materials = {m.get("name") for m in root.findall("material")}
    for visual in root.iter("visual"):
        assert visual.find("material").get("name") in materials


def test_link_cylinders_are_sized_from_the_dh_lengths() -> None:
    desc = get_robot("rv6sl")
    root = ET.fromstring(to_urdf(scaled(desc, 1.5)))
    link2 = next(link for link in root.findall("link") if link.get("name") == "link2")
    lengths = sorted(float(c.get("length")) for c in link2.iter("cylinder"))
    assert pytest.approx(1.5 * desc.dh[1].a_m) in lengths  # a2 of the scaled arm


def test_write_urdf_is_atomic_and_leaves_no_temp_files(tmp_path: Path, monkeypatch) -> None:
    target = tmp_path / "arm.urdf"
    target.write_text("old")

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr("robots.urdf.os.replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        write_urdf(get_robot("puma560"), target)
    assert target.read_text() == "old"
    assert sorted(tmp_path.iterdir()) == [target]
    monkeypatch.undo()
    write_urdf(get_robot("puma560"), target)
    assert target.read_text() == to_urdf(get_robot("puma560"))
    assert sorted(tmp_path.iterdir()) == [target]


def test_urdf_file_is_cached_per_description(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("REACH_STACK_CACHE", str(tmp_path))
    desc = get_robot("rv6sl")
    first = urdf_file(desc)
    assert first.parent == tmp_path / "urdf"
    assert urdf_file(desc) == first
    other = urdf_file(scaled(desc, 1.1))
    assert other != first
    assert first.read_text() == to_urdf(desc)
