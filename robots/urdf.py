"""One description -> one URDF, so pybullet and Pinocchio load exactly the same arm.

Construction (exact agreement with `robots.dh`): URDF link i (i = 1..n) is the DH frame i-1
turned by Rz(theta_offset_i + q_i). Joint i therefore has its axis on z and its origin, in
the parent link's frame, at Tz(d)·Tx(a)·Rx(alpha) of row i-1 (identity for joint 1) followed
by Rz(theta_offset_i). A fixed joint `ee_joint` puts the end-effector link (desc.ee_frame) at
Tz(d_n)·Tx(a_n)·Rx(alpha_n) of link n: the DH flange frame n.

Shapes are primitive (cheap TinyRenderer frames): on each link a joint housing along the joint
axis plus cylinders along d (z) and a (x) of its DH row, radius from desc.link_radii_m; a disc
for the base. Inertials come from the collision volumes at LINK_DENSITY_KG_M3, diagonalised
(pybullet reads only the diagonal, so the principal axes go into the inertial origin).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from robots.description import DHRow, RobotDescription
from robots.dh import dh_rows
from robots.errors import RobotConfigError
from robots.files import atomic_write_text

# Nominal density of the drawn primitives (hollow cast links): the DH-sized cylinders then weigh
# about what the real arms do (Puma 560 upper arm ~14 kg here, 17.4 kg in Corke's model).
LINK_DENSITY_KG_M3 = 1500.0
# Radius used when a description gives no link radii [m].
DEFAULT_LINK_RADIUS_M = 0.05
# Effort limit = margin x torque holding the distal links level against gravity, lever = the
# distal DH lengths plus the joint housing.
EFFORT_GRAVITY_MARGIN = 2.0
GRAVITY_M_S2 = 9.81
# The flange carries a small marker (visual + a token inertial, no collision).
EE_MARKER_MASS_KG = 0.01
# Segments shorter than this are not drawn [m].
MIN_SEGMENT_M = 1e-6

MATERIALS: dict[str, tuple[float, float, float, float]] = {
    "base_grey": (0.35, 0.35, 0.38, 1.0),
    "link_orange": (0.93, 0.49, 0.13, 1.0),
    "joint_dark": (0.15, 0.15, 0.17, 1.0),
    "tool_red": (0.85, 0.1, 0.1, 1.0),
}


@dataclass(frozen=True)
class Cylinder:
    """A cylinder primitive in a link frame: centre [m], unit axis, radius [m], length [m]."""

    centre: tuple[float, float, float]
    axis: tuple[float, float, float]
    radius_m: float
    length_m: float
    material: str

    @property
    def mass_kg(self) -> float:
        return LINK_DENSITY_KG_M3 * np.pi * self.radius_m**2 * self.length_m


def _f(x: float) -> str:
    """Full-precision float text (repr round-trips exactly)."""
    return repr(float(x)) if abs(x) > 1e-300 else "0.0"


def _vec(v) -> str:
    return " ".join(_f(x) for x in v)


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def matrix_to_rpy(rot: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw [rad] of a rotation matrix, R = Rz(yaw)·Ry(pitch)·Rx(roll).

    At pitch = ±90° (gimbal lock) roll is set to 0 and yaw carries the whole turn.
    """
    pitch = float(np.arctan2(-rot[2, 0], np.hypot(rot[0, 0], rot[1, 0])))
    if np.hypot(rot[0, 0], rot[1, 0]) < 1e-9:
        return 0.0, pitch, float(np.arctan2(-rot[0, 1], rot[1, 1]))
    return float(np.arctan2(rot[2, 1], rot[2, 2])), pitch, float(np.arctan2(rot[1, 0], rot[0, 0]))


def _row_fixed(row: DHRow) -> tuple[np.ndarray, np.ndarray]:
    """Translation and rotation of Tz(d)·Tx(a)·Rx(alpha) of one row."""
    return np.array([row.a_m, 0.0, row.d_m]), _rot_x(row.alpha_rad)


def joint_origins(desc: RobotDescription) -> list[tuple[np.ndarray, np.ndarray]]:
    """(xyz [m], rotation) of joints 1..n in their parent links' frames, then of ee_joint."""
    rows = dh_rows(desc)
    origins = []
    for i, row in enumerate(rows):
        xyz, rot = (np.zeros(3), np.eye(3)) if i == 0 else _row_fixed(rows[i - 1])
        origins.append((xyz, rot @ _rot_z(row.theta_offset_rad)))
    origins.append(_row_fixed(rows[-1]))
    return origins


