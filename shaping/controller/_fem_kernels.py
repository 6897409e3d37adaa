"""Compiled per-element loops of the corotated FEM (numba).

The element math is 3x3 algebra repeated over thousands of tets; as numpy
it is dozens of small batched calls per product, each paying its own
overhead, so a control-step solve at 579 nodes took 25-30 ms. The same
loops compiled with numba run in well under a millisecond. Only the loops
live here; ``shaping.controller.fem`` owns the method and says where each formula
comes from.
"""

from __future__ import annotations

import numba as nb
import numpy as np

_OPTS = dict(cache=True)


@nb.njit(**_OPTS)
def _polar(F, R, tol, max_iterations):
    """Rotation of F into R (3x3) by the scaled Newton iteration
    X <- (g X + X^-T / g) / 2 (Higham). Newton converges quadratically, so
    an update that changed X by c leaves an error of about c^2: the loop
    stops there (not one confirming iteration later), and the scaling g,
    which only speeds up the first iterations, is dropped (its cube root is
    the costliest step) once updates are below 1e-2. Returns False if
    det F <= 0."""
    for i in range(3):
        for j in range(3):
            R[i, j] = F[i, j]
    C = np.empty((3, 3))
    scale = True
    for _ in range(max_iterations):
        # cofactor matrix (= det * X^-T)
        C[0, 0] = R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1]
        C[0, 1] = R[1, 2] * R[2, 0] - R[1, 0] * R[2, 2]
        C[0, 2] = R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0]
        C[1, 0] = R[0, 2] * R[2, 1] - R[0, 1] * R[2, 2]
        C[1, 1] = R[0, 0] * R[2, 2] - R[0, 2] * R[2, 0]
        C[1, 2] = R[0, 1] * R[2, 0] - R[0, 0] * R[2, 1]
        C[2, 0] = R[0, 1] * R[1, 2] - R[0, 2] * R[1, 1]
        C[2, 1] = R[0, 2] * R[1, 0] - R[0, 0] * R[1, 2]
        C[2, 2] = R[0, 0] * R[1, 1] - R[0, 1] * R[1, 0]
        det = R[0, 0] * C[0, 0] + R[0, 1] * C[0, 1] + R[0, 2] * C[0, 2]
        if det <= 1e-300:
            return False
        g = det ** (-1.0 / 3.0) if scale else 1.0
        a = 0.5 * g
        b = 0.5 / (g * det)
        change = 0.0
        for i in range(3):
            for j in range(3):
                v = a * R[i, j] + b * C[i, j]
                change = max(change, abs(v - R[i, j]))
                R[i, j] = v
        if change * change < tol:
            break
        scale = change > 1e-2
    return True


@nb.njit(**_OPTS)
def _element_gradient(x, tets, Dm_inv, e, out):
    """out = Ds Dm^-1 of element e for node positions (or a variation) x (n, 3)."""
    a0 = tets[e, 0]
    for i in range(3):
        d1 = x[tets[e, 1], i] - x[a0, i]
        d2 = x[tets[e, 2], i] - x[a0, i]
        d3 = x[tets[e, 3], i] - x[a0, i]
        for j in range(3):
            out[i, j] = d1 * Dm_inv[e, 0, j] + d2 * Dm_inv[e, 1, j] + d3 * Dm_inv[e, 2, j]


@nb.njit(**_OPTS)
def _mul(A, B, out, transpose_a):
    """out = A B, or A^T B when transpose_a (3x3)."""
    for i in range(3):
        for j in range(3):
            s = 0.0
            for k in range(3):
                s += (A[k, i] if transpose_a else A[i, k]) * B[k, j]
            out[i, j] = s


@nb.njit(**_OPTS)
def _scatter_nodal(P, grads, V, tets, e, out):
    """out[3 node + i] += V (P grad N_a)_i for the four nodes a of element e."""
    for a in range(4):
        node = tets[e, a]
        for i in range(3):
            s = 0.0
            for j in range(3):
                s += P[i, j] * grads[e, a, j]
            out[3 * node + i] += V * s


