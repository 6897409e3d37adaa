"""The object mesh: a P1 tetrahedral mesh (the FEM model) and a triangle
visual mesh tied to it by a barycentric map.

A mesh is an (n, 3) array of node positions; the topology lives beside it in
one small object, :class:`ObjectMesh`. Pure numpy, no Drake.

Reading and writing: legacy ASCII VTK unstructured grids (cell type 10, the
format Drake's ``Mesh`` loads for deformable bodies) are written here by hand
(a dozen lines; meshio would be a dependency for that alone) and read back
with full validation, so a malformed or inverted file is refused with a
message that names the problem.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from shaping.cell import _kernels


class MeshError(ValueError):
    """A mesh is malformed: bad shapes, indices, degenerate or inverted tets."""


def tet_signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volume of every tetrahedron (positive when right-handed)."""
    p0 = nodes[tets[:, 0]]
    d1 = nodes[tets[:, 1]] - p0
    d2 = nodes[tets[:, 2]] - p0
    d3 = nodes[tets[:, 3]] - p0
    return np.einsum("ij,ij->i", np.cross(d1, d2), d3) / 6.0


def barycentric_coordinates(
    nodes: np.ndarray, tets: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """For each point, the tet that contains it (or, for a point outside the
    mesh, the tet whose barycentric coordinates are least negative) and its
    four barycentric weights, summing to one.

    Points outside (a fine curved visual surface around a coarse tet mesh) get
    extrapolated weights, as SOFA's BarycentricMapping does: the map stays
    affine per tet, so the rest shape is reproduced exactly either way.
    """
    points = np.asarray(points, float)
    p0 = nodes[tets[:, 0]]
    # T maps barycentric (l1, l2, l3) to x - p0; invert all at once.
    T = np.stack(
        [nodes[tets[:, 1]] - p0, nodes[tets[:, 2]] - p0, nodes[tets[:, 3]] - p0], axis=2
    )
    Tinv = np.linalg.inv(T)
    centroids = nodes[tets].mean(axis=1)
    # Candidate tets per point: the nearest few by centroid (a KD-tree keeps
    # this O(n log n) for fine visual meshes).
    from scipy.spatial import cKDTree

    k = min(16, len(tets))
    _, cand = cKDTree(centroids).query(points, k=k)
    cand = np.atleast_2d(cand).reshape(len(points), k)
    rel = points[:, None, :] - p0[cand]  # (s, k, 3)
    lam123 = np.einsum("skij,skj->ski", Tinv[cand], rel)
    lam = np.concatenate([1.0 - lam123.sum(axis=2, keepdims=True), lam123], axis=2)
    worst = lam.min(axis=2)  # (s, k): >= 0 means inside
    best = np.argmax(worst, axis=1)
    rows = np.arange(len(points))
    return cand[rows, best], lam[rows, best]


@dataclasses.dataclass
class ObjectMesh:
    """Tet mesh + visual triangle mesh + barycentric map, in the object frame.

    Attributes:
        nodes: (n, 3) rest positions of the tet nodes [m].
        tets: (m, 4) node indices, positively oriented.
        visual_nodes: (s, 3) rest positions of the visual mesh vertices.
        visual_tris: (t, 3) vertex indices of the visual triangles (outward).
        bary_tet: (s,) the tet each visual vertex is mapped into.
        bary_weights: (s, 4) barycentric weights of each visual vertex.
        kind: catalogue name of the object ("sponge", ...), or "file".
    """

    nodes: np.ndarray
    tets: np.ndarray
    visual_nodes: np.ndarray
    visual_tris: np.ndarray
    bary_tet: np.ndarray
    bary_weights: np.ndarray
    kind: str = "custom"

    def __post_init__(self):
        validate_tet_mesh(self.nodes, self.tets)
        vn = np.asarray(self.visual_nodes, float)
        vt = np.asarray(self.visual_tris)
        if vn.ndim != 2 or vn.shape[1] != 3 or not np.isfinite(vn).all():
            raise MeshError(f"visual nodes must be a finite (s, 3) array, got {vn.shape}")
        if vt.ndim != 2 or vt.shape[1] != 3 or vt.min() < 0 or vt.max() >= len(vn):
            raise MeshError("visual triangles must be (t, 3) indices into the visual nodes")
        if self.bary_weights.shape != (len(vn), 4) or self.bary_tet.shape != (len(vn),):
            raise MeshError("barycentric map does not match the visual mesh")

    @staticmethod
    def from_arrays(nodes, tets, visual_nodes=None, visual_tris=None, kind="custom"):
        """Builds the mesh and its barycentric map. Without a visual mesh the
        boundary of the tet mesh is used."""
        nodes = np.asarray(nodes, float)
        tets = np.asarray(tets, np.int64)
        validate_tet_mesh(nodes, tets)
        if visual_nodes is None:
            tris = boundary_triangles(tets, nodes)
            used = np.unique(tris)
            remap = -np.ones(len(nodes), np.int64)
            remap[used] = np.arange(len(used))
            visual_nodes, visual_tris = nodes[used], remap[tris]
        visual_nodes = np.asarray(visual_nodes, float)
        bt, bw = barycentric_coordinates(nodes, tets, visual_nodes)
        return ObjectMesh(nodes, tets, visual_nodes, np.asarray(visual_tris, np.int64), bt, bw, kind)

    @property
    def num_nodes(self) -> int:
        return len(self.nodes)

    @property
    def num_tets(self) -> int:
        return len(self.tets)

    def visual_positions(self, node_positions: np.ndarray) -> np.ndarray:
        """Visual vertices for deformed tet nodes (n, 3), through the map."""
        q = np.asarray(node_positions, float)
        if q.shape != self.nodes.shape:
            raise MeshError(f"expected node positions of shape {self.nodes.shape}, got {q.shape}")
        out = np.empty((len(self.bary_tet), 3))
        _kernels.embedded_positions(np.ascontiguousarray(self.bary_weights, float),
                                    np.ascontiguousarray(self.tets[self.bary_tet], np.int64),
                                    np.ascontiguousarray(q), out)
        return out

    def visual_values(self, node_values: np.ndarray) -> np.ndarray:
        """A scalar field on the tet nodes (n,) carried to the visual vertices."""
        v = np.asarray(node_values, float)
        if v.shape != (self.num_nodes,):
            raise MeshError(f"expected {self.num_nodes} node values, got shape {v.shape}")
        return np.einsum("sk,sk->s", self.bary_weights, v[self.tets[self.bary_tet]])

    def volumes(self, node_positions: np.ndarray | None = None) -> np.ndarray:
        q = self.nodes if node_positions is None else node_positions
        return tet_signed_volumes(q, self.tets)

    def transformed(self, R: np.ndarray, p: np.ndarray) -> "ObjectMesh":
        """This mesh with rest positions x -> R x + p (a rigid placement)."""
        R = np.asarray(R, float)
        p = np.asarray(p, float)
        return dataclasses.replace(
            self, nodes=self.nodes @ R.T + p, visual_nodes=self.visual_nodes @ R.T + p
        )

    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        return self.nodes.min(axis=0), self.nodes.max(axis=0)

    def save_npz(self, path: Path) -> None:
        np.savez_compressed(
            path,
            nodes=self.nodes,
            tets=self.tets,
            visual_nodes=self.visual_nodes,
            visual_tris=self.visual_tris,
            bary_tet=self.bary_tet,
            bary_weights=self.bary_weights,
            kind=np.array(self.kind),
        )

    @staticmethod
    def load_npz(path: Path) -> "ObjectMesh":
        with np.load(path) as d:
            return ObjectMesh(
                d["nodes"], d["tets"], d["visual_nodes"], d["visual_tris"],
                d["bary_tet"], d["bary_weights"], str(d["kind"]),
            )


def validate_tet_mesh(nodes: np.ndarray, tets: np.ndarray, source: str = "mesh") -> None:
    """Raises MeshError naming the first problem found."""
    nodes = np.asarray(nodes)
    tets = np.asarray(tets)
    if nodes.ndim != 2 or nodes.shape[1] != 3:
        raise MeshError(f"{source}: nodes must be an (n, 3) array, got shape {nodes.shape}")
    if len(nodes) < 4:
        raise MeshError(f"{source}: a tet mesh needs at least 4 nodes, got {len(nodes)}")
    if not np.isfinite(nodes).all():
        bad = int(np.argwhere(~np.isfinite(nodes).all(axis=1))[0, 0])
        raise MeshError(f"{source}: node {bad} has a non-finite coordinate")
    if tets.ndim != 2 or tets.shape[1] != 4 or len(tets) == 0:
        raise MeshError(f"{source}: tets must be a non-empty (m, 4) array, got shape {tets.shape}")
    if not np.issubdtype(tets.dtype, np.integer):
        raise MeshError(f"{source}: tet indices must be integers, got {tets.dtype}")
    if tets.min() < 0 or tets.max() >= len(nodes):
        bad = int(np.argwhere((tets < 0).any(axis=1) | (tets >= len(nodes)).any(axis=1))[0, 0])
        raise MeshError(
            f"{source}: tet {bad} references node {tets[bad].tolist()} outside 0..{len(nodes) - 1}"
        )
    s = np.sort(tets, axis=1)
    rep = (s[:, 1:] == s[:, :-1]).any(axis=1)
    if rep.any():
        bad = int(np.argmax(rep))
        raise MeshError(f"{source}: tet {bad} repeats a node {tets[bad].tolist()}")
    vol = tet_signed_volumes(nodes.astype(float), tets)
    scale = np.ptp(nodes, axis=0).max() if len(nodes) else 1.0
    tiny = 1e-12 * scale**3
    if (np.abs(vol) <= tiny).any():
        bad = int(np.argmax(np.abs(vol) <= tiny))
        raise MeshError(f"{source}: tet {bad} is degenerate (volume {vol[bad]:.3e} m^3)")
    if (vol < 0).any():
        bad = np.flatnonzero(vol < 0)
        raise MeshError(
            f"{source}: {len(bad)} inverted tet(s) (negative volume), first is tet {int(bad[0])}"
        )


def boundary_triangles(tets: np.ndarray, nodes: np.ndarray | None = None) -> np.ndarray:
    """Faces that belong to exactly one tet, oriented outward."""
    faces = np.concatenate(
        [tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]]
    )
    key = np.sort(faces, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inv.ravel()] == 1]


