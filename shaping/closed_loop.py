"""The shaping run: the station and the controller connected by port name,
run until the servo stops, and reported.

`build_shaping_diagram` makes the plans once (the cell model, the target
plan, the initial data window), builds the station (simulated, or the real
cell over LCM: `hardware`) and the controller (`shaping.controller.diagram`),
and connects every controller input to the station output of the same
name. `run_shaping` runs it and returns a `ShapingReport`
(`shaping.report`). The controller knows the cell only through its
`CellModel`; ground truth is scored on the simulation's side
(`shaping.sim.scoring.GroundTruthMonitor`), and on hardware there is none.
"""

from __future__ import annotations

import dataclasses
import signal
import sys
import threading
import time

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder, EventStatus
from pydrake.systems.primitives import ConstantVectorSource

from shaping.cell.config import Scenario
from shaping.cell.images import rgb_array, save_png
from shaping.cell.goal import load_goal
from shaping.cell.grasp import plan_grasp
from shaping.cell.model import CellModel
from shaping.cell.poses import SIDES
from shaping.cell.signals import VisionStatus, StopReason
from shaping.cell.visualization import DeformableMeshcatVisualizer
from shaping.controller.diagnostics import medians
from shaping.controller.diagram import OPTIONAL_INPUTS, MakeController, MakeEstimator
from shaping.controller.servo import ServoState, initial_window
from shaping.controller.observation import default_threshold
from shaping.controller.target import TargetPlan, fit_starts, plan_goal, plan_target, refuse_near_obstacles
from shaping.plots import overlay, project_points
from shaping.report import ShapingReport, progress_line, stats
from shaping.station import MakeStation
from shaping.viewer import advance_recorded


@dataclasses.dataclass
class ShapingSetup:
    """A built shaping diagram and what was planned for it. The systems
    inside are found by name (`station`, `controller` and the controller's
    own: `servo`, `estimator`, `correction`, ...)."""

    diagram: Diagram
    cell: CellModel  # what the controller knows of the cell
    plan: TargetPlan  # the target, planned once
    discarded_samples: int  # initial samples over the stress limit
    reconstruction: dict | None = None  # model_mesh.from_camera: what the camera measured
    kinematic_bound_s: float | None = None  # the least time the arms need for the task
    scoring: object = None  # shaping.sim.scoring.SimScoring in simulation, None on hardware
    hardware: object = None  # shaping.hardware.lcm_station.HardwareLink on hardware

    @property
    def station_system(self) -> Diagram:
        return self.diagram.GetSubsystemByName("station")

    @property
    def controller(self) -> Diagram:
        return self.diagram.GetSubsystemByName("controller")

    def subsystem(self, name: str):
        """A controller subsystem by name, or None where this run has none
        (`perception`, `correction` and `observed_error` with the camera off)."""
        return self.controller.GetSubsystemByName(name) if self.controller.HasSubsystemNamed(name) else None

    servo = property(lambda self: self.subsystem("servo"))
    estimator = property(lambda self: self.subsystem("estimator"))
    diffik = property(lambda self: self.subsystem("diffik"))
    perception = property(lambda self: self.subsystem("perception"))
    correction = property(lambda self: self.subsystem("correction"))
    observed = property(lambda self: self.subsystem("observed_error"))
    target_mesh = property(lambda self: self.plan.m_star)
    X_target = property(lambda self: self.plan.X_WG)
    target_check = property(lambda self: self.plan.refused)

    @property
    def observed_error_threshold(self) -> float | None:
        """[m], None with the camera off."""
        return self.servo.observed_threshold if self.observed is not None else None


