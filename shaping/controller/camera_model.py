"""The controller's model from the camera (`model_mesh: {from_camera: true}`).

The station's first frame and the measured joints (as a real cell gives
them) go to `shaping.controller.reconstruction`; its size becomes a catalogue mesh of
the scenario's kind (a rod's gmsh cylinder, a block's gmsh box; a foam
keeps its catalogue egg-crate), placed between the measured grasp frames,
and held by holding boxes sized for the measured section. The simulated
object is untouched. Scoring against the scenario's real size happens in
`reconstruction_report` (simulation only, keys `*_error`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pydrake.math import RigidTransform

from shaping.cell import objects
from shaping.cell.model import CellModel
from shaping.cell.config import Scenario
from shaping.cell.grasp import Grasp, compute_grasp, forward_kinematics
from shaping.cell.poses import SIDES
from shaping.cell.mesh import ObjectMesh
from shaping.controller.reconstruction import (
    Reconstruction,
    ReconstructionError,
    ReconstructionParams,
    reconstruct,
)
from shaping.cell.images import depth_array, rgb_array


def first_frame(station, cell: CellModel, context=None):
    """The camera's first frame and both grasp frames from the measured
    joints, at the station's initial state (or in `context`)."""
    ctx = context if context is not None else station.CreateDefaultContext()
    cam = cell.camera_name
    rgb = rgb_array(station.GetOutputPort(f"{cam}.rgb_image").Eval(ctx))
    depth = depth_array(station.GetOutputPort(f"{cam}.depth_image").Eval(ctx))
    q = np.concatenate([station.GetOutputPort(f"iiwa_{s}.position_measured").Eval(ctx) for s in SIDES])
    X_WG = forward_kinematics(cell.arms_plant, cell.arms_plant.CreateDefaultContext(), q)
    return rgb, depth, X_WG


def _wave(scenario: Scenario):
    s = objects.resolve_size(scenario.object.kind, scenario.object.size())
    return (s["wave_amplitude"], s["wave_length"]) if "wave_amplitude" in s else None


def reconstruct_at_station(station, cell: CellModel, scenario: Scenario, frame=None) -> Reconstruction:
    """The reconstruction of the station's first frame (`frame`, from
    `first_frame`, when the caller has it already: rendering it costs)."""
    kind = scenario.object.kind
    if objects.expected_class(kind) is None:
        raise ReconstructionError(f"the camera builds models of rods (foam_noodle, rope) and blocks (sponge, "
                                  f"thin_convoluted_foam, convoluted_foam), not of a {kind}")
    rgb, depth, X_WG = frame if frame is not None else first_frame(station, cell)
    params = ReconstructionParams(depth_noise_at_1m=scenario.vision.expected_depth_noise_at_1m)
    return reconstruct(rgb, depth, cell.camera_info, cell.X_WC, X_WG, scenario.grasp.depth,
                       expect=objects.expected_class(scenario.object.kind), wave=_wave(scenario), params=params)


def model_size(rec: Reconstruction, scenario: Scenario) -> dict:
    """Catalogue size parameters of the model: the measured ones, and a
    foam's wave from its catalogue kind."""
    size = dict(rec.size())
    wave = _wave(scenario)
    if wave is not None:
        size["wave_amplitude"], size["wave_length"] = wave
    return size


def controller_model(rec: Reconstruction, scenario: Scenario, X_WG: dict) -> tuple[ObjectMesh, ObjectMesh, Grasp]:
    """The model mesh in its own frame and in the world (at rest between
    the measured grasp frames), and the controller's grasp (the measured
    frames, holding boxes for the measured section)."""
    cfg = scenario.model_mesh
    if rec.kind == "rod":
        # the model starts from its rest shape between the grippers: a rod held bent would start wrong
        a, b = X_WG["left"].translation(), X_WG["right"].translation()
        ab = (b - a) / np.linalg.norm(b - a)
        rel = rec.centreline_W - a
        off = np.linalg.norm(rel - np.outer(rel @ ab, ab), axis=1).max()
        limit = max(2.0 * rec.radius, 0.01)
        if off > limit:
            raise ReconstructionError(
                f"the rod is held bent ({100 * off:.1f} cm off the line between the grippers, at most "
                f"{100 * limit:.1f} cm): the controller's model starts from the rest shape, so straighten it "
                f"first (--reconstruct measures a bent rod)")
    mesh_O = objects.make_object_mesh(scenario.object.kind, model_size(rec, scenario), target_nodes=cfg.target_nodes,
                                      element_size=cfg.element_size, visual_refinement=cfg.visual_refinement)
    lo, hi = mesh_O.extent()
    centre = 0.5 * (lo + hi)
    # the grasp points sit at the section's centre (compute_grasp): put that centre on the grippers' line
    X_WO = rec.X_WO @ RigidTransform([-centre[0], 0.0, -centre[2]])
    boxes = compute_grasp(mesh_O, X_WO, scenario.grasp).box
    mesh_W = mesh_O.transformed(X_WO.rotation().matrix(), X_WO.translation())
    return mesh_O, mesh_W, Grasp(X_WG=dict(X_WG), box=boxes)


def apply_to_cell(cell: CellModel, scenario: Scenario, frame) -> tuple[CellModel, Reconstruction, np.ndarray]:
    """Reconstructs the object on the first frame (`first_frame`) and gives
    the controller that model: the cell's model mesh and grasp are
    replaced. Also returns, for simulation scoring only, the model's nodes
    as points of the real object in its frame (scaled by the ratio of the
    scenario's size to the measured one)."""
    rec = reconstruct_at_station(None, cell, scenario, frame)
    mesh_O, mesh_W, grasp = controller_model(rec, scenario, frame[2])
    true = objects.resolve_size(scenario.object.kind, scenario.object.size())
    est = model_size(rec, scenario)
    if rec.kind == "rod":
        scale = np.array([true["radius"] / est["radius"], true["length"] / est["length"], true["radius"] / est["radius"]])
    else:
        scale = np.array([true["width"] / est["width"], true["length"] / est["length"],
                          true["thickness"] / est["thickness"]])
    placement = dict(cell.placement, source=cell.placement.get("source", "") + "+camera_reconstruction")
    return dataclasses.replace(cell, model_mesh=mesh_W, grasp=grasp, placement=placement), rec, mesh_O.nodes * scale


def reconstruction_report(rec: Reconstruction, scenario: Scenario | None = None) -> dict:
    """The report's `reconstruction`; with the scenario (simulation: its
    object is the truth) the relative errors too."""
    out = rec.report()
    if scenario is None:
        return out
    true = objects.resolve_size(scenario.object.kind, scenario.object.size())
    out["length_error"] = rec.length / true["length"] - 1.0
    if rec.kind == "rod":
        out["radius_error"] = rec.radius / true["radius"] - 1.0
    else:
        t = np.array([true["width"], true["length"], true["thickness"]])
        out["size_error"] = (np.array([rec.width, rec.length, rec.thickness]) / t - 1.0).tolist()
    return out