def _radius(desc: RobotDescription, i: int) -> float:
    radii = desc.link_radii_m
    if not radii:
        return DEFAULT_LINK_RADIUS_M
    return float(radii[min(i, len(radii) - 1)])


def link_shapes(desc: RobotDescription, i: int) -> list[Cylinder]:
    """Primitive cylinders of link i+1 (0-based row i) in its URDF frame."""
    row = dh_rows(desc)[i]
    r = _radius(desc, i)
    shapes = [Cylinder((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 1.15 * r, 2.0 * r, "joint_dark")]
    if abs(row.d_m) > MIN_SEGMENT_M:
        shapes.append(Cylinder((0.0, 0.0, row.d_m / 2), (0.0, 0.0, 1.0), r, abs(row.d_m), "link_orange"))
    if abs(row.a_m) > MIN_SEGMENT_M:
        shapes.append(Cylinder((row.a_m / 2, 0.0, row.d_m), (1.0, 0.0, 0.0), r, abs(row.a_m), "link_orange"))
    return shapes


def base_shapes(desc: RobotDescription) -> list[Cylinder]:
    """The base disc below joint 1: radius 1.5 x link-1 radius, height 1 x link-1 radius."""
    r = _radius(desc, 0)
    return [Cylinder((0.0, 0.0, r / 2), (0.0, 0.0, 1.0), 1.5 * r, r, "base_grey")]


def _axis_rotation(axis: tuple[float, float, float]) -> np.ndarray:
    """A rotation taking z onto `axis` (only the z and x axes are used here)."""
    if np.allclose(axis, (0.0, 0.0, 1.0)):
        return np.eye(3)
    if np.allclose(axis, (1.0, 0.0, 0.0)):
        return np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # Ry(+90°)
    raise ValueError(f"unsupported cylinder axis {axis}")


def inertial_of(shapes: list[Cylinder]) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Mass [kg], centre of mass [m], principal moments [kg m²] and principal axes (rotation)."""
    masses = np.array([s.mass_kg for s in shapes])
    centres = np.array([s.centre for s in shapes])
    mass = float(masses.sum())
    com = (masses[:, None] * centres).sum(axis=0) / mass
    inertia = np.zeros((3, 3))
    for s, m, c in zip(shapes, masses, centres, strict=True):
        across = m * (3 * s.radius_m**2 + s.length_m**2) / 12
        local = np.diag([across, across, m * s.radius_m**2 / 2])
        rot = _axis_rotation(s.axis)
        offset = c - com
        inertia += rot @ local @ rot.T + m * (offset @ offset * np.eye(3) - np.outer(offset, offset))
    moments, axes = np.linalg.eigh(inertia)
    if np.linalg.det(axes) < 0:
        axes[:, 0] = -axes[:, 0]
    return mass, com, moments, axes


def _origin(xyz, rot: np.ndarray) -> str:
    return f'<origin xyz="{_vec(xyz)}" rpy="{_vec(matrix_to_rpy(rot))}"/>'


def _cylinder_xml(s: Cylinder) -> list[str]:
    origin = _origin(s.centre, _axis_rotation(s.axis))
    geom = f'<geometry><cylinder radius="{_f(s.radius_m)}" length="{_f(s.length_m)}"/></geometry>'
    return [
        f"    <visual>{origin}{geom}<material name={quoteattr(s.material)}/></visual>",
        f"    <collision>{origin}{geom}</collision>",
    ]


def _inertial_xml(mass: float, com, moments, axes: np.ndarray) -> str:
    ixx, iyy, izz = (_f(m) for m in moments)
    return (
        f'    <inertial>{_origin(com, axes)}<mass value="{_f(mass)}"/>'
        f'<inertia ixx="{ixx}" ixy="0" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/></inertial>'
    )


def _link_xml(name: str, shapes: list[Cylinder]) -> list[str]:
    lines = [f"  <link name={quoteattr(name)}>", _inertial_xml(*inertial_of(shapes))]
    for s in shapes:
        lines += _cylinder_xml(s)
    return lines + ["  </link>"]


def _ee_link_xml(desc: RobotDescription) -> list[str]:
    r = 0.8 * _radius(desc, desc.n_joints - 1)
    moment = _f(2 * EE_MARKER_MASS_KG * r**2 / 5)
    return [
        f"  <link name={quoteattr(desc.ee_frame)}>",
        f'    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="{_f(EE_MARKER_MASS_KG)}"/>'
        f'<inertia ixx="{moment}" ixy="0" ixz="0" iyy="{moment}" iyz="0" izz="{moment}"/></inertial>',
        f'    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><sphere radius="{_f(r)}"/></geometry>'
        '<material name="tool_red"/></visual>',
        "  </link>",
    ]


def link_names(desc: RobotDescription) -> list[str]:
    """URDF link names: base link, link1..linkn, then the end-effector link."""
    return [desc.base_link] + [f"link{i}" for i in range(1, desc.n_joints + 1)] + [desc.ee_frame]


def efforts_nm(desc: RobotDescription) -> np.ndarray:
    """Effort limit per joint [N m]: margin x gravity torque of the distal links held level."""
    rows = dh_rows(desc)
    masses = np.array([inertial_of(link_shapes(desc, i))[0] for i in range(len(rows))])
    lengths = np.array([abs(r.a_m) + abs(r.d_m) for r in rows])
    housing = np.array([2.0 * _radius(desc, i) for i in range(len(rows))])
    distal_mass = np.cumsum(masses[::-1])[::-1]
    lever = np.cumsum(lengths[::-1])[::-1] + housing
    return EFFORT_GRAVITY_MARGIN * GRAVITY_M_S2 * distal_mass * lever


def to_urdf(desc: RobotDescription) -> str:
    """The URDF text of a DH robot. Raises RobotConfigError for URDF-only robots."""
    rows = dh_rows(desc)
    names = link_names(desc)
    origins = joint_origins(desc)
    efforts = efforts_nm(desc)
    lines = [
        '<?xml version="1.0"?>',
        f"<!-- generated by reach-stack from robot '{desc.label}': {desc.source} -->",
        f"<robot name={quoteattr(desc.name)}>",
    ]
    lines += [f'  <material name="{k}"><color rgba="{_vec(v)}"/></material>' for k, v in MATERIALS.items()]
    lines += _link_xml(names[0], base_shapes(desc))
    for i in range(len(rows)):
        lines += _link_xml(names[i + 1], link_shapes(desc, i))
        xyz, rot = origins[i]
        lines += [
            f'  <joint name={quoteattr(desc.joint_names[i])} type="revolute">',
            f"    <parent link={quoteattr(names[i])}/><child link={quoteattr(names[i + 1])}/>",
            f'    {_origin(xyz, rot)}<axis xyz="0 0 1"/>',
            f'    <limit lower="{_f(desc.lower_rad[i])}" upper="{_f(desc.upper_rad[i])}" '
            f'velocity="{_f(desc.max_velocity_rad_s[i])}" effort="{_f(efforts[i])}"/>',
            "  </joint>",
        ]
    lines += _ee_link_xml(desc)
    xyz, rot = origins[-1]
    lines += [
        '  <joint name="ee_joint" type="fixed">',
        f"    <parent link={quoteattr(names[-2])}/><child link={quoteattr(names[-1])}/>",
        f"    {_origin(xyz, rot)}",
        "  </joint>",
        "</robot>",
        "",
    ]
    return "\n".join(lines)


def write_text_atomic(text: str, path: str | os.PathLike) -> Path:
    """Write `text` to `path` atomically (robots.files; no half files)."""
    return atomic_write_text(path, text)


def write_urdf(desc: RobotDescription, path: str | os.PathLike) -> Path:
    """Write the URDF of `desc` to `path` atomically; returns the path."""
    return write_text_atomic(to_urdf(desc), path)


def urdf_cache_dir() -> Path:
    """Folder of cached URDFs: $REACH_STACK_CACHE/urdf, else <tmp>/reach_stack_urdf."""
    root = os.environ.get("REACH_STACK_CACHE")
    return Path(root) / "urdf" if root else Path(tempfile.gettempdir()) / "reach_stack_urdf"


def urdf_file(desc: RobotDescription) -> Path:
    """A URDF file of `desc` for loaders that need a path (cached by a hash of its text).

    A user's URDF robot returns its own file. Raises RobotConfigError if that file is missing.
    """
    if desc.dh is None:
        if not desc.urdf_path or not Path(desc.urdf_path).is_file():
            raise RobotConfigError(f"robot '{desc.name}': URDF file {desc.urdf_path!r} not found")
        return Path(desc.urdf_path)
    text = to_urdf(desc)
    key = hashlib.sha256(text.encode()).hexdigest()[:16]
    path = urdf_cache_dir() / f"{desc.name}-{key}.urdf"
    if not path.is_file():
        write_text_atomic(text, path)
    return path
