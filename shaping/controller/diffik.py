"""Dual-arm differential IK: the 12-D gripper pose step to both arms' 14
joint positions (paper eq. 23-24).

Each tick solves Drake's differential-IK QP (`DoDifferentialInverseKinematics`,
the recipe of Manipulation ch. 10.6) on the stacked Jacobian
J = [J_l; J_r] (12 x 14) of the two grasp frames:

    max alpha, min |P (v - K (q_nominal - q))|^2  s.t.  J v = alpha V,
    0 <= alpha <= 1, q + v dt within position limits, v within velocity
    limits, (v - v_prev) / dt within acceleration limits,

so the grippers move along the commanded direction, as far as the limits
allow and never beyond them; the nullspace is pulled toward a nominal
posture (the grasp's). (The newer `DifferentialInverseKinematicsSystem` handles many
frames too but has no acceleration limit, which the paper asks for.)
V is the remaining pose error over dt, capped at a gripper speed and at
the speed from which the joints can still stop at the goal (the path's
braking acceleration from the joints' own limits through J^+, not a fixed
gripper acceleration: `DualArmDiffIk.path_acceleration`); with the
cell's obstacles given, the error first loses what would bring a grasp
frame nearer its nearest obstacle than the clearance (`keep_clear`: Drake
1.51's QP takes no extra constraint from Python, and its direction
constraint J v = alpha V keeps the frames on the line to the cut goal),
and an arm at rest short of its goal for that is STUCK. The
commanded positions integrate v; the plant's measured positions are read
only to start from where the arms are.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.inverse_kinematics import (
    DifferentialInverseKinematicsParameters,
    DifferentialInverseKinematicsStatus,
    DoDifferentialInverseKinematics,
)
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.framework import LeafSystem

from shaping.cell.grasp import grasp_frame
from shaping.cell.poses import SIDES
from shaping.cell.poses import pose_error
from shaping.cell.signals import MotionStatus

MOVING, REACHED, STUCK, FAULT = (MotionStatus.MOVING, MotionStatus.REACHED, MotionStatus.STUCK, MotionStatus.FAULT)
# The arms' hard acceleration ceiling [rad/s^2]: the data sheet gives none;
# no scenario may ask the QP for more.
HARD_ACCELERATION = 10.0
# Of the joints' acceleration, what braking along the path may plan with (DualArmDiffIk.path_acceleration)
BRAKE_MARGIN = 0.8
REST_SPEED = 1e-3  # [rad/s] at its goal, an arm this slow (every joint) is at rest: the step is REACHED


@dataclasses.dataclass
class DiffIkLimits:
    """Joint limits the QP enforces; arrays of 14 (left arm then right)."""

    q_lower: np.ndarray
    q_upper: np.ndarray
    v_max: np.ndarray
    a_max: np.ndarray

    @staticmethod
    def from_plant(plant: MultibodyPlant, velocity_fraction: float, acceleration: float,
                   position_margin: float) -> "DiffIkLimits":
        """The QP's limits, always inside the robot's hard ones: a negative
        margin, a velocity fraction over 1 or an acceleration over
        HARD_ACCELERATION cannot widen them."""
        margin = max(float(position_margin), 0.0)
        return DiffIkLimits(plant.GetPositionLowerLimits() + margin,
                            plant.GetPositionUpperLimits() - margin,
                            min(max(float(velocity_fraction), 0.0), 1.0) * plant.GetVelocityUpperLimits(),
                            np.full(plant.num_velocities(), min(float(acceleration), HARD_ACCELERATION)))


def stacked_jacobian(plant: MultibodyPlant, context) -> np.ndarray:
    """J (12 x 14): each grasp frame's spatial velocity in the world, about its origin."""
    W = plant.world_frame()
    return np.vstack([plant.CalcJacobianSpatialVelocity(context, JacobianWrtVariable.kV, grasp_frame(plant, s),
                                                        np.zeros(3), W, W) for s in SIDES])


def desired_velocity(err: np.ndarray, dt: float, max_speed: float, max_angular_speed: float,
                     path_acceleration: float) -> np.ndarray:
    """err / dt, scaled down uniformly so that no gripper exceeds the speeds,
    nor the speed from which the joints can still stop at the goal
    (sqrt(2 a d), a trapezoidal profile): the arms arrive without overshoot.
    `path_acceleration` [1/s^2] is the joints' braking along the path, of
    the path's fraction (`DualArmDiffIk.path_acceleration`)."""
    V = err / dt
    lin = max(np.linalg.norm(err[3:6]), np.linalg.norm(err[9:12])) / dt
    ang = max(np.linalg.norm(err[0:3]), np.linalg.norm(err[6:9])) / dt
    scale = min(1.0, max_speed / lin if lin > 0 else np.inf, max_angular_speed / ang if ang > 0 else np.inf)
    # the rest of the path is err itself: lambda' <= sqrt(2 A (1 - 0))
    return V * min(scale, dt * np.sqrt(2.0 * max(path_acceleration, 0.0)))


