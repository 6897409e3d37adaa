"""The object's model from one RGB-D frame of the held object (paper:
Simulations for DLO Mesh Reconstruction, eq. 13-14, Figs. 10-14, Table 1;
blocks beyond the paper).

What it reads is what a real cell has: one colour and depth frame, the
camera's intrinsics and pose, both grippers' grasp frames from the measured
joints (forward kinematics) and how deep the object sits in the jaws
(`grasp.depth`).

**Rods** (foam noodle, rope; eq. 13-14):

1. the object's pixels: the grippers' green, then the object's hue found
   near the line between the grippers (`shaping.controller.perception`), over the whole
   image (a bent rod leaves the grippers' hull), largest connected
   component; touching the image border is an error (the object is cut);
2. its skeleton (OpenCV's thinning) and the longest path through it (the
   tree's diameter, so spurs at the ends are dropped), ordered from the left
   gripper to the right;
3. the radius from the silhouette: the object's pixels, and those whose depth
   is at the rod's depth (so the darker shading at a rod's rim does not eat
   its edge), within a corridor of the centreline, area over central length,
   each pixel scaled to metres with the depth of the rod's *axis* (the
   surface depth plus the radius) and the focal length. This is the
   inscribed-circle rule of eq. 14 averaged over the whole central length:
   a 3 mm rope is 5 px wide at 0.8 m, where one circle's half-pixel steps
   are a 20 % error;
4. the centreline in 3D: each skeleton pixel back-projected at the median
   depth of the object's pixels around it and moved back along its ray by
   the radius (onto the axis), then a smoothing B-spline (scipy) through
   them, weighted by the depth noise model, with the held parts (straight
   along each gripper's approach axis, from the object's end through the
   grasp point to the jaws' face) as its first and last points;
5. the length: the spline's arc length, eq. 13;
6. the mesh: the catalogue's gmsh cylinder of that radius and length, and
   the paper's alignment to the observed centreline through the FEM: k_s
   rigid particles along the axis each carry the nodes of their slice to the
   spline's point and tangent there (frames transported along the curve
   from the left gripper's), the controller's corotated FEM deforms the rest
   (`align_rod`).

**Blocks** (sponge, foams): the cloud between the grippers in the object
frame the grippers define (long axis through both grasp points, the other
two axes from the jaws); Open3D's oriented bounding box of its middle part
is reported, and the box's visible faces are fitted: the points are sorted
to faces by their normals, each face's offset is its points' median. A face
pair seen on both sides gives the dimension; one face gives twice its
distance from the axis (the jaws centre the section). The length is the
grasp points' distance plus the held parts.

**Which one**: the cross-section of the middle cloud is fitted with a
circle and with a rectangle (sides along the jaws' axes, at the cloud's
robust extremes; each point's distance to the nearest side; a minimum-area
rectangle is ambiguous on the L-shaped section a camera sees); the smaller residual wins, a section thinner than
`min_section_px` pixels is a rod (the cloud cannot tell), and a silhouette
whose width varies along the object more than `max_width_variation` (a
dog-bone, a bag) or that fits neither is refused with the reason.

Why one module of about 700 lines: the rod and block pipelines share the
segmentation, the grippers' frame, the section fits that choose between
them and the refusals, and are read and tested as one measurement
(`tests/test_reconstruction.py`, `benchmarks/reconstruction.py`); the
pieces that stand alone (perception, the FEM, the catalogue's meshes) are
already elsewhere.
"""

from __future__ import annotations

import dataclasses
import time

import cv2
import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.sensors import CameraInfo

from shaping.cell.grasp import R_OG
from shaping.cell.poses import SIDES
from shaping.controller.perception import (
    PerceptionParams,
    between_grippers,
    dominant_hue,
    gripper_mask,
    hsv_of,
    near_gripper_line,
    object_mask,
)



class ReconstructionError(ValueError):
    """The frame does not give the object's model: nothing of the object's
    colour, the object cut by the image border, or neither a rod nor a block."""


@dataclasses.dataclass(frozen=True)
class ReconstructionParams:
    depth_noise_at_1m: float = 0.0026  # the camera's depth noise model, std = this * z^2 [m]
    min_pixels: int = 150  # fewer object pixels: no object
    min_near_pixels: int = 30  # the object's pixels near the jaws (or the grippers' line)
    near_jaws: float = 0.12  # "near the jaws": within this of a grasp point [m]
    border_px: int = 1  # object pixels this close to the image border: cut by it
    central_fraction: float = 0.7  # the centreline's middle part that the radius is measured on
    min_section_px: float = 14.0  # sections narrower than this (pixels) are rods: the cloud cannot tell
    max_width_variation: float = 0.15  # the silhouette's width along the object: std / mean above it is refused
    max_section_residual: float = 0.12  # the better section fit's RMS over the section size above it: refused
    particle_spacing: float = 0.08  # k_s: one rigid particle per this much rod length [m] (at least 3)
    depth_edge: float = 0.08  # a depth step over this between neighbouring pixels separates surfaces [m]
    # (a foam's egg-crate hides its troughs behind its crests by a few centimetres: not an edge)
    depth_window_px: int = 2  # the depth of a centreline pixel: median over this half-window