def _cell_and_scoring(scenario: Scenario, station, hardware_link, grasp_plan):
    """The controller's cell model (from the scenario in simulation, from
    the first measurements on hardware; the camera's model when
    `model_mesh.from_camera`), and the sim scoring where there is ground
    truth. Returns (cell, scoring, reconstruction report)."""
    from shaping.cell.model import MakeCellModel
    from shaping.sim.scoring import SimScoring, has_ground_truth

    frame = None
    if hardware_link is not None:
        first = hardware_link.first
        cloud = None if scenario.model_mesh.from_camera else _first_cloud(scenario, first)
        cell = MakeCellModel(scenario, q_measured=first.q, cloud_W=cloud, camera_info=first.camera_info)
        frame = (first.rgb, first.depth, cell.X_WG())
    else:
        cell = MakeCellModel(scenario, grasp_plan=grasp_plan)
    scoring = SimScoring(scenario, grasp_plan=grasp_plan) if has_ground_truth(station) else None
    reconstruction = None
    if scenario.model_mesh.from_camera:  # the controller's model measured on the first frame
        from shaping.controller.camera_model import apply_to_cell, first_frame, reconstruction_report

        frame = frame or first_frame(station, cell)
        cell, rec, points_O = apply_to_cell(cell, scenario, frame)
        if scoring is not None:
            scoring = SimScoring(scenario, points_O, grasp_plan=grasp_plan)
        reconstruction = reconstruction_report(rec, scenario if scoring is not None else None)
    return cell, scoring, reconstruction


def _first_cloud(scenario: Scenario, first) -> np.ndarray:
    """The object's cloud in the hardware's first camera frame (to place
    the model on it)."""
    from shaping.cell.model import CellModelError, camera_intrinsics
    from shaping.cell.poses import camera_pose
    from shaping.controller.perception import PerceptionError, PerceptionParams, object_cloud

    try:
        cloud, _ = object_cloud(first.rgb, first.depth, first.camera_info or camera_intrinsics(scenario.camera),
                                camera_pose(scenario.camera), None,
                                PerceptionParams(depth_margin=scenario.vision.depth_margin))
    except PerceptionError as e:
        raise CellModelError(f"the first camera frame shows no object between the grippers ({e})") from e
    return cloud


def plan_and_window(scenario: Scenario, cell: CellModel, estimator):
    """The target plan and the servo's initial data window (with how many
    samples were discarded). For a goal shape, the target fit starts from
    the taught poses, or from the grasp and the initial samples closest to
    the goal, so the window comes first; for gripper displacements the plan
    (the model's shape there) comes first, as it always has: the FEM's
    preconditioner follows its solves, so the order moves the numbers by a
    few micrometres."""
    margin = np.radians(scenario.station.ik_joint_margin_deg)
    rng = np.random.default_rng(scenario.random_seed)
    goal = load_goal(scenario.target, cell.X_WC, scenario.object.position)
    clearance = scenario.controller.obstacle_clearance
    if goal is None:
        plan = refuse_near_obstacles(plan_target(cell, estimator.predict, scenario.target, margin), cell, clearance)
        return (plan, *initial_window(estimator.predict, cell.X_WG(), scenario.controller, rng))
    window, discarded = initial_window(estimator.predict, cell.X_WG(), scenario.controller, rng)
    cfg = scenario.controller
    tolerance = cfg.goal_reach_tolerance
    if tolerance is None:  # the camera's threshold at the goal's depth: a goal farther than it can never be claimed
        depth = float(np.median(np.linalg.norm(goal.points_W - cell.X_WC.translation(), axis=1)))
        tolerance = default_threshold(cfg.error_threshold, cell.model_mesh.num_nodes,
                                      scenario.vision.expected_depth_noise_at_1m, depth, 16)
    plan = plan_goal(cell, estimator.predict, goal, margin, fit_starts(cell, goal, window), tolerance)
    return refuse_near_obstacles(plan, cell, clearance), window, discarded


