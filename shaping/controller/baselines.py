"""The field's other ways of choosing the pose step, as servos on the same
loop (`controller.method`; DESIGN "servo methods"). Each is a `ShapeServo`:
the same ports, phases, stop test, stress look-ahead, step bounds and log
as the paper's `PcaServo`, so a comparison row differs in the step alone.

* `ModelJacobianServo` (`model_jacobian`): a damped Gauss-Newton step on
  the corrected FEM model itself. Its pose sensitivities dm/dr (3n x 12)
  at the measured shape come from the FEM's tangent
  (`FemShapeEstimator.pose_sensitivities`, the correction included), so
  there is no PCA and no sampled L^-1: the model is the interaction
  matrix.
* `BroydenServo` (`broyden`): model-free, an adaptive interaction matrix
  in the spirit of Navarro-Alarcon et al.'s adaptive deformation model.
  Features are the PCA of the initial samples (fixed, as a model-free
  method's feature map is), the interaction matrix J (k x 12, ds = J dr)
  starts from the same initial samples by least squares and is corrected
  after every step from the measured change of the features and of the
  poses by Broyden's rank-one update J += (ds - J dr) dr^T / (dr^T dr).
* `OpenLoopServo` (`open_loop`): straight to the target poses (the
  displacement target's, or a goal shape's fitted poses) in bounded steps,
  with no feedback in the step; the stop test judges what the camera sees
  on the way and at the end, where it stops `open_loop_done` unless it
  claimed the target.

Pose steps are compared in one metric throughout: rotations weighed at
0.1 m per rad, as the servo's step fraction and settle test weigh them.
The steps are unbounded here; the servo bounds them (`step_bounds`, the
trust region) and the QP keeps the arms inside their limits.

The Gauss-Newton and Broyden solves are damped (Levenberg): a direction
the shape does not respond to (a rotation about a rod's axis) gets no
step, where an undamped pseudo-inverse of a near-singular matrix would
command a large one.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from shaping.cell.config import SERVO_METHODS, ControllerConfig, ScenarioError
from shaping.cell.poses import pose_step
from shaping.cell.signals import StopReason
from shaping.controller.servo import Pca, PcaServo, ShapeServo, pca
from shaping.controller.stop_rules import shape_error

# rotations weighed at 0.1 m per rad (the servo's step metric)
POSE_METRIC = np.tile(np.r_[np.ones(3), np.full(3, 0.1)], 2)
# Levenberg damping of the step's normal equations, relative to their largest eigenvalue
DAMPING = 1e-4
# a measured pose change smaller than this (in the pose metric, m) teaches the Broyden matrix nothing
MIN_LEARNING_STEP = 1e-4

METHODS = SERVO_METHODS


def damped_step(J: np.ndarray, r: np.ndarray, damping: float = DAMPING) -> np.ndarray:
    """argmin_z ||J z - r||^2 + lambda ||z||^2, lambda = damping x the
    largest eigenvalue of J^T J (Levenberg; z in J's column units)."""
    JtJ = J.T @ J
    lam = damping * max(float(np.linalg.eigvalsh(JtJ)[-1]), 1e-300)
    return np.linalg.solve(JtJ + lam * np.eye(JtJ.shape[0]), J.T @ r)


def intermediate_target(m: np.ndarray, m_star: np.ndarray, n: int) -> np.ndarray:
    """m_i* = m_i + (m* - m_i) / n (eq. 20), as every method aims."""
    m, m_star = np.ravel(m), np.ravel(m_star)
    return m + (m_star - m) / n


def step_gain(cfg: ControllerConfig) -> float:
    """The scalar gain of a method without features: the mean of Lambda's
    diagonal (`controller.gains`), so that a gains setting scales every
    method's step alike."""
    return float(np.mean(cfg.gains))


class ModelJacobianServo(ShapeServo):
    """`controller.method: model_jacobian` (module doc). `sensitivity(X, x,
    correction)` is the estimator's `pose_sensitivities`; the correction is
    the one the shape source keeps (the servo's shape memory), so the step
    is taken on the model the camera corrected."""

    method = "model_jacobian"

    def __init__(self, *args, sensitivity=None, **kw):
        super().__init__(*args, **kw)
        if sensitivity is None:
            raise ValueError("the model_jacobian servo needs the model's pose sensitivities")
        self._sensitivity = sensitivity

    def _propose(self, st, m, X, p, L_inv):
        m_star = self._m_star_of(st)
        correction = st.shape_memory.correction(np.reshape(m, (-1, 3)))
        J = self._sensitivity(X, np.reshape(m, (-1, 3)), correction)  # (3n, 12)
        r = intermediate_target(m, m_star, self.cfg.interpolation_steps) - np.ravel(m)
        z = damped_step(J / POSE_METRIC, r)  # in the pose metric's units
        raw = step_gain(self.cfg) * z / POSE_METRIC
        return raw, lambda dr: shape_error(np.ravel(m) + J @ dr, m_star)


@dataclasses.dataclass(frozen=True)
class BroydenModel:
    """The Broyden servo's memory: the feature map (PCA of the initial
    samples), the interaction matrix J (k x 12, in the pose metric), the
    features measured where the last step started, and how many rank-one
    updates J has taken."""

    features: Pca
    J: np.ndarray
    s_start: np.ndarray | None = None
    updates: int = 0


class BroydenServo(ShapeServo):
    """`controller.method: broyden` (module doc). The update uses the
    features measured before and after each step (not the window's model
    prediction at the grasp), and the pose change the grippers made."""

    method = "broyden"

    def _model(self, st) -> BroydenModel:
        if st.method_state is None:  # from the initial samples, as the paper's L^-1 starts
            w = st.window
            features = pca(w.M, self.cfg.num_features)
            S = features.U.T @ (w.M - features.mean[:, None])
            J = np.diff(S, axis=1) @ np.linalg.pinv(POSE_METRIC[:, None] * w.dR, rcond=1e-6)
            st.method_state = BroydenModel(features, J)
        return st.method_state

    def _learn(self, st) -> None:
        b = self._model(st)
        if b.s_start is None:
            return
        ds = b.features.features(st.window.M[:, -1]) - b.s_start
        dz = POSE_METRIC * st.window.dR[:, -1]  # the pose change measured, in the metric
        nz = float(dz @ dz)
        if nz < MIN_LEARNING_STEP ** 2:
            return
        st.method_state = dataclasses.replace(b, J=b.J + np.outer(ds - b.J @ dz, dz) / nz, updates=b.updates + 1)

    def _propose(self, st, m, X, p, L_inv):
        b = self._model(st)
        m_star = self._m_star_of(st)
        f = b.features
        s_now = f.features(m)
        st.method_state = dataclasses.replace(b, s_start=s_now)
        ds = f.features(intermediate_target(m, m_star, self.cfg.interpolation_steps)) - s_now
        ds = np.broadcast_to(self._gains, ds.shape) * ds
        J = b.J
        z = damped_step(J, ds)
        return z / POSE_METRIC, lambda dr: shape_error(np.ravel(m) + f.U @ (J @ (POSE_METRIC * dr)), m_star)


class OpenLoopServo(ShapeServo):
    """`controller.method: open_loop` (module doc). `target_poses` are the
    plan's gripper poses."""

    method = "open_loop"
    ARRIVED = 1e-6  # m (pose metric): the last goal is the target poses

    def __init__(self, *args, target_poses: dict | None = None, **kw):
        super().__init__(*args, **kw)
        if target_poses is None:
            raise ValueError("the open_loop servo needs the target's gripper poses")
        self._target_poses = dict(target_poses)

    def _propose(self, st, m, X, p, L_inv):
        rest = pose_step(st.goal, self._target_poses)  # from the last goal: the steps add to it
        if np.linalg.norm(POSE_METRIC * rest) < self.ARRIVED:
            return StopReason.OPEN_LOOP_DONE
        return rest, lambda dr: float("nan")


def MakeServo(method: str, *args, sensitivity=None, target_poses: dict | None = None, **kw) -> ShapeServo:
    """The servo of `controller.method` with the ShapeServo arguments;
    `sensitivity` (the estimator's pose_sensitivities) is for
    model_jacobian, `target_poses` (the plan's) for open_loop."""
    if method == "pca_servo":
        return PcaServo(*args, **kw)
    if method == "model_jacobian":
        return ModelJacobianServo(*args, sensitivity=sensitivity, **kw)
    if method == "broyden":
        return BroydenServo(*args, **kw)
    if method == "open_loop":
        return OpenLoopServo(*args, target_poses=target_poses, **kw)
    raise ScenarioError(f"unknown controller.method {method!r}; known: {', '.join(METHODS)}")
