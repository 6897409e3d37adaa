"""Vision-based correction of the FEM model (paper: eq. 10-12, Fig. 8, 9, 19).

Point-to-plane ICP (Open3D) aligns the camera's cloud of the object with
the model's predicted surface; the fitness (eq. 10) is the fraction of
cloud points within `fitness_distance` of that surface after alignment
(Open3D's definition: inliers over the cloud's points). Below the
threshold, the farthest cloud point from the model (eq. 11, by
nearest-neighbour pairing with the visual mesh nodes) pulls the slice of
tet nodes within 0.01 m of the plane through its paired node, normal to
the grippers' axis (eq. 12), by the gap, through the FEM; when the slice
meets a gripper's holding nodes, that gripper's holding nodes move instead
(Fig. 19). This repeats until the fitness passes or `max_corrections`.

Corrections are recomputed at every iteration from the model's fresh
prediction (nothing accumulates between iterations), so a correction that
was right once cannot drag the model later. An empty or tiny cloud leaves
the prediction as it is (status `no_cloud`); an ICP that moves the cloud
more than `max_translation` / `max_rotation_deg` is a jump, not an
alignment, and is rejected (status `icp_rejected`): the prediction is used
uncorrected and the transform is the identity.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np
import open3d as o3d
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem

from shaping.estimator import ShapeCorrection
from shaping.grasp import SIDES
from shaping.mesh import ObjectMesh

STATUS = ("aligned", "corrected", "max_corrections", "no_cloud", "icp_rejected")


@dataclasses.dataclass(frozen=True)
class IcpParams:
    fitness_threshold: float = 0.8
    fitness_distance: float = 0.005  # a cloud point closer than this to the model surface is an inlier [m]
    icp_distance: float = 0.02  # correspondence distance while aligning [m]
    icp_iterations: int = 30
    max_corrections: int = 5
    slice_halfwidth: float = 0.01  # eq. 12 [m]
    max_translation: float = 0.03  # larger ICP motions are rejected [m]
    max_rotation_deg: float = 10.0
    min_points: int = 50
    surface_spacing: float = 0.003  # model surface sampled about this densely [m]
    method: str = "point_to_point"  # or "point_to_plane" (the paper's; see the module doc)


@dataclasses.dataclass
class IcpResult:
    corrected: np.ndarray  # (n, 3) tet node positions
    X_MC: RigidTransform  # ICP transform T: cloud -> model (eq. 10's T_i)
    fitness: float  # after the last correction
    initial_fitness: float
    corrections: int
    status: str
    correction: ShapeCorrection


class SurfaceSampler:
    """Fixed points on the visual mesh's triangles (about one per
    spacing^2, at least one per triangle), moving with the mesh through
    their barycentric coordinates; normals are the triangles'."""

    def __init__(self, mesh: ObjectMesh, spacing: float, seed: int = 0):
        self.mesh = mesh
        tri = mesh.visual_tris
        v = mesh.visual_nodes
        area = 0.5 * np.linalg.norm(np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]]), axis=1)
        counts = np.maximum(1, np.round(area / spacing ** 2)).astype(int)
        rng = np.random.default_rng(seed)
        self.tri_of = np.repeat(np.arange(len(tri)), counts)
        r1, r2 = rng.random((2, len(self.tri_of)))
        s = np.sqrt(r1)
        self.w = np.column_stack([1 - s, s * (1 - r2), s * r2])

    def points_normals(self, visual_positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v = visual_positions[self.mesh.visual_tris]  # (t, 3, 3)
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-15)
        vt = v[self.tri_of]
        return np.einsum("kj,kji->ki", self.w, vt), n[self.tri_of]


def _cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, float))
    return pc


