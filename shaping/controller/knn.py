"""Exact k-nearest neighbours on a uniform grid of cells (compiled).

The correction asks, every frame, for each cloud point's nearest
model-surface sample (3 000 points in 6 600 samples on a sponge) and for
the fitted points' 16 nearest points (1 500 in 1 500), which the observed
error takes too (`CloudNeighbourhood`). Both are small sets that change
every frame, so the index is built every time. At the controller's one
thread Open3D's tensor k-NN (KD-tree) and scipy's cKDTree take alike,
about 4.6 ms for either question on a replayed frame. These points lie on
a surface about evenly spaced, so a grid of cells of about their spacing
holds a few points a cell, is built by one counting sort and answers a
query from the 27-125 cells around it: 0.75 + 1.2 ms (build + ask) for
the samples' question and 0.25 + 2.1 ms for the 16-NN, on the same frame,
in the same hour (`benchmarks/knn_rate.py`). Open3D's fixed-radius and
hybrid indices, the nearest library answer, were slower (2.4-35 ms for
the same questions: a hybrid search pays for every point within its
radius); this is written here for that reason only.

The search is exact, not approximate: a query's search grows by shells
of cells until its k-th nearest so far is closer than any cell it has not
visited (`tests/test_knn.py` checks it against cKDTree on surfaces, lines,
volumes, far queries and duplicates; on the controller's frames the fit,
the corrected shapes and the observed error came out the same to the
bit). The cell is the median distance of a few points to their k-th
nearest (k the question the index is built for), so that about one shell
answers most queries whatever the shape (a sheet, a rod, a block); the
grid has at most 8 cells a point (a far outlier widens the cells, not the
grid). Queries are asked in the order of their cells, so that neighbouring
queries read the same memory.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

_MAX_CELLS_PER_POINT = 8
_MAX_CELLS = 7 ** 3  # a query not answered once it has visited this many cells (3 shells) goes to a KD-tree
_PROBES = 16  # points whose k-th neighbour distance sets the cell


@nb.njit(cache=True)
def _bin(points, lo, h, dims):
    """Each point's cell (linear index), the cells' start offsets into the
    points sorted by cell (ncells + 1), and that order."""
    n = points.shape[0]
    ncell = dims[0] * dims[1] * dims[2]
    cell = _cells(points, lo, h, dims)
    start = np.zeros(ncell + 1, np.int64)
    for i in range(n):
        start[cell[i] + 1] += 1
    for c in range(ncell):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[cell[i]]] = i
        fill[cell[i]] += 1
    return start, order


@nb.njit(cache=True)
def _query(queries, order_q, sorted_pts, order, start, lo, h, dims, k, max_cells, idx, dist):
    """Each query's k nearest points (indices into the unsorted points and
    distances, nearest first), asked in `order_q` (the queries sorted by
    cell, so that neighbouring queries read the same cells). A query's
    search visits the shells of cells at Chebyshev distance r = 0, 1, ...
    around its cell, within the grid, and stops once it holds k points and
    the k-th is closer than the box of cells visited: every point not yet
    offered lies outside that box. A query not answered once it has
    visited `max_cells` cells is left for a tree (idx -1): a point far
    from every point, in the grid's empty space or off its side, would
    visit shells of ever more cells (cloud points 10 cm off a noodle's
    surface samples cost 0.2 s a frame in all)."""
    best_d = np.empty(k)
    best_i = np.empty(k, np.int64)
    n0, n1, n2 = dims[0], dims[1], dims[2]
    for t in range(order_q.shape[0]):
        qi = order_q[t]
        qx, qy, qz = queries[qi, 0], queries[qi, 1], queries[qi, 2]
        c0 = int(np.floor((qx - lo[0]) / h))
        c1 = int(np.floor((qy - lo[1]) / h))
        c2 = int(np.floor((qz - lo[2]) / h))
        # no cell nearer than r0 shells exists; beyond rmax shells the grid is covered
        r0 = max(0, -c0, c0 - (n0 - 1), -c1, c1 - (n1 - 1), -c2, c2 - (n2 - 1))
        rmax = max(c0, n0 - 1 - c0, c1, n1 - 1 - c1, c2, n2 - 1 - c2)
        count = 0
        visited = 0
        for r in range(r0, rmax + 1):
            cut = False
            for i0 in range(max(c0 - r, 0), min(c0 + r, n0 - 1) + 1):
                e0 = i0 == c0 - r or i0 == c0 + r
                if visited > max_cells:  # a shell too large to finish (a face of the grid, from off its side)
                    cut = True
                    break
                for i1 in range(max(c1 - r, 0), min(c1 + r, n1 - 1) + 1):
                    if e0 or i1 == c1 - r or i1 == c1 + r:  # a face of the shell: the whole column
                        i2, hi2, step = max(c2 - r, 0), min(c2 + r, n2 - 1), 1
                    else:  # inside the shell's box: its two ends only
                        i2, hi2, step = c2 - r, c2 + r, max(2 * r, 1)
                    while i2 <= hi2:
                        if 0 <= i2 < n2:
                            visited += 1
                            cell = (i0 * n1 + i1) * n2 + i2
                            for j in range(start[cell], start[cell + 1]):
                                dx = sorted_pts[j, 0] - qx
                                dy = sorted_pts[j, 1] - qy
                                dz = sorted_pts[j, 2] - qz
                                d = dx * dx + dy * dy + dz * dz
                                if count < k or d < best_d[k - 1]:
                                    m = count if count < k else k - 1
                                    while m > 0 and best_d[m - 1] > d:
                                        best_d[m] = best_d[m - 1]
                                        best_i[m] = best_i[m - 1]
                                        m -= 1
                                    best_d[m] = d
                                    best_i[m] = order[j]
                                    if count < k:
                                        count += 1
                        i2 += step
            if cut:  # the shell is not whole: no bound holds
                count = -1
                break
            if count == k:
                bound = min(qx - (lo[0] + (c0 - r) * h), lo[0] + (c0 + r + 1) * h - qx,
                            qy - (lo[1] + (c1 - r) * h), lo[1] + (c1 + r + 1) * h - qy,
                            qz - (lo[2] + (c2 - r) * h), lo[2] + (c2 + r + 1) * h - qz)
                if bound > 0 and best_d[k - 1] <= bound * bound:
                    break
            if visited > max_cells and r < rmax:  # far from every point: the tree's question
                count = -1
                break
        if count < 0:
            idx[qi, 0] = -1
            continue
        for m in range(k):
            idx[qi, m] = best_i[m]
            dist[qi, m] = np.sqrt(best_d[m])


@nb.njit(cache=True, inline="always")
def _cell_within(sorted_pts, start, cell, qx, qy, qz, r2):
    """Whether cell `cell` holds a point within sqrt(r2) of (qx, qy, qz)."""
    for j in range(start[cell], start[cell + 1]):
        dx = sorted_pts[j, 0] - qx
        dy = sorted_pts[j, 1] - qy
        dz = sorted_pts[j, 2] - qz
        if dx * dx + dy * dy + dz * dz <= r2:
            return True
    return False


@nb.njit(cache=True)
def _any_within(queries, sorted_pts, start, lo, h, dims, radius, out):
    """Whether each query has a point within `radius` (inclusive): the
    cells the radius's box reaches, the query's own first (where a hit is
    likeliest), stopping at the first such point."""
    r2 = radius * radius
    n0, n1, n2 = dims[0], dims[1], dims[2]
    for qi in range(queries.shape[0]):
        qx, qy, qz = queries[qi, 0], queries[qi, 1], queries[qi, 2]
        a0 = max(int(np.floor((qx - radius - lo[0]) / h)), 0)
        b0 = min(int(np.floor((qx + radius - lo[0]) / h)), n0 - 1)
        a1 = max(int(np.floor((qy - radius - lo[1]) / h)), 0)
        b1 = min(int(np.floor((qy + radius - lo[1]) / h)), n1 - 1)
        a2 = max(int(np.floor((qz - radius - lo[2]) / h)), 0)
        b2 = min(int(np.floor((qz + radius - lo[2]) / h)), n2 - 1)
        found = False
        if a0 <= b0 and a1 <= b1 and a2 <= b2:
            c0 = min(max(int(np.floor((qx - lo[0]) / h)), a0), b0)
            c1 = min(max(int(np.floor((qy - lo[1]) / h)), a1), b1)
            c2 = min(max(int(np.floor((qz - lo[2]) / h)), a2), b2)
            found = _cell_within(sorted_pts, start, (c0 * n1 + c1) * n2 + c2, qx, qy, qz, r2)
            i0 = a0
            while not found and i0 <= b0:
                i1 = a1
                while not found and i1 <= b1:
                    i2 = a2
                    while not found and i2 <= b2:
                        found = _cell_within(sorted_pts, start, (i0 * n1 + i1) * n2 + i2, qx, qy, qz, r2)
                        i2 += 1
                    i1 += 1
                i0 += 1
        out[qi] = found


@nb.njit(cache=True)
def _maybe_within(queries, occ, lo, H, dims):
    """Whether a query's 3x3x3 block of coarse cells (cell H, the distance
    asked about) holds a point: where it does not, no point is within H."""
    out = np.zeros(queries.shape[0], np.bool_)
    for qi in range(queries.shape[0]):
        c0 = int(np.floor((queries[qi, 0] - lo[0]) / H))
        c1 = int(np.floor((queries[qi, 1] - lo[1]) / H))
        c2 = int(np.floor((queries[qi, 2] - lo[2]) / H))
        for i0 in range(max(c0 - 1, 0), min(c0 + 1, dims[0] - 1) + 1):
            for i1 in range(max(c1 - 1, 0), min(c1 + 1, dims[1] - 1) + 1):
                for i2 in range(max(c2 - 1, 0), min(c2 + 1, dims[2] - 1) + 1):
                    if occ[(i0 * dims[1] + i1) * dims[2] + i2]:
                        out[qi] = True
    return out


@nb.njit(cache=True)
def _cells(points, lo, h, dims):
    """Each point's cell (linear index), clamped into the grid."""
    out = np.empty(points.shape[0], np.int64)
    for i in range(points.shape[0]):
        c0 = min(max(int(np.floor((points[i, 0] - lo[0]) / h)), 0), dims[0] - 1)
        c1 = min(max(int(np.floor((points[i, 1] - lo[1]) / h)), 0), dims[1] - 1)
        c2 = min(max(int(np.floor((points[i, 2] - lo[2]) / h)), 0), dims[2] - 1)
        out[i] = (c0 * dims[1] + c1) * dims[2] + c2
    return out


