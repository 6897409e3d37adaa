"""Shape servoing with PCA features and a data-driven inverse interaction
matrix (paper: Initialization eq. 6-8, Controller Design eq. 15-22, task
error eq. 28).

Pure functions first (poses as 12-vectors, PCA, L^-1, the control step, the
random initial samples), then `PcaServo`, the LeafSystem that runs the
iteration: measure the shape, refresh the data window, stop or command
the next gripper poses, wait for the arms, repeat.

Pose vector r = [p_l, rho_l, p_r, rho_r] (12): grasp-point positions and
angle-axis vectors, world frame; a pose step delta_r holds translation
differences and the angle-axis of R_i R_{i-1}^T (eq. 7).
"""

from __future__ import annotations

import copy
import dataclasses
import sys
import time
from typing import Callable

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from shaping.cell.config import ControllerConfig, ScenarioError
from shaping.cell.signals import MotionStatus, RobotFault, ShapeQuality, StopReason
from shaping.controller.diagnostics import Diagnostics
from shaping.controller.estimator import NO_MEMORY, ShapeMemory
from shaping.controller.fem import FemError
from shaping.cell.poses import SIDES
from shaping.cell.poses import apply_pose_step, bound_step, gripper_distance, pose_step
from shaping.cell.registration import IcpMeasurement
from shaping.controller.stop_rules import (claim_in_reach, initial_step_scale, predicted_error, shape_error, sigma_decides,
                                          step_bounds, trust_region)

# -- features and the inverse interaction matrix -------------------------------


@dataclasses.dataclass
class Pca:
    mean: np.ndarray  # (3n,)
    U: np.ndarray  # (3n, k) principal directions
    explained: np.ndarray  # (rank,) variance ratios of all components, eq. 26

    def features(self, m: np.ndarray) -> np.ndarray:
        """s = U_k^T (m - mean) (eq. 16)."""
        return self.U.T @ (np.ravel(m) - self.mean)

    def cumulative(self) -> np.ndarray:
        """Cumulative explained variance CP(i) (eq. 27)."""
        return np.cumsum(self.explained)


def pca(M: np.ndarray, k: int) -> Pca:
    """PCA of the shape matrix M (3n, D+1), one shape a column (eq. 15-16).
    The eigenvectors of the covariance are the left singular vectors of the
    centred M (no 3n x 3n matrix is formed)."""
    M = np.asarray(M, float)
    if M.ndim != 2 or M.shape[1] < 2:
        raise ValueError(f"PCA needs a (3n, D+1) matrix with D >= 1, got shape {M.shape}")
    mean = M.mean(axis=1)
    U, sv, _ = np.linalg.svd(M - mean[:, None], full_matrices=False)
    lam = sv ** 2
    total = lam.sum()
    explained = lam / total if total > 0 else np.zeros_like(lam)
    return Pca(mean, U[:, :k], explained)


def inverse_interaction(S: np.ndarray, dR: np.ndarray, rcond: float = 1e-6) -> np.ndarray:
    """L^-1 = Delta R Delta S^+ (eq. 17-19) from features S (k, D+1) of the
    window's shapes and its pose steps dR (12, D)."""
    dS = np.diff(np.asarray(S, float), axis=1)
    dR = np.asarray(dR, float)
    if dS.shape[1] != dR.shape[1]:
        raise ValueError(f"{dS.shape[1]} feature steps but {dR.shape[1]} pose steps")
    return dR @ np.linalg.pinv(dS, rcond=rcond)


def control_step(m: np.ndarray, m_star: np.ndarray, p: Pca, L_inv: np.ndarray, gains: np.ndarray,
                 n: int) -> np.ndarray:
    """delta_r = Lambda L^-1 (s*_i - s_i) toward the intermediate target
    m_i + (m* - m_i) / n (eq. 20-22), unbounded."""
    m, m_star = np.ravel(m), np.ravel(m_star)
    m_i_star = m + (m_star - m) / n
    ds = p.features(m_i_star) - p.features(m)
    return L_inv @ (np.broadcast_to(gains, ds.shape) * ds)


# -- the data window ------------------------------------------------------------


@dataclasses.dataclass
class DataWindow:
    """The last D+1 shapes (columns of M, eq. 6) and the D pose steps between
    them (Delta R, eq. 8); `X_last` is the pose of the last shape."""

    M: np.ndarray  # (3n, D+1)
    dR: np.ndarray  # (12, D)
    X_last: dict
    X: list = dataclasses.field(default_factory=list)  # the gripper poses of M's columns, when known

    def push(self, m: np.ndarray, X: dict) -> None:
        """Slide the window: drop the oldest shape, append m at pose X."""
        self.M = np.column_stack([self.M[:, 1:], np.ravel(m)])
        self.dR = np.column_stack([self.dR[:, 1:], pose_step(self.X_last, X)])
        self.X_last = X
        if self.X:
            self.X = self.X[1:] + [X]

    def model(self, k: int) -> tuple[Pca, np.ndarray]:
        """PCA of the window and L^-1 from it (eq. 15-19)."""
        p = pca(self.M, k)
        S = p.U.T @ (self.M - p.mean[:, None])  # eq. 17
        return p, inverse_interaction(S, self.dR)


