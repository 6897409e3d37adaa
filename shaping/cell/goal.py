"""Goal shapes: what the user wants the object to look like, as the points
of its surface in the world frame.

A goal comes from a file: a point cloud (PLY or PCD as Open3D reads them,
or an NPY array of shape (k, 3)), a surface mesh (OBJ, PLY, STL as Open3D
reads them) or a tet mesh (legacy VTK, its boundary), in the world frame or
in the camera's (`frame: camera`, with the scenario's camera pose). A mesh
is sampled on its surface, about one point per 4 mm x 4 mm, with a fixed
seed, so the same file always gives the same goal. A goal may be whole or
partial (one view of it): the controller judges what the camera can see
of it.

A taught goal (`python -m shaping.teach`) is a PLY of the object's fused
cloud with a YAML beside it saying what it was taught with: the gripper
poses (where the target fit starts) and, in simulation only, the plant's
true shape (`ground_truth_file`, for scoring; the controller never reads
it).

Every problem with a goal file is a `GoalError` that names the file and
the problem: missing, unreadable, empty, non-finite, too few points, or
too far from where the object is held to be reachable.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import yaml
from pydrake.math import RigidTransform, RollPitchYaw

from shaping.cell.config import ScenarioError
from shaping.cell.mesh import MeshError, boundary_triangles, read_vtk
from shaping.cell.poses import SIDES
from shaping.cell.registration import SURFACE_SPACING, surface_samples

MIN_POINTS = 300  # fewer cannot say what shape the object has
MAX_POINTS = 20000  # a denser goal is thinned to about this many (a fixed subset)
CLOUD_SUFFIXES = (".ply", ".pcd", ".npy")
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".vtk")


class GoalError(ScenarioError):
    """A goal file that cannot be a goal: the message names it and why (bad
    input, as a bad scenario is)."""


@dataclasses.dataclass(frozen=True)
class GoalShape:
    kind: str  # "point_cloud", "mesh" or "taught"
    source: str  # the file it came from
    points_W: np.ndarray  # (k, 3) points of the goal's surface, world frame
    X_WG: dict | None = None  # taught: side -> RigidTransform, the gripper poses it was taught at
    # taught in simulation only: the plant's true deformed vertices (world), for scoring
    sim_ground_truth_W: np.ndarray | None = None

    @property
    def num_points(self) -> int:
        return len(self.points_W)


def _transform(points: np.ndarray, X: RigidTransform) -> np.ndarray:
    return points @ X.rotation().matrix().T + X.translation()


def _checked(points, path: Path) -> np.ndarray:
    p = np.asarray(points, float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GoalError(f"goal file {path}: expected points of shape (k, 3), got {p.shape}")
    if len(p) == 0:
        raise GoalError(f"goal file {path}: it holds no points")
    if not np.isfinite(p).all():
        bad = int((~np.isfinite(p).all(axis=1)).sum())
        raise GoalError(f"goal file {path}: {bad} of its {len(p)} points are not finite")
    if len(p) < MIN_POINTS:
        raise GoalError(f"goal file {path}: {len(p)} points; a goal needs at least {MIN_POINTS} to say what shape "
                        f"the object has")
    if len(p) > MAX_POINTS:
        p = p[np.random.default_rng(0).choice(len(p), MAX_POINTS, replace=False)]
    return p


def _exists(path: Path) -> Path:
    if path.is_dir():
        raise GoalError(f"goal file {path} is a directory")
    if not path.exists():
        raise GoalError(f"goal file {path} does not exist")
    if not path.is_file():
        raise GoalError(f"goal file {path} is not a regular file")
    return path


def read_point_cloud(path: Path) -> np.ndarray:
    """The points of a PLY, PCD or NPY point cloud, as the file has them."""
    path = _exists(Path(path))
    suffix = path.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise GoalError(f"goal file {path}: a point cloud is PLY, PCD or NPY, not '{suffix}'")
    if suffix == ".npy":
        try:
            return np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise GoalError(f"goal file {path}: not a NumPy array file ({e})") from None
    import open3d as o3d

    with open(path, "rb") as f:
        head = f.read(3)
    if suffix == ".ply" and head != b"ply":
        raise GoalError(f"goal file {path}: not a PLY file (it does not start with 'ply')")
    cloud = o3d.io.read_point_cloud(str(path), format="auto")
    return np.asarray(cloud.points)


def read_mesh_surface(path: Path, spacing: float = SURFACE_SPACING) -> np.ndarray:
    """Points on a mesh's surface (OBJ, PLY, STL; VTK tet meshes by their
    boundary), about one per spacing^2, fixed by a seed."""
    path = _exists(Path(path))
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise GoalError(f"goal file {path}: a goal mesh is OBJ, PLY, STL or VTK, not '{suffix}'")
    if suffix == ".vtk":
        try:
            nodes, tets = read_vtk(path)
        except MeshError as e:
            raise GoalError(f"goal file {path}: {e}") from None
        verts, tris = nodes, boundary_triangles(tets, nodes)
    else:
        import open3d as o3d

        mesh = o3d.io.read_triangle_mesh(str(path))
        verts, tris = np.asarray(mesh.vertices, float), np.asarray(mesh.triangles, np.int64)
    if len(tris) == 0 or len(verts) == 0:
        raise GoalError(f"goal file {path}: no triangles (is it a mesh? a point cloud goes under point_cloud:)")
    if not np.isfinite(verts).all():
        raise GoalError(f"goal file {path}: its vertices are not all finite")
    tri_of, w = surface_samples(verts, tris, spacing)
    return np.einsum("kj,kji->ki", w, verts[tris[tri_of]])


def _pose(d: dict, where: str) -> RigidTransform:
    try:
        p = np.asarray(d["translation"], float)
        rpy = np.asarray(d.get("rpy_deg", [0.0, 0.0, 0.0]), float)
    except (KeyError, TypeError, ValueError) as e:
        raise GoalError(f"{where}: a pose is {{translation: [x, y, z], rpy_deg: [r, p, y]}} ({e})") from None
    if p.shape != (3,) or rpy.shape != (3,) or not (np.isfinite(p).all() and np.isfinite(rpy).all()):
        raise GoalError(f"{where}: a pose needs 3 finite translation and 3 finite rpy_deg values")
    return RigidTransform(RollPitchYaw(np.radians(rpy)), p)


def pose_dict(X: RigidTransform) -> dict:
    """A pose as the taught goal's YAML writes it."""
    return {"translation": [float(v) for v in X.translation()],
            "rpy_deg": [float(v) for v in np.degrees(RollPitchYaw(X.rotation()).vector())]}


