"""Scenario configuration: typed dataclasses loaded with Drake's
``yaml_load_typed``. A scenario is data, never code.

A scenario file holds named scenarios at its top level::

    sponge_bend:
      object: {kind: sponge}
      scripted_motion: {...}

``shaping.cell.loading.load_scenario(file, name, overlay_text)`` reads one
of them and applies a YAML overlay (``--scenario_text``). Each type checks
its own values (`check`, next to its fields); `Scenario.check` runs them
all and what ties sections together. Errors name the key.

Why one module of about 670 lines: it is the schema of a scenario file,
read top to bottom as its specification (each section's type, its fields'
meaning and units, and its checks beside them); the reading of files is
apart (`shaping.cell.loading`).
"""


import dataclasses
import math
from typing import Dict, Optional

import numpy as np
from pydrake.common.schema import Transform
from pydrake.lcm import DrakeLcmParams
from pydrake.multibody.plant import MultibodyPlantConfig
from pydrake.manipulation import IiwaDriver

from shaping.cell import objects


class ScenarioError(ValueError):
    """A scenario is malformed: unknown key, bad value, missing scenario."""


def _vec(value, n: int, name: str) -> np.ndarray:
    a = np.asarray(value, float)
    if a.shape != (n,) or not np.isfinite(a).all():
        raise ScenarioError(f"{name} must be {n} finite numbers, got {value}")
    return a


MAX_MESH_NODES = 20000  # a tet mesh's nodes (Drake's deformable simulation and our FEM stay within minutes)
MIN_ELEMENT_SIZE = 0.003  # m: finer than this a catalogue object meshes to hundreds of thousands of nodes
MAX_ERROR_THRESHOLD = 0.5  # m of e (eq. 28): above it any shape is "there" and a claim means nothing
MAX_IMAGE_SIDE = (1920, 1080)  # a RealSense D435's largest colour frame


def _in(value, lo, hi, name: str, unit: str = "", open_lo: bool = False, open_hi: bool = False) -> None:
    """value in [lo, hi] (or open at either end), else an error naming the key and the range."""
    ok = (value > lo if open_lo else value >= lo) and (value < hi if open_hi else value <= hi)
    if not ok:
        rng = f"{'(' if open_lo else '['}{lo:g}, {hi:g}{')' if open_hi else ']'}"
        raise ScenarioError(f"{name} must be in {rng}{' ' + unit if unit else ''}, got {value}")


@dataclasses.dataclass
class MaterialConfig:
    """Linear-elastic material. The damping terms are Rayleigh coefficients
    used by the plant's dynamic simulation (mass: 1/s, stiffness: s)."""

    youngs_modulus: float = 2.5e6
    poissons_ratio: float = 0.3
    mass_density: float = 10.0
    mass_damping: float = 0.0
    stiffness_damping: float = 0.0

    def check(self, at: str) -> None:
        _in(self.youngs_modulus, 0, 1e12, f"{at}.youngs_modulus", "Pa", open_lo=True)
        _in(self.poissons_ratio, -1.0, 0.5, f"{at}.poissons_ratio", open_lo=True, open_hi=True)
        _in(self.mass_density, 0, 1e5, f"{at}.mass_density", "kg/m^3", open_lo=True)
        if self.mass_damping < 0 or self.stiffness_damping < 0:
            raise ScenarioError(f"{at}: damping coefficients must be >= 0")


@dataclasses.dataclass
class MeshConfig:
    """Mesh resolution: a target node count (met within 5 %) or an element
    size [m]; the visual mesh is `visual_refinement` times finer.

    `from_camera` (the controller's model only): the model's size is
    measured on the camera's first frame (shaping.controller.reconstruction: a rod's
    radius and length, a block's width, thickness and length) instead of
    taken from the object's catalogue entry; the simulated object stays
    what `object` says."""

    target_nodes: Optional[int] = None
    element_size: Optional[float] = None
    visual_refinement: float = 2.0
    from_camera: bool = False

    def check(self, at: str) -> None:
        if self.target_nodes is not None and self.element_size is not None:
            raise ScenarioError(f"{at}: give target_nodes or element_size, not both")
        # bounds that keep meshing and the FEM within minutes and memory on a 2-core machine
        if self.target_nodes is not None:
            _in(self.target_nodes, 20, MAX_MESH_NODES, f"{at}.target_nodes")
        if self.element_size is not None:
            _in(self.element_size, MIN_ELEMENT_SIZE, 1.0, f"{at}.element_size", "m")


@dataclasses.dataclass
class ObjectConfig:
    """The held object: a catalogue kind (see shaping.cell.objects) and its size;
    unset sizes take the kind's defaults. `position`/`rpy_deg` place the
    object's frame (long axis +y) in the world at the grasp."""

    kind: str = "sponge"
    length: Optional[float] = None
    width: Optional[float] = None
    thickness: Optional[float] = None
    radius: Optional[float] = None
    wave_amplitude: Optional[float] = None
    wave_length: Optional[float] = None
    neck_width: Optional[float] = None
    neck_length: Optional[float] = None
    mesh_file: str = ""
    color: Optional[list[float]] = None
    position: list[float] = dataclasses.field(default_factory=lambda: [0.60, 0.0, 0.35])
    rpy_deg: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])

    def size(self) -> dict:
        return {k: getattr(self, k) for k in objects.SIZE_KEYS}

    def check(self, at: str) -> None:
        try:
            objects.resolve_size(self.kind, self.size())
        except ValueError as e:
            raise ScenarioError(f"{at}: {e}") from e
        _vec(self.position, 3, f"{at}.position")
        _vec(self.rpy_deg, 3, f"{at}.rpy_deg")
        if self.color is not None:
            c = _vec(self.color, 4, f"{at}.color")
            if ((c < 0) | (c > 1)).any():
                raise ScenarioError(f"{at}.color components must lie in [0, 1]")


