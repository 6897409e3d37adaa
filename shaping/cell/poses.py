"""Pose maths of the two grippers, shared by the servo, the QP and the
correction (in a module of its own, so that none of them imports another
for it).

A gripper pose pair is a dict {"left": X_WG, "right": X_WG}; a pose step
delta_r (12) is [p_l, rho_l, p_r, rho_r] (paper eq. 7, rho an angle-axis
vector, world frame, rotations applied on the left).
"""

from __future__ import annotations

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform, RotationMatrix

SIDES = ("left", "right")


def rotation_vector(R: RotationMatrix) -> np.ndarray:
    aa = AngleAxis(R.matrix())
    return aa.angle() * aa.axis()


def rotation_from_vector(rho: np.ndarray) -> RotationMatrix:
    rho = np.asarray(rho, float)
    angle = float(np.linalg.norm(rho))
    if angle < 1e-15:
        return RotationMatrix()
    return RotationMatrix(AngleAxis(angle, rho / angle))


def pose_step(X_from: dict, X_to: dict) -> np.ndarray:
    """delta_r (12) from poses X_from to X_to (eq. 7)."""
    out = []
    for s in SIDES:
        out.append(X_to[s].translation() - X_from[s].translation())
        out.append(rotation_vector(X_to[s].rotation() @ X_from[s].rotation().inverse()))
    return np.concatenate(out)


def apply_pose_step(X: dict, dr: np.ndarray) -> dict:
    dr = np.asarray(dr, float)
    out = {}
    for i, s in enumerate(SIDES):
        dp, rho = dr[6 * i:6 * i + 3], dr[6 * i + 3:6 * i + 6]
        out[s] = RigidTransform(rotation_from_vector(rho) @ X[s].rotation(), X[s].translation() + dp)
    return out


def bound_step(dr: np.ndarray, max_translation: float, max_rotation: float) -> np.ndarray:
    """dr scaled down (direction kept) so that no gripper translates more
    than max_translation [m] or rotates more than max_rotation [rad]."""
    dr = np.asarray(dr, float)
    t = max(np.linalg.norm(dr[0:3]), np.linalg.norm(dr[6:9]))
    r = max(np.linalg.norm(dr[3:6]), np.linalg.norm(dr[9:12]))
    scale = min(1.0, max_translation / t if t > 0 else np.inf, max_rotation / r if r > 0 else np.inf)
    return dr * scale


def gripper_distance(X: dict) -> float:
    return float(np.linalg.norm(X["left"].translation() - X["right"].translation()))


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> RigidTransform:
    """A camera pose X_WC looking from `position` at `target` (Drake's
    camera frame: z forward, x right, y down)."""
    p, t, up = (np.asarray(v, float) for v in (position, target, up))
    z = t - p
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:  # looking straight up or down
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return RigidTransform(RotationMatrix(np.column_stack([x, y, z])), p)


def camera_pose(camera) -> RigidTransform:
    """X_WC of a scenario's camera (`CameraSettings`): its `X_WC` when
    given, else looking from `position` at `look_at`."""
    if camera.X_WC is not None:  # Drake's schema Transform (validated deterministic, world frame)
        return camera.X_WC.GetDeterministicValue()
    return look_at(camera.position, camera.look_at)


def pose_error(X_cur: dict, X_goal: dict) -> np.ndarray:
    """Stacked spatial error [w_l, v_l, w_r, v_r] (12), Drake's [angular; linear] order."""
    out = []
    for s in SIDES:
        out.append(rotation_vector(X_goal[s].rotation() @ X_cur[s].rotation().inverse()))
        out.append(X_goal[s].translation() - X_cur[s].translation())
    return np.concatenate(out)
