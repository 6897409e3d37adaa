"""The target plan (paper: Target Selection), made once per run before
anything moves: the target gripper poses, the model's shape there (m*)
and its stress, or why the target is refused.

A target of gripper displacements (the paper's) gives the poses, and m*
is the model's prediction there. A goal shape (`shaping.cell.goal`) gives
points of the wanted surface: the target fit (`plan_goal`) finds the
reachable shape of the model closest to them, by least squares over both
grippers' 12 pose coordinates through the FEM (scipy), from the taught
poses when the goal has them and from several starts otherwise. Its
residual is each goal point's signed distance to the model's visual
surface, one-sided (goal to model), so a partial goal (one view) is fitted
on what it shows, with a weak prior on the poses' change from the start
(a surface cannot say where the object slides along itself). The goal's residual, smoothed over neighbouring goal
points as the observed error is (noise averages out, a shape error does
not), is reported, and a goal farther than the tolerance from every shape
the model can reach is refused (target_unreachable) with that residual.

A target the arms cannot reach, or one where the model has no equilibrium
(it would buckle or crush the object), is refused with a stop reason and a
detail, and the servo starts stopped. A target over the stress limit is not
refused: the servo goes toward it and stops before a step that would cross
the limit (the paper's Fig. 22).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from shaping.cell.goal import GoalShape
from shaping.cell.grasp import UnreachableError, solve_ik, target_poses
from shaping.cell.model import CellModel
from shaping.cell.poses import SIDES, apply_pose_step, pose_step
from shaping.cell.registration import SURFACE_SPACING, SurfaceSampler, signed_distances, smoothed_rms
from shaping.cell.signals import StopReason
from shaping.controller.estimator import NO_MEMORY
from shaping.controller.fem import FemError


@dataclasses.dataclass(frozen=True)
class TargetPlan:
    X_WG: dict  # side -> RigidTransform: the target gripper poses
    m_star: np.ndarray  # (n, 3) the model's shape at X_WG (its rest shape when refused)
    max_von_mises_pa: float  # the element peak of m* (0 when refused)
    refused: StopReason | None = None  # None, or why the target was refused before moving
    detail: str = ""  # which arm cannot reach it, or the FEM's failure
    goal: GoalShape | None = None  # the goal shape, for a target that is one
    goal_fit_residual_m: float = float("nan")  # the goal's smoothed RMS distance from m*

    @property
    def accepted(self) -> bool:
        return self.refused is None


def plan_target(cell: CellModel, predict, target, joint_margin: float) -> TargetPlan:
    """The plan for a target of gripper displacements (`TargetConfig`):
    IK for both arms within `joint_margin` [rad] of the hard limits, then
    the model's shape there (`predict(X_WG) -> (x, von Mises per element)`)."""
    X = target_poses(cell.grasp, target)
    rest = cell.model_mesh.nodes.copy()
    try:
        solve_ik(cell.arms_plant, X, q_guess=cell.q_grasp, joint_margin=joint_margin)
    except UnreachableError as e:
        # the model's shape at poses the arms cannot reach is not computed
        return TargetPlan(X, rest, 0.0, StopReason.TARGET_UNREACHABLE, str(e))
    try:
        m_star, vm_star = predict(X)
    except FemError as e:
        return TargetPlan(X, rest, 0.0, StopReason.TARGET_UNREACHABLE,
                          f"the target gripper poses give the model no equilibrium shape ({e}); "
                          "choose a target that does not buckle or crush the object")
    return TargetPlan(X, m_star, float(np.max(vm_star)))


def refuse_near_obstacles(plan: TargetPlan, cell: CellModel, clearance: float) -> TargetPlan:
    """The plan, refused (target_unreachable, naming the obstacle) when its
    shape m* or its gripper poses come within `clearance` [m] of one of the
    cell's fixed obstacles (`cell.obstacles`: the table): the arms would
    press the object into it. An IK that reaches the poses does not know
    the table."""
    if not plan.accepted or cell.obstacles is None:
        return plan
    grippers = np.array([plan.X_WG[s].translation() for s in SIDES])
    for what, points in (("the object", plan.m_star), ("a gripper", grippers)):
        d, name, i = cell.obstacles.nearest(points)
        if d < clearance:
            depth = f"{100 * -d:.1f} cm into" if d < 0 else f"{100 * d:.1f} cm from"
            return dataclasses.replace(plan, refused=StopReason.TARGET_UNREACHABLE, detail=(
                f"the target puts {what} {depth} the obstacle {name} (at {np.round(points[i], 3).tolist()} m; "
                f"controller.obstacle_clearance {100 * clearance:.1f} cm)"))
    return plan