@nb.njit(cache=True)
def _bounds(points):
    lo = points[0].copy()
    hi = points[0].copy()
    for i in range(1, points.shape[0]):
        for a in range(3):
            lo[a] = min(lo[a], points[i, a])
            hi[a] = max(hi[a], points[i, a])
    return lo, hi


@nb.njit(cache=True)
def _probe_spacing(points, probes, k):
    """The median over the probe points of the distance to their k-th
    nearest other point (brute force: a probe against every point)."""
    n = points.shape[0]
    out = np.empty(len(probes))
    best = np.empty(k + 1)
    for t in range(len(probes)):
        p = points[probes[t]]
        best[:] = np.inf
        for i in range(n):
            d = (points[i, 0] - p[0]) ** 2 + (points[i, 1] - p[1]) ** 2 + (points[i, 2] - p[2]) ** 2
            if d < best[k]:
                m = k
                while m > 0 and best[m - 1] > d:
                    best[m] = best[m - 1]
                    m -= 1
                best[m] = d
        out[t] = np.sqrt(best[k])  # best[0] is the probe itself
    return np.median(out)


def _points(a) -> np.ndarray:
    """(n, 3) float64, C-contiguous and writable, as the compiled loops take
    it. Numba specialises a loop on whether its arrays are writable, and
    loads (or, with a cold cache, compiles) each variant at its first call:
    a frozen array (`CloudNeighbourhood` freezes its points) is copied here
    (36 kB for 1 500 points), so one variant serves every caller and
    `warm_up` loads it."""
    out = np.ascontiguousarray(a, dtype=np.float64).reshape(-1, 3)
    return out if out.flags.writeable else out.copy()