@dataclasses.dataclass
class GraspConfig:
    """How the grippers hold the object: the last `depth` metres of each end
    are inside the jaws; the holding box (whose nodes move rigidly with the
    gripper) covers that length and the whole cross-section plus `margin`."""

    depth: float = 0.03
    margin: float = 0.01

    def check(self, at: str) -> None:
        if not self.depth > 0 or self.margin < 0:
            raise ScenarioError(f"{at}.depth must be positive and {at}.margin >= 0")


# camera.depth_16u_rounding: what a 16-bit depth reading of k millimetres means, as the offset [mm] added to k
DEPTH_16U_ROUNDING = {"nearest": 0.0, "down": 0.5}


@dataclasses.dataclass
class CameraSettings:
    """A RealSense-D435-like RGB-D camera (colour and aligned depth share the
    intrinsics), placed at `position` looking at `look_at` (world frame),
    or at `X_WC` when given: the full pose of Drake's camera frame (z
    forward, x right, y down) as Drake's own `Transform` schema
    (`{translation: [x, y, z], rotation: !Rpy {deg: [r, p, y]}}`, or
    `!AngleAxis {angle_deg, axis}`; deterministic, in the world frame), what
    `python -m shaping.calibrate` writes. `lcm_bus` (camera.source lcm):
    the scenario's `lcm_buses` entry the frames arrive on."""

    name: str = "camera"
    width: int = 640
    height: int = 480
    fx: float = 615.0
    fy: float = 615.0
    cx: Optional[float] = None
    cy: Optional[float] = None
    z_near: float = 0.2
    z_far: float = 3.0
    position: list[float] = dataclasses.field(default_factory=lambda: [1.15, 0.0, 0.95])
    look_at: list[float] = dataclasses.field(default_factory=lambda: [0.60, 0.0, 0.35])
    background: list[float] = dataclasses.field(default_factory=lambda: [0.80, 0.83, 0.88, 1.0])
    X_WC: Optional[Transform] = None
    # D435-like depth errors (0: a perfect depth image): noise std = depth_noise_std_at_1m * z^2 [m],
    # and the fraction of pixels with no depth.
    depth_noise_std_at_1m: float = 0.0
    depth_dropout: float = 0.0
    # Where the frames come from: "auto" (the simulated camera in simulation,
    # LCM on hardware), "sim", "lcm" (Drake's lcmt_image_array on
    # `lcm_channel`, colour + depth aligned to it) or "realsense" (a D435
    # through pyrealsense2; `realsense_serial` picks one, "" the first).
    source: str = "auto"
    lcm_channel: str = "CAMERA_IMAGES"
    lcm_bus: str = "default"
    fps: float = 30.0  # the real camera's frame rate (hardware: settling lasts at least two frames)
    realsense_serial: str = ""
    # How the sender quantised a 16-bit depth image's millimetres (camera.source lcm): "nearest" (rounded: a
    # RealSense driver, shaping.sim_server) or "down" (truncated: Drake's RgbdSensor depth_image_16u, which
    # ApplyCameraConfig publishes). A truncated reading is read half a millimetre deeper: taken as it is,
    # the whole cloud sits 0.5 mm toward the camera, and on shaping.yaml's sponge_bend_z the corrected
    # model ended 9.6 mm of e further from the object (0.0245 against 0.0149)
    depth_16u_rounding: str = "nearest"

    def check(self, at: str) -> None:
        if self.width <= 0 or self.height <= 0 or self.fx <= 0 or self.fy <= 0:
            raise ScenarioError(f"{at} width, height, fx and fy must be positive")
        _in(self.width, 16, MAX_IMAGE_SIDE[0], f"{at}.width", "px")
        _in(self.height, 16, MAX_IMAGE_SIDE[1], f"{at}.height", "px")
        if not 0 < self.z_near < self.z_far:
            raise ScenarioError(f"{at} needs 0 < z_near < z_far")
        p, t = _vec(self.position, 3, f"{at}.position"), _vec(self.look_at, 3, f"{at}.look_at")
        if np.linalg.norm(t - p) < 1e-6:
            raise ScenarioError(f"{at}.look_at must differ from {at}.position")
        if self.depth_noise_std_at_1m < 0 or not 0 <= self.depth_dropout < 1:
            raise ScenarioError(f"{at}.depth_noise_std_at_1m must be >= 0 and {at}.depth_dropout in [0, 1)")
        if self.X_WC is not None:
            if self.X_WC.base_frame not in (None, "", "world"):
                raise ScenarioError(f"{at}.X_WC.base_frame must be the world (or unset), got '{self.X_WC.base_frame}'")
            if not self.X_WC.IsDeterministic():
                raise ScenarioError(f"{at}.X_WC must be one pose (a deterministic translation and rotation), "
                                    "not a distribution")
            if not np.isfinite(self.X_WC.GetDeterministicValue().GetAsMatrix4()).all():
                raise ScenarioError(f"{at}.X_WC must be finite")
        _in(self.fps, 1.0, 120.0, f"{at}.fps", "frames per second")
        if self.source not in ("auto", "sim", "lcm", "realsense"):
            raise ScenarioError(f"{at}.source must be auto, sim, lcm or realsense, got '{self.source}'")
        if self.depth_16u_rounding not in DEPTH_16U_ROUNDING:
            raise ScenarioError(f"{at}.depth_16u_rounding must be one of {', '.join(DEPTH_16U_ROUNDING)}, "
                                f"got '{self.depth_16u_rounding}'")