@nb.njit(**_OPTS)
def element_state(x, tets, Dm_inv, vol, grads, lam, mu, R, S, sigma, Ainv, forces):
    """For each element: F = Ds Dm^-1, R (polar), S = sym(R^T F),
    sigma = C : (S - I), (tr S I - S)^-1; and the assembled elastic
    forces sum_e V (R sigma) grad N_a into `forces` (3n). Returns the
    number of elements whose F has det <= 0 (left with R = I)."""
    m = tets.shape[0]
    forces[:] = 0.0
    F = np.empty((3, 3))
    Rk = np.empty((3, 3))
    P = np.empty((3, 3))
    bad = 0
    for e in range(m):
        _element_gradient(x, tets, Dm_inv, e, F)
        if not _polar(F, Rk, 1e-12, 30):
            bad += 1
            for i in range(3):
                for j in range(3):
                    Rk[i, j] = 1.0 if i == j else 0.0
        for i in range(3):
            for j in range(3):
                R[e, i, j] = Rk[i, j]
        _mul(Rk, F, S[e], True)
        for i in range(3):
            for j in range(i + 1, 3):
                v = 0.5 * (S[e, i, j] + S[e, j, i])
                S[e, i, j] = v
                S[e, j, i] = v
        tr = S[e, 0, 0] + S[e, 1, 1] + S[e, 2, 2]
        treps = tr - 3.0
        for i in range(3):
            for j in range(3):
                eps = S[e, i, j] - (1.0 if i == j else 0.0)
                sigma[e, i, j] = 2.0 * mu * eps + (lam * treps if i == j else 0.0)
        # A = tr(S) I - S and its inverse (zero where near-singular)
        a00, a01, a02 = tr - S[e, 0, 0], -S[e, 0, 1], -S[e, 0, 2]
        a10, a11, a12 = -S[e, 1, 0], tr - S[e, 1, 1], -S[e, 1, 2]
        a20, a21, a22 = -S[e, 2, 0], -S[e, 2, 1], tr - S[e, 2, 2]
        c00 = a11 * a22 - a12 * a21
        c01 = a12 * a20 - a10 * a22
        c02 = a10 * a21 - a11 * a20
        det = a00 * c00 + a01 * c01 + a02 * c02
        if abs(det) > 1e-8:
            inv = 1.0 / det
            Ainv[e, 0, 0] = c00 * inv
            Ainv[e, 1, 0] = c01 * inv
            Ainv[e, 2, 0] = c02 * inv
            Ainv[e, 0, 1] = (a02 * a21 - a01 * a22) * inv
            Ainv[e, 1, 1] = (a00 * a22 - a02 * a20) * inv
            Ainv[e, 2, 1] = (a01 * a20 - a00 * a21) * inv
            Ainv[e, 0, 2] = (a01 * a12 - a02 * a11) * inv
            Ainv[e, 1, 2] = (a02 * a10 - a00 * a12) * inv
            Ainv[e, 2, 2] = (a00 * a11 - a01 * a10) * inv
        else:
            for i in range(3):
                for j in range(3):
                    Ainv[e, i, j] = 0.0
        _mul(Rk, sigma[e], P, False)
        _scatter_nodal(P, grads, vol[e], tets, e, forces)
    return bad


@nb.njit(**_OPTS)
def lame_forces(R, S, tets, vol, grads, f_lam, f_mu):
    """The elastic forces per unit of each Lame parameter at the elements'
    R and S (from `element_state`, which do not depend on the material):
    f_lam from sigma = tr(S - I) I, f_mu from sigma = 2 (S - I), each
    assembled as `element_state` assembles its forces (the same numbers as
    it gives at lam = 1, mu = 0 and at lam = 0, mu = 1, without its two
    polar decompositions)."""
    m = tets.shape[0]
    f_lam[:] = 0.0
    f_mu[:] = 0.0
    sig = np.empty((3, 3))
    P = np.empty((3, 3))
    for e in range(m):
        treps = S[e, 0, 0] + S[e, 1, 1] + S[e, 2, 2] - 3.0
        for i in range(3):
            for j in range(3):
                sig[i, j] = treps if i == j else 0.0
        _mul(R[e], sig, P, False)
        _scatter_nodal(P, grads, vol[e], tets, e, f_lam)
        for i in range(3):
            for j in range(3):
                sig[i, j] = 2.0 * (S[e, i, j] - (1.0 if i == j else 0.0))
        _mul(R[e], sig, P, False)
        _scatter_nodal(P, grads, vol[e], tets, e, f_mu)


