"""Vision-based correction of the FEM model (paper: eq. 10-12, Fig. 8, 9, 19).

Point-to-plane ICP (Open3D) aligns the camera's cloud of the object with
the model's predicted surface. On a flat object (a sponge at rest) the
point-to-plane normal equations are singular along the faces and Open3D's
step can fly off (11 m in a test); such a jump falls back to point-to-point,
and if that jumps too, to the identity: the camera is calibrated and the
grippers' poses are measured, so a large rigid motion is not believed.
The fitness (eq. 10) is the fraction of
cloud points within `fitness_distance` of that surface after alignment
(Open3D's definition: inliers over the cloud's points). Below the
threshold, the farthest cloud point from the model (eq. 11, by
nearest-neighbour pairing with the visual mesh nodes) pulls the slice of
tet nodes within 0.01 m of the plane through its paired node, normal to
the grippers' axis (eq. 12), by the gap, through the FEM; when the slice
meets a gripper's holding nodes, that gripper's holding nodes move instead
(Fig. 19). This repeats until the fitness passes or `max_corrections`.

By default (`use_transform` false) the ICP transform is reported (the
report's `icp_translation_m` / `icp_rotation_deg`: a camera that has moved
shows there) but not applied, and in the least-squares mode it is measured
when the report reads it, after the run, not in the frame
(`IcpMeasurement`): the camera is calibrated and the grippers are
measured, so the fitness and the corrections compare the model with the
cloud where the camera put it. An ICP alignment can hide a deformation as
a rigid motion (a 1.5 cm error at one end became a 2.3 cm slide along the
sponge in a test), and a corrected mesh in the aligned frame is off in the
world by that motion. `use_transform` true is the paper's scheme.

Cloud points farther than `outlier_distance` from the model are dropped
first: the grippers are measured, so the object is near the model, and such
a point is something else of the object's colour. A correction the FEM
cannot solve (no equilibrium) ends the loop with the last good shape
(status `correction_failed`).

Corrections found at one iteration are kept for the next as offsets from
the model's uncorrected prediction (`CorrectionMemory`): they are tried
first, and dropped when the cloud agrees better without them (or when they
pin more than 30 % of the nodes). Recomputing them from scratch every
iteration made the corrected mesh jump between iterations and the servo
stall. An empty or tiny cloud leaves
the prediction as it is (status `no_cloud`); an ICP that moves the cloud
more than `max_translation` / `max_rotation_deg` is a jump, not an
alignment, and is rejected: the transform is the identity, and the model
is corrected (if needed) against the cloud where the camera put it
(`icp_rejected` is set; the status is `icp_rejected` if no correction was
needed).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np
import open3d as o3d
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem, ValueProducer

from shaping.controller.cloud_fit import CloudFit, FitParams, FitState
from shaping.controller.estimator import NO_MEMORY, ShapeCorrection, ShapeMemory
from shaping.controller.fem import FemError
from shaping.cell.poses import SIDES
from shaping.controller.knn import CloudNeighbourhood, knn
from shaping.controller.knn import warm_up as knn_warm_up
from shaping.cell.mesh import ObjectMesh
from shaping.cell.registration import (SURFACE_SPACING, AlignParams, IcpMeasurement, SurfaceSampler, open3d_cloud,
                                      fitness, rigid_transform, robust_align)
from shaping.cell.signals import VisionStatus, ShapeQuality

STATUS = tuple(VisionStatus)  # the statuses, in a fixed order (benchmark tables)
CORRECTIONS = ("least_squares", "paper")


@dataclasses.dataclass(frozen=True)
class CorrectionParams:
    fitness_threshold: float = 0.8
    fitness_distance: float = 0.005  # a cloud point closer than this to the model surface is an inlier [m]
    icp_distance: float = 0.02  # correspondence distance while aligning [m]
    icp_iterations: int = 30
    max_corrections: int = 5
    slice_halfwidth: float = 0.01  # eq. 12 [m]
    max_translation: float = 0.03  # larger ICP motions are rejected [m]
    max_rotation_deg: float = 10.0
    min_points: int = 50
    surface_spacing: float = SURFACE_SPACING  # model surface sampled about this densely [m]
    method: str = "point_to_plane"  # the paper's; "point_to_point" is the fallback (module doc)
    use_transform: bool = False  # correct against the ICP-aligned cloud (the paper) or the cloud as seen
    outlier_distance: float = 0.05  # cloud points farther than this from the model are not the object [m]
    max_gap: float = 0.02  # a single correction moves its nodes at most this far [m]
    keep_corrections: bool = True  # carry corrections to the next iteration (CorrectionMemory)
    max_memory_fraction: float = 0.3  # a memory pinning more of the nodes than this is dropped
    correction: str = "least_squares"  # the whole-cloud fit (shaping.controller.cloud_fit), or "paper" (eq. 11-12)
    max_cloud_points: int = 3000  # the least-squares mode works on at most this many points (a fixed random subset)
    report_icp_iterations: int = 15  # its ICP is for the report only (a moved camera shows in X_MC)
    report_icp_points: int = 1000  # ... on at most this many of the points (a 6-dof transform needs few)
    report_icp_targets: int = 4000  # ... onto at most about this many surface samples (every k-th)
    fit: FitParams = FitParams()

    @property
    def align(self) -> AlignParams:
        """The rigid alignment's part of these settings."""
        return AlignParams(self.fitness_distance, self.icp_distance, self.icp_iterations, self.max_translation,
                           self.max_rotation_deg, self.method)


