"""The object catalogue and the mesh container."""

import numpy as np
import pytest

from shaping.cell import objects
from shaping.cell.mesh import MeshError, ObjectMesh, read_vtk, write_vtk


@pytest.mark.parametrize("target", [100, 374, 579])
def test_sponge_node_count_matches_paper_meshes(target):
    m = objects.make_object_mesh("sponge", target_nodes=target)
    assert abs(m.num_nodes - target) <= 0.10 * target
    assert (m.volumes() > 0).all()
    lo, hi = m.extent()
    np.testing.assert_allclose(hi - lo, [0.10, 0.30, 0.05], atol=1e-9)


@pytest.mark.parametrize("kind", [k for k in objects.KINDS if k != "file"])
def test_every_kind_meshes_with_exact_barycentric_map(kind):
    m = objects.make_object_mesh(kind, target_nodes=374)
    assert abs(m.num_nodes - 374) <= 0.10 * 374
    assert (m.volumes() > 0).all()
    # The visual mesh is reproduced exactly at rest through the map.
    np.testing.assert_allclose(m.visual_positions(m.nodes), m.visual_nodes, atol=1e-12)
    # Weights are affine (sum to one) and the visual surface is closed and outward.
    np.testing.assert_allclose(m.bary_weights.sum(axis=1), 1.0, atol=1e-12)
    import trimesh

    tm = trimesh.Trimesh(m.visual_nodes, m.visual_tris, process=False)
    assert tm.is_watertight and tm.volume > 0
    # The visual surface bounds the same solid as the tets (within a few %).
    assert tm.volume == pytest.approx(m.volumes().sum(), rel=0.06)


def test_barycentric_map_follows_an_affine_deformation():
    m = objects.make_object_mesh("foam_noodle", target_nodes=100)
    A = np.array([[1.1, 0.2, 0.0], [0.0, 0.9, 0.1], [0.05, 0.0, 1.2]])
    b = np.array([0.3, -0.1, 0.2])
    np.testing.assert_allclose(m.visual_positions(m.nodes @ A.T + b), m.visual_nodes @ A.T + b, atol=1e-12)


def test_sizes_apply_and_wrong_parameters_are_named():
    m = objects.make_object_mesh("foam_noodle", {"radius": 0.02, "length": 0.5}, target_nodes=100)
    lo, hi = m.extent()
    assert hi[1] - lo[1] == pytest.approx(0.5)
    assert hi[0] - lo[0] == pytest.approx(0.04, rel=0.02)
    with pytest.raises(ValueError, match="radius.*does not apply to a sponge"):
        objects.make_object_mesh("sponge", {"radius": 0.1})
    with pytest.raises(ValueError, match="unknown object kind 'banana'"):
        objects.make_object_mesh("banana")
    with pytest.raises(ValueError, match="length must be a positive"):
        objects.make_object_mesh("rope", {"length": -1.0})


def test_element_size_controls_resolution():
    coarse = objects.make_object_mesh("sponge", element_size=0.04)
    fine = objects.make_object_mesh("sponge", element_size=0.015)
    assert fine.num_nodes > 3 * coarse.num_nodes


def test_cache_round_trip(tmp_path, monkeypatch):
    monkeypatch.setenv("SHAPING_CACHE_DIR", str(tmp_path))
    a = objects.make_object_mesh("sponge", target_nodes=100)
    files = list((tmp_path / "meshes").glob("sponge-*.npz"))
    assert len(files) == 1
    b = objects.make_object_mesh("sponge", target_nodes=100)
    np.testing.assert_array_equal(a.nodes, b.nodes)
    np.testing.assert_array_equal(a.tets, b.tets)
    # A corrupt cache entry is rebuilt, not trusted.
    files[0].write_bytes(b"garbage")
    c = objects.make_object_mesh("sponge", target_nodes=100)
    np.testing.assert_array_equal(a.tets, c.tets)


def _cube_tets():
    nodes = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], float)
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    return nodes, tets


