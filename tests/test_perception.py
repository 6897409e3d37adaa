"""CameraPerception: rendered frames and a synthetic image with a known answer."""

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from pydrake.math import RigidTransform
from pydrake.systems.sensors import CameraInfo, ImageDepth32F, ImageRgba8U

from shaping.cell.poses import SIDES
from shaping.cell.mesh import boundary_triangles
from shaping.controller.perception import (
    CameraPerception,
    PerceptionError,
    PerceptionParams,
    ObjectHue,
    dominant_hue,
    hsv_of,
    hue_distance,
    object_cloud,
    object_mask,
)
from shaping.sim.camera import DepthNoise, DepthNoiseParams, noisy_depth
from shaping.cell.images import depth_array, rgb_array

DIAGRAMS = Path(__file__).resolve().parent.parent / "diagrams"


@pytest.fixture(scope="module")
def frames(default_station):
    st = default_station
    ctx = st.diagram.CreateDefaultContext()
    for i, s in enumerate(SIDES):
        st.GetInputPort(f"iiwa_{s}.position").FixValue(ctx, st.q_grasp[7 * i:7 * i + 7])
    rgb = st.GetOutputPort("camera.rgb_image").Eval(ctx)
    depth = st.GetOutputPort("camera.depth_image").Eval(ctx)
    return st, rgb, depth