@dataclasses.dataclass
class Reconstruction:
    """What the camera says of the object. Sizes in metres; `X_WO` is the
    object frame at rest between the grippers (long axis +y from the right
    gripper to the left, as in the catalogue); `centreline_W` the rod's
    axis from its left end to its right end (rods only)."""

    kind: str  # "rod" or "block"
    length: float
    radius: float | None = None
    width: float | None = None
    thickness: float | None = None
    X_WO: RigidTransform = dataclasses.field(default_factory=RigidTransform)
    centreline_W: np.ndarray | None = None
    obb_extent: np.ndarray | None = None  # Open3D's oriented box of the middle cloud (blocks)
    section_residual: dict = dataclasses.field(default_factory=dict)  # circle / rectangle RMS over section size
    width_variation: float = 0.0
    radius_distance_transform: float | None = None  # eq. 14's inscribed circle, for comparison (rods)
    seconds: float = 0.0

    def size(self) -> dict:
        """Catalogue size parameters (shaping.cell.objects)."""
        if self.kind == "rod":
            return {"radius": self.radius, "length": self.length}
        return {"length": self.length, "width": self.width, "thickness": self.thickness}

    def report(self) -> dict:
        out = {"kind": self.kind, "length_m": self.length, "seconds": self.seconds,
               "width_variation": self.width_variation, "section_residual": self.section_residual}
        if self.kind == "rod":
            out["radius_m"] = self.radius
        else:
            out["size_m"] = [self.width, self.length, self.thickness]  # x, y, z of the object frame
        return out


# ---------------------------------------------------------------- pixels


def near_jaws(depth: np.ndarray, info: CameraInfo, X_WC: RigidTransform, X_WG: dict, radius: float) -> np.ndarray:
    """Pixels whose 3-D point lies within `radius` of either grasp point:
    the object leaves both jaws, however it bends between them."""
    valid = np.isfinite(depth) & (depth > 0)
    v, u = np.nonzero(valid)
    p_W = (_rays(np.column_stack([u, v]).astype(float), info) * depth[v, u, None]) @ X_WC.rotation().matrix().T \
        + X_WC.translation()
    close = np.zeros(len(u), bool)
    for s in SIDES:
        close |= np.linalg.norm(p_W - X_WG[s].translation(), axis=1) < radius
    out = np.zeros(depth.shape, bool)
    out[v[close], u[close]] = True
    return out