@dataclasses.dataclass
class StationConfig:
    """The simulated cell: the plant's settings, gravity, directives, joint servos.

    `plant` is Drake's own `MultibodyPlantConfig` (`time_step`, and SAP as
    the discrete contact approximation: Drake's deformable bodies need it).
    `joint_stiffness` [N m/rad] and `joint_damping_ratio` [s] (damping =
    ratio * stiffness) are the joint servos' implicit PD gains; the IIWA
    drivers are the scenario's `model_drivers`."""

    plant: MultibodyPlantConfig = dataclasses.field(
        default_factory=lambda: MultibodyPlantConfig(time_step=0.01, discrete_contact_approximation="sap"))
    gravity: bool = True
    directives_file: str = "package://shaping_models/two_iiwa_green_grippers.dmd.yaml"
    joint_stiffness: list[float] = dataclasses.field(
        default_factory=lambda: [20000.0, 20000.0, 10000.0, 10000.0, 5000.0, 2000.0, 2000.0]
    )
    joint_damping_ratio: float = 0.05
    ik_joint_margin_deg: float = 5.0

    def check(self, at: str) -> None:
        _in(self.ik_joint_margin_deg, 0, 30, f"{at}.ik_joint_margin_deg",
            "deg (a scenario cannot widen the robot's hard joint limits)")
        _in(self.plant.time_step, 0, 0.05, f"{at}.plant.time_step", "s (the deformable object needs a discrete plant)",
            open_lo=True)
        if self.plant.discrete_contact_approximation != "sap":
            raise ScenarioError(f"{at}.plant.discrete_contact_approximation must be sap (Drake's deformable bodies "
                                f"need it), got '{self.plant.discrete_contact_approximation}'")
        k = _vec(self.joint_stiffness, 7, f"{at}.joint_stiffness")
        if (k <= 0).any() or not self.joint_damping_ratio > 0:
            raise ScenarioError(f"{at}.joint_stiffness and {at}.joint_damping_ratio must be positive")


@dataclasses.dataclass
class GripperDisplacement:
    """A gripper displacement from its grasp pose, in the world frame: a
    translation [m] and a rotation (roll-pitch-yaw, degrees) about the grasp
    point."""

    translation: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])
    rpy_deg: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])

    def check(self, at: str) -> None:
        _vec(self.translation, 3, f"{at}.translation")
        _vec(self.rpy_deg, 3, f"{at}.rpy_deg")


@dataclasses.dataclass
class Keyframe:
    time: float = 0.0
    left: GripperDisplacement = dataclasses.field(default_factory=GripperDisplacement)
    right: GripperDisplacement = dataclasses.field(default_factory=GripperDisplacement)


@dataclasses.dataclass
class ScriptedMotion:
    """Open-loop gripper motion through keyframes (IK per keyframe, joint
    positions interpolated smoothly). Empty: the arms hold the grasp."""

    keyframes: list[Keyframe] = dataclasses.field(default_factory=list)

    def check(self, at: str) -> None:
        last = -math.inf
        for i, k in enumerate(self.keyframes):
            if not k.time > last:
                raise ScenarioError(f"{at}.keyframes[{i}].time must increase ({k.time} after {last})")
            last = k.time
            k.left.check(f"{at}.keyframes[{i}].left")
            k.right.check(f"{at}.keyframes[{i}].right")


@dataclasses.dataclass
class TargetConfig:
    """The target: a goal shape, or (the paper's way) both grippers'
    displacements from their grasp poses (world frame).

    A goal shape is a file (`shaping.cell.goal`): `point_cloud` (PLY, PCD,
    NPY), `mesh` (OBJ, PLY, STL, VTK) or `taught` (the YAML or PLY that
    `python -m shaping.teach` wrote), in the world frame or, with `frame:
    camera`, in the camera's. A relative path is relative to the scenario
    file's folder (to the working directory in an overlay). The controller
    fits its model to the goal (the reachable shape m* closest to it); with
    displacements, m* is the model's prediction there."""

    left: GripperDisplacement = dataclasses.field(default_factory=GripperDisplacement)
    right: GripperDisplacement = dataclasses.field(default_factory=GripperDisplacement)
    point_cloud: str = ""
    mesh: str = ""
    taught: str = ""
    frame: str = "world"

    @property
    def goal_file(self) -> str:
        """The goal shape's file, '' for a target of gripper displacements."""
        return self.point_cloud or self.mesh or self.taught

    def check(self, at: str) -> None:
        self.left.check(f"{at}.left")
        self.right.check(f"{at}.right")
        given = [k for k in ("point_cloud", "mesh", "taught") if getattr(self, k)]
        if len(given) > 1:
            raise ScenarioError(f"{at}: one goal shape at a time, got {' and '.join(given)}")
        if given and (any(self.left.translation) or any(self.left.rpy_deg) or any(self.right.translation)
                      or any(self.right.rpy_deg)):
            raise ScenarioError(f"{at}: a target is a goal shape ({given[0]}) or gripper displacements "
                                f"(left, right), not both")
        if self.frame not in ("world", "camera"):
            raise ScenarioError(f"{at}.frame must be world or camera, got '{self.frame}'")
        if self.frame == "camera" and self.taught:
            raise ScenarioError(f"{at}.frame: a taught goal is recorded in the world frame")