@nb.njit(**_OPTS)
def hessian_vector(v, tets, Dm_inv, vol, grads, lam, mu, R, S, sigma, Ainv, exact, out):
    """out = H v, H the exact tangent of the assembled forces: per element
    dF = dDs Dm^-1, Y = R^T dF, omega = Ainv axial(Y - Y^T),
    dS = sym(Y - Omega S), dP = R (Omega sigma + C : dS). With exact False
    the rotation is held fixed (Omega = 0): the warped stiffness R K R^T,
    always positive definite, for far-from-equilibrium steps."""
    m = tets.shape[0]
    out[:] = 0.0
    dF = np.empty((3, 3))
    Y = np.empty((3, 3))
    Om = np.empty((3, 3))
    dS = np.empty((3, 3))
    T = np.empty((3, 3))
    dP = np.empty((3, 3))
    v3 = v.reshape((v.size // 3, 3))
    OmS = np.empty((3, 3))
    OmSig = np.empty((3, 3))
    for e in range(m):
        _element_gradient(v3, tets, Dm_inv, e, dF)
        _mul(R[e], dF, Y, True)
        w0 = Y[2, 1] - Y[1, 2]
        w1 = Y[0, 2] - Y[2, 0]
        w2 = Y[1, 0] - Y[0, 1]
        if not exact:
            w0 = w1 = w2 = 0.0
        o0 = Ainv[e, 0, 0] * w0 + Ainv[e, 0, 1] * w1 + Ainv[e, 0, 2] * w2
        o1 = Ainv[e, 1, 0] * w0 + Ainv[e, 1, 1] * w1 + Ainv[e, 1, 2] * w2
        o2 = Ainv[e, 2, 0] * w0 + Ainv[e, 2, 1] * w1 + Ainv[e, 2, 2] * w2
        Om[0, 0], Om[0, 1], Om[0, 2] = 0.0, -o2, o1
        Om[1, 0], Om[1, 1], Om[1, 2] = o2, 0.0, -o0
        Om[2, 0], Om[2, 1], Om[2, 2] = -o1, o0, 0.0
        _mul(Om, S[e], OmS, False)
        _mul(Om, sigma[e], OmSig, False)
        for i in range(3):
            for j in range(3):
                dS[i, j] = Y[i, j] - OmS[i, j]
        tr = dS[0, 0] + dS[1, 1] + dS[2, 2]
        for i in range(3):
            for j in range(3):
                sym = 0.5 * (dS[i, j] + dS[j, i])
                T[i, j] = OmSig[i, j] + 2.0 * mu * sym + (lam * tr if i == j else 0.0)
        _mul(R[e], T, dP, False)
        _scatter_nodal(dP, grads, vol[e], tets, e, out)


@nb.njit(**_OPTS)
def warped_stiffness(R, Ke, where, data):
    """data[where[e, i, j]] += (Rb Ke_e Rb^T)[i, j] for every element e,
    Rb = blockdiag(R_e x4): the warped stiffness sum R K R^T scattered
    straight into the values of a fixed sparse pattern (where < 0: a
    fixed dof's entry, dropped)."""
    data[:] = 0.0
    m = Ke.shape[0]
    T = np.empty((3, 3))
    for e in range(m):
        for a in range(4):
            for b in range(4):
                # T = Ke[a, b] R^T, then R T
                for i in range(3):
                    for j in range(3):
                        s = 0.0
                        for k in range(3):
                            s += Ke[e, 3 * a + i, 3 * b + k] * R[e, j, k]
                        T[i, j] = s
                for i in range(3):
                    r = 3 * a + i
                    for j in range(3):
                        c = 3 * b + j
                        w = where[e, r, c]
                        if w >= 0:
                            s = 0.0
                            for k in range(3):
                                s += R[e, i, k] * T[k, j]
                            data[w] += s


@nb.njit(**_OPTS)
def hessian_vectors(V, tets, Dm_inv, vol, grads, lam, mu, R, S, sigma, Ainv, out):
    """out[:, p] = H V[:, p] for every column p (V, out: (3n, P), C order),
    H the exact tangent as in `hessian_vector`. One pass over the elements;
    within an element each step of the formula runs over all the columns
    at once (the innermost loops are over p, contiguous in V, out and the
    (3, 3, P) temporaries), which the compiler vectorises: a fit's
    sensitivities have 20-30 columns."""
    m = tets.shape[0]
    P = V.shape[1]
    out[:, :] = 0.0
    dF = np.empty((3, 3, P))
    Y = np.empty((3, 3, P))
    Om = np.zeros((3, 3, P))
    dS = np.empty((3, 3, P))
    T = np.empty((3, 3, P))
    w = np.empty((3, P))
    o = np.empty((3, P))
    tr = np.empty(P)
    for e in range(m):
        n0, n1, n2, n3 = tets[e, 0], tets[e, 1], tets[e, 2], tets[e, 3]
        for i in range(3):
            for j in range(3):
                D0, D1, D2 = Dm_inv[e, 0, j], Dm_inv[e, 1, j], Dm_inv[e, 2, j]
                for p in range(P):
                    v0 = V[3 * n0 + i, p]
                    dF[i, j, p] = (V[3 * n1 + i, p] - v0) * D0 + (V[3 * n2 + i, p] - v0) * D1 \
                        + (V[3 * n3 + i, p] - v0) * D2
        for i in range(3):  # Y = R^T dF
            for j in range(3):
                r0, r1, r2 = R[e, 0, i], R[e, 1, i], R[e, 2, i]
                for p in range(P):
                    Y[i, j, p] = r0 * dF[0, j, p] + r1 * dF[1, j, p] + r2 * dF[2, j, p]
        for p in range(P):
            w[0, p] = Y[2, 1, p] - Y[1, 2, p]
            w[1, p] = Y[0, 2, p] - Y[2, 0, p]
            w[2, p] = Y[1, 0, p] - Y[0, 1, p]
        for i in range(3):
            a0, a1, a2 = Ainv[e, i, 0], Ainv[e, i, 1], Ainv[e, i, 2]
            for p in range(P):
                o[i, p] = a0 * w[0, p] + a1 * w[1, p] + a2 * w[2, p]
        for p in range(P):
            Om[0, 1, p] = -o[2, p]
            Om[0, 2, p] = o[1, p]
            Om[1, 0, p] = o[2, p]
            Om[1, 2, p] = -o[0, p]
            Om[2, 0, p] = -o[1, p]
            Om[2, 1, p] = o[0, p]
        for i in range(3):  # dS = Y - Om S (unsymmetrised), T = Om sigma
            for j in range(3):
                s0, s1, s2 = S[e, 0, j], S[e, 1, j], S[e, 2, j]
                g0, g1, g2 = sigma[e, 0, j], sigma[e, 1, j], sigma[e, 2, j]
                for p in range(P):
                    dS[i, j, p] = Y[i, j, p] - (Om[i, 0, p] * s0 + Om[i, 1, p] * s1 + Om[i, 2, p] * s2)
                    T[i, j, p] = Om[i, 0, p] * g0 + Om[i, 1, p] * g1 + Om[i, 2, p] * g2
        for p in range(P):
            tr[p] = dS[0, 0, p] + dS[1, 1, p] + dS[2, 2, p]
        for i in range(3):  # T += 2 mu sym(dS) + lam tr(dS) I
            for j in range(3):
                diag = lam if i == j else 0.0
                for p in range(P):
                    T[i, j, p] += mu * (dS[i, j, p] + dS[j, i, p]) + diag * tr[p]
        for i in range(3):  # dP = R T (into dF), then the nodal forces
            for j in range(3):
                r0, r1, r2 = R[e, i, 0], R[e, i, 1], R[e, i, 2]
                for p in range(P):
                    dF[i, j, p] = r0 * T[0, j, p] + r1 * T[1, j, p] + r2 * T[2, j, p]
        V_e = vol[e]
        for a in range(4):
            node = tets[e, a]
            ga0, ga1, ga2 = V_e * grads[e, a, 0], V_e * grads[e, a, 1], V_e * grads[e, a, 2]
            for i in range(3):
                row = 3 * node + i
                for p in range(P):
                    out[row, p] += dF[i, 0, p] * ga0 + dF[i, 1, p] * ga1 + dF[i, 2, p] * ga2