def keep_clear(err: np.ndarray, X_cur: dict, obstacles, clearance: float) -> tuple[np.ndarray, bool]:
    """The pose error with each gripper's goal moved back to where it stays
    `clearance` [m] off its nearest fixed obstacle: of the error's linear
    part, the component toward the obstacle is cut to the gap left (none
    when the gripper is already inside the clearance); the rest (along it,
    away from it, the rotation) stays. The QP then carries the grippers on
    a straight line, braking as at any goal, to a point that keeps clear.
    Also whether a cut was made (the goal is blocked)."""
    err = np.array(err, float)
    blocked = False
    for k, s in enumerate(SIDES):
        d, _, n = obstacles.nearest_to(X_cur[s].translation())
        if not np.isfinite(d):
            continue
        gap = max(d - clearance, 0.0)
        lin = err[6 * k + 3:6 * k + 6]  # a view: edited in place
        approach = -float(n @ lin)
        if approach > gap:
            lin += (approach - gap) * n
            blocked = True
    return err, blocked


def _qp_parameters(nq: int, period: float, limits: DiffIkLimits, centering_gain: float):
    """Drake's differential-IK parameters at the QP's limits."""
    p = DifferentialInverseKinematicsParameters(nq, nq)
    p.set_time_step(period)
    p.set_joint_position_limits((limits.q_lower, limits.q_upper))
    p.set_joint_velocity_limits((-limits.v_max, limits.v_max))
    p.set_joint_acceleration_limits((-limits.a_max, limits.a_max))
    p.set_joint_centering_gain(centering_gain * np.eye(nq))
    return p