SERVO_METHODS = ("pca_servo", "model_jacobian", "broyden", "open_loop")  # controller.method


@dataclasses.dataclass
class ControllerConfig:
    """The shape servo (paper eq. 6-8, 15-22, 28) and its dual-arm QP (eq. 23-24).

    Initialisation: `num_samples` (D) random gripper poses, each within
    `sample_translation` [m] and `sample_rotation_deg` of the grasp per axis,
    with the grippers' distance changed by at most `sample_max_stretch` [m].
    Control: `num_features` (k) principal components; `gains` (one, or k)
    the diagonal of Lambda; `interpolation_steps` (n) for the intermediate
    targets; each pose step is scaled to at most `max_step_translation` [m]
    and `max_step_rotation_deg` per gripper. Stops: error (eq. 28) below
    `error_threshold` [m], von Mises above `von_mises_limit` [Pa] (none if
    unset), `max_iterations`, a step the arms cannot make, or no 2 %
    improvement of the best error in `stall_iterations` (0: never).
    Motion: joints move at most `joint_velocity_fraction` of their rated
    speed, accelerate at most `joint_acceleration_limit` [rad/s^2], grippers
    at most `max_gripper_speed` [m/s]; after a step the shape is measured
    once the measured grippers have settled: at least `settle_time` [s],
    then until both move less than `settle_speed` [m/s] (rotations weighed
    at 0.1 m per rad), at most `max_settle_time` [s]; `diffik_period` [s]
    is the QP rate."""

    # How the pose step is chosen (DESIGN "servo methods", shaping.controller.baselines): pca_servo (the
    # paper's PCA features and sampled L^-1), model_jacobian (Gauss-Newton on the corrected FEM model's pose
    # sensitivities), broyden (a model-free interaction matrix, rank-one updated from every step),
    # open_loop (straight to the target poses). The rest of the loop and the stop test are the same
    method: str = "pca_servo"
    num_samples: int = 17
    num_features: int = 12
    # The camera's cloud against the target's visible surface (shaping.controller.observation)
    # must be under this [m] for `converged`; unset: derived from error_threshold,
    # the model's node count and the camera's noise model (observation.default_threshold).
    observed_error_threshold: Optional[float] = None
    # The claim is bounded by what the fit knows (DESIGN "bounded claim"): a
    # model the whole-cloud fit corrected converges only when
    # e + claim_sigmas * sigma_e < error_threshold, sigma_e the corrected
    # model's posterior uncertainty in e's norm, hidden side included
    # (report key sigma_e_m). k = 1: by the triangle inequality
    # ||m* - x_true|| <= e + ||x_true - m~||, and the second term's expected
    # size is sigma_e; the bound is the worst case (the model's error all
    # along the target's direction), which a Gaussian error rarely is.
    claim_sigmas: float = 1.0
    # The model and the camera meet the target but the bound does not hold (sigma_e too large): after this
    # many such measurements without the bound improving by 2 %, the run stops `unconfirmed` (no success)
    # rather than servoing on: more steps do not teach the fit what the camera cannot see
    confirm_iterations: int = 5
    # A run that ends without a claim (`unconfirmed`, `stalled`, `max_iterations`) where an earlier
    # measurement was better than the last by 2 % (the worse of the model's and the observed error, each
    # over its threshold: the stall rule's measure) returns the arms to that measurement's goal and
    # measures once more there (the log's `returned`), so that it leaves the object at the best shape it
    # saw, not wherever its last step landed; a claim is made there only if that measurement passes
    return_to_best: bool = True
    # sigma_e (a linearisation of the fit: 15-25 ms at 565 nodes) is read only where it can decide:
    # e under the threshold and the camera's test passed (the claim and `unconfirmed` both need it;
    # stop_rules.sigma_decides). True: read wherever e is under twice the threshold, camera's test or
    # not, to calibrate k on more iterations (benchmarks/claims.py); no decision changes, only the
    # log's sigma_e_m
    sigma_every_iteration: bool = False
    # A model without a posterior (camera off, no cloud, a model
    # the cloud contradicts) keeps the fixed margin as its floor: e <
    # (1 - convergence_margin) * error_threshold (measured: 0.015-0.02 m of
    # corrected model against ground truth at 579 nodes, report key model_vs_truth_m).
    convergence_margin: float = 0.2
    gains: list[float] = dataclasses.field(default_factory=lambda: [1.0])
    # n = 1: each step aims at the target itself (a Gauss-Newton step in the features), capped by the
    # step bounds below. Against n = 2 (which halves the feature error each iteration; n = 5 before
    # that), measured with the settled-material stop rule: shaping.yaml's median task time over the
    # kinematic bound 3.14 -> 2.66, median true e 0.032 -> 0.030 m (benchmarks/task_time.py); Table 4
    # (least squares) 10/11 at true e <= 0.05 with 10 claimed against 8, none worse than camera off
    # (benchmarks/vision_tasks.py); held-out 29/30 against 28/30, no false success either way
    # (benchmarks/heldout.py)
    interpolation_steps: int = 1
    error_threshold: float = 0.05
    # a target's shape and gripper poses keep this clear of the cell's fixed obstacles (the table) [m]
    obstacle_clearance: float = 0.01
    max_iterations: int = 200
    stall_iterations: int = 20
    max_step_translation: float = 0.01
    max_step_rotation_deg: float = 3.0
    # The trust region (servo.trust_region): the step bounds above grow up to this many times while the
    # steps do what the interaction matrix predicts, and shrink when they do not (never past 5 cm, 15 deg).
    # It starts at the initial samples' size (stop_rules.initial_step_scale: 2x by default); from 1x,
    # shaping.yaml's median task time over the kinematic bound 2.03 -> 1.97, median true e 0.033 -> 0.031 m
    # (benchmarks/task_time.py, with the re-measurement on a re-identified material). 1: fixed bounds (the paper's)
    max_step_scale: float = 4.0
    sample_translation: float = 0.02
    sample_rotation_deg: float = 10.0
    sample_max_stretch: float = 0.01
    von_mises_limit: Optional[float] = None
    joint_velocity_fraction: float = 0.3
    joint_acceleration_limit: float = 5.0
    max_gripper_speed: float = 0.1
    settle_time: float = 0.03
    # the arms lag their commands under the object's load: a fixed 0.03 s measured one step of sponge_stretch
    # mid-swing (the grippers 1 mm from the goal, moving back); waiting for the measured grippers to come to
    # rest costs only what it needs
    settle_speed: float = 0.002
    max_settle_time: float = 0.3
    diffik_period: float = 0.01
    motion_timeout: float = 3.0
    # A goal shape farther than this (RMS over the goal's points, smoothed as the observed error is) from
    # the closest shape the model can reach is refused before anything moves (target_unreachable); unset:
    # the observed error's threshold, since a run whose best reachable shape is farther from the goal than
    # the camera's threshold could never claim it
    goal_reach_tolerance: Optional[float] = None

    def check(self, at: str = "controller") -> None:
        c = self
        if c.method not in SERVO_METHODS:
            raise ScenarioError(f"{at}.method {c.method!r} is not one of {', '.join(SERVO_METHODS)}")
        if c.goal_reach_tolerance is not None:
            _in(c.goal_reach_tolerance, 0, 0.1, f"{at}.goal_reach_tolerance", "m", open_lo=True)
        if c.num_samples < 2:
            raise ScenarioError(f"{at}.num_samples (D) must be at least 2, got {c.num_samples}")
        if not 1 <= c.num_features <= 12:
            raise ScenarioError(f"{at}.num_features (k) must be in [1, 12], got {c.num_features}")
        g = np.asarray(c.gains, float)
        if g.ndim != 1 or len(g) not in (1, c.num_features) or not np.isfinite(g).all() or (g <= 0).any():
            raise ScenarioError(f"{at}.gains must be one or num_features ({c.num_features}) positive numbers, "
                                f"got {c.gains}")
        if c.interpolation_steps < 1:
            raise ScenarioError(f"{at}.interpolation_steps (n) must be at least 1")
        if c.max_iterations < 1:
            raise ScenarioError(f"{at}.max_iterations must be at least 1")
        if c.stall_iterations < 0:
            raise ScenarioError(f"{at}.stall_iterations must be >= 0")
        positive = ("error_threshold", "max_step_translation", "max_step_rotation_deg", "sample_translation",
                    "sample_rotation_deg", "sample_max_stretch", "joint_acceleration_limit", "max_gripper_speed",
                    "diffik_period", "motion_timeout")
        for name in positive:
            if not getattr(c, name) > 0:
                raise ScenarioError(f"{at}.{name} must be positive, got {getattr(c, name)}")
        _in(c.error_threshold, 0, MAX_ERROR_THRESHOLD, f"{at}.error_threshold", "m", open_lo=True)
        _in(c.obstacle_clearance, 0, 0.2, f"{at}.obstacle_clearance", "m")
        spans = (("sample_translation", 0.1, "m"), ("sample_rotation_deg", 45.0, "deg"), ("sample_max_stretch", 0.05, "m"),
                 ("max_step_translation", 0.05, "m"), ("max_step_rotation_deg", 15.0, "deg"), ("max_gripper_speed", 0.5, "m/s"),
                 ("joint_acceleration_limit", 10.0, "rad/s^2"), ("motion_timeout", 60.0, "s"), ("diffik_period", 0.1, "s"))
        for name, hi, unit in spans:  # beyond these an initial sample or a step is no longer a small motion
            if getattr(c, name) > hi:
                raise ScenarioError(f"{at}.{name} must be at most {hi} {unit}, got {getattr(c, name)}")
        if not 0 < c.joint_velocity_fraction <= 1:
            raise ScenarioError(f"{at}.joint_velocity_fraction must be in (0, 1]")
        if c.settle_time < 0:
            raise ScenarioError(f"{at}.settle_time must be >= 0")
        if not c.settle_speed > 0:
            raise ScenarioError(f"{at}.settle_speed must be positive, got {c.settle_speed}")
        if not c.settle_time <= c.max_settle_time <= 5.0:
            raise ScenarioError(f"{at}.max_settle_time must be in [settle_time, 5] s, got {c.max_settle_time}")
        if not 0 <= c.convergence_margin < 1:
            raise ScenarioError(f"{at}.convergence_margin must be in [0, 1), got {c.convergence_margin}")
        if c.confirm_iterations < 1:
            raise ScenarioError(f"{at}.confirm_iterations must be at least 1, got {c.confirm_iterations}")
        if not (math.isfinite(c.max_step_scale) and 1 <= c.max_step_scale <= 10):
            raise ScenarioError(f"{at}.max_step_scale must be in [1, 10], got {c.max_step_scale}")
        if not (math.isfinite(c.claim_sigmas) and 0 <= c.claim_sigmas <= 10):
            raise ScenarioError(f"{at}.claim_sigmas must be in [0, 10], got {c.claim_sigmas}")
        if c.observed_error_threshold is not None and not 0 < c.observed_error_threshold < 1:
            raise ScenarioError(f"{at}.observed_error_threshold must be in (0, 1) m, got {c.observed_error_threshold}")
        if c.von_mises_limit is not None and not c.von_mises_limit > 0:
            raise ScenarioError(f"{at}.von_mises_limit must be positive when set")


