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
def _polar(F, R, C, tol, max_iterations):
    """Rotation of F into R (3x3) by the scaled Newton iteration
    X <- (g X + X^-T / g) / 2 (Higham). Newton converges quadratically, so
    an update that changed X by c leaves an error of about c^2: the loop
    stops there (not one confirming iteration later), and the scaling g,
    which only speeds up the first iterations, is dropped (its cube root is
    the costliest step) once updates are below 1e-2. `C`: a 3x3 work
    array (the cofactors), the caller's, so that no element allocates one.
    Returns False if det F <= 0."""
    for i in range(3):
        for j in range(3):
            R[i, j] = F[i, j]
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
    C = np.empty((3, 3))
    bad = 0
    for e in range(m):
        _element_gradient(x, tets, Dm_inv, e, F)
        if not _polar(F, Rk, C, 1e-12, 30):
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
def any_inverted(x, tets):
    """Whether any tet has a signed volume <= 0 at positions x (n, 3):
    ``(tet_signed_volumes(x, tets) <= 0).any()`` (the same cross and dot, in
    the same order), stopping at the first; numpy's gathers and einsum took
    0.33 ms of a control step's solve at 565 nodes."""
    for e in range(tets.shape[0]):
        a, b, c, d = tets[e, 0], tets[e, 1], tets[e, 2], tets[e, 3]
        d1x, d1y, d1z = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
        d2x, d2y, d2z = x[c, 0] - x[a, 0], x[c, 1] - x[a, 1], x[c, 2] - x[a, 2]
        d3x, d3y, d3z = x[d, 0] - x[a, 0], x[d, 1] - x[a, 1], x[d, 2] - x[a, 2]
        v = (d1y * d2z - d1z * d2y) * d3x + (d1z * d2x - d1x * d2z) * d3y + (d1x * d2y - d1y * d2x) * d3z
        if v / 6.0 <= 0.0:
            return True
    return False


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
def _hessian_block(V, tets, Dm_inv, vol, grads, lam, mu, R, S, sigma, Ainv, out):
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


@nb.njit(inline="always", **_OPTS)
def _mat3(A, e):
    """The 3x3 matrix A[e] as nine scalars, row-major."""
    return (A[e, 0, 0], A[e, 0, 1], A[e, 0, 2], A[e, 1, 0], A[e, 1, 1], A[e, 1, 2],
            A[e, 2, 0], A[e, 2, 1], A[e, 2, 2])