def object_pixels(rgb: np.ndarray, depth: np.ndarray, info: CameraInfo, p: PerceptionParams = PerceptionParams(),
                  r: ReconstructionParams = ReconstructionParams(), X_WC: RigidTransform | None = None,
                  X_WG: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The object's pixels (the largest connected component of its colour,
    anywhere in the image) and the grippers' pixels (dilated)."""
    if depth.shape != rgb.shape[:2]:
        raise ReconstructionError(f"colour {rgb.shape[:2]} and depth {depth.shape} images differ in size")
    hsv = hsv_of(rgb)
    grip = gripper_mask(hsv, p)
    if grip.sum() < 20:
        raise ReconstructionError("no gripper in view: the camera must see both grippers holding the object")
    region = between_grippers(grip, depth, p)
    if X_WG is not None and X_WC is not None:  # the grasp frames are known: the object is what leaves the jaws
        near_line = near_jaws(depth, info, X_WC, X_WG, r.near_jaws) & ~grip
    else:
        near_line = near_gripper_line(grip, depth, region, info, p)
    try:
        hue = dominant_hue(hsv, region, p, near=near_line)
    except ValueError as e:
        raise ReconstructionError(f"no object pixels between the grippers ({e})") from None
    if p.gripper_hue[0] <= hue.center <= p.gripper_hue[1]:
        # the grippers' own shadowed faces: nothing else of a colour is held between them
        raise ReconstructionError("no object pixels between the grippers: the only colour there is the "
                                  "grippers' green (is the object grey, or out of view?)")
    valid = np.isfinite(depth) & (depth > 0)
    mask = object_mask(hsv, np.ones(depth.shape, bool), hue, p) & (hsv[:, :, 2] >= p.gripper_min_value)
    k = 2 * p.gripper_dilation_px + 1
    grown = cv2.dilate(grip.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    # cut the colour mask along depth edges, so that a surface of a similar hue behind or beside the
    # object (a brown table under an orange noodle) is a separate component
    ker = np.ones((3, 3), np.uint8)
    lo = cv2.erode(np.where(valid, depth, 1e3).astype(np.float32), ker)
    hi = cv2.dilate(np.where(valid, depth, 0).astype(np.float32), ker)
    # a pixel much deeper than a neighbour is background behind an edge (the nearer side is kept, so a
    # rope a few pixels wide survives); a pixel without depth next to an edge could bridge the two: dropped
    edge = (valid & (depth - lo > r.depth_edge)) | (~valid & (hi - lo > r.depth_edge))
    mask &= ~grown & ~edge
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=4)
    if n < 2 or stats[1:, cv2.CC_STAT_AREA].max() < r.min_pixels:
        raise ReconstructionError(
            f"no object pixels: the largest patch of the object's colour has "
            f"{0 if n < 2 else int(stats[1:, cv2.CC_STAT_AREA].max())} pixels (at least {r.min_pixels} needed)")
    # the object is the patch held between the grippers: most pixels near the grippers' line, else the largest
    if near_line is None:
        raise ReconstructionError("the camera must see both grippers holding the object (fewer than two "
                                  "gripper blobs in view)")
    score = np.bincount(labels[near_line], minlength=n).astype(float)
    score[0] = -1
    big = int(np.argmax(score))
    if score[big] < r.min_near_pixels:
        raise ReconstructionError(f"no object pixels between the grippers: {int(max(score[big], 0))} pixels of one "
                                  f"colour lie along the line between them (at least {r.min_near_pixels} needed)")
    if stats[big, cv2.CC_STAT_AREA] < r.min_pixels:
        raise ReconstructionError(f"no object pixels: the patch between the grippers has "
                                  f"{int(stats[big, cv2.CC_STAT_AREA])} pixels (at least {r.min_pixels} needed)")
    # the largest contour, filled (paper Fig. 10b): shading a colour test misses inside it is the object
    contours, _ = cv2.findContours((labels == big).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros(mask.shape, np.uint8)
    cv2.drawContours(filled, [max(contours, key=cv2.contourArea)], -1, 1, thickness=cv2.FILLED)
    mask = (filled > 0) & ~grown
    b = r.border_px
    h, w = mask.shape
    if mask[:b].any() or mask[h - b:].any() or mask[:, :b].any() or mask[:, w - b:].any():
        raise ReconstructionError("the object is cut by the image border: the whole object must be in view "
                                  "(move the camera back or the object into the image)")
    return mask, grown


# ---------------------------------------------------------------- skeleton


def skeleton_path(mask: np.ndarray) -> np.ndarray:
    """The longest path (pixels (k, 2) as (u, v), in order) through the
    mask's skeleton: OpenCV's thinning, then the skeleton graph's diameter
    by two Dijkstra sweeps (scipy), so side branches are dropped."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    skel = cv2.ximgproc.thinning(mask.astype(np.uint8) * 255) > 0
    vs, us = np.nonzero(skel)
    if len(us) < 3:
        raise ReconstructionError("the object's skeleton has fewer than 3 pixels: the object is too small in view")
    index = -np.ones(skel.shape, np.int64)
    index[vs, us] = np.arange(len(us))
    rows, cols, wts = [], [], []
    h, w = skel.shape
    for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):
        v2, u2 = vs + dv, us + du
        ok = (v2 >= 0) & (v2 < h) & (u2 >= 0) & (u2 < w)
        j = np.full(len(us), -1)
        j[ok] = index[v2[ok], u2[ok]]
        hit = j >= 0
        rows.append(np.flatnonzero(hit))
        cols.append(j[hit])
        wts.append(np.full(hit.sum(), np.hypot(dv, du)))
    rows, cols, wts = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
    g = coo_matrix((wts, (rows, cols)), shape=(len(us), len(us))).tocsr()
    d0 = dijkstra(g, directed=False, indices=0)
    a = int(np.argmax(np.where(np.isfinite(d0), d0, -1)))
    da, pred = dijkstra(g, directed=False, indices=a, return_predecessors=True)
    b = int(np.argmax(np.where(np.isfinite(da), da, -1)))
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    path = np.array(path[::-1])
    return np.column_stack([us[path], vs[path]]).astype(float)


def _smooth_curve(points: np.ndarray, sigma: np.ndarray | float, num: int = 400, ends: int = 0):
    """A smoothing cubic B-spline (scipy splprep) through ordered points,
    weighted 1/sigma, sampled at `num` points; returns (samples, arc length)."""
    from scipy.interpolate import splev, splprep

    pts = np.asarray(points, float)
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9]
    pts = pts[keep]
    sig = np.broadcast_to(np.asarray(sigma, float), (len(keep),))[keep]
    if len(pts) < 4:
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
        return pts, float(seg)
    u = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    u /= u[-1]
    tck, _ = splprep(pts.T, u=u, w=1.0 / sig, s=float(len(pts)), k=3)
    x = np.column_stack(splev(np.linspace(0, 1, num), tck))
    return x, float(np.linalg.norm(np.diff(x, axis=0), axis=1).sum())


def _rays(uv: np.ndarray, info: CameraInfo) -> np.ndarray:
    """Unit-depth rays (k, 3) through pixels (camera frame, z forward)."""
    return np.column_stack([(uv[:, 0] - info.center_x()) / info.focal_x(),
                            (uv[:, 1] - info.center_y()) / info.focal_y(), np.ones(len(uv))])


def _median_depth(depth: np.ndarray, mask: np.ndarray, uv: np.ndarray, half: int) -> np.ndarray:
    """Median valid depth of the mask's pixels in a window around each pixel; NaN where none."""
    from numpy.lib.stride_tricks import sliding_window_view

    d = np.where(mask & np.isfinite(depth) & (depth > 0), depth, np.nan).astype(float)
    pad = np.pad(d, half, constant_values=np.nan)
    win = sliding_window_view(pad, (2 * half + 1, 2 * half + 1))
    u = np.clip(np.round(uv[:, 0]).astype(int), 0, d.shape[1] - 1)
    v = np.clip(np.round(uv[:, 1]).astype(int), 0, d.shape[0] - 1)
    w = win[v, u].reshape(len(uv), -1)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmedian(w, axis=1)


def _grasp_points(X_WG: dict, depth: float):
    """Each side's (object end, grasp point, jaw face) in the world, the
    object's axis running along the gripper's approach axis z_G."""
    out = {}
    for s in SIDES:
        p, z = X_WG[s].translation(), X_WG[s].rotation().matrix()[:, 2]
        out[s] = np.array([p - 0.5 * depth * z, p, p + 0.5 * depth * z])
    return out


def object_frame(X_WG: dict) -> RigidTransform:
    """The object frame at rest between the grippers: origin halfway between
    the grasp points, orientation the left gripper's, through the grasp
    frames' fixed rotation in the object frame (shaping.grasp.R_OG), with
    y turned onto the line between the grasp points."""
    R = X_WG["left"].rotation() @ R_OG["left"].inverse()
    pl, pr = X_WG["left"].translation(), X_WG["right"].translation()
    y = pl - pr
    if np.linalg.norm(y) < 1e-6:
        raise ReconstructionError("both grasp frames are at the same point")
    y /= np.linalg.norm(y)
    Rm = R.matrix()
    x = Rm[:, 0] - (Rm[:, 0] @ y) * y
    x /= np.linalg.norm(x)
    return RigidTransform(RotationMatrix(np.column_stack([x, y, np.cross(x, y)])), 0.5 * (pl + pr))


# ---------------------------------------------------------------- rods


def rod_radius(mask: np.ndarray, depth: np.ndarray, path_uv: np.ndarray, surface_depth: np.ndarray,
               info: CameraInfo, r: ReconstructionParams,
               grippers: np.ndarray | None = None) -> tuple[float, float, float]:
    """Radius [m] from the silhouette's area over the centreline's central
    length (module doc, step 3), the width's variation along it (std over
    mean of the local widths), and the inscribed circle's radius (the
    distance transform's median on the central centreline, eq. 14), which
    is kept for comparison only. `grippers`: their pixels; the central
    part is then also kept a width clear of them (`central_span`)."""
    h, w = mask.shape
    pts = np.round(path_uv).astype(np.int32)
    seeds = np.ones((h, w), np.uint8)
    seeds[pts[:, 1], pts[:, 0]] = 0
    dist, labels = cv2.distanceTransformWithLabels(seeds, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    # label -> index of the path pixel (labels number the zero pixels in scan order)
    zv, zu = np.nonzero(seeds == 0)
    lab_to_pix = np.zeros(len(zu) + 1, np.int64)
    lab_to_pix[1:] = zv * w + zu
    path_of_flat = -np.ones(h * w, np.int64)
    path_of_flat[pts[:, 1] * w + pts[:, 0]] = np.arange(len(pts))
    nearest = path_of_flat[lab_to_pix[labels]]  # path index of each pixel's nearest centreline pixel

    z = np.where(np.isfinite(surface_depth), surface_depth, np.nanmedian(surface_depth))
    width_px = float(mask.sum()) / max(len(pts), 1)
    corridor = dist <= 1.5 * width_px + 3
    valid = np.isfinite(depth) & (depth > 0)
    zn = z[np.clip(nearest, 0, len(z) - 1)]
    at_depth = valid & (np.abs(depth - zn) < np.maximum(3 * 0.5 * width_px * zn / info.focal_x(), 0.01))
    sil = corridor & (mask | at_depth)
    n = len(pts)
    # the radius where the rod is clear of the jaws; its width's variation over the whole middle part (a
    # dog-bone's wide ends sit near the jaws)
    i0, i1 = central_span(pts, width_px, r, grippers)
    v0, v1 = central_span(pts, width_px, r)
    if i1 - i0 < 3:
        raise ReconstructionError("the object's centreline is too short in view to measure its radius")
    # the central length on a smoothed 2-D curve (a pixel staircase overstates it)
    seg = path_uv[i0:i1 + 1]
    curve, _ = _smooth_curve(seg, 0.5, num=max(50, 2 * len(seg)))
    rad = 0.0
    for _ in range(3):  # the axis lies a radius behind the surface
        scale = (z + rad) / info.focal_x()  # metres per pixel at each centreline pixel
        sel = sil & (nearest >= i0) & (nearest < i1)
        area = float(np.sum(scale[nearest[sel]] * (z + rad)[nearest[sel]] / info.focal_y()))
        # central length in metres, each step scaled at its own depth
        cidx = np.clip(np.round(np.linspace(i0, i1, len(curve))).astype(int), 0, n - 1)
        steps = np.linalg.norm(np.diff(curve, axis=0), axis=1)
        length = float(np.sum(steps * scale[cidx[:-1]]))
        rad = 0.5 * area / max(length, 1e-9)
    # the width's variation along the object (metres: perspective does not count), bins of about two widths
    nb = max(3, min(12, int((v1 - v0) / max(2 * width_px, 1))))
    edges = np.linspace(v0, v1, nb + 1).astype(int)
    px_area = scale * (z + rad) / info.focal_y()  # a pixel's area at each centreline pixel's axis depth
    widths = []
    for a, b in zip(edges[:-1], edges[1:]):
        in_bin = sil & (nearest >= a) & (nearest < b)
        steps = np.linalg.norm(np.diff(path_uv[a:b + 1], axis=0), axis=1) * scale[a:b]
        if steps.sum() > 0:
            widths.append(px_area[nearest[in_bin]].sum() / steps.sum())
    widths = np.asarray(widths)
    variation = float(widths.std() / max(widths.mean(), 1e-12)) if len(widths) >= 3 else 0.0
    # for comparison only (benchmarks/reconstruction.py): the inscribed circle of eq. 14 along the centreline,
    # the distance transform's median over the central pixels, in metres at the axis depth
    dt = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    c_idx = np.arange(i0, i1)
    r_dt = float(np.median(dt[pts[c_idx, 1], pts[c_idx, 0]] * scale[c_idx]))
    return float(rad), variation, r_dt


def central_span(pts: np.ndarray, width_px: float, r: ReconstructionParams,
                 grippers: np.ndarray | None = None) -> tuple[int, int]:
    """The centreline's part [i0, i1) that the radius is measured on: its
    middle `central_fraction`, at least 1.5 widths from each end (the
    skeleton forks into the corners there), and, where the grippers'
    pixels are given, the longest run of it at least a width clear of
    them. Where a jaw hides part of the rod's section the silhouette
    narrows and the skeleton steps; on a short thick rod (20 mm by 0.3 m)
    the middle 70 % reached into that and measured the radius 6-9 % over,
    1 % once clear of the jaws."""
    n = len(pts)
    trim = max(int(n * (1 - r.central_fraction) / 2), int(1.5 * width_px))
    i0, i1 = trim, n - trim
    if grippers is None or not grippers.any() or i1 - i0 < 3:
        return i0, i1
    away = cv2.distanceTransform((~grippers).astype(np.uint8), cv2.DIST_L2, 5)
    clear = np.zeros(n, bool)
    clear[i0:i1] = away[pts[i0:i1, 1], pts[i0:i1, 0]] > width_px + 2.0
    if not clear.any():
        return i0, i0  # no part of it is clear of the jaws: too short to measure
    # the longest run of clear centreline pixels
    edges = np.flatnonzero(np.diff(np.r_[0, clear.astype(np.int8), 0]))
    starts, stops = edges[0::2], edges[1::2]
    k = int(np.argmax(stops - starts))
    return int(starts[k]), int(stops[k])


def rod_centreline(path_uv: np.ndarray, surface_depth: np.ndarray, radius: float, info: CameraInfo,
                   X_WC: RigidTransform, X_WG: dict, grasp_depth: float, r: ReconstructionParams,
                   trim_px: float, gripper_px: np.ndarray | None = None) -> np.ndarray:
    """The rod's axis in the world, from its left end to its right (module
    doc, step 4). Centreline pixels within a diameter of the grippers'
    pixels are not used: a finger hiding part of the section there pulls
    the skeleton off the axis."""
    ok = np.isfinite(surface_depth)
    if gripper_px is not None and gripper_px.any():
        dist = cv2.distanceTransform((~gripper_px).astype(np.uint8), cv2.DIST_L2, 5)
        u = np.clip(np.round(path_uv[:, 0]).astype(int), 0, dist.shape[1] - 1)
        v = np.clip(np.round(path_uv[:, 1]).astype(int), 0, dist.shape[0] - 1)
        ok &= dist[v, u] > 2.0 * trim_px / 1.5
    # the path's ends turn into the corners of the silhouette: trim about a radius
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path_uv, axis=0), axis=1))]
    ok &= (arc > trim_px) & (arc < arc[-1] - trim_px)
    if ok.sum() < 4:
        raise ReconstructionError("too few centreline pixels with a depth: the object's depth is missing")
    rays = _rays(path_uv[ok], info)
    p_C = rays * surface_depth[ok, None]
    p_C = p_C * (1.0 + radius / np.linalg.norm(p_C, axis=1))[:, None]  # onto the axis
    p_W = p_C @ X_WC.rotation().matrix().T + X_WC.translation()
    ends = _grasp_points(X_WG, grasp_depth)
    if np.linalg.norm(p_W[0] - ends["left"][1]) > np.linalg.norm(p_W[-1] - ends["left"][1]):
        p_W = p_W[::-1]
        z = surface_depth[ok][::-1]
    else:
        z = surface_depth[ok]
    # noise of a centreline point: the depth noise over the window's pixels, and half a pixel across
    k = (2 * r.depth_window_px + 1) ** 2 / 2.0
    sig = np.sqrt((r.depth_noise_at_1m * z ** 2) ** 2 / k + (0.5 * z / info.focal_x()) ** 2)
    sig = np.maximum(sig, 2e-4)
    # drop observed points inside or behind the jaws (a gripper's own shadow in the mask)
    for s in SIDES:
        zg = X_WG[s].rotation().matrix()[:, 2]
        face = ends[s][2]
        keep = (p_W - face) @ zg > 0
        p_W, sig = p_W[keep], sig[keep]
    if len(p_W) < 4:
        raise ReconstructionError("the object is not seen between the grippers")
    held = lambda s: ends[s] if s == "left" else ends[s][::-1]  # noqa: E731
    pts = np.vstack([held("left"), p_W, held("right")])
    tight = np.full(3, 1e-4)  # the held parts are known from the kinematics
    curve, _ = _smooth_curve(pts, np.r_[tight, sig, tight], num=600)
    return curve


