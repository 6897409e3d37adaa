"""Quasi-static corotated linear elasticity on P1 tetrahedra.

The controller's own FEM model of the object (the paper's SOFA scene, eq.
25): given prescribed positions for some nodes (the holding nodes moved
rigidly with each gripper, and any extra Dirichlet sets such as an ICP
correction), the other nodes settle to static equilibrium.

Why written here: Drake's FEM is dynamic only (no quasi-static solve is
exposed in pydrake) and scikit-fem has no corotated model; scipy gives the
sparse LU. What is ours is the small amount of element math:

* element stiffness of isotropic linear elasticity, K_ab = V (lambda g_a g_b^T +
  mu g_b g_a^T + mu (g_a . g_b) I), g_a the P1 shape gradients (standard);
* corotation ("stiffness warping", Mueller & Gross 2004): each element's
  rotation R from the polar decomposition of F = Ds Dm^-1 (batched SVD);
  element force f = R K (R^T x - X), so rigid motions give zero force at any
  angle, which plain linear elasticity does not;
* the solve: inexact Newton on the free nodes with the warped tangent
  sum R K R^T applied matrix-free, inner conjugate gradients preconditioned by
  the LU factorisation of the rest stiffness (one per Dirichlet set, cached).
  A control-step solve (a few mm of gripper motion, warm-started) needs a few
  iterations of a few cheap vectorised products.

Stress: small-strain Cauchy stress in the element's rotated frame,
sigma = 2 mu eps + lambda tr(eps) I with eps = sym(R^T F) - I; von Mises per
element, and per node as the volume-weighted mean of its elements.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from shaping.mesh import MeshError, tet_signed_volumes, validate_tet_mesh


class FemError(RuntimeError):
    """A solve was set up wrongly or did not converge."""


@dataclasses.dataclass
class SolveInfo:
    iterations: int
    cg_iterations: int
    max_step_m: float
    residual_n: float


def lame(youngs_modulus: float, poissons_ratio: float) -> tuple[float, float]:
    E, nu = youngs_modulus, poissons_ratio
    return E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))


def polar_rotations(F: np.ndarray, tol: float = 1e-12, max_iterations: int = 30) -> np.ndarray:
    """Rotation part of each 3x3 matrix (m, 3, 3) by the scaled Newton
    iteration X <- (g X + X^-T / g) / 2 (Higham), with X^-T from cofactors:
    ten times faster than a batched SVD and quadratically convergent. A
    matrix with det <= 0 (an inverted element) falls back to the SVD."""
    X = np.array(F, float, copy=True)
    bad = None
    for _ in range(max_iterations):
        c0, c1, c2 = X[:, :, 0], X[:, :, 1], X[:, :, 2]
        cof = np.stack([np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)], axis=2)
        det = np.einsum("mi,mi->m", c0, cof[:, :, 0])
        if bad is None:
            bad = det <= 1e-300
            if bad.any():
                det = np.where(bad, 1.0, det)
        g = np.abs(det) ** (-1.0 / 3.0)
        Xn = 0.5 * (g[:, None, None] * X + cof / (g * det)[:, None, None])
        change = np.abs(Xn - X).max()
        X = Xn
        if change < tol:
            break
    if bad.any():
        U, _, Vt = np.linalg.svd(F[bad])
        d = np.sign(np.linalg.det(U @ Vt))
        U[:, :, 2] *= d[:, None]
        X[bad] = U @ Vt
    return X


def von_mises(sigma: np.ndarray) -> np.ndarray:
    s = sigma
    return np.sqrt(
        0.5 * ((s[:, 0, 0] - s[:, 1, 1]) ** 2 + (s[:, 1, 1] - s[:, 2, 2]) ** 2 + (s[:, 2, 2] - s[:, 0, 0]) ** 2)
        + 3.0 * (s[:, 0, 1] ** 2 + s[:, 1, 2] ** 2 + s[:, 2, 0] ** 2)
    )


class CorotatedFem:
    """The precomputed model of one tet mesh and material."""

    def __init__(self, nodes: np.ndarray, tets: np.ndarray, youngs_modulus: float, poissons_ratio: float,
                 mass_density: float = 10.0, gravity: np.ndarray | None = None):
        nodes = np.asarray(nodes, float)
        tets = np.asarray(tets, np.int64)
        validate_tet_mesh(nodes, tets, source="FEM mesh")
        if not youngs_modulus > 0 or not -1 < poissons_ratio < 0.5 or not mass_density > 0:
            raise FemError("material needs E > 0, -1 < nu < 0.5 and a positive density")
        self.X = nodes
        self.tets = tets
        self.n = len(nodes)
        self.lam, self.mu = lame(youngs_modulus, poissons_ratio)
        Dm = np.stack([nodes[tets[:, k]] - nodes[tets[:, 0]] for k in (1, 2, 3)], axis=2)
        self.Dm_inv = np.linalg.inv(Dm)
        self.vol = tet_signed_volumes(nodes, tets)
        g = np.empty((len(tets), 4, 3))
        g[:, 1:, :] = self.Dm_inv  # row k of Dm^-1 is grad N_k
        g[:, 0, :] = -self.Dm_inv.sum(axis=1)
        self.grads = g
        V = self.vol[:, None, None, None, None]
        eye = np.eye(3)
        ga = g[:, :, None, :, None]  # a, i
        gb = g[:, None, :, None, :]  # b, j
        K = V * (self.lam * ga * gb + self.mu * (g[:, None, :, :, None] * g[:, :, None, None, :]))
        dot = np.einsum("mai,mbi->mab", g, g)
        K = K + V * self.mu * dot[:, :, :, None, None] * eye
        # (m, a, b, i, j) -> (m, 3a+i, 3b+j)
        self.Ke = K.transpose(0, 1, 3, 2, 4).reshape(len(tets), 12, 12)
        self.dofs = (3 * tets[:, :, None] + np.arange(3)).reshape(len(tets), 12)
        rows = np.repeat(self.dofs, 12, axis=1).ravel()
        cols = np.tile(self.dofs, (1, 12)).ravel()
        self._rows, self._cols = rows, cols
        self.K0 = sp.csr_matrix((self.Ke.ravel(), (rows, cols)), shape=(3 * self.n, 3 * self.n))
        self.X_e = nodes[tets].reshape(len(tets), 12)
        self.KX = np.einsum("mij,mj->mi", self.Ke, self.X_e)  # K (X) per element, rest frame
        # Lumped gravity load (rho g V / 4 per node of each element).
        self.f_ext = np.zeros(3 * self.n)
        if gravity is not None:
            w = mass_density * np.abs(self.vol) / 4.0
            nodal = np.bincount(tets.ravel(), weights=np.repeat(w, 4), minlength=self.n)
            self.f_ext = (nodal[:, None] * np.asarray(gravity, float)[None, :]).ravel()
        self._lu_cache: dict = {}
        self._node_vol = np.bincount(tets.ravel(), weights=np.repeat(np.abs(self.vol), 4), minlength=self.n)

    # -- element kinematics --------------------------------------------------
    def deformation_gradients(self, x: np.ndarray) -> np.ndarray:
        Ds = np.stack([x[self.tets[:, k]] - x[self.tets[:, 0]] for k in (1, 2, 3)], axis=2)
        return Ds @ self.Dm_inv

    def _assemble_vec(self, fe):
        return np.bincount(self.dofs.ravel(), weights=fe.ravel(), minlength=3 * self.n)

    def internal_forces(self, x: np.ndarray) -> np.ndarray:
        """Elastic forces on the nodes (3n), the negative of the residual."""
        x = np.asarray(x, float)
        R = polar_rotations(self.deformation_gradients(x))
        return -self._assemble_vec(self._element_forces(R, x.ravel()))

    def _element_forces(self, R: np.ndarray, xf: np.ndarray) -> np.ndarray:
        """R K (R^T x_e - X_e) per element (m, 12)."""
        RKX = (self.KX.reshape(-1, 4, 3) @ R.transpose(0, 2, 1)).reshape(-1, 12)
        return self._apply_rotated(R, xf[self.dofs]) - RKX

    # -- the solve ------------------------------------------------------------
    def _lu(self, fixed_dofs: np.ndarray):
        key = fixed_dofs.tobytes()
        lu = self._lu_cache.get(key)
        if lu is None:
            free = np.setdiff1d(np.arange(3 * self.n), fixed_dofs)
            if len(free) == 0:
                raise FemError("every node is prescribed: nothing to solve")
            K = self.K0[free][:, free].tocsc()
            try:
                lu = (free, spla.splu(K))
            except RuntimeError as e:
                raise FemError(f"the stiffness is singular for this set of fixed nodes ({e})") from e
            if len(self._lu_cache) > 32:
                self._lu_cache.pop(next(iter(self._lu_cache)))
            self._lu_cache[key] = lu
        return lu

    def _tangent_lu(self, R: np.ndarray, free: np.ndarray):
        """LU of the warped tangent sum R K R^T on the free dofs."""
        m = len(R)
        Rb = np.zeros((m, 12, 12))
        for a in range(4):
            Rb[:, 3 * a:3 * a + 3, 3 * a:3 * a + 3] = R
        Kr = Rb @ self.Ke @ Rb.transpose(0, 2, 1)
        K = sp.csr_matrix((Kr.ravel(), (self._rows, self._cols)), shape=(3 * self.n, 3 * self.n))
        return spla.splu(K[free][:, free].tocsc())

    def _apply_rotated(self, R: np.ndarray, v_e: np.ndarray) -> np.ndarray:
        """Per element R K R^T v_e without forming R K R^T (m, 12)."""
        m = len(R)
        local = (v_e.reshape(m, 4, 3) @ R).reshape(m, 12, 1)  # rows R^T v_a
        f = (self.Ke @ local).reshape(m, 4, 3)
        return (f @ R.transpose(0, 2, 1)).reshape(m, 12)  # rows R f_a

    def solve(self, fixed_nodes: np.ndarray, fixed_positions: np.ndarray, x0: np.ndarray | None = None,
              xtol: float = 1e-5, max_iterations: int = 60, cg_tol: float = 1e-3) -> tuple[np.ndarray, SolveInfo]:
        """Static equilibrium with `fixed_nodes` (k,) placed at `fixed_positions`
        (k, 3). Starts from x0 (the last solution: warm start) or the rest
        shape. Returns the node positions (n, 3) and solve statistics.

        The inner solves are preconditioned by the LU of the warped tangent
        at an earlier solution (kept between calls and refreshed when it
        stops being a good approximation), so a small warm-started step needs
        only a few matrix-free products."""
        fixed_nodes = np.asarray(fixed_nodes, np.int64).ravel()
        fixed_positions = np.asarray(fixed_positions, float).reshape(-1, 3)
        if len(fixed_nodes) == 0:
            raise FemError("no fixed nodes: the object is free-floating and has no static equilibrium")
        if len(fixed_positions) != len(fixed_nodes):
            raise FemError(f"{len(fixed_nodes)} fixed nodes but {len(fixed_positions)} positions")
        if fixed_nodes.min() < 0 or fixed_nodes.max() >= self.n:
            raise FemError(f"fixed node index out of range 0..{self.n - 1}")
        if len(np.unique(fixed_nodes)) != len(fixed_nodes):
            raise FemError("a node is fixed twice")
        if not np.isfinite(fixed_positions).all():
            raise FemError("fixed positions must be finite")
        order = np.argsort(fixed_nodes)
        fixed_nodes, fixed_positions = fixed_nodes[order], fixed_positions[order]
        fixed_dofs = (3 * fixed_nodes[:, None] + np.arange(3)).ravel()
        free, lu0 = self._lu(fixed_dofs)
        key = fixed_dofs.tobytes()
        x = (self.X if x0 is None else np.asarray(x0, float)).copy()
        if x.shape != self.X.shape or not np.isfinite(x).all():
            raise FemError(f"warm start must be a finite {self.X.shape} array")
        x[fixed_nodes] = fixed_positions
        xf = x.ravel()
        pre = getattr(self, "_pre", None)
        lu = pre[1] if pre is not None and pre[0] == key else lu0
        cg_total = 0
        step = np.inf
        nf = len(free)
        for it in range(1, max_iterations + 1):
            R = polar_rotations(self.deformation_gradients(xf.reshape(-1, 3)))
            r = self._assemble_vec(self._element_forces(R, xf)) - self.f_ext
            rF = r[free]

            def matvec(v, R=R):
                full = np.zeros(3 * self.n)
                full[free] = v
                return self._assemble_vec(self._apply_rotated(R, full[self.dofs]))[free]

            count = [0]
            delta, _ = spla.cg(
                spla.LinearOperator((nf, nf), matvec=matvec), -rF, rtol=cg_tol, atol=0.0, maxiter=200,
                M=spla.LinearOperator((nf, nf), matvec=lu.solve),
                callback=lambda _: count.__setitem__(0, count[0] + 1),
            )
            cg_total += count[0]
            if count[0] > 8:  # the preconditioner has drifted from the tangent: refresh it
                lu = self._tangent_lu(R, free)
                self._pre = (key, lu)
            if not np.isfinite(delta).all():
                raise FemError("the FEM solve produced non-finite positions (inverted elements?)")
            xf[free] += delta
            step = float(np.abs(delta).max()) if nf else 0.0
            if step < xtol:
                break
        else:
            raise FemError(
                f"quasi-static solve did not converge in {max_iterations} iterations "
                f"(last step {step:.2e} m > {xtol:.1e} m); the prescribed motion may be too large "
                "or invert elements"
            )
        x = xf.reshape(-1, 3)
        if (tet_signed_volumes(x, self.tets) <= 0).any():
            raise FemError("the solution inverts elements: the prescribed displacement is too large for the mesh")
        res = float(np.abs(rF).max()) if nf else 0.0
        return x, SolveInfo(it, cg_total, step, res)

    # -- stress ---------------------------------------------------------------
    def stress(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """von Mises stress [Pa] per element (m,) and per node (n,)."""
        F = self.deformation_gradients(np.asarray(x, float))
        R = polar_rotations(F)
        S = np.einsum("mji,mjk->mik", R, F)
        eps = 0.5 * (S + S.transpose(0, 2, 1)) - np.eye(3)
        tr = np.trace(eps, axis1=1, axis2=2)
        sigma = 2 * self.mu * eps + self.lam * tr[:, None, None] * np.eye(3)
        vm = von_mises(sigma)
        w = np.abs(self.vol) * vm
        node = np.bincount(self.tets.ravel(), weights=np.repeat(w, 4), minlength=self.n) / self._node_vol
        return vm, node