def _kinematic_bound(scenario: Scenario, cell: CellModel, plan: TargetPlan) -> float | None:
    """The least time the arms need to reach the target (for the report's
    task-time ratio); None for a refused target, or where the straight
    path leaves the limits."""
    from shaping.cell.grasp import UnreachableError
    from shaping.controller.diffik import DiffIkLimits
    from shaping.kinematic_bound import kinematic_bound

    if not plan.accepted:
        return None
    cfg, margin = scenario.controller, np.radians(scenario.station.ik_joint_margin_deg)
    limits = DiffIkLimits.from_plant(cell.arms_plant, cfg.joint_velocity_fraction, cfg.joint_acceleration_limit,
                                     margin)
    try:
        return kinematic_bound(cell.arms_plant, cell.q_grasp, plan.X_WG, limits.v_max, limits.a_max, margin)
    except UnreachableError:
        return None


def build_shaping_diagram(scenario: Scenario, meshcat: Meshcat | None = None, *,
                          hardware: bool | None = None) -> ShapingSetup:
    """The closed loop around the station. `hardware` (default the
    scenario's `hardware.enabled`): the real cell over LCM; this waits for
    both arms' status and a camera frame (`hardware.connect_timeout_s`)."""
    if scenario.target is None:
        raise ValueError("this scenario has no target: add target: {left: ..., right: ...} to shape the object")
    hardware = scenario.hardware.enabled if hardware is None else hardware
    link = None
    if hardware:
        from shaping.hardware.lcm_station import HardwareLink

        link = HardwareLink.connect(scenario)
    # the grasp, planned once: the simulated station holds the object there, and the controller's cell
    # model and the scoring take it (on hardware the measured joints say where the robot holds it)
    grasp = None if hardware else plan_grasp(scenario)
    station = MakeStation(scenario, meshcat, hardware=hardware, lcm=link.lcm if link else None, grasp_plan=grasp)
    cell, scoring, reconstruction = _cell_and_scoring(scenario, station, link, grasp)
    estimator = MakeEstimator(scenario, cell)
    plan, window, discarded = plan_and_window(scenario, cell, estimator)
    controller = MakeController(scenario, cell, plan, estimator, window, hardware=hardware)
    builder = DiagramBuilder()
    builder.AddSystem(station)
    builder.AddSystem(controller)
    _ConnectByName(builder, station, controller)
    if meshcat is not None:
        _AddMeshcat(builder, meshcat, cell, plan, controller)
    return ShapingSetup(builder.Build(), cell, plan, discarded, reconstruction,
                        _kinematic_bound(scenario, cell, plan), scoring, link)


def _ConnectByName(builder: DiagramBuilder, station: Diagram, controller: Diagram) -> None:
    """Every controller input from the station output of the same name (an
    optional one only where the station has it), and every controller
    output that the station takes, to it."""
    for i in range(controller.num_input_ports()):
        port = controller.get_input_port(i)
        if port.get_name() in OPTIONAL_INPUTS and not station.HasOutputPort(port.get_name()):
            continue
        builder.Connect(station.GetOutputPort(port.get_name()), port)
    for i in range(controller.num_output_ports()):
        port = controller.get_output_port(i)
        if station.HasInputPort(port.get_name()):
            builder.Connect(port, station.GetInputPort(port.get_name()))


def _AddMeshcat(builder: DiagramBuilder, meshcat: Meshcat, cell: CellModel, plan: TargetPlan, controller) -> None:
    """The target m* (red wireframe) and the controller's estimate (blue),
    drawn from the servo's last measurement: drawing it does not run the
    camera, the correction or the FEM again."""
    mesh = cell.model_mesh
    target_vis = builder.AddSystem(DeformableMeshcatVisualizer(
        meshcat, "/shaping/target", mesh, rgba=(0.9, 0.1, 0.1, 1.0), publish_period=1.0, wireframe=True))
    src = builder.AddSystem(ConstantVectorSource(plan.m_star.ravel()))
    builder.Connect(src.get_output_port(), target_vis.get_input_port(0))
    est_vis = builder.AddSystem(DeformableMeshcatVisualizer(
        meshcat, "/shaping/estimate", mesh, rgba=(0.1, 0.3, 0.9, 1.0), publish_period=0.2, wireframe=True))
    builder.Connect(controller.GetOutputPort("last_shape"), est_vis.get_input_port(0))
    if plan.goal is not None:  # the goal itself, as green points beside the object, the estimate and m*
        from pydrake.geometry import Rgba
        from pydrake.perception import PointCloud

        cloud = PointCloud(len(plan.goal.points_W))
        cloud.mutable_xyzs()[:] = plan.goal.points_W.T
        meshcat.SetObject("/shaping/goal", cloud, point_size=0.003, rgba=Rgba(0.1, 0.8, 0.2, 1.0))


