"""Rigid registration of a cloud onto a mesh's surface, which both sides
use: the cell model places its mesh on the first cloud, and the
controller's correction reports the ICP transform of every frame.

Point-to-plane ICP (Open3D) is singular along flat faces and its step can
fly off (11 m in a test): `robust_align` falls back to point-to-point, and
if that jumps too, to the identity (rejected).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
from pydrake.math import RigidTransform, RotationMatrix

from shaping.cell import _kernels
from shaping.cell.mesh import ObjectMesh

SURFACE_SPACING = 0.004  # a model surface is sampled about this densely [m]


@dataclasses.dataclass(frozen=True)
class AlignParams:
    """What an alignment needs: the ICP's correspondence distance and
    iterations, the fitness distance, and the largest motion believed."""

    fitness_distance: float = 0.005  # a cloud point closer than this to the surface is an inlier [m]
    icp_distance: float = 0.02  # correspondence distance while aligning [m]
    icp_iterations: int = 30
    max_translation: float = 0.03  # larger ICP motions are rejected [m]
    max_rotation_deg: float = 10.0
    method: str = "point_to_plane"  # or "point_to_point" (the fallback)


def surface_samples(vertices: np.ndarray, tris: np.ndarray, spacing: float,
                    seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Fixed random points on a triangle mesh, about one per spacing^2 and
    at least one per triangle: (triangle of each, barycentric weights
    (k, 3)). The same seed gives the same points."""
    v, tri = np.asarray(vertices, float), np.asarray(tris, np.int64)
    area = 0.5 * np.linalg.norm(np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]]), axis=1)
    counts = np.maximum(1, np.round(area / spacing ** 2)).astype(int)
    rng = np.random.default_rng(seed)
    tri_of = np.repeat(np.arange(len(tri)), counts)
    r1, r2 = rng.random((2, len(tri_of)))
    s = np.sqrt(r1)
    return tri_of, np.column_stack([1 - s, s * (1 - r2), s * r2])


