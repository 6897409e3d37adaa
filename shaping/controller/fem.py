"""Quasi-static corotated linear elasticity on P1 tetrahedra.

The controller's own FEM model of the object (the paper's SOFA scene, eq.
25): given prescribed positions for some nodes (the holding nodes moved
rigidly with each gripper, and any extra Dirichlet sets such as an ICP
correction), the other nodes settle to static equilibrium.

Why written here: Drake's FEM is dynamic only (no quasi-static solve is
exposed in pydrake; ``shaping.sim.validation`` runs it to equilibrium to check
this one) and scikit-fem has no corotated model; CHOLMOD (through CVXOPT) gives
the sparse Cholesky, scipy the CG, numba compiles the element loops
(``shaping.controller._fem_kernels``). What is ours is the element math and the solve:

* isotropic linear elasticity in each element's rotated frame
  (corotation, Mueller & Gross 2004): F = Ds Dm^-1 = R S (polar
  decomposition by Higham's scaled Newton iteration), stress
  sigma = 2 mu (S - I) + lambda tr(S - I) I, first Piola stress P = R sigma,
  nodal force V P grad N_a. Rigid motions give zero force at any angle,
  which plain linear elasticity does not;
* the exact tangent: dR = R Omega with omega = (tr(S) I - S)^-1
  axial(R^T dF - dF^T R) (the polar factor's derivative),
  dP = R (Omega sigma + C : sym(R^T dF - Omega S)). Because S and sigma
  commute the force is the gradient of the corotated energy, so the tangent
  is a symmetric Hessian (checked against finite differences in the tests);
* the solve: Newton, each step by conjugate gradients applied matrix-free,
  preconditioned by a sparse Cholesky factor (CHOLMOD) of the warped
  stiffness sum R K R^T at an earlier solution (kept between calls,
  scattered into a fixed pattern by a compiled loop, and refreshed once
  the extra CG iterations it causes add up to a new factor's cost, in a
  model of iterations, not a clock). A warm start's first step is a
  tangent predictor at the last
  solution with the prescribed motion on the right-hand side; a cold start
  begins from the rigid motion that best fits the prescribed nodes and uses
  the (always positive definite) warped tangent until steps are small. An
  exact step that raises the residual is undone and replaced by a warped
  one. A control step (a few mm of gripper motion) takes two Newton steps.

Stress: the same rotated-frame sigma; von Mises per element, and per node as
the volume-weighted mean of its elements.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from cvxopt import cholmod, matrix, spmatrix

from shaping.controller import _fem_kernels as _k
from shaping.cell.mesh import tet_signed_volumes, validate_tet_mesh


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


@dataclasses.dataclass
class RigidFit:
    R: np.ndarray
    t: np.ndarray

    def apply(self, p: np.ndarray) -> np.ndarray:
        return p @ self.R.T + self.t


def rigid_fit(A: np.ndarray, B: np.ndarray) -> RigidFit:
    """The rotation and translation that best map points A onto B (k, 3),
    least squares (Kabsch, by SVD of the cross-covariance)."""
    ca, cb = A.mean(axis=0), B.mean(axis=0)
    if len(A) < 3:
        return RigidFit(np.eye(3), cb - ca)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return RigidFit(R, cb - R @ ca)


def von_mises(sigma: np.ndarray) -> np.ndarray:
    s = sigma
    return np.sqrt(
        0.5 * ((s[:, 0, 0] - s[:, 1, 1]) ** 2 + (s[:, 1, 1] - s[:, 2, 2]) ** 2 + (s[:, 2, 2] - s[:, 0, 0]) ** 2)
        + 3.0 * (s[:, 0, 1] ** 2 + s[:, 1, 2] ** 2 + s[:, 2, 0] ** 2)
    )


def pcg(matvec, psolve, b: np.ndarray, x0: np.ndarray | None, rtol: float, maxiter: int) -> tuple[np.ndarray, int]:
    """Preconditioned conjugate gradients for an SPD operator: SciPy's
    `scipy.sparse.linalg.cg` iteration, operation for operation (the same
    numbers to the bit; tests/test_fem.py compares them), without its
    LinearOperator wrappers. Those cost the Newton solve 2-3 ms a control
    step at 565 nodes: each wrapper applies its operator once to a zero
    vector to learn its dtype (a whole Hessian product and a factor solve
    per CG call), and every product passes through several Python layers.
    Stops when ||b - A x|| < rtol ||b||; returns (x, iterations made)."""
    b = np.asarray(b, float)
    x = np.zeros_like(b) if x0 is None else np.array(x0, float)
    bnrm2 = np.linalg.norm(b)
    if bnrm2 == 0:
        return b, 0
    atol = rtol * float(bnrm2)
    r = b - matvec(x) if x.any() else b.copy()
    rho_prev, p = None, None
    for iteration in range(maxiter):
        if np.linalg.norm(r) < atol:
            return x, iteration
        z = psolve(r)
        rho_cur = np.dot(r, z)
        if iteration > 0:
            p *= rho_cur / rho_prev
            p += z
        else:
            p = np.empty_like(r)
            p[:] = z[:]
        q = matvec(p)
        alpha = rho_cur / np.dot(p, q)
        x += alpha * p
        r -= alpha * q
        rho_prev = rho_cur
    return x, maxiter


_WARMED = False


def warm_up() -> None:
    """Loads every compiled element loop (numba's cache) once a process, on
    a model of two tets: the solve's (element state, warped stiffness,
    Hessian product, inversion check), the sensitivities' per-column and
    block Hessian products and the Lame forces. A system
    that solves or fits inside a control step calls this when it is built:
    measured on the Table 4 noodle 2 (Python 3.12, one thread), a fit's
    first loads pass paid 30 ms to load the block product and 4.5 ms the
    per-column one, inside the measurement (its first loads pass 87 ms, the
    next two 55 and 38)."""
    global _WARMED
    if _WARMED:
        return
    _WARMED = True
    nodes = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], float) * 0.01
    fem = CorotatedFem(nodes, np.array([[0, 1, 2, 3], [1, 2, 3, 4]]), 1e5, 0.3)
    fixed = np.array([0, 1, 2])
    x, _ = fem.solve(fixed, nodes[fixed] + [0.0, 0.0, 1e-4])
    n3 = 3 * fem.n
    # more columns than COLUMN_KERNEL_MAX (the block product) and fewer (the per-column one)
    fem.sensitivities(x, fixed, np.ones((n3, _k.COLUMN_KERNEL_MAX + 1)), np.ones((n3, 1)), material=True)


class CholmodPattern:
    """A sparsity pattern of symmetric CSC matrices as CHOLMOD takes it
    (through CVXOPT): the lower triangle's places in the CSC values, and a
    CVXOPT matrix of that pattern whose values are replaced for each
    factorisation (no triplet assembly and sort per factor)."""

    def __init__(self, indptr: np.ndarray, indices: np.ndarray, n: int, data: np.ndarray):
        cols = np.repeat(np.arange(n), np.diff(indptr))
        lower = np.flatnonzero(indices >= cols)  # CSC order: by column, rows ascending within each
        self.n, self.lower = n, lower
        self._spare = []  # factors of this pattern that no SpdFactor holds: refilled by the next `factorise`
        rows, cols = indices[lower].astype(np.int64), cols[lower].astype(np.int64)
        self.A = spmatrix(matrix(np.ascontiguousarray(data[lower], float)), matrix(rows), matrix(cols), (n, n))
        colptr, rowind, _ = self.A.CCS
        if not (np.array_equal(np.asarray(rowind).ravel(), rows)
                and np.array_equal(np.asarray(colptr).ravel(), np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=n))]))):
            raise AssertionError("CVXOPT reordered the lower triangle: the value map does not hold")

    def with_values(self, data: np.ndarray):
        """The pattern's matrix with the lower triangle of these CSC values."""
        self.A.V = matrix(np.ascontiguousarray(data[self.lower], float))
        return self.A

    # factors whose symbolic analysis a new factorisation may refill: 2 a model keeps one tangent factor
    # and makes the next before it lets the last go
    SPARE_FACTORS = 2

    def factorise(self, data: np.ndarray) -> "_CholmodFactor":
        """CHOLMOD's supernodal Cholesky of the pattern's matrix with these
        values. The symbolic analysis (the AMD ordering, the elimination
        tree, the supernodes) is the pattern's alone, so a factor that no
        SpdFactor holds any more is refilled in place (`cholmod.numeric` on
        a numeric factor) rather than analysed again: 2.7 ms where a new
        factor took 4.4 at 565 nodes (1.7 of them the analysis), and the
        same factor to the bit (tests/test_fem.py). Raises ArithmeticError
        where the matrix is not positive definite (the factor stays
        refillable: CHOLMOD keeps its analysis)."""
        A = self.with_values(data)
        cholmod.options["supernodal"] = 2  # supernodal always: the dense blocks go to BLAS
        F = self._spare.pop() if self._spare else cholmod.symbolic(A, uplo="L")
        try:
            cholmod.numeric(A, F)
        except ArithmeticError:
            self._release(F)
            raise
        return _CholmodFactor(F, self)

    def _release(self, F) -> None:
        """A factor no SpdFactor holds: kept for the next factorisation to refill (up to SPARE_FACTORS)."""
        if len(self._spare) < self.SPARE_FACTORS:
            self._spare.append(F)