def reconstruct(rgb: np.ndarray, depth: np.ndarray, info: CameraInfo, X_WC: RigidTransform, X_WG: dict,
                grasp_depth: float, expect: str | None = None, wave: tuple | None = None,
                params: ReconstructionParams = ReconstructionParams(),
                perception: PerceptionParams = PerceptionParams()) -> Reconstruction:
    """The object's kind and size from one frame (module doc). `expect`
    ("rod", "block" or None) is what the scenario says the object is; the
    camera contradicting it is an error. `wave` is the (amplitude,
    wavelength) of a block's egg-crate top face (the catalogue kind's; None
    for a flat one)."""
    t0 = time.perf_counter()
    rgb = np.ascontiguousarray(rgb[:, :, :3])
    depth = np.asarray(depth, np.float32)
    if not np.isfinite(grasp_depth) or grasp_depth < 0:
        raise ReconstructionError(f"grasp depth must be a non-negative number of metres, got {grasp_depth}")
    mask, grippers = object_pixels(rgb, depth, info, perception, params, X_WC, X_WG)
    path = skeleton_path(mask)
    z = _median_depth(depth, mask, path, params.depth_window_px)
    if np.isfinite(z).sum() < 3:
        raise ReconstructionError("the object's pixels have no depth")
    width_px = float(mask.sum()) / max(len(path), 1)  # the silhouette's mean width
    X_WO = object_frame(X_WG)
    section = _section_fits(mask, depth, info, X_WC, X_WO, path, z)
    if width_px < params.min_section_px or section is None:
        kind = "rod"  # too thin for the cloud to tell a circle from a rectangle
    else:
        kind = "rod" if section["circle"] <= section["rectangle"] else "block"
        best = min(section["circle"], section["rectangle"])
        if best > params.max_section_residual:
            raise ReconstructionError(
                f"the object's cross-section fits neither a circle ({section['circle']:.2f}) nor a rectangle "
                f"({section['rectangle']:.2f}) (RMS over the section's size, at most "
                f"{params.max_section_residual}): it is neither a rod nor a block")
    if expect is not None and expect != kind:
        raise ReconstructionError(f"the scenario's object is a {expect}, but the camera sees a {kind} "
                                  f"(section fits {section}); check object.kind")
    if kind == "rod":
        radius, variation, r_dt = rod_radius(mask, depth, path, z, info, params, grippers)
        _check_variation(variation, params)
        trim = 1.5 * radius * info.focal_x() / np.nanmedian(z)
        c = rod_centreline(path, z, radius, info, X_WC, X_WG, grasp_depth, params, trim, grippers)
        length = float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum())
        out = Reconstruction("rod", length, radius=radius, X_WO=X_WO, centreline_W=c, width_variation=variation,
                             section_residual=section or {}, radius_distance_transform=r_dt)
    else:
        out = _block(mask, depth, info, X_WC, X_WO, X_WG, grasp_depth, wave)
        _check_variation(out.width_variation, params)
        out.section_residual = section
    out.seconds = time.perf_counter() - t0
    return out