def sample_poses(X0: dict, count: int, rng: np.random.Generator, translation: float, rotation: float,
                 max_stretch: float, max_tries: int = 1000) -> list[dict]:
    """`count` random gripper poses around X0: each axis within
    +-translation [m] and +-rotation [rad] (rotation vector components), the
    grippers' distance within max_stretch of X0's."""
    d0 = gripper_distance(X0)
    out = []
    for _ in range(max_tries):
        dr = np.concatenate([np.concatenate([rng.uniform(-translation, translation, 3),
                                             rng.uniform(-rotation, rotation, 3)]) for _ in SIDES])
        X = apply_pose_step(X0, dr)
        if abs(gripper_distance(X) - d0) <= max_stretch:
            out.append(X)
            if len(out) == count:
                return out
    raise ValueError(f"could not draw {count} poses with the grippers' distance within {max_stretch} m "
                     f"of the grasp in {max_tries} tries; raise controller.sample_max_stretch")


Predictor = Callable[[dict], tuple[np.ndarray, np.ndarray]]  # X_WG -> (nodes (n, 3), von Mises per node)


def initial_window(predict: Predictor, X0: dict, cfg: ControllerConfig, rng: np.random.Generator,
                   max_draws: int | None = None, max_seconds: float = 60.0) -> tuple[DataWindow, int]:
    """The initial data (eq. 6-8): D random poses around X0 then X0 itself,
    their predicted shapes; samples over the von Mises limit are discarded
    and redrawn. Returns the window and how many samples were discarded."""
    D = cfg.num_samples
    limit = np.inf if cfg.von_mises_limit is None else cfg.von_mises_limit
    max_draws = max_draws or 20 * D
    shapes, poses, discarded = [], [], 0
    t_start = t_said = time.perf_counter()
    while len(poses) < D:
        if time.perf_counter() - t_said > 2.0:  # a slow draw says how far it is
            t_said = time.perf_counter()
            print(f"initial samples: {len(poses)}/{D} kept, {discarded} discarded "
                  f"({t_said - t_start:.0f} s)", file=sys.stderr, flush=True)
        if time.perf_counter() - t_start > max_seconds:
            raise ScenarioError(f"drawing the {D} initial samples took over {max_seconds:.0f} s ({len(poses)} kept, "
                             f"{discarded} discarded); reduce controller.sample_translation/sample_rotation_deg")
        if discarded + len(poses) >= max_draws:
            raise ScenarioError(f"{discarded} of {discarded + len(poses)} initial samples exceed the von Mises "
                                f"limit {limit:.3g} Pa or have no equilibrium; raise controller.von_mises_limit "
                                "or reduce controller.sample_translation/sample_rotation_deg")
        (X,) = sample_poses(X0, 1, rng, cfg.sample_translation, np.radians(cfg.sample_rotation_deg),
                            cfg.sample_max_stretch)
        try:
            x, vm = predict(X)
        except FemError:  # no equilibrium at this pose (buckling): draw another
            discarded += 1
            continue
        if vm.max() > limit:
            discarded += 1
            continue
        shapes.append(np.ravel(x))
        poses.append(X)
    x0, _ = predict(X0)
    shapes.append(np.ravel(x0))
    poses.append(X0)
    dR = np.column_stack([pose_step(poses[i - 1], poses[i]) for i in range(1, len(poses))])
    return DataWindow(np.column_stack(shapes), dR, X0, poses), discarded


# -- the system ------------------------------------------------------------------

STOP_REASONS = tuple(StopReason)  # shaping.signals.StopReason: what each means


