"""The controller as one Diagram whose ports mirror the station's (paper
Fig. 2): measured joints -> gripper poses -> FEM shape estimate -> (camera
cloud -> correction -> observed error) -> servo -> dual-arm QP -> joint
commands.

.. pydrake_system::

    name: controller
    input_ports:
    - iiwa_left.position_measured
    - iiwa_left.velocity_estimated
    - iiwa_right.position_measured
    - iiwa_right.velocity_estimated
    - iiwa_left.position_published (optional)
    - iiwa_right.position_published (optional)
    - robot.fault
    - camera.rgb_image (with the camera on)
    - camera.depth_image (with the camera on)
    output_ports:
    - iiwa_left.position
    - iiwa_right.position
    - servo_state
    - last_shape

The input names are the station's output names and the outputs are its
inputs, so the shaping diagram connects the two by name, and the same
controller runs against the simulated cell and the real one. It reads
nothing else of the cell: what it knows is the `CellModel` and the
`TargetPlan`. Its subsystems are named (`gripper_poses`, `estimator`,
`perception`, `correction`, `observed_error`, `servo`, `diffik`,
`diagnostics`, and for a goal shape `goal_refit`) so that a runner or a benchmark finds them with
`GetSubsystemByName`. What each stage took is logged by the servo with
each measurement (`shaping.controller.diagnostics`), not kept on the
systems.
With `vision.enabled: false` the servo reads the FEM estimate alone, as in
the paper's simulated experiments.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder

from shaping.cell.config import Scenario
from shaping.cell.model import CellModel
from shaping.cell.poses import SIDES
from shaping.cell.registration import SurfaceSampler
from shaping.controller.baselines import MakeServo
from shaping.controller.cloud_fit import FitParams
from shaping.controller.correction import CloudCorrection, CorrectionParams
from shaping.controller.diagnostics import StageDiagnostics
from shaping.controller.diffik import DiffIkLimits, DualArmDiffIk
from shaping.controller.estimator import FemShapeEstimator, GripperPoses
from shaping.controller.observation import GoalView, ObservedShapeError, TargetView, default_threshold
from shaping.controller.perception import CameraPerception, PerceptionParams
from shaping.controller.servo import DataWindow
from shaping.controller.target import GoalRefit, TargetPlan, step_obstacle_refusal

# the inputs a station may not have: a station over LCM says what it sent (its command gates hold each
# step to the robot's clock); the simulated one sends the command itself
OPTIONAL_INPUTS = frozenset(f"iiwa_{s}.position_published" for s in SIDES)


def MakeEstimator(scenario: Scenario, cell: CellModel) -> FemShapeEstimator:
    """The controller's FEM of the object (its material is the scenario's
    `estimator_material`, never the simulated plant's)."""
    return FemShapeEstimator(cell.model_mesh, cell.grasp, scenario.estimator_material,
                             gravity=scenario.estimator.gravity)


def target_view(scenario: Scenario, cell: CellModel, estimator: FemShapeEstimator, plan: TargetPlan,
                sampler: SurfaceSampler) -> tuple[TargetView, float]:
    """What the camera should see of m* and the observed error's threshold."""
    mesh, cfg, v = cell.model_mesh, scenario.controller, scenario.vision
    holding = np.concatenate([estimator.holding[s] for s in SIDES])
    view = TargetView(mesh, plan.m_star, cell.X_WC, holding, *sampler.points_normals(mesh.visual_positions(plan.m_star)),
                      image_size=(scenario.camera.width, scenario.camera.height), intrinsics=cell.camera_info)
    threshold = cfg.observed_error_threshold or default_threshold(
        cfg.error_threshold, mesh.num_nodes, v.expected_depth_noise_at_1m, view.depth, view.params.neighbours)
    return view, threshold


def goal_view(scenario: Scenario, cell: CellModel, plan: TargetPlan) -> tuple[GoalView, float]:
    """What the camera should see of a goal shape (its points under the
    jaws at the target poses left out) and the observed error's threshold:
    the same rule as for m* (`default_threshold`), at the goal's depth."""
    cfg, v = scenario.controller, scenario.vision
    view = GoalView(plan.goal.points_W, cell.X_WC,
                    lambda pts: np.logical_or.reduce([cell.grasp.box[s].contains(plan.X_WG[s], pts) for s in SIDES]))
    threshold = cfg.observed_error_threshold or default_threshold(
        cfg.error_threshold, cell.model_mesh.num_nodes, v.expected_depth_noise_at_1m, view.depth,
        view.params.neighbours)
    return view, threshold


def servo_config(scenario: Scenario, hardware: bool):
    """The servo's settings. A real camera's newest frame is up to a frame
    period old when it arrives: on hardware settling lasts at least two
    periods, so the shape is measured on a frame taken after the arms came
    to rest (the simulated camera renders at the instant it is asked).
    Measured over LCM beside a busy process: a settle of 0.03 s measured
    frames of the object still moving, and runs ended at true e
    0.027-0.041 m against the in-process 0.031."""
    cfg = scenario.controller
    if not (hardware and scenario.vision.enabled):
        return cfg
    least = 2.0 / scenario.camera.fps
    return dataclasses.replace(cfg, settle_time=max(cfg.settle_time, least),
                               max_settle_time=max(cfg.max_settle_time, least))


