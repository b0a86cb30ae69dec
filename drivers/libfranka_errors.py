"""libfranka's errors in pbhw's terms: the error names (``franka::Errors``) and the mapping of
a binding's exceptions to pbhw's errors (:func:`device_error_from_libfranka`): a quoted error
name gives its :class:`~pbhw.errors.ArmError` subclass (``franka_error`` set to the name);
network, version and real-time failures a DeviceError that says what to do.
"""

from __future__ import annotations

import re

from pbhw.errors import (
    ArmError,
    CommunicationError,
    DeviceDisconnectedError,
    DeviceError,
    JointLimitError,
    JointVelocityError,
    ReflexError,
    TorqueDiscontinuityError,
    TorqueLimitError,
)

# libfranka's error names (franka::Errors, as its string form spells them) -> pbhw's class.
_ERROR_CLASSES: dict[str, type[ArmError]] = {
    "controller_torque_discontinuity": TorqueDiscontinuityError,
    "tau_j_range_violation": TorqueLimitError,
    "joint_position_limits_violation": JointLimitError,
    "joint_velocity_violation": JointVelocityError,
    "cartesian_reflex": ReflexError,
    "joint_reflex": ReflexError,
    "communication_constraints_violation": CommunicationError,
}
FRANKA_ERROR_NAMES = (
    "joint_position_limits_violation",
    "cartesian_position_limits_violation",
    "self_collision_avoidance_violation",
    "joint_velocity_violation",
    "cartesian_velocity_violation",
    "force_control_safety_violation",
    "joint_reflex",
    "cartesian_reflex",
    "max_goal_pose_deviation_violation",
    "max_path_pose_deviation_violation",
    "cartesian_velocity_profile_safety_violation",
    "joint_position_motion_generator_start_pose_invalid",
    "joint_motion_generator_position_limits_violation",
    "joint_motion_generator_velocity_limits_violation",
    "joint_motion_generator_velocity_discontinuity",
    "joint_motion_generator_acceleration_discontinuity",
    "cartesian_position_motion_generator_start_pose_invalid",
    "cartesian_motion_generator_elbow_limit_violation",
    "cartesian_motion_generator_velocity_limits_violation",
    "cartesian_motion_generator_velocity_discontinuity",
    "cartesian_motion_generator_acceleration_discontinuity",
    "cartesian_motion_generator_elbow_sign_inconsistent",
    "cartesian_motion_generator_start_elbow_invalid",
    "cartesian_motion_generator_joint_position_limits_violation",
    "cartesian_motion_generator_joint_velocity_limits_violation",
    "cartesian_motion_generator_joint_velocity_discontinuity",
    "cartesian_motion_generator_joint_acceleration_discontinuity",
    "cartesian_position_motion_generator_invalid_frame",
    "force_controller_desired_force_tolerance_violation",
    "controller_torque_discontinuity",
    "start_elbow_sign_inconsistent",
    "communication_constraints_violation",
    "power_limit_violation",
    "joint_p2p_insufficient_torque_for_planning",
    "tau_J_range_violation",
    "instability_detected",
    "joint_move_in_wrong_direction",
    "cartesian_spline_motion_generator_violation",
    "joint_via_motion_generator_planning_joint_limit_violation",
    "base_acceleration_initialization_timeout",
    "base_acceleration_invalid_reading",
)
"""libfranka's error names (``franka::Errors``), as its string form and its exceptions spell them."""
_CANONICAL = {n.lower(): n for n in FRANKA_ERROR_NAMES}


def franka_error_names(errors: object) -> tuple[str, ...]:
    """libfranka's names of the errors set in ``errors``: a ``franka::Errors`` binding (one
    bool attribute per error) or text that quotes them (its string form, an exception message)."""
    if isinstance(errors, str):
        found = (_CANONICAL.get(w.lower()) for w in re.findall(r"[A-Za-z_]+", errors))
        return tuple(dict.fromkeys(n for n in found if n is not None))
    return tuple(n for n in FRANKA_ERROR_NAMES if bool(getattr(errors, n.lower(), False) or getattr(errors, n, False)))


def arm_error(franka_name: str, message: str) -> ArmError:
    """The pbhw error for libfranka's error ``franka_name`` (``franka_error`` set to it)."""
    cls = _ERROR_CLASSES.get(franka_name.lower(), ArmError)
    err = cls(message)
    err.franka_error = _CANONICAL.get(franka_name.lower(), franka_name)
    return err


def device_error_from_libfranka(exc: BaseException, robot_ip: str) -> DeviceError:
    """Map an exception of a libfranka binding to pbhw's error (the message keeps libfranka's).

    By libfranka's exception class where the binding has them (pylibfranka), else by the message
    (panda-python raises RuntimeError with libfranka's text): a quoted error name gives its
    :class:`ArmError` subclass; network, version and real-time failures a DeviceError that
    says what to do.
    """
    kind = type(exc).__name__
    text = str(exc)
    names = franka_error_names(text)
    if names:
        return arm_error(names[0], f"robot {robot_ip}: {text}")
    low = text.lower()
    if kind == "NetworkException" or "connection" in low or "udp" in low or "tcp" in low:
        return DeviceDisconnectedError(
            f"robot {robot_ip}: {text} (check the robot's FCI address, the network cable, and that FCI is "
            "activated in Desk with the brakes open)"
        )
    if kind == "IncompatibleVersionException" or "incompatible" in low:
        return DeviceError(
            f"robot {robot_ip}: {text}: a Panda (FER, server version 5) needs [bench.arm] backend = 'panda-python' "
            "(libfranka 0.9.2); an FR3 needs backend = 'pylibfranka'"
        )
    if kind == "RealtimeException" or "realtime" in low or "real-time" in low:
        return DeviceError(
            f"robot {robot_ip}: {text} (run on a PREEMPT_RT kernel with real-time privileges, or set "
            "[bench.arm] realtime = false for a dry run)"
        )
    if kind == "ControlException":
        return arm_error("arm_error", f"robot {robot_ip}: {text}")
    return DeviceError(f"robot {robot_ip}: {kind}: {text}")
