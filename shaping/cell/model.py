"""What the controller knows of the cell: the `CellModel`.

The controller's systems read the cell only through this: the arms'
kinematic plant, the grasp (both grasp frames and holding boxes), the
joint positions at the grasp, the model mesh at rest in the world frame,
and the camera's intrinsics and extrinsics. Nothing in it comes from a
simulator, so the same controller drives the simulated station and a real
one (`MakeStation(..., hardware=True)`).

- `MakeCellModel(scenario)`: from the scenario alone, as planned: the
  object grasped at `object.position` / `rpy_deg`, the arms at the IK
  solution of that grasp, the model mesh off the object by `model_offset`
  (the paper's misaligned model, for tests of the correction).
- `MakeCellModel(scenario, q_measured=q, cloud_W=c)`: on hardware, from
  the first measurements: the grasp frames by forward kinematics of the
  measured joints, the model mesh carried rigidly with the left gripper
  from its planned place, then moved onto the first cloud by ICP (bounded
  like the loop's ICP: a held object is where the grippers are, to within
  a few cm).

Intrinsics follow OpenCV's convention: pixel (u, v) has its centre at
(u, v). The scenario's `camera.cx` / `cy` default to the image centre,
((w - 1) / 2, (h - 1) / 2).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.sensors import CameraInfo

from shaping.cell.config import CameraSettings, Scenario
from shaping.cell.grasp import Grasp, GraspPlan, compute_grasp, forward_kinematics, make_arms_plant, object_pose, plan_grasp
from shaping.cell.mesh import ObjectMesh
from shaping.cell.registration import SURFACE_SPACING, AlignParams, SurfaceSampler, robust_align
from shaping.cell.objects import scenario_mesh
from shaping.cell.obstacles import Obstacles, cell_obstacles
from shaping.cell.poses import camera_pose


class CellModelError(ValueError):
    """The first measurements do not fit the scenario's cell (no cloud of
    the object, an ICP that would move the model too far)."""


@dataclasses.dataclass(frozen=True)
class CellModel:
    arms_plant: MultibodyPlant  # kinematics only: arms, grippers, table
    grasp: Grasp  # grasp frames at the start (world) and holding boxes
    q_grasp: np.ndarray  # (14,) joint positions at the start, left then right
    model_mesh: ObjectMesh  # the controller's model, world frame, at rest
    camera_info: CameraInfo  # intrinsics, OpenCV convention
    X_WC: RigidTransform  # the camera's pose (calibrated)
    camera_name: str = "camera"
    placement: dict = dataclasses.field(default_factory=dict)  # how the model was placed (report)
    obstacles: Obstacles | None = None  # the cell's fixed obstacles (the table): targets keep clear of them

    def X_WG(self) -> dict:
        """The grasp frames at the start, from the kinematics."""
        return forward_kinematics(self.arms_plant, self.arms_plant.CreateDefaultContext(), self.q_grasp)


def camera_intrinsics(c: CameraSettings) -> CameraInfo:
    """The camera's intrinsics (OpenCV convention)."""
    cx = (c.width - 1) / 2.0 if c.cx is None else c.cx
    cy = (c.height - 1) / 2.0 if c.cy is None else c.cy
    return CameraInfo(c.width, c.height, c.fx, c.fy, cx, cy)


def _offset(scenario: Scenario, X_WO: RigidTransform) -> tuple[np.ndarray, np.ndarray]:
    """(R, p) taking the object at X_WO to where the model believes it:
    `model_offset` rotates about the object's centre, then translates."""
    off = scenario.model_offset
    R = RollPitchYaw(np.radians(off.rpy_deg)).ToRotationMatrix().matrix()
    c = X_WO.translation()
    return R, c - R @ c + np.asarray(off.translation, float)


