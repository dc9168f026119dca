"""Robot models: the ``RobotModel`` protocol and the FR3 (Pinocchio) implementation; the
``RobotInterface`` a controller drives (and its ``RobotState`` sample)."""

from peghole.robots.fr3 import FR3_ARMATURE, FR3_LIMITS, Q_HOME, T_FLANGE_HAND_TCP, FR3Model, Payload
from peghole.robots.interface import RobotInterface, RobotState
from peghole.robots.model import JointLimits, RobotModel, check_joint_vector

__all__ = [
    "FR3_ARMATURE",
    "FR3_LIMITS",
    "FR3Model",
    "JointLimits",
    "Payload",
    "Q_HOME",
    "RobotInterface",
    "RobotModel",
    "RobotState",
    "T_FLANGE_HAND_TCP",
    "check_joint_vector",
]