def MakeController(scenario: Scenario, cell: CellModel, plan: TargetPlan, estimator: FemShapeEstimator,
                   window: DataWindow, *, hardware: bool = False) -> Diagram:
    """The controller diagram (module doc) for a planned target, from the
    initial data window (`servo.initial_window`)."""
    builder = DiagramBuilder()
    v, cfg, mesh = scenario.vision, scenario.controller, cell.model_mesh
    sampler = SurfaceSampler(mesh, CorrectionParams().surface_spacing)
    view, obs_threshold = None, np.inf
    if v.enabled:  # the camera judges the goal itself when there is one, else m*
        view, obs_threshold = (goal_view(scenario, cell, plan) if plan.goal is not None
                               else target_view(scenario, cell, estimator, plan, sampler))
    estimator = builder.AddNamedSystem("estimator", estimator)
    poses = builder.AddNamedSystem("gripper_poses", GripperPoses(cell.arms_plant))
    servo = builder.AddNamedSystem("servo", MakeServo(
        cfg.method, plan.m_star, window, servo_config(scenario, hardware), predict=estimator.predict,
        stop_reason=plan.refused, error_in_cloud_frame=v.use_icp_transform, num_stress_values=mesh.num_tets,
        observe=v.enabled, observed_threshold=obs_threshold, min_coverage=v.min_coverage,
        max_blind=v.max_blind_iterations, sensitivity=estimator.pose_sensitivities, target_poses=plan.X_WG,
        obstacle_check=None if cell.obstacles is None else functools.partial(
            step_obstacle_refusal, cell.obstacles, cfg.obstacle_clearance, estimator.predict)))
    margin = np.radians(scenario.station.ik_joint_margin_deg)
    limits = DiffIkLimits.from_plant(cell.arms_plant, cfg.joint_velocity_fraction, cfg.joint_acceleration_limit,
                                     margin)
    diffik = builder.AddNamedSystem("diffik", DualArmDiffIk(
        cell.arms_plant, limits, period=cfg.diffik_period, max_speed=cfg.max_gripper_speed, q_nominal=cell.q_grasp,
        obstacles=cell.obstacles, clearance=cfg.obstacle_clearance))
    _ConnectArms(builder, poses, estimator, servo, diffik)
    diagnostics = builder.AddNamedSystem("diagnostics", StageDiagnostics())
    builder.Connect(estimator.GetOutputPort("solution"), diagnostics.GetInputPort("fem_solution"))
    builder.Connect(diagnostics.GetOutputPort("diagnostics"), servo.GetInputPort("diagnostics"))
    builder.Connect(diffik.GetOutputPort("solve_ms"), servo.GetInputPort("qp_solve_ms"))
    shape_port, vm_port = estimator.GetOutputPort("tet_positions"), estimator.GetOutputPort("von_mises_element")
    if v.enabled:
        correction = _AddVision(builder, scenario, cell, estimator, poses, servo, sampler, view)
        shape_port, vm_port = correction.GetOutputPort("corrected_positions"), correction.GetOutputPort(
            "von_mises_element")
        builder.Connect(builder.GetSubsystemByName("perception").GetOutputPort("frame"),
                        diagnostics.GetInputPort("perceived_frame"))
        builder.Connect(correction.GetOutputPort("result"), diagnostics.GetInputPort("correction_result"))
        if plan.goal is not None and v.correction == "least_squares" and v.identify_material:
            # m* follows what the camera teaches the model of the material: the goal refitted on a change
            refit = builder.AddNamedSystem("goal_refit", GoalRefit(cell, plan, estimator.predict, cfg.diffik_period))
            builder.Connect(servo.GetOutputPort("shape_memory"), refit.GetInputPort("shape_memory"))
            builder.Connect(refit.GetOutputPort("target_shape"), servo.GetInputPort("target_shape"))
    builder.Connect(shape_port, servo.GetInputPort("shape"))
    builder.Connect(vm_port, servo.GetInputPort("von_mises"))
    builder.Connect(diffik.GetOutputPort("motion_status"), servo.GetInputPort("motion_status"))
    builder.Connect(poses.GetOutputPort("gripper_speed"), servo.GetInputPort("gripper_speed"))
    # the FEM's Newton solve starts from the servo's last measured shape (held in the servo's state)
    builder.Connect(servo.GetOutputPort("last_shape"), estimator.GetInputPort("warm_start"))
    builder.ExportInput(servo.GetInputPort("robot_fault"), "robot.fault")
    builder.ExportOutput(servo.GetOutputPort("servo_state"), "servo_state")
    builder.ExportOutput(servo.GetOutputPort("last_shape"), "last_shape")
    diagram = builder.Build()
    diagram.set_name("controller")
    return diagram