class DualArmDiffIk(LeafSystem):
    """Both arms' joint position commands that carry the grasp frames to the
    goal poses, through the differential-IK QP at `period` (see module doc).

    .. pydrake_system::

        name: DualArmDiffIk
        input_ports:
        - X_WG_goal_left
        - X_WG_goal_right
        - iiwa_left.position_measured
        - iiwa_right.position_measured
        - iiwa_left.position_published (optional)
        - iiwa_right.position_published (optional)
        output_ports:
        - iiwa_left.position
        - iiwa_right.position
        - motion_status
        - solve_ms

    `solve_ms` is what the last tick's QP took (instrumentation, logged by
    the servo). motion_status: 0 moving, 1 reached (within `position_tolerance` [m] and
    `angle_tolerance` [rad]), 2 stuck (the limits allow no progress), 3
    fault (a non-finite goal; the arms hold). The tolerances (0.1 mm, 1
    mrad) sit under what the arms hold under load (about 0.5 mm off their
    commands); at 20 um the QP's joint-centering term and the acceleration
    limit made the last ticks of a step creep for up to 0.7 s (measured).

    `iiwa_*.position_published` (optional): what the station last sent to
    the robot. A station over LCM holds each published step to what the
    robot's clock allows (`IiwaCommandGate`), so what went out may trail
    the QP's command for a tick or two of wire jitter; connected, each tick
    integrates from what went out, so the QP never runs ahead of the arm
    nor calls a pose reached that was not sent. Its velocity state stays the
    QP's own (the plan: a stall of the robot's clock does not make the QP
    accelerate again from rest).
    """

    def __init__(self, arms_plant: MultibodyPlant, limits: DiffIkLimits, period: float = 0.01,
                 max_speed: float = 0.1, max_angular_speed: float = 0.5, position_tolerance: float = 1e-4,
                 angle_tolerance: float = 1e-3, centering_gain: float = 1.0,
                 q_nominal: np.ndarray | None = None, obstacles=None, clearance: float = 0.0):
        super().__init__()
        # the cell's fixed obstacles (`cell.obstacles.Obstacles`): the grasp frames keep `clearance` [m] from them
        self._obstacles, self._clearance = obstacles, float(clearance)
        self._plant = arms_plant
        self._ctx = arms_plant.CreateDefaultContext()
        self.limits = limits
        self.period = period
        self.max_speed, self.max_angular_speed = max_speed, max_angular_speed
        self.tol = (position_tolerance, angle_tolerance)
        nq = arms_plant.num_positions()
        self._params = _qp_parameters(nq, period, limits, centering_gain)
        # at the goal: the same QP without the posture's pull, so that the arms come to rest holding the
        # pose (joint-space braking alone moved the grippers off again: a limit cycle that kept a 4 cm
        # step "moving" for 0.8 s at 0.1 mm from its goal)
        self._hold_params = _qp_parameters(nq, period, limits, 0.0)
        # the hard limits themselves: the last clip before a command leaves
        self._hard = (arms_plant.GetPositionLowerLimits(), arms_plant.GetPositionUpperLimits(),
                      arms_plant.GetVelocityUpperLimits())
        self._q_nominal = None if q_nominal is None else np.asarray(q_nominal, float).copy()
        self._goals = [self.DeclareAbstractInputPort(f"X_WG_goal_{s}", AbstractValue.Make(RigidTransform()))
                       for s in SIDES]
        self._q_meas = [self.DeclareVectorInputPort(f"iiwa_{s}.position_measured", 7) for s in SIDES]
        # what the station sent to the robot, where it may trail the command (class doc); unconnected: the
        # command itself went out
        self._q_sent = [self.DeclareVectorInputPort(f"iiwa_{s}.position_published", 7) for s in SIDES]
        # state: q_cmd (14), v_cmd (14), status, stuck ticks, and the last QP's solve time [ms]
        # (instrumentation: no computation reads it)
        self._state = self.DeclareDiscreteState(2 * nq + 3)
        self.DeclareInitializationDiscreteUpdateEvent(self._initialise)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        for i, s in enumerate(SIDES):
            self.DeclareVectorOutputPort(
                f"iiwa_{s}.position", 7,
                lambda c, o, i=i: o.SetFromVector(c.get_discrete_state(self._state).value()[7 * i:7 * i + 7]),
                prerequisites_of_calc={self.xd_ticket()})
        # a MotionStatus (the state holds it as a number: discrete state is numeric)
        self.DeclareAbstractOutputPort(
            "motion_status", lambda: AbstractValue.Make(MotionStatus.MOVING),
            lambda c, o: o.set_value(MotionStatus(int(c.get_discrete_state(self._state).value()[2 * nq]))),
            prerequisites_of_calc={self.xd_ticket()})
        self.DeclareVectorOutputPort(
            "solve_ms", 1, lambda c, o: o.SetAtIndex(0, c.get_discrete_state(self._state).value()[2 * nq + 2]),
            prerequisites_of_calc={self.xd_ticket()})

    def _initialise(self, context, state):
        q = np.concatenate([p.Eval(context) for p in self._q_meas])
        x = np.zeros(2 * len(q) + 3)
        x[-1] = np.nan  # no QP solved yet
        x[:len(q)] = np.clip(q, self.limits.q_lower, self.limits.q_upper)
        x[2 * len(q)] = REACHED
        state.get_mutable_vector(self._state).SetFromVector(x)

    def _update(self, context, state):
        nq = self._plant.num_positions()
        x = context.get_discrete_state(self._state).value().copy()
        q, v = x[:nq], x[nq:2 * nq]
        sent = self.published(context)
        if sent is not None:  # integrate from what went out, not from what was asked for (class doc)
            q = np.clip(sent, self.limits.q_lower, self.limits.q_upper)
        goal = {s: p.Eval(context) for s, p in zip(SIDES, self._goals)}
        t0 = time.perf_counter()
        v_next, status, stuck = self.step(q, v, goal, int(x[2 * nq + 1]))
        x[2 * nq + 2] = 1e3 * (time.perf_counter() - t0)
        q_next = np.clip(q + v_next * self.period, self.limits.q_lower, self.limits.q_upper)
        lo, hi, vmax = self._hard
        q_next = np.clip(q_next, lo, hi)
        if not np.isfinite(q_next).all():  # never command NaN: hold
            q_next, v_next, status = q, np.zeros_like(v), FAULT
        v_next = np.clip(v_next, -vmax, vmax)
        x[:nq], x[nq:2 * nq], x[2 * nq], x[2 * nq + 1] = q_next, v_next, status, stuck
        state.get_mutable_vector(self._state).SetFromVector(x)

    def published(self, context) -> np.ndarray | None:
        """Both arms' commands as the station last sent them (14), or None
        where it does not say (the ports unconnected, or nothing sent yet)."""
        if not all(p.HasValue(context) for p in self._q_sent):
            return None
        q = np.concatenate([p.Eval(context) for p in self._q_sent])
        return q if np.isfinite(q).all() else None

    def decelerate(self, v: np.ndarray) -> np.ndarray:
        """The velocity one tick closer to rest within the acceleration limit."""
        dv = np.clip(-v, -self.limits.a_max * self.period, self.limits.a_max * self.period)
        return v + dv

    def step(self, q: np.ndarray, v: np.ndarray, goal: dict, stuck: int) -> tuple[np.ndarray, int, int]:
        """One QP tick: (v_next, status, consecutive stuck ticks)."""
        if not all(np.isfinite(X.GetAsMatrix4()).all() for X in goal.values()):
            return self.decelerate(v), FAULT, stuck
        self._plant.SetPositions(self._ctx, q)
        X_cur = {s: self._plant.CalcRelativeTransform(self._ctx, self._plant.world_frame(), grasp_frame(self._plant, s))
                 for s in SIDES}
        err, blocked = pose_error(X_cur, goal), False
        if self._obstacles is not None:
            err, blocked = keep_clear(err, X_cur, self._obstacles, self._clearance)
        lin = max(np.linalg.norm(err[3:6]), np.linalg.norm(err[9:12]))
        ang = max(np.linalg.norm(err[0:3]), np.linalg.norm(err[6:9]))
        at_goal = lin < self.tol[0] and ang < self.tol[1]
        if at_goal and np.abs(v).max() < REST_SPEED:  # at the goal, or as near as the obstacles let it come
            return np.zeros_like(v), STUCK if blocked else REACHED, 0
        J = stacked_jacobian(self._plant, self._ctx)
        V = desired_velocity(err, self.period, self.max_speed, self.max_angular_speed, self.path_acceleration(J, err))
        bounds = self._velocity_bounds(q)  # the QP plans within what can still stop before the limits
        self._params.set_joint_velocity_limits(bounds)
        self._hold_params.set_joint_velocity_limits(bounds)
        if at_goal:  # brake in the QP, holding the pose (no posture pull)
            self._hold_params.set_nominal_joint_position(q)
            result = DoDifferentialInverseKinematics(q, v, V, J, self._hold_params)
            if result.status != DifferentialInverseKinematicsStatus.kSolutionFound or result.joint_velocities is None:
                return self.decelerate(v), MOVING, 0
            return self._within_limits(np.asarray(result.joint_velocities).ravel(), v, q), MOVING, 0
        self._params.set_nominal_joint_position(q if self._q_nominal is None else self._q_nominal)
        result = DoDifferentialInverseKinematics(q, v, V, J, self._params)
        if result.status != DifferentialInverseKinematicsStatus.kSolutionFound or result.joint_velocities is None:
            v_next = self.decelerate(v)
            stuck += 1
        else:
            v_next = np.asarray(result.joint_velocities).ravel()
            progress = float(V @ (J @ v_next)) / max(float(V @ V), 1e-300)
            stuck = stuck + 1 if progress < 0.01 else 0
        return self._within_limits(v_next, v, q), STUCK if stuck >= 10 else MOVING, stuck

    def path_acceleration(self, J: np.ndarray, err: np.ndarray) -> float:
        """How fast [1/s^2] the arms can brake along the straight path that
        closes the pose error `err`, as the path's fraction lambda (err =
        the rest of the path): the least-norm joint motion that closes it,
        dq = J^+ err, and each joint within its acceleration limit,
        lambda'' <= min_i a_i / |dq_i|, with `BRAKE_MARGIN` left for the
        posture's pull and the Jacobian's change along the way."""
        try:
            dq = J.T @ np.linalg.solve(J @ J.T, err)
        except np.linalg.LinAlgError:
            return 0.0
        need = np.abs(dq)
        if not np.isfinite(need).all() or need.max() <= 0.0:
            return 0.0
        return BRAKE_MARGIN * float(np.min(self.limits.a_max[need > 0] / need[need > 0]))

    def _velocity_bounds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The joint velocities from which the arm can still stop before its
        position limits within its acceleration limit, ticking at `period`
        (and within v_max). A joint at v = n a dt covers a dt^2 n (n + 1) / 2
        before it stops, so v <= a dt (sqrt(1 + 8 d / (a dt^2)) - 1) / 2 at a
        distance d from the limit. Without it the QP met a position limit at
        full speed and stopped in one tick: 0.215 rad/s to 0 in 10 ms, 21
        rad/s^2 against a hard 10."""
        a, dt = self.limits.a_max, self.period

        def brake(d):
            return a * dt * (np.sqrt(1.0 + 8.0 * np.maximum(d, 0.0) / (a * dt * dt)) - 1.0) / 2.0

        return (np.maximum(-self.limits.v_max, -brake(q - self.limits.q_lower)),
                np.minimum(self.limits.v_max, brake(self.limits.q_upper - q)))

    def _within_limits(self, v_next: np.ndarray, v: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The QP solver meets its constraints to a tolerance; clip so that the
        limits hold exactly (velocity, braking distance to the position
        limits, acceleration, and position next tick)."""
        a_dt = self.limits.a_max * self.period
        lo, hi = self._velocity_bounds(q)
        v_next = np.clip(v_next, lo, hi)
        v_next = np.clip(v_next, np.maximum(-self.limits.v_max, v - a_dt), np.minimum(self.limits.v_max, v + a_dt))
        return np.clip(v_next, (self.limits.q_lower - q) / self.period, (self.limits.q_upper - q) / self.period)
