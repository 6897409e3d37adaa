"""The object catalogue: gmsh builds each object's tet mesh and visual mesh.

Objects live in their own frame O: the long axis (the one joining the two
grippers) is +y, width is x, thickness is z, centred on the origin.

| kind                  | geometry                                   | defaults (m)                       |
|-----------------------|--------------------------------------------|------------------------------------|
| sponge                | box                                        | length 0.30, width 0.10, thick 0.05 |
| thin_convoluted_foam  | slab, egg-crate top face                   | 0.40 x 0.15 x 0.025, wave 0.006/0.05 |
| convoluted_foam       | slab, egg-crate top face                   | 0.40 x 0.20 x 0.06, wave 0.012/0.06  |
| foam_noodle           | cylinder along y                           | radius 0.03, length 0.63            |
| rope                  | cylinder along y                           | radius 0.003, length 0.525          |
| pla_test_piece        | flat dog-bone (ISO 527-2 1A-like), extruded | 0.17 long, 0.02/0.01 wide, 0.004   |
| file                  | a .vtk tet mesh given by path              |                                    |

Resolution: ``target_nodes`` (the paper's 100 / 374 / 579 meshes) or an
``element_size``. A target is met within 5 % by a secant search on gmsh's
characteristic length (node count ~ h^-3). Meshes are cached by all of their
parameters under ``$SHAPING_CACHE_DIR`` (default ``~/.cache/shaping``).

The wavy face of the convoluted foams is an analytic map of a flat slab,
z' = z + a (z - z0)/t sin(2 pi x / lambda) sin(2 pi y / lambda), applied to the
tet nodes and the (finer) visual nodes alike, so both describe the same solid.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import threading
from pathlib import Path

import numpy as np

from shaping.cell.mesh import MeshError, ObjectMesh, read_vtk

CATALOGUE_VERSION = 4

KINDS = (
    "sponge",
    "thin_convoluted_foam",
    "convoluted_foam",
    "foam_noodle",
    "rope",
    "pla_test_piece",
    "file",
)

# Which size parameters each kind takes, and their defaults.
_DEFAULTS: dict[str, dict[str, float]] = {
    "sponge": dict(length=0.30, width=0.10, thickness=0.05),
    "thin_convoluted_foam": dict(
        length=0.40, width=0.15, thickness=0.025, wave_amplitude=0.006, wave_length=0.05
    ),
    "convoluted_foam": dict(
        length=0.40, width=0.20, thickness=0.06, wave_amplitude=0.012, wave_length=0.06
    ),
    "foam_noodle": dict(length=0.63, radius=0.03),
    "rope": dict(length=0.525, radius=0.003),
    "pla_test_piece": dict(length=0.17, width=0.02, neck_width=0.01, neck_length=0.08, thickness=0.004),
    "file": dict(),
}

_DEFAULT_COLORS = {
    "sponge": (0.95, 0.80, 0.20, 1.0),
    "thin_convoluted_foam": (0.90, 0.45, 0.55, 1.0),
    "convoluted_foam": (0.25, 0.45, 0.85, 1.0),
    "foam_noodle": (0.95, 0.50, 0.10, 1.0),
    "rope": (0.80, 0.15, 0.10, 1.0),
    "pla_test_piece": (0.55, 0.30, 0.75, 1.0),
    "file": (0.85, 0.85, 0.85, 1.0),
}

SIZE_KEYS = ("length", "width", "thickness", "radius", "wave_amplitude", "wave_length", "neck_width", "neck_length")


def default_color(kind: str) -> tuple[float, float, float, float]:
    return _DEFAULT_COLORS[kind]


def resolve_size(kind: str, given: dict[str, float | None]) -> dict[str, float]:
    """The kind's size parameters with the user's values applied; a parameter
    that does not apply to the kind, or a non-positive size, is an error."""
    if kind not in KINDS:
        raise ValueError(f"unknown object kind '{kind}'; known kinds: {', '.join(KINDS)}")
    out = dict(_DEFAULTS[kind])
    for key, value in given.items():
        if value is None:
            continue
        if key not in out:
            raise ValueError(
                f"object size parameter '{key}' does not apply to a {kind}; it takes: "
                f"{', '.join(out) or 'no size parameters (the mesh file sets the size)'}"
            )
        if not np.isfinite(value) or value <= 0:
            raise ValueError(f"object {key} must be a positive number of metres, got {value}")
        out[key] = float(value)
    if kind in ("thin_convoluted_foam", "convoluted_foam") and out["wave_amplitude"] >= out["thickness"]:
        raise ValueError("wave_amplitude must be smaller than the foam's thickness")
    if kind == "pla_test_piece" and (
        out["neck_width"] >= out["width"] or out["neck_length"] >= out["length"]
    ):
        raise ValueError("a PLA test piece needs neck_width < width and neck_length < length")
    return out


# gmsh keeps global state; one generation at a time.
_GMSH_LOCK = threading.Lock()


@contextlib.contextmanager
def _gmsh_session():
    import gmsh

    with _GMSH_LOCK:
        gmsh.initialize(interruptible=False)
        try:
            gmsh.option.setNumber("General.Terminal", 0)
            gmsh.option.setNumber("General.Verbosity", 1)
            gmsh.option.setNumber("General.NumThreads", 1)
            gmsh.option.setNumber("Mesh.RandomSeed", 1)
            yield gmsh
        finally:
            gmsh.finalize()


def _build_geometry(gmsh, kind: str, s: dict[str, float]) -> None:
    occ = gmsh.model.occ
    if kind in ("sponge", "thin_convoluted_foam", "convoluted_foam"):
        occ.addBox(-s["width"] / 2, -s["length"] / 2, -s["thickness"] / 2, s["width"], s["length"], s["thickness"])
    elif kind in ("foam_noodle", "rope"):
        occ.addCylinder(0, -s["length"] / 2, 0, 0, s["length"], 0, s["radius"])
    elif kind == "pla_test_piece":
        L, W, w, ln, t = s["length"], s["width"], s["neck_width"], s["neck_length"], s["thickness"]
        # Half outline in the x-y plane (y along the piece), tapered shoulders.
        grip = (L - ln) / 2 * 0.55  # straight grip length at each end
        y0, y1, y2 = L / 2, L / 2 - grip, ln / 2
        outline = [(-W / 2, -y0), (W / 2, -y0), (W / 2, -y1), (w / 2, -y2), (w / 2, y2),
                   (W / 2, y1), (W / 2, y0), (-W / 2, y0), (-W / 2, y1), (-w / 2, y2),
                   (-w / 2, -y2), (-W / 2, -y1)]
        pts = [occ.addPoint(x, y, -t / 2) for x, y in outline]
        lines = [occ.addLine(pts[i], pts[(i + 1) % len(pts)]) for i in range(len(pts))]
        surf = occ.addPlaneSurface([occ.addCurveLoop(lines)])
        occ.extrude([(2, surf)], 0, 0, t)
    else:  # pragma: no cover - guarded by resolve_size
        raise ValueError(kind)
    occ.synchronize()


def _collect(gmsh, dim: int) -> tuple[np.ndarray, np.ndarray]:
    tags, coords, _ = gmsh.model.mesh.getNodes()
    coords = coords.reshape(-1, 3)
    etype = 4 if dim == 3 else 2
    elems = []
    for d_tag in gmsh.model.getEntities(dim):
        types, _, node_tags = gmsh.model.mesh.getElements(dim, d_tag[1])
        for t, nt in zip(types, node_tags):
            if t == etype:
                elems.append(np.asarray(nt, np.int64).reshape(-1, 4 if dim == 3 else 3))
    elems = np.concatenate(elems)
    lookup = np.zeros(int(tags.max()) + 1, np.int64)
    lookup[tags.astype(np.int64)] = np.arange(len(tags))
    elems = lookup[elems]
    used = np.unique(elems)
    remap = -np.ones(len(coords), np.int64)
    remap[used] = np.arange(len(used))
    return coords[used], remap[elems]


def _rod_scale(kind: str, s: dict[str, float], h: float) -> float:
    """Thin rods are meshed in a space stretched across their axis, so the
    cross-section spans a few elements, then mapped back: elements come out
    long along the axis, which is what a coarse DLO model needs (gmsh cannot
    mesh a 3 mm rope with 100 isotropic nodes)."""
    if kind not in ("foam_noodle", "rope"):
        return 1.0
    return max(1.0, h / (1.5 * s["radius"]))


def _mesh_at(kind: str, s: dict[str, float], h: float, visual_h: float | None):
    f = _rod_scale(kind, s, h)
    if f != 1.0:
        s = dict(s, radius=s["radius"] * f)
    with _gmsh_session() as gmsh:
        gmsh.model.add(kind)
        _build_geometry(gmsh, kind, s)
        gmsh.option.setNumber("Mesh.MeshSizeMin", h * 0.5)
        gmsh.option.setNumber("Mesh.MeshSizeMax", h)
        # Rods: at least 8 points around the section, so the polygonal
        # section keeps ~95 % of the circle's area even on coarse meshes.
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 8 if kind in ("foam_noodle", "rope") else 0)
        gmsh.option.setNumber("Mesh.Optimize", 1)
        gmsh.model.mesh.generate(3)
        nodes, tets = _collect(gmsh, 3)
        visual = None
        if visual_h is not None:
            gmsh.model.mesh.clear()
            gmsh.option.setNumber("Mesh.MeshSizeMin", visual_h * 0.5)
            gmsh.option.setNumber("Mesh.MeshSizeMax", visual_h)
            gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 12 if kind in ("foam_noodle", "rope") else 0)
            gmsh.model.mesh.generate(2)
            visual = _collect(gmsh, 2)
    if f != 1.0:
        scale = np.array([1.0 / f, 1.0, 1.0 / f])
        nodes = nodes * scale
        if visual is not None:
            visual = (visual[0] * scale, visual[1])
    return nodes, tets, visual


def _orient_positive(nodes, tets):
    from shaping.cell.mesh import tet_signed_volumes

    vol = tet_signed_volumes(nodes, tets)
    tets = tets.copy()
    neg = vol < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    return tets


def _warp(kind: str, s: dict[str, float], x: np.ndarray) -> np.ndarray:
    if kind not in ("thin_convoluted_foam", "convoluted_foam"):
        return x
    a, lam, t = s["wave_amplitude"], s["wave_length"], s["thickness"]
    z0 = -t / 2
    x = x.copy()
    x[:, 2] += a * (x[:, 2] - z0) / t * np.sin(2 * np.pi * x[:, 0] / lam) * np.sin(2 * np.pi * x[:, 1] / lam)
    return x


def _outward_surface(vertices: np.ndarray, faces: np.ndarray):
    import trimesh

    tm = trimesh.Trimesh(vertices, faces, process=True)
    trimesh.repair.fix_normals(tm)
    if tm.volume < 0:
        tm.invert()
    return np.asarray(tm.vertices, float), np.asarray(tm.faces, np.int64)


def cache_dir() -> Path:
    root = Path(os.environ.get("SHAPING_CACHE_DIR", Path.home() / ".cache" / "shaping"))
    d = root / "meshes"
    d.mkdir(parents=True, exist_ok=True)
    return d


def make_object_mesh(
    kind: str,
    size: dict[str, float | None] | None = None,
    target_nodes: int | None = None,
    element_size: float | None = None,
    visual_refinement: float = 2.0,
    mesh_file: str = "",
    use_cache: bool = True,
) -> ObjectMesh:
    """The object's tet + visual mesh in its own frame (see module docstring).

    Exactly one of ``target_nodes`` and ``element_size`` is given (or
    neither, meaning 374 nodes); ``kind == "file"`` reads ``mesh_file``.
    """
    if kind == "file":
        if not mesh_file:
            raise ValueError("object kind 'file' needs object.mesh_file (a .vtk tet mesh)")
        nodes, tets = read_vtk(Path(mesh_file))
        return ObjectMesh.from_arrays(nodes, tets, kind="file")
    if mesh_file:
        raise ValueError(f"object.mesh_file is only used with kind 'file', not '{kind}'")
    s = resolve_size(kind, size or {})
    if target_nodes is not None and element_size is not None:
        raise ValueError("give either mesh target_nodes or element_size, not both")
    if target_nodes is None and element_size is None:
        target_nodes = 374
    if target_nodes is not None and not (20 <= target_nodes <= 200_000):
        raise ValueError(f"mesh target_nodes must be between 20 and 200000, got {target_nodes}")
    if element_size is not None and not (element_size > 0):
        raise ValueError(f"mesh element_size must be positive, got {element_size}")
    if not visual_refinement >= 1.0:
        raise ValueError(f"visual_refinement must be >= 1, got {visual_refinement}")

    key = json.dumps(
        dict(v=CATALOGUE_VERSION, kind=kind, s=s, n=target_nodes, h=element_size, r=visual_refinement),
        sort_keys=True,
    )
    path = cache_dir() / f"{kind}-{hashlib.sha1(key.encode()).hexdigest()[:16]}.npz"
    if use_cache and path.is_file():
        try:
            cached = ObjectMesh.load_npz(path)
            if _matches(cached, kind, s, target_nodes):
                return cached
            path.unlink(missing_ok=True)  # a valid mesh, but not the one asked for: rebuilt
        except Exception:  # a corrupt cache entry is rebuilt, never trusted
            path.unlink(missing_ok=True)

    if element_size is not None:
        h = element_size
        nodes, tets, _ = _mesh_at(kind, s, h, None)
    else:
        nodes, tets, h = _search_size(kind, s, target_nodes)
    _, _, visual = _mesh_at(kind, s, h, h / visual_refinement)
    vn, vt = _outward_surface(*visual)
    nodes = _warp(kind, s, nodes)
    vn = _warp(kind, s, vn)
    tets = _orient_positive(nodes, tets)
    mesh = ObjectMesh.from_arrays(nodes, tets, vn, vt, kind=kind)
    if use_cache:
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        mesh.save_npz(tmp)
        os.replace(tmp, path)
    return mesh


def scenario_mesh(obj, mesh_cfg) -> ObjectMesh:
    """The catalogue mesh of a scenario's object (`ObjectConfig`) at a
    resolution (`MeshConfig`), in the object's own frame."""
    return make_object_mesh(obj.kind, obj.size(), target_nodes=mesh_cfg.target_nodes,
                            element_size=mesh_cfg.element_size, visual_refinement=mesh_cfg.visual_refinement,
                            mesh_file=obj.mesh_file)