def read_taught(path: Path) -> GoalShape:
    """A taught goal: its YAML (`path`, or the YAML beside a PLY)."""
    path = Path(path)
    meta = path if path.suffix.lower() in (".yaml", ".yml") else path.with_suffix(".yaml")
    _exists(meta)
    try:
        d = yaml.safe_load(meta.read_text())
    except yaml.YAMLError as e:
        raise GoalError(f"taught goal {meta}: malformed YAML ({e})") from None
    if not isinstance(d, dict) or "points_file" not in d:
        raise GoalError(f"taught goal {meta}: expected a mapping with points_file, gripper_poses, frame")
    unknown = set(d) - {"points_file", "gripper_poses", "frame", "ground_truth_file", "camera_pose", "frames_fused",
                        "scenario"}
    if unknown:
        raise GoalError(f"taught goal {meta}: unknown keys {sorted(unknown)}")
    if d.get("frame", "world") != "world":
        raise GoalError(f"taught goal {meta}: a taught goal is recorded in the world frame")
    points = _checked(read_point_cloud(meta.parent / d["points_file"]), meta.parent / d["points_file"])
    X = None
    if d.get("gripper_poses") is not None:
        g = d["gripper_poses"]
        if not isinstance(g, dict) or set(g) != set(SIDES):
            raise GoalError(f"taught goal {meta}: gripper_poses names left and right")
        X = {s: _pose(g[s], f"taught goal {meta}: gripper_poses.{s}") for s in SIDES}
    truth = None
    if d.get("ground_truth_file"):
        truth = np.load(meta.parent / d["ground_truth_file"], allow_pickle=False).reshape(-1, 3)
    return GoalShape("taught", str(meta), points, X, truth)


def load_goal(target, X_WC: RigidTransform, object_position, reach: float = 0.6) -> GoalShape | None:
    """The goal a target names (`point_cloud`, `mesh` or `taught`), None
    for a target of gripper displacements. `frame: camera` reads the file
    in the camera's frame (X_WC). A goal whose points lie farther than
    `reach` [m] from where the object is held is refused: the arms cannot
    take the object there."""
    files = [(k, getattr(target, k)) for k in ("point_cloud", "mesh", "taught") if getattr(target, k)]
    if not files:
        return None
    kind, name = files[0]
    path = Path(name)
    if kind == "taught":
        goal = read_taught(path)
    else:
        raw = read_point_cloud(path) if kind == "point_cloud" else read_mesh_surface(path)
        points = _checked(raw, path)
        if target.frame == "camera":
            points = _transform(points, X_WC)
        goal = GoalShape(kind, str(path), points)
    centre = np.asarray(object_position, float)
    far = float(np.max(np.linalg.norm(goal.points_W - centre, axis=1)))
    if far > reach:
        raise GoalError(f"goal file {goal.source}: its points reach {far:.2f} m from where the object is held "
                        f"({centre.round(3).tolist()}); the arms can take it at most {reach:.2f} m from there "
                        f"(is it in the {target.frame} frame? in millimetres?)")
    return goal