class Neighbours:
    """An exact k-NN index of a point set (a grid of cells, see the module
    doc), built once and asked many times."""

    def __init__(self, points: np.ndarray, k: int = 1):
        """`k`: the neighbours the index will mostly be asked for (it sizes
        the cells; any k is answered exactly)."""
        pts = _points(points)
        if not np.isfinite(pts).all():
            raise ValueError("k-NN index: the points must be finite")
        self.n = len(pts)
        if self.n == 0:
            raise ValueError("k-NN index: no points")
        lo, hi = _bounds(pts)  # numpy's min(axis=0) of an (n, 3) array: 0.3 ms at 6 000 points
        extent = hi - lo
        probes = np.linspace(0, self.n - 1, min(_PROBES, self.n)).astype(np.int64)
        h = float(_probe_spacing(pts, probes, min(max(int(k), 1), self.n - 1))) if self.n > 1 else 1.0
        h = max(h, 1e-9 * (1.0 + float(extent.max())))
        # at most _MAX_CELLS_PER_POINT cells a point: an outlier far off widens the cells
        while np.prod(np.floor(extent / h) + 1) > _MAX_CELLS_PER_POINT * self.n + 27:
            h *= 1.5
        self._dims = (np.floor(extent / h) + 1).astype(np.int64)
        self._lo, self._h = lo, h
        self._start, self._order = _bin(pts, lo, h, self._dims)
        self._sorted = np.ascontiguousarray(pts[self._order])
        self._sorted_input, self._kd, self._hi, self._coarse_grid = pts, None, hi, None

    def query(self, queries: np.ndarray, k: int, max_distance: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        """Indices (q, k) of each query's k nearest points, and their
        distances (q, k), nearest first (k is clamped to the points).
        `max_distance`: neighbours farther than this are not looked for
        (index -1, distance inf): a question about points near the set, as
        the correction's outlier test is, need not search for the nearest
        of a point half a metre off."""
        q = _points(queries)
        if not np.isfinite(q).all():
            raise ValueError("k-NN query: the query points must be finite")
        if not max_distance >= 0:
            raise ValueError(f"k-NN query: max_distance must be >= 0, got {max_distance}")
        k = int(min(k, self.n))
        if k < 1:
            raise ValueError("k-NN query: k must be at least 1")
        idx = np.full((len(q), k), -1, np.int64)
        dist = np.full((len(q), k), np.inf)
        asked = np.arange(len(q))
        if np.isfinite(max_distance) and max_distance > 0:
            # a query whose coarse block (cells of max_distance) is empty has no point within it: none looked for
            coarse = self._coarse(max_distance)
            if coarse is not None:
                asked = asked[_maybe_within(q, *coarse)]
        order_q = asked[np.argsort(_cells(q[asked], self._lo, self._h, self._dims), kind="stable")]
        _query(q, order_q, self._sorted, self._order, self._start, self._lo, self._h, self._dims, k, _MAX_CELLS,
               idx, dist)
        handed = np.zeros(len(q), bool)
        handed[order_q] = idx[order_q, 0] < 0
        far = np.flatnonzero(handed)
        if len(far):  # the tree prunes its search at max_distance (inclusive here, strict in scipy)
            d, i = self._tree().query(q[far], k, distance_upper_bound=np.nextafter(max_distance, np.inf))
            idx[far], dist[far] = np.asarray(i).reshape(len(far), k), np.asarray(d).reshape(len(far), k)
        if np.isfinite(max_distance):
            beyond = dist > max_distance
            idx[beyond], dist[beyond] = -1, np.inf
        return idx, dist

    def _coarse(self, H: float):
        """The occupancy of a grid of cells H over the points (kept for the
        last H); None where that grid would have more cells than the fine
        one may (a distance far under the points' spacing)."""
        if self._coarse_grid is None or self._coarse_grid[0] != H:
            dims = (np.floor((self._hi - self._lo) / H) + 1).astype(np.int64)
            grid = None
            if np.prod(dims.astype(float)) <= _MAX_CELLS_PER_POINT * self.n + 27:
                occupied = np.zeros(int(np.prod(dims)), np.bool_)
                occupied[_cells(self._sorted, self._lo, H, dims)] = True
                grid = (occupied, self._lo, H, dims)
            self._coarse_grid = (H, grid)
        return self._coarse_grid[1]

    def _tree(self):
        """scipy's KD-tree of the points, made on the first far query."""
        if self._kd is None:
            self._kd = cKDTree(self._sorted_input)
        return self._kd

    def any_within(self, queries: np.ndarray, radius: float) -> np.ndarray:
        """Whether each query has a point within `radius` (inclusive): the
        same answer as its nearest point's distance <= radius, without
        finding the nearest (a coverage's question)."""
        q = _points(queries)
        if not np.isfinite(q).all() or not np.isfinite(radius) or radius < 0:
            raise ValueError("k-NN query: the query points and the radius must be finite (radius >= 0)")
        if (2.0 * radius / self._h + 2.0) ** 3 > _MAX_CELLS:  # a radius of many cells: the tree's
            return self._tree().query(q, 1)[0] <= radius
        out = np.empty(len(q), np.bool_)
        _any_within(q, self._sorted, self._start, self._lo, self._h, self._dims, float(radius), out)
        return out


def warm_up() -> None:
    """Loads the compiled loops (numba's cache) on a few points, with every
    question a frame asks (k-NN, bounded, coverage): a system that asks its
    first question in a control step calls this when it is built, so that
    the step does not pay the load (20-40 ms, more on the process's first
    compiled call; seconds where the cache is cold)."""
    pts = np.random.default_rng(0).random((64, 3))
    index = Neighbours(pts, 4)
    index.query(pts, 4)
    index.query(pts, 1, max_distance=0.2)
    index.any_within(pts, 0.1)


def knn(points: np.ndarray, queries: np.ndarray, k: int,
        max_distance: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Indices (q, k) into `points` of each query's k nearest points, and
    their distances (q, k), nearest first (`Neighbours.query`)."""
    return Neighbours(points, k).query(queries, k, max_distance)


class CloudNeighbourhood:
    """A cloud's points, their k-NN index and each point's k nearest points
    (itself included): made once a frame by the correction for the points
    its fit judges, and taken by the observed error for the same points
    (each had built its own index and asked the same kind of question,
    3-4 ms of a frame at one thread)."""

    def __init__(self, points: np.ndarray, k: int, knn: np.ndarray | None = None):
        """`knn`: the neighbours, where they are known (a copy's)."""
        self.points = np.asarray(points, float).reshape(-1, 3).view()
        self.points.flags.writeable = False  # a value: read, never changed (a copy is the same object)
        if len(self.points) == 0:  # no points: nothing to search (`none`)
            self.index, self.knn = None, np.zeros((0, 0), np.int64)
            return
        self.index = Neighbours(self.points, k)
        self.knn = self.index.query(self.points, k)[0] if knn is None else np.asarray(knn, np.int64)
        self.knn.flags.writeable = False

    def __deepcopy__(self, memo) -> "CloudNeighbourhood":
        return self  # immutable: Drake copies abstract values it holds (a fixed input, a cloned context)

    def __reduce__(self):  # pickled without the index (a library object): remade on load
        return CloudNeighbourhood, (np.array(self.points), self.knn.shape[1], np.array(self.knn))

    @staticmethod
    def none() -> "CloudNeighbourhood":
        """The neighbourhood of no points (it describes no cloud that has any)."""
        return CloudNeighbourhood(np.zeros((0, 3)), 0)

    def describes(self, points: np.ndarray) -> bool:
        """Whether this is the neighbourhood of exactly these points."""
        points = np.asarray(points)
        return points is self.points or (points.shape == self.points.shape and np.array_equal(points, self.points))
