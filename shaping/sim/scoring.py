"""Simulation only: scoring the controller's model and target against the
simulated object's ground truth.

Attached only to a station with an `object.sim_ground_truth_positions`
port (`has_ground_truth`); the controller's systems never import this. The
plant's object and the controller's model are different meshes, so the
model's nodes are embedded, as material points, in the plant's rest mesh
(barycentric coordinates in its tets) and followed through its deformation.
"""

from __future__ import annotations

import numpy as np

from shaping.cell.config import Scenario
from shaping.cell.grasp import GraspPlan, forward_kinematics, make_arms_plant, object_pose, plan_grasp
from shaping.cell.mesh import ObjectMesh, barycentric_coordinates
from shaping.cell.objects import scenario_mesh
from shaping.cell.poses import SIDES
from shaping.sim.station import held_vertices, sim_object_mesh

GROUND_TRUTH_PORT = "object.sim_ground_truth_positions"


def has_ground_truth(station) -> bool:
    return station.HasOutputPort(GROUND_TRUTH_PORT)


class SimScoring:
    """The simulated world's facts for scoring: the plant's rest mesh
    (world), the vertices each gripper holds, and the controller's model
    nodes as material points of the real object.

    `model_points_O` (n, 3): where the model's nodes are on the object, in
    the object's frame; default the catalogue model mesh's nodes (the model
    is the catalogue object; `model_offset` is the controller's belief, not
    the object's). A model from the camera passes its nodes scaled to the
    real size (`shaping.controller.camera_model`). `grasp_plan`: the run's
    grasp (default: planned from the scenario)."""

    def __init__(self, scenario: Scenario, model_points_O: np.ndarray | None = None,
                 grasp_plan: GraspPlan | None = None):
        X_WO = object_pose(scenario.object.position, scenario.object.rpy_deg)
        R, p = X_WO.rotation().matrix(), X_WO.translation()
        self.plant_mesh: ObjectMesh = sim_object_mesh(scenario).transformed(R, p)
        if model_points_O is None:
            model_points_O = scenario_mesh(scenario.object, scenario.model_mesh).nodes
        self.model_material_points = np.asarray(model_points_O, float) @ R.T + p
        self._tet, self._w = barycentric_coordinates(self.plant_mesh.nodes, self.plant_mesh.tets,
                                                     self.model_material_points)
        self._arms_plant = make_arms_plant(scenario.station.directives_file)
        self.plan = grasp_plan or plan_grasp(scenario, self._arms_plant)
        self.held_vertices = held_vertices(self._arms_plant, self.plan, self.plant_mesh)

    def truth_at_model_nodes(self, ground_truth_positions: np.ndarray) -> np.ndarray:
        """The plant's deformed object (the ground-truth port's vector)
        interpolated at the model's nodes, (n_model, 3)."""
        q = np.asarray(ground_truth_positions, float).reshape(-1, 3)
        if q.shape != self.plant_mesh.nodes.shape:
            raise ValueError(f"expected {self.plant_mesh.num_nodes} plant vertices, got {q.shape}")
        return np.einsum("sk,skj->sj", self._w, q[self.plant_mesh.tets[self._tet]])

    def true_error(self, ground_truth_positions: np.ndarray, m_star: np.ndarray) -> tuple[float, float]:
        """(e, rms) of the real object against a target mesh m* (n_model, 3):
        e as eq. 28 (the norm over all model nodes), rms per node."""
        d = self.truth_at_model_nodes(ground_truth_positions) - np.asarray(m_star, float).reshape(-1, 3)
        return float(np.linalg.norm(d)), float(np.sqrt(np.mean(np.sum(d ** 2, axis=1))))

    def grasp_tracking_error(self, q_measured: np.ndarray, ground_truth_positions: np.ndarray) -> float:
        """Max distance [m] between the held plant vertices and where a rigid
        grasp would put them, given the measured arm joints."""
        ctx = self._arms_plant.CreateDefaultContext()
        X0 = forward_kinematics(self._arms_plant, ctx, self.plan.q_grasp)
        X = forward_kinematics(self._arms_plant, ctx, q_measured)
        truth = np.asarray(ground_truth_positions, float).reshape(-1, 3)
        worst = 0.0
        for side in SIDES:
            idx = self.held_vertices[side]
            X_rel = X[side] @ X0[side].inverse()
            expect = self.plant_mesh.nodes[idx] @ X_rel.rotation().matrix().T + X_rel.translation()
            worst = max(worst, float(np.linalg.norm(truth[idx] - expect, axis=1).max()))
        return worst


