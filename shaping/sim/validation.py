"""Independent check of the controller's FEM: Drake's dynamic deformable
simulation of the same tet mesh, material and gripper displacement, run to
quasi-equilibrium.

The plant here holds nothing but the object and two rigid "gripper" bodies
welded to the world at the displaced grasp poses; the vertices inside each
holding box are tied to their body by Drake's fixed constraints, exactly as
in the station. The object starts from a rigid blend of the two gripper
motions (so the constraints start satisfied and no element starts inverted,
and the start is not our FEM's answer), and Drake's implicit integrator,
with Rayleigh mass damping that vanishes at rest, lets it settle until no
vertex moves more than `tol_m` over `window_s`.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
from pydrake.geometry import GeometryInstance, Mesh, ProximityProperties
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform
from pydrake.multibody.fem import MaterialModel
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import FixedOffsetFrame, PdControllerGains, PrismaticJoint, SpatialInertia
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from shaping.cell.config import MaterialConfig
from shaping.cell.grasp import Grasp, holding_nodes, holding_targets
from shaping.cell.poses import SIDES
from shaping.cell.mesh import ObjectMesh, write_vtk

MATERIAL_MODELS = {
    "linear_corotated": MaterialModel.kLinearCorotated,
    "corotated": MaterialModel.kCorotated,
    "neo_hookean": MaterialModel.kNeoHookean,
    "linear": MaterialModel.kLinear,  # plain linear elasticity: wrong under rotation, for contrast
}


@dataclasses.dataclass
class DrakeEquilibrium:
    positions: np.ndarray  # (n, 3) world frame, same node order as the mesh
    sim_time_s: float
    wall_time_s: float
    last_motion_m: float  # largest vertex motion over the last window
    settled: bool


def blended_start(mesh_W: ObjectMesh, grasp: Grasp, X_WG_now: dict) -> np.ndarray:
    """Each node moved by a rigid motion interpolated between the two
    grippers' motions (screw-free: rotation by a fraction of the relative
    angle-axis, translation linearly) with the fraction growing along the
    line between the grasp points; the held nodes land exactly on their
    grippers. Bends and twists start smooth, with no element shrunk."""
    c = {s: grasp.X_WG[s].translation() for s in SIDES}
    axis = c["right"] - c["left"]
    w = np.clip((mesh_W.nodes - c["left"]) @ axis / (axis @ axis), 0.0, 1.0)
    rel = {s: X_WG_now[s] @ grasp.X_WG[s].inverse() for s in SIDES}
    R_l = rel["left"].rotation()
    aa = AngleAxis((R_l.inverse() @ rel["right"].rotation()).matrix())
    # R_l exp(w theta [k]x) p for every node at once (Rodrigues' formula)
    k, theta = np.asarray(aa.axis()), aa.angle()
    p = mesh_W.nodes
    kxp = np.cross(k, p)
    ang = (w * theta)[:, None]
    q = p * np.cos(ang) + kxp * np.sin(ang) + np.outer(p @ k, k) * (1 - np.cos(ang))
    x = (q @ R_l.matrix().T + (1 - w)[:, None] * rel["left"].translation()
         + w[:, None] * rel["right"].translation())
    held = holding_nodes(grasp, mesh_W.nodes)
    x[np.concatenate([held[s] for s in SIDES])] = holding_targets(grasp, mesh_W.nodes, held, X_WG_now)
    return x


def drake_equilibrium(
    mesh_W: ObjectMesh,
    grasp: Grasp,
    material: MaterialConfig,
    X_WG_now: dict,
    gravity: bool = False,
    material_model: str = "linear_corotated",
    time_step: float = 0.01,
    mass_damping: float = 30.0,
    tol_m: float = 2e-6,
    window_s: float = 0.1,
    max_time_s: float = 10.0,
) -> DrakeEquilibrium:
    """Drake's deformable solution for the object `mesh_W` (world frame, at
    rest at the grasp) with each gripper moved to X_WG_now[side]."""
    if material_model not in MATERIAL_MODELS:
        raise ValueError(f"unknown material_model '{material_model}'; choose one of {sorted(MATERIAL_MODELS)}")
    from shaping.sim.station import deformable_config  # one place maps MaterialConfig to Drake

    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(time_step=time_step, discrete_contact_approximation="sap"),
                                 builder)
    if not gravity:
        plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, 0.0])
    tmp = Path(tempfile.mkdtemp(prefix="shaping_validation_"))
    vtk = tmp / "object.vtk"
    write_vtk(vtk, mesh_W.nodes, mesh_W.tets)
    instance = GeometryInstance(RigidTransform(), Mesh(str(vtk)), "object")
    instance.set_proximity_properties(ProximityProperties())
    cfg = deformable_config(dataclasses.replace(material, mass_damping=mass_damping, stiffness_damping=0.0))
    cfg.set_material_model(MATERIAL_MODELS[material_model])
    dm = plant.mutable_deformable_model()
    body_id = dm.RegisterDeformableBody(instance, cfg, 1.0)
    instances = []
    for s in SIDES:
        # A fixed constraint needs a body with velocities, so each gripper
        # rides a prismatic joint that a stiff PD servo (implicit in SAP)
        # holds at zero: under the object's tens of newtons it moves
        # well under a micrometre.
        inst = plant.AddModelInstance(f"gripper_{s}")
        body = plant.AddRigidBody(f"gripper_{s}", inst, SpatialInertia.SolidBoxWithMass(0.5, 0.05, 0.05, 0.05))
        parent = plant.AddFrame(FixedOffsetFrame(f"hold_{s}", plant.world_frame(), X_WG_now[s]))
        joint = plant.AddJoint(PrismaticJoint(f"hold_{s}", parent, body.body_frame(), [1.0, 0.0, 0.0]))
        act = plant.AddJointActuator(f"hold_{s}", joint)
        act.set_controller_gains(PdControllerGains(p=1e8, d=1e5))
        instances.append(inst)
        # Body frame B = the displaced grasp frame; the rest mesh (frame A =
        # world) seen from B at the grasp: X_BA = X_WG^-1.
        box = grasp.box[s]
        dm.AddFixedConstraint(body_id, body, grasp.X_WG[s].inverse(), box.shape(), box.X_GB)
    plant.Finalize()
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    pctx = plant.GetMyMutableContextFromRoot(ctx)
    for inst in instances:
        plant.get_desired_state_input_port(inst).FixValue(pctx, np.zeros(2))
        plant.get_actuation_input_port(inst).FixValue(pctx, np.zeros(1))
    dm.SetPositions(pctx, body_id, np.asfortranarray(blended_start(mesh_W, grasp, X_WG_now).T))
    sim.Initialize()

    def positions():
        return np.asarray(dm.GetPositions(pctx, body_id)).T.copy()  # Drake keeps (3, n)

    t0 = time.perf_counter()
    x_prev = positions()
    motion = np.inf
    t = 0.0
    while t < max_time_s:
        t += window_s
        sim.AdvanceTo(t)
        x = positions()
        motion = float(np.linalg.norm(x - x_prev, axis=1).max())
        x_prev = x
        if motion < tol_m:
            break
    return DrakeEquilibrium(x_prev, t, time.perf_counter() - t0, motion, motion < tol_m)