class SurfaceSampler:
    """Fixed points on the visual mesh's triangles (about one per
    spacing^2, at least one per triangle), moving with the mesh through
    their barycentric coordinates; normals are the triangles'."""

    def __init__(self, mesh: ObjectMesh, spacing: float, seed: int = 0):
        self.mesh = mesh
        self.tri_of, self.w = surface_samples(mesh.visual_nodes, mesh.visual_tris, spacing, seed)
        self.tri_of = np.ascontiguousarray(self.tri_of, np.int64)
        self.w = np.ascontiguousarray(self.w, float)
        self._tris = np.ascontiguousarray(mesh.visual_tris, np.int64)

    def points_normals(self, visual_positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The samples (k, 3) on the mesh at these visual vertex positions,
        and their triangles' unit normals (k, 3) (a compiled loop,
        ``shaping.cell._kernels``)."""
        v = np.ascontiguousarray(visual_positions, float)
        if v.shape != (len(self.mesh.visual_nodes), 3):
            raise ValueError(f"expected visual positions of shape {(len(self.mesh.visual_nodes), 3)}, got {v.shape}")
        pts, nrm = np.empty((len(self.tri_of), 3)), np.empty((len(self.tri_of), 3))
        _kernels.samples_and_normals(v, self._tris, self.tri_of, self.w, pts, nrm)
        return pts, nrm


def open3d_cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, float))
    return pc


def icp_align(cloud: np.ndarray, surf_pts: np.ndarray, surf_normals: np.ndarray, p: AlignParams,
              init: np.ndarray | None = None, evaluate: bool = True) -> tuple[np.ndarray, float]:
    """Point-to-plane ICP of the cloud onto the model surface: the 4x4
    transform cloud -> model and the fitness at `fitness_distance` (NaN
    unless `evaluate`: a caller that judges the fitness itself skips a
    second nearest-neighbour pass)."""
    reg = o3d.pipelines.registration
    src, dst = open3d_cloud(cloud), open3d_cloud(surf_pts, surf_normals)
    init = np.eye(4) if init is None else init
    if p.method == "point_to_plane":
        est = reg.TransformationEstimationPointToPlane()
    elif p.method == "point_to_point":
        est = reg.TransformationEstimationPointToPoint()

    else:
        raise ValueError(f"unknown ICP method '{p.method}' (point_to_plane or point_to_point)")
    res = reg.registration_icp(src, dst, p.icp_distance, init, est,
                               reg.ICPConvergenceCriteria(max_iteration=p.icp_iterations))
    if not evaluate:
        return np.asarray(res.transformation), float("nan")
    ev = reg.evaluate_registration(src, dst, p.fitness_distance, res.transformation)
    return np.asarray(res.transformation), float(ev.fitness)


def robust_align(cloud: np.ndarray, surf_pts: np.ndarray, surf_normals: np.ndarray, p: AlignParams,
                 init: np.ndarray | None = None, evaluate: bool = True) -> tuple[np.ndarray, float, bool]:
    """ICP with the configured method; if that jumps, point-to-point; if that
    jumps too, the identity (rejected). Returns (T, fitness at T, rejected);
    the fitness is NaN unless `evaluate`."""
    T, fit = icp_align(cloud, surf_pts, surf_normals, p, init, evaluate)
    if _is_jump(T, p) and p.method != "point_to_point":
        T, fit = icp_align(cloud, surf_pts, surf_normals, dataclasses.replace(p, method="point_to_point"), init,
                           evaluate)
    if _is_jump(T, p) or not np.isfinite(T).all():
        return np.eye(4), (fitness(cloud, surf_pts, np.eye(4), p.fitness_distance) if evaluate else float("nan")), True
    return T, fit, False


def fitness(cloud: np.ndarray, surf_pts: np.ndarray, T: np.ndarray, distance: float) -> float:
    reg = o3d.pipelines.registration
    return float(reg.evaluate_registration(open3d_cloud(cloud), open3d_cloud(surf_pts), distance, T).fitness)


def _is_jump(T: np.ndarray, p: AlignParams) -> bool:
    angle = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1.0, 1.0)))
    return bool(np.linalg.norm(T[:3, 3]) > p.max_translation or angle > p.max_rotation_deg)


def signed_distances(points: np.ndarray, surface_points: np.ndarray, surface_normals: np.ndarray) -> np.ndarray:
    """Each point's signed distance to the plane of its nearest surface
    sample (positive outside, along the sample's normal)."""
    from scipy.spatial import cKDTree

    _, i = cKDTree(surface_points).query(points)
    return np.einsum("ij,ij->i", points - surface_points[i], surface_normals[i])


def smoothed_rms(values: np.ndarray, neighbours: np.ndarray) -> float:
    """The RMS of per-point values averaged over each point's neighbours
    (indices (k_points, k)): zero-mean noise falls by about sqrt(k), a
    smooth shape error stays."""
    return float(np.sqrt(np.mean(np.asarray(values)[neighbours].mean(axis=1) ** 2)))


def rigid_transform(T: np.ndarray) -> RigidTransform:
    """A 4x4 transform (ICP's) as a RigidTransform, its rotation
    re-orthonormalised (ICP's is orthonormal to rounding only)."""
    U, _, Vt = np.linalg.svd(np.asarray(T, float)[:3, :3])
    return RigidTransform(RotationMatrix(U @ Vt), np.asarray(T, float)[:3, 3])


class IcpMeasurement:
    """An ICP transform cloud -> model (4x4, eq. 10's T_i) measured when it
    is first read, not when it is asked for (`robust_align` then).

    The least-squares correction's ICP is only reported (`use_transform`
    off: a moved camera shows in it; nothing in the loop acts on it), so
    its pass keeps the inputs (at most `report_icp_points` cloud points and
    about `report_icp_targets` surface samples, copies) and the transform
    is computed on the first `matrix()`: by the servo in the frame only
    where it takes its error in the cloud's frame, and otherwise by the
    report after the run. That took it off the measurement's path: 2-8 ms
    of every pass where the fit fired (the point-to-plane ICP falls back to
    point-to-point on a rod, whose slide and twist it cannot see). The same
    inputs give the same transform whenever it is computed (to the bit at the
    controller's one Open3D thread). Once computed
    the inputs are dropped. Immutable to its readers: copies are the same
    object (Drake copies the abstract values it holds)."""

    __slots__ = ("_inputs", "_T", "_X")

    def __init__(self, T: np.ndarray | None = None, inputs: tuple | None = None):
        """`T` (4x4) where it is known; else `inputs` = (cloud points,
        surface samples, their normals, AlignParams) for `robust_align`."""
        if (T is None) == (inputs is None):
            raise ValueError("IcpMeasurement: a transform or the inputs to measure it, one of them")
        self._T = None if T is None else np.array(T, float)
        self._inputs, self._X = inputs, None

    @staticmethod
    def of(X: RigidTransform) -> "IcpMeasurement":
        """A transform already measured (the paper's correction, which uses it)."""
        out = IcpMeasurement(X.GetAsMatrix4())
        out._X = X
        return out

    @staticmethod
    def identity() -> "IcpMeasurement":
        return IcpMeasurement.of(RigidTransform())

    @property
    def measured(self) -> bool:
        """Whether the transform has been computed (instrumentation, tests)."""
        return self._T is not None

    def matrix(self) -> np.ndarray:
        """The transform (4x4, read-only), measured now if it was not yet."""
        if self._T is None:
            cloud, targets, normals, align = self._inputs
            self._T, _, _ = robust_align(cloud, targets, normals, align, evaluate=False)
            self._inputs = None
        self._T.flags.writeable = False
        return self._T

    def transform(self) -> RigidTransform:
        if self._X is None:
            self._X = rigid_transform(self.matrix())
        return RigidTransform(self._X)  # the caller's own

    def __deepcopy__(self, memo) -> "IcpMeasurement":
        return self

    def __reduce__(self):  # pickled measured
        return IcpMeasurement, (np.array(self.matrix()),)