def _surface_distance(mesh_nodes, tets, points):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh_nodes.astype(np.float32)),
                        o3d.core.Tensor(boundary_triangles(tets).astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_rendered_frame_gives_the_object_cloud(frames):
    st, rgb, depth = frames
    cloud, hue = object_cloud(rgb_array(rgb), depth_array(depth), st.camera_info, st.X_WC, None)
    assert len(cloud) > 1000
    assert 20 < hue.center < 30  # the sponge's yellow (OpenCV hue 0..179)
    d = _surface_distance(st.plant_mesh.nodes, st.plant_mesh.tets, cloud)
    assert np.median(d) < 0.002 and np.percentile(d, 99) < 0.004  # on the true surface
    # no gripper, arm or background point: every point is on the object's surface
    assert d.max() < 0.005
    lo, hi = st.plant_mesh.extent()
    assert (cloud >= lo - 0.002).all() and (cloud <= hi + 0.002).all()


def test_the_system_finds_the_hue_on_the_first_frame(frames):
    st, rgb, depth = frames
    sys = CameraPerception(st.camera_info, st.X_WC)
    ctx = sys.CreateDefaultContext()
    sys.GetInputPort("rgb_image").FixValue(ctx, rgb)
    sys.GetInputPort("depth_image").FixValue(ctx, depth)
    sys.ExecuteInitializationEvents(ctx)
    cloud = sys.GetOutputPort("point_cloud_W").Eval(ctx)
    assert cloud.shape[1] == 3 and len(cloud) > 1000
    # the object leaves the view: an empty cloud, not an error
    empty = ImageRgba8U(rgb.width(), rgb.height())
    sys.GetInputPort("rgb_image").FixValue(ctx, empty)
    assert sys.GetOutputPort("point_cloud_W").Eval(ctx).shape == (0, 3)


def _synthetic():
    """A 120 x 160 frame: grey background 3 m away, two green grippers at
    1 m, a red object between them at 1.1 m, a red patch between them but
    2 m deep (beyond the gripper + 0.5 m), a blue patch outside the hull."""
    h, w = 120, 160
    rgb = np.full((h, w, 3), 128, np.uint8)
    depth = np.full((h, w), 3.0, np.float32)
    rgb[40:80, 10:30] = rgb[40:80, 130:150] = (0, 200, 0)
    depth[40:80, 10:30] = depth[40:80, 130:150] = 1.0
    rgb[50:70, 35:125] = (220, 30, 30)
    depth[50:70, 35:125] = 1.1
    rgb[42:46, 60:80] = (220, 30, 30)
    depth[42:46, 60:80] = 2.0
    rgb[5:15, 60:80] = (30, 30, 220)
    depth[5:15, 60:80] = 1.0
    return rgb, depth, CameraInfo(w, h, 100.0, 100.0, w / 2 - 0.5, h / 2 - 0.5)


def test_synthetic_frame_known_answer():
    rgb, depth, info = _synthetic()
    X_WC = RigidTransform([1.0, 2.0, 3.0])
    cloud, hue = object_cloud(rgb, depth, info, X_WC, None, PerceptionParams(voxel_size=0.0))
    assert hue.center < 5 or hue.center > 175  # red (hue wraps at 180)
    v, u = np.mgrid[50:70, 35:125]
    expect = np.column_stack([(u.ravel() - info.center_x()) * 1.1 / 100, (v.ravel() - info.center_y()) * 1.1 / 100,
                              np.full(u.size, 1.1)]) + [1.0, 2.0, 3.0]
    got = cloud[np.lexsort(cloud.T[::-1])]
    np.testing.assert_allclose(got, expect[np.lexsort(expect.T[::-1])], atol=1e-9)


def test_bad_frames_are_named():
    rgb, depth, info = _synthetic()
    with pytest.raises(PerceptionError, match="differ in size"):
        object_cloud(rgb, depth[:10], info, RigidTransform(), None)
    with pytest.raises(PerceptionError, match="uint8"):
        hsv_of(rgb.astype(float))
    grey = np.full_like(rgb, 128)
    with pytest.raises(PerceptionError, match="in view"):
        dominant_hue(hsv_of(grey), np.ones(grey.shape[:2], bool), PerceptionParams())


def test_depth_noise_is_d435_like_and_repeatable():
    d = np.full((200, 200), 0.8, np.float32)
    p = DepthNoiseParams(std_at_1m=0.0026, dropout=0.05, seed=3)
    out = noisy_depth(d, p, np.random.default_rng(0))
    ok = out > 0
    assert abs((~ok).mean() - 0.05) < 0.01
    assert abs(out[ok].std() - 0.0026 * 0.8 ** 2) < 0.1 * 0.0026 * 0.8 ** 2
    assert abs(out[ok].mean() - 0.8) < 1e-4
    sys = DepthNoise(p, 200, 200)
    ctx = sys.CreateDefaultContext()
    img = ImageDepth32F(200, 200)
    np.array(img.mutable_data, copy=False)[:, :, 0] = d
    sys.get_input_port(0).FixValue(ctx, img)
    a = np.array(sys.get_output_port(0).Eval(ctx).data, copy=True)
    ctx2 = sys.CreateDefaultContext()
    sys.get_input_port(0).FixValue(ctx2, img)
    np.testing.assert_array_equal(a, np.array(sys.get_output_port(0).Eval(ctx2).data))


def test_a_thin_object_wins_over_the_table_behind_it():
    """The PLA piece covers fewer pixels between the grippers than the brown
    table under it; the colour is judged near the line between the grippers."""
    from shaping.cell.loading import load_scenario
    from conftest import make_sim_cell

    st = make_sim_cell(load_scenario(DIAGRAMS / "station.yaml", "pla_hold"))
    ctx = st.diagram.CreateDefaultContext()
    for i, s in enumerate(SIDES):
        st.GetInputPort(f"iiwa_{s}.position").FixValue(ctx, st.q_grasp[7 * i:7 * i + 7])
    rgb = rgb_array(st.GetOutputPort("camera.rgb_image").Eval(ctx))
    depth = depth_array(st.GetOutputPort("camera.depth_image").Eval(ctx))
    cloud, hue = object_cloud(rgb, depth, st.camera_info, st.X_WC, None)
    assert 125 < hue.center < 150  # the PLA's purple, not the table's brown (about 14)
    d = _surface_distance(st.plant_mesh.nodes, st.plant_mesh.tets, cloud)
    assert len(cloud) > 30 and np.percentile(d, 95) < 0.004


def test_a_face_turned_to_the_light_stays_the_object(frames):
    """The colour's brightness is learned on the first (flat) frame; a face
    of the object that is brighter later (twisted toward the light) is
    still the object, while a darker surface of the same hue (a table in
    shadow) is not."""
    import cv2

    st, rgb_img, depth_img = frames
    rgb, depth = rgb_array(rgb_img), depth_array(depth_img)
    first, hue = object_cloud(rgb, depth, st.camera_info, st.X_WC, None)
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb[:, :, :3]), cv2.COLOR_RGB2HSV)
    from shaping.controller.perception import hue_distance

    obj = (hue_distance(hsv[:, :, 0], hue.center) <= hue.halfwidth) & (hsv[:, :, 1] >= 50) & (hsv[:, :, 2] >= hue.value_lo)
    cols = np.nonzero(obj.any(axis=0))[0]
    lit = obj & (np.arange(rgb.shape[1]) < np.median(cols))[None, :]  # one half of the object, lit
    dark = obj & ~lit  # the other half in deep shadow, below the least brightness
    bright = hsv.copy()
    bright[lit, 2] = 250
    bright[dark, 2] = max(int(hue.value_lo) - 30, 0)
    edited = rgb.copy()
    edited[:, :, :3] = cv2.cvtColor(bright, cv2.COLOR_HSV2RGB)
    again, _ = object_cloud(edited, depth, st.camera_info, st.X_WC, hue)
    assert hue.value_lo > 60  # the least brightness was learned (it keeps dark surfaces out)
    # the lit half is kept whole, the dark half is gone
    assert 0.4 * len(first) < len(again) < 0.65 * len(first)
    from scipy.spatial import cKDTree

    near = cKDTree(again).query(first)[0] < 0.004  # the first frame's points the edited frame still has
    assert near.mean() > 0.4