def _depth_words(d: float) -> str:
    return f"{100 * -d:.1f} cm into" if d < 0 else f"{100 * d:.1f} cm from"


def step_obstacle_refusal(obstacles, clearance: float, predict, X_goal: dict, m_now: np.ndarray,
                          X_from: dict) -> str:
    """Why the servo's next goal poses would bring a gripper, or the object,
    within `clearance` of a fixed obstacle ('' when they do not): the
    grippers' goal positions are checked at once; the object's shape only
    where the step could bring it that close (its nodes now, less how far
    the step moves the grippers, rotations at the farthest node's lever),
    and then on the model's prediction at the goal (`predict`, one FEM
    solve). A target the plan accepted can still be reached through a step
    that dips into the table (a large rotation about a low grasp)."""
    grippers = np.array([X_goal[s].translation() for s in SIDES])
    d, name, i = obstacles.nearest(grippers)
    if d < clearance:
        return (f"the next step puts a gripper {_depth_words(d)} the obstacle {name} (at "
                f"{np.round(grippers[i], 3).tolist()} m; controller.obstacle_clearance {100 * clearance:.1f} cm)")
    x = np.reshape(m_now, (-1, 3))
    dr = pose_step(X_from, X_goal)
    reach = max(np.linalg.norm(dr[6 * k:6 * k + 3]) + np.linalg.norm(dr[6 * k + 3:6 * k + 6])
                * float(np.linalg.norm(x - X_from[s].translation(), axis=1).max()) for k, s in enumerate(SIDES))
    d, name, i = obstacles.nearest(x)
    if d - 2.0 * reach >= clearance:  # twice: free nodes may swing further than the grippers move them
        return ""
    try:
        x_next, _ = predict(X_goal)
    except FemError:
        return ""  # no shape there: the stress look-ahead refuses such a step by its own rule
    d, name, i = obstacles.nearest(x_next)
    if d < clearance:
        return (f"the next step puts the object {_depth_words(d)} the obstacle {name} (the model's node at "
                f"{np.round(x_next[i], 3).tolist()} m; controller.obstacle_clearance {100 * clearance:.1f} cm)")
    return ""


# rotations weighed at 0.1 m per rad in the fit's pose coordinates (as the servo's settling does)
POSE_WEIGHTS = np.tile(np.r_[np.ones(3), np.full(3, 0.1)], 2)
FIT_POINTS = 1500  # the fit works on at most this many goal points (a fixed subset)
# The fit's weights: a goal point's distance against a millimetre, the poses' change from the start against
# a prior. A surface cannot say where the object slides along itself: a taught sponge's top face, its ends
# under the jaws, let the grippers drift 18 mm along it at no cost, and the run converged with the object's
# surface on the goal (1.2 mm) but its material 0.33 m (eq. 28) from the taught shape. A taught goal's poses
# were measured where the object had that shape: a 1 mm prior keeps the fit there (the same run: eq. 28
# 0.034 m, surface 0.9 mm; a 1 cm prior still drifted 5 mm and ended at 0.10 m). A goal from a file has no
# poses: a 1 cm prior from each start only holds what the surface leaves free (1500 points 1 mm off weigh
# 1500, a 1 cm move 1)
POINT_STD = 0.001
POSE_PRIOR_TAUGHT, POSE_PRIOR_FREE = 0.001, 0.01
NEIGHBOURS = 16  # goal points averaged in the reported residual