@nb.njit(inline="always", **_OPTS)
def _tangent_stress(d1, d2, d3, Dm, Rm, Sm, Gm, Am, lam, mu, exact):
    """One element's first Piola stress variation dP (nine scalars,
    row-major) for a variation whose edge differences from node 0 are
    d1, d2, d3 (each a 3-tuple over the world axes), with the element's
    Dm^-1, R, S, sigma and (tr S I - S)^-1 as nine-scalar tuples. The
    arithmetic is `_hessian_block`'s, operation for operation, so that
    every kernel gives the same bits."""
    D00, D01, D02, D10, D11, D12, D20, D21, D22 = Dm
    R00, R01, R02, R10, R11, R12, R20, R21, R22 = Rm
    S00, S01, S02, S10, S11, S12, S20, S21, S22 = Sm
    G00, G01, G02, G10, G11, G12, G20, G21, G22 = Gm
    A00, A01, A02, A10, A11, A12, A20, A21, A22 = Am
    # dF = dDs Dm^-1 (row i: axis i of the three edges)
    F00 = d1[0] * D00 + d2[0] * D10 + d3[0] * D20
    F01 = d1[0] * D01 + d2[0] * D11 + d3[0] * D21
    F02 = d1[0] * D02 + d2[0] * D12 + d3[0] * D22
    F10 = d1[1] * D00 + d2[1] * D10 + d3[1] * D20
    F11 = d1[1] * D01 + d2[1] * D11 + d3[1] * D21
    F12 = d1[1] * D02 + d2[1] * D12 + d3[1] * D22
    F20 = d1[2] * D00 + d2[2] * D10 + d3[2] * D20
    F21 = d1[2] * D01 + d2[2] * D11 + d3[2] * D21
    F22 = d1[2] * D02 + d2[2] * D12 + d3[2] * D22
    # Y = R^T dF
    Y00 = R00 * F00 + R10 * F10 + R20 * F20
    Y01 = R00 * F01 + R10 * F11 + R20 * F21
    Y02 = R00 * F02 + R10 * F12 + R20 * F22
    Y10 = R01 * F00 + R11 * F10 + R21 * F20
    Y11 = R01 * F01 + R11 * F11 + R21 * F21
    Y12 = R01 * F02 + R11 * F12 + R21 * F22
    Y20 = R02 * F00 + R12 * F10 + R22 * F20
    Y21 = R02 * F01 + R12 * F11 + R22 * F21
    Y22 = R02 * F02 + R12 * F12 + R22 * F22
    w0 = Y21 - Y12
    w1 = Y02 - Y20
    w2 = Y10 - Y01
    if not exact:  # the rotation held: the warped stiffness
        w0 = w1 = w2 = 0.0
    o0 = A00 * w0 + A01 * w1 + A02 * w2
    o1 = A10 * w0 + A11 * w1 + A12 * w2
    o2 = A20 * w0 + A21 * w1 + A22 * w2
    # Omega = [[0, -o2, o1], [o2, 0, -o0], [-o1, o0, 0]]
    M00, M01, M02 = 0.0, -o2, o1
    M10, M11, M12 = o2, 0.0, -o0
    M20, M21, M22 = -o1, o0, 0.0
    # dS = Y - Omega S (unsymmetrised); T = Omega sigma
    dS00 = Y00 - (M00 * S00 + M01 * S10 + M02 * S20)
    dS01 = Y01 - (M00 * S01 + M01 * S11 + M02 * S21)
    dS02 = Y02 - (M00 * S02 + M01 * S12 + M02 * S22)
    dS10 = Y10 - (M10 * S00 + M11 * S10 + M12 * S20)
    dS11 = Y11 - (M10 * S01 + M11 * S11 + M12 * S21)
    dS12 = Y12 - (M10 * S02 + M11 * S12 + M12 * S22)
    dS20 = Y20 - (M20 * S00 + M21 * S10 + M22 * S20)
    dS21 = Y21 - (M20 * S01 + M21 * S11 + M22 * S21)
    dS22 = Y22 - (M20 * S02 + M21 * S12 + M22 * S22)
    T00 = M00 * G00 + M01 * G10 + M02 * G20
    T01 = M00 * G01 + M01 * G11 + M02 * G21
    T02 = M00 * G02 + M01 * G12 + M02 * G22
    T10 = M10 * G00 + M11 * G10 + M12 * G20
    T11 = M10 * G01 + M11 * G11 + M12 * G21
    T12 = M10 * G02 + M11 * G12 + M12 * G22
    T20 = M20 * G00 + M21 * G10 + M22 * G20
    T21 = M20 * G01 + M21 * G11 + M22 * G21
    T22 = M20 * G02 + M21 * G12 + M22 * G22
    # T += 2 mu sym(dS) + lam tr(dS) I
    tr = dS00 + dS11 + dS22
    T00 += mu * (dS00 + dS00) + lam * tr
    T01 += mu * (dS01 + dS10) + 0.0 * tr
    T02 += mu * (dS02 + dS20) + 0.0 * tr
    T10 += mu * (dS10 + dS01) + 0.0 * tr
    T11 += mu * (dS11 + dS11) + lam * tr
    T12 += mu * (dS12 + dS21) + 0.0 * tr
    T20 += mu * (dS20 + dS02) + 0.0 * tr
    T21 += mu * (dS21 + dS12) + 0.0 * tr
    T22 += mu * (dS22 + dS22) + lam * tr
    # dP = R T
    return (R00 * T00 + R01 * T10 + R02 * T20, R00 * T01 + R01 * T11 + R02 * T21, R00 * T02 + R01 * T12 + R02 * T22,
            R10 * T00 + R11 * T10 + R12 * T20, R10 * T01 + R11 * T11 + R12 * T21, R10 * T02 + R11 * T12 + R12 * T22,
            R20 * T00 + R21 * T10 + R22 * T20, R20 * T01 + R21 * T11 + R22 * T21, R20 * T02 + R21 * T12 + R22 * T22)


@nb.njit(inline="always", **_OPTS)
def _volume_gradients(vol, grads, e):
    """V_e grad N_a of element e's four nodes, as four 3-tuples."""
    V = vol[e]
    return ((V * grads[e, 0, 0], V * grads[e, 0, 1], V * grads[e, 0, 2]),
            (V * grads[e, 1, 0], V * grads[e, 1, 1], V * grads[e, 1, 2]),
            (V * grads[e, 2, 0], V * grads[e, 2, 1], V * grads[e, 2, 2]),
            (V * grads[e, 3, 0], V * grads[e, 3, 1], V * grads[e, 3, 2]))