def _max_sim_time(scenario: Scenario) -> float:
    """Generous: every iteration may use its whole motion timeout (and the
    first measurement, a return to the best one and a re-measurement too)."""
    cfg = scenario.controller
    return (cfg.max_iterations + 3) * (cfg.motion_timeout + cfg.max_settle_time + 2 * cfg.diffik_period)


class StopRequest:
    """While the loop runs, a SIGINT (Ctrl-C), or a SIGTERM whose handler is
    Python's (shaping-run makes it one), is a request that the loop's
    monitor honours at the simulator's next step, not a KeyboardInterrupt
    raised wherever the interpreter happens to be: Python prints and drops
    an exception raised inside a finalizer or a weakref callback (the FEM's
    factor WeakSet runs one each time a factor dies), and a rehearsal in CI
    went on to max_iterations through a Ctrl-C. A second signal raises at
    once (a loop stuck inside one step). A signal left to the system (an
    ignored SIGINT, a default SIGTERM) stays so; off the main thread, where
    Python sets no handler, nothing changes."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signal: str | None = None  # the name of the first signal received
        self._previous: dict = {}

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                handler = signal.getsignal(s)
                if callable(handler):
                    self._previous[s] = handler
                    signal.signal(s, self._on_signal)
        return self

    def _on_signal(self, signum, frame) -> None:
        if self.signal is not None:
            raise KeyboardInterrupt
        self.signal = signal.Signals(signum).name

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous.clear()


def run_shaping(scenario: Scenario, scenario_name: str = "", meshcat: Meshcat | None = None,
                max_sim_time: float | None = None, realtime_rate: float = 0.0,
                setup: ShapingSetup | None = None, camera_png=None, progress: bool = False) -> ShapingReport:
    """Simulates the closed loop until the servo stops (or max_sim_time);
    returns the report. `progress` prints one line per iteration
    (iteration, e, observed error, ICP fitness, corrections, the true
    error in simulation). On Ctrl-C (or SIGTERM, see StopRequest) the run
    stops at the simulator's next step, the arms hold (on hardware the
    gates publish the last command again) and the report of what ran is
    kept."""
    t_build = time.perf_counter()
    s = setup or build_shaping_diagram(scenario, meshcat)
    build_s = time.perf_counter() - t_build
    simulator = Simulator(s.diagram)
    # on hardware the controller's clock is the robot's (HardwareLink.advance paces it)
    simulator.set_target_realtime_rate(0.0 if s.hardware is not None else realtime_rate)
    root = simulator.get_mutable_context()
    station, servo = s.station_system, s.servo
    st_ctx, servo_ctx = station.GetMyContextFromRoot(root), servo.GetMyContextFromRoot(root)
    truth = _ground_truth_monitor(s, station)
    margin = _JointMargin(s.cell, station)
    measured, request, interrupted = [0], StopRequest(), False

    def monitor(context):
        nonlocal interrupted
        if request.signal is not None:  # Ctrl-C: the loop ends at this step, the arms hold below
            interrupted = True
            return EventStatus.ReachedTermination(servo, f"interrupted ({request.signal})")
        margin.record(st_ctx)
        state: ServoState = servo.GetOutputPort("servo_state").Eval(servo_ctx)
        while measured[0] < len(state.log.estimated_error_m):  # a new measurement
            i = measured[0]
            e = truth.record(st_ctx, state.window.M[:, -1]) if truth is not None else None
            measured[0] += 1
            if progress:
                print(progress_line(state.log, i, e, context.get_time()), flush=True)
        if state.phase == "stopped":
            return EventStatus.ReachedTermination(servo, str(state.stop_reason))
        return EventStatus.DidNothing()

    simulator.set_monitor(monitor)
    failure, t_run = "", time.perf_counter()
    try:
        with request:
            simulator.Initialize()
            advance = None
            if s.hardware is not None:
                advance = s.hardware.advance
            wall = advance_recorded(simulator, meshcat, max_sim_time or _max_sim_time(scenario), advance)
    except KeyboardInterrupt:
        interrupted, wall = True, time.perf_counter() - t_run
    except Exception as e:  # on the robot: whatever failed mid-run, the arms hold and the report is kept
        if s.hardware is None:
            raise
        failure, wall = f"the run failed on the robot ({type(e).__name__}: {e}); the arms hold", \
            time.perf_counter() - t_run
    t_stop = float(root.get_time())  # the task's time: the scoring's hold below is not the task's
    if s.hardware is not None:
        s.hardware.hold(station, st_ctx)
    elif truth is not None and not interrupted:  # the final score waits for the object, the arms holding
        truth.hold_and_score(simulator, st_ctx)
    state: ServoState = servo.GetOutputPort("servo_state").Eval(servo_ctx)
    stop = StopReason.INTERRUPTED if interrupted else (
        StopReason.FAULT if failure else (state.stop_reason or StopReason.SIM_TIME_LIMIT))
    detail = failure or _stop_detail(s, state, stop, st_ctx)
    report = _report(scenario, scenario_name, s, state, stop, detail, truth, margin.least, t_stop,
                     wall, build_s, _refits(s, root))
    if camera_png is not None:  # a picture that cannot be written does not cost the report
        try:
            _save_camera_png(s, scenario, root, camera_png)
            report.camera_png = str(camera_png)
        except OSError as e:
            print(f"error: the camera frame could not be written to {camera_png}: {e.strerror or e}",
                  file=sys.stderr)
    return report


def _ground_truth_monitor(s: ShapingSetup, station):
    if s.scoring is None:
        return None
    from shaping.sim.scoring import GoalScoring, GroundTruthMonitor

    g = s.plan.goal
    goal = None if g is None else GoalScoring(s.scoring, g.points_W, g.sim_ground_truth_W)
    return GroundTruthMonitor(s.scoring, station, s.plan.m_star, goal)


class _JointMargin:
    """The joints' least distance to the robot's hard limits over a run,
    from the measured joints (as on hardware)."""

    def __init__(self, cell: CellModel, station):
        self._lo, self._hi = cell.arms_plant.GetPositionLowerLimits(), cell.arms_plant.GetPositionUpperLimits()
        self._ports = [station.GetOutputPort(f"iiwa_{side}.position_measured") for side in SIDES]
        self.least = np.inf

    def record(self, station_context) -> None:
        q = np.concatenate([p.Eval(station_context) for p in self._ports])
        self.least = min(self.least, float(np.min(np.minimum(q - self._lo, self._hi - q))))


def _stop_detail(s: ShapingSetup, state: ServoState, stop: StopReason, station_context) -> str:
    """Why the run stopped, in words: the target plan's refusal, the FEM's
    failure, or what the robot's command gates refused or missed."""
    if s.plan.detail:
        return s.plan.detail
    if state.detail:
        return state.detail
    if stop == StopReason.FAULT and _fem_error(state):
        return _fem_error(state)
    return s.hardware.fault_detail(s.station_system, station_context) if s.hardware is not None else ""


