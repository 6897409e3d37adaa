"""Rendered views with known answers, for the reconstruction's tests and
its benchmark (simulation only: nothing of the controller imports this).

A surface (a tube around any centreline, or a catalogue object's visual
mesh) is rendered rigid by Drake's VTK engine from the scenario's camera,
with both green grippers welded where they would hold it and the table
behind, then degraded by the D435-like depth noise (`perception.noisy_depth`).
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

import numpy as np
from pydrake.geometry import MakeRenderEngineVtk, Mesh, RenderEngineVtkParams
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import RgbdSensor

from shaping.cell.config import Scenario
from shaping.cell.grasp import R_OG, add_models_package, resolve_url
from shaping.cell.poses import SIDES
from shaping.cell.mesh import write_obj
from shaping.sim.camera import DepthNoiseParams, noisy_depth

GRASP_Z_IN_BODY = 0.08  # the grasp frame in the gripper body (models/green_gripper.sdf)


def arc_centreline(length: float, bend_deg: float, centre, axis_W=(0.0, 1.0, 0.0), bend_towards=(1.0, 0.0, 0.0),
                   num: int = 400) -> np.ndarray:
    """Points (num, 3) from the left end to the right end of a circular arc
    of the given length, its chord's midpoint at `centre`, running along
    -axis_W and bowing toward `bend_towards` (0 deg: straight)."""
    a = np.asarray(axis_W, float)
    a /= np.linalg.norm(a)
    b = np.asarray(bend_towards, float)
    b = b - (b @ a) * a
    b /= np.linalg.norm(b)
    s = np.linspace(-0.5, 0.5, num) * length
    th = np.radians(bend_deg)
    if abs(th) < 1e-9:
        pts = -s[:, None] * a
    else:
        R = length / th
        phi = s / R
        pts = -R * np.sin(phi)[:, None] * a + (R * (np.cos(phi) - np.cos(th / 2)))[:, None] * b  # ends on the chord
    return pts + np.asarray(centre, float)


def frames_along(c: np.ndarray, x0) -> np.ndarray:
    """Object frames (k, 3, 3) along a centreline: y_O toward the left end
    (-tangent), x_O transported from x0 without twist."""
    t = np.gradient(c, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    x = np.asarray(x0, float)
    out = np.empty((len(c), 3, 3))
    for i in range(len(c)):
        y = -t[i]
        x = x - (x @ y) * y
        x /= np.linalg.norm(x)
        out[i] = np.column_stack([x, y, np.cross(x, y)])
    return out


def tube_surface(c: np.ndarray, radius: float, x0=(1.0, 0.0, 0.0), sides: int = 64):
    """A closed triangle surface (vertices, triangles) of a tube of the given
    radius around the centreline, with flat caps, outward normals."""
    F = frames_along(c, x0)
    ang = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.stack([np.cos(ang), np.zeros(sides), np.sin(ang)], axis=1) * radius  # in (x_O, y_O, z_O)
    verts = (c[:, None, :] + np.einsum("kij,sj->ksi", F, ring)).reshape(-1, 3)
    k = len(c)
    tris = []
    for i in range(k - 1):
        a0, b0 = i * sides, (i + 1) * sides
        j = np.arange(sides)
        jn = (j + 1) % sides
        tris.append(np.column_stack([a0 + j, b0 + j, a0 + jn]))
        tris.append(np.column_stack([a0 + jn, b0 + j, b0 + jn]))
    verts = np.vstack([verts, c[0], c[-1]])
    c0, c1 = len(verts) - 2, len(verts) - 1
    j = np.arange(sides)
    jn = (j + 1) % sides
    tris.append(np.column_stack([np.full(sides, c0), j, jn]))
    last = (k - 1) * sides
    tris.append(np.column_stack([np.full(sides, c1), last + jn, last + j]))
    tris = np.vstack(tris)
    # outward: the first ring's triangle normal should point away from the axis
    v = verts[tris[0]]
    n = np.cross(v[1] - v[0], v[2] - v[0])
    if n @ (v.mean(axis=0) - c[0]) < 0:
        tris = tris[:, [0, 2, 1]]
    return verts, tris


def grasps_on_curve(c: np.ndarray, grasp_depth: float, x0=(1.0, 0.0, 0.0)) -> dict:
    """Both grasp frames on a centreline (left end first): at grasp_depth/2
    from each end, approach axis into the object, as shaping.cell.grasp puts them."""
    F = frames_along(c, x0)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))]
    out = {}
    for side, arc in (("left", 0.5 * grasp_depth), ("right", s[-1] - 0.5 * grasp_depth)):
        i = int(np.clip(np.searchsorted(s, arc), 0, len(c) - 1))
        p = np.array([np.interp(arc, s, c[:, k]) for k in range(3)])
        out[side] = RigidTransform(RotationMatrix(F[i]) @ R_OG[side], p)
    return out


@dataclasses.dataclass
class View:
    rgb: np.ndarray
    depth: np.ndarray
    info: object
    X_WC: RigidTransform
    X_WG: dict


# the colour's supersampling for a lens blur (odd: a pixel's centre is one of its samples, for the depth)
SUPERSAMPLE = 5


def render(vertices: np.ndarray, triangles: np.ndarray, rgba, X_WG: dict, scenario: Scenario | None = None,
           noise: DepthNoiseParams | None = DepthNoiseParams(), table: bool = True, blur_px: float = 0.0) -> View:
    """Renders the surface (world frame) with the grippers at X_WG from the
    scenario's camera (default: the default scenario's). `blur_px`: a lens
    blur of the colour image, the Gaussian's standard deviation [px] (a
    render's edges are hard, a real lens's are not). A blur of the rendered
    image would only smear whole pixels: the colour is rendered at
    `SUPERSAMPLE` times the resolution, blurred there and averaged down
    over each pixel's area, so an edge pixel's colour holds how much of
    it the object covers, as a real sensor's does. The depth stays the
    render's at each pixel's centre (a depth camera does not average
    across an edge)."""
    from shaping.cell.model import camera_intrinsics
    from shaping.cell.poses import camera_pose
    from shaping.sim.station import camera_config

    scenario = scenario or Scenario()
    builder = DiagramBuilder()
    plant, sg = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.0), builder)
    parser = Parser(plant)
    add_models_package(parser)
    parser.SetAutoRenaming(True)
    X_GB = RigidTransform([0.0, 0.0, -GRASP_Z_IN_BODY])
    for side in SIDES:
        inst = parser.AddModels(resolve_url("package://shaping_models/green_gripper.sdf"))[0]
        plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("gripper_body", inst), X_WG[side] @ X_GB)
    if table:
        t = parser.AddModels(resolve_url("package://shaping_models/table.sdf"))[0]
        plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("table_top", t), RigidTransform([0.45, 0, -0.025]))
    path = Path(tempfile.mkdtemp(prefix="shaping_view_")) / "object.obj"
    write_obj(path, vertices, triangles)
    plant.RegisterVisualGeometry(plant.world_body(), RigidTransform(), Mesh(str(path)), "object", np.asarray(rgba))
    plant.Finalize()
    sg.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    cfg = camera_config(scenario)
    k = SUPERSAMPLE if blur_px > 0.0 else 1
    if k > 1:  # the same camera at k times the pixels (VTK's principal point is OpenCV's + 0.5: it scales by k)
        cfg.width, cfg.height = k * cfg.width, k * cfg.height
        cfg.focal = type(cfg.focal)(x=k * scenario.camera.fx, y=k * scenario.camera.fy)
        cfg.center_x, cfg.center_y = k * cfg.center_x, k * cfg.center_y
    color, depth_cam = cfg.MakeCameras()
    X_WC = camera_pose(scenario.camera)
    sensor = builder.AddSystem(RgbdSensor(sg.world_frame_id(), X_WC, color, depth_cam))
    builder.Connect(sg.get_query_output_port(), sensor.query_object_input_port())
    diagram = builder.Build()
    ctx = diagram.CreateDefaultContext()
    sctx = sensor.GetMyContextFromRoot(ctx)
    rgb = np.array(sensor.color_image_output_port().Eval(sctx).data, copy=True)[:, :, :3]
    d = np.array(sensor.depth_image_32F_output_port().Eval(sctx).data, copy=True)[:, :, 0]
    if k > 1:
        import cv2

        h, w = scenario.camera.height, scenario.camera.width
        blurred = cv2.GaussianBlur(rgb.astype(np.float32), (0, 0), sigmaX=k * float(blur_px),
                                   borderType=cv2.BORDER_REPLICATE)
        rgb = np.clip(np.rint(cv2.resize(blurred, (w, h), interpolation=cv2.INTER_AREA)), 0, 255).astype(np.uint8)
        d = np.ascontiguousarray(d[(k - 1) // 2::k, (k - 1) // 2::k][:h, :w])  # each pixel's centre
    if noise is not None:
        d = noisy_depth(d, noise, np.random.default_rng(noise.seed))
    return View(np.ascontiguousarray(rgb), d, camera_intrinsics(scenario.camera), X_WC, X_WG)