@dataclasses.dataclass
class VisionConfig:
    """The camera loop (paper: Image Processing, Vision-Based Correction).
    `enabled` false: the servo reads the model's prediction alone. ICP:
    `fitness_threshold` on the fraction of cloud points within
    `fitness_distance` [m] of the model surface; below it up to
    `max_corrections` slice corrections; `icp_method` point_to_plane or
    point_to_point; alignments beyond `max_icp_translation` [m] or
    `max_icp_rotation_deg` are rejected. `depth_margin` [m]: pixels deeper
    than the nearest gripper pixel by more are dropped. The servo reads the
    corrected mesh."""

    enabled: bool = True
    fitness_threshold: float = 0.8
    fitness_distance: float = 0.005
    max_corrections: int = 5
    icp_method: str = "point_to_plane"
    max_icp_translation: float = 0.03
    max_icp_rotation_deg: float = 10.0
    depth_margin: float = 0.5
    # The paper's use of the ICP transform T: corrections against the aligned
    # cloud and eq. 28 as printed, e = ||m* - T^-1 m~||. Off by default: with
    # a calibrated camera and measured grippers the world frame is right, and
    # on a flat sponge T carries a 1-2 mm bias (sliding along the faces,
    # partial view) that at 579 nodes is an error floor of ~0.05-0.07 m.
    use_icp_transform: bool = False
    # The correction: "least_squares" fits the model's visible surface to the
    # whole cloud through the FEM (loads, grasp offsets, nu; shaping.controller.cloud_fit),
    # "paper" the paper's farthest-point slices (eq. 11-12).
    correction: str = "least_squares"
    identify_material: bool = True  # the least-squares fit also estimates nu
    fit_stations: int = 5  # axial stations of its load basis
    # The camera's depth noise as its data sheet gives it (std at 1 m, growing
    # as z^2): the controller's own knowledge, for the fit and the observed
    # error's default threshold (D435: about 0.0026).
    expected_depth_noise_at_1m: float = 0.0026
    min_coverage: float = 0.5  # of the target's visible surface that the cloud must cover to converge
    # On hardware, the first cloud must confirm the object where the measured joints place it: at least
    # this fraction of its points within the placement ICP's fitness distance of the model (1.0 with the
    # object held; 0.0 when the grippers hold nothing and the table between them was taken for it)
    min_placement_fitness: float = 0.5
    max_blind_iterations: int = 10  # in a row without a cloud: stop (no_observation)

    def check(self, at: str) -> None:
        _in(self.fitness_threshold, 0, 1, f"{at}.fitness_threshold", open_lo=True)
        _in(self.min_placement_fitness, 0, 1, f"{at}.min_placement_fitness")
        for name in ("fitness_distance", "max_icp_translation", "max_icp_rotation_deg", "depth_margin"):
            if not getattr(self, name) > 0:
                raise ScenarioError(f"{at}.{name} must be positive, got {getattr(self, name)}")
        if self.max_corrections < 0:
            raise ScenarioError(f"{at}.max_corrections must be >= 0")
        if self.correction not in ("least_squares", "paper"):
            raise ScenarioError(f"{at}.correction must be least_squares or paper, got '{self.correction}'")
        _in(self.fit_stations, 2, 20, f"{at}.fit_stations")
        _in(self.expected_depth_noise_at_1m, 0, 0.1, f"{at}.expected_depth_noise_at_1m", "m", open_hi=True)
        _in(self.min_coverage, 0, 1, f"{at}.min_coverage")
        if self.max_blind_iterations < 1:
            raise ScenarioError(f"{at}.max_blind_iterations must be at least 1, got {self.max_blind_iterations}")
        if self.icp_method not in ("point_to_plane", "point_to_point"):
            raise ScenarioError(f"{at}.icp_method must be point_to_plane or point_to_point, got '{self.icp_method}'")