def MakeCellModel(scenario: Scenario, *, grasp_plan: GraspPlan | None = None, q_measured: np.ndarray | None = None,
                  cloud_W: np.ndarray | None = None, camera_info: CameraInfo | None = None) -> CellModel:
    """The controller's cell (module doc): from the scenario, or on hardware
    from the measured joints (and the first cloud of the object);
    `camera_info`: the device's own intrinsics (a RealSense's), else the
    scenario's. In simulation the grasp is `grasp_plan`, the run's (default:
    planned from the scenario)."""
    arms_plant = make_arms_plant(scenario.station.directives_file)
    mesh_O = scenario_mesh(scenario.object, scenario.model_mesh)
    info, X_WC = camera_info or camera_intrinsics(scenario.camera), camera_pose(scenario.camera)
    if q_measured is None:
        plan = grasp_plan or plan_grasp(scenario, arms_plant)
        X = plan.X_WO
        R0, p0 = X.rotation().matrix(), X.translation()
        mesh_W = mesh_O.transformed(R0, p0)
        R, p = _offset(scenario, X)
        return CellModel(arms_plant, plan.grasp, plan.q_grasp, mesh_W.transformed(R, p), info, X_WC,
                         scenario.camera.name, {"source": "scenario"}, cell_obstacles(scenario.station.directives_file))
    q = np.asarray(q_measured, float).ravel()
    if q.shape != (14,) or not np.isfinite(q).all():
        raise CellModelError(f"the measured joints must be 14 finite numbers (left then right), got {q}")
    X_WO_plan = object_pose(scenario.object.position, scenario.object.rpy_deg)
    planned = compute_grasp(mesh_O, X_WO_plan, scenario.grasp)
    X_WG = forward_kinematics(arms_plant, arms_plant.CreateDefaultContext(), q)
    # the object sits in the left gripper as planned
    X_WO = X_WG["left"] @ planned.X_WG["left"].inverse() @ X_WO_plan
    mesh_W = mesh_O.transformed(X_WO.rotation().matrix(), X_WO.translation())
    placement = {"source": "measured_joints",
                 "grasp_distance_m": float(np.linalg.norm(X_WG["left"].translation() - X_WG["right"].translation())),
                 "planned_grasp_distance_m": float(np.linalg.norm(
                     planned.X_WG["left"].translation() - planned.X_WG["right"].translation()))}
    if cloud_W is not None:
        mesh_W, icp = align_to_cloud(mesh_W, cloud_W, scenario.vision.max_icp_translation,
                                     np.radians(scenario.vision.max_icp_rotation_deg),
                                     min_fitness=scenario.vision.min_placement_fitness)
        placement.update(icp)
    return CellModel(arms_plant, Grasp(X_WG=X_WG, box=planned.box), q, mesh_W, info, X_WC, scenario.camera.name,
                     placement, cell_obstacles(scenario.station.directives_file))


def align_to_cloud(mesh_W: ObjectMesh, cloud_W: np.ndarray, max_translation: float,
                   max_rotation: float, min_translation: float = 0.002,
                   min_rotation: float = np.radians(1.0), min_fitness: float = 0.0) -> tuple[ObjectMesh, dict]:
    """The rest mesh moved rigidly onto a cloud of the object by
    point-to-plane ICP (Open3D, through `shaping.cell.registration`); a motion beyond the
    bounds is refused with the reason (the cloud is not of this object, or
    the object is not held as the scenario says). A motion under
    `min_translation` and `min_rotation` is not applied: on an object held
    exactly where planned (simulation) one D435-like frame's noise and
    partial view move it 0.35 mm and 0.03 deg, which over 579 nodes is
    0.008 m of e, and the loop's own correction (holding offsets) takes
    care of a few mm. A fit of under `min_fitness` (the fraction of the
    cloud near the placed model) refuses the placement: the camera does not
    confirm an object there."""
    cloud = np.asarray(cloud_W, float).reshape(-1, 3)
    cloud = cloud[np.isfinite(cloud).all(axis=1)]
    if len(cloud) < 50:
        raise CellModelError(f"the first camera frame gives {len(cloud)} points of the object (at least 50 are "
                             f"needed to place the model): is the object in view, between the grippers?")
    p = AlignParams(max_translation=max_translation, max_rotation_deg=np.degrees(max_rotation))
    sampler = SurfaceSampler(mesh_W, SURFACE_SPACING)
    pts, normals = sampler.points_normals(mesh_W.visual_positions(mesh_W.nodes))
    T, fit, rejected = robust_align(cloud, pts, normals, p)
    if rejected:
        raise CellModelError(f"ICP would move the model more than {100 * max_translation:.0f} cm or "
                             f"{np.degrees(max_rotation):.0f} deg to fit the first cloud: the object is not held "
                             f"as the scenario says")
    if not fit >= min_fitness:  # NaN too
        raise CellModelError(f"the camera does not confirm the object between the grippers: {100 * fit:.0f} % of "
                             f"the first cloud's {len(cloud)} points lie within {1e3 * p.fitness_distance:.0f} mm "
                             f"of the model placed from the measured joints (vision.min_placement_fitness "
                             f"{100 * min_fitness:.0f} %): is the object held, and is it the scenario's?")
    # T takes the cloud onto the model: the model goes the other way
    angle = float(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))
    shift = float(np.linalg.norm(T[:3, 3]))
    applied = shift > min_translation or angle > min_rotation
    if applied:
        Tinv = np.linalg.inv(T)
        mesh_W = mesh_W.transformed(Tinv[:3, :3], Tinv[:3, 3])
    return mesh_W, {"icp_translation_m": shift, "icp_rotation_deg": float(np.degrees(angle)),
                    "icp_fitness": fit, "cloud_points": int(len(cloud)), "icp_applied": applied}