def _ConnectArms(builder: DiagramBuilder, poses, estimator, servo, diffik) -> None:
    """Measured joints in, gripper poses to the estimator and the servo,
    the servo's goals to the QP, the QP's joint commands out."""
    for s in SIDES:
        q, v = f"iiwa_{s}.position_measured", f"iiwa_{s}.velocity_estimated"
        builder.ExportInput(poses.GetInputPort(q), q)
        builder.ConnectInput(q, diffik.GetInputPort(q))
        sent = f"iiwa_{s}.position_published"
        builder.ExportInput(diffik.GetInputPort(sent), sent)
        builder.ExportInput(poses.GetInputPort(v), v)
        builder.Connect(poses.GetOutputPort(f"X_WG_{s}"), estimator.GetInputPort(f"X_WG_{s}"))
        builder.Connect(poses.GetOutputPort(f"X_WG_{s}"), servo.GetInputPort(f"X_WG_{s}"))
        builder.Connect(servo.GetOutputPort(f"X_WG_goal_{s}"), diffik.GetInputPort(f"X_WG_goal_{s}"))
        builder.ExportOutput(diffik.GetOutputPort(f"iiwa_{s}.position"), f"iiwa_{s}.position")


def _AddVision(builder: DiagramBuilder, scenario: Scenario, cell: CellModel, estimator, poses, servo,
               sampler: SurfaceSampler, view: TargetView):
    """The camera's part: RGB-D -> object cloud -> correction of the model
    (least squares through the FEM, or the paper's slices) -> the observed
    error against the target's visible surface. Returns the correction."""
    v, mesh = scenario.vision, cell.model_mesh
    perception = builder.AddNamedSystem("perception", CameraPerception(
        cell.camera_info, cell.X_WC, PerceptionParams(depth_margin=v.depth_margin)))
    noise = v.expected_depth_noise_at_1m * view.depth ** 2
    correction = builder.AddNamedSystem("correction", CloudCorrection(
        mesh, estimator.holding, lambda X, c, x0=None: estimator.predict(X, c, x0=x0)[0],
        CorrectionParams(fitness_threshold=v.fitness_threshold, fitness_distance=v.fitness_distance,
                  max_corrections=v.max_corrections, method=v.icp_method, max_translation=v.max_icp_translation,
                  max_rotation_deg=v.max_icp_rotation_deg, use_transform=v.use_icp_transform, correction=v.correction,
                  fit=FitParams(stations=v.fit_stations, point_noise=max(noise, 5e-4),
                                identify_material=v.identify_material)),
        fem_for=estimator.fem_for, nu_reference=scenario.estimator_material.poissons_ratio,
        models_built=lambda: estimator.models_built, stress=lambda x, c: estimator.fem_for(c).stress(x)[0],
        prediction_corrected=v.correction == "least_squares", sampler=sampler))
    observed = builder.AddNamedSystem("observed_error", ObservedShapeError(view))
    cam = scenario.camera.name
    builder.ExportInput(perception.GetInputPort("rgb_image"), f"{cam}.rgb_image")
    builder.ExportInput(perception.GetInputPort("depth_image"), f"{cam}.depth_image")
    builder.Connect(perception.GetOutputPort("point_cloud_W"), correction.GetInputPort("point_cloud_W"))
    builder.Connect(correction.GetOutputPort("object_cloud_W"), observed.GetInputPort("point_cloud_W"))
    builder.Connect(correction.GetOutputPort("object_cloud_neighbourhood"), observed.GetInputPort("cloud_neighbourhood"))
    builder.Connect(observed.GetOutputPort("observed_error"), servo.GetInputPort("observed_error"))
    builder.Connect(estimator.GetOutputPort("tet_positions"), correction.GetInputPort("tet_positions"))
    for s in SIDES:
        builder.Connect(poses.GetOutputPort(f"X_WG_{s}"), correction.GetInputPort(f"X_WG_{s}"))
    builder.Connect(correction.GetOutputPort("icp"), servo.GetInputPort("icp"))
    builder.Connect(correction.GetOutputPort("quality"), servo.GetInputPort("shape_quality"))
    builder.Connect(correction.GetOutputPort("model_sigma"), servo.GetInputPort("model_sigma"))
    builder.Connect(correction.GetOutputPort("memory"), servo.GetInputPort("shape_memory"))
    builder.Connect(servo.GetOutputPort("shape_memory"), correction.GetInputPort("memory"))
    if v.correction == "least_squares":
        # the estimator solves the corrected model itself (one solve an iteration, warm from the last
        # corrected shape); the fit starts from there
        builder.Connect(servo.GetOutputPort("shape_memory"), estimator.GetInputPort("correction"))
        builder.Connect(estimator.GetOutputPort("correction_applied"), correction.GetInputPort("correction_applied"))
    return correction