@dataclasses.dataclass
class EstimatorConfig:
    """The controller's FEM model: `gravity` loads it with its own weight
    (estimator_material.mass_density)."""

    gravity: bool = False


@dataclasses.dataclass
class HardwareConfig:
    """The station over LCM (`enabled`, or `run_diagram.py --hardware`):
    each arm through Drake's IIWA messages as the FRI driver
    (drake-iiwa-driver) speaks them, on the named channels, on the LCM bus
    its `model_drivers` entry names (`lcm_bus`, one of the scenario's
    `lcm_buses`).
    The controller waits `connect_timeout_s` for both arms' status and the
    first camera frame; no status for `status_timeout_s` stops it
    (robot_status_timeout), no new frame for `camera_timeout_s` (on the robot's clock: FrameGate) makes an
    iteration `no_cloud`. Statuses that keep coming with a clock that has
    not advanced for `clock_stall_s` (default: `status_timeout_s`) stop it
    (robot_clock_stalled): a real robot's FRI clock never stands, while a
    simulated robot's clock is its simulation time, which stands while its
    renderer draws or its physics falls behind (rehearsals on a loaded
    machine give it seconds). A scenario may say `hardware: true` for
    `hardware: {enabled: true}`."""

    enabled: bool = False
    connect_timeout_s: float = 10.0
    status_timeout_s: float = 0.05
    clock_stall_s: Optional[float] = None
    camera_timeout_s: float = 0.2
    left_command_channel: str = "IIWA_COMMAND_LEFT"
    left_status_channel: str = "IIWA_STATUS_LEFT"
    right_command_channel: str = "IIWA_COMMAND_RIGHT"
    right_status_channel: str = "IIWA_STATUS_RIGHT"

    def channels(self, side: str) -> tuple[str, str]:
        """(command, status) channel of an arm."""
        return getattr(self, f"{side}_command_channel"), getattr(self, f"{side}_status_channel")

    def check(self, at: str) -> None:
        for name, hi in (("connect_timeout_s", 600.0), ("status_timeout_s", 1.0), ("camera_timeout_s", 10.0)):
            _in(getattr(self, name), 0, hi, f"{at}.{name}", "s", open_lo=True)
        if self.clock_stall_s is not None:
            _in(self.clock_stall_s, 0, 60.0, f"{at}.clock_stall_s", "s", open_lo=True)
        for side in ("left", "right"):
            for ch in self.channels(side):
                if not ch or any(x.isspace() for x in ch):
                    raise ScenarioError(f"{at} {side} LCM channel names must be non-empty without spaces, got '{ch}'")

    @property
    def clock_stall_timeout_s(self) -> float:
        return self.status_timeout_s if self.clock_stall_s is None else self.clock_stall_s