def _fem_error(state: ServoState) -> str:
    """The FEM's last words over the run (a failed solve, a dropped
    correction), from the servo's log; '' when it never failed."""
    return next((d.fem_error for d in reversed(state.log.diagnostics) if d.fem_error), "")


def _report(scenario: Scenario, name: str, s: ShapingSetup, state: ServoState, stop: StopReason, detail: str,
            truth, least_margin: float, sim_time: float, wall: float, build_s: float,
            refits: int = 0) -> ShapingReport:
    cfg, log = scenario.controller, state.log
    stage = medians(log.diagnostics)
    goal = s.plan.goal
    true_err = truth.true_error_m if truth is not None else []
    threshold = cfg.error_threshold
    goal_keys = {}
    if goal is not None:
        goal_keys = dict(goal_kind=goal.kind, goal_source=goal.source, goal_fit_residual_m=s.plan.goal_fit_residual_m,
                         goal_refits=refits,
                         goal_distance_m=log.observed_error_m,
                         final_goal_distance_m=log.observed_error_m[-1] if log.observed_error_m else None)
        if truth is not None:  # scored against the goal itself; the fitted m* apart
            goal_keys.update(true_error_measure=truth.goal.measure, true_error_vs_fit_m=true_err)
            true_err = truth.true_goal_error_m
            if truth.goal.truth_at_nodes is None:  # a surface distance: the per-node RMS that e's threshold means
                threshold = cfg.error_threshold / np.sqrt(s.cell.model_mesh.num_nodes)
    final_true = true_err[-1] if true_err else None
    at_stop = final_true
    if truth is not None and truth.final_true_error_m is not None:  # after the hold (GroundTruthMonitor.hold_and_score)
        final_true = truth.final_goal_error_m if goal is not None else truth.final_true_error_m
    iter_wall = np.diff(log.wall_s) * 1e3 if len(log.wall_s) > 1 else []
    timing = {
        "shape": stats(log.shape_ms),  # the servo reading its shape: FEM, and with the camera, cloud and fit
        "servo": stats(log.servo_ms),
        "diffik_tick": stats(log.qp_ms),
        "iteration": stats(iter_wall),
    }
    return ShapingReport(
        scenario=name, object=scenario.object.kind, method=cfg.method, model_nodes=s.cell.model_mesh.num_nodes,
        plant_nodes=s.scoring.plant_mesh.num_nodes if s.scoring else None, hardware=s.hardware is not None,
        model_placement=s.cell.placement, success=stop == StopReason.CONVERGED,
        true_success=None if truth is None else (final_true is not None and final_true <= threshold),
        true_success_sustained=None if truth is None else truth.sustained(threshold),
        true_error_samples=None if truth is None else {"time_s": truth.time_s, "error_m": truth.sample_error_m},
        stop_reason=str(stop), stop_detail=detail, iterations=state.iteration,
        error_threshold_m=cfg.error_threshold, observed_error_threshold_m=s.observed_error_threshold,
        estimated_error_m=log.estimated_error_m, measured_at_s=log.time_s, observed_error_m=log.observed_error_m,
        observed_coverage=log.observed_coverage,
        final_observed_error_m=log.observed_error_m[-1] if log.observed_error_m else None,
        iterations_blind=int(sum(log.blind)), model_explained=log.model_explained,
        material_changed=log.material_changed, remeasured=log.remeasured, returned=log.returned, nu_estimate=log.nu_estimate, fit_residual_m=log.fit_residual_m,
        sigma_e_m=log.sigma_e_m, final_sigma_e_m=log.sigma_e_m[-1] if log.sigma_e_m else None,
        step_scale=log.step_scale, step_agreement=log.step_agreement,
        correction=scenario.vision.correction if s.correction is not None else None, reconstruction=s.reconstruction,
        model_refactorisations=s.estimator.models_built, true_error_m=true_err,
        true_rms_m=truth.true_rms_m if truth is not None else [],
        model_vs_truth_m=truth.model_vs_truth_m if truth is not None else [None] * len(log.estimated_error_m),
        final_estimated_error_m=log.estimated_error_m[-1] if log.estimated_error_m else None,
        final_true_error_m=final_true,
        final_true_rms_m=(truth.final_true_rms_m if truth.final_true_rms_m is not None else truth.true_rms_m[-1])
        if truth is not None and truth.true_rms_m else None,
        true_error_at_stop_m=at_stop, scoring_hold_s=truth.hold_s if truth is not None else None,
        max_von_mises_pa=max(log.max_von_mises_pa) if log.max_von_mises_pa else None,
        target_max_von_mises_pa=s.plan.max_von_mises_pa, von_mises_limit_pa=cfg.von_mises_limit,
        min_joint_limit_margin_rad=least_margin, explained_variance_k=log.explained_variance,
        step_fraction=log.step_fraction, discarded_initial_samples=s.discarded_samples, sim_time_s=sim_time,
        kinematic_bound_s=s.kinematic_bound_s,
        task_time_ratio=sim_time / s.kinematic_bound_s if s.kinematic_bound_s else None,
        wall_time_s=wall, build_time_s=build_s, vision=s.correction is not None, icp_fitness=log.icp_fitness,
        corrections=log.corrections, total_corrections=int(np.sum(log.corrections)),
        vision_status=[str(k) if k is not None else "none" for k in log.vision_status],
        icp_translation_m=log.icp_translation_m, icp_rotation_deg=log.icp_rotation_deg,
        iterations_without_cloud=sum(1 for k in log.vision_status if k == VisionStatus.NO_CLOUD),
        timing_ms=timing, stages_s=_stages(stage, timing["iteration"]["median"]),
        **_correction_passes(stage, s.correction is not None),
        **({"estimator_error": _fem_error(state)} if _fem_error(state) else {}), **goal_keys)