@nb.njit(**_OPTS)
def hessian_vector(v, tets, Dm_inv, vol, grads, lam, mu, R, S, sigma, Ainv, exact, out):
    """out = H v, H the exact tangent of the assembled forces: per element
    dF = dDs Dm^-1, Y = R^T dF, omega = Ainv axial(Y - Y^T),
    dS = sym(Y - Omega S), dP = R (Omega sigma + C : dS). With exact False
    the rotation is held fixed (Omega = 0): the warped stiffness R K R^T,
    always positive definite, for far-from-equilibrium steps.

    Each element's 3x3 algebra in scalars (`_tangent_stress`, which the
    per-column kernel shares): 0.12 ms a product at 565 nodes, where the
    formula through 3x3 helper arrays took 0.25 (one thread)."""
    m = tets.shape[0]
    out[:] = 0.0
    for e in range(m):
        n0, n1, n2, n3 = tets[e, 0], tets[e, 1], tets[e, 2], tets[e, 3]
        b0, b1, b2, b3 = 3 * n0, 3 * n1, 3 * n2, 3 * n3
        d1 = (v[b1] - v[b0], v[b1 + 1] - v[b0 + 1], v[b1 + 2] - v[b0 + 2])
        d2 = (v[b2] - v[b0], v[b2 + 1] - v[b0 + 1], v[b2 + 2] - v[b0 + 2])
        d3 = (v[b3] - v[b0], v[b3 + 1] - v[b0 + 1], v[b3 + 2] - v[b0 + 2])
        P = _tangent_stress(d1, d2, d3, _mat3(Dm_inv, e), _mat3(R, e), _mat3(S, e), _mat3(sigma, e),
                            _mat3(Ainv, e), lam, mu, exact)
        for a, g in enumerate(_volume_gradients(vol, grads, e)):
            row = 3 * tets[e, a]
            out[row] += P[0] * g[0] + P[1] * g[1] + P[2] * g[2]
            out[row + 1] += P[3] * g[0] + P[4] * g[1] + P[5] * g[2]
            out[row + 2] += P[6] * g[0] + P[7] * g[1] + P[8] * g[2]


@nb.njit(**_OPTS)
def _hessian_columns(V, tets, Dm_inv, vol, grads, lam, mu, R, S, sigma, Ainv, out):
    """`_hessian_block`'s products, its arithmetic to the bit, with the
    loop over the columns outermost within an element and each column's
    3x3 algebra in scalars (`_tangent_stress`): no vectorising over the
    columns, but none of the block kernel's 60-odd short loops an element
    either, which cost it about 0.5 us an element whatever the column
    count."""
    m = tets.shape[0]
    P = V.shape[1]
    out[:, :] = 0.0
    for e in range(m):
        n0, n1, n2, n3 = tets[e, 0], tets[e, 1], tets[e, 2], tets[e, 3]
        b0, b1, b2, b3 = 3 * n0, 3 * n1, 3 * n2, 3 * n3
        Dm, Rm, Sm, Gm, Am = _mat3(Dm_inv, e), _mat3(R, e), _mat3(S, e), _mat3(sigma, e), _mat3(Ainv, e)
        gs = _volume_gradients(vol, grads, e)
        for p in range(P):
            d1 = (V[b1, p] - V[b0, p], V[b1 + 1, p] - V[b0 + 1, p], V[b1 + 2, p] - V[b0 + 2, p])
            d2 = (V[b2, p] - V[b0, p], V[b2 + 1, p] - V[b0 + 1, p], V[b2 + 2, p] - V[b0 + 2, p])
            d3 = (V[b3, p] - V[b0, p], V[b3 + 1, p] - V[b0 + 1, p], V[b3 + 2, p] - V[b0 + 2, p])
            dP = _tangent_stress(d1, d2, d3, Dm, Rm, Sm, Gm, Am, lam, mu, True)
            for a, g in enumerate(gs):
                row = 3 * tets[e, a]
                out[row, p] += dP[0] * g[0] + dP[1] * g[1] + dP[2] * g[2]
                out[row + 1, p] += dP[3] * g[0] + dP[4] * g[1] + dP[5] * g[2]
                out[row + 2, p] += dP[6] * g[0] + dP[7] * g[1] + dP[8] * g[2]


COLUMN_KERNEL_MAX = 12  # up to this many columns the per-column kernel is the faster


def hessian_vectors(V, tets, Dm_inv, vol, grads, lam, mu, R, S, sigma, Ainv, out):
    """out[:, p] = H V[:, p] for every column p (V, out: (3n, P), C order),
    H the exact tangent as in `hessian_vector`: by `_hessian_columns` up to
    COLUMN_KERNEL_MAX columns, by `_hessian_block` beyond (the same numbers
    to the bit either way). Measured at 565 nodes, one thread, block /
    per-column kernel [ms]: 1 column 0.65 / 0.16, 5 columns 1.23 / 0.56
    (the fit's material pass), 12 columns 1.28 / 1.18, 24 columns 1.62 /
    2.33 (its loads pass), 25 columns 2.11 / 2.48. The block kernel
    vectorises over the columns (it is fastest at multiples of 8); its
    fixed cost an element is what a few columns cannot pay."""
    kernel = _hessian_columns if V.shape[1] <= COLUMN_KERNEL_MAX else _hessian_block
    kernel(V, tets, Dm_inv, vol, grads, lam, mu, R, S, sigma, Ainv, out)
