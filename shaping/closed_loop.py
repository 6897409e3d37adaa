"""The closed shaping loop on the simulated station (paper Fig. 2):
measured joints -> gripper poses -> FEM shape estimate -> (camera cloud ->
ICP correction) -> PCA servo -> dual-arm QP -> joint commands. With
`vision.enabled: false` the servo reads the FEM estimate alone, as in the
paper's simulated experiments.

`build_shaping_diagram` wires it around a station (simulated, or the real
cell over LCM: `hardware`); `run_shaping` runs it until the servo stops and
returns the report. The controller knows the cell only through its
`CellModel`. Ground truth (the simulated plant's deformable state) is read
only here, through `shaping.sim_scoring`, for scoring, never by the
controller's systems; on hardware there is none.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, EventStatus
from pydrake.systems.primitives import ConstantVectorSource

from shaping.config import Scenario
from shaping.diffik import DiffIkLimits, DualArmDiffIk
from shaping.estimator import FemShapeEstimator, GripperPoses
from shaping.fem import FemError
from shaping.grasp import SIDES, UnreachableError, displaced_pose, solve_ik
from shaping.cloud_fit import FitParams
from shaping.icp import IcpCorrection, IcpParams, SurfaceSampler
from shaping.signals import IcpStatus, StopReason
from shaping.observation import ObservedShapeError, TargetView, default_threshold
from shaping.perception import CameraPerception, PerceptionParams
from shaping.images import rgb_array, save_png
from shaping.run import advance_recorded
from shaping.servo import PcaServo, ServoState, initial_window
from shaping.cell_model import CellModel, MakeCellModel
from shaping.station import MakeStation
from shaping.visualization import DeformableMeshcatVisualizer


@dataclasses.dataclass
class ShapingSetup:
    diagram: object
    cell: CellModel  # what the controller knows of the cell
    station_system: object  # the station diagram inside `diagram`
    estimator: FemShapeEstimator
    servo: PcaServo
    diffik: DualArmDiffIk
    X_target: dict
    target_mesh: np.ndarray  # (n, 3) m*, the estimator's prediction at the target poses
    target_max_von_mises_pa: float
    discarded_samples: int
    target_check: StopReason | None  # None, or why the target was refused
    perception: CameraPerception | None = None
    icp: IcpCorrection | None = None
    observed_error_threshold: float | None = None  # [m], None with the camera off
    target_detail: str = ""  # why the target was refused: which arm cannot reach it, or the FEM's failure
    reconstruction: dict | None = None  # model_mesh.from_camera: what the camera measured (shaping.camera_model)
    observed: ObservedShapeError | None = None
    kinematic_bound_s: float | None = None  # the least time the arms need for the task (shaping.kinematic_bound)
    scoring: object = None  # shaping.sim_scoring.SimScoring in simulation, None on hardware
    hardware: object = None  # shaping.hardware.HardwareLink on hardware (the LCM, the command gates)


def target_poses(cell: CellModel, scenario: Scenario) -> dict:
    t = scenario.target
    return {s: displaced_pose(cell.grasp.X_WG[s], getattr(t, s)) for s in SIDES}


def _cell_and_scoring(scenario: Scenario, station, hardware_link):
    """The controller's cell model (from the scenario in simulation, from
    the first measurements on hardware; the camera's model when
    `model_mesh.from_camera`), and the sim scoring where there is ground
    truth. Returns (cell, scoring, reconstruction report)."""
    from shaping.sim_scoring import SimScoring, has_ground_truth

    frame = None
    if hardware_link is not None:
        first = hardware_link.first
        cloud = None
        if not scenario.model_mesh.from_camera:
            from shaping.perception import PerceptionError, PerceptionParams, object_cloud

            from shaping.cell_model import camera_intrinsics
            from shaping.poses import camera_pose

            try:
                cloud, _ = object_cloud(first.rgb, first.depth, first.camera_info or camera_intrinsics(scenario.camera),
                                        camera_pose(scenario.camera), None,
                                        PerceptionParams(depth_margin=scenario.vision.depth_margin))
            except PerceptionError as e:
                from shaping.cell_model import CellModelError

                raise CellModelError(f"the first camera frame shows no object between the grippers ({e})") from e
        cell = MakeCellModel(scenario, q_measured=first.q, cloud_W=cloud, camera_info=first.camera_info)
        frame = (first.rgb, first.depth, cell.X_WG())
    else:
        cell = MakeCellModel(scenario)
    scoring = SimScoring(scenario) if has_ground_truth(station) else None
    reconstruction = None
    if scenario.model_mesh.from_camera:  # the controller's model measured on the first frame
        from shaping.camera_model import apply_to_cell, first_frame, reconstruction_report

        frame = frame or first_frame(station, cell)
        cell, rec, points_O = apply_to_cell(cell, scenario, frame)
        if scoring is not None:
            scoring = SimScoring(scenario, points_O)
        reconstruction = reconstruction_report(rec, scenario if scoring is not None else None)
    return cell, scoring, reconstruction


def build_shaping_diagram(scenario: Scenario, meshcat: Meshcat | None = None, *,
                          hardware: bool | None = None) -> ShapingSetup:
    """The closed loop around the station. `hardware` (default the
    scenario's `hardware.enabled`): the real cell over LCM; this waits for
    both arms' status and a camera frame (`hardware.connect_timeout_s`)."""
    if scenario.target is None:
        raise ValueError("this scenario has no target: add target: {left: ..., right: ...} to shape the object")
    cfg = scenario.controller
    hardware = scenario.hardware.enabled if hardware is None else hardware
    link = None
    if hardware:
        from shaping.hardware import HardwareLink

        link = HardwareLink.connect(scenario)
    station = MakeStation(scenario, meshcat, hardware=hardware, lcm=link.lcm if link else None)
    cell, scoring, reconstruction = _cell_and_scoring(scenario, station, link)
    margin = np.radians(scenario.station.ik_joint_margin_deg)
    estimator = FemShapeEstimator(cell.model_mesh, cell.grasp, scenario.estimator_material,
                                  gravity=scenario.estimator.gravity)
    X0 = cell.X_WG()

    # Target selection: the model's shape at the target gripper poses, refused
    # before anything moves if the arms cannot reach it. A target over the
    # stress limit is not refused: the servo goes toward it and stops before
    # a step that would cross the limit (the paper's Fig. 22).
    X_target = target_poses(cell, scenario)
    target_check, target_detail = None, ""
    try:
        solve_ik(cell.arms_plant, X_target, q_guess=cell.q_grasp, joint_margin=margin)
    except UnreachableError as e:
        target_check, target_detail = StopReason.TARGET_UNREACHABLE, str(e)
    if target_check:
        # The servo starts stopped and never uses a target shape; the model's
        # shape at poses the arms cannot reach is not computed.
        m_star, vm_star = cell.model_mesh.nodes.copy(), np.zeros(cell.model_mesh.num_nodes)
    else:
        try:
            m_star, vm_star = estimator.predict(X_target)
        except FemError as e:
            # refused before moving, with a stop reason and a report
            target_check = StopReason.TARGET_UNREACHABLE
            target_detail = (f"the target gripper poses give the model no equilibrium shape ({e}); "
                             "choose a target that does not buckle or crush the object")
            m_star, vm_star = cell.model_mesh.nodes.copy(), np.zeros(cell.model_mesh.num_tets)

    rng = np.random.default_rng(scenario.random_seed)
    window, discarded = initial_window(estimator.predict, X0, cfg, rng)

    builder = DiagramBuilder()
    st = builder.AddSystem(station)
    poses = builder.AddSystem(GripperPoses(cell.arms_plant))
    builder.AddSystem(estimator)
    v = scenario.vision
    mesh = cell.model_mesh
    sampler = SurfaceSampler(mesh, IcpParams().surface_spacing)
    view = None
    obs_threshold = np.inf
    if v.enabled:
        holding = np.concatenate([estimator.holding[s] for s in SIDES])
        view = TargetView(mesh, m_star, cell.X_WC, holding, *sampler.points_normals(mesh.visual_positions(m_star)),
                          image_size=(scenario.camera.width, scenario.camera.height), intrinsics=cell.camera_info)
        obs_threshold = cfg.observed_error_threshold or default_threshold(
            cfg.error_threshold, mesh.num_nodes, v.expected_depth_noise_at_1m, view.depth, view.params.neighbours)
    servo_cfg = cfg
    if hardware and v.enabled:
        # A real camera's newest frame is up to a frame period old when it
        # arrives: settling lasts at least two periods, so that the shape is
        # measured on a frame taken after the arms came to rest (the
        # simulated camera renders at the instant it is asked). Measured over
        # LCM beside a busy process: the settle of 0.03 s measured frames of
        # the object still moving, and runs ended at true e 0.027-0.041 m
        # against the in-process 0.031.
        least = 2.0 / scenario.camera.fps
        servo_cfg = dataclasses.replace(cfg, settle_time=max(cfg.settle_time, least),
                                        max_settle_time=max(cfg.max_settle_time, least))
    servo = builder.AddSystem(PcaServo(m_star, window, servo_cfg, predict=estimator.predict, stop_reason=target_check,
                                       error_in_cloud_frame=v.use_icp_transform, num_stress_values=mesh.num_tets,
                                       observe=v.enabled, observed_threshold=obs_threshold,
                                       min_coverage=v.min_coverage, max_blind=v.max_blind_iterations))
    limits = DiffIkLimits.from_plant(cell.arms_plant, cfg.joint_velocity_fraction, cfg.joint_acceleration_limit,
                                     margin)
    bound = None
    if not target_check:
        from shaping.kinematic_bound import kinematic_bound

        try:
            bound = kinematic_bound(cell.arms_plant, cell.q_grasp, X_target, limits.v_max, limits.a_max, margin)
        except UnreachableError:  # the straight path leaves the limits: the bound is not defined
            bound = None
    diffik = builder.AddSystem(DualArmDiffIk(cell.arms_plant, limits, period=cfg.diffik_period,
                                             max_speed=cfg.max_gripper_speed, q_nominal=cell.q_grasp))
    for s in SIDES:
        builder.Connect(st.GetOutputPort(f"iiwa_{s}.position_measured"), poses.GetInputPort(f"iiwa_{s}.position_measured"))
        builder.Connect(st.GetOutputPort(f"iiwa_{s}.velocity_estimated"),
                        poses.GetInputPort(f"iiwa_{s}.velocity_estimated"))
        builder.Connect(st.GetOutputPort(f"iiwa_{s}.position_measured"), diffik.GetInputPort(f"iiwa_{s}.position_measured"))
        builder.Connect(poses.GetOutputPort(f"X_WG_{s}"), estimator.GetInputPort(f"X_WG_{s}"))
        builder.Connect(poses.GetOutputPort(f"X_WG_{s}"), servo.GetInputPort(f"X_WG_{s}"))
        builder.Connect(servo.GetOutputPort(f"X_WG_goal_{s}"), diffik.GetInputPort(f"X_WG_goal_{s}"))
        builder.Connect(diffik.GetOutputPort(f"iiwa_{s}.position"), st.GetInputPort(f"iiwa_{s}.position"))
    shape_port = estimator.GetOutputPort("tet_positions")
    perception = icp = observed = None
    vm_port = estimator.GetOutputPort("von_mises_element")
    if v.enabled:
        perception = builder.AddSystem(CameraPerception(cell.camera_info, cell.X_WC,
                                                        PerceptionParams(depth_margin=v.depth_margin)))
        noise = v.expected_depth_noise_at_1m * view.depth ** 2
        icp = builder.AddSystem(IcpCorrection(
            mesh, estimator.holding, lambda X, c, x0=None: estimator.predict(X, c, x0=x0)[0],
            IcpParams(fitness_threshold=v.fitness_threshold, fitness_distance=v.fitness_distance,
                      max_corrections=v.max_corrections, method=v.icp_method, max_translation=v.max_icp_translation,
                      max_rotation_deg=v.max_icp_rotation_deg, use_transform=v.use_icp_transform,
                      correction=v.correction,
                      fit=FitParams(stations=v.fit_stations, point_noise=max(noise, 5e-4),
                                    identify_material=v.identify_material)),
            fem_for=estimator.fem_for, nu_reference=scenario.estimator_material.poissons_ratio,
            models_built=lambda: estimator.models_built,
            stress=lambda x, c: estimator.fem_for(c).stress(x)[0],
            prediction_corrected=v.correction == "least_squares", sampler=sampler))
        observed = builder.AddSystem(ObservedShapeError(view))
        builder.Connect(icp.GetOutputPort("object_cloud_W"), observed.GetInputPort("point_cloud_W"))
        builder.Connect(observed.GetOutputPort("observed_error"), servo.GetInputPort("observed_error"))
        vm_port = icp.GetOutputPort("von_mises_element")
        cam = scenario.camera.name
        builder.Connect(st.GetOutputPort(f"{cam}.rgb_image"), perception.GetInputPort("rgb_image"))
        builder.Connect(st.GetOutputPort(f"{cam}.depth_image"), perception.GetInputPort("depth_image"))
        builder.Connect(perception.GetOutputPort("point_cloud_W"), icp.GetInputPort("point_cloud_W"))
        builder.Connect(estimator.GetOutputPort("tet_positions"), icp.GetInputPort("tet_positions"))
        for s in SIDES:
            builder.Connect(poses.GetOutputPort(f"X_WG_{s}"), icp.GetInputPort(f"X_WG_{s}"))
        builder.Connect(icp.GetOutputPort("X_MC"), servo.GetInputPort("X_MC"))
        builder.Connect(icp.GetOutputPort("quality"), servo.GetInputPort("shape_quality"))
        builder.Connect(icp.GetOutputPort("memory"), servo.GetInputPort("shape_memory"))
        builder.Connect(servo.GetOutputPort("shape_memory"), icp.GetInputPort("memory"))
        if v.correction == "least_squares":
            # the estimator solves the corrected model itself (one solve an iteration, warm from the last
            # corrected shape); the fit starts from there
            builder.Connect(servo.GetOutputPort("shape_memory"), estimator.GetInputPort("correction"))
            builder.Connect(estimator.GetOutputPort("correction_applied"), icp.GetInputPort("correction_applied"))
        shape_port = icp.GetOutputPort("corrected_positions")
    builder.Connect(shape_port, servo.GetInputPort("shape"))
    builder.Connect(vm_port, servo.GetInputPort("von_mises"))
    builder.Connect(diffik.GetOutputPort("motion_status"), servo.GetInputPort("motion_status"))
    builder.Connect(st.GetOutputPort("robot.fault"), servo.GetInputPort("robot_fault"))
    builder.Connect(poses.GetOutputPort("gripper_speed"), servo.GetInputPort("gripper_speed"))
    # the FEM's Newton solve starts from the servo's last measured shape (held in the servo's state)
    builder.Connect(servo.GetOutputPort("last_shape"), estimator.GetInputPort("warm_start"))
    if meshcat is not None:
        target_vis = builder.AddSystem(DeformableMeshcatVisualizer(
            meshcat, "/shaping/target", mesh, rgba=(0.9, 0.1, 0.1, 1.0), publish_period=1.0, wireframe=True))
        src = builder.AddSystem(ConstantVectorSource(m_star.ravel()))
        builder.Connect(src.get_output_port(), target_vis.get_input_port(0))
        est_vis = builder.AddSystem(DeformableMeshcatVisualizer(
            meshcat, "/shaping/estimate", mesh, rgba=(0.1, 0.3, 0.9, 1.0), publish_period=0.2, wireframe=True))
        # the servo's last measurement: drawing it does not run the camera, ICP or FEM again
        builder.Connect(servo.GetOutputPort("last_shape"), est_vis.get_input_port(0))
    diagram = builder.Build()
    return ShapingSetup(diagram, cell, st, estimator, servo, diffik, X_target, m_star, float(vm_star.max()),
                        discarded, target_check, perception, icp, obs_threshold if v.enabled else None, target_detail,
                        reconstruction, observed, bound, scoring, link)


def _stats(values) -> dict:
    a = np.asarray([v for v in values if np.isfinite(v)], float)
    if a.size == 0:
        return {"median": None, "p95": None, "n": 0}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "n": int(a.size)}