class GoalResidual:
    """The goal's points against the model's visual surface at a shape:
    each point's signed distance to its nearest surface sample's plane,
    raw (for the least squares) and smoothed over its neighbouring goal
    points (for the report and the tolerance)."""

    def __init__(self, cell: CellModel, goal: GoalShape):
        self.mesh = cell.model_mesh
        self.sampler = SurfaceSampler(self.mesh, SURFACE_SPACING)
        g = goal.points_W
        self.points = g if len(g) <= FIT_POINTS else g[np.random.default_rng(0).choice(len(g), FIT_POINTS,
                                                                                        replace=False)]
        k = min(NEIGHBOURS, len(self.points))
        self._neighbours = cKDTree(self.points).query(self.points, k)[1]

    def signed(self, x: np.ndarray) -> np.ndarray:
        return signed_distances(self.points, *self.sampler.points_normals(self.mesh.visual_positions(x)))

    def smoothed_rms(self, x: np.ndarray) -> float:
        return smoothed_rms(self.signed(x), self._neighbours)


def fit_goal_poses(res: GoalResidual, predict, X0: dict, prior: float, max_nfev: int = 40,
                   correction=None) -> tuple[dict, float]:
    """The gripper poses whose model shape is closest to the goal, by least
    squares from X0 with a prior of `prior` on the poses' change (module
    doc); `correction` solves the corrected model (a ShapeCorrection: what
    the camera taught it). Returns (poses, cost, the last shape the fit
    solved: a warm start for the solve at the poses found, which from rest
    may not converge where the fit's small steps did)."""
    warm = [None]

    def residual(z):
        try:  # each solve starts from the last one's shape (the fit's steps are small)
            x, _ = predict(apply_pose_step(X0, z / POSE_WEIGHTS), correction, warm[0])
        except FemError:
            return np.full(len(res.points) + 12, 1.0 / POINT_STD)  # no equilibrium there: far from any goal
        if not np.isfinite(x).all():
            return np.full(len(res.points) + 12, 1.0 / POINT_STD)
        warm[0] = x
        return np.r_[res.signed(x) / POINT_STD, z / prior]

    sol = least_squares(residual, np.zeros(12), diff_step=1e-3, max_nfev=max_nfev, x_scale=0.01)
    return apply_pose_step(X0, sol.x / POSE_WEIGHTS), float(np.sum(sol.fun ** 2)), warm[0]


def solve_at(predict, X: dict, correction, warm: np.ndarray | None):
    """The model at poses X: from rest, and if that finds no equilibrium,
    from `warm` (a nearby solved shape). Raises FemError when neither does."""
    try:
        return predict(X, correction, None)
    except FemError:
        if warm is None:
            raise
        return predict(X, correction, warm)


def plan_goal(cell: CellModel, predict, goal: GoalShape, joint_margin: float, starts: list,
              tolerance: float, max_nfev: int = 40) -> TargetPlan:
    """The target plan for a goal shape (module doc): the best of least
    squares fits from `starts` (gripper pose pairs; a taught goal starts
    from its own poses alone), then IK for both arms at the fitted poses and the
    tolerance on the smoothed residual. `predict(X_WG, correction, x0)`
    is the estimator's."""
    res = GoalResidual(cell, goal)
    starts = [goal.X_WG] if goal.X_WG is not None else list(starts)  # taught: where it was taught
    prior = POSE_PRIOR_TAUGHT if goal.X_WG is not None else POSE_PRIOR_FREE
    best = None
    for X0 in starts:
        X_fit, cost, warm = fit_goal_poses(res, predict, X0, prior, max_nfev)
        if best is None or cost < best[0]:
            best = (cost, X_fit, warm)
    X = best[1]
    rest = cell.model_mesh.nodes.copy()
    try:
        m_star, vm = solve_at(predict, X, None, best[2])
    except FemError as e:
        return TargetPlan(X, rest, 0.0, StopReason.TARGET_UNREACHABLE,
                          f"the model has no equilibrium at the poses closest to the goal ({e})", goal)
    residual_m = res.smoothed_rms(m_star)
    try:
        solve_ik(cell.arms_plant, X, q_guess=cell.q_grasp, joint_margin=joint_margin)
    except UnreachableError as e:
        return TargetPlan(X, rest, 0.0, StopReason.TARGET_UNREACHABLE,
                          f"the model's shape closest to the goal {goal.source} ({1e3 * residual_m:.1f} mm RMS from "
                          f"it) needs gripper poses the arms cannot reach: {e}", goal, residual_m)
    if residual_m > tolerance:
        return TargetPlan(X, m_star, float(np.max(vm)), StopReason.TARGET_UNREACHABLE,
                          f"goal {goal.source}: the closest shape the model can reach is {1e3 * residual_m:.1f} mm "
                          f"RMS from it (goal_reach_tolerance {1e3 * tolerance:.1f} mm)", goal, residual_m)
    return TargetPlan(X, m_star, float(np.max(vm)), goal=goal, goal_fit_residual_m=residual_m)


