"""Grasp geometry and the arms' kinematics: where each gripper holds the
object, which nodes it holds, and the inverse kinematics that puts both
arms there.

The grasp frame G of a gripper sits at the centre of its jaws with z along
the approach direction (into the object) and x across the jaws. For an
object whose frame O has its long axis along +y, the left gripper holds the
+y end and the right gripper the -y end.
"""

from __future__ import annotations

import dataclasses
import functools
from importlib import resources
from pathlib import Path

import numpy as np
from pydrake.geometry import Box
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.parsing import LoadModelDirectives, Parser, ProcessModelDirectives
from pydrake.multibody.plant import MultibodyPlant
from pydrake.solvers import Solve

from shaping.cell.config import GraspConfig, GripperDisplacement
from shaping.cell.mesh import ObjectMesh
from shaping.cell.poses import SIDES

ARM = {"left": "iiwa_left", "right": "iiwa_right"}
GRIPPER = {"left": "gripper_left", "right": "gripper_right"}
NUM_ARM_JOINTS = 7

# Rotation of each grasp frame in the object frame (columns x_G, y_G, z_G).
R_OG = {
    "left": RotationMatrix(np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float)),
    "right": RotationMatrix(np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0]], float)),
}


class UnreachableError(RuntimeError):
    """The arms cannot reach a requested gripper pose within joint limits."""


def models_dir() -> Path:
    return Path(str(resources.files("shaping.models")))


def add_models_package(parser: Parser) -> None:
    """Registers our package.xml so `package://shaping_models/...` resolves
    from the installed package, never from the working directory."""
    pm = parser.package_map()
    if not pm.Contains("shaping_models"):
        pm.Add("shaping_models", str(models_dir()))


def resolve_url(url: str) -> str:
    if url.startswith("package://"):
        pkg, _, rel = url[len("package://"):].partition("/")
        if pkg != "shaping_models":
            raise FileNotFoundError(f"unknown package '{pkg}' in {url} (only shaping_models is bundled)")
        return str(models_dir() / rel)
    return url


def load_arms(plant: MultibodyPlant, directives_file: str):
    """Adds the table, both arms and grippers from the directives file."""
    parser = Parser(plant)
    add_models_package(parser)
    path = resolve_url(directives_file)
    if not Path(path).is_file():
        raise FileNotFoundError(f"directives file '{directives_file}' not found")
    return ProcessModelDirectives(LoadModelDirectives(path), plant, parser)


@functools.lru_cache(maxsize=4)
def make_arms_plant(directives_file: str) -> MultibodyPlant:
    """A finalized kinematic plant of arms + grippers + table, no object: the
    controller's view of the robot (forward kinematics, Jacobians, IK).
    Parsed once per directives file and shared: a finalized plant does not
    change, and each user makes its own contexts."""
    plant = MultibodyPlant(0.0)
    load_arms(plant, directives_file)
    plant.Finalize()
    for side in SIDES:
        inst = plant.GetModelInstanceByName(ARM[side])
        if plant.num_positions(inst) != NUM_ARM_JOINTS:
            raise ValueError(f"{ARM[side]} must have {NUM_ARM_JOINTS} joints")
    return plant


def grasp_frame(plant: MultibodyPlant, side: str):
    return plant.GetFrameByName("grasp", plant.GetModelInstanceByName(GRIPPER[side]))


def set_arm_positions(plant: MultibodyPlant, context, q14: np.ndarray) -> None:
    for i, side in enumerate(SIDES):
        plant.SetPositions(context, plant.GetModelInstanceByName(ARM[side]), q14[7 * i : 7 * i + 7])


def object_pose(position, rpy_deg) -> RigidTransform:
    return RigidTransform(RollPitchYaw(np.radians(rpy_deg)), np.asarray(position, float))