def project_points(points_W: np.ndarray, X_WC, info) -> np.ndarray:
    """Pixel coordinates (k, 2) of world points seen by a pinhole camera
    (Drake camera frame: z forward, x right, y down); NaN behind it."""
    X_CW = X_WC.inverse()
    p = points_W @ X_CW.rotation().matrix().T + X_CW.translation()
    with np.errstate(divide="ignore", invalid="ignore"):
        u = info.focal_x() * p[:, 0] / p[:, 2] + info.center_x()
        v = info.focal_y() * p[:, 1] / p[:, 2] + info.center_y()
    uv = np.column_stack([u, v])
    uv[p[:, 2] <= 0] = np.nan
    return uv


def overlay(rgb: np.ndarray, layers) -> np.ndarray:
    """Draws point layers [(uv (k, 2), (r, g, b))] on a copy of an RGB image."""
    import cv2

    out = np.ascontiguousarray(rgb.copy())
    for uv, color in layers:
        for u, v in uv[np.isfinite(uv).all(axis=1)]:
            cv2.circle(out, (int(round(u)), int(round(v))), 1, tuple(int(c) for c in color), -1)
    return out


def progress_line(log, i: int, true_error: float | None, sim_time: float) -> str:
    """One iteration of a run as a line of text."""
    parts = [f"iteration {i:3d}", f"e {log.estimated_error_m[i]:.4f} m"]
    if i < len(log.observed_error_m) and log.observed_error_m[i] is not None and np.isfinite(log.observed_error_m[i]):
        parts.append(f"observed {1e3 * log.observed_error_m[i]:.2f} mm")
    if i < len(log.icp_fitness) and np.isfinite(log.icp_fitness[i]):
        parts.append(f"fitness {log.icp_fitness[i]:.2f}")
    if i < len(log.corrections):
        parts.append(f"corrections {int(log.corrections[i])}")
    if true_error is not None:
        parts.append(f"(sim truth e {true_error:.4f} m)")
    parts.append(f"t {sim_time:.1f} s")
    return "  ".join(parts)