@dataclasses.dataclass
class Scenario:
    random_seed: int = 0
    simulation_duration: float = 4.0
    object: ObjectConfig = dataclasses.field(default_factory=ObjectConfig)
    plant_mesh: MeshConfig = dataclasses.field(default_factory=lambda: MeshConfig(target_nodes=135))
    model_mesh: MeshConfig = dataclasses.field(default_factory=lambda: MeshConfig(target_nodes=579))
    plant_material: MaterialConfig = dataclasses.field(
        default_factory=lambda: MaterialConfig(
            youngs_modulus=1.0e5, poissons_ratio=0.4, mass_density=30.0, mass_damping=5.0, stiffness_damping=0.01
        )
    )
    estimator_material: MaterialConfig = dataclasses.field(default_factory=MaterialConfig)
    estimator: EstimatorConfig = dataclasses.field(default_factory=EstimatorConfig)
    grasp: GraspConfig = dataclasses.field(default_factory=GraspConfig)
    camera: CameraSettings = dataclasses.field(default_factory=CameraSettings)
    station: StationConfig = dataclasses.field(default_factory=StationConfig)
    scripted_motion: ScriptedMotion = dataclasses.field(default_factory=ScriptedMotion)
    target: Optional[TargetConfig] = None
    controller: ControllerConfig = dataclasses.field(default_factory=ControllerConfig)
    vision: VisionConfig = dataclasses.field(default_factory=VisionConfig)
    # Where the controller's model mesh sits off the real object at the grasp
    # (translation [m], rotation about the object's centre): the paper's
    # misaligned noodle. The camera correction has to find it.
    model_offset: GripperDisplacement = dataclasses.field(default_factory=GripperDisplacement)
    hardware: HardwareConfig = dataclasses.field(default_factory=HardwareConfig)
    # Drake's own config types. Each arm's IIWA driver (model instance name ->
    # pydrake.manipulation.IiwaDriver): `control_mode` (position_only: the
    # controller commands joint positions), `desired_kp_gains` (the simulated
    # driver's inverse-dynamics gains, 1/s^2; null: Drake's), `ext_joint_filter_tau`,
    # `lcm_status_period` (the simulated driver's status period; the real FRI
    # driver's is 5 ms) and, on hardware, `lcm_bus`.
    model_drivers: Dict[str, IiwaDriver] = dataclasses.field(default_factory=lambda: {
        arm: IiwaDriver(control_mode="position_only", lcm_status_period=0.01, lcm_bus="default")
        for arm in ("iiwa_left", "iiwa_right")})
    # LCM buses by name (pydrake.lcm.DrakeLcmParams: `lcm_url` "" is Drake's
    # default, $LCM_DEFAULT_URL else udpm://239.255.76.67:7667; `channel_suffix`).
    # `run_diagram.py --lcm_url` sets every bus's URL.
    lcm_buses: Dict[str, DrakeLcmParams] = dataclasses.field(
        default_factory=lambda: {"default": DrakeLcmParams()})

    def used_buses(self) -> dict:
        """bus name -> what uses it (the arms' drivers, an LCM camera)."""
        out: dict = {}
        for arm, d in sorted(self.model_drivers.items()):
            out.setdefault(d.lcm_bus, []).append(arm)
        if self.camera.source in ("auto", "lcm"):
            out.setdefault(self.camera.lcm_bus, []).append("camera")
        return out

    def check(self) -> None:
        """Every value in range, each section by its own `check`, then what
        ties sections together; errors name the key."""
        _check_finite(self)
        self.object.check("object")
        for name in ("plant_mesh", "model_mesh"):
            getattr(self, name).check(name)
        for name in ("plant_material", "estimator_material"):
            getattr(self, name).check(name)
        self.station.check("station")
        self.grasp.check("grasp")
        self.camera.check("camera")
        self.scripted_motion.check("scripted_motion")
        if self.target is not None:
            self.target.check("target")
        self.controller.check("controller")
        self.vision.check("vision")
        self.model_offset.check("model_offset")
        self.hardware.check("hardware")
        if not self.simulation_duration > 0:
            raise ScenarioError("simulation_duration must be positive")
        self._check_across()
        _check_drivers(self)

    def _check_across(self) -> None:
        """What ties sections together."""
        if self.plant_mesh.from_camera:
            raise ScenarioError("plant_mesh.from_camera: only the controller's model (model_mesh) can come from the "
                                "camera; the simulated object is what `object` says")
        if self.model_mesh.from_camera:
            if any(self.model_offset.translation) or any(self.model_offset.rpy_deg):
                raise ScenarioError("model_offset does not apply with model_mesh.from_camera: the camera places the "
                                    "model")
            if objects.expected_class(self.object.kind) is None:
                raise ScenarioError(f"model_mesh.from_camera builds rods (foam_noodle, rope) and blocks (sponge, "
                                    f"thin_convoluted_foam, convoluted_foam), not a {self.object.kind}")
        if self.target is not None and self.scripted_motion.keyframes:
            raise ScenarioError("a scenario has a target (closed-loop shaping) or scripted_motion, not both")
        if self.hardware.enabled and self.camera.source == "sim":
            raise ScenarioError("camera.source sim needs the simulated station; on hardware use lcm or realsense")

    def with_lcm_url(self, url: str) -> "Scenario":
        """This scenario with every LCM bus on `url` (`--lcm_url`)."""
        return dataclasses.replace(self, lcm_buses={
            name: DrakeLcmParams(lcm_url=url, channel_suffix=p.channel_suffix,
                                 defer_initialization=p.defer_initialization)
            for name, p in self.lcm_buses.items()})