def write_vtk(path: Path, nodes: np.ndarray, tets: np.ndarray) -> None:
    """Legacy ASCII VTK unstructured grid of tets (the file Drake loads)."""
    path = Path(path)
    lines = ["# vtk DataFile Version 3.0", "shaping tet mesh", "ASCII", "DATASET UNSTRUCTURED_GRID"]
    lines.append(f"POINTS {len(nodes)} double")
    lines += [f"{x:.17g} {y:.17g} {z:.17g}" for x, y, z in nodes]
    lines.append(f"CELLS {len(tets)} {5 * len(tets)}")
    lines += [f"4 {a} {b} {c} {d}" for a, b, c, d in tets]
    lines.append(f"CELL_TYPES {len(tets)}")
    lines += ["10"] * len(tets)
    path.write_text("\n".join(lines) + "\n")


def write_obj(path: Path, vertices: np.ndarray, triangles: np.ndarray) -> None:
    """A triangle surface as a Wavefront OBJ with one normal per face (flat
    shading: averaged vertex normals would round a box's edges in the
    render): the embedded render mesh Drake drives with a deformable body."""
    v = np.asarray(vertices, float)
    t = np.asarray(triangles, np.int64)
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    lines = ["# shaping visual surface"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
    lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in fn]
    lines += [f"f {a}//{k} {b}//{k} {c}//{k}" for k, (a, b, c) in enumerate(t + 1, start=1)]
    Path(path).write_text("\n".join(lines) + "\n")