def fit_starts(cell: CellModel, goal: GoalShape, window, count: int = 2) -> list:
    """Where the goal fit starts without taught poses: the grasp, and the
    `count` initial samples (`servo.initial_window`'s shapes, already
    solved) whose shapes are closest to the goal."""
    res = GoalResidual(cell, goal)
    samples = range(window.M.shape[1] - 1)  # the last column is the grasp itself
    cost = [float(np.mean(res.signed(window.M[:, i].reshape(-1, 3)) ** 2)) for i in samples]
    best = [window.X[i] for i in np.argsort(cost)[:count]]
    return [window.X_last] + best


class GoalRefit(LeafSystem):
    """m* for a goal shape, refitted when the camera's fit re-identifies
    the model's material: the target fit again (from the target poses it
    has, with the free prior) through the model as corrected then (its
    Poisson ratio, smooth loads and grasp offsets), so that m* follows what
    the controller knows of the object (a taught goal's fit stays anchored
    at its measured poses, with the taught prior). Only a change of
    material refits (a fit of a few seconds); the loads and offsets of
    every iteration do not.

    .. pydrake_system::

        name: GoalRefit
        input_ports:
        - shape_memory (optional)
        output_ports:
        - target_shape
    """

    def __init__(self, cell: CellModel, plan: TargetPlan, predict, period: float, max_nfev: int = 20):
        super().__init__()
        self._res = GoalResidual(cell, plan.goal)
        self._predict, self._max_nfev = predict, max_nfev
        self._taught = plan.goal.X_WG
        n3 = plan.m_star.size
        self._memory = self.DeclareAbstractInputPort("shape_memory", AbstractValue.Make(NO_MEMORY))
        init = RefitState(float("nan"), plan.X_WG, np.ravel(plan.m_star).copy(), 0)
        self._state = self.DeclareAbstractState(AbstractValue.Make(init))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)  # one check on demand (tests)
        self.DeclareVectorOutputPort("target_shape", n3,
                                     lambda c, o: o.SetFromVector(c.get_abstract_state(self._state).get_value().m_star),
                                     prerequisites_of_calc={self.abstract_state_ticket(self._state)})

    def _update(self, context, state) -> None:
        if not self._memory.HasValue(context):
            return
        memory = self._memory.Eval(context)
        nu = getattr(memory, "nu_model", float("nan"))
        st: RefitState = context.get_abstract_state(self._state).get_value()
        if not np.isfinite(nu) or nu == st.nu:
            return
        if not np.isfinite(st.nu):  # the first material the fit names: the model's own, as the plan used
            state.get_mutable_abstract_state(self._state).set_value(dataclasses.replace(st, nu=nu))
            return
        correction = memory.correction()
        # a taught goal's poses were measured: the refit stays anchored there, as the plan was
        X0, prior = (self._taught, POSE_PRIOR_TAUGHT) if self._taught is not None else (st.X_WG, POSE_PRIOR_FREE)
        X, _, warm = fit_goal_poses(self._res, self._predict, X0, prior, self._max_nfev, correction)
        try:
            m_star, _ = solve_at(self._predict, X, correction, warm)
        except FemError:
            m_star = None
        if m_star is None or not np.isfinite(m_star).all():  # keep the m* it has
            state.get_mutable_abstract_state(self._state).set_value(dataclasses.replace(st, nu=nu))
            return
        state.get_mutable_abstract_state(self._state).set_value(RefitState(nu, X, np.ravel(m_star), st.refits + 1))


@dataclasses.dataclass(frozen=True)
class RefitState:
    nu: float  # the material m* was last fitted with (NaN: the plan's, before the fit named one)
    X_WG: dict  # the target poses of that fit
    m_star: np.ndarray  # (3n,)
    refits: int
