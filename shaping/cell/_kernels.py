"""Compiled loops of the mesh maps that run on every camera frame (numba).

The visual vertices from the tet nodes, and the surface samples with their
triangles' normals, were numpy gathers and einsums of small axes: 0.34 and
1.4 ms a frame at 579 nodes, where these loops take 0.03 and 0.14 (AMD EPYC,
one thread). Each loop does the numpy formula's arithmetic in its order, so
the numbers are the same to the bit (tests/test_objects.py compares them)."""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def embedded_positions(weights, corners, q, out):
    """out[s] = sum_k weights[s, k] q[corners[s, k]] (k = 0..3, in order)."""
    for s in range(weights.shape[0]):
        for j in range(3):
            acc = 0.0
            for k in range(4):
                acc += weights[s, k] * q[corners[s, k], j]
            out[s, j] = acc


@nb.njit(cache=True)
def samples_and_normals(v, tris, tri_of, w, pts, nrm):
    """Each sample's point w0 a + w1 b + w2 c on its triangle (a, b, c) of
    vertices v, and that triangle's unit normal (b - a) x (c - a) / |.|
    (the length floored at 1e-15)."""
    nt = tris.shape[0]
    tn = np.empty((nt, 3))
    for t in range(nt):
        a, b, c = tris[t, 0], tris[t, 1], tris[t, 2]
        ux, uy, uz = v[b, 0] - v[a, 0], v[b, 1] - v[a, 1], v[b, 2] - v[a, 2]
        wx, wy, wz = v[c, 0] - v[a, 0], v[c, 1] - v[a, 1], v[c, 2] - v[a, 2]
        nx = uy * wz - uz * wy
        ny = uz * wx - ux * wz
        nz = ux * wy - uy * wx
        length = max(np.sqrt(nx * nx + ny * ny + nz * nz), 1e-15)
        tn[t, 0] = nx / length
        tn[t, 1] = ny / length
        tn[t, 2] = nz / length
    for s in range(tri_of.shape[0]):
        t = tri_of[s]
        for j in range(3):
            pts[s, j] = w[s, 0] * v[tris[t, 0], j] + w[s, 1] * v[tris[t, 1], j] + w[s, 2] * v[tris[t, 2], j]
            nrm[s, j] = tn[t, j]