def read_vtk(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Reads a legacy ASCII VTK tet mesh and validates it."""
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: no such mesh file")
    tokens = path.read_text(errors="replace").split()
    try:
        if "UNSTRUCTURED_GRID" not in tokens:
            raise MeshError(f"{path}: not a VTK unstructured grid (DATASET UNSTRUCTURED_GRID missing)")
        i = tokens.index("POINTS")
        n = int(tokens[i + 1])
        coords = np.array(tokens[i + 3 : i + 3 + 3 * n], float)
        if coords.size != 3 * n:
            raise MeshError(f"{path}: POINTS says {n} points but the file ends early")
        nodes = coords.reshape(n, 3)
        j = tokens.index("CELLS")
        m, total = int(tokens[j + 1]), int(tokens[j + 2])
        raw = np.array(tokens[j + 3 : j + 3 + total], np.int64)
        if raw.size != total:
            raise MeshError(f"{path}: CELLS says {total} integers but the file ends early")
        if total != 5 * m or (raw.reshape(m, 5)[:, 0] != 4).any():
            raise MeshError(f"{path}: every cell must be a tetrahedron (4 nodes)")
        tets = raw.reshape(m, 5)[:, 1:]
        if "CELL_TYPES" in tokens:
            k = tokens.index("CELL_TYPES")
            types = np.array(tokens[k + 2 : k + 2 + m], np.int64)
            if types.size != m or (types != 10).any():
                raise MeshError(f"{path}: every CELL_TYPE must be 10 (VTK_TETRA)")
    except (ValueError, IndexError) as e:
        if isinstance(e, MeshError):
            raise
        raise MeshError(f"{path}: malformed VTK file ({e})") from e
    validate_tet_mesh(nodes, tets, source=str(path))
    return nodes, tets