class _CholmodFactor:
    """A CHOLMOD factor (CVXOPT's opaque object) and the pattern it was made
    on: when the last SpdFactor holding it goes (a refreshed
    preconditioner, and every sibling that borrowed it), the factor goes
    back to the pattern, whose next factorisation refills it."""

    __slots__ = ("F", "pattern")

    def __init__(self, F, pattern: CholmodPattern):
        self.F, self.pattern = F, pattern

    def __del__(self):
        try:
            self.pattern._release(self.F)
        except Exception:  # interpreter shutdown: nothing to keep it for
            pass


class SpdFactor:
    """A factorisation of a symmetric positive definite matrix (CSC) with
    `solve(b)` for a vector or the columns of a matrix: CHOLMOD's supernodal
    Cholesky (SuiteSparse, through CVXOPT, whose OpenBLAS runs the dense
    supernodes). A tangent factor at 565, 2 026 and 4 969 nodes takes 5.0,
    30 and 125 ms where cholespy's CHOLMOD, which it replaced in 2026-12,
    took 13.9, 140 and 843 with its reference BLAS (since 2026-12-24 a
    factor of a pattern whose earlier factor is no longer held refills that
    factor, without a new symbolic analysis: 2.7 ms against 4.4 at 565
    nodes, `CholmodPattern.factorise`); a solve 0.16, 0.76 and
    4.9 ms against 0.14, 0.94 and 5.7 (AMD EPYC, one thread, one process,
    assembly included). CVXOPT solves several right-hand sides one column
    at a time (a sensitivity block of 25 columns: 4 ms where cholespy took
    2), which the fit's few block solves a measurement pay for the factor's
    saving many times over. SuperLU when the matrix is not positive
    definite."""

    def __init__(self, K, at: np.ndarray | None = None, best: int | None = None,
                 pattern: CholmodPattern | None = None):
        """`at`: the node positions whose tangent K is (None: not a
        solution's); `best`: the fewest CG iterations it is known to need as
        a preconditioner (None: learnt from its first solve; 0 for a matrix
        not made at any solution, whose every iteration is drift);
        `pattern`: K's pattern, where the caller keeps one (else made)."""
        K = sp.csc_matrix(K)
        self.n = K.shape[0]
        if pattern is None:
            K.sort_indices()
            pattern = CholmodPattern(K.indptr, K.indices, self.n, K.data)
        try:
            self._f = pattern.factorise(K.data)
            self._chol = True
        except ArithmeticError:  # not positive definite: the general LU
            self._f, self._chol = spla.splu(K), False
        self.at = None if at is None else np.array(at, float).reshape(-1, 3)
        # as a preconditioner: the fewest CG iterations it has needed, and the
        # iterations its drift from later tangents has cost since
        self._best = best
        self._drift = 0

    def near(self, x: np.ndarray, distance: float) -> bool:
        """Whether it was made at node positions within `distance` of x."""
        return self.at is not None and float(np.abs(self.at - np.asarray(x).reshape(-1, 3)).max()) < distance

    def drifted(self, iterations: int) -> bool:
        """Accounts one CG solve it preconditioned; True when the iterations
        above its best so far add up to what factorising anew costs (the
        ski-rental rule: a refresh is worth it once the drift has paid for
        it). A factor not made at a solution (the rest stiffness: `best` 0)
        counts all its iterations. The cost of a factor, in CG iterations,
        is a model, not a timing, so that a run repeats exactly: 15 + n/2000
        iterations for n dofs (measured on 2 cores, one thread, factor time
        over one Hessian product and solve, CHOLMOD through CVXOPT: 10, 16,
        16, 17, 21, 18 at 162, 786, 1251, 2139, 4470, 11 283 dofs; cholespy's
        reference-BLAS CHOLMOD, before 2026-12, cost 23, 20, 24, 28, 45, 93
        and the model was 20 + n/180; a timed rule had made the results of
        whole runs differ from one run to the next). A fixed count (refresh
        above 8 iterations) refreshed too late at 565 nodes and would refresh
        every step at 5000 nodes, where a fresh factor needs 7."""
        if self._best is None or iterations < self._best:
            self._best = iterations
        self._drift += iterations - self._best
        return self._drift > 15 + self.n / 2000

    def borrowed(self) -> "SpdFactor":
        """The same factorisation as another model's preconditioner (a
        sibling of another material): made at the same positions, with its
        own drift accounting from scratch (its best iteration count is
        learnt on the new matrix), so that one model's refresh leaves the
        other's factor as it was."""
        other = object.__new__(SpdFactor)
        other.__dict__.update(self.__dict__)
        other._best, other._drift = None, 0
        return other

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.ascontiguousarray(b, float)
        if not self._chol:
            return self._f.solve(b)
        if b.shape[0] != self.n:
            raise ValueError(f"right-hand side has {b.shape[0]} rows, the matrix {self.n}")
        X = matrix(b)  # a copy (column-major): CHOLMOD solves in place
        cholmod.solve(self._f.F, X)
        return np.asarray(X).reshape(b.shape)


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
        self._nu = float(poissons_ratio)
        self.youngs_modulus, self.poissons_ratio, self.mass_density = youngs_modulus, poissons_ratio, mass_density
        self.gravity = None if gravity is None else np.asarray(gravity, float)
        Dm = np.stack([nodes[tets[:, k]] - nodes[tets[:, 0]] for k in (1, 2, 3)], axis=2)
        self.Dm_inv = np.linalg.inv(Dm)
        self.vol = tet_signed_volumes(nodes, tets)
        g = np.empty((len(tets), 4, 3))
        g[:, 1:, :] = self.Dm_inv  # row k of Dm^-1 is grad N_k
        g[:, 0, :] = -self.Dm_inv.sum(axis=1)
        self.grads = g
        self.Ke = self._element_stiffness()
        self.dofs = (3 * tets[:, :, None] + np.arange(3)).reshape(len(tets), 12)
        rows = np.repeat(self.dofs, 12, axis=1).ravel()
        cols = np.tile(self.dofs, (1, 12)).ravel()
        self._rows, self._cols = rows, cols
        self._patterns: dict = {}
        # Lumped gravity load (rho g V / 4 per node of each element).
        self.f_ext = np.zeros(3 * self.n)
        if gravity is not None:
            w = mass_density * np.abs(self.vol) / 4.0
            nodal = np.bincount(tets.ravel(), weights=np.repeat(w, 4), minlength=self.n)
            self.f_ext = (nodal[:, None] * np.asarray(gravity, float)[None, :]).ravel()
        self._rest_factors: dict = {}
        self._node_vol = np.bincount(tets.ravel(), weights=np.repeat(np.abs(self.vol), 4), minlength=self.n)

    def _element_stiffness(self) -> np.ndarray:
        """The elements' rest stiffness (m, 12, 12) at this model's Lame parameters."""
        g = self.grads
        V = self.vol[:, None, None, None, None]
        eye = np.eye(3)
        ga = g[:, :, None, :, None]  # a, i
        gb = g[:, None, :, None, :]  # b, j
        K = V * (self.lam * ga * gb + self.mu * (g[:, None, :, :, None] * g[:, :, None, None, :]))
        dot = np.einsum("mai,mbi->mab", g, g)
        K = K + V * self.mu * dot[:, :, :, None, None] * eye
        # (m, a, b, i, j) -> (m, 3a+i, 3b+j)
        return K.transpose(0, 1, 3, 2, 4).reshape(len(self.tets), 12, 12)

    def with_material(self, youngs_modulus: float, poissons_ratio: float,
                      borrow_preconditioners: bool = True) -> "CorotatedFem":
        """The same mesh, density and gravity with another E and nu: what
        does not depend on the material (the shape functions, volumes, loads,
        the stiffness's sparsity patterns, which take 11 ms a fixed set at
        565 nodes) is shared, not made again. Its solves converge to the
        constructor's model's equilibrium (the same xtol).

        With `borrow_preconditioners` the new model starts from this one's
        warped-tangent factors (the solves' and the sensitivities'; the
        latter for the solves too where this model's solves have none of
        their own yet) as its preconditioners, instead of factorising its
        rest stiffness, a tangent and a sensitivity factor at once (three
        CHOLMOD factorisations, 7-8 ms each at 565 nodes, in the one control
        step where the fit switches the material). The warped stiffness is
        linear in the Lame parameters (lam K_lam + mu K_mu, both parts
        positive semi-definite), so at the same rotations CG's condition
        number with the old factor is at most the larger of lam'/lam and
        mu'/mu over the smaller; the ski-rental rule refreshes it once its
        drift has paid for a factor of its own. Without, no factor is
        shared: the solves and sensitivities are the constructor's model's
        to the bit."""
        if not youngs_modulus > 0 or not -1 < poissons_ratio < 0.5:
            raise FemError("material needs E > 0 and -1 < nu < 0.5")
        other = object.__new__(CorotatedFem)
        other.__dict__.update({k: v for k, v in self.__dict__.items() if k not in ("_pre", "_sens_factor", "_last_stress", "_last_state")})
        other.lam, other.mu = lame(youngs_modulus, poissons_ratio)
        other._nu = float(poissons_ratio)
        other.youngs_modulus, other.poissons_ratio = youngs_modulus, poissons_ratio
        other.Ke = other._element_stiffness()
        other._rest_factors = {}  # the factors are the material's; the patterns (a shared dict) are the mesh's
        if borrow_preconditioners:
            pre, sens = getattr(self, "_pre", None), getattr(self, "_sens_factor", None)
            if sens is not None:
                other._sens_factor = (sens[0], sens[1].borrowed())
            if pre is not None or sens is not None:  # any tangent factor beats the rest stiffness's
                other._pre = (pre[0], pre[1].borrowed()) if pre is not None else other._sens_factor
        return other

    def internal_forces(self, x: np.ndarray) -> np.ndarray:
        """Elastic forces on the nodes (3n), the negative of the residual."""
        _, forces = self._element_state(np.asarray(x, float).ravel())
        return -forces

    # -- the solve ------------------------------------------------------------
    def _pattern(self, fixed_dofs: np.ndarray):
        """The free dofs and the CSC pattern of the stiffness on them, with
        each element entry's place in its values (-1 where a row or column
        is fixed): a warped tangent is then one compiled scatter, not a
        COO assembly, a sort and two slicings (16 ms of a 22 ms refresh at
        565 nodes, measured)."""
        key = fixed_dofs.tobytes()
        pat = self._patterns.get(key)
        if pat is None:
            free = np.setdiff1d(np.arange(3 * self.n), fixed_dofs)
            if len(free) == 0:
                raise FemError("every node is prescribed: nothing to solve")
            loc = np.full(3 * self.n, -1, np.int64)
            loc[free] = np.arange(len(free))
            r, c = loc[self._rows], loc[self._cols]
            inside = (r >= 0) & (c >= 0)
            uniq, inv = np.unique(c[inside] * len(free) + r[inside], return_inverse=True)
            where = np.full(len(r), -1, np.int64)
            where[inside] = inv
            cols = uniq // len(free)
            indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=len(free)))]).astype(np.int32)
            indices = (uniq % len(free)).astype(np.int32)
            pat = (free, indptr, indices, where.reshape(-1, 12, 12),
                   CholmodPattern(indptr, indices, len(free), np.ones(len(indices))))
            if len(self._patterns) > 32:
                self._patterns.pop(next(iter(self._patterns)))
            self._patterns[key] = pat
        return pat

    def _rest_factor(self, fixed_dofs: np.ndarray):
        """The free dofs and the factor of the rest stiffness on them (cached per fixed set)."""
        key = fixed_dofs.tobytes()
        lu = self._rest_factors.get(key)
        if lu is None:
            free = self._pattern(fixed_dofs)[0]
            try:
                lu = (free, self._tangent_factor(np.broadcast_to(np.eye(3), (len(self.tets), 3, 3)), fixed_dofs))
            except RuntimeError as e:
                raise FemError(f"the stiffness is singular for this set of fixed nodes ({e})") from e
            if len(self._rest_factors) > 32:
                self._rest_factors.pop(next(iter(self._rest_factors)))
            self._rest_factors[key] = lu
        return lu

    def _tangent_factor(self, R: np.ndarray, fixed_dofs: np.ndarray, at: np.ndarray | None = None):
        """Factor of the warped tangent sum R K R^T on the free dofs, with
        the rotations R of the positions `at` (None: the rest stiffness)."""
        free, indptr, indices, where, chol = self._pattern(fixed_dofs)
        data = np.empty(len(indices))
        _k.warped_stiffness(np.ascontiguousarray(R), self.Ke, where, data)
        # the rest stiffness is no solution's tangent: every CG iteration it needs is drift
        return SpdFactor(sp.csc_matrix((data, indices, indptr), shape=(len(free), len(free))), at=at,
                         best=0 if at is None else None, pattern=chol)

    def _element_state(self, xf: np.ndarray):
        """Per element R, S = sym(R^T F), sigma and (tr(S) I - S)^-1, and the
        assembled elastic forces (3n) at the positions xf (compiled loop).

        The last positions' answer is kept (the callers only read it): a
        control frame's solve starts where the last frame's ended, and the
        stress read there made that state (0.5-0.6 ms at 565 nodes a frame;
        the same numbers, one computation)."""
        last = getattr(self, "_last_state", None)
        if last is not None and np.array_equal(last[0], xf):
            return last[1], last[2]
        m = len(self.tets)
        R, S, sig, Ainv = (np.empty((m, 3, 3)) for _ in range(4))
        forces = np.empty(3 * self.n)
        _k.element_state(np.ascontiguousarray(xf).reshape(-1, 3), self.tets, self.Dm_inv, self.vol, self.grads,
                         self.lam, self.mu, R, S, sig, Ainv, forces)
        self._last_state = (np.array(xf, float).ravel(), (R, S, sig, Ainv), forces)
        return (R, S, sig, Ainv), forces

    def _hessian_vector(self, state, v_full: np.ndarray, out: np.ndarray, exact: bool = True) -> np.ndarray:
        """Exact tangent of the forces applied to v (3n). With F = R S:
        dR = R Omega, omega = (tr(S) I - S)^-1 axial(R^T dF - dF^T R),
        dS = sym(R^T dF - Omega S), dP = R (Omega sigma + C : dS). The force
        is the gradient of the corotated energy (S and sigma commute), so this
        tangent is the energy's Hessian: symmetric, and CG applies."""
        _k.hessian_vector(v_full, self.tets, self.Dm_inv, self.vol, self.grads, self.lam, self.mu, *state, exact,
                          out)
        return out

    def solve(self, fixed_nodes: np.ndarray, fixed_positions: np.ndarray, x0: np.ndarray | None = None,
              xtol: float = 1e-5, max_iterations: int = 60, cg_tol: float = 1e-3,
              loads: np.ndarray | None = None) -> tuple[np.ndarray, SolveInfo]:
        """Static equilibrium with `fixed_nodes` (k,) placed at `fixed_positions`
        (k, 3), under gravity (if the model has it) and the extra nodal
        `loads` (n, 3) [N], world frame. Starts from x0 (the last solution:
        warm start) or the rest shape. Returns the node positions (n, 3) and
        solve statistics.

        The inner solves are preconditioned by a factor of the warped tangent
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
        f_ext = self.f_ext
        if loads is not None:
            loads = np.asarray(loads, float)
            if loads.shape != self.X.shape or not np.isfinite(loads).all():
                raise FemError(f"loads must be a finite {self.X.shape} array")
            f_ext = f_ext + loads.ravel()
        order = np.argsort(fixed_nodes)
        fixed_nodes, fixed_positions = fixed_nodes[order], fixed_positions[order]
        fixed_dofs = (3 * fixed_nodes[:, None] + np.arange(3)).ravel()
        free = self._pattern(fixed_dofs)[0]
        key = fixed_dofs.tobytes()
        cold = x0 is None
        x = (self.X if cold else np.asarray(x0, float)).copy()
        if x.shape != self.X.shape or not np.isfinite(x).all():
            raise FemError(f"warm start must be a finite {self.X.shape} array")
        if cold:  # start from the rigid motion that best fits the prescribed nodes
            x = rigid_fit(x[fixed_nodes], fixed_positions).apply(x)
        jump = np.zeros_like(x)
        jump[fixed_nodes] = fixed_positions - x[fixed_nodes]
        jump = jump.ravel()
        if cold:
            x[fixed_nodes] = fixed_positions
            jump[:] = 0.0
        xf = x.ravel()
        pre = getattr(self, "_pre", None)
        # the rest stiffness's factor only where no tangent factor of this fixed set is at hand (a model of a
        # new material starts from its sibling's: `with_material`)
        lu = pre[1] if pre is not None and pre[0] == key else self._rest_factor(fixed_dofs)[1]
        cg_total = 0
        step = np.inf
        nf = len(free)
        full = np.zeros(3 * self.n)
        hv = np.empty(3 * self.n)
        prev_step = np.inf
        # Newton on the exact tangent near equilibrium (quadratic); the
        # warped tangent (SPD, linear rate) while far from it or when an
        # exact step fails to reduce the residual. A warm start's first step
        # is a tangent predictor: linearised at the last solution, with the
        # prescribed nodes' motion on the right-hand side, so that the free
        # nodes are not first judged in the distorted state of a jump.
        exact = not cold
        last = None  # (x, |r|) before the last exact step
        for it in range(1, max_iterations + 1):
            state, forces = self._element_state(xf)
            r = forces - f_ext
            rF = r[free]
            rn = float(np.linalg.norm(rF))
            if last is not None and rn > last[1]:  # the exact step went uphill: retreat and warp
                xf[:] = last[0]
                state, forces = self._element_state(xf)
                r = forces - f_ext
                rF = r[free]
                rn = last[1]
                exact, prev_step = False, np.inf
            last = None
            predictor = it == 1 and not cold
            if predictor:
                rF = rF + self._hessian_vector(state, jump, hv, True)[free]

            if not predictor and not cold:
                # a cheap convergence check: the preconditioner's step (one factor solve) bounds the Newton step
                # within the warped tangent's spread from the exact one; far below xtol, take it and stop
                # (the second iteration of a control step was a whole CG solve that moved the nodes by less
                # than a micrometre)
                d0 = lu.solve(-rF)
                d0_max = float(np.abs(d0).max()) if nf else 0.0
                if np.isfinite(d0).all() and d0_max < xtol / 4:
                    xf[free] += d0
                    step = d0_max
                    break
                # the step need only be right to a fraction of xtol: a looser CG, started from d0
                rtol = float(np.clip(0.3 * xtol / max(d0_max, 1e-300), cg_tol, 0.5))
            else:
                d0, rtol = None, cg_tol

            def matvec(v, state=state, exact=exact):
                full[free] = v
                return self._hessian_vector(state, full, hv, exact)[free]

            delta, count = pcg(matvec, lu.solve, -rF, d0, rtol, 200)
            cg_total += count
            # drifted from the tangent: refresh it (judged on the tight solves; a loose one from d0 takes 1-2)
            if d0 is None and lu.drifted(count):
                lu = self._tangent_factor(state[0], fixed_dofs, at=xf)
                self._pre = (key, lu)
            if not np.isfinite(delta).all():
                raise FemError("the FEM solve produced non-finite positions (inverted elements?)")
            if predictor:  # judge it against the plain jump, whose residual is about r + H jump (linearised)
                xf += jump
                last = (xf.copy(), float(np.linalg.norm(rF)))
            elif exact:
                last = (xf.copy(), rn)
            xf[free] += delta
            step = float(np.abs(delta).max()) if nf else 0.0
            exact = exact or step < 1e-3
            # Stop when the step, or the error still left by a contracting
            # iteration (step * rho / (1 - rho), rho the observed rate), is
            # below xtol: Newton's quadratic rate saves the confirming pass.
            rho = step / prev_step if np.isfinite(prev_step) else 1.0
            if step < xtol or (rho < 0.5 and step * rho / (1 - rho) < xtol):
                break
            prev_step = step
        else:
            raise FemError(
                f"quasi-static solve did not converge in {max_iterations} iterations "
                f"(last step {step:.2e} m > {xtol:.1e} m); the prescribed motion may be too large "
                "or invert elements"
            )
        x = xf.reshape(-1, 3)
        if _k.any_inverted(x, self.tets):
            raise FemError("the solution inverts elements: the prescribed displacement is too large for the mesh")
        res = float(np.abs(rF).max()) if nf else 0.0
        return x, SolveInfo(it, cg_total, step, res)

    # -- sensitivities (for fitting the model to what the camera sees) --------
    def sensitivities(self, x: np.ndarray, fixed_nodes: np.ndarray, load_basis: np.ndarray,
                      prescribed: np.ndarray | None = None, material: bool = False,
                      iterations: int = 3) -> np.ndarray:
        """How the equilibrium x (n, 3) moves, to first order, per unit of
        each parameter: columns (3n, P) for

        * each column of `load_basis` (3n, P_l): extra nodal loads [N],
          dx = H^-1 b on the free nodes;
        * each column of `prescribed` (3n, P_d): a motion of fixed nodes
          (zero on the free ones), dx = d - H_ff^-1 (H d)_free;
        * with `material`, d/d nu: the elastic force is
          lambda f_lambda(x) + mu f_mu(x) (the corotated stress is linear in
          the Lame parameters), so dx = -H^-1 (f_lambda dlambda + f_mu dmu).
          (No d/d ln E: under prescribed grippers the shape does not depend
          on E, and the fit does not fit it; the column cost every design
          1/26 of its solve.)

        H is the exact tangent at x, applied matrix-free. All columns are
        solved at once by `iterations` of conjugate gradients preconditioned
        by a warped-tangent factor made near x (the last solve's, or a new
        one): a fit needs directions, not digits (its steps are checked on
        the nonlinear solve)."""
        x = np.asarray(x, float)
        fixed_nodes = np.sort(np.asarray(fixed_nodes, np.int64).ravel())
        fixed_dofs = (3 * fixed_nodes[:, None] + np.arange(3)).ravel()
        free = self._pattern(fixed_dofs)[0]  # cached per fixed set (a set difference cost 0.5 ms a call)
        state, _ = self._element_state(x.ravel())
        key = fixed_dofs.tobytes()
        # a warped-tangent factor already at hand, made within 2 cm of x: the
        # solves' own or the last one made here; CG takes up the difference.
        # (The solves keep theirs until its drift has paid for a new one, so
        # it may have been made far from x: an iterative refinement from
        # there was 10x off in a test.)
        lu = None
        for held in (getattr(self, "_pre", None), getattr(self, "_sens_factor", None)):
            if held is not None and held[0] == key and held[1].near(x, 2e-2):
                lu = held[1]
                break
        if lu is None:
            lu = self._tangent_factor(state[0], fixed_dofs, at=x)
            self._sens_factor = (key, lu)
        rhs = []
        B = np.zeros((3 * self.n, 0)) if load_basis is None else np.asarray(load_basis, float)
        for j in range(B.shape[1]):
            rhs.append(B[free, j])
        D = np.zeros((3 * self.n, 0)) if prescribed is None else np.ascontiguousarray(prescribed, float)
        if D.shape[1]:
            HD = np.empty_like(D)
            _k.hessian_vectors(D, self.tets, self.Dm_inv, self.vol, self.grads, self.lam, self.mu, *state, HD)
            rhs.extend(-HD[free].T)
        if material:
            E = 2 * self.mu * (1 + self._nu)
            f_lam, f_mu = np.empty(3 * self.n), np.empty(3 * self.n)
            _k.lame_forces(state[0], state[1], self.tets, self.vol, self.grads, f_lam, f_mu)
            nu = self._nu
            dlam_dnu = E * (1 + 2 * nu * nu) / ((1 + nu) ** 2 * (1 - 2 * nu) ** 2)
            dmu_dnu = -E / (2 * (1 + nu) ** 2)
            rhs.append(-(dlam_dnu * f_lam + dmu_dnu * f_mu)[free])
        if not rhs:
            return np.zeros((3 * self.n, 0))
        R = np.column_stack(rhs)
        sol = self._block_pcg(state, free, R, lu, iterations)
        out = np.zeros((3 * self.n, R.shape[1]))
        out[free] = sol
        for j in range(D.shape[1]):
            out[fixed_dofs, B.shape[1] + j] = D[fixed_dofs, j]
        return out

    def _block_pcg(self, state, free: np.ndarray, R: np.ndarray, lu: "SpdFactor", iterations: int) -> np.ndarray:
        """H_ff X = R for the columns of R (nf, P): conjugate gradients per
        column, from zero, preconditioned by `lu`, for a fixed number of
        iterations, the columns' products in one pass (`hessian_vectors`)
        and their preconditioner solves in one call. It replaced iterative
        refinement (x += M^-1 (r - H x)), whose iterate lies in the same
        Krylov space, so CG is never worse there; from a factor made 1.5 cm
        away, 4 refinements left the nu column 23 % off, 5 CG iterations
        0.1 %."""
        X = np.zeros_like(R)
        Rr = R.copy()
        Z = lu.solve(Rr)
        Pd = Z.copy()
        rz = np.einsum("ij,ij->j", Rr, Z)
        full = np.zeros((3 * self.n, R.shape[1]))
        HP = np.empty_like(full)
        for it in range(iterations):
            full[free] = Pd
            _k.hessian_vectors(full, self.tets, self.Dm_inv, self.vol, self.grads, self.lam, self.mu, *state, HP)
            Hp = HP[free]
            pHp = np.einsum("ij,ij->j", Pd, Hp)
            alpha = np.divide(rz, pHp, out=np.zeros_like(rz), where=pHp > 0)  # converged (or not PD): no step
            X += alpha * Pd
            if it == iterations - 1:
                break
            Rr -= alpha * Hp
            Z = lu.solve(Rr)
            rz_new = np.einsum("ij,ij->j", Rr, Z)
            beta = np.divide(rz_new, rz, out=np.zeros_like(rz), where=rz > 0)
            Pd = Z + beta * Pd
            rz = rz_new
        return X

    # -- stress ---------------------------------------------------------------
    def stress(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """von Mises stress [Pa] per element (m,) and per node (n,), read-only.
        The last shape's answer is kept: a control frame asks twice at the
        same shape (the estimator for its solution, the correction for the
        corrected model, which is that solution wherever the fit did not
        move it), and an element state is 0.5-0.6 ms at 565 nodes."""
        x = np.asarray(x, float).reshape(self.X.shape)
        last = getattr(self, "_last_stress", None)
        if last is not None and np.array_equal(last[0], x):
            return last[1], last[2]
        (_, _, sigma, _), _ = self._element_state(x.ravel())
        vm = von_mises(sigma)
        w = np.abs(self.vol) * vm
        node = np.bincount(self.tets.ravel(), weights=np.repeat(w, 4), minlength=self.n) / self._node_vol
        vm.setflags(write=False)
        node.setflags(write=False)
        self._last_stress = (x.copy(), vm, node)
        return vm, node
