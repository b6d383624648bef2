"""robots: what an arm IS — descriptions, the catalogue, URDF generation and kinematics.

Pure data and math; the only files written are generated URDFs (atomically).
"""

from robots.catalogue import get_robot, list_robots, register_robot
from robots.description import CameraPose, DHRow, RobotDescription, scaled
from robots.dh import dh_ee_pose, dh_ee_position, dh_fk
from robots.errors import JointVectorError, RobotConfigError, RobotError, UnknownRobotError
from robots.kinematics import IKResult, Kinematics, TargetError, check_joint_vector
from robots.urdf import to_urdf, urdf_file, write_urdf
from robots.user_robot import is_user_robot, load_user_robot, resolve_robot, robot_spec
from robots.workspace import reach_m, sample_joint_configurations, sample_reachable_targets, wrist_centre_reach_m

__all__ = [
    "CameraPose",
    "DHRow",
    "IKResult",
    "JointVectorError",
    "Kinematics",
    "RobotConfigError",
    "RobotDescription",
    "RobotError",
    "TargetError",
    "UnknownRobotError",
    "check_joint_vector",
    "dh_ee_pose",
    "dh_ee_position",
    "dh_fk",
    "get_robot",
    "is_user_robot",
    "list_robots",
    "load_user_robot",
    "reach_m",
    "register_robot",
    "resolve_robot",
    "robot_spec",
    "sample_joint_configurations",
    "sample_reachable_targets",
    "scaled",
    "to_urdf",
    "urdf_file",
    "wrist_centre_reach_m",
    "write_urdf",
]