def icp_align(cloud: np.ndarray, surf_pts: np.ndarray, surf_normals: np.ndarray, p: IcpParams,
              init: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Point-to-plane ICP of the cloud onto the model surface: the 4x4
    transform cloud -> model and the fitness at `fitness_distance`."""
    reg = o3d.pipelines.registration
    src, dst = _cloud(cloud), _cloud(surf_pts, surf_normals)
    init = np.eye(4) if init is None else init
    if p.method == "point_to_plane":
        est = reg.TransformationEstimationPointToPlane()
    elif p.method == "point_to_point":
        est = reg.TransformationEstimationPointToPoint()
    else:
        raise ValueError(f"unknown ICP method '{p.method}' (point_to_point or point_to_plane)")
    res = reg.registration_icp(src, dst, p.icp_distance, init, est,
                               reg.ICPConvergenceCriteria(max_iteration=p.icp_iterations))
    ev = reg.evaluate_registration(src, dst, p.fitness_distance, res.transformation)
    return np.asarray(res.transformation), float(ev.fitness)


def fitness(cloud: np.ndarray, surf_pts: np.ndarray, T: np.ndarray, distance: float) -> float:
    reg = o3d.pipelines.registration
    return float(reg.evaluate_registration(_cloud(cloud), _cloud(surf_pts), distance, T).fitness)


def farthest_pair(cloud: np.ndarray, nodes: np.ndarray) -> tuple[np.ndarray, int, float]:
    """Eq. 11: pair each cloud point with its nearest visual node; the pair
    farthest apart. Returns (p*, index of n*, distance)."""
    d = np.asarray(_cloud(cloud).compute_point_cloud_distance(_cloud(nodes)))
    k = int(np.argmax(d))
    tree = o3d.geometry.KDTreeFlann(_cloud(nodes))
    _, idx, _ = tree.search_knn_vector_3d(cloud[k], 1)
    return cloud[k], int(idx[0]), float(d[k])


def correction_slice(x: np.ndarray, n_star: np.ndarray, axis: np.ndarray, halfwidth: float) -> np.ndarray:
    """Eq. 12: tet nodes within halfwidth of the plane through n* normal to the axis."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.flatnonzero(np.abs((x - n_star) @ a) <= halfwidth)


def _is_jump(T: np.ndarray, p: IcpParams) -> bool:
    angle = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1.0, 1.0)))
    return bool(np.linalg.norm(T[:3, 3]) > p.max_translation or angle > p.max_rotation_deg)


Predictor = Callable[[dict, ShapeCorrection], np.ndarray]  # (X_WE, correction) -> tet positions (n, 3)


def correct_shape(x_pred: np.ndarray, cloud: np.ndarray, X_WE: dict, mesh: ObjectMesh, holding: dict,
                  sampler: SurfaceSampler, predict: Predictor, p: IcpParams) -> IcpResult:
    """The ICP alignment and correction loop (see the module doc)."""
    none = ShapeCorrection()
    if cloud is None or len(cloud) < p.min_points:
        return IcpResult(x_pred, RigidTransform(), float("nan"), float("nan"), 0, "no_cloud", none)
    pts, nrm = sampler.points_normals(mesh.visual_positions(x_pred))
    T, fit = icp_align(cloud, pts, nrm, p)
    if _is_jump(T, p):
        return IcpResult(x_pred, RigidTransform(), fitness(cloud, pts, np.eye(4), p.fitness_distance), fit, 0,
                         "icp_rejected", none)
    first = fit
    x, corr, n_corr = x_pred, none, 0
    axis = X_WE["left"].translation() - X_WE["right"].translation()
    while fit < p.fitness_threshold and n_corr < p.max_corrections:
        aligned = cloud @ T[:3, :3].T + T[:3, 3]
        vis = mesh.visual_positions(x)
        p_star, k, _ = farthest_pair(aligned, vis)
        n_star = vis[k]
        sl = correction_slice(x, n_star, axis, p.slice_halfwidth)
        gap = p_star - n_star
        hit = [i for i, s in enumerate(SIDES) if np.intersect1d(sl, holding[s]).size]
        if hit:  # Fig. 19: the gripper's own particle carries the correction
            off = np.zeros((2, 3))
            off[hit[0]] = gap
            step = ShapeCorrection(holding_offsets=off)
        else:
            step = ShapeCorrection.translated_slice(sl, x, gap)
        corr = corr.combined(step)
        x = predict(X_WE, corr)
        n_corr += 1
        pts, nrm = sampler.points_normals(mesh.visual_positions(x))
        T, fit = icp_align(cloud, pts, nrm, p, init=T)
        if _is_jump(T, p):
            T = np.eye(4)
            fit = fitness(cloud, pts, T, p.fitness_distance)
    if n_corr == 0:
        status = "aligned"
    else:
        status = "corrected" if fit >= p.fitness_threshold else "max_corrections"
    return IcpResult(x, RigidTransform(_rotation(T), T[:3, 3]), fit, first,
                     n_corr, status, corr)