class GoalScoring:
    """A goal shape scored on ground truth: with the goal's own true shape
    (a taught goal in simulation), eq. 28 between the plant now and the
    plant then, at the model's material points; otherwise how far the
    goal's points lie from the plant's true surface (the smoothed RMS of
    their signed distances, the measure the controller's fit reports)."""

    def __init__(self, scoring: SimScoring, goal_points_W: np.ndarray, goal_truth_W: np.ndarray | None,
                 neighbours: int = 16):
        from scipy.spatial import cKDTree

        from shaping.cell.registration import SURFACE_SPACING, SurfaceSampler

        self.scoring = scoring
        g = np.asarray(goal_points_W, float)
        self.points = g if len(g) <= 1500 else g[np.random.default_rng(0).choice(len(g), 1500, replace=False)]
        self._neighbours = cKDTree(self.points).query(self.points, min(neighbours, len(self.points)))[1]
        self._sampler = SurfaceSampler(scoring.plant_mesh, SURFACE_SPACING)
        self.truth_at_nodes = None if goal_truth_W is None else scoring.truth_at_model_nodes(goal_truth_W)

    @property
    def measure(self) -> str:
        return "eq. 28 against the goal's true shape" if self.truth_at_nodes is not None else \
            "the goal's points against the true surface (smoothed RMS)"

    def error(self, ground_truth_positions: np.ndarray) -> float:
        from shaping.cell.registration import signed_distances, smoothed_rms

        if self.truth_at_nodes is not None:
            now = self.scoring.truth_at_model_nodes(ground_truth_positions)
            return float(np.linalg.norm(now - self.truth_at_nodes))
        q = np.asarray(ground_truth_positions, float).reshape(-1, 3)
        surface = self._sampler.points_normals(self.scoring.plant_mesh.visual_positions(q))
        return smoothed_rms(signed_distances(self.points, *surface), self._neighbours)


# After the servo stops, a simulated run holds the arms this long before its
# final score [s]: the object's own motion has settled (the LCM server's
# truth report, written when the rehearsal ends, scores the same way).
SCORING_HOLD_S = 0.5
# Yu et al.'s success (DLO shape control): the error stays under the threshold over the run's last second.
# Sampled at the controller's measurements in that second and every HOLD_SAMPLE_S of the final hold
SUSTAIN_WINDOW_S = 1.0
HOLD_SAMPLE_S = 0.1


class GroundTruthMonitor:
    """The simulation's side of a run's scoring: at each of the
    controller's measurements the runner hands over the model's shape, and
    this reads the plant's ground truth (`object.sim_ground_truth_positions`)
    at that instant and records the true error against m* (eq. 28), its RMS
    per node and how far the controller's (corrected) model is from the
    object. Nothing of the controller reads it."""

    def __init__(self, scoring: SimScoring, station, m_star: np.ndarray, goal: GoalScoring | None = None):
        self.scoring, self.goal = scoring, goal
        self._port = station.GetOutputPort(GROUND_TRUTH_PORT)
        self._m_star = np.asarray(m_star, float).ravel()
        self.true_error_m: list[float] = []  # the plant against m* (eq. 28)
        self.true_rms_m: list[float] = []
        self.model_vs_truth_m: list[float] = []
        self.true_goal_error_m: list[float] = []  # with a goal shape: the plant against the goal (GoalScoring)
        # after the hold that ends a run (`hold_and_score`); None until then
        self.final_true_error_m: float | None = None
        self.final_true_rms_m: float | None = None
        self.final_goal_error_m: float | None = None
        self.hold_s: float | None = None
        self.time_s: list[float] = []  # sim time of each record (a measurement) and each hold sample
        self.sample_error_m: list[float] = []  # the true error then: against the goal with one, else m*

    def _sample(self, station_context, gt, e: float | None = None) -> None:
        if e is None:
            e = self.goal.error(gt) if self.goal is not None else self.scoring.true_error(gt, self._m_star)[0]
        self.time_s.append(float(station_context.get_time()))
        self.sample_error_m.append(float(e))

    def hold_and_score(self, simulator, station_context) -> None:
        """Holds the arms still for SCORING_HOLD_S (the servo has stopped and
        its goals hold), sampling the true error every HOLD_SAMPLE_S, then
        scores the object once more: `final_*`, the instant both the runner
        and the LCM server (its truth report, after the controller stops)
        score."""
        simulator.clear_monitor()
        t0 = simulator.get_context().get_time()
        for k in range(1, int(round(SCORING_HOLD_S / HOLD_SAMPLE_S)) + 1):
            simulator.AdvanceTo(t0 + min(k * HOLD_SAMPLE_S, SCORING_HOLD_S))
            gt = self._port.Eval(station_context)
            self._sample(station_context, gt)
        simulator.AdvanceTo(t0 + SCORING_HOLD_S)
        gt = self._port.Eval(station_context)
        self.final_true_error_m, self.final_true_rms_m = self.scoring.true_error(gt, self._m_star)
        self.final_goal_error_m = self.goal.error(gt) if self.goal is not None else None
        self.hold_s = SCORING_HOLD_S

    def record(self, station_context, model_shape: np.ndarray) -> float:
        """Scores one measurement; returns its true error [m]."""
        gt = self._port.Eval(station_context)
        e, rms = self.scoring.true_error(gt, self._m_star)
        self.true_error_m.append(e)
        self.true_rms_m.append(rms)
        truth = self.scoring.truth_at_model_nodes(gt).ravel()
        self.model_vs_truth_m.append(float(np.linalg.norm(truth - np.ravel(model_shape))))
        if self.goal is not None:
            self.true_goal_error_m.append(self.goal.error(gt))
        self._sample(station_context, gt, self.true_goal_error_m[-1] if self.goal is not None else e)
        return e

    def sustained(self, threshold: float, window_s: float = SUSTAIN_WINDOW_S) -> bool | None:
        """Yu et al.'s success: every sample of the last `window_s` seconds
        (the measurements in it and the final hold's) under `threshold`;
        None before anything was sampled."""
        if not self.time_s:
            return None
        t = np.asarray(self.time_s)
        last = np.asarray(self.sample_error_m)[t >= t[-1] - window_s - 1e-9]
        return bool(np.isfinite(last).all() and (last <= threshold).all())
