"""The arms' kinematic bound on a task's time : the least time in
which both grippers could move straight from their start poses to the
target poses under the controller's own joint velocity and acceleration
limits.

The path: both grasp frames along straight lines (positions linear,
orientations by slerp) in `samples` steps, joint positions by IK warm-started
from the last step (`grasp.solve_ik`), a cubic spline through them in the
path parameter; then Drake's time-optimal path parameterisation (Toppra)
with the joint velocity and acceleration limits (`DiffIkLimits`). A task
can take no less; `task_time_ratio` = the run's sim time over this bound.
"""

from __future__ import annotations

import logging

import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.math import RigidTransform
from pydrake.multibody.optimization import CalcGridPointsOptions, Toppra
from pydrake.multibody.plant import MultibodyPlant
from pydrake.trajectories import PiecewisePolynomial

from shaping.cell.grasp import UnreachableError, solve_ik
from shaping.cell.poses import SIDES


def straight_poses(X0: dict, X1: dict, s: float) -> dict:
    """Both grippers' poses a fraction s of the way along straight lines."""
    out = {}
    for side in SIDES:
        q0 = X0[side].rotation().ToQuaternion()
        q1 = X1[side].rotation().ToQuaternion()

        a, b = q0.wxyz(), q1.wxyz()
        if a @ b < 0:
            b = -b
        omega = np.arccos(np.clip(a @ b, -1.0, 1.0))
        w = (np.sin((1 - s) * omega) * a + np.sin(s * omega) * b) / np.sin(omega) if omega > 1e-9 else a
        p = (1 - s) * X0[side].translation() + s * X1[side].translation()
        out[side] = RigidTransform(Quaternion(w / np.linalg.norm(w)), p)
    return out


def kinematic_bound(plant: MultibodyPlant, q_start: np.ndarray, X_target: dict, v_max: np.ndarray,
                    a_max: np.ndarray, joint_margin: float, samples: int = 16) -> float:
    """The least time [s] for both grippers to go straight from where
    q_start puts them to X_target within |qdot| <= v_max, |qddot| <= a_max.
    Raises UnreachableError when the straight path leaves the joint limits."""
    from shaping.cell.grasp import forward_kinematics

    ctx = plant.CreateDefaultContext()
    X0 = forward_kinematics(plant, ctx, q_start)
    s = np.linspace(0.0, 1.0, samples + 1)
    qs = [np.asarray(q_start, float)]
    for si in s[1:]:
        qs.append(solve_ik(plant, straight_poses(X0, X_target, si), q_guess=qs[-1], joint_margin=joint_margin))
    Q = np.column_stack(qs)
    if np.max(np.abs(np.diff(Q, axis=1))) > 0.5:  # a branch jump of the IK: not one straight motion
        raise UnreachableError("the straight path between the start and target poses needs a jump in the "
                               "arms' configuration")
    path = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(s, Q, np.zeros(Q.shape[0]),
                                                                    np.zeros(Q.shape[0]))
    grid = Toppra.CalcGridPoints(path, CalcGridPointsOptions())
    toppra = Toppra(path, plant, grid)
    toppra.AddJointVelocityLimit(-v_max, v_max)
    toppra.AddJointAccelerationLimit(-a_max, a_max)
    # Toppra says why it failed on Drake's logger, as an ERROR line in the
    # middle of a run that goes on without the bound: the reason is ours to
    # report (the report's kinematic_bound_s is then empty), not a log line
    drake_log = logging.getLogger("drake")
    level = drake_log.level
    drake_log.setLevel(logging.CRITICAL)
    try:
        timing = toppra.SolvePathParameterization()
    finally:
        drake_log.setLevel(level)
    if timing is None:
        raise UnreachableError("no time parameterisation of the straight path meets the joint limits")
    return float(timing.end_time() - timing.start_time())
