"""From RGB-D frames to the object's point cloud in the world frame (paper:
Image Processing, Fig. 7), and a D435-like depth noise model for the sim
camera.

The steps, each a pure function on numpy images (OpenCV does the image
work):

1. the green grippers by colour (HSV threshold);
2. keep only pixels inside the region the grippers span (the convex hull of
   their pixels, so the object between them), not the grippers themselves,
   and not deeper than the nearest gripper pixel plus a margin (0.5 m);
3. on the first frame, k-means on the hue of what is left gives the
   object's dominant colour (the cluster with the most pixels near the
   3D line between the grippers: the object is held there); every frame is then
   segmented by that hue and its least brightness;
4. back-projection with the intrinsics, then the camera pose X_WC.

`CameraPerception` is the LeafSystem. (The simulated camera's depth noise is the
simulation's: `shaping.sim.camera`.)
"""

from __future__ import annotations

import dataclasses
import time

import cv2
import numba as nb
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem, ValueProducer
from pydrake.systems.sensors import CameraInfo, ImageDepth32F, ImageRgba8U


@dataclasses.dataclass(frozen=True)
class PerceptionParams:
    gripper_hue: tuple = (40, 85)  # OpenCV hue (0..179) range of the green grippers
    gripper_min_saturation: int = 80
    gripper_min_value: int = 40
    depth_margin: float = 0.5  # drop pixels deeper than the nearest gripper pixel + this [m]
    gripper_dilation_px: int = 3  # grow the gripper mask before removing it (its edges)
    hue_clusters: int = 3
    object_radius: float = 0.04  # the colour is judged on pixels this close to the line between the grippers [m]
    min_hue_halfwidth: float = 8.0
    min_saturation: int = 50  # pixels greyer than this are never the object (arms, table shadows)
    voxel_size: float = 0.003  # the cloud is downsampled on this grid [m] (0: not)
    min_points: int = 50


@dataclasses.dataclass(frozen=True)
class ObjectHue:
    """The object's colour: a hue (OpenCV units, 0..179) with a half-width,
    and the least brightness (HSV value) of the same cluster, which keeps a
    dark surface of a similar hue (a brown table under an orange noodle) out.
    There is no upper bound: a face of the object turned toward the light
    (a twisted or bent piece) is brighter than the first frame showed it,
    and nothing of the object's hue that is brighter than the object is a
    confounder (a band fitted on a flat first frame kept 17 % of a sponge
    twisted by 150 degrees)."""

    center: float
    halfwidth: float
    value_lo: float = 0.0


class PerceptionError(ValueError):
    """The frame cannot be processed (wrong image type or size, no grippers seen)."""


def hsv_of(rgb: np.ndarray) -> np.ndarray:
    """HSV of an RGB or RGBA (the camera's; alpha ignored) uint8 image."""
    if rgb.ndim != 3 or rgb.shape[2] not in (3, 4) or rgb.dtype != np.uint8:
        raise PerceptionError(f"expected an (h, w, 3) RGB or (h, w, 4) RGBA uint8 image, got {rgb.shape} {rgb.dtype}")
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)


def gripper_mask(hsv: np.ndarray, p: PerceptionParams) -> np.ndarray:
    lo = np.array([p.gripper_hue[0], p.gripper_min_saturation, p.gripper_min_value], np.uint8)
    hi = np.array([p.gripper_hue[1], 255, 255], np.uint8)
    return cv2.inRange(hsv, lo, hi) > 0


def between_grippers(grip: np.ndarray, depth: np.ndarray, p: PerceptionParams) -> np.ndarray:
    """Pixels inside the convex hull of the gripper pixels, minus the
    (dilated) grippers, with a valid depth no deeper than the nearest
    gripper pixel + margin. Empty if no gripper is seen."""
    out = np.zeros_like(grip)
    found = _between_grippers_box(grip, depth, p)
    if found is not None:
        out[found[0]] = found[1]
    return out


def _gripper_hull(grip: np.ndarray) -> np.ndarray | None:
    """The convex hull (OpenCV's) of the gripper pixels, None for fewer than
    10. It is the hull of each row's leftmost and rightmost pixel: every
    other pixel of a row lies between those two, so inside their hull, and
    OpenCV drops collinear points, so the hull is the same vertices. Of
    the whole set (10 000 pixels) the hull took 0.65 ms of a frame, of the
    ends (170) 0.06 with the rows' scan."""
    rows = np.flatnonzero(grip.any(axis=1))
    sub = grip[rows]
    if int(np.count_nonzero(sub)) < 10:
        return None
    left = sub.argmax(axis=1)
    right = sub.shape[1] - 1 - sub[:, ::-1].argmax(axis=1)
    ends = np.empty((2 * len(rows), 1, 2), np.int32)  # OpenCV's (x, y) points
    ends[0::2, 0, 0], ends[1::2, 0, 0] = left, right
    ends[0::2, 0, 1] = ends[1::2, 0, 1] = rows
    return cv2.convexHull(ends)