def _matches(mesh: ObjectMesh, kind: str, s: dict[str, float], target_nodes: int | None) -> bool:
    """A cached mesh is what was asked for: its kind, its node count (within
    the 5 % the search meets) and its length along the object's axis (y)."""
    if mesh.kind != kind:
        return False
    if target_nodes is not None and abs(mesh.num_nodes - target_nodes) > 0.06 * target_nodes + 1:
        return False
    length = s.get("length")
    if length:
        lo, hi = mesh.extent()
        if abs((hi[1] - lo[1]) - length) > 0.02 * length:
            return False
    return True


def _search_size(kind: str, s: dict[str, float], target: int):
    """Secant search in log-log space on gmsh's size for a node count within
    5 % of the target (node count ~ h^-3 for solids, ~h^-1 for thin rods)."""
    # Initial guess from the volume and a rough nodes-per-volume constant.
    if kind in ("foam_noodle", "rope"):
        vol = np.pi * s["radius"] ** 2 * s["length"]
    else:
        vol = s["length"] * s.get("width", 0.02) * s["thickness"]
    h = (vol / (target * 0.8)) ** (1 / 3)
    best = None
    lo = hi = None  # lo: a size giving too many nodes, hi: too few
    prev = None
    for _ in range(20):
        try:
            nodes, tets, _ = _mesh_at(kind, s, h, None)
            n = len(nodes)
        except Exception:  # gmsh fails when h is far too coarse for the shape
            nodes = tets = None
            n = 0
        err = abs(n - target) / target
        if nodes is not None and (best is None or err < best[0]):
            best = (err, nodes, tets, h)
        if err <= 0.05:
            break
        if n > target:
            lo = h if lo is None else max(lo, h)
        else:
            hi = h if hi is None else min(hi, h)
        if n > 0 and prev is not None and prev[1] > 0 and abs(np.log(h / prev[0])) > 1e-9:
            slope = np.log(n / prev[1]) / np.log(h / prev[0])
            slope = float(np.clip(slope, -4.0, -0.5)) if np.isfinite(slope) else -3.0
        else:
            slope = -3.0
        prev = (h, n)
        step = h * (target / n) ** (1.0 / slope) if n > 0 else h * 0.7
        if lo is not None and hi is not None and not (lo < step < hi):
            step = float(np.sqrt(lo * hi))  # bisect in log space
        h = float(step)
    if best is None:
        raise MeshError(f"gmsh could not mesh a {kind} near {target} nodes")
    err, nodes, tets, h = best
    if err > 0.10:
        raise MeshError(
            f"could not mesh a {kind} with about {target} nodes (closest: {len(nodes)}); "
            "choose another target_nodes or an element_size"
        )
    return nodes, tets, h


ROD_KINDS = ("foam_noodle", "rope")  # what the camera can model as a rod
BLOCK_KINDS = ("sponge", "thin_convoluted_foam", "convoluted_foam")  # ... as a block


def expected_class(kind: str) -> str | None:
    """The reconstruction class of a catalogue kind; None for kinds it cannot build."""
    if kind in ROD_KINDS:
        return "rod"
    if kind in BLOCK_KINDS:
        return "block"
    return None