def _check_variation(variation: float, params: ReconstructionParams) -> None:
    if variation > params.max_width_variation:
        raise ReconstructionError(
            f"the object's width varies by {100 * variation:.0f} % along it (at most "
            f"{100 * params.max_width_variation:.0f} %): it is neither a rod nor a block")


# ---------------------------------------------------------------- blocks


def _middle_cloud_O(mask, depth, info, X_WC, X_WO, X_WG, grasp_depth, margin=0.02):
    """The object's points (object frame) away from both grippers' jaws."""
    v, u = np.nonzero(mask & np.isfinite(depth) & (depth > 0))
    if len(u) < 30:
        return None
    p_C = _rays(np.column_stack([u, v]).astype(float), info) * depth[v, u, None]
    p_W = p_C @ X_WC.rotation().matrix().T + X_WC.translation()
    X_OW = X_WO.inverse()
    p_O = p_W @ X_OW.rotation().matrix().T + X_OW.translation()
    half = 0.5 * np.linalg.norm(X_WG["left"].translation() - X_WG["right"].translation())
    inner = half - 0.5 * grasp_depth - margin
    sel = np.abs(p_O[:, 1]) < max(inner, 0.0) * 0.8
    if sel.sum() < 30:
        return None
    return p_O[sel]


def _section_fits(mask, depth, info, X_WC, X_WO, path_uv, surface_depth):
    """Circle and rectangle RMS residuals of the cross-section at the
    middle of the centreline (a slab of the cloud normal to the local
    tangent, so a bent rod is judged by its own section), over the
    section's size; None when too little is seen."""
    ok = np.flatnonzero(np.isfinite(surface_depth))
    if len(ok) < 10:
        return None
    pts_C = _rays(path_uv[ok], info) * surface_depth[ok, None]
    mid = len(ok) // 2
    span = max(3, len(ok) // 10)
    a, b = pts_C[max(0, mid - span)], pts_C[min(len(ok) - 1, mid + span)]
    T = b - a
    if np.linalg.norm(T) < 1e-6:
        return None
    T /= np.linalg.norm(T)
    P = pts_C[mid]
    v, u = np.nonzero(mask & np.isfinite(depth) & (depth > 0))
    cloud = _rays(np.column_stack([u, v]).astype(float), info) * depth[v, u, None]
    width = 2.0 * np.sqrt(mask.sum() / max(len(path_uv), 1)) * P[2] / info.focal_x()
    slab = np.abs((cloud - P) @ T) < max(0.5 * width, 0.01)
    near = np.linalg.norm(cloud - P, axis=1) < 3.0 * max(width, 0.01)
    sel = cloud[slab & near]
    if len(sel) < 50:
        return None
    # in-section axes: the jaws' x_O, made normal to the tangent (camera frame)
    x_C = (X_WC.inverse().rotation() @ X_WO.rotation()).matrix()[:, 0]
    e1 = x_C - (x_C @ T) * T
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.cross(T, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(T, e1)
    p = np.column_stack([(sel - P) @ e1, np.zeros(len(sel)), (sel - P) @ e2])
    q = p[:, [0, 2]]
    # circle: Kasa's algebraic fit
    A = np.column_stack([2 * q, np.ones(len(q))])
    sol, *_ = np.linalg.lstsq(A, (q ** 2).sum(axis=1), rcond=None)
    c = sol[:2]
    R = np.sqrt(max(sol[2] + c @ c, 1e-12))
    rc = float(np.sqrt(np.mean((np.linalg.norm(q - c, axis=1) - R) ** 2)))
    # rectangle: the box's faces are along the jaws' axes (x_O, z_O); its sides at the cloud's robust extremes
    lo, hi = np.percentile(q, 1, axis=0), np.percentile(q, 99, axis=0)
    d = np.minimum(np.abs(q - lo), np.abs(q - hi)).min(axis=1)
    rb = float(np.sqrt(np.mean(d ** 2)))
    size = float(np.ptp(q, axis=0).max())
    return {"circle": rc / size, "rectangle": rb / size}


def _face_offset(p: np.ndarray, axis: int, wave: tuple | None) -> float:
    """A face's offset along its normal axis: its points' median, or for a
    wavy face (wave = (amplitude, wavelength) of the catalogue's egg-crate,
    z = offset + a sin(2 pi x / lambda) sin(2 pi y / lambda) in the object
    frame) the offset of a least-squares fit of that pattern: the camera sees
    the crests more than the troughs, so the plain mean sits high."""
    if not wave or wave[0] <= 0:
        return float(np.median(p[:, axis]))
    lam = wave[1]
    basis = np.sin(2 * np.pi * p[:, 0] / lam) * np.sin(2 * np.pi * p[:, 1] / lam)
    A = np.column_stack([np.ones(len(p)), basis])
    sol, *_ = np.linalg.lstsq(A, p[:, axis], rcond=None)
    return float(sol[0])


def _block(mask, depth, info, X_WC, X_WO, X_WG, grasp_depth, wave: tuple | None = None) -> Reconstruction:
    import open3d as o3d

    p = _middle_cloud_O(mask, depth, info, X_WC, X_WO, X_WG, grasp_depth)
    if p is None:
        raise ReconstructionError("too little of the block is seen between the grippers to fit its faces")
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pc = pc.voxel_down_sample(0.002)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    cam_O = (X_WO.inverse() @ X_WC).translation()
    pc.orient_normals_towards_camera_location(cam_O)
    pts, nrm = np.asarray(pc.points), np.asarray(pc.normals)
    try:
        obb = pc.get_oriented_bounding_box()
        obb_extent = np.sort(np.asarray(obb.extent))[::-1]
    except RuntimeError:
        obb_extent = None
    dims = {}
    for axis in (0, 2):  # x_O (width), z_O (thickness)
        other = 2 - axis
        comp = nrm[:, axis]
        offsets = {}
        for sign in (1, -1):
            face = (sign * comp > 0.5) & (np.abs(comp) >= np.abs(nrm[:, other]))
            # a face: enough points, on its own side of the axis (a few flipped normals are not a face)
            if face.sum() >= max(20, 0.05 * len(pts)) and sign * np.median(pts[face, axis]) > 0:
                offsets[sign] = _face_offset(pts[face], axis, wave if axis == 2 else None)
        # a textured top face (a foam's egg-crate, crest height `texture`): the jaws close on the crests, so
        # the slab's centre is texture/2 below the grasp point, and the face's mean is at the slab's face
        shift = -0.5 * wave[0] if (wave and axis == 2) else 0.0
        if len(offsets) == 2:
            dims[axis] = offsets[1] - offsets[-1]
        elif len(offsets) == 1:
            dims[axis] = 2 * abs(next(iter(offsets.values())) - shift)
        else:  # no face of this pair is seen: the cloud's extent
            dims[axis] = float(np.ptp(pts[:, axis]))
    length = float(np.linalg.norm(X_WG["left"].translation() - X_WG["right"].translation()) + grasp_depth)
    # the width's variation along the block: the cloud's x extent in slices along y (a dog-bone varies)
    edges = np.linspace(pts[:, 1].min(), pts[:, 1].max(), 7)
    widths = []
    for a, b in zip(edges[:-1], edges[1:]):
        sl = pts[(pts[:, 1] >= a) & (pts[:, 1] < b), 0]
        if len(sl) >= 20:
            lo_, hi_ = np.percentile(sl, [2, 98])
            widths.append(hi_ - lo_)
    widths = np.asarray(widths)
    variation = float(widths.std() / widths.mean()) if len(widths) >= 3 else 0.0
    return Reconstruction("block", length, width=dims[0], thickness=dims[2], X_WO=X_WO, obb_extent=obb_extent,
                          width_variation=variation)


# ---------------------------------------------------------------- the model mesh


def align_rod(mesh_O, rec: Reconstruction, youngs_modulus: float = 2.5e6, poissons_ratio: float = 0.3,
              params: ReconstructionParams = ReconstructionParams()) -> tuple[np.ndarray, float, bool]:
    """The paper's alignment: the straight rod mesh (object frame, axis y,
    left end at +y) deformed onto the observed centreline by k_s rigid
    particles through the controller's FEM. Returns the aligned node
    positions (world), the RMS over the nodes of their distance from the
    observed centreline less their distance from the rest axis [m], and whether the FEM converged (if not, the
    nodes are where the particles' frames carry them, unrelaxed)."""
    from shaping.controller.fem import CorotatedFem, FemError

    c = rec.centreline_W
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))]
    L = s[-1]
    y = mesh_O.nodes[:, 1]
    y_max, y_min = y.max(), y.min()
    k_s = max(3, int(round((y_max - y_min) / params.particle_spacing)) + 1)
    stations = np.linspace(y_max, y_min, k_s)  # left end first
    # tangent frames along the curve, transported from the left gripper's object frame
    t = np.gradient(c, s, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    R0 = rec.X_WO.rotation().matrix()
    frames = np.empty((len(c), 3, 3))
    yv = -t[0]
    x = R0[:, 0] - (R0[:, 0] @ yv) * yv
    x /= np.linalg.norm(x)
    for i in range(len(c)):
        yv = -t[i]
        x = x - (x @ yv) * yv
        x /= np.linalg.norm(x)
        frames[i] = np.column_stack([x, yv, np.cross(x, yv)])
    half = 0.25 * (y_max - y_min) / (k_s - 1)
    fixed, targets = [], []
    for ys in stations:
        arc = np.clip((y_max - ys) / (y_max - y_min) * L, 0, L)
        i = int(np.clip(np.searchsorted(s, arc), 0, len(c) - 1))
        sel = np.flatnonzero(np.abs(y - ys) <= half)
        local = mesh_O.nodes[sel] - [0.0, ys, 0.0]
        fixed.append(sel)
        targets.append(c[i] + local @ frames[i].T)
    fixed = np.concatenate(fixed)
    targets = np.vstack(targets)
    fem = CorotatedFem(mesh_O.nodes, mesh_O.tets, youngs_modulus, poissons_ratio)
    # start from the rest mesh carried rigidly by the nearest particle's frame
    x0 = np.empty_like(mesh_O.nodes)
    for j, yy in enumerate(y):
        arc = np.clip((y_max - yy) / (y_max - y_min) * L, 0, L)
        i = int(np.clip(np.searchsorted(s, arc), 0, len(c) - 1))
        x0[j] = c[i] + (mesh_O.nodes[j] - [0.0, yy, 0.0]) @ frames[i].T
    x0[fixed] = targets
    try:
        x, _ = fem.solve(fixed, targets, x0=x0, max_iterations=100, xtol=max(1e-5, 0.01 * float(rec.radius)))
        converged = True
    except FemError:
        x, converged = x0, False
    # each node's distance from the observed axis against its distance from the rest mesh's axis
    from scipy.spatial import cKDTree

    d, _ = cKDTree(c).query(x)
    d = d - np.hypot(mesh_O.nodes[:, 0], mesh_O.nodes[:, 2])
    return x, float(np.sqrt(np.mean(d ** 2))), converged
