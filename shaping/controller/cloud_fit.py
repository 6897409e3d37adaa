"""Whole-cloud correction of the FEM model (beyond the paper; DESIGN
"shape correction"): the model's visible surface is fitted to the camera's
cloud by regularised Gauss-Newton *through the FEM*, so the occluded part
of the object follows the seen part the way an elastic body does.

The paper's correction (eq. 11-12, ``shaping.controller.correction``) moves one slice toward
the single farthest cloud point, and only when the ICP fitness at 5 mm
falls under a threshold: a 2-3 mm RMS mismatch over the whole object (a
softer material, a different nu, a sag) never fires it. Here every cloud
point counts, and the fit fires whenever the residual is larger than the
depth noise explains (the noise measured on the cloud itself:
``systematic_residual``).

Parameters (all small, all physical):

* smooth external loads along the object: at `stations` axial stations
  (hat functions of the nodes' rest coordinate along the grippers' axis),
  a body-force density in each world direction and a twisting couple about
  the axis. They stand for what the model lacks: gravity and its sag, a
  different stiffness distribution, a pre-curved object;
* each gripper's holding offset across the object's axis (the grasp sits
  off where the model thinks: the paper's Fig. 19);
* the Poisson ratio nu: the online material identification (the
  corotated stress is linear in the Lame parameters, so d x / d nu costs
  one more right-hand side). E is not fitted: under prescribed grippers the
  shape does not depend on it, and with gravity in the model its effect is
  what the loads already stand for.

Residuals are point-to-plane distances from each cloud point to its
nearest sample of the model's visual surface (``SurfaceSampler``), with
Huber weights; the Jacobian is the surface samples' barycentric map times
the FEM's sensitivities (``CorotatedFem.sensitivities``). A prior keeps
unobservable parameters (loads on the hidden side) small. The step is
checked with the nonlinear FEM solve and kept only if it lowers the
robust cost.

Why written here: Open3D's ICP is rigid (and its non-rigid colour-map
optimisation knows no elasticity); no library fits an FEM model's loads and
material to a point cloud.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from shaping.controller.estimator import ShapeCorrection, ShapeMemory
from shaping.controller.fem import CorotatedFem, FemError
from shaping.cell.poses import SIDES
from shaping.controller.knn import CloudNeighbourhood, knn
from shaping.cell.mesh import ObjectMesh
from shaping.cell.registration import IcpMeasurement


@dataclasses.dataclass(frozen=True)
class FitParams:
    stations: int = 5  # axial stations of the load basis
    point_noise: float = 0.0017  # expected std of a cloud point along the normal [m] (the camera's, at its depth)
    neighbours: int = 16  # residuals averaged over this many neighbours to judge a mismatch against noise
    fire_level: float = 2.5e-4  # fit when the systematic (noise-free) residual RMS exceeds this [m]
    # A fit that leaves more systematic residual than this [m] does not explain
    # what the camera sees (a surface texture the model lacks, an object that
    # is not the model's): its parameters are not trusted
    max_unexplained: float = 8e-4
    prior_displacement: float = 0.01  # a priori size of the load correction's node displacements [m]
    prior_offset: float = 0.01  # a priori holding offset [m]
    prior_nu: float = 0.1  # a priori std of nu around the configured value
    identify_material: bool = True
    material_switch: float = 0.025  # the model's nu is changed (refactorised) when the estimate moves this far
    nu_bounds: tuple = (0.0, 0.475)  # P1 tets lock toward 0.5
    huber: float = 2.0  # Huber threshold in noise units
    max_points: int = 1500  # the fit uses at most this many cloud points (a fixed random subset)
    iterations: int = 2  # Gauss-Newton passes (alternating material+offsets, then loads)
    # CG iterations of the FEM's sensitivities (the Jacobian). Measured on diagrams/table4.yaml (camera on,
    # least squares): 3 gave 10 of 11 tasks at true e <= 0.05 and no false success; 2 gave 9 and one
    # false success (0.055 claimed), as did the iterative refinement they replaced
    sensitivity_iterations: int = 3
    # A sigma_e read with no design of the fit's own at hand takes the last design made (by a fit or a read)
    # with the same FEM model, where no node has moved by more than this since [m]. Measured on Table 4 and
    # shaping.yaml (3.11 + Drake 1.51, 118 such reads, 62 with a design of the same material at hand): kept
    # designs within 7.3 mm gave sigma_e within 1 % of a new one's (median 0.1 %); from 7.7 mm, -4 % to +1.6 %
    sensitivity_reuse_distance: float = 0.005
    # The fit's final residuals (its mismatch test, its sigma_e read, the fitness reported) keep the
    # correspondences searched at its start, the samples moved with the shape, where no node moved more
    # than this [m] in the fit; farther, they are searched anew at the final shape
    research_distance: float = 0.002
    # A fit's linearised pass takes the last design made with every parameter free (kept_design) where it
    # was made with the pass's FEM model and no node has moved more than this since [m], instead of
    # linearising the FEM again (25 columns of block CG, 11-18 ms at 565 nodes): a Gauss-Newton step on a
    # Jacobian of a shape a few mm away, checked on the cost as every step is. 0: every pass linearises
    fit_reuse_distance: float = 0.005


@dataclasses.dataclass(frozen=True)
class FitState(ShapeMemory):
    """What the fit keeps between iterations: the load coefficients (in the
    basis of ``load_basis``) and their nodal loads, the holding offsets, the
    Poisson ratio (the running estimate and the one the model is solved
    with), the last corrected shape (a re-solve's warm start) and the
    report's last measured ICP transform."""

    theta: np.ndarray  # (4 * stations,) load coefficients
    loads: np.ndarray | None  # (n, 3) [N]
    holding_offsets: np.ndarray  # (2, 3) [m]
    nu_estimate: float
    nu_model: float
    x_last: np.ndarray | None = None  # the last corrected shape: the next re-solve starts there
    # the report's ICP transform cloud -> model where it was last taken (measured when read: the correction
    # takes it where the cloud disagrees with the model, and carries it where the cloud agrees)
    icp: IcpMeasurement | None = None

    @property
    def empty(self) -> bool:
        return False  # a fit's state always stands for a model (its material, at least)

    def correction(self, x_pred: np.ndarray | None = None) -> ShapeCorrection:
        return ShapeCorrection(holding_offsets=self.holding_offsets, loads=self.loads, poissons_ratio=self.nu_model)

    @staticmethod
    def initial(stations: int, nu: float) -> "FitState":
        return FitState(np.zeros(4 * stations), None, np.zeros((2, 3)), nu, nu)


@dataclasses.dataclass
class FitResult:
    x: np.ndarray  # (n, 3) corrected tet node positions
    state: FitState
    fired: bool
    residual_rms: float  # smoothed point-to-plane residual after the fit [m]
    residual_rms_before: float
    accepted: bool
    explained: bool = True  # the fit's systematic residual is under max_unexplained
    # each fitted cloud point's distance to the nearest surface sample at x (the fitness, eq. 10, from them)
    nearest_distance: np.ndarray | None = None
    # what the fit last found at x, for `uncertainty` at the same x (no second search): the
    # residuals, each point's sample and its normal, and the points' neighbours in the cloud
    at_x: tuple | None = None
    # the parameters' sensitivities the fit last linearised (G, scale, number of load columns), every
    # parameter free, made within one Gauss-Newton step of x with x's material (or the kept design it
    # took, made within fit_reuse_distance of where it started): `uncertainty` takes them
    # instead of linearising again (DESIGN "bounded claim"). None: the fit did not make both stages', or
    # made them with a material it then switched from.
    design: tuple | None = None
    # the linearised passes it made, in order ("material", "loads"): what the fit cost (the
    # correction's time per kind of pass, `CorrectionResult.pass_kind`)
    passes: tuple = ()


def surface_map(mesh: ObjectMesh, tri_of: np.ndarray, w: np.ndarray) -> sp.csr_matrix:
    """The (samples x tet nodes) matrix that takes tet node positions to the
    surface samples: each sample's triangle weights times its three visual
    vertices' barycentric weights (12 entries a row)."""
    tri = mesh.visual_tris[tri_of]  # (k, 3) visual vertices
    rows = np.repeat(np.arange(len(tri_of)), 12)
    cols = mesh.tets[mesh.bary_tet[tri]].reshape(len(tri_of), 12)  # (k, 3 vertices, 4 nodes)
    vals = (w[:, :, None] * mesh.bary_weights[tri]).reshape(len(tri_of), 12)
    return sp.csr_matrix((vals.ravel(), (rows, cols.ravel())), shape=(len(tri_of), mesh.num_nodes))


def axial_coordinate(rest_nodes: np.ndarray, holding: dict) -> np.ndarray:
    """Each node's rest coordinate along the line from the right holding
    nodes' centroid (0) to the left ones' (1), clipped to [0, 1]."""
    c_r, c_l = rest_nodes[holding["right"]].mean(axis=0), rest_nodes[holding["left"]].mean(axis=0)
    a = c_l - c_r
    return np.clip((rest_nodes - c_r) @ a / (a @ a), 0.0, 1.0)


def load_basis(x: np.ndarray, s: np.ndarray, node_volume: np.ndarray, stations: int, axis: np.ndarray) -> np.ndarray:
    """(3n, 4 * stations): at each station a hat function of s times the
    node's volume (a body force density of 1 N/m^3), in world x, y, z, and a
    twisting couple about `axis` through the station's centroid."""
    n = len(x)
    knots = np.linspace(0.0, 1.0, stations)
    h = 1.0 / max(stations - 1, 1)
    phi = np.clip(1.0 - np.abs(s[:, None] - knots[None, :]) / h, 0.0, None)  # (n, S)
    a = axis / np.linalg.norm(axis)
    B = np.zeros((n, 3, 4 * stations))
    for j in range(stations):
        wj = phi[:, j] * node_volume
        for d in range(3):
            B[:, d, 4 * j + d] = wj
        if wj.sum() > 0:
            c = (wj[:, None] * x).sum(axis=0) / wj.sum()
            arm = x - c
            arm -= (arm @ a)[:, None] * a  # radial part
            B[:, :, 4 * j + 3] = wj[:, None] * np.cross(a, arm) / max(np.sqrt((wj * (arm ** 2).sum(1)).sum() / wj.sum()), 1e-6)
    return B.reshape(3 * n, 4 * stations)


def _p(nu: float) -> float:
    """nu / (1 - nu), the Poisson ratio's parameter in the fit."""
    return nu / (1.0 - nu)


def neighbours(cloud: np.ndarray, k: int) -> np.ndarray:
    """(m, k) indices of each cloud point's k nearest cloud points (itself included)."""
    return knn(cloud, cloud, k)[0]


def systematic_residual(cloud: np.ndarray, r: np.ndarray, k: int,
                        tree: cKDTree | None = None, idx: np.ndarray | None = None) -> tuple[float, float, float]:
    """(smoothed RMS, systematic RMS, noise std) of residuals r at the cloud
    points. Averaging over k neighbours keeps a smooth error s and divides
    white noise by sqrt(k): raw^2 = s^2 + sigma^2, smoothed^2 = s^2 +
    sigma^2 / k, so the noise is measured from the data itself (the camera
    at hand, not its data sheet) and s = sqrt(smoothed^2 - sigma^2 / k)."""
    if len(cloud) == 0:
        return float("nan"), float("nan"), float("nan")
    if idx is None:
        k = min(k, len(cloud))
        tree = tree or cKDTree(cloud)
        _, idx = tree.query(cloud, k=k)
        idx = np.asarray(idx).reshape(len(cloud), k)
    k = idx.shape[1]
    sm2 = float(np.mean(r[idx].mean(axis=1) ** 2))
    raw2 = float(np.mean(r ** 2))
    sigma2 = max(raw2 - sm2, 0.0) / (1.0 - 1.0 / k) if k > 1 else 0.0
    return float(np.sqrt(sm2)), float(np.sqrt(max(sm2 - sigma2 / k, 0.0))), float(np.sqrt(sigma2))


class CloudFit:
    """The fit for one model mesh (see the module doc)."""

    def __init__(self, mesh: ObjectMesh, holding: dict, sampler, nu_reference: float,
                 params: FitParams = FitParams()):
        self.mesh, self.holding, self.sampler, self.params = mesh, holding, sampler, params
        self.nu_reference = float(nu_reference)  # the configured nu: the prior on nu is centred there
        self.S = surface_map(mesh, sampler.tri_of, sampler.w)
        self.s = axial_coordinate(mesh.nodes, holding)
        self.fixed = np.sort(np.concatenate([holding[side] for side in SIDES]))
        # the last design made with every parameter free, for a sigma_e read near it (FitParams'
        # sensitivity_reuse_distance): (its FEM model, the shape it was made at, (G, scale, nl)). A cache
        # of what would be computed again, as the FEM models keep their factors: it makes a read's
        # numbers depend on the reads and fits before it, as those do
        self._kept_design = None

    def fit_subset(self, m: int) -> np.ndarray | None:
        """Which of a cloud's m points a fit judges: None for all of them,
        else a fixed random subset of `max_points` (the same points every
        pass of a fit, and for a sigma_e read of the same cloud)."""
        if m <= self.params.max_points:
            return None
        return np.random.default_rng(0).choice(m, self.params.max_points, replace=False)

    def _neighbours(self, cloud: np.ndarray, hood: CloudNeighbourhood | None) -> np.ndarray:
        """Each point's `neighbours` nearest points of the cloud: the given
        neighbourhood's where it is this cloud's, else searched."""
        k = min(self.params.neighbours, len(cloud))
        if hood is not None and hood.knn.shape[1] == k and hood.describes(cloud):
            return hood.knn
        return neighbours(cloud, self.params.neighbours)

    def explains(self, x: np.ndarray, cloud: np.ndarray) -> tuple[bool, float]:
        """Whether the shape x explains the cloud: its systematic residual
        (noise taken out, ``systematic_residual``) under max_unexplained;
        and that residual [m]."""
        p = self.params
        sel = self.fit_subset(len(cloud))
        if sel is not None:
            cloud = cloud[sel]
        r = self.residuals(x, cloud)[0]
        sys_r = systematic_residual(cloud, r, p.neighbours, idx=neighbours(cloud, p.neighbours))[1]
        return bool(sys_r <= p.max_unexplained), sys_r

    def residuals(self, x: np.ndarray, cloud: np.ndarray, surface=None):
        """Point-to-plane residuals of the cloud against the surface at x,
        and each point's sample index and normal. `surface`: (samples,
        normals, each cloud point's nearest sample and its distance) at x when
        the caller has them (no second search). Returns (r, sample index,
        normal, distance to the sample) per cloud point."""
        if surface is not None:
            pts, nrm, k, dist = surface
        else:
            pts, nrm = self.sampler.points_normals(self.mesh.visual_positions(x))
            idx, d = knn(pts, cloud, 1)
            k, dist = idx[:, 0], d[:, 0]
        r = np.einsum("ij,ij->i", nrm[k], cloud - pts[k])
        return r, k, nrm[k], dist

    def fit(self, x: np.ndarray, cloud: np.ndarray, X_WG: dict, state: FitState,
            fem_for: Callable[[ShapeCorrection], CorotatedFem],
            predict: Callable[[dict, ShapeCorrection, np.ndarray], np.ndarray], force: bool = False,
            surface=None, neighbourhood: CloudNeighbourhood | None = None) -> FitResult:
        """One fit at the measured poses X_WG, starting from x (the model's
        prediction with `state`'s correction applied); `fem_for` gives the
        FEM model a correction is solved with, `predict(X_WG, correction,
        x0)` re-solves with a new correction starting from x0. `surface`:
        (samples, normals, each cloud point's nearest sample and its
        distance) at x, when the caller has searched them already;
        `neighbourhood`: the fitted points' neighbourhood, when the caller
        has made it (`fit_subset`, then ``CloudNeighbourhood``)."""
        p = self.params
        sel = self.fit_subset(len(cloud))  # a fixed subset: the same points every pass of this fit
        if sel is not None:
            cloud = cloud[sel]
            if surface is not None:
                surface = (surface[0], surface[1], surface[2][sel], surface[3][sel])
        nb = self._neighbours(cloud, neighbourhood)
        r, k, nrm, dist = self.residuals(x, cloud, surface)
        before, systematic, _ = systematic_residual(cloud, r, p.neighbours, idx=nb)
        if not force and systematic <= p.fire_level:
            return FitResult(x, state, False, before, before, False, nearest_distance=dist, at_x=(r, k, nrm, nb))
        n = self.mesh.num_nodes
        a, u, v = self._frame(X_WG)
        best_x, best_state, best_cost = x, state, self._cost(r, p)
        cur_x, cur_state = x, state
        res_cur = (r, k, nrm, dist)  # the residuals at cur_x
        nu_at_x = state.nu_model  # the nu that cur_x was solved with (to first order)
        accepted = False
        designs = {}  # stage -> (G, scale, nl, the model's nu it was solved with): the last of each
        passes = []
        for it in range(p.iterations):
            # Staged: the material (a global, physical parameter) and the grasp
            # offsets first, with the loads frozen; then the loads, for what
            # the material cannot explain, with the material frozen. Fitted
            # jointly, smooth loads on the seen faces absorb a nu mismatch and
            # leave the hidden side wrong.
            material_stage = p.identify_material and it % 2 == 0
            if not material_stage and it > 0:
                if systematic_residual(cloud, res_cur[0], p.neighbours, idx=nb)[1] <= p.fire_level:
                    break  # the material explains what the camera sees: no loads needed
            fem = fem_for(cur_state.correction())
            stage = "material" if material_stage else "loads"
            kept = self._kept(cur_x, fem, p.fit_reuse_distance)
            if kept is not None:  # every parameter's columns, made near cur_x with this model (the frozen unused)
                (G, scale, nl), B = kept[2], kept[3]
            else:
                G, scale, nl, B = self._design(cur_x, fem, a, u, v, stage, nu_at_x)
            designs[stage] = (G, scale, nl, cur_state.nu_model, B, kept is not None)
            passes.append(stage)
            material = p.identify_material
            Gs = G * scale
            r, k, nrm, _ = res_cur
            J = self._jacobian(Gs, k, nrm)
            sigma = max(p.point_noise, 1e-6)
            w = self._huber_weights(r, sigma, p)
            A = (J * w[:, None]).T @ J / sigma ** 2
            b = -(J * w[:, None]).T @ r / sigma ** 2
            P = Gs.shape[1]
            Prior = self._prior(Gs, nl, material)
            theta_cur = np.zeros(P)
            theta_cur[:nl] = cur_state.theta / np.where(scale[:nl] > 0, scale[:nl], 1.0)
            off = cur_state.holding_offsets
            theta_cur[nl:nl + 4] = [off[0] @ u / 1e-3, off[0] @ v / 1e-3, off[1] @ u / 1e-3, off[1] @ v / 1e-3]
            if material:
                theta_cur[nl + 4] = (_p(nu_at_x) - _p(self.nu_reference)) / 0.01
            A += Prior
            b -= Prior @ theta_cur
            frozen = np.zeros(P, bool)
            if material_stage:
                frozen[:nl] = True
            elif material:
                frozen[nl + 4:] = True
            A[frozen, :] = 0.0
            A[:, frozen] = 0.0
            A[frozen, frozen] = 1.0
            b[frozen] = 0.0
            try:
                dtheta = np.linalg.solve(A, b)
            except np.linalg.LinAlgError:
                break
            improved = False
            for t in (1.0, 0.5, 0.25):  # halving line search
                cand = self._candidate(cur_state, t * dtheta, scale, B, nl, u, v, material, nu_at_x, n)
                if material and cand.nu_model != cur_state.nu_model:
                    # the model's nu is switched: re-solve it. Taken to first order (as every other step),
                    # the switching steps left stalled runs far off (held-out dev tasks 11 and 14 ended at
                    # true e 0.12 and 0.069 against 0.048 and 0.048, Python 3.12): nu moves far in one step
                    # toward P1's locking, where the shape is not linear in it
                    try:
                        x_new = predict(X_WG, cand.correction(), cur_x)
                    except (FemError, ValueError):
                        continue
                    if cand.nu_estimate != cand.nu_model:  # the rest of the estimate, to first order
                        x_new = x_new + (G[:, nl + 4] * (_p(cand.nu_estimate) - _p(cand.nu_model))).reshape(n, 3)
                else:
                    # to first order through the sensitivities (the next iteration's solve
                    # with the kept correction is the nonlinear one)
                    x_new = cur_x + ((G * scale) @ (t * dtheta)).reshape(n, 3)
                # this pass's correspondences, the surface moved through its map (no new search)
                p_new = self.S[k] @ x_new
                r_new = np.einsum("ij,ij->i", nrm, cloud - p_new)
                cost = self._cost(r_new, p)
                if cost < best_cost:
                    best_x, best_state, best_cost, accepted, improved = x_new, cand, cost, True, True
                    cur_x, cur_state, nu_at_x = x_new, cand, cand.nu_estimate
                    # the next pass keeps this pass's correspondences (each point's sample and its
                    # normal, the samples moved with x): ICP's fixed correspondences within a fit,
                    # no new search (a search is 3-4 ms on a sponge's 6 000 samples, 6-7 ms on a
                    # convoluted foam's 15 700); the fit's last shape keeps them too where it moved
                    # little from where they were searched (below)
                    res_cur = (r_new, k, nrm, np.linalg.norm(cloud - p_new, axis=1))
                    break
            if not improved:
                break
        moved = float(np.linalg.norm(best_x - x, axis=1).max()) if best_x is not x else 0.0
        if moved > p.research_distance:  # moved far from its correspondences' shape: searched anew there
            res_cur = self.residuals(best_x, cloud)
        r_best, k_best, n_best, d_best = res_cur
        smoothed_after, systematic_after, _ = systematic_residual(cloud, r_best, p.neighbours, idx=nb)
        best_state = dataclasses.replace(best_state, x_last=best_x)
        design = self._joint_design(designs, best_state.nu_model)
        if design is not None and not designs["loads"][5]:  # a new loads design: kept from here (not a reused one)
            self._kept_design = (fem_for(best_state.correction()), np.array(best_x, float), design,
                                 designs["loads"][4])
        return FitResult(best_x, best_state, True, smoothed_after, before, accepted,
                         explained=systematic_after <= p.max_unexplained, nearest_distance=d_best,
                         at_x=(r_best, k_best, n_best, nb), design=design, passes=tuple(passes))

    def _joint_design(self, designs: dict, nu_model: float) -> tuple | None:
        """The sensitivities of every parameter from the fit's last loads
        pass and (identifying the material) its last material pass, both
        solved with the final material model: the loads' and offsets'
        columns from the one, nu's from the other (each pass zeroes the
        columns it freezes). None when a pass is missing or another
        material was solved since."""
        if "loads" not in designs or designs["loads"][3] != nu_model:
            return None
        G, scale, nl = designs["loads"][:3]
        if not self.params.identify_material:
            return G, scale, nl
        if "material" not in designs or designs["material"][3] != nu_model:
            return None
        if designs["loads"][5] and designs["material"][5]:
            return G, scale, nl  # both passes took the kept design: it is the joint one
        G, scale = G.copy(), scale.copy()
        G[:, nl + 4] = designs["material"][0][:, nl + 4]
        return G, scale, nl


    def _frame(self, X_WG: dict):
        """The grippers' axis and two directions across it (the holding offsets')."""
        axis = X_WG["left"].translation() - X_WG["right"].translation()
        a = axis / np.linalg.norm(axis)
        u = np.cross(a, [0.0, 0.0, 1.0])
        if np.linalg.norm(u) < 1e-6:
            u = np.cross(a, [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        return a, u, np.cross(a, u)

    def _design(self, x: np.ndarray, fem: CorotatedFem, a, u, v, stage: str, nu_at_x: float):
        """The parameters' sensitivities at x, (3n, P) in the fit's units
        (loads scaled to 1 mm RMS of node motion, offsets per mm, nu's
        parameter in steps of 0.01): G (unscaled), the scale, the number of
        load columns and the load basis. `stage`: "material" (the loads'
        columns zero), "loads" (the material's zero) or "all". The material
        pass has no load basis (None: its load steps are zero)."""
        p = self.params
        n = self.mesh.num_nodes
        B = None if stage == "material" else load_basis(x, self.s, fem._node_vol / 4.0, p.stations, a)
        D = np.zeros((3 * n, 4))
        for i, side in enumerate(SIDES):
            for j, dirn in enumerate((u, v)):
                col = np.zeros((n, 3))
                col[self.holding[side]] = dirn * 1e-3  # 1 mm
                D[:, 2 * i + j] = col.ravel()
        material = p.identify_material
        nl = 4 * p.stations  # load_basis's columns
        # only the columns this pass frees (the frozen ones stay zero)
        if stage == "material":
            Gd = fem.sensitivities(x, self.fixed, None, D, material=True, iterations=p.sensitivity_iterations)
            G = np.hstack([np.zeros((3 * n, nl)), Gd])
        else:
            with_material = material and stage == "all"
            Gd = fem.sensitivities(x, self.fixed, B, D, material=with_material, iterations=p.sensitivity_iterations)
            G = np.hstack([Gd, np.zeros((3 * n, 1))]) if material and not with_material else Gd
        scale = np.ones(G.shape[1])
        if stage != "material":  # in the material pass the loads are frozen: their scale is unused
            rms_cols = np.sqrt((G[:, :nl] ** 2).reshape(n, 3, nl).sum(1).mean(0))
            scale[:nl] = np.where(rms_cols > 0, 1e-3 / np.maximum(rms_cols, 1e-300), 0.0)
        if material:
            # nu as p = nu / (1 - nu), in steps of 0.01: the shape responds
            # nearly linearly to p (to nu it saturates toward 0.5, and a
            # linear step in nu overshoots)
            G[:, nl + 4] *= (1.0 - nu_at_x) ** 2
            scale[nl + 4] = 0.01
        return G, scale, nl, B

    def _jacobian(self, Gs: np.ndarray, k: np.ndarray, nrm: np.ndarray) -> np.ndarray:
        """The point-to-plane residuals' Jacobian (points x P): each cloud
        point's sample k moved through the surface map, along its normal."""
        # one sparse product over every column of the three coordinates (Gs's rows are node-major, so a
        # node's row of the (n, 3P) view holds its x, y, z columns): 0.5 ms where three, each of a strided
        # copy, took 1.3 (1 500 points, 25 columns); each entry sums the same terms in the same order
        Y = (self.S[k] @ Gs.reshape(self.mesh.num_nodes, -1)).reshape(len(k), 3, -1)
        return -sum(nrm[:, d, None] * Y[:, d, :] for d in range(3))

    def _prior(self, Gs: np.ndarray, nl: int, material: bool) -> np.ndarray:
        """The prior's information (P x P). The prior on the loads is on the
        displacement field they make, summed over all nodes (hidden ones
        too): a pattern that moves the unseen side a lot but the seen side
        little is costly, as it should be."""
        p = self.params
        P = Gs.shape[1]
        Prior = np.zeros((P, P))
        Gl = Gs[:, :nl]
        Prior[:nl, :nl] = Gl.T @ Gl / p.prior_displacement ** 2
        Prior[nl:nl + 4, nl:nl + 4] = np.eye(4) * (1e-3 / p.prior_offset) ** 2
        if material:
            Prior[nl + 4, nl + 4] = (0.01 * (1.0 - self.nu_reference) ** 2 / p.prior_nu) ** 2
        return Prior

    def uncertainty(self, x: np.ndarray, cloud: np.ndarray, X_WG: dict, state: FitState,
                    fem_for: Callable[[ShapeCorrection], CorotatedFem], at_x: tuple | None = None,
                    design: tuple | None = None, neighbourhood: CloudNeighbourhood | None = None) -> float:
        """sigma_e [m]: the expected size, in eq. 28's norm (all 3n
        coordinates), of the corrected model's error x_true - x that the
        fit's parameters leave, hidden side included (DESIGN "bounded
        claim"). The Gauss-Newton normal matrix at x with every parameter
        free, prior included, is their posterior information; through the
        FEM's sensitivities G it gives the nodes' covariance
        G A^-1 G^T, and sigma_e = sqrt(trace) (by the triangle inequality
        ||m* - x_true|| <= e + ||x_true - x||, and the norm of a Gaussian
        error is about the root of its covariance's trace).

        The cloud's information is weighed by the residual the fit leaves:
        white noise per point (as measured on the cloud itself,
        ``systematic_residual``) plus the systematic part, correlated over
        `neighbours` points (counted once per neighbourhood). What the
        camera cannot see (the far side's loads, a round rod's twist and
        slide along its axis) keeps its prior, and sigma_e says so.

        `at_x`: the fit's own residuals at this x and cloud (`FitResult.at_x`),
        the same numbers a search here would find. `design`: the fit's own
        last sensitivities (`FitResult.design`), made within a Gauss-Newton
        step of x: a linearisation of the FEM (10-20 ms at 565 nodes) is
        then saved, for a sigma_e within 2 % of a new one's (0.5 % median
        over the 104 reads of Table 4 and shaping.yaml runs that had one).
        Without one, the last design made near x with the same model
        (`kept_design`: a fit's or an earlier read's) is taken, and a new
        one is kept for the reads after."""
        p = self.params
        sel = self.fit_subset(len(cloud))
        if sel is not None:
            cloud = cloud[sel]
        fem = fem_for(state.correction()) if design is None else None
        if design is None:
            design = self.kept_design(x, fem)
        if design is not None:
            G, scale, nl = design
        else:
            a, u, v = self._frame(X_WG)
            G, scale, nl, B = self._design(x, fem, a, u, v, "all", state.nu_estimate)
            self._kept_design = (fem, np.array(x, float).reshape(-1, 3), (G, scale, nl), B)
        Gs = G * scale
        if at_x is not None:
            r, k, nrm, nb = at_x
        else:
            r, k, nrm, _ = self.residuals(x, cloud)
            nb = self._neighbours(cloud, neighbourhood)
        J = self._jacobian(Gs, k, nrm)
        _, systematic, noise = systematic_residual(cloud, r, p.neighbours, idx=nb)
        var = max(noise, p.point_noise * 0.25) ** 2 + p.neighbours * systematic ** 2
        w = self._huber_weights(r, np.sqrt(var), p)
        A = (J * w[:, None]).T @ J / var + self._prior(Gs, nl, p.identify_material)
        try:
            cov = np.linalg.inv(A)
        except np.linalg.LinAlgError:
            return float("inf")
        return float(np.sqrt(max(np.trace(cov @ (Gs.T @ Gs)), 0.0)))

    def kept_design(self, x: np.ndarray, fem: CorotatedFem) -> tuple | None:
        """The last design made with every parameter free (by a fit or a
        sigma_e read), where it was made with `fem` and no node of x has
        moved by more than `sensitivity_reuse_distance` from where it was
        made; else None."""
        kept = self._kept(x, fem, self.params.sensitivity_reuse_distance)
        return None if kept is None else kept[2]

    def _kept(self, x: np.ndarray, fem: CorotatedFem, distance: float) -> tuple | None:
        """The kept design (its model, shape, (G, scale, nl) and load basis)
        where it was made with `fem` and no node of x is farther than
        `distance` from where it was made; else None."""
        kept = self._kept_design
        if kept is None or kept[0] is not fem or distance <= 0:
            return None
        moved = np.linalg.norm(np.asarray(x, float).reshape(-1, 3) - kept[1], axis=1).max()
        return kept if moved <= distance else None

    def _candidate(self, state: FitState, dtheta: np.ndarray, scale: np.ndarray, B: np.ndarray, nl: int,
                   u: np.ndarray, v: np.ndarray, material: bool, nu_at_x: float, n: int) -> FitState:
        """The fit state after a (scaled) step dtheta from `state`."""
        p = self.params
        step = dtheta[:nl] * scale[:nl]
        loads = state.loads.copy() if state.loads is not None else np.zeros((n, 3))
        if B is not None:  # (the material pass moves no load)
            loads += (B @ step).reshape(n, 3)
        offsets = state.holding_offsets.copy()
        for i in range(2):
            offsets[i] += 1e-3 * (dtheta[nl + 2 * i] * u + dtheta[nl + 2 * i + 1] * v)
        nu_est, nu_model = state.nu_estimate, state.nu_model
        if material:
            lo, hi = p.nu_bounds
            q = _p(nu_at_x) + 0.01 * dtheta[nl + 4]
            nu_est = float(np.clip(q / (1.0 + q), lo, hi))
            if abs(nu_est - nu_model) >= p.material_switch:
                nu_model = round(nu_est / 0.005) * 0.005
        return FitState(state.theta + step, loads, offsets, nu_est, nu_model, x_last=state.x_last)

    @staticmethod
    def _huber_weights(r: np.ndarray, sigma: float, p: FitParams) -> np.ndarray:
        t = p.huber * sigma
        a = np.abs(r)
        return np.where(a <= t, 1.0, t / np.maximum(a, 1e-300))

    @staticmethod
    def _cost(r: np.ndarray, p: FitParams) -> float:
        t = p.huber * p.point_noise
        a = np.abs(r)
        return float(np.sum(np.where(a <= t, 0.5 * a ** 2, t * (a - 0.5 * t))))
