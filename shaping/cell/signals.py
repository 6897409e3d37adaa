"""Typed values that travel between the station and the controller, and
between the controller's systems (never floats that mean codes)."""

from __future__ import annotations

import dataclasses
import enum
import math

# what each arm's station exports, simulated or real (`{model_instance}.{signal}`)
ARM_SIGNALS = ("position_commanded", "position_measured", "velocity_estimated", "torque_measured", "torque_external")


class StopReason(enum.StrEnum):
    """Why a shaping run stopped (the report's `stop_reason`; a str, so it
    compares and serialises as its name)."""

    CONVERGED = "converged"  # the model's e AND the observed error under their thresholds: the only success
    MODEL_CONVERGED = "model_converged"  # e under its threshold with the camera off: nothing says the object is there
    NO_OBSERVATION = "no_observation"  # vision.max_blind_iterations iterations in a row saw no cloud
    MAX_ITERATIONS = "max_iterations"
    STRESS_LIMIT = "stress_limit"
    INFEASIBLE_STEP = "infeasible_step"
    STALLED = "stalled"
    # the model's e and the camera meet the target, but what the camera cannot see leaves the model uncertain:
    # e + k sigma_e stayed over the threshold for controller.confirm_iterations measurements. Not a success
    # (the object may well be there: nothing says so)
    UNCONFIRMED = "unconfirmed"
    # controller.method open_loop: the arms are at the target poses and the stop test did not claim the
    # target there (not a success; with the claim it stops `converged` like every method)
    OPEN_LOOP_DONE = "open_loop_done"
    TARGET_UNREACHABLE = "target_unreachable"
    # a run refused before anything moved by the cell model or the hardware at connect (the report
    # of shaping.report.refusal_report: no loop ran)
    REFUSED_BEFORE_MOVING = "refused_before_moving"
    FAULT = "fault"  # no model shape (the FEM found no equilibrium), or the arms stopped short
    INTERRUPTED = "interrupted"  # Ctrl-C: the arms hold, the report is written
    SIM_TIME_LIMIT = "sim_time_limit"
    ROBOT_STATUS_TIMEOUT = "robot_status_timeout"  # RobotFault.STATUS_TIMEOUT
    UNSAFE_COMMAND = "unsafe_command"  # RobotFault.UNSAFE_COMMAND
    ROBOT_MESSAGE_INVALID = "robot_message_invalid"  # RobotFault.MESSAGE_INVALID
    ROBOT_CLOCK_STALLED = "robot_clock_stalled"  # RobotFault.CLOCK_STALLED
    DUPLICATE_PUBLISHER = "duplicate_publisher"  # RobotFault.DUPLICATE_PUBLISHER
    ROBOT_JOINT_LIMIT = "robot_joint_limit"  # RobotFault.JOINT_LIMIT
    CAMERA_MESSAGE_INVALID = "camera_message_invalid"  # RobotFault.CAMERA_MESSAGE_INVALID


class MotionStatus(enum.IntEnum):
    """The QP's report of the commanded motion (its `motion_status` port)."""

    MOVING = 0
    REACHED = 1
    STUCK = 2
    FAULT = 3


class RobotFault(enum.IntEnum):
    """The station's `robot.fault` port: why the robot can no longer be
    driven. The controller stops with the fault's `stop_reason`."""

    NONE = 0
    STATUS_TIMEOUT = 1  # no arm status for `hardware.status_timeout_s`: commands stopped
    UNSAFE_COMMAND = 2  # a command past the joint limits or velocity limits (or NaN) was refused: holding
    # What an arm's status said, checked where it is decoded (hardware.lcm_station.StatusMonitor); each
    # holds the last command and believes nothing more on that channel:
    MESSAGE_INVALID = 3  # a status that does not decode, has the wrong joint count, is not finite, or jumps
    CLOCK_STALLED = 4  # statuses keep coming but their clock has not advanced for hardware.status_timeout_s
    DUPLICATE_PUBLISHER = 5  # the status clock went back: a second source on the channel (or a restarted driver)
    JOINT_LIMIT = 6  # a joint measured past its hard limit
    CAMERA_MESSAGE_INVALID = 7  # a camera message that is not a frame of the scenario's camera (hardware.frames)

    @property
    def stop_reason(self) -> StopReason | None:
        return {RobotFault.NONE: None, RobotFault.STATUS_TIMEOUT: StopReason.ROBOT_STATUS_TIMEOUT,
                RobotFault.UNSAFE_COMMAND: StopReason.UNSAFE_COMMAND,
                RobotFault.MESSAGE_INVALID: StopReason.ROBOT_MESSAGE_INVALID,
                RobotFault.CLOCK_STALLED: StopReason.ROBOT_CLOCK_STALLED,
                RobotFault.DUPLICATE_PUBLISHER: StopReason.DUPLICATE_PUBLISHER,
                RobotFault.JOINT_LIMIT: StopReason.ROBOT_JOINT_LIMIT,
                RobotFault.CAMERA_MESSAGE_INVALID: StopReason.CAMERA_MESSAGE_INVALID}[self]


class VisionStatus(enum.StrEnum):
    """What the camera correction did with an iteration's cloud (the
    report's `vision_status`)."""

    ALIGNED = "aligned"  # ICP only: the model explained the cloud
    CORRECTED = "corrected"  # paper: slice corrections until the fitness passed
    MAX_CORRECTIONS = "max_corrections"  # paper: corrections ran out before the fitness passed
    NO_CLOUD = "no_cloud"  # nothing of the object seen (or no model shape to compare)
    ICP_REJECTED = "icp_rejected"  # the alignment jumped and was replaced by the identity
    CORRECTION_FAILED = "correction_failed"  # the corrected model had no equilibrium
    KEPT = "kept"  # the last iteration's correction still explains the cloud
    FITTED = "fitted"  # least squares: the model was fitted to the cloud through the FEM
    FIT_REJECTED = "fit_rejected"  # least squares: the fit did not explain the cloud better


@dataclasses.dataclass(frozen=True)
class ShapeQuality:
    """The camera correction's judgement of one iteration (CloudCorrection's
    `quality` port, the servo's `shape_quality`)."""

    fitness: float = math.nan  # eq. 10, after the last correction (NaN: no cloud)
    corrections: int = 0
    status: VisionStatus | None = None
    nu_estimate: float = math.nan  # the whole-cloud fit's Poisson ratio (NaN: none)
    residual_rms: float = math.nan  # the fit's smoothed cloud residual after correcting [m]
    explained: bool | None = None  # the corrected model explains the cloud (None: nothing to judge)
    # this iteration's fit changed the model's material (its nu was switched): the
    # model that says e was identified on this very measurement
    material_changed: bool = False