def _between_grippers_box(grip: np.ndarray, depth: np.ndarray, p: PerceptionParams):
    """`between_grippers` inside the hull's bounding box (a third of the image
    or less): the box's slices and its mask, or None when it is empty. A
    frame's later steps work on the box only."""
    hull = _gripper_hull(grip)
    if hull is None:
        return None
    u0, v0, bw, bh = cv2.boundingRect(hull)
    sl = (slice(v0, v0 + bh), slice(u0, u0 + bw))
    region = np.zeros((bh, bw), np.uint8)
    cv2.fillConvexPoly(region, hull - np.array([u0, v0], np.int32), 1)
    k = 2 * p.gripper_dilation_px + 1
    grown = cv2.dilate(grip[sl].astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    d = depth[sl]
    valid = np.isfinite(d) & (d > 0)
    gd = d[grip[sl] & valid]
    if gd.size == 0:
        return None
    return sl, (region > 0) & ~grown & valid & (d <= gd.min() + p.depth_margin)


def _hue_angle(h: np.ndarray) -> np.ndarray:
    return h.astype(np.float32) * (2 * np.pi / 180.0)


def hue_distance(h: np.ndarray, center: float) -> np.ndarray:
    """Circular distance in OpenCV hue units (the hue wheel wraps at 180)."""
    d = np.abs(h.astype(np.float32) - center) % 180.0
    return np.minimum(d, 180.0 - d)


def dominant_hue(hsv: np.ndarray, mask: np.ndarray, p: PerceptionParams, seed: int = 0,
                 near: np.ndarray | None = None) -> ObjectHue:
    """k-means on the hue (embedded on the unit circle, as hue wraps) of the
    saturated pixels in mask; the object's colour is the cluster with the
    most pixels, counting only those flagged in `near` when given (pixels
    close to the line between the grippers: the object is held there,
    while a surface behind it, a table under a thin piece, can fill more
    of the image)."""
    sel = mask & (hsv[:, :, 1] >= p.min_saturation)
    h = hsv[:, :, 0][sel]
    if h.size < p.min_points:
        raise PerceptionError(f"only {h.size} coloured pixels between the grippers: is the object in view?")
    a = _hue_angle(h)
    data = np.column_stack([np.cos(a), np.sin(a)]).astype(np.float32)
    k = min(p.hue_clusters, len(data))
    cv2.setRNGSeed(seed)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    _, labels, centers = cv2.kmeans(data, k, None, crit, 3, cv2.KMEANS_PP_CENTERS)
    labels = labels.ravel()
    weight = None if near is None else near[sel].astype(float)
    if weight is not None and weight.sum() < p.min_points:
        weight = None  # too little near the grippers' line to judge by: count everything
    best = np.bincount(labels, weights=weight, minlength=k).argmax()
    c = centers[best]
    center = (np.degrees(np.arctan2(c[1], c[0])) % 360.0) / 2.0
    spread = hue_distance(h[labels == best], center)
    v = hsv[:, :, 2][sel][labels == best].astype(float)
    lo, hi = np.percentile(v, [2, 98])
    pad = max(20.0, 0.5 * (hi - lo))
    return ObjectHue(float(center), float(max(p.min_hue_halfwidth, 2.5 * spread.std())), float(lo - pad))


def near_gripper_line(grip: np.ndarray, depth: np.ndarray, region: np.ndarray, info: CameraInfo,
                      p: PerceptionParams) -> np.ndarray | None:
    """Region pixels whose 3D point (camera frame) lies within object_radius
    of the segment joining the two largest gripper blobs' 3D centres; None
    when two grippers are not seen."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(grip.astype(np.uint8), connectivity=8)
    if n < 3:
        return None
    big = 1 + np.argsort(stats[1:, cv2.CC_STAT_AREA])[::-1][:2]
    valid = np.isfinite(depth) & (depth > 0)
    ends = []
    for lab in big:
        m = (labels == lab) & valid
        if m.sum() < 10:
            return None
        ends.append(np.median(back_project(depth, m, info), axis=0))
    a, b = ends
    pts = back_project(depth, region, info)
    ab = b - a
    t = np.clip((pts - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
    dist = np.linalg.norm(pts - (a + t[:, None] * ab), axis=1)
    out = np.zeros(region.shape, bool)
    v, u = np.nonzero(region)
    out[v[dist <= p.object_radius], u[dist <= p.object_radius]] = True
    return out


def object_mask(hsv: np.ndarray, region: np.ndarray, hue: ObjectHue, p: PerceptionParams) -> np.ndarray:
    """The region's pixels of the object's colour. The hue test is a table
    of the 256 byte values (`hue_distance` on each, the same float32
    arithmetic), looked up per pixel: the region's pixels gathered one by
    one and tested took 0.9 ms of a frame's 4.5."""
    in_band = hue_distance(np.arange(256), hue.center) <= hue.halfwidth
    return (region & in_band[hsv[:, :, 0]] & (hsv[:, :, 1] >= p.min_saturation)
            & (hsv[:, :, 2] >= hue.value_lo))


def back_project(depth: np.ndarray, mask: np.ndarray, info: CameraInfo, offset: tuple = (0, 0)) -> np.ndarray:
    """Camera-frame points (k, 3) of the masked pixels (Drake's camera frame:
    z forward, x right, y down), pinhole model. `depth` and `mask` may be a
    box of the image whose top-left pixel is `offset` (row, column)."""
    v, u = np.nonzero(mask)
    z = depth[v, u].astype(float)
    v, u = v + offset[0], u + offset[1]
    x = (u - info.center_x()) * z / info.focal_x()
    y = (v - info.center_y()) * z / info.focal_y()
    return np.column_stack([x, y, z])


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the mean) per occupied voxel, Open3D's voxel grid
    (`PointCloud.voxel_down_sample`: voxels from the points' minimum less
    half a voxel, each voxel's points summed in their order and divided by
    their count, so the same means to the bit), ordered by voxel (x, then
    y, then z) where Open3D's order is its hash map's. Compiled here:
    Open3D's took 1.3 ms of a frame's 3.5 for 14 000 points, most of it
    copying the points into its own vectors and back (0.2 ms here)."""
    if voxel <= 0 or len(points) == 0:
        return points
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(pts).all():
        raise PerceptionError("the cloud has non-finite points")
    return _voxel_means(pts, float(voxel))


@nb.njit(cache=True)
def _voxel_means(pts, voxel):
    n = pts.shape[0]
    lo = pts[0].copy()
    for i in range(1, n):
        for a in range(3):
            lo[a] = min(lo[a], pts[i, a])
    for a in range(3):
        lo[a] -= 0.5 * voxel
    cell = np.empty((n, 3), np.int64)
    dims = np.zeros(3, np.int64)
    for i in range(n):
        for a in range(3):
            c = int(np.floor((pts[i, a] - lo[a]) / voxel))
            cell[i, a] = c
            dims[a] = max(dims[a], c + 1)
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    ncell = dims[0] * dims[1] * dims[2]
    if ncell <= 16 * n + 1024:  # a counting sort over the voxels (stable: each voxel's points in their order)
        start = np.zeros(ncell + 1, np.int64)
        for i in range(n):
            start[key[i] + 1] += 1
        for c in range(ncell):
            start[c + 1] += start[c]
        order = np.empty(n, np.int64)
        for i in range(n):
            order[start[key[i]]] = i
            start[key[i]] += 1
    else:  # a sparse cloud over a large box: a stable sort
        order = np.argsort(key, kind="mergesort")
    out = np.empty((n, 3))
    m = -1
    last = -1
    count = 0
    for t in range(n):
        i = order[t]
        if key[i] != last:
            if m >= 0:
                for a in range(3):
                    out[m, a] /= count
            m += 1
            last = key[i]
            count = 0
            for a in range(3):
                out[m, a] = 0.0
        for a in range(3):
            out[m, a] += pts[i, a]
        count += 1
    for a in range(3):
        out[m, a] /= count
    return out[:m + 1].copy()


def object_cloud(rgb: np.ndarray, depth: np.ndarray, info: CameraInfo, X_WC: RigidTransform,
                 hue: ObjectHue | None, p: PerceptionParams = PerceptionParams()) -> tuple[np.ndarray, ObjectHue]:
    """The object's points in the world frame (k, 3), and the hue used (the
    one given, or found on this frame when None)."""
    if rgb.size == 0 or depth.size == 0:
        raise PerceptionError("the camera frame is empty (no image received yet)")
    if depth.shape != rgb.shape[:2]:
        raise PerceptionError(f"colour {rgb.shape[:2]} and depth {depth.shape} images differ in size")
    if (info.width(), info.height()) != (depth.shape[1], depth.shape[0]):
        raise PerceptionError(f"the frame is {depth.shape[1]}x{depth.shape[0]} but the intrinsics are for "
                              f"{info.width()}x{info.height()}")
    hsv = hsv_of(rgb)
    grip = gripper_mask(hsv, p)
    box = _between_grippers_box(grip, depth, p)
    if hue is None:  # the first frame: the colour is found on the region (as a whole-image mask)
        region = np.zeros_like(grip)
        if box is not None:
            region[box[0]] = box[1]
        hue = dominant_hue(hsv, region, p, near=near_gripper_line(grip, depth, region, info, p))
    if box is None:
        return np.zeros((0, 3)), hue
    sl, region = box
    pts_C = back_project(depth[sl], object_mask(hsv[sl], region, hue, p), info, (sl[0].start, sl[1].start))
    pts_W = pts_C @ X_WC.rotation().matrix().T + X_WC.translation()
    return voxel_downsample(pts_W, p.voxel_size), hue


@dataclasses.dataclass(frozen=True)
class PerceivedFrame:
    """One processed RGB-D frame: the object's cloud (k, 3), world frame."""

    cloud: np.ndarray
    process_ms: float = float("nan")  # instrumentation: what processing the frame took (segmentation to cloud)
    # instrumentation: what reading the frames from the input ports took, before the processing: the simulated
    # camera's render (the station computes its images when they are read), on hardware the hand-over of the
    # last frame (decoded where it arrived)
    acquire_ms: float = float("nan")


