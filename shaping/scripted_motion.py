"""Open-loop scripted gripper motion: keyframes of gripper displacements
turned into a smooth joint trajectory for both arms.

Each keyframe's gripper poses are solved by IK (warm-started from the
previous keyframe so the arms do not jump between IK branches); joint
positions are interpolated with a shape-preserving cubic that starts and
ends at rest. The trajectory is checked against the arms' joint speed
limits before anything moves.
"""

from __future__ import annotations

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.trajectories import PiecewisePolynomial

from shaping.cell.config import ScriptedMotion
from shaping.cell.grasp import Grasp, UnreachableError, displaced_pose, solve_ik


class MotionError(ValueError):
    """A scripted motion cannot be executed safely."""


def keyframe_joint_positions(
    arms_plant: MultibodyPlant, grasp: Grasp, q_grasp: np.ndarray, motion: ScriptedMotion,
    joint_margin: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Times (K+1,) starting at 0 with the grasp, and joint positions (14, K+1)."""
    times, qs = [0.0], [np.asarray(q_grasp, float)]
    for i, k in enumerate(motion.keyframes):
        if k.time <= times[-1]:
            if i == 0 and k.time == 0.0:
                continue  # a keyframe at t=0 must be the grasp itself
            raise MotionError(f"keyframe {i} time {k.time} s must come after {times[-1]} s")
        X = {"left": displaced_pose(grasp.X_WG["left"], k.left), "right": displaced_pose(grasp.X_WG["right"], k.right)}
        try:
            q = solve_ik(arms_plant, X, q_guess=qs[-1], joint_margin=joint_margin,
                         position_tolerance=1e-5, angle_tolerance=1e-4)
        except UnreachableError as e:
            raise MotionError(f"scripted_motion keyframe {i} (t={k.time} s) is unreachable: {e}") from e
        times.append(float(k.time))
        qs.append(q)
    return np.asarray(times), np.column_stack(qs)


def make_joint_trajectory(
    arms_plant: MultibodyPlant, grasp: Grasp, q_grasp: np.ndarray, motion: ScriptedMotion,
    joint_margin: float = np.radians(5.0), speed_fraction: float = 0.5,
) -> PiecewisePolynomial:
    """A C1 joint trajectory through the keyframes, held after the last one.
    Raises MotionError if any joint would exceed `speed_fraction` of its
    speed limit."""
    times, Q = keyframe_joint_positions(arms_plant, grasp, q_grasp, motion, joint_margin)
    if len(times) == 1:
        return PiecewisePolynomial(Q[:, :1])
    traj = PiecewisePolynomial.CubicShapePreserving(times, Q, zero_end_point_derivatives=True)
    vmax = arms_plant.GetVelocityUpperLimits() * speed_fraction
    ts = np.linspace(times[0], times[-1], 50 * len(times))
    v = np.abs(np.column_stack([traj.EvalDerivative(t, 1) for t in ts]))
    over = v.max(axis=1) / vmax
    if over.max() > 1.0:
        j = int(np.argmax(over))
        raise MotionError(
            f"scripted motion needs joint {j % 7 + 1} of the {'left' if j < 7 else 'right'} arm at "
            f"{v.max(axis=1)[j]:.2f} rad/s, over {speed_fraction:.0%} of its limit ({vmax[j]:.2f}); "
            "space the keyframes further apart in time"
        )
    return traj