@dataclasses.dataclass(frozen=True)
class HoldingBox:
    """A box in a grasp frame G: the nodes inside it move rigidly with G."""

    size: np.ndarray  # (3,) full extents along x_G, y_G, z_G
    X_GB: RigidTransform  # box centre pose in G

    def shape(self) -> Box:
        return Box(*self.size)

    def contains(self, X_WG: RigidTransform, points_W: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        X_BW = (X_WG @ self.X_GB).inverse()
        p_B = points_W @ X_BW.rotation().matrix().T + X_BW.translation()
        return (np.abs(p_B) <= self.size / 2 + tol).all(axis=1)


@dataclasses.dataclass(frozen=True)
class Grasp:
    """Both grippers' grasp poses (world) and holding boxes."""

    X_WG: dict  # side -> RigidTransform
    box: dict  # side -> HoldingBox


def compute_grasp(mesh_O: ObjectMesh, X_WO: RigidTransform, cfg: GraspConfig) -> Grasp:
    """Grasp frames at `depth`/2 from each end of the object's long (y) axis,
    holding boxes covering the last `depth` metres and the whole section
    (the extent of the object's surface, the visual mesh: no tet mesh's
    resolution moves it)."""
    lo, hi = mesh_O.visual_nodes.min(axis=0), mesh_O.visual_nodes.max(axis=0)
    length = hi[1] - lo[1]
    if cfg.depth * 2 >= length:
        raise ValueError(
            f"grasp.depth {cfg.depth} m leaves nothing between the grippers of a {length:.3f} m object"
        )
    centre_xz = (lo + hi) / 2
    section = hi - lo
    slack = 0.02  # the box reaches past the object's end: only its inner face matters
    size = np.array([section[2] + 2 * cfg.margin, section[0] + 2 * cfg.margin, cfg.depth + slack])
    X_WG, box = {}, {}
    for side, y in (("left", hi[1] - cfg.depth / 2), ("right", lo[1] + cfg.depth / 2)):
        p_OG = np.array([centre_xz[0], y, centre_xz[2]])
        X_WG[side] = X_WO @ RigidTransform(R_OG[side], p_OG)
        box[side] = HoldingBox(size=size, X_GB=RigidTransform([0.0, 0.0, -slack / 2]))
    return Grasp(X_WG=X_WG, box=box)


@dataclasses.dataclass(frozen=True)
class GraspPlan:
    """Where a scenario's object was grasped: the object frame's pose X_WO,
    both grasp frames and holding boxes, and the joint positions that put
    the grippers there. The simulated world starts from it, and the
    controller's cell model assumes it (in simulation; on hardware the
    measured joints replace it)."""

    X_WO: RigidTransform
    grasp: Grasp
    q_grasp: np.ndarray  # (14,)


def plan_grasp(scenario, arms_plant: MultibodyPlant | None = None) -> GraspPlan:
    """The scenario's grasp: the catalogue object at `object.position` /
    `rpy_deg`, held `grasp.depth` from each end, reached by IK. It is
    planned once per run, and the station, the controller's cell model and
    the scoring are each handed it; on hardware the measured joints take its
    place.

    It is planned on the object's surface (`compute_grasp`), which no
    mesh's resolution moves: the plant and the controller's model hold the
    same object at the same place whatever their meshes. (Until the claim
    was bounded by what the fit knows it was planned on the model's mesh:
    the 10-20 um the surface moves it on the foams and noodles turned Table
    4's convoluted_foam_1 into a false claim under the fixed margin.)"""
    from shaping.cell.objects import scenario_mesh

    arms_plant = arms_plant or make_arms_plant(scenario.station.directives_file)
    X_WO = object_pose(scenario.object.position, scenario.object.rpy_deg)
    grasp = compute_grasp(scenario_mesh(scenario.object, scenario.model_mesh), X_WO, scenario.grasp)
    q = solve_ik(arms_plant, grasp.X_WG, joint_margin=np.radians(scenario.station.ik_joint_margin_deg),
                 position_tolerance=1e-6, angle_tolerance=1e-5)
    return GraspPlan(X_WO, grasp, q)


def displaced_pose(X_WG0: RigidTransform, d: GripperDisplacement) -> RigidTransform:
    """The grasp pose moved by a world-frame translation and a rotation
    about the grasp point (roll-pitch-yaw in degrees, world axes)."""
    R = RollPitchYaw(np.radians(d.rpy_deg)).ToRotationMatrix()
    return RigidTransform(R @ X_WG0.rotation(), X_WG0.translation() + np.asarray(d.translation, float))


def target_poses(grasp: Grasp, target) -> dict:
    """Both grippers' poses at a target of gripper displacements (a
    `TargetConfig`: `left` and `right`) from the grasp."""
    return {s: displaced_pose(grasp.X_WG[s], getattr(target, s)) for s in SIDES}


# A comfortable elbow-up posture reaching forward and inward; IK starts here.
_Q_SEED = {
    "left": np.array([-0.3, 0.7, 0.0, -1.5, -1.2, -1.0, 0.0]),
    "right": np.array([0.3, 0.7, 0.0, -1.5, 1.2, -1.0, 0.0]),
}


def _solve_pose_ik(plant, context, targets: dict, lower, upper, q_nominal, seed,
                   position_tolerance, angle_tolerance):
    """One IK attempt: the grasp frames of the sides in `targets` at their
    poses, joints in [lower, upper], closest to q_nominal. None on failure."""
    ik = InverseKinematics(plant, context, with_joint_limits=False)
    q = ik.q()
    prog = ik.get_mutable_prog()
    prog.AddBoundingBoxConstraint(lower, upper, q)
    for side, X in targets.items():
        G = grasp_frame(plant, side)
        p = X.translation()
        ik.AddPositionConstraint(G, np.zeros(3), plant.world_frame(), p - position_tolerance, p + position_tolerance)
        ik.AddOrientationConstraint(plant.world_frame(), X.rotation(), G, RotationMatrix(), angle_tolerance)
    prog.AddQuadraticErrorCost(np.eye(len(q_nominal)), q_nominal, q)
    prog.SetInitialGuess(q, np.clip(seed, lower, upper))
    result = Solve(prog)
    return result.GetSolution(q) if result.is_success() else None


def solve_ik(
    plant: MultibodyPlant,
    X_WG: dict,
    q_guess: np.ndarray | None = None,
    joint_margin: float = np.radians(5.0),
    position_tolerance: float = 1e-4,
    angle_tolerance: float = 1e-3,
) -> np.ndarray:
    """Joint positions (14: left then right) that put both grasp frames at
    X_WG, inside the joint limits less a margin, closest to q_guess.
    Raises UnreachableError naming the side when no solution is found."""
    context = plant.CreateDefaultContext()
    lower = plant.GetPositionLowerLimits() + joint_margin
    upper = plant.GetPositionUpperLimits() - joint_margin
    q_seed = np.concatenate([_Q_SEED["left"], _Q_SEED["right"]])
    seeds = [] if q_guess is None else [np.asarray(q_guess, float)]
    seeds.append(q_seed)
    rng = np.random.default_rng(0)
    seeds += [rng.uniform(lower * 0.6, upper * 0.6) for _ in range(6)]
    for seed in seeds:
        q = _solve_pose_ik(plant, context, X_WG, lower, upper, seeds[0], seed, position_tolerance, angle_tolerance)
        if q is not None:
            return q
    # Say which side failed, solving each alone.
    for side in SIDES:
        if _solve_pose_ik(plant, context, {side: X_WG[side]}, lower, upper, q_seed, q_seed,
                          position_tolerance, angle_tolerance) is None:
            p = X_WG[side].translation()
            raise UnreachableError(
                f"the {side} arm cannot reach the gripper pose p={np.round(p, 3).tolist()} "
                f"within its joint limits (margin {np.degrees(joint_margin):.1f} deg)"
            )
    raise UnreachableError("no joint configuration reaches both gripper poses at once")


def holding_nodes(grasp: "Grasp", nodes_W: np.ndarray) -> dict:
    """Indices of the nodes inside each gripper's holding box at the grasp."""
    return {s: np.flatnonzero(grasp.box[s].contains(grasp.X_WG[s], nodes_W)) for s in SIDES}


def holding_targets(grasp: "Grasp", nodes_W: np.ndarray, held: dict, X_WG_now: dict) -> np.ndarray:
    """Where the held nodes go (left's then right's, stacked) when each
    gripper moves rigidly from its grasp pose to X_WG_now[side]."""
    out = []
    for s in SIDES:
        rel = X_WG_now[s] @ grasp.X_WG[s].inverse()
        out.append(nodes_W[held[s]] @ rel.rotation().matrix().T + rel.translation())
    return np.vstack(out)


def forward_kinematics(plant: MultibodyPlant, context, q14: np.ndarray) -> dict:
    set_arm_positions(plant, context, q14)
    return {s: plant.CalcRelativeTransform(context, plant.world_frame(), grasp_frame(plant, s)) for s in SIDES}