def save_plots(report: dict, path) -> str:
    """The errors per iteration (estimated, observed, true) and the stage
    timings of a run, as one PNG; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4))
    est = report["estimated_error_m"]
    ax.plot(range(len(est)), est, "o-", label="estimated e (model, eq. 28)")
    if report.get("true_error_m"):
        ax.plot(range(len(report["true_error_m"])), report["true_error_m"], "s--", label="true e (sim ground truth)")
    ax.axhline(report["error_threshold_m"], color="k", lw=0.8, ls=":", label="threshold")
    obs = [np.nan if v is None else v for v in report.get("observed_error_m") or []]
    if obs and np.isfinite(obs).any():
        ax2 = ax.twinx()
        ax2.plot(range(len(obs)), 1e3 * np.asarray(obs, float), "^-", color="tab:green", label="observed (camera)")
        ax2.set_ylabel("observed error [mm]", color="tab:green")
    ax.set_xlabel("iteration")
    ax.set_ylabel("shape error [m]")
    ax.set_title(f"{report['scenario'] or report['object']}: {report['stop_reason']}")
    handles = ax.get_legend_handles_labels()
    if obs and np.isfinite(obs).any():
        h2 = ax2.get_legend_handles_labels()
        handles = (handles[0] + h2[0], handles[1] + h2[1])
    ax.legend(*handles, loc="upper right", fontsize=8)
    stages = {k: (v or 0.0) * 1e3 for k, v in report["stages_s"].items()}
    bx.bar(list(stages), list(stages.values()), color=["tab:blue", "tab:orange", "tab:green", "tab:gray"])
    bx.set_ylabel("median per iteration [ms]")
    bx.set_title("stages (SIM: FEM, IMPROC: cloud, CORREC: fit, CTRL: rest)")
    fig.tight_layout()
    from pathlib import Path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return str(path)


def frame_meshcat_view(meshcat: Meshcat, scenario: Scenario) -> None:
    """Points Meshcat's camera at the object, from the front and above,
    close enough that the object, both grippers, the target and the
    estimate fill the view."""
    centre = np.asarray(scenario.object.position, float)
    meshcat.SetCameraPose(centre + np.array([0.5, -0.3, 0.28]), centre)


def run_shaping(scenario: Scenario, scenario_name: str = "", meshcat: Meshcat | None = None,
                max_sim_time: float | None = None, realtime_rate: float = 0.0,
                setup: ShapingSetup | None = None, camera_png=None, progress: bool = False) -> dict:
    """Simulates the closed loop until the servo stops (or max_sim_time);
    returns the report (JSON-able). `progress` prints one line per
    iteration (iteration, e, observed error, ICP fitness, corrections, the
    true error in simulation)."""
    t_build = time.perf_counter()
    s = setup or build_shaping_diagram(scenario, meshcat)
    build_s = time.perf_counter() - t_build
    cfg = scenario.controller
    if max_sim_time is None:  # generous: every iteration may use its whole motion timeout
        max_sim_time = (cfg.max_iterations + 1) * (cfg.motion_timeout + cfg.max_settle_time + 2 * cfg.diffik_period)
    simulator = Simulator(s.diagram)
    # on hardware the controller's clock is the robot's (HardwareLink.advance paces it)
    simulator.set_target_realtime_rate(0.0 if s.hardware is not None else realtime_rate)
    root = simulator.get_mutable_context()
    servo_ctx = s.servo.GetMyContextFromRoot(root)
    st_ctx = s.station_system.GetMyContextFromRoot(root)
    m_star = s.target_mesh.ravel()
    true_err, true_rms, model_err = [], [], []
    # the joints' distance to the robot's hard limits, from the measured joints (as on hardware)
    q_lo, q_hi = s.cell.arms_plant.GetPositionLowerLimits(), s.cell.arms_plant.GetPositionUpperLimits()
    q_ports = [s.station_system.GetOutputPort(f"iiwa_{side}.position_measured") for side in SIDES]
    gt_port = s.station_system.GetOutputPort("object.sim_ground_truth_positions") if s.scoring else None
    margin = [np.inf]

    def monitor(context):
        q = np.concatenate([p.Eval(st_ctx) for p in q_ports])
        margin[0] = min(margin[0], float(np.min(np.minimum(q - q_lo, q_hi - q))))
        state: ServoState = s.servo.GetOutputPort("servo_state").Eval(servo_ctx)
        while len(model_err) < len(state.log.estimated_error_m):  # a new measurement
            truth = None
            if gt_port is not None:  # simulation: score it on ground truth
                gt = gt_port.Eval(st_ctx)
                e, rms = s.scoring.true_error(gt, m_star)
                true_err.append(e)
                true_rms.append(rms)
                # how far the controller's (corrected) model is from the object: what the correction is for
                truth = s.scoring.truth_at_model_nodes(gt).ravel()
                model_err.append(float(np.linalg.norm(truth - state.window.M[:, -1])))
            else:
                model_err.append(None)
            if progress:
                i = len(model_err) - 1
                print(progress_line(state.log, i, true_err[i] if truth is not None else None, context.get_time()),
                      flush=True)
        if state.phase == "stopped":
            return EventStatus.ReachedTermination(s.servo, str(state.stop_reason))
        return EventStatus.DidNothing()

    simulator.set_monitor(monitor)
    interrupted = False
    t_run = time.perf_counter()
    try:
        simulator.Initialize()
        advance = None
        if s.hardware is not None:
            advance = lambda sim, t: s.hardware.advance(sim, s.station_system, t)  # noqa: E731
        wall = advance_recorded(simulator, meshcat, max_sim_time, advance)
    except KeyboardInterrupt:
        # Ctrl-C: the run stops where it is, the arms hold (on hardware the
        # gates publish the last command again, then nothing) and the report
        # of what ran is kept
        interrupted, wall = True, time.perf_counter() - t_run
    if s.hardware is not None:
        s.hardware.hold(s.station_system, st_ctx)
    state: ServoState = s.servo.GetOutputPort("servo_state").Eval(servo_ctx)
    log = state.log
    stop = StopReason.INTERRUPTED if interrupted else (state.stop_reason or StopReason.SIM_TIME_LIMIT)
    final_true = true_err[-1] if true_err else None
    iter_wall = np.diff(log.wall_s) * 1e3 if len(log.wall_s) > 1 else []
    report = {
        "scenario": scenario_name,
        "object": scenario.object.kind,
        "model_nodes": s.cell.model_mesh.num_nodes,
        "plant_nodes": s.scoring.plant_mesh.num_nodes if s.scoring else None,
        "hardware": s.hardware is not None,
        "model_placement": s.cell.placement,
        # success is a claim about the object: the model AND the camera say it is there
        "success": stop == StopReason.CONVERGED,
        # simulation only, for comparison: the plant's ground truth meets the threshold
        "true_success": final_true is not None and final_true <= cfg.error_threshold,
        "stop_reason": str(stop),
        "stop_detail": s.target_detail or (s.estimator.last_error if stop == StopReason.FAULT else "") or (
            s.hardware.fault_detail(s.station_system) if s.hardware is not None else ""),
        "iterations": state.iteration,
        "error_threshold_m": cfg.error_threshold,
        "observed_error_threshold_m": s.observed_error_threshold,
        "estimated_error_m": log.estimated_error_m,
        "measured_at_s": log.time_s,  # sim time of each iteration's measurement
        "observed_error_m": log.observed_error_m,
        "observed_coverage": log.observed_coverage,
        "final_observed_error_m": log.observed_error_m[-1] if log.observed_error_m else None,
        "iterations_blind": int(sum(log.blind)),
        "model_explained": log.model_explained,
        # the fit switched the model's Poisson ratio at this iteration (no convergence on such an iteration)
        "material_changed": log.material_changed,
        "nu_estimate": log.nu_estimate,
        "fit_residual_m": log.fit_residual_m,
        "correction": scenario.vision.correction if s.icp is not None else None,
        "reconstruction": s.reconstruction,
        # the model re-built with an identified material (a new factorisation each): rare, and not in CORREC's median
        "model_refactorisations": s.estimator.models_built,
        "true_error_m": true_err,
        "true_rms_m": true_rms,
        "model_vs_truth_m": model_err,
        "final_estimated_error_m": log.estimated_error_m[-1] if log.estimated_error_m else None,
        "final_true_error_m": final_true,
        "final_true_rms_m": true_rms[-1] if true_rms else None,
        "max_von_mises_pa": max(log.max_von_mises_pa) if log.max_von_mises_pa else None,
        "target_max_von_mises_pa": s.target_max_von_mises_pa,
        "von_mises_limit_pa": cfg.von_mises_limit,
        "min_joint_limit_margin_rad": margin[0],
        "explained_variance_k": log.explained_variance,
        "step_fraction": log.step_fraction,
        "discarded_initial_samples": s.discarded_samples,
        "sim_time_s": float(root.get_time()),
        # the least time the arms could take (straight to the target poses at the QP's joint limits, Toppra)
        "kinematic_bound_s": s.kinematic_bound_s,
        "task_time_ratio": float(root.get_time()) / s.kinematic_bound_s if s.kinematic_bound_s else None,
        "wall_time_s": wall,
        "build_time_s": build_s,
        "vision": s.icp is not None,
        "icp_fitness": log.icp_fitness,
        "corrections": log.corrections,
        "total_corrections": int(np.sum(log.corrections)),
        "vision_status": [str(k) if k is not None else "none" for k in log.vision_status],
        "icp_translation_m": log.icp_translation_m,
        "icp_rotation_deg": log.icp_rotation_deg,
        "iterations_without_cloud": sum(1 for k in log.vision_status if k == IcpStatus.NO_CLOUD),
        "timing_ms": {
            "shape": _stats(log.shape_ms),  # the servo reading its shape: FEM, and with the camera, cloud and ICP
            "servo": _stats(log.servo_ms),
            "diffik_tick": _stats(1e3 * np.asarray(s.diffik.solve_times_s)),
            "iteration": _stats(iter_wall),
        },
    }
    # The paper's Table 5 stages, per iteration (medians, seconds): SIM the FEM
    # solve, IMPROC the cloud (render included), CORREC ICP and corrections,
    # CTRL the rest of an iteration (servo, QP, the arms' motion and settling).
    sim = _stats(s.estimator.solve_ms)["median"] or 0.0
    improc = _stats(s.perception.process_ms)["median"] if s.perception else 0.0
    # CORREC without the passes that built a new material's model (a refactorisation: counted apart)
    plain = [t for t, r in zip(s.icp.correct_ms, s.icp.correct_refactorised) if not r] if s.icp else []
    correc = _stats(plain)["median"] if s.icp else 0.0
    it = report["timing_ms"]["iteration"]["median"]
    report["stages_s"] = {"SIM": sim / 1e3, "IMPROC": (improc or 0.0) / 1e3, "CORREC": (correc or 0.0) / 1e3,
                          "CTRL": (it - sim - (improc or 0.0) - (correc or 0.0)) / 1e3 if it else None}
    if s.icp:  # the passes that built a new material's model, apart (their median cost too)
        rebuilt = [t for t, r in zip(s.icp.correct_ms, s.icp.correct_refactorised) if r]
        report["correction_passes"] = len(s.icp.correct_ms)
        report["correction_refactorisations"] = len(rebuilt)
        report["correction_refactorisation_ms_median"] = _stats(rebuilt)["median"] if rebuilt else None
    if s.estimator.last_error:
        report["estimator_error"] = s.estimator.last_error
    if camera_png is not None:
        rgb = rgb_array(s.station_system.GetOutputPort(f"{scenario.camera.name}.rgb_image").Eval(st_ctx))
        est = s.estimator.GetOutputPort("tet_positions").Eval(s.estimator.GetMyContextFromRoot(root)).reshape(-1, 3)
        info, X_WC = s.cell.camera_info, s.cell.X_WC
        save_png(camera_png, overlay(rgb, [(project_points(s.target_mesh, X_WC, info), (230, 30, 30)),
                                           (project_points(est, X_WC, info), (30, 80, 230))]))
        report["camera_png"] = str(camera_png)
    return report