def _check_finite(obj, path: str = "") -> None:
    """Every number anywhere in the scenario is finite (NaN and inf are
    refused by name, before they reach a solver)."""
    if dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            _check_finite(getattr(obj, f.name), f"{path}.{f.name}" if path else f.name)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _check_finite(v, f"{path}[{i}]")
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _check_finite(v, f"{path}.{k}")
    elif isinstance(obj, float) and not math.isfinite(obj):
        raise ScenarioError(f"{path} must be a finite number, got {obj}")


def _check_drivers(s: Scenario) -> None:
    arms = ("iiwa_left", "iiwa_right")
    if sorted(s.model_drivers) != sorted(arms):
        raise ScenarioError(f"model_drivers must name exactly the two arms {', '.join(arms)}; got "
                            f"{', '.join(s.model_drivers) or 'none'}")
    for arm, d in s.model_drivers.items():
        if not isinstance(d, IiwaDriver):
            raise ScenarioError(f"model_drivers.{arm} must be an IiwaDriver, got {type(d).__name__}")
        if d.control_mode != "position_only":
            raise ScenarioError(f"model_drivers.{arm}.control_mode must be position_only (the controller commands "
                                f"joint positions), got '{d.control_mode}'")
        if d.desired_kp_gains is not None:
            g = _vec(d.desired_kp_gains, 7, f"model_drivers.{arm}.desired_kp_gains")
            if (g <= 0).any():
                raise ScenarioError(f"model_drivers.{arm}.desired_kp_gains must be positive")
        if not 0 < d.lcm_status_period <= 0.05:
            raise ScenarioError(f"model_drivers.{arm}.lcm_status_period must be in (0, 0.05] s, got "
                                f"{d.lcm_status_period}")
        if not (np.isfinite(d.ext_joint_filter_tau) and d.ext_joint_filter_tau > 0):
            raise ScenarioError(f"model_drivers.{arm}.ext_joint_filter_tau must be positive, got "
                                f"{d.ext_joint_filter_tau}")
    if s.hardware.enabled:
        for bus, users in s.used_buses().items():
            if bus not in s.lcm_buses:
                raise ScenarioError(f"{', '.join(users)}: LCM bus '{bus}' is not in lcm_buses "
                                    f"({', '.join(s.lcm_buses) or 'none'})")
            if s.lcm_buses[bus] is None:
                raise ScenarioError(f"lcm_buses.{bus} is null: {', '.join(users)} need an LCM on the network")
        # Two arms must not share a wire: the same channel on the same URL (with the same suffix) would
        # make each arm's status the other's (Drake's naming, IIWA_STATUS on one bus per arm, then needs
        # one URL or channel suffix per bus)
        seen = {}
        for side, arm in (("left", "iiwa_left"), ("right", "iiwa_right")):
            p = s.lcm_buses[s.model_drivers[arm].lcm_bus]
            for ch in s.hardware.channels(side):
                key = (p.lcm_url, p.channel_suffix, ch)
                if key in seen:
                    raise ScenarioError(f"{seen[key]} and {arm} both use LCM channel '{ch}' on {p.lcm_url or 'the default URL'}"
                                        f"{' with suffix ' + repr(p.channel_suffix) if p.channel_suffix else ''}: each "
                                        "arm needs its own channels (hardware.*_channel), or its own bus URL or "
                                        "channel_suffix (lcm_buses)")
                seen[key] = arm
