"""The grid k-NN (shaping.controller.knn) against scipy's cKDTree: the same
neighbours at the same distances, on the shapes the controller asks about
(a bent sheet of surface samples, a noisy cloud, a rod's line, a block's
volume) and on the awkward ones (queries far outside the grid, duplicates,
one point, k above the points, an outlier that stretches the grid)."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from shaping.controller.knn import CloudNeighbourhood, Neighbours, knn


def _sheet(rng, n, noise=0.0):
    u = rng.random((n, 2))
    z = 0.01 * np.sin(6 * u[:, 0]) + rng.normal(0, noise, n)
    return np.column_stack([0.2 * u[:, 0], 0.06 * u[:, 1], z])


def _check(points, queries, k):
    idx, dist = knn(points, queries, k)
    k = min(k, len(points))  # cKDTree pads a k above the points with inf
    d_ref, i_ref = cKDTree(points).query(queries, k)
    d_ref, i_ref = d_ref.reshape(len(queries), -1), i_ref.reshape(len(queries), -1)
    assert idx.shape == dist.shape == (len(queries), k)
    np.testing.assert_allclose(dist, d_ref, rtol=0, atol=1e-15)
    # the indices name points at those distances (ties may name another of equals)
    np.testing.assert_allclose(np.linalg.norm(points[idx] - queries[:, None, :], axis=2), dist, rtol=0, atol=1e-15)
    untied = np.ones(len(queries), bool)
    if k < len(points):
        d_next = cKDTree(points).query(queries, k + 1)[0].reshape(len(queries), -1)
        untied = (np.diff(d_next, axis=1) > 1e-12).all(axis=1)
    else:
        untied = (np.diff(d_ref, axis=1) > 1e-12).all(axis=1)
    np.testing.assert_array_equal(idx[untied], i_ref[untied])


@pytest.mark.parametrize("k", [1, 4, 16])
def test_surface_samples_and_a_noisy_cloud(k):
    rng = np.random.default_rng(0)
    samples, cloud = _sheet(rng, 6000), _sheet(rng, 3000, noise=0.003)
    _check(samples, cloud, k)
    _check(cloud, cloud, k)  # a cloud's own neighbourhood, itself first
    assert (knn(cloud, cloud, k)[0][:, 0] == np.arange(len(cloud))).all()


@pytest.mark.parametrize("k", [1, 16])
def test_line_volume_and_far_queries(k):
    rng = np.random.default_rng(1)
    line = np.column_stack([rng.random(800), 1e-4 * rng.normal(size=800), np.zeros(800)])
    block = rng.random((2000, 3)) * [0.2, 0.1, 0.05]
    far = rng.normal(0, 1.0, (200, 3))  # metres outside both grids, on every side
    for pts in (line, block):
        _check(pts, np.vstack([pts[:300] + rng.normal(0, 0.01, (300, 3)), far]), k)


def test_duplicates_one_point_and_k_above_the_points():
    rng = np.random.default_rng(2)
    dup = np.repeat(rng.random((50, 3)), 4, axis=0)
    _check(dup, rng.random((100, 3)), 8)
    one = np.array([[0.1, 0.2, 0.3]])
    queries = rng.random((5, 3))
    idx, dist = knn(one, queries, 3)
    assert idx.shape == (5, 1) and (idx == 0).all()
    np.testing.assert_allclose(dist[:, 0], np.linalg.norm(queries - one, axis=1), rtol=0, atol=1e-15)
    _check(rng.random((7, 3)), rng.random((20, 3)), 12)


def test_an_outlier_widens_the_cells_not_the_grid():
    rng = np.random.default_rng(3)
    pts = np.vstack([_sheet(rng, 3000), [[50.0, -40.0, 30.0]]])
    index = Neighbours(pts)
    assert np.prod(index._dims) <= 8 * len(pts) + 27
    _check(pts, _sheet(rng, 500, noise=0.002), 1)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="no points"):
        Neighbours(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="finite"):
        Neighbours(np.array([[0.0, np.nan, 0.0]]))
    index = Neighbours(np.random.default_rng(4).random((10, 3)))
    with pytest.raises(ValueError, match="finite"):
        index.query(np.array([[np.inf, 0.0, 0.0]]), 1)
    with pytest.raises(ValueError, match="at least 1"):
        index.query(np.zeros((1, 3)), 0)


def test_cloud_neighbourhood_is_the_cloud_knn():
    cloud = _sheet(np.random.default_rng(5), 1500, noise=0.002)
    hood = CloudNeighbourhood(cloud, 16)
    np.testing.assert_array_equal(hood.knn, cKDTree(cloud).query(cloud, 16)[1])
    i, d = hood.index.query(cloud[:10] + 0.001, 1)
    np.testing.assert_allclose(d[:, 0], cKDTree(cloud).query(cloud[:10] + 0.001)[0], atol=1e-15)


def test_any_within_is_the_nearest_distance_against_the_radius():
    rng = np.random.default_rng(6)
    cloud = _sheet(rng, 1500, noise=0.002)
    index = Neighbours(cloud, 16)
    queries = np.vstack([_sheet(rng, 2000, noise=0.01), rng.normal(0, 1.0, (50, 3))])
    nearest = cKDTree(cloud).query(queries)[0]
    for radius in (0.0005, 0.003, 0.01, 0.05):
        np.testing.assert_array_equal(index.any_within(queries, radius), nearest <= radius)
    assert index.any_within(cloud[:5], 0.0).all()  # a point is within 0 of itself
    with pytest.raises(ValueError, match="radius"):
        index.any_within(queries, -1.0)


def test_queries_far_from_every_point_are_answered_by_the_tree():
    """A rod's surface samples and cloud points far from it inside its bent
    bounding box (a model 10 cm off): the grid hands a query to a KD-tree
    once it has searched a few shells of cells in vain, instead of visiting
    shell after shell of empty cells (0.2 s a frame on a noodle before);
    the answers are exact either way."""
    from shaping.controller import knn as knn_module

    rng = np.random.default_rng(7)
    t = rng.random(15000)
    ang = rng.random(15000) * 2 * np.pi
    axis = np.column_stack([0.6 * t, 0.25 * np.sin(3 * t), 0.1 * t ** 2])
    rod = axis + 0.02 * np.column_stack([np.zeros_like(t), np.cos(ang), np.sin(ang)])
    far = np.column_stack([0.6 * rng.random(600), 0.5 * rng.random(600) - 0.25, 0.1 * rng.random(600)])
    queries = np.vstack([rod[:2400] + rng.normal(0, 0.002, (2400, 3)), far])
    _check(rod, queries, 1)
    index = Neighbours(rod, 1)
    idx, dist = np.empty((len(queries), 1), np.int64), np.empty((len(queries), 1))
    knn_module._query(queries, np.arange(len(queries)), index._sorted, index._order, index._start, index._lo,
                      index._h, index._dims, 1, knn_module._MAX_CELLS, idx, dist)
    handed = idx[:, 0] < 0
    nearest = cKDTree(rod).query(queries)[0]
    assert not handed[nearest < index._h].any()  # a near query is the grid's
    inside = ((queries >= rod.min(axis=0)) & (queries <= rod.max(axis=0))).all(axis=1)
    # inside the grid a query searches the 7^3 cells of its first 3 shells, all nearer than 4 sqrt(3) cells
    assert knn_module._MAX_CELLS == 7 ** 3
    assert handed[inside & (nearest > 4 * np.sqrt(3) * index._h)].all()
    assert handed.sum() > 100
    covered = index.any_within(queries, 0.05)  # a radius of many cells: the tree's question too
    np.testing.assert_array_equal(covered, nearest <= 0.05)


def test_a_bounded_query_reports_nothing_beyond_its_distance():
    rng = np.random.default_rng(8)
    samples = _sheet(rng, 6000)
    queries = np.vstack([_sheet(rng, 1000, noise=0.003), rng.normal(0, 0.5, (500, 3))])
    d_ref, i_ref = cKDTree(samples).query(queries)
    for bound in (0.0, 1e-7, 0.005, 0.05):  # 1e-7: a coarse grid too fine to make, skipped
        idx, dist = knn(samples, queries, 1, max_distance=bound)
        within = d_ref <= bound
        np.testing.assert_array_equal(idx[within, 0], i_ref[within])
        np.testing.assert_allclose(dist[within, 0], d_ref[within], rtol=0, atol=1e-15)
        assert (idx[~within, 0] == -1).all() and np.isinf(dist[~within, 0]).all()
    with pytest.raises(ValueError, match="max_distance"):
        knn(samples, queries, 1, max_distance=-1.0)


def test_warm_up_loads_what_a_frame_asks_writable_or_frozen():
    """After `warm_up` (the correction calls it when built) a frame's
    questions load nothing more: the correction's bounded nearest-sample
    query, the neighbourhood of its judged points (frozen arrays: numba
    would specialise on them apart, so the entry points copy them) and the
    observed error's coverage. Before that, a noodle's first fitted pass
    compiled the read-only variants (1.8 s with a cold cache, Python
    3.11)."""
    from compiled_loads import assert_warm_up_loads_all

    assert_warm_up_loads_all(
        "shaping.controller.knn", "mod.warm_up()",
        "rng = np.random.default_rng(3)\n"
        "samples, cloud = rng.random((2000, 3)), rng.random((700, 3))\n"
        "nearest, d = mod.knn(samples, cloud, 1, max_distance=0.05)\n"
        "hood = mod.CloudNeighbourhood(cloud, 16)\n"
        "hood.index.any_within(samples[:300], 0.01)",
        must_load=("_query", "_any_within", "_maybe_within"))