@dataclasses.dataclass(frozen=True)
class CorrectionMemory(ShapeMemory):
    """Corrections kept from one iteration to the next, relative to the
    model's uncorrected prediction: node offsets (k, 3) and the grippers'
    holding offsets (2, 3). What the camera taught the model about a
    systematic mismatch (a sag, a grasp off its place) stays, and the
    corrected mesh moves smoothly from one iteration to the next."""

    nodes: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    offsets: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    holding_offsets: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((2, 3)))

    @property
    def empty(self) -> bool:
        return len(self.nodes) == 0 and not np.any(self.holding_offsets)

    def correction(self, x_pred: np.ndarray) -> ShapeCorrection:
        return ShapeCorrection(self.nodes, x_pred[self.nodes] + self.offsets, self.holding_offsets)

    @staticmethod
    def of(corr: ShapeCorrection, x_pred: np.ndarray) -> "CorrectionMemory":
        return CorrectionMemory(corr.nodes, corr.positions - x_pred[corr.nodes], corr.holding_offsets)


@dataclasses.dataclass
class CorrectionResult:
    corrected: np.ndarray  # (n, 3) tet node positions
    icp: IcpMeasurement  # the ICP transform T: cloud -> model (eq. 10's T_i), measured when read
    fitness: float  # after the last correction
    initial_fitness: float
    corrections: int
    status: VisionStatus
    correction: ShapeCorrection
    icp_rejected: bool = False  # the alignment jumped and was replaced by the identity
    memory: ShapeMemory = dataclasses.field(default_factory=CorrectionMemory)  # CorrectionMemory or FitState
    memory_used: bool = False  # the last iteration's corrections were kept
    cloud: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))  # the object's points used
    # the least-squares fit's points (`cloud`) with their neighbourhood, for the observed error (None: not made)
    neighbourhood: CloudNeighbourhood | None = None
    nu_estimate: float = float("nan")  # the whole-cloud fit's Poisson ratio
    residual_rms: float = float("nan")  # the fit's smoothed cloud residual after correcting [m]
    # the corrected model explains the cloud (systematic residual under the fit's
    # max_unexplained): without that its e says nothing of the object
    explained: bool = False
    material_changed: bool = False  # the fit switched the model's nu this iteration
    correct_ms: float = float("nan")  # instrumentation: what the pass took (no computation reads it)
    fit_at_x: tuple | None = None  # the fit's residuals at `corrected` (CloudFit.uncertainty takes them)
    fit_design: tuple | None = None  # the fit's last sensitivities near `corrected` (likewise)
    model_rebuilt: bool = False  # ... and whether it built the FEM model of a new material (a refactorisation)
    fit_passes: tuple = ()  # the least-squares fit's linearised passes ("material", "loads"; none: not fired)

    @property
    def X_MC(self) -> RigidTransform:
        """The ICP transform cloud -> model (reading it measures it, once)."""
        return self.icp.transform()

    @property
    def pass_kind(self) -> str:
        """What kind of pass this was, for its cost (instrumentation): "not
        fired" (the camera agreed: no fit), "material", "loads" or
        "material+loads" (the fit's linearised stages), "rebuilt" (it
        built a new material's model: a refactorisation), "slices" (the
        paper's correction ran), "failed" or "no cloud"."""
        if self.model_rebuilt:
            return "rebuilt"
        if self.fit_passes:
            return "+".join(s for s in ("material", "loads") if s in self.fit_passes)
        other = {VisionStatus.NO_CLOUD: "no cloud", VisionStatus.CORRECTION_FAILED: "failed",
                 VisionStatus.CORRECTED: "slices", VisionStatus.MAX_CORRECTIONS: "slices"}
        return other.get(self.status, "not fired")