@dataclasses.dataclass
class ServoLog:
    """What each measurement saw (one entry per iteration, the first at the start)."""

    time_s: list = dataclasses.field(default_factory=list)
    estimated_error_m: list = dataclasses.field(default_factory=list)
    max_von_mises_pa: list = dataclasses.field(default_factory=list)
    step_fraction: list = dataclasses.field(default_factory=list)  # of the last commanded step, achieved
    explained_variance: list = dataclasses.field(default_factory=list)  # CP(k) of the window
    observed_error_m: list = dataclasses.field(default_factory=list)  # cloud vs target (NaN: nothing seen)
    observed_coverage: list = dataclasses.field(default_factory=list)
    nu_estimate: list = dataclasses.field(default_factory=list)  # the whole-cloud fit's Poisson ratio (NaN: none)
    fit_residual_m: list = dataclasses.field(default_factory=list)  # the fit's smoothed cloud residual
    blind: list = dataclasses.field(default_factory=list)  # the camera saw nothing this iteration
    model_explained: list = dataclasses.field(default_factory=list)  # the corrected model explains the cloud
    material_changed: list = dataclasses.field(default_factory=list)  # the fit switched the model's nu here
    # the measurement met the target but for a material just re-identified: the arms held and the
    # shape was measured again at the same poses (no step followed it)
    remeasured: list = dataclasses.field(default_factory=list)
    # the run was ending without a claim and the arms had returned to the goal of its best measurement
    # before this one (`controller.return_to_best`; no step follows it)
    returned: list = dataclasses.field(default_factory=list)
    icp_fitness: list = dataclasses.field(default_factory=list)  # NaN when the cloud was empty or unused
    corrections: list = dataclasses.field(default_factory=list)
    vision_status: list = dataclasses.field(default_factory=list)
    # the ICP transform cloud -> model at each measurement (an IcpMeasurement; None: no correction's), read
    # as its size (icp_translation_m, icp_rotation_deg): with a calibrated camera it stays at a few mm and
    # a fraction of a degree; a growing one says the camera has moved
    icp: list = dataclasses.field(default_factory=list)
    shape_ms: list = dataclasses.field(default_factory=list)  # reading the shape input (all upstream work)
    servo_ms: list = dataclasses.field(default_factory=list)
    wall_s: list = dataclasses.field(default_factory=list)
    diagnostics: list = dataclasses.field(default_factory=list)  # the stages' Diagnostics at each measurement
    qp_ms: list = dataclasses.field(default_factory=list)  # the QP's solve time, one per tick
    # the corrected model's uncertainty in e's norm (CloudCorrection's model_sigma), read where it can
    # decide (stop_rules.sigma_decides); NaN elsewhere and where the model has no posterior
    sigma_e_m: list = dataclasses.field(default_factory=list)
    step_scale: list = dataclasses.field(default_factory=list)  # the trust region's scale of the step bounds
    step_agreement: list = dataclasses.field(default_factory=list)  # the last step's actual / predicted e drop

    @property
    def icp_translation_m(self) -> list:
        """The ICP transform's translation [m] at each measurement (NaN: none);
        reading it measures those not measured yet (the report's, after the run)."""
        return [float(np.linalg.norm(m.transform().translation())) if m is not None else np.nan for m in self.icp]

    @property
    def icp_rotation_deg(self) -> list:
        """The ICP transform's rotation angle [deg] at each measurement (NaN: none)."""
        return [float(np.degrees(m.transform().rotation().ToAngleAxis().angle())) if m is not None else np.nan
                for m in self.icp]


@dataclasses.dataclass
class ServoState:
    phase: str  # "measure", "moving", "settling", "stopped"
    iteration: int
    window: DataWindow
    goal: dict
    commanded_step: np.ndarray | None = None
    step_start: dict | None = None
    t_phase: float = 0.0
    stop_reason: StopReason | None = None
    blind_run: int = 0  # iterations in a row without an observation
    shape_memory: ShapeMemory = NO_MEMORY  # what the shape source asked to keep (the correction's memory)
    settle_last: dict | None = None  # the measured grippers at the last tick while settling
    motion_reached: bool = False  # the QP reported the last step made (not stuck, not timed out)
    log: ServoLog = dataclasses.field(default_factory=ServoLog)
    m_star: np.ndarray | None = None  # the target shape, when `target_shape` replaced the constructor's
    # the trust region (`trust_region`): the step bounds' scale, and what the last step was predicted to do
    step_scale: float = 1.0
    e_before_step: float = float("nan")  # e where the last step started
    e_predicted: float = float("nan")  # e the interaction matrix predicted after it
    step_clipped: bool = False  # the last step was cut to the bounds (a larger one was wanted)
    # measurements where the model and the camera met the target but the bound did not hold: the best
    # bound e + k sigma_e among them, and how many since it last improved
    best_bound: float = float("inf")
    unconfirmed_run: int = 0
    # the last measurement was held for a re-measurement at the same poses (a material re-identified
    # where the claim was otherwise met): one in a row at most, then a step as usual
    holding_to_remeasure: bool = False
    # the goal the arms were settled at for each measurement (the log's order), and the stop waiting for
    # the measurement after a return to the best of them (`controller.return_to_best`)
    goals: tuple = ()
    returning: StopReason | None = None
    # what the method keeps from step to step (the Broyden servo's interaction matrix); replaced, never
    # changed in place (a state is copied shallowly at each tick)
    method_state: object = None
    detail: str = ""  # the stop in words, where the servo has them (a step refused near an obstacle)