def test_vtk_round_trip_and_file_kind(tmp_path):
    m = objects.make_object_mesh("sponge", target_nodes=100)
    path = tmp_path / "s.vtk"
    write_vtk(path, m.nodes, m.tets)
    nodes, tets = read_vtk(path)
    np.testing.assert_allclose(nodes, m.nodes)
    np.testing.assert_array_equal(tets, m.tets)
    f = objects.make_object_mesh("file", mesh_file=str(path))
    assert f.num_nodes == m.num_nodes
    np.testing.assert_allclose(f.visual_positions(f.nodes), f.visual_nodes, atol=1e-12)


def test_malformed_and_inverted_mesh_files_are_refused(tmp_path):
    nodes, tets = _cube_tets()
    inverted = tets.copy()
    inverted[1] = inverted[1][[0, 2, 1, 3]]
    p = tmp_path / "inv.vtk"
    write_vtk(p, nodes, inverted)
    with pytest.raises(MeshError, match="inverted tet.*tet 1"):
        read_vtk(p)
    bad_index = tets.copy()
    bad_index[0, 2] = 9
    write_vtk(p, nodes, bad_index)
    with pytest.raises(MeshError, match="tet 0 references node"):
        read_vtk(p)
    flat = nodes.copy()
    flat[3] = [0.5, 0.5, 0.0]
    write_vtk(p, flat, tets[:1])
    with pytest.raises(MeshError, match="degenerate"):
        read_vtk(p)
    write_vtk(p, nodes, tets)
    p.write_text(p.read_text()[:120])
    with pytest.raises(MeshError, match="ends early|malformed"):
        read_vtk(p)
    p.write_text("not a mesh at all")
    with pytest.raises(MeshError, match="not a VTK unstructured grid"):
        read_vtk(p)
    with pytest.raises(MeshError, match="no such mesh file"):
        read_vtk(tmp_path / "missing.vtk")
    with pytest.raises(MeshError, match="repeats a node"):
        ObjectMesh.from_arrays(nodes, np.array([[0, 1, 1, 3]]))


def test_a_cached_mesh_that_is_not_the_one_asked_for_is_rebuilt(tmp_path, monkeypatch):
    """A valid mesh stored under another key (a 135-node mesh where 579 were
    asked) is not used: the cache checks what it loads."""
    import shutil

    monkeypatch.setenv("SHAPING_CACHE_DIR", str(tmp_path))
    small = objects.make_object_mesh("sponge", target_nodes=135)
    big = objects.make_object_mesh("sponge", target_nodes=579)
    files = sorted((tmp_path / "meshes").glob("sponge-*.npz"), key=lambda p: p.stat().st_mtime)
    assert len(files) == 2
    shutil.copy(files[0], files[1])  # the 579-node entry now holds the 135-node mesh
    again = objects.make_object_mesh("sponge", target_nodes=579)
    assert abs(again.num_nodes - 579) <= 0.05 * 579 and again.num_nodes == big.num_nodes != small.num_nodes


def test_the_compiled_mesh_maps_are_the_numpy_formulas_to_the_bit():
    """The visual vertices from deformed tet nodes and the surface samples
    with their normals (compiled loops, shaping.cell._kernels) against the
    numpy formulas they replaced, on a deformed sponge and noodle."""
    from shaping.cell.registration import SurfaceSampler

    rng = np.random.default_rng(0)
    for kind in ("sponge", "foam_noodle"):
        m = objects.make_object_mesh(kind, target_nodes=300)
        q = m.nodes + 0.002 * rng.normal(size=m.nodes.shape)
        v = m.visual_positions(q)
        np.testing.assert_array_equal(v, np.einsum("sk,skj->sj", m.bary_weights, q[m.tets[m.bary_tet]]))
        smp = SurfaceSampler(m, 0.004)
        pts, nrm = smp.points_normals(v)
        tri = v[m.visual_tris]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-15)
        np.testing.assert_array_equal(pts, np.einsum("kj,kji->ki", smp.w, tri[smp.tri_of]))
        np.testing.assert_array_equal(nrm, n[smp.tri_of])
        with pytest.raises(ValueError, match="visual positions"):
            smp.points_normals(v[:-1])
