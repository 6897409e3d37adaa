"""The observed error: how far the object the camera sees is from the
target shape (beyond the paper; DESIGN "observed error").

The paper stops on e = ||m* - m~|| (eq. 28), an error of the corrected
*model*; when the model cannot take the real object's shape, e meets the
threshold while the object does not. This compares the camera's cloud with
the target's visual surface m* as the calibrated camera sees it, like with
like:

* each cloud point's signed distance to the target surface (Open3D's
  ray-casting scene, exact to the triangles), averaged over its
  `neighbours` nearest cloud points, so that the depth noise falls by about
  sqrt(k) while a shape error, smooth over centimetres, stays; the RMS of
  those is `rms_m`;
* `coverage`: the fraction of the target's visible surface samples (facing
  the camera, not hidden by the target itself, not under the jaws) that
  have a cloud point within `coverage_distance`. An object elsewhere, or a
  view that shows only a sliver of it, has a low coverage.

No cloud (occlusion, dropout, the object out of view): the error is NaN and
nothing can be claimed.

`default_threshold` derives the threshold from the task's own threshold and
the camera's noise model (see its doc).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from scipy.spatial import cKDTree

from shaping.controller.knn import CloudNeighbourhood, Neighbours
from shaping.cell.mesh import ObjectMesh


@dataclasses.dataclass(frozen=True)
class ObservedErrorParams:
    neighbours: int = 16
    coverage_distance: float = 0.01  # [m]
    min_points: int = 50
    visibility_tolerance: float = 0.002  # a sample hidden behind the target's own surface by more is not visible [m]
    max_points: int = 2000  # the error is judged on at most this many of the cloud's points
    max_evaluated: int = 1000  # the smoothed residual's RMS is taken at most at this many of them


@dataclasses.dataclass(frozen=True)
class ObservedError:
    rms_m: float  # NaN: no observation
    coverage: float
    points: int

    @property
    def seen(self) -> bool:
        return bool(np.isfinite(self.rms_m))

    def as_vector(self) -> np.ndarray:
        return np.array([self.rms_m, self.coverage, self.points], float)

    @staticmethod
    def none(points: int = 0) -> "ObservedError":
        return ObservedError(float("nan"), 0.0, points)


def default_threshold(error_threshold: float, num_nodes: int, noise_at_1m: float, depth: float,
                      neighbours: int) -> float:
    """The observed-error threshold that matches the model's threshold:
    e (eq. 28) is a norm over all 3n coordinates, so e < e_max means a
    per-node RMS distance of e_max / sqrt(n) (2.1 mm at 0.05 m and 579
    nodes); a perfect shape still shows the smoothed depth noise,
    sigma(z) / sqrt(k) with sigma(z) = noise_at_1m z^2. The two add in
    quadrature."""
    tol = error_threshold / np.sqrt(num_nodes)
    noise = noise_at_1m * depth ** 2 / np.sqrt(max(neighbours, 1))
    return float(np.hypot(tol, noise))


def _smoothing(cloud: np.ndarray, hood: CloudNeighbourhood | None, p: ObservedErrorParams):
    """The points an observed error judges, their k-NN index (the smoothing
    and the coverage use one) and the neighbours (rows: the points the
    smoothed residual is taken at, `neighbours` indices each). With the
    cloud's own neighbourhood (no more points than `max_points`, its k the
    error's): every point, and its neighbours, as made. Else a fixed random
    subset of `max_points` (a 1 cm coverage and a 16-point mean need no
    more) and the neighbours of `max_evaluated` of them (their neighbours
    from the whole subset: the RMS of a few hundred smoothed values is as
    good, the k-NN pass a third of the cost)."""
    k = min(p.neighbours, len(cloud))
    if (hood is not None and len(cloud) <= p.max_points and hood.knn.shape[1] == k
            and hood.describes(cloud)):
        return hood.points, hood.index, hood.knn
    if len(cloud) > p.max_points:
        cloud = cloud[np.random.default_rng(0).choice(len(cloud), p.max_points, replace=False)]
    index = Neighbours(cloud)
    at = np.arange(len(cloud))
    if len(cloud) > p.max_evaluated:
        at = np.random.default_rng(0).choice(len(cloud), p.max_evaluated, replace=False)
    return cloud, index, index.query(cloud[at], k)[0]


class TargetView:
    """The target's surface as the camera sees it (built once: the target
    does not change): a ray-casting scene of its triangles, and its visible
    surface samples."""

    def __init__(self, mesh: ObjectMesh, target_tet_positions: np.ndarray, X_WC: RigidTransform,
                 hidden_nodes: np.ndarray, sample_points: np.ndarray, sample_normals: np.ndarray,
                 image_size: tuple[int, int] | None = None, intrinsics=None,
                 params: ObservedErrorParams = ObservedErrorParams()):
        self.params = params
        m_star = np.asarray(target_tet_positions, float).reshape(-1, 3)
        verts = mesh.visual_positions(m_star).astype(np.float32)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(mesh.visual_tris.astype(np.uint32)))
        eye = X_WC.translation()
        to = sample_points - eye
        dist = np.linalg.norm(to, axis=1)
        facing = np.einsum("ij,ij->i", sample_normals, -to) > 0
        rays = np.hstack([np.tile(eye, (len(to), 1)), to / dist[:, None]]).astype(np.float32)
        hit = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        unoccluded = hit >= dist - params.visibility_tolerance
        # under the jaws: samples nearest to a held tet node
        _, nearest = cKDTree(m_star).query(sample_points)
        free = ~np.isin(nearest, hidden_nodes)
        inside = np.ones(len(to), bool)
        if image_size is not None and intrinsics is not None:
            p_C = (sample_points - eye) @ X_WC.rotation().matrix()  # rows: points in the camera frame
            with np.errstate(divide="ignore", invalid="ignore"):
                u = intrinsics.focal_x() * p_C[:, 0] / p_C[:, 2] + intrinsics.center_x()
                v = intrinsics.focal_y() * p_C[:, 1] / p_C[:, 2] + intrinsics.center_y()
            w, h = image_size
            inside = (p_C[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        self.visible = sample_points[facing & unoccluded & free & inside]
        self.depth = float(np.median(dist)) if len(dist) else 1.0

    def error(self, cloud_W: np.ndarray, neighbourhood: CloudNeighbourhood | None = None) -> ObservedError:
        """The observed error of this cloud. `neighbourhood`: the cloud's
        k-NN where the caller has made it (the correction's, for the points
        its fit judges): the smoothing then takes every point's neighbours
        from it, and the coverage its index."""
        p = self.params
        cloud = np.asarray(cloud_W, float).reshape(-1, 3)
        if len(cloud) < p.min_points:
            return ObservedError.none(len(cloud))
        n_seen = len(cloud)
        cloud, index, idx = _smoothing(cloud, neighbourhood, p)
        ans = self.scene.compute_closest_points(o3d.core.Tensor(cloud.astype(np.float32)))
        closest = ans["points"].numpy().astype(float)
        normals = ans["primitive_normals"].numpy().astype(float)
        r = np.einsum("ij,ij->i", normals, cloud - closest)
        rms = float(np.sqrt(np.mean(r[idx].mean(axis=1) ** 2)))
        if len(self.visible):
            coverage = float(np.mean(index.any_within(self.visible, p.coverage_distance)))
        else:
            coverage = 0.0
        return ObservedError(rms, coverage, n_seen)


class GoalView:
    """A goal shape's points as the camera sees them (built once): the
    points facing the camera and not hidden behind the goal itself
    (Open3D's hidden point removal), less those under the jaws at the
    target poses, with normals (Open3D's, turned toward the camera).

    `error` is symmetric and coverage-aware, as `TargetView.error` is: the
    RMS of the cloud's signed distances to the goal's nearest point planes
    and of the visible goal points' distances to the cloud, each averaged
    over `neighbours` nearest points (noise falls, a shape error stays),
    added in quadrature over two; `coverage` the fraction of the visible
    goal points with a cloud point within `coverage_distance`. A partial
    goal (one view) is judged on what the camera sees of it."""

    def __init__(self, goal_points_W: np.ndarray, X_WC: RigidTransform, held,
                 params: ObservedErrorParams = ObservedErrorParams()):
        """`held(points) -> bool mask`: the points inside a gripper's jaws at
        the target poses (not visible)."""
        self.params = params
        g = np.asarray(goal_points_W, float)
        eye = X_WC.translation()
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(g))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
        pc.orient_normals_towards_camera_location(eye)
        normals = np.asarray(pc.normals)
        dist = np.linalg.norm(g - eye, axis=1)
        _, seen = pc.hidden_point_removal(eye, 100.0 * float(dist.max()))
        visible = np.zeros(len(g), bool)
        visible[np.asarray(seen, int)] = True
        visible &= ~np.asarray(held(g), bool)
        self.points, self.normals = g, normals
        self.visible = g[visible]
        self._tree = cKDTree(g)
        self.depth = float(np.median(dist)) if len(dist) else 1.0

    def error(self, cloud_W: np.ndarray, neighbourhood: CloudNeighbourhood | None = None) -> ObservedError:
        """As `TargetView.error` (`neighbourhood` likewise)."""
        p = self.params
        cloud = np.asarray(cloud_W, float).reshape(-1, 3)
        if len(cloud) < p.min_points or len(self.visible) == 0:
            return ObservedError.none(len(cloud))
        n_seen = len(cloud)
        k = min(p.neighbours, len(cloud))
        cloud, index, idx = _smoothing(cloud, neighbourhood, p)
        _, i = self._tree.query(cloud)
        r_cloud = np.einsum("ij,ij->i", cloud - self.points[i], self.normals[i])
        rms_cloud = float(np.sqrt(np.mean(r_cloud[idx].mean(axis=1) ** 2)))
        nearest, gap = (a[:, 0] for a in index.query(self.visible, 1))
        near = gap <= p.coverage_distance
        coverage = float(np.mean(near))
        covered = self.visible[near]
        if len(covered) >= k:
            vis_normals = self.normals[self._tree.query(covered)[1]]
            r_goal = np.einsum("ij,ij->i", covered - cloud[nearest[near]], vis_normals)
            nb = cKDTree(covered).query(covered, k)[1]
            rms_goal = float(np.sqrt(np.mean(r_goal[nb].mean(axis=1) ** 2)))
        else:
            rms_goal = rms_cloud
        return ObservedError(float(np.sqrt((rms_cloud ** 2 + rms_goal ** 2) / 2)), coverage, n_seen)


class ObservedShapeError(LeafSystem):
    """The observed error of the camera's cloud against the target (see
    the module doc): [rms_m (NaN when nothing is seen), coverage, points].

    .. pydrake_system::

        name: ObservedShapeError
        input_ports:
        - point_cloud_W
        - cloud_neighbourhood (optional)
        output_ports:
        - observed_error

    `cloud_neighbourhood`: the cloud's k-NN (a ``CloudNeighbourhood``)
    where upstream has made it for the same points (the correction's
    `object_cloud_neighbourhood`); unconnected, or of other points, the
    error searches its own.
    """

    def __init__(self, view: "TargetView | GoalView"):
        super().__init__()
        self.view = view
        self._pc = self.DeclareAbstractInputPort("point_cloud_W", AbstractValue.Make(np.zeros((0, 3))))
        self._hood = self.DeclareAbstractInputPort("cloud_neighbourhood", AbstractValue.Make(CloudNeighbourhood.none()))
        self.DeclareVectorOutputPort("observed_error", 3, self._calc)

    def _calc(self, context, output):
        hood = self._hood.Eval(context) if self._hood.HasValue(context) else None
        output.SetFromVector(self.view.error(self._pc.Eval(context), hood).as_vector())
