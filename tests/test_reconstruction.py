"""The object's model from one RGB-D frame (shaping.controller.reconstruction): each
step on rendered views with known answers, the station flag, the CLI and
the bad inputs."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from shaping.cell import objects
from shaping.cell.config import GraspConfig, Scenario, ScenarioError
from shaping.cell.loading import load_scenario
from shaping.cell.grasp import compute_grasp
from shaping.sim.camera import DepthNoiseParams
from shaping.controller.reconstruction import (
    ReconstructionError,
    align_rod,
    object_frame,
    reconstruct,
    skeleton_path,
)
from shaping.sim.synthetic_view import arc_centreline, grasps_on_curve, render, tube_surface

ROOT = Path(__file__).resolve().parents[1]
CENTRE = np.array([0.6, 0.0, 0.35])
TOWARD_CAMERA = np.array([0.55, 0.0, 0.60]) / np.linalg.norm([0.55, 0.0, 0.60])
IMAGE_UP = np.array([-0.60, 0.0, 0.55]) / np.linalg.norm([-0.60, 0.0, 0.55])
NOISE = DepthNoiseParams(0.0026, 0.02, 3)


def _rod_view(radius, length, bend_deg=0.0, towards=(1.0, 0.0, 0.0), yaw_deg=5.0, noise=NOISE, scenario=None,
              color=(0.95, 0.5, 0.1, 1.0), blur_px=0.0):
    R = RollPitchYaw(0, 0, np.radians(yaw_deg)).ToRotationMatrix().matrix()
    x0 = R @ [1.0, 0.0, 0.0]
    c = arc_centreline(length, bend_deg, CENTRE, axis_W=R @ [0.0, 1.0, 0.0], bend_towards=R @ np.asarray(towards))
    v, t = tube_surface(c, radius, x0=x0)
    return render(v, t, color, grasps_on_curve(c, 0.03, x0=x0), scenario, noise=noise, blur_px=blur_px), c


def _block_view(kind, size, yaw_deg=4.0, noise=NOISE):
    mesh = objects.make_object_mesh(kind, size, target_nodes=300)
    X_WO = RigidTransform(RollPitchYaw(0, 0, np.radians(yaw_deg)), CENTRE)
    g = compute_grasp(mesh, X_WO, GraspConfig(depth=0.03))
    v = mesh.visual_nodes @ X_WO.rotation().matrix().T + X_WO.translation()
    return render(v, mesh.visual_tris, objects.default_color(kind), g.X_WG, noise=noise)


def _rec(view, **kw):
    return reconstruct(view.rgb, view.depth, view.info, view.X_WC, view.X_WG, 0.03, **kw)


def test_straight_noodle_radius_and_length_within_the_goals():
    view, _ = _rod_view(0.03, 0.63)
    rec = _rec(view)
    assert rec.kind == "rod"
    assert rec.radius == pytest.approx(0.03, rel=0.05)
    assert rec.length == pytest.approx(0.63, rel=0.02)
    assert rec.seconds < 2.0  # untimed in spirit: a generous bound that catches a pathological slowdown


@pytest.mark.parametrize("towards", [IMAGE_UP, TOWARD_CAMERA], ids=["in_image_plane", "out_of_image_plane"])
def test_bent_rod_length_along_the_curve(towards):
    view, c = _rod_view(0.015, 0.5, bend_deg=70.0, towards=towards, yaw_deg=-4.0)
    rec = _rec(view)
    assert rec.kind == "rod"
    assert rec.radius == pytest.approx(0.015, rel=0.05)
    assert rec.length == pytest.approx(0.5, rel=0.02)
    # the reconstructed axis follows the true one within a few millimetres
    from scipy.spatial import cKDTree

    d, _ = cKDTree(c).query(rec.centreline_W)
    assert np.sqrt(np.mean(d ** 2)) < 0.004


def test_thin_rope_radius_from_the_silhouette_area():
    view, _ = _rod_view(0.004, 0.5, yaw_deg=7.0, color=(0.8, 0.15, 0.1, 1.0))
    rec = _rec(view)
    assert rec.kind == "rod"
    assert rec.radius == pytest.approx(0.004, rel=0.08)
    assert rec.length == pytest.approx(0.5, rel=0.02)


@pytest.mark.parametrize("radius, length, blur", [(0.003, 0.5, 1.0), (0.02, 0.3, 0.0), (0.02, 0.3, 1.0)],
                         ids=["rope_3mm_blurred", "noodle_20mm_short", "noodle_20mm_short_blurred"])
def test_the_radius_holds_with_a_lens_blur_and_clear_of_the_jaws(radius, length, blur):
    """A real lens blurs an edge over a pixel or so (the view's colour is
    rendered finer, blurred and averaged down over each pixel), and on a
    short thick rod the jaws hide part of the section near them: the
    radius is measured where the rod is clear of the jaws (it was 6-9 %
    over on the 20 mm rod, 0.3 m long)."""
    view, _ = _rod_view(radius, length, yaw_deg=3.9, color=(0.8, 0.15, 0.1, 1.0), blur_px=blur)
    rec = _rec(view)
    assert rec.kind == "rod"
    assert rec.radius == pytest.approx(radius, rel=0.03)
    assert rec.length == pytest.approx(length, rel=0.02)


def test_a_lens_blur_blurs_the_colour_and_keeps_the_depth():
    sharp, _ = _rod_view(0.01, 0.5, noise=None)
    soft, _ = _rod_view(0.01, 0.5, noise=None, blur_px=1.0)
    assert sharp.rgb.shape == soft.rgb.shape and soft.rgb.dtype == np.uint8
    # the depth is the render's at each pixel's centre, as without the blur (but for a rasteriser's tie on an
    # edge pixel or two: measured 2 of 246,000)
    assert (np.isfinite(sharp.depth) == np.isfinite(soft.depth)).all()
    both = np.isfinite(sharp.depth)
    assert np.mean(both) > 0.5 and np.mean(np.abs(sharp.depth[both] - soft.depth[both]) > 1e-3) < 1e-4
    # the colour's edges are softer: fewer distinct-neighbour jumps, the same mean colour within a level
    jump = lambda im: np.abs(np.diff(im.astype(float), axis=1)).max(axis=2)  # noqa: E731
    assert (jump(soft.rgb) > 60).sum() < 0.5 * (jump(sharp.rgb) > 60).sum()
    assert abs(soft.rgb.astype(float).mean() - sharp.rgb.astype(float).mean()) < 1.0


def test_skeleton_path_is_the_longest_path_without_spurs():
    mask = np.zeros((60, 200), bool)
    mask[25:35, 20:180] = True
    mask[10:25, 99:102] = True  # a side branch
    path = skeleton_path(mask)
    assert np.all(np.abs(path[:, 1] - 29.5) <= 3)  # never goes up the branch
    assert np.ptp(path[:, 0]) > 140


def test_block_dimensions_from_its_faces():
    rec = _rec(_block_view("sponge", dict(length=0.25, width=0.08, thickness=0.04)))
    assert rec.kind == "block"
    np.testing.assert_allclose([rec.width, rec.length, rec.thickness], [0.08, 0.25, 0.04], rtol=0.03)


def test_foam_thickness_with_its_egg_crate_face():
    s = objects.resolve_size("convoluted_foam", {})
    rec = _rec(_block_view("convoluted_foam", {}), wave=(s["wave_amplitude"], s["wave_length"]))
    assert rec.kind == "block"
    np.testing.assert_allclose([rec.width, rec.length, rec.thickness], [0.2, 0.4, 0.06], rtol=0.03)


def test_object_frame_from_the_grippers():
    view, c = _rod_view(0.02, 0.5, yaw_deg=10.0, noise=None)
    X = object_frame(view.X_WG)
    np.testing.assert_allclose(X.translation(), CENTRE, atol=1e-6)
    y = X.rotation().matrix()[:, 1]
    np.testing.assert_allclose(y, (c[0] - c[-1]) / np.linalg.norm(c[0] - c[-1]), atol=1e-4)


def test_alignment_carries_the_cylinder_onto_the_observed_curve():
    view, c = _rod_view(0.02, 0.5, bend_deg=60.0, towards=IMAGE_UP)
    rec = _rec(view)
    mesh = objects.make_object_mesh("foam_noodle", {"radius": rec.radius, "length": rec.length}, target_nodes=135)
    x, rms, converged = align_rod(mesh, rec)
    assert converged
    assert rms < 0.003
    from scipy.spatial import cKDTree

    # every node of the aligned mesh lies within its radius (plus a few mm) of the true axis
    d, _ = cKDTree(c).query(x)
    assert d.max() < 0.02 + 0.006


# ------------------------------------------------------------ bad input


def test_no_object_pixels_is_named():
    view, _ = _rod_view(0.02, 0.5, color=(0.7, 0.72, 0.75, 1.0))  # grey: no colour to segment
    with pytest.raises(ReconstructionError, match="no object pixels"):
        _rec(view)


def test_an_object_cut_by_the_image_border_is_named():
    s = Scenario()  # the camera looks lower: the rod's bow leaves the image at the top, the grippers stay
    s.camera.look_at = (CENTRE + [0.0, 0.0, -0.14]).tolist()
    s.camera.position = (CENTRE + [0.0, 0.0, -0.14] + 0.81 * TOWARD_CAMERA).tolist()
    view, _ = _rod_view(0.02, 0.63, bend_deg=150.0, towards=IMAGE_UP, scenario=s)
    with pytest.raises(ReconstructionError, match="cut by the image border"):
        _rec(view)


def test_a_dog_bone_is_neither_rod_nor_block():
    size = dict(length=0.3, width=0.06, neck_width=0.025, neck_length=0.12, thickness=0.01)
    mesh = objects.make_object_mesh("pla_test_piece", size, target_nodes=300)
    X_WO = RigidTransform(RollPitchYaw(0, 0, np.radians(3)), CENTRE)
    g = compute_grasp(mesh, X_WO, GraspConfig(depth=0.02))
    v = mesh.visual_nodes @ X_WO.rotation().matrix().T + X_WO.translation()
    view = render(v, mesh.visual_tris, objects.default_color("pla_test_piece"), g.X_WG)
    with pytest.raises(ReconstructionError, match="neither a rod nor a block"):
        reconstruct(view.rgb, view.depth, view.info, view.X_WC, view.X_WG, 0.02)


def test_the_camera_contradicting_the_scenario_is_named():
    with pytest.raises(ReconstructionError, match="scenario's object is a rod, but the camera sees a block"):
        _rec(_block_view("sponge", {}), expect="rod")


def test_from_camera_scenario_keys_are_checked():
    with pytest.raises(ScenarioError, match="plant_mesh.from_camera"):
        load_scenario(None, None, "{plant_mesh: {from_camera: true}}")
    with pytest.raises(ScenarioError, match="not a pla_test_piece"):
        load_scenario(None, None, "{object: {kind: pla_test_piece}, model_mesh: {from_camera: true}}")
    with pytest.raises(ScenarioError, match="model_offset does not apply"):
        load_scenario(None, None, "{model_mesh: {from_camera: true}, model_offset: {translation: [0, 0, 0.01]}}")


# ------------------------------------------------------------ the station and the CLI


def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, str(ROOT / "run_diagram.py"), "--no-meshcat", *args],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def test_cli_reconstruct_reports_the_noodle(tmp_path):
    report = tmp_path / "rec.json"
    r = _cli("--scenario_name", "noodle_out_of_plane", "--reconstruct", "--report", str(report),
             "--scenario_text", "{camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}}")
    assert r.returncode == 0, r.stderr
    rec = json.loads(report.read_text())["reconstruction"]
    assert rec["kind"] == "rod"
    assert abs(rec["radius_error"]) < 0.05 and abs(rec["length_error"]) < 0.02
    assert rec["radius_m"] == pytest.approx(0.03, rel=0.05)
    assert rec["seconds"] > 0


def test_cli_reconstruct_refuses_a_kind_it_cannot_build():
    r = _cli("--scenario_name", "pla_bend_stress_limit", "--reconstruct")
    assert r.returncode == 2
    assert "not of a pla_test_piece" in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.slow
def test_closed_loop_with_the_model_from_the_camera():
    from shaping.closed_loop import run_shaping

    sc = load_scenario(ROOT / "diagrams" / "shaping.yaml", "sponge_bend_z",
                       "{model_mesh: {from_camera: true}, camera: {depth_noise_std_at_1m: 0.0026}}")
    r = run_shaping(sc, "sponge_bend_z")
    rec = r["reconstruction"]
    assert rec["kind"] == "block"
    assert np.all(np.abs(rec["size_error"]) < 0.03)
    assert r["success"] == r["true_success"]
    assert r["final_true_error_m"] < 0.06


def test_sim_camera_back_projection_lands_on_the_rendered_surface():
    """The station's intrinsics are in the pixel-centre convention that
    perception back-projects with (Drake's VTK renders half a pixel off the
    principal point it is given): a box's top face comes back at its height."""
    from shaping.controller.perception import back_project

    mesh = objects.make_object_mesh("sponge", {}, target_nodes=300)
    g = compute_grasp(mesh, RigidTransform(CENTRE), GraspConfig())
    view = render(mesh.visual_nodes + CENTRE, mesh.visual_tris, (0.9, 0.8, 0.2, 1.0), g.X_WG, noise=None)
    p_C = back_project(view.depth, np.isfinite(view.depth) & (view.depth > 0), view.info)
    p_W = p_C @ view.X_WC.rotation().matrix().T + view.X_WC.translation()
    top = (np.abs(p_W[:, 2] - 0.375) < 0.003) & (np.abs(p_W[:, 0] - 0.6) < 0.04) & (np.abs(p_W[:, 1]) < 0.1)
    front = (np.abs(p_W[:, 0] - 0.65) < 0.003) & (np.abs(p_W[:, 2] - 0.35) < 0.02) & (np.abs(p_W[:, 1]) < 0.1)
    assert top.sum() > 1000 and front.sum() > 1000
    assert abs(np.median(p_W[top, 2]) - 0.375) < 1e-4
    assert abs(np.median(p_W[front, 0]) - 0.65) < 1e-4


def test_a_rod_held_bent_is_refused_as_the_loop_s_model():
    from shaping.controller.camera_model import controller_model

    view, _ = _rod_view(0.015, 0.5, bend_deg=70.0, towards=IMAGE_UP)
    rec = _rec(view)
    sc = load_scenario(None, None, "{object: {kind: foam_noodle, radius: 0.015, length: 0.5}}")
    with pytest.raises(ReconstructionError, match="held bent"):
        controller_model(rec, sc, view.X_WG)
    straight, _ = _rod_view(0.015, 0.5)
    rec = _rec(straight)
    mesh_O, mesh_W, grasp = controller_model(rec, sc, straight.X_WG)
    lo, hi = mesh_O.extent()
    assert hi[1] - lo[1] == pytest.approx(rec.length, rel=0.01)
    # the model's ends sit in the measured grippers: its holding boxes hold nodes on both sides
    from shaping.cell.grasp import holding_nodes

    held = holding_nodes(grasp, mesh_W.nodes)
    assert len(held["left"]) > 5 and len(held["right"]) > 5