def farthest_pair(cloud: np.ndarray, nodes: np.ndarray) -> tuple[np.ndarray, int, float]:
    """Eq. 11: pair each cloud point with its nearest visual node; the pair
    farthest apart. Returns (p*, index of n*, distance)."""
    d = np.asarray(open3d_cloud(cloud).compute_point_cloud_distance(open3d_cloud(nodes)))
    k = int(np.argmax(d))
    tree = o3d.geometry.KDTreeFlann(open3d_cloud(nodes))
    _, idx, _ = tree.search_knn_vector_3d(cloud[k], 1)
    return cloud[k], int(idx[0]), float(d[k])


def correction_slice(x: np.ndarray, n_star: np.ndarray, axis: np.ndarray, halfwidth: float) -> np.ndarray:
    """Eq. 12: tet nodes within halfwidth of the plane through n* normal to the axis."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.flatnonzero(np.abs((x - n_star) @ a) <= halfwidth)


Predictor = Callable[..., np.ndarray]  # (X_WG, correction[, x0]) -> tet positions (n, 3)


def correct_shape(x_pred: np.ndarray, cloud: np.ndarray, X_WG: dict, mesh: ObjectMesh, holding: dict,
                  sampler: SurfaceSampler, predict: Predictor, p: CorrectionParams,
                  memory: CorrectionMemory | None = None) -> CorrectionResult:
    """The ICP alignment and correction loop (see the module doc). `memory`:
    the corrections kept from the last iteration, tried first and dropped
    if the cloud agrees better without them."""
    none = ShapeCorrection()
    if cloud is None or len(cloud) < p.min_points:
        return CorrectionResult(x_pred, IcpMeasurement.identity(), float("nan"), float("nan"), 0, VisionStatus.NO_CLOUD, none)
    pts, nrm = sampler.points_normals(mesh.visual_positions(x_pred))
    # The grippers are measured, so the object is near the model: a point far
    # from it is something else (a surface of the object's colour behind it).
    d = np.asarray(open3d_cloud(cloud).compute_point_cloud_distance(open3d_cloud(pts)))
    cloud = cloud[d <= p.outlier_distance]
    if len(cloud) < p.min_points:
        return CorrectionResult(x_pred, IcpMeasurement.identity(), float("nan"), float("nan"), 0, VisionStatus.NO_CLOUD, none)
    T, fit, rejected = robust_align(cloud, pts, nrm, p.align)
    X_MC = rigid_transform(T)  # reported either way
    if not p.use_transform:  # the camera is calibrated: judge and correct the model where the cloud is
        T, rejected = np.eye(4), True
        fit = fitness(cloud, pts, T, p.fitness_distance)
    first = fit
    x, corr, n_corr, failed = x_pred, none, 0, False
    used = False
    if memory is not None and not memory.empty and len(memory.nodes) <= p.max_memory_fraction * len(x_pred):
        try:
            x_m = predict(X_WG, memory.correction(x_pred))
            pts_m, nrm_m = sampler.points_normals(mesh.visual_positions(x_m))
            fit_m = fitness(cloud, pts_m, T, p.fitness_distance)
            if fit_m >= fit:  # the kept corrections still agree with what the camera sees
                x, corr, fit, pts, nrm, used = x_m, memory.correction(x_pred), fit_m, pts_m, nrm_m, True
        except FemError:
            pass
    axis = X_WG["left"].translation() - X_WG["right"].translation()
    while fit < p.fitness_threshold and n_corr < p.max_corrections:
        aligned = cloud @ T[:3, :3].T + T[:3, 3]
        vis = mesh.visual_positions(x)
        p_star, k, _ = farthest_pair(aligned, vis)
        n_star = vis[k]
        sl = correction_slice(x, n_star, axis, p.slice_halfwidth)
        gap = p_star - n_star
        g = np.linalg.norm(gap)
        if g > p.max_gap:  # one step never moves the model more than this
            gap *= p.max_gap / g
        hit = [i for i, s in enumerate(SIDES) if np.intersect1d(sl, holding[s]).size]
        if hit:  # Fig. 19: the gripper's own particle carries the correction,
            # across the object only: along its axis the jaws hold it, and a
            # partial view cannot tell a slide from a stretch
            a = axis / np.linalg.norm(axis)
            off = np.zeros((2, 3))
            off[hit[0]] = gap - (gap @ a) * a
            step = ShapeCorrection(holding_offsets=off)
        else:
            step = ShapeCorrection.translated_slice(sl, x, gap)
        try:
            x_new = predict(X_WG, corr.combined(step))
        except FemError:  # the model has no equilibrium with this correction: keep the last good one
            failed = True
            break
        corr, x = corr.combined(step), x_new
        n_corr += 1
        pts, nrm = sampler.points_normals(mesh.visual_positions(x))
        if rejected:  # a distrusted alignment stays off: judge the corrected model in place
            fit = fitness(cloud, pts, T, p.fitness_distance)
        else:
            T, fit, rejected = robust_align(cloud, pts, nrm, p.align, init=T)
    if p.use_transform:
        X_MC = rigid_transform(T)
    if failed:
        status = VisionStatus.CORRECTION_FAILED
    elif used and n_corr == 0:
        status = VisionStatus.KEPT
    elif rejected and p.use_transform and n_corr == 0:
        status = VisionStatus.ICP_REJECTED
    elif n_corr == 0:
        status = VisionStatus.ALIGNED
    else:
        status = VisionStatus.CORRECTED if fit >= p.fitness_threshold else VisionStatus.MAX_CORRECTIONS
    changed = n_corr > 0 or used
    return CorrectionResult(x if changed else x_pred, IcpMeasurement.of(X_MC), fit, first, n_corr, status, corr, rejected and p.use_transform,
                     CorrectionMemory.of(corr, x_pred) if changed else CorrectionMemory(), used, cloud=cloud)


def fit_shape(x_pred: np.ndarray, cloud: np.ndarray, X_WG: dict, mesh: ObjectMesh, sampler: SurfaceSampler,
              fitter: CloudFit, predict, fem_for, p: CorrectionParams, state: FitState | None = None,
              prediction_corrected: bool = False) -> CorrectionResult:
    """The default correction: the whole-cloud least-squares fit through the
    FEM (``shaping.controller.cloud_fit``), started from the last iteration's fit
    (`state`); ICP runs for its report only (X_MC: a moved camera shows
    there), where the cloud disagrees with the model (the transform is
    carried in the fit's state where it agrees). With
    `prediction_corrected`, x_pred was solved with `state`'s correction
    already (the estimator reads it too): no re-solve here."""
    none = ShapeCorrection()
    if cloud is None or len(cloud) < p.min_points:
        return CorrectionResult(x_pred, IcpMeasurement.identity(), float("nan"), float("nan"), 0, VisionStatus.NO_CLOUD, none, memory=state or NO_MEMORY)
    if len(cloud) > p.max_cloud_points:  # every later step costs with the points: a fixed random subset
        cloud = cloud[np.random.default_rng(0).choice(len(cloud), p.max_cloud_points, replace=False)]
    pts, nrm = sampler.points_normals(mesh.visual_positions(x_pred))
    # a point farther than outlier_distance is dropped: its nearest sample is not looked for
    nearest, d = (a[:, 0] for a in knn(pts, cloud, 1, max_distance=p.outlier_distance))
    keep = d <= p.outlier_distance
    cloud, nearest, d_kept = cloud[keep], nearest[keep], d[keep]
    if len(cloud) < p.min_points:
        return CorrectionResult(x_pred, IcpMeasurement.identity(), float("nan"), float("nan"), 0, VisionStatus.NO_CLOUD, none, memory=state or NO_MEMORY)
    # the points the fit judges (a fixed subset of the kept ones) and their neighbourhood, made once: the fit's
    # noise and mismatch test, its sigma_e read and the observed error all judge these points (the result's
    # `cloud`), the observed error with the same neighbours (it had searched its own subset's, 3-4 ms a frame)
    sel = fitter.fit_subset(len(cloud))
    judged, nearest_j, d_j = (cloud, nearest, d_kept) if sel is None else (cloud[sel], nearest[sel], d_kept[sel])
    hood = CloudNeighbourhood(judged, min(fitter.params.neighbours, len(judged)))

    def report_icp() -> IcpMeasurement:
        """The report's ICP transform cloud -> model, against the predicted surface: measured when read
        (`IcpMeasurement`; in the frame where the servo takes its error in the cloud's frame)."""
        few = cloud if len(cloud) <= p.report_icp_points else \
            cloud[np.random.default_rng(1).choice(len(cloud), p.report_icp_points, replace=False)]
        # the target's KD-tree is built on every measurement: a foam's 15 700 samples cost 4 ms, every
        # fourth of them a quarter of that, for a transform that is only reported
        every = max(1, -(-len(pts) // p.report_icp_targets))
        icp = IcpMeasurement(inputs=(np.array(few), np.array(pts[::every]), np.array(nrm[::every]),
                                     dataclasses.replace(p.align, icp_iterations=p.report_icp_iterations)))
        if p.use_transform:  # the servo's error is taken in the cloud's frame: it reads it in this frame
            icp.matrix()
        return icp

    # the fitness (eq. 10) from the distances just found: Open3D's evaluate_registration counts the same
    # nearest-sample distances within fitness_distance
    first = float(np.mean(d[keep] <= p.fitness_distance))
    fresh = state is None
    state = state or FitState.initial(p.fit.stations, fitter.nu_reference)
    used = False
    x = x_pred
    corr = state.correction()
    # a fresh state's correction (no loads, no offsets, the configured nu) solved with the model x_pred
    # was solved with is that model as it is: nothing to re-solve (a run's first pass re-solved it, 10-16 ms)
    neutral = fresh and fem_for(corr) is fem_for(ShapeCorrection())
    if prediction_corrected:
        used = not corr.empty
    elif not corr.empty and not neutral:
        try:
            # from the last corrected shape: only the grippers' step is new
            x = predict(X_WG, corr, state.x_last if state.x_last is not None else x_pred)
            used = True
        except FemError:
            state = FitState.initial(p.fit.stations, fitter.nu_reference)
    try:
        # the surface and the correspondences just found hold for x when it is x_pred (no second search)
        res = fitter.fit(x, judged, X_WG, state, fem_for, predict,
                         surface=(pts, nrm, nearest_j, d_j) if x is x_pred else None, neighbourhood=hood)
    except FemError:
        icp = report_icp()
        return CorrectionResult(x, icp, first, first, 0, VisionStatus.CORRECTION_FAILED, state.correction(),
                         memory=dataclasses.replace(state, icp=icp), memory_used=used, nu_estimate=state.nu_estimate,
                         cloud=judged, neighbourhood=hood)
    # The report's ICP is taken (its inputs: it is measured when read) where the cloud disagrees with the
    # model (the fit fired, or the model cannot explain it), on a run's first pass, and on every pass where
    # the servo's error is taken in the cloud's frame (`use_transform`); where the cloud agrees with the
    # model to within its noise (the fit did not fire) a camera cannot have moved by more than that, and
    # the last one is carried
    if res.fired or not res.explained or state.icp is None or p.use_transform:
        icp = report_icp()
    else:
        icp = state.icp
    if not res.explained:
        # the model cannot explain what the camera sees: its corrections are not
        # trusted; the loop goes on with the plain model (and the observed error)
        restart = dataclasses.replace(FitState.initial(p.fit.stations, fitter.nu_reference), icp=icp)
        return CorrectionResult(x_pred if not prediction_corrected else x, icp, first, first, 0, VisionStatus.FIT_REJECTED,
                         ShapeCorrection(), memory=restart, memory_used=False, nu_estimate=float("nan"),
                         residual_rms=res.residual_rms_before, cloud=judged, neighbourhood=hood, explained=False,
                         fit_passes=res.passes)
    x = res.x
    if x is x_pred or np.array_equal(x, x_pred):
        fit_after = first
    else:  # the fit's own last search at x (its subset of the points): no new search for a number to report
        fit_after = float(np.mean(res.nearest_distance <= p.fitness_distance))
    status = VisionStatus.FITTED if res.accepted else (VisionStatus.KEPT if used else VisionStatus.ALIGNED)
    return CorrectionResult(x, icp, fit_after, first, int(res.accepted), status, res.state.correction(),
                     memory=dataclasses.replace(res.state, icp=icp),
                     memory_used=used, nu_estimate=res.state.nu_estimate, residual_rms=res.residual_rms, cloud=judged,
                     neighbourhood=hood, explained=res.explained, material_changed=res.state.nu_model != state.nu_model,
                     fit_at_x=res.at_x, fit_design=res.design, fit_passes=res.passes)


class CloudCorrection(LeafSystem):
    """The model's predicted mesh corrected by the camera's cloud (see the
    module doc). `predict` solves the FEM model at the measured gripper
    poses with a correction (the estimator's `predict`).

    .. pydrake_system::

        name: CloudCorrection
        input_ports:
        - tet_positions
        - X_WG_left
        - X_WG_right
        - point_cloud_W
        - memory (optional)
        - correction_applied (optional)
        output_ports:
        - corrected_positions
        - X_MC
        - icp
        - memory
        - quality
        - object_cloud_W
        - object_cloud_neighbourhood
        - von_mises_element
        - result
        - model_sigma

    `model_sigma` ([sigma_e] in metres) is the corrected model's
    uncertainty in eq. 28's norm, hidden side included
    (``CloudFit.uncertainty``), from the least-squares fit's posterior;
    for the paper's correction, the same posterior about its corrected
    shape at the configured material (its slices are no parameters of the
    fit); NaN where there is none (no cloud, a model the cloud
    contradicts). It is computed only when read: the servo reads it
    when a claim is in reach.
    `result` is the whole pass (a CorrectionResult, with what it took),
    for the controller's diagnostics. `object_cloud_W` is the cloud without the points farther than
    `outlier_distance` from the model (something else of the object's
    colour: a table under a noodle), what the correction and the observed
    error both judge (in the least-squares mode, the fixed subset of it that
    the fit judges); `object_cloud_neighbourhood` those points' k-NN
    (a ``CloudNeighbourhood``, made once for the fit and the observed
    error; that of no points where the correction made none: the
    paper's, no cloud);
    `von_mises_element` the corrected model's stress.
    X_MC is the ICP transform from the cloud to the model (eq. 28's T_i);
    `icp` the same as an ``IcpMeasurement``, measured when it is read
    (reading X_MC measures it; the servo reads `icp`, and measures it in
    the frame only where it takes its error in the cloud's frame);
    quality is a `shaping.cell.signals.ShapeQuality` (fitness, corrections, the
    VisionStatus, the nu estimate, the fit residual, and whether the corrected
    model explains the cloud to within the fit's max_unexplained, whichever
    the correction). `memory` out
    is what to keep for the next iteration; the servo holds it in its state
    and feeds it back to `memory` in (a system's outputs cannot write its
    own state, and the correction runs inside the servo's measurement).
    """

    def __init__(self, mesh: ObjectMesh, holding: dict, predict: Predictor, params: CorrectionParams = CorrectionParams(),
                 fem_for=None, nu_reference: float = 0.3, stress=None, prediction_corrected: bool = False,
                 sampler: SurfaceSampler | None = None, models_built=None):
        super().__init__()
        if params.correction not in CORRECTIONS:
            raise ValueError(f"unknown correction '{params.correction}' ({' or '.join(CORRECTIONS)})")
        if params.correction == "least_squares" and fem_for is None:
            raise ValueError("the least-squares correction needs the estimator's fem_for")
        self.mesh, self.holding, self.params = mesh, holding, params
        self._predict = predict
        self._fem_for = fem_for
        self._stress = stress  # (x, correction) -> element von Mises, or None
        # the estimator solves with the kept correction (its correction port reads the memory)
        self._prediction_corrected = prediction_corrected
        self.sampler = sampler or SurfaceSampler(mesh, params.surface_spacing)
        self.fitter = CloudFit(mesh, holding, self.sampler, nu_reference, params.fit)
        # the k-NN's compiled loops loaded now, not in the first measurement (the FEM's: by the estimator,
        # whose models `fem_for` gives)
        knn_warm_up()
        n = mesh.num_nodes
        self._x = self.DeclareVectorInputPort("tet_positions", 3 * n)
        self._X = [self.DeclareAbstractInputPort(f"X_WG_{s}", AbstractValue.Make(RigidTransform())) for s in SIDES]
        self._pc = self.DeclareAbstractInputPort("point_cloud_W", AbstractValue.Make(np.zeros((0, 3))))
        self._mem = self.DeclareAbstractInputPort("memory", AbstractValue.Make(NO_MEMORY))
        # the estimator's correction_applied: with prediction_corrected, 0 means the kept
        # correction could not be solved with and tet_positions is the plain prediction
        self._applied = self.DeclareVectorInputPort("correction_applied", 1)
        blank = CorrectionResult(mesh.nodes, IcpMeasurement.identity(), 0.0, 0.0, 0, VisionStatus.ALIGNED, ShapeCorrection())
        self._result = self.DeclareCacheEntry(
            "correction_result", ValueProducer(allocate=lambda: AbstractValue.Make(blank), calc=self._calc),
            prerequisites_of_calc={self.all_input_ports_ticket()})
        self.DeclareVectorOutputPort("corrected_positions", 3 * n,
                                     lambda c, o: o.SetFromVector(self._get(c).corrected.ravel()),
                                     prerequisites_of_calc={self._result.ticket()})
        self.DeclareAbstractOutputPort("X_MC", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(self._get(c).X_MC),
                                       prerequisites_of_calc={self._result.ticket()})
        self.DeclareAbstractOutputPort("icp", lambda: AbstractValue.Make(IcpMeasurement.identity()),
                                       lambda c, o: o.set_value(self._get(c).icp),
                                       prerequisites_of_calc={self._result.ticket()})
        self.DeclareAbstractOutputPort("memory", lambda: AbstractValue.Make(NO_MEMORY),
                                       lambda c, o: o.set_value(self._get(c).memory),
                                       prerequisites_of_calc={self._result.ticket()})
        self.DeclareAbstractOutputPort(
            "quality", lambda: AbstractValue.Make(ShapeQuality()), lambda c, o: o.set_value(self._quality(self._get(c))),
            prerequisites_of_calc={self._result.ticket()})
        self.DeclareAbstractOutputPort("object_cloud_W", lambda: AbstractValue.Make(np.zeros((0, 3))),
                                       lambda c, o: o.set_value(self._get(c).cloud),
                                       prerequisites_of_calc={self._result.ticket()})
        self.DeclareAbstractOutputPort("object_cloud_neighbourhood", lambda: AbstractValue.Make(CloudNeighbourhood.none()),
                                       lambda c, o: o.set_value(self._get(c).neighbourhood or CloudNeighbourhood.none()),
                                       prerequisites_of_calc={self._result.ticket()})
        self.DeclareVectorOutputPort(
            "von_mises_element", mesh.num_tets, lambda c, o: o.SetFromVector(self._von_mises(c)),
            prerequisites_of_calc={self._result.ticket()})
        self.DeclareAbstractOutputPort("result", lambda: AbstractValue.Make(blank),
                                       lambda c, o: o.set_value(self._get(c)),
                                       prerequisites_of_calc={self._result.ticket()})
        self._sigma = self.DeclareCacheEntry(
            "model_sigma", ValueProducer(allocate=lambda: AbstractValue.Make(float("nan")), calc=self._calc_sigma),
            prerequisites_of_calc={self._result.ticket()})
        self.DeclareVectorOutputPort("model_sigma", 1, lambda c, o: o.SetFromVector([self._sigma.Eval(c)]),
                                     prerequisites_of_calc={self._sigma.ticket()})
        # the FEM models' cache misses: a pass that built a new material's model
        # (a refactorisation) is marked, and the report counts those apart
        self._models_built = models_built

    @staticmethod
    def _quality(r: CorrectionResult) -> ShapeQuality:
        return ShapeQuality(float(r.fitness), int(r.corrections), VisionStatus(r.status), float(r.nu_estimate),
                            float(r.residual_rms), bool(r.explained), bool(r.material_changed))

    def _von_mises(self, context) -> np.ndarray:
        """Element von Mises stress of the corrected model (the stress limit
        is checked on its peak)."""
        r = self._get(context)
        if self._stress is None or not np.isfinite(r.corrected).all():
            return np.full(self.mesh.num_tets, np.nan)
        return self._stress(r.corrected, r.correction)

    def _get(self, context) -> CorrectionResult:
        return self._result.Eval(context)

    def _calc_sigma(self, context, value):
        r = self._get(context)
        if self.params.correction == "least_squares":
            usable = r.status in (VisionStatus.FITTED, VisionStatus.KEPT, VisionStatus.ALIGNED)
            state = r.memory if isinstance(r.memory, FitState) else None
        else:  # the paper's slices: the fit's parameters about the corrected shape, at the configured material
            usable = r.status in (VisionStatus.ALIGNED, VisionStatus.CORRECTED)
            state = FitState.initial(self.params.fit.stations, self.fitter.nu_reference)
        if (not usable or state is None or not r.explained or self._fem_for is None
                or len(r.cloud) < self.params.min_points or not np.isfinite(r.corrected).all()):
            value.set_value(float("nan"))
            return
        X = {s: RigidTransform(p.Eval(context)) for s, p in zip(SIDES, self._X)}
        try:
            value.set_value(self.fitter.uncertainty(r.corrected, r.cloud, X, state, self._fem_for, r.fit_at_x,
                                                    r.fit_design, r.neighbourhood))
        except FemError:
            value.set_value(float("inf"))  # no tangent at the corrected shape: nothing bounds it

    def _calc(self, context, value):
        x = self._x.Eval(context).reshape(-1, 3)  # (upstream work: the FEM solve, the image processing)
        X = {s: RigidTransform(p.Eval(context)) for s, p in zip(SIDES, self._X)}
        cloud = np.asarray(self._pc.Eval(context))
        memory = self._mem.Eval(context) if (self._mem.HasValue(context) and self.params.keep_corrections) else None
        t0 = time.perf_counter()
        built0 = self._models_built() if self._models_built else 0
        if not np.isfinite(x).all():  # no model shape: nothing to correct
            value.set_value(CorrectionResult(x, IcpMeasurement.identity(), float("nan"), float("nan"), 0, VisionStatus.NO_CLOUD,
                                             ShapeCorrection()))
            return
        if self.params.correction == "least_squares":
            state = memory if isinstance(memory, FitState) else None
            predict = lambda X_WG, c, x0: self._predict(X_WG, c, x0)  # noqa: E731
            corrected = self._prediction_corrected and state is not None
            if corrected and self._applied.HasValue(context) and self._applied.Eval(context)[0] < 0.5:
                state = None  # the estimator dropped it: start the fit afresh from the plain prediction
                corrected = False
            r = fit_shape(x, cloud, X, self.mesh, self.sampler, self.fitter, predict, self._fem_for, self.params,
                          state, corrected)
        else:
            mem = memory if isinstance(memory, CorrectionMemory) else None
            r = correct_shape(x, cloud, X, self.mesh, self.holding, self.sampler,
                              lambda X_WG, c: self._predict(X_WG, c, x), self.params, mem)
            if len(r.cloud) >= self.params.min_points and np.isfinite(r.corrected).all():
                r = dataclasses.replace(r, explained=self.fitter.explains(r.corrected, r.cloud)[0])
        value.set_value(dataclasses.replace(r, correct_ms=1e3 * (time.perf_counter() - t0),
                                            model_rebuilt=bool(self._models_built and self._models_built() != built0)))