def _rotation(T: np.ndarray) -> RotationMatrix:
    U, _, Vt = np.linalg.svd(T[:3, :3])  # re-orthonormalise what ICP returned
    return RotationMatrix(U @ Vt)


class IcpCorrection(LeafSystem):
    """The model's predicted mesh corrected by the camera's cloud (see the
    module doc). `predict` solves the FEM model at the measured gripper
    poses with a correction (the estimator's `predict`).

    .. pydrake_system::

        name: IcpCorrection
        input_ports:
        - tet_positions
        - X_WE_left
        - X_WE_right
        - point_cloud_W
        output_ports:
        - corrected_positions
        - X_MC
        - quality

    X_MC is the ICP transform from the cloud to the model (eq. 28's T_i);
    quality is [fitness, corrections, status index in STATUS].
    """

    def __init__(self, mesh: ObjectMesh, holding: dict, predict: Predictor, params: IcpParams = IcpParams()):
        super().__init__()
        self.mesh, self.holding, self.params = mesh, holding, params
        self._predict = predict
        self.sampler = SurfaceSampler(mesh, params.surface_spacing)
        n = mesh.num_nodes
        self._x = self.DeclareVectorInputPort("tet_positions", 3 * n)
        self._X = [self.DeclareAbstractInputPort(f"X_WE_{s}", AbstractValue.Make(RigidTransform())) for s in SIDES]
        self._pc = self.DeclareAbstractInputPort("point_cloud_W", AbstractValue.Make(np.zeros((0, 3))))
        self._result = self.DeclareCacheEntry(
            "icp_result", lambda: AbstractValue.Make(IcpResult(mesh.nodes, RigidTransform(), 0.0, 0.0, 0, "aligned",
                                                               ShapeCorrection())),
            self._calc, prerequisites_of_calc={self.all_input_ports_ticket()})
        self.DeclareVectorOutputPort("corrected_positions", 3 * n,
                                     lambda c, o: o.SetFromVector(self._get(c).corrected.ravel()),
                                     prerequisites_of_calc={self._result.ticket()})
        self.DeclareAbstractOutputPort("X_MC", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(self._get(c).X_MC),
                                       prerequisites_of_calc={self._result.ticket()})
        self.DeclareVectorOutputPort(
            "quality", 3, lambda c, o: o.SetFromVector(self._quality(self._get(c))),
            prerequisites_of_calc={self._result.ticket()})
        self.correct_ms: list[float] = []  # instrumentation: time per correction pass

    @staticmethod
    def _quality(r: IcpResult) -> np.ndarray:
        return np.array([r.fitness, r.corrections, STATUS.index(r.status)], float)

    def _get(self, context) -> IcpResult:
        return self._result.Eval(context)

    def _calc(self, context, value):
        t0 = time.perf_counter()
        x = self._x.Eval(context).reshape(-1, 3)
        X = {s: RigidTransform(p.Eval(context)) for s, p in zip(SIDES, self._X)}
        cloud = np.asarray(self._pc.Eval(context))
        if not np.isfinite(x).all():  # no model shape: nothing to correct
            value.set_value(IcpResult(x, RigidTransform(), float("nan"), float("nan"), 0, "no_cloud",
                                      ShapeCorrection()))
            return
        value.set_value(correct_shape(x, cloud, X, self.mesh, self.holding, self.sampler, self._predict, self.params))
        self.correct_ms.append(1e3 * (time.perf_counter() - t0))