@pytest.mark.parametrize("center", [0.0, 3.5, 20.0, 90.25, 175.0, 179.0])
def test_the_object_mask_is_the_colour_test_of_every_region_pixel(center):
    """The mask's hue table answers, pixel for pixel, what the circular hue
    distance, the saturation floor and the brightness floor answer (hue
    wrapping at 180 included), and nothing outside the region."""
    rng = np.random.default_rng(int(center * 4))
    hsv = np.dstack([rng.integers(0, 180, (60, 80)), rng.integers(0, 256, (60, 80)),
                     rng.integers(0, 256, (60, 80))]).astype(np.uint8)
    region = rng.random((60, 80)) < 0.7
    hue, p = ObjectHue(center, 9.5, 60.5), PerceptionParams()
    expected = (region & (hue_distance(hsv[:, :, 0], hue.center) <= hue.halfwidth)
                & (hsv[:, :, 1] >= p.min_saturation) & (hsv[:, :, 2] >= hue.value_lo))
    got = object_mask(hsv, region, hue, p)
    assert got.dtype == bool and got.shape == region.shape
    np.testing.assert_array_equal(got, expected)
    assert 0 < got.sum() < region.sum()


def test_the_voxel_means_are_open3d_s_to_the_bit():
    """Our voxel grid against Open3D's voxel_down_sample on a noisy
    surface cloud: the same means (as sets: the order is ours, by voxel),
    and an empty, a zero-voxel and a non-finite cloud handled."""
    import open3d as o3d

    from shaping.controller.perception import PerceptionError, voxel_downsample

    rng = np.random.default_rng(0)
    u = rng.random((14000, 2))
    pts = np.column_stack([0.3 * u[:, 0] - 0.1, 0.1 * u[:, 1] + 0.4, 0.02 * np.sin(9 * u[:, 0]) + 0.7
                           + rng.normal(0, 0.002, len(u))])
    for voxel in (0.003, 0.01):
        ours = voxel_downsample(pts, voxel)
        theirs = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(voxel).points)
        assert ours.shape == theirs.shape
        key = lambda a: a[np.lexsort(a.T[::-1])]
        np.testing.assert_array_equal(key(ours), key(theirs))
        cells = np.floor((ours - (pts.min(axis=0) - voxel / 2)) / voxel).astype(np.int64)
        flat = (cells[:, 0] * 10 ** 6 + cells[:, 1]) * 10 ** 6 + cells[:, 2]
        assert (np.diff(flat) > 0).all()  # one point a voxel, in voxel order
    sparse = np.vstack([pts[:200], rng.uniform(-5, 5, (50, 3))])  # over a 10 m box: the sorted path
    theirs = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sparse)).voxel_down_sample(0.003).points)
    ours = voxel_downsample(sparse, 0.003)
    np.testing.assert_array_equal(ours[np.lexsort(ours.T[::-1])], theirs[np.lexsort(theirs.T[::-1])])
    assert voxel_downsample(np.zeros((0, 3)), 0.003).shape == (0, 3)
    np.testing.assert_array_equal(voxel_downsample(pts[:10], 0.0), pts[:10])
    with pytest.raises(PerceptionError, match="non-finite"):
        voxel_downsample(np.array([[0.0, np.nan, 1.0]]), 0.003)


def test_the_gripper_hull_from_each_rows_ends_is_the_hull_of_every_pixel():
    """`_gripper_hull` takes each row's two end pixels: the same hull as
    OpenCV's of all the gripper pixels (the same vertices, so the same
    filled region), on blobs with straight, slanted and one-pixel edges,
    two blobs apart, a thin line and a single row; None under 10 pixels."""
    import cv2

    from shaping.controller.perception import _gripper_hull

    rng = np.random.default_rng(7)
    masks = []
    for _ in range(30):
        m = np.zeros((120, 160), np.uint8)
        for _ in range(rng.integers(1, 4)):
            kind = rng.integers(3)
            c = (int(rng.integers(10, 150)), int(rng.integers(10, 110)))
            if kind == 0:
                cv2.rectangle(m, c, (c[0] + int(rng.integers(1, 30)), c[1] + int(rng.integers(1, 30))), 1, -1)
            elif kind == 1:
                cv2.ellipse(m, c, (int(rng.integers(1, 25)), int(rng.integers(1, 25))), float(rng.uniform(0, 180)),
                            0, 360, 1, -1)
            else:
                cv2.line(m, c, (int(rng.integers(0, 160)), int(rng.integers(0, 120))), 1, 1)
        masks.append(m)
    row = np.zeros((120, 160), np.uint8)
    row[40, 20:90] = 1
    masks.append(row)
    for m in masks:
        grip = m.astype(bool)
        ours = _gripper_hull(grip)
        ref = cv2.convexHull(cv2.findNonZero(m))
        assert {tuple(p) for p in ours.reshape(-1, 2)} == {tuple(p) for p in ref.reshape(-1, 2)}
        a, b = np.zeros_like(m), np.zeros_like(m)
        cv2.fillConvexPoly(a, ours, 1)
        cv2.fillConvexPoly(b, ref, 1)
        assert np.array_equal(a, b)
    few = np.zeros((120, 160), bool)
    few[5, 5:14] = True
    assert _gripper_hull(few) is None and _gripper_hull(np.zeros((120, 160), bool)) is None