class ShapeServo(LeafSystem):
    """The shape servo loop (paper Fig. 2 without vision): at each
    iteration, once the arms have finished the last step and settled, it
    reads the shape estimate and the measured gripper poses, refreshes the
    data window (eq. 6-8), judges the stop test, and either stops or sets
    new goal poses delta_r away for the QP. How delta_r is chosen is the
    method's (`controller.method`): `PcaServo` (the paper's, eq. 15-22) and
    the baselines in `shaping.controller.baselines`, each a subclass that
    supplies `_propose` (and `_learn`, what it takes from a step made).
    Everything else (ports, phases, the stop test, the look-ahead, the log)
    is this class's, so the methods compare on the same loop.

    .. pydrake_system::

        name: ShapeServo
        input_ports:
        - shape
        - von_mises
        - X_WG_left
        - X_WG_right
        - motion_status
        - icp (optional)
        - shape_quality (optional)
        - shape_memory (optional)
        - observed_error (optional)
        - robot_fault (optional)
        - gripper_speed (optional)
        - diagnostics (optional)
        - qp_solve_ms (optional)
        - target_shape (optional)
        - model_sigma (optional)
        output_ports:
        - X_WG_goal_left
        - X_WG_goal_right
        - last_shape
        - shape_memory
        - servo_state

    `target_shape` (3n), when connected, replaces m* at the next
    measurement where it differs (a goal shape refitted to what the camera
    taught the model: GoalRefit). `diagnostics` (StageDiagnostics') is logged with each measurement and
    `qp_solve_ms` (the QP's last tick) at every tick: instrumentation that
    no decision reads. `shape` is the estimated or camera-corrected tet mesh (3n);
    `von_mises` its element stresses (the limit is checked on their peak).
    `gripper_speed` (GripperPoses', from the robot's velocity estimates),
    when connected, must also be under `settle_speed` for the grippers to
    count as settled. `robot_fault` (the station's `robot.fault`, a RobotFault) other than
    none stops the servo at once with the fault's stop reason, holding.
    `observed_error` ([rms, coverage, points], ObservedShapeError) is the
    camera's cloud against the target: with `observe`, the run converges
    only when the model's bound holds (`claim_in_reach`: e + k sigma_e <
    error_threshold, sigma_e from `model_sigma` when connected and finite,
    else e < (1 - convergence_margin) error_threshold) AND rms <=
    observed_threshold with coverage >= min_coverage AND the corrected model
    explains the cloud (shape_quality's `explained`: a model the camera
    contradicts says nothing with its e) AND the model's material was not
    re-identified at this measurement (shape_quality's `material_changed`:
    where that alone stands in the claim's way, the arms hold and the shape
    is measured again at the same poses, once; the log's `remeasured`
    marks it); an iteration without a cloud cannot converge,
    and `max_blind` of them in a row stop it (`no_observation`). Without
    `observe` (camera off) e under the threshold stops it as
    `model_converged`, never `converged`. With the
    camera, `icp` is the ICP transform X_MC from the cloud to the model (an
    ``IcpMeasurement``: the log keeps it, and it is measured when the report
    reads it, or in the frame with error_in_cloud_frame, where the error is
    eq. 28's e = ||m* - X_MC^-1 m~||; else ||m* - m~||, see VisionConfig); shape_quality (a ShapeQuality, from
    CloudCorrection) is logged, and
    shape_memory (what the shape source wants back at the next
    measurement) is kept in the state and sent out again. The goals
    start at the initial poses, and on a stop they are the poses measured
    then, so the arms hold. `last_shape` is the newest shape in the data
    window (what the servo last measured: for drawing, without pulling the
    camera and the FEM again). `servo_state` carries the iteration,
    the stop reason and the log (a ServoState).
    """

    method = ""  # controller.method's name (each subclass's own)

    @property
    def observed_threshold(self) -> float:
        """The observed error's threshold [m] (infinite with the camera off)."""
        return self._obs_thr

    def __init__(self, target_shape: np.ndarray, window: DataWindow, cfg: ControllerConfig,
                 predict: Predictor | None = None, stop_reason: StopReason | None = None, error_in_cloud_frame: bool = False,
                 num_stress_values: int | None = None, observe: bool = False, observed_threshold: float = np.inf,
                 min_coverage: float = 0.5, max_blind: int = 10, obstacle_check=None):
        super().__init__()
        # obstacle_check(X_goal, m_now, X_from) -> why the next goal comes too near a fixed obstacle, or ''
        self._obstacle_check = obstacle_check
        self._observe, self._obs_thr, self._min_cov, self._max_blind = observe, observed_threshold, min_coverage, max_blind
        self._codes = (MotionStatus.REACHED, MotionStatus.STUCK, MotionStatus.FAULT)
        self.cfg = cfg
        self.m_star = np.ravel(target_shape).astype(float)
        self._predict = predict
        self._cloud_frame = error_in_cloud_frame
        self._gains = np.asarray(cfg.gains, float)
        n3 = len(self.m_star)
        if window.M.shape[0] != n3:
            raise ValueError(f"the target has {n3} coordinates but the data window's shapes have {window.M.shape[0]}")
        if stop_reason:
            if stop_reason not in STOP_REASONS:
                raise ValueError(f"unknown stop reason '{stop_reason}'")
            stop_reason = StopReason(stop_reason)
        else:
            stop_reason = None
        self._shape = self.DeclareVectorInputPort("shape", n3)
        self._vm = self.DeclareVectorInputPort("von_mises", num_stress_values or n3 // 3)
        self._X = [self.DeclareAbstractInputPort(f"X_WG_{s}", AbstractValue.Make(RigidTransform())) for s in SIDES]
        self._status = self.DeclareAbstractInputPort("motion_status", AbstractValue.Make(MotionStatus.MOVING))
        self._icp = self.DeclareAbstractInputPort("icp", AbstractValue.Make(IcpMeasurement.identity()))
        self._quality = self.DeclareAbstractInputPort("shape_quality", AbstractValue.Make(ShapeQuality()))
        self._observed = self.DeclareVectorInputPort("observed_error", 3)
        self._memory_in = self.DeclareAbstractInputPort("shape_memory", AbstractValue.Make(NO_MEMORY))
        self._fault = self.DeclareAbstractInputPort("robot_fault", AbstractValue.Make(RobotFault.NONE))
        self._speed = self.DeclareVectorInputPort("gripper_speed", 1)
        self._diagnostics = self.DeclareAbstractInputPort("diagnostics", AbstractValue.Make(Diagnostics()))
        self._qp_ms = self.DeclareVectorInputPort("qp_solve_ms", 1)
        self._target = self.DeclareVectorInputPort("target_shape", n3)
        self._sigma = self.DeclareVectorInputPort("model_sigma", 1)
        init = ServoState(phase="stopped" if stop_reason else "measure", iteration=0, window=window,
                          goal=dict(window.X_last), stop_reason=stop_reason, step_scale=initial_step_scale(cfg))
        self._state = self.DeclareAbstractState(AbstractValue.Make(init))
        self.DeclarePeriodicUnrestrictedUpdateEvent(cfg.diffik_period, 0.0, self._update)
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)  # one tick on demand (tests, stepping by hand)
        for s in SIDES:
            self.DeclareAbstractOutputPort(
                f"X_WG_goal_{s}", lambda: AbstractValue.Make(RigidTransform()),
                lambda c, o, s=s: o.set_value(c.get_abstract_state(self._state).get_value().goal[s]),
                prerequisites_of_calc={self.abstract_state_ticket(self._state)})
        self.DeclareVectorOutputPort(
            "last_shape", n3, lambda c, o: o.SetFromVector(c.get_abstract_state(self._state).get_value().window.M[:, -1]),
            prerequisites_of_calc={self.abstract_state_ticket(self._state)})
        self.DeclareAbstractOutputPort(
            "shape_memory", lambda: AbstractValue.Make(NO_MEMORY),
            lambda c, o: o.set_value(c.get_abstract_state(self._state).get_value().shape_memory),
            prerequisites_of_calc={self.abstract_state_ticket(self._state)})
        self.DeclareAbstractOutputPort(
            "servo_state", lambda: AbstractValue.Make(init),
            lambda c, o: o.set_value(c.get_abstract_state(self._state).get_value()),
            prerequisites_of_calc={self.abstract_state_ticket(self._state)})

    def _update(self, context, state):
        st: ServoState = copy.copy(context.get_abstract_state(self._state).get_value())
        t = context.get_time()
        REACHED, STUCK, FAULT = self._codes
        if st.phase == "stopped":
            return
        if self._qp_ms.HasValue(context):  # instrumentation: the QP's last tick
            ms = float(self._qp_ms.Eval(context)[0])
            if np.isfinite(ms):
                st.log.qp_ms.append(ms)
        if self._fault.HasValue(context):
            fault = RobotFault(self._fault.Eval(context))
            if fault != RobotFault.NONE:
                self._stop(st, fault.stop_reason, self._measured_poses(context))
                state.get_mutable_abstract_state(self._state).set_value(st)
                return
        if st.phase == "moving":
            code = MotionStatus(self._status.Eval(context))
            if code == FAULT:
                self._stop(st, StopReason.FAULT, self._measured_poses(context))
            elif code in (REACHED, STUCK) or t - st.t_phase > self.cfg.motion_timeout:
                st.motion_reached = code == REACHED  # the QP made the whole step in command space
                st.phase, st.t_phase, st.settle_last = "settling", t, self._measured_poses(context)
        if st.phase == "settling":
            # measured once the grippers have come to rest (at least settle_time, at most max_settle_time)
            X_now = self._measured_poses(context)
            moved = np.inf
            if st.settle_last is not None:
                w = np.tile(np.r_[np.ones(3), np.full(3, 0.1)], 2)
                moved = float(np.abs(w * pose_step(st.settle_last, X_now)).max()) / self.cfg.diffik_period
            if self._speed.HasValue(context):
                speed = float(self._speed.Eval(context)[0])
                moved = max(moved, speed) if np.isfinite(speed) else moved
            st.settle_last = X_now
            waited = t - st.t_phase
            if waited >= self.cfg.max_settle_time - 1e-9 or (
                    waited >= self.cfg.settle_time - 1e-9 and moved <= self.cfg.settle_speed):
                st.phase = "measure"
        if st.phase == "measure":
            t0 = time.perf_counter()
            m = self._shape.Eval(context)
            vm = self._vm.Eval(context)
            X = self._measured_poses(context)
            icp = self._icp.Eval(context) if self._icp.HasValue(context) else None
            quality = self._quality.Eval(context) if self._quality.HasValue(context) else ShapeQuality()
            observed = self._observed.Eval(context).copy() if self._observed.HasValue(context) else None
            if self._memory_in.HasValue(context):
                st.shape_memory = self._memory_in.Eval(context)
            t1 = time.perf_counter()
            if self._target.HasValue(context):  # a refitted m*
                target = self._target.Eval(context)
                if not np.array_equal(target, self._m_star_of(st)) and np.isfinite(target).all():
                    st.m_star = np.array(target, float)
            if self._diagnostics.HasValue(context):  # what the stages just took (cached: nothing runs again)
                st.log.diagnostics.append(self._diagnostics.Eval(context))
            sigma_of = (lambda: float(self._sigma.Eval(context)[0])) if self._sigma.HasValue(context) else None
            self._iterate(st, m, vm, X, t, icp, quality, observed, sigma_of)
            st.log.shape_ms.append(1e3 * (t1 - t0))
            st.log.servo_ms.append(1e3 * (time.perf_counter() - t1))
            st.log.wall_s.append(time.perf_counter())
        state.get_mutable_abstract_state(self._state).set_value(st)

    def _m_star_of(self, st: ServoState) -> np.ndarray:
        return self.m_star if st.m_star is None else st.m_star

    def _measured_poses(self, context) -> dict:
        # Copies: Eval returns the upstream cache's storage, which is
        # overwritten in place when it is recomputed.
        return {s: RigidTransform(p.Eval(context)) for s, p in zip(SIDES, self._X)}

    def _stop(self, st: ServoState, reason: str, X: dict) -> None:
        """Stop, holding the arms where they were measured (a fault, a step
        the arms could not make: the last goal is no place to hold)."""
        st.phase, st.stop_reason, st.goal = "stopped", reason, dict(X)

    def _progress(self, st: ServoState) -> list:
        """Each measurement's progress: the worse of the model's and the
        observed error, each over its threshold (the stall rule's measure)."""
        cfg = self.cfg
        return [max(ei / cfg.error_threshold, (oi / self._obs_thr) if (self._observe and np.isfinite(oi)) else 0.0)
                for ei, oi in zip(st.log.estimated_error_m, st.log.observed_error_m)]

    def _end(self, st: ServoState, reason: StopReason, t: float) -> None:
        """A run ending without a claim (`reason`): where an earlier
        measurement (the camera seeing the object, where it is on) was
        better than the last by 2 % by `_progress`, the arms first return to
        its goal and the shape is measured there once more
        (`controller.return_to_best`); else the run stops here."""
        errs = self._progress(st)
        seen = [not (self._observe and b) for b in st.log.blind]
        best = min((i for i in range(len(errs)) if seen[i] and np.isfinite(errs[i])), key=errs.__getitem__, default=None)
        if (self.cfg.return_to_best and best is not None and best < len(errs) - 1
                and errs[best] < 0.98 * errs[-1] and best < len(st.goals)):
            st.returning, st.goal = reason, dict(st.goals[best])
            st.commanded_step, st.step_start = None, None
            st.phase, st.t_phase = "moving", t
            st.detail = f"returned to measurement {best} (of {len(errs)}) before the stop"
            return
        return self._stop_settled(st, reason)

    def _stop_settled(self, st: ServoState, reason: str) -> None:
        """Stop at a measurement, the arms settled at their last goal: hold
        that goal. (Under the object's load the arms sit a little off their
        commands; re-commanding the measured poses would let them give way
        by that much: the default demo's object moved from true e 0.029 to
        0.041 in the half second after a stop that did.)"""
        st.phase, st.stop_reason = "stopped", reason

    def _iterate(self, st: ServoState, m: np.ndarray, vm: np.ndarray, X: dict, t: float,
                 icp: IcpMeasurement | None = None, quality: ShapeQuality | None = None,
                 observed: np.ndarray | None = None, sigma_of=None) -> None:
        cfg = self.cfg
        st.window = dataclasses.replace(st.window)  # the window object is shared with the previous state
        st.log = copy_log(st.log)
        if not (np.isfinite(m).all() and np.isfinite(vm).all()):
            return self._stop(st, StopReason.FAULT, X)
        fraction = remaining = np.nan
        if st.commanded_step is not None:
            # how much of the commanded step the grippers made (rotations weighed
            # at 0.1 m per rad, so that both parts count)
            w = np.tile(np.r_[np.ones(3), np.full(3, 0.1)], 2)
            a, c = w * pose_step(st.step_start, X), w * st.commanded_step
            fraction = float(a @ c / max(c @ c, 1e-300))
            # how much of the way to the goal is still to go: a step the arms could not make leaves it all;
            # a small step after a large one can measure a negative `fraction` (the last step's overshoot
            # settling back) although the arms are at the goal
            remaining = float(np.linalg.norm(w * pose_step(X, st.goal)) / max(np.linalg.norm(c), 1e-300))
            st.window.push(m, X)
            self._learn(st)
        m_seen = m
        if icp is not None and self._cloud_frame:  # eq. 28 as printed: into the cloud's frame
            X_CM = icp.transform().inverse()
            m_seen = np.ravel(m.reshape(-1, 3) @ X_CM.rotation().matrix().T + X_CM.translation())
        e = shape_error(m_seen, self._m_star_of(st))
        agreement = np.nan
        if st.commanded_step is not None:
            st.step_scale, agreement = trust_region(st.step_scale, st.e_before_step, st.e_predicted, e,
                                                    st.step_clipped, cfg)
        st.log.step_scale.append(st.step_scale)
        st.log.step_agreement.append(agreement)
        q = ShapeQuality() if quality is None else quality
        obs = np.array([np.nan, 0.0, 0.0]) if observed is None else observed
        seen = bool(np.isfinite(obs[0]))
        st.blind_run = 0 if seen else st.blind_run + 1
        st.log.observed_error_m.append(float(obs[0]))
        st.log.observed_coverage.append(float(obs[1]))
        st.log.blind.append(self._observe and not seen)
        st.log.nu_estimate.append(q.nu_estimate)
        st.log.fit_residual_m.append(q.residual_rms)
        st.log.icp_fitness.append(q.fitness)
        st.log.corrections.append(q.corrections)
        st.log.vision_status.append(q.status)
        st.log.icp.append(icp)  # measured when the report reads it (in this frame where the cloud frame took it)
        st.log.time_s.append(t)
        st.log.estimated_error_m.append(e)
        st.log.max_von_mises_pa.append(float(vm.max()))
        st.log.step_fraction.append(fraction)
        limit = np.inf if cfg.von_mises_limit is None else cfg.von_mises_limit
        p, L_inv = st.window.model(cfg.num_features)
        st.log.explained_variance.append(float(p.cumulative()[min(cfg.num_features, len(p.explained)) - 1]))
        # the camera sees the object at the target, and the model that says e
        # explains what the camera sees (without a shape source that judges
        # it, the observation alone decides)
        explained = True if q.explained is None else q.explained
        st.log.model_explained.append(explained)
        st.log.material_changed.append(bool(q.material_changed))
        # A model whose material was re-identified on this very measurement has
        # not yet been tested by a step: an adaptive loop claims convergence on
        # a settled estimate. (Table 4's sponge_5, with interpolation_steps 2,
        # stopped at true e 0.040 on the iteration its nu went 0.365 -> 0.415,
        # its e 6 mm optimistic; one step later the object was at 0.029.)
        seen_at_target = seen and explained and obs[0] <= self._obs_thr and obs[1] >= self._min_cov
        observed_ok = seen_at_target and not q.material_changed
        # the model's uncertainty (it costs a linearisation of the fit), only where it can decide
        read = sigma_decides(e, seen_at_target, self._observe, cfg)
        sigma = sigma_of() if (sigma_of is not None and read) else np.nan
        st.log.sigma_e_m.append(sigma)
        in_reach = claim_in_reach(e, sigma, cfg)
        # everything but the material says the target is met: the re-identified model is tested by a
        # second measurement where the arms are, not by a step away from the target (Table 4's
        # sponge_3 ended 2 mm worse with the camera than without it when the claim waited a step)
        remeasure = (self._observe and in_reach and seen_at_target and q.material_changed
                     and not st.holding_to_remeasure)
        returned = st.returning is not None
        remeasure = remeasure and not returned
        st.log.remeasured.append(bool(remeasure))
        st.log.returned.append(returned)
        st.goals = st.goals + (dict(st.goal),)
        st.holding_to_remeasure = bool(remeasure)
        if in_reach:
            if not self._observe:
                return self._stop_settled(st, StopReason.MODEL_CONVERGED)
            if observed_ok:
                return self._stop_settled(st, StopReason.CONVERGED)
        if returned:  # measured where the best measurement was: the run ends here, as it was ending
            reason, st.returning = st.returning, None
            return self._stop_settled(st, reason)
        if not in_reach and self._observe and observed_ok and e < cfg.error_threshold and np.isfinite(sigma):
            # the object looks there, but its hidden side is not known well enough to claim it
            bound = e + cfg.claim_sigmas * sigma
            if bound < 0.98 * st.best_bound:
                st.best_bound, st.unconfirmed_run = bound, 0
            else:
                st.unconfirmed_run += 1
            if st.unconfirmed_run >= cfg.confirm_iterations:
                return self._end(st, StopReason.UNCONFIRMED, t)
        if self._observe and st.blind_run >= self._max_blind:
            return self._stop_settled(st, StopReason.NO_OBSERVATION)
        if vm.max() > limit:
            return self._stop_settled(st, StopReason.STRESS_LIMIT)
        if remeasure:  # the arms hold at their goal and settle again: no step, no iteration
            st.commanded_step = None
            st.phase, st.t_phase, st.settle_last = "settling", t, dict(X)
            return
        c = st.commanded_step
        if (c is not None and not st.motion_reached and fraction < 0.1 and remaining > 0.9
                and max(np.abs(c[[0, 1, 2, 6, 7, 8]]).max() / 1e-3, np.abs(c[[3, 4, 5, 9, 10, 11]]).max() / 3.5e-3) > 1):
            # the QP could not make the step (stuck at its limits, or out of time) and the arms did not
            # move (a real step: over 1 mm or 0.2 deg; smaller ones drown in the arms' compliance under
            # the object's load). A step the QP made is never infeasible: the measured grippers lag it
            # under load by up to a millimetre (a stretched sponge pulls them back)
            return self._stop(st, StopReason.INFEASIBLE_STEP, X)
        w = cfg.stall_iterations
        errs = self._progress(st)
        if w and len(errs) > w and min(errs[-w:]) > 0.98 * min(errs[:-w]):
            return self._end(st, StopReason.STALLED, t)
        if st.iteration >= cfg.max_iterations:
            return self._end(st, StopReason.MAX_ITERATIONS, t)
        proposal = self._propose(st, m, X, p, L_inv)
        if isinstance(proposal, StopReason):  # the method has nothing more to do
            return self._stop_settled(st, proposal)
        raw, forward = proposal
        max_t, max_r = step_bounds(cfg, st.step_scale)
        dr = bound_step(raw, max_t, max_r)
        if not np.isfinite(dr).all():
            return self._stop(st, StopReason.FAULT, X)
        st.e_before_step, st.step_clipped = e, bool(np.linalg.norm(dr) < 0.999 * np.linalg.norm(raw))
        st.e_predicted = forward(dr)
        # The step is added to the last goal, not to the measured pose: under
        # the object's load the arms sit a little off their commands, and
        # re-basing on the measurement would undo that much of every step.
        goal = apply_pose_step(st.goal, dr)
        if self._obstacle_check is not None:
            why = self._obstacle_check(goal, m, X)
            if why:  # refused before it moves: the arms hold where they settled
                st.detail = why
                return self._stop_settled(st, StopReason.TARGET_UNREACHABLE)
        if self._predict is not None and np.isfinite(limit):
            try:
                _, vm_next = self._predict(goal)
            except FemError:
                return self._stop_settled(st, StopReason.INFEASIBLE_STEP)
            if vm_next.max() > limit:  # look ahead: never command a step the model says overstresses
                return self._stop_settled(st, StopReason.STRESS_LIMIT)
        st.goal, st.commanded_step, st.step_start = goal, dr, X
        st.phase, st.t_phase = "moving", t
        st.iteration += 1

    # -- what a method supplies --------------------------------------------------

    def _propose(self, st: ServoState, m: np.ndarray, X: dict, p: Pca, L_inv: np.ndarray):
        """The method's step: (delta_r unbounded (12), forward) where
        forward(dr) is e after the bounded step dr as the method's own model
        predicts it (NaN: no prediction, the trust region keeps its scale);
        or a StopReason when the method has nothing more to command. `p`
        and `L_inv` are the window's PCA and inverse interaction matrix
        (computed for every method: the log's explained variance)."""
        raise NotImplementedError(f"{type(self).__name__} does not say how to step")

    def _learn(self, st: ServoState) -> None:
        """What the method takes from the step just made (the window has
        just been pushed: its last column is the shape measured after it,
        `dR[:, -1]` the pose change measured). Nothing by default."""


def copy_log(log: ServoLog) -> ServoLog:
    return ServoLog(**{f.name: list(getattr(log, f.name)) for f in dataclasses.fields(ServoLog)})


class PcaServo(ShapeServo):
    """`controller.method: pca_servo`, the paper's (eq. 15-22): PCA features
    of the sliding data window and its inverse interaction matrix L^-1 =
    Delta R Delta S^+, refreshed with every measured shape; delta_r =
    Lambda L^-1 (s*_i - s_i)."""

    method = "pca_servo"

    def _propose(self, st, m, X, p, L_inv):
        m_star = self._m_star_of(st)
        raw = control_step(m, m_star, p, L_inv, self._gains, self.cfg.interpolation_steps)
        return raw, lambda dr: predicted_error(m, m_star, p, st.window, dr)
