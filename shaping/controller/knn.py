"""Exact k-nearest neighbours through Open3D's NearestNeighborSearch.

The correction asks, every frame, for each cloud point's nearest
model-surface sample and for the fitted points' 16 nearest points (which
the observed error takes too: `CloudNeighbourhood`). Open3D's tensor k-NN
answered a 16-NN query of 1000 points in 3000 in 1.0 ms where scipy's
cKDTree took 2.0 ms, but that was Open3D on both cores (its TBB pool,
which the controller's thread limits did not reach until 2026-12): at one
thread, the controller's setting, the two build and query alike (6 000
points: 1.7 against 1.8 ms to build, 2.1 against 2.2 to query 3 000 for
their nearest; 1 500 points' 16-NN 2.6 against 3.0). The answers are the
same neighbours (ties aside).
"""

from __future__ import annotations

import numpy as np
import open3d as o3d


class Neighbours:
    """An Open3D k-NN index of a point set, built once and asked many
    times (building it is most of a small query's cost)."""

    def __init__(self, points: np.ndarray):
        self.n = len(points)
        self._nns = o3d.core.nns.NearestNeighborSearch(
            o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float64)))
        self._nns.knn_index()

    def query(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices (q, k) of each query's k nearest points, and their
        distances (q, k), nearest first."""
        queries = np.ascontiguousarray(queries, dtype=np.float64)
        k = int(min(k, self.n))
        idx, d2 = self._nns.knn_search(o3d.core.Tensor(queries), k)
        return idx.numpy().astype(np.int64).reshape(len(queries), k), np.sqrt(d2.numpy().reshape(len(queries), k))


def knn(points: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (q, k) into `points` of each query's k nearest points, and
    their distances (q, k), nearest first."""
    return Neighbours(points).query(queries, k)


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
        self.index = Neighbours(self.points)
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
