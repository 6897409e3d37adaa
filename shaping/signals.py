"""Typed values that travel between the station and the controller."""

from __future__ import annotations

import enum

# what each arm's station exports, simulated or real (`{model_instance}.{signal}`)
ARM_SIGNALS = ("position_commanded", "position_measured", "velocity_estimated", "torque_measured", "torque_external")


class RobotFault(enum.IntEnum):
    """The station's `robot.fault` port: why the robot can no longer be
    driven. The controller stops with the fault's `stop_reason`."""

    NONE = 0
    STATUS_TIMEOUT = 1  # no arm status for `hardware.status_timeout_s`: commands stopped
    UNSAFE_COMMAND = 2  # a command past the joint limits or velocity limits (or NaN) was refused: holding

    @property
    def stop_reason(self) -> str:
        return {RobotFault.NONE: "", RobotFault.STATUS_TIMEOUT: "robot_status_timeout",
                RobotFault.UNSAFE_COMMAND: "unsafe_command"}[self]