class CameraPerception(LeafSystem):
    """The object's point cloud in the world frame from the RGB-D frames.
    The object's hue is found on the first frame (at initialisation) and
    kept in the state (if the object is not in view then, each frame looks
    for it until it is); an empty cloud (object out of view, occluded) is
    an empty (0, 3) array, not an error.

    .. pydrake_system::

        name: CameraPerception
        input_ports:
        - rgb_image
        - depth_image
        output_ports:
        - point_cloud_W
        - frame

    `frame` is the processed frame (a PerceivedFrame: the cloud and what
    processing it took, for the controller's diagnostics); both outputs
    read one cache entry of the Context.
    """

    def __init__(self, info: CameraInfo, X_WC: RigidTransform, params: PerceptionParams = PerceptionParams()):
        super().__init__()
        self.info, self.X_WC, self.params = info, X_WC, params
        voxel_downsample(np.random.default_rng(0).random((64, 3)), 0.1)  # its compiled loop loaded now, not on a frame
        self._rgb = self.DeclareAbstractInputPort("rgb_image", AbstractValue.Make(ImageRgba8U()))
        self._depth = self.DeclareAbstractInputPort("depth_image", AbstractValue.Make(ImageDepth32F()))
        self._hue = self.DeclareAbstractState(AbstractValue.Make(ObjectHue(-1.0, 0.0)))
        self.DeclareInitializationUnrestrictedUpdateEvent(self._first_frame)
        self._frame = self.DeclareCacheEntry(
            "perceived_frame", ValueProducer(allocate=lambda: AbstractValue.Make(PerceivedFrame(np.zeros((0, 3)))),
                                             calc=self._process),
            prerequisites_of_calc={self.all_input_ports_ticket(), self.abstract_state_ticket(self._hue)})
        dep = {self._frame.ticket()}
        self.DeclareAbstractOutputPort("point_cloud_W", lambda: AbstractValue.Make(np.zeros((0, 3))),
                                       lambda c, o: o.set_value(self._frame.Eval(c).cloud), prerequisites_of_calc=dep)
        self.DeclareAbstractOutputPort("frame", lambda: AbstractValue.Make(PerceivedFrame(np.zeros((0, 3)))),
                                       lambda c, o: o.set_value(self._frame.Eval(c)), prerequisites_of_calc=dep)

    def _images(self, context):
        rgba = np.array(self._rgb.Eval(context).data, copy=False)  # OpenCV reads RGBA as RGB: no copy
        depth = np.array(self._depth.Eval(context).data, copy=False)[:, :, 0]
        return rgba, depth

    def _first_frame(self, context, state):
        rgb, depth = self._images(context)
        try:
            _, hue = object_cloud(rgb, depth, self.info, self.X_WC, None, self.params)
        except PerceptionError:  # the object is not in view yet: try again on a later frame
            return
        state.get_mutable_abstract_state(self._hue).set_value(hue)

    def _process(self, context, value):
        t0 = time.perf_counter()
        hue = context.get_abstract_state(self._hue).get_value()
        rgb, depth = self._images(context)  # in simulation the camera renders here: timed apart
        t1 = time.perf_counter()
        try:
            cloud, _ = object_cloud(rgb, depth, self.info, self.X_WC, hue if hue.center >= 0 else None, self.params)
        except PerceptionError:  # nothing of the object's colour between the grippers
            cloud = np.zeros((0, 3))
        value.set_value(PerceivedFrame(cloud, 1e3 * (time.perf_counter() - t1), acquire_ms=1e3 * (t1 - t0)))