def _refits(s: ShapingSetup, root) -> int:
    """How often m* was refitted to a new material (GoalRefit's state)."""
    refit = s.subsystem("goal_refit")
    if refit is None:
        return 0
    return refit.GetMyContextFromRoot(root).get_abstract_state(0).get_value().refits


def _stages(stage: dict, iteration_ms: float | None) -> dict:
    """The paper's Table 5 stages, per iteration (medians, seconds): SIM the
    FEM solve, IMPROC the frame's processing into the cloud, CORREC the
    correction without the passes that built a new material's model (a
    refactorisation, counted apart), CTRL the rest of an iteration (servo,
    QP, the arms' motion and settling); and CAMERA, which the paper's
    table has not, reading the frame: in simulation the camera's render
    (the station renders when the controller reads the images: 40-60 ms,
    which until 2026-12-24 IMPROC counted, and no real camera costs the
    controller), on hardware the hand-over of the last frame (LCM frames
    are decoded where they arrive, a RealSense's in its own system)."""
    keys = ("fem_ms", "camera_ms", "perception_ms", "correction_ms")
    sim, camera, improc, correc = (stage.get(k) or 0.0 for k in keys)
    return {"SIM": sim / 1e3, "CAMERA": camera / 1e3, "IMPROC": improc / 1e3, "CORREC": correc / 1e3,
            "CTRL": (iteration_ms - sim - camera - improc - correc) / 1e3 if iteration_ms else None}


def _correction_passes(stage: dict, vision: bool) -> dict:
    if not vision:
        return {}
    return {"correction_passes": stage["correction_passes"], "correction_refactorisations": stage["rebuilt"],
            "correction_refactorisation_ms_median": stage["rebuilt_ms"], "correction_ms_by_kind": stage["by_kind"]}


def _save_camera_png(s: ShapingSetup, scenario: Scenario, root, path) -> None:
    """The camera's last frame with the target (red) and the estimate
    (blue) nodes drawn on it."""
    st_ctx = s.station_system.GetMyContextFromRoot(root)
    rgb = rgb_array(s.station_system.GetOutputPort(f"{scenario.camera.name}.rgb_image").Eval(st_ctx))
    est = s.estimator.GetOutputPort("tet_positions").Eval(s.estimator.GetMyContextFromRoot(root)).reshape(-1, 3)
    info, X_WC = s.cell.camera_info, s.cell.X_WC
    save_png(path, overlay(rgb, [(project_points(s.plan.m_star, X_WC, info), (230, 30, 30)),
                                 (project_points(est, X_WC, info), (30, 80, 230))]))
