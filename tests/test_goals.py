"""Goal shapes: read from files and refused with the file and the problem
named, fitted by the model (the reachable shape closest to the goal), and
judged by the camera against the goal itself."""

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from shaping.cell.config import ScenarioError
from shaping.cell.goal import GoalError, GoalShape, load_goal, read_mesh_surface, read_point_cloud
from shaping.cell.grasp import target_poses
from shaping.cell.loading import load_scenario
from shaping.cell.mesh import write_vtk
from shaping.cell.model import MakeCellModel
from shaping.cell.poses import SIDES, pose_step
from shaping.cell.registration import SurfaceSampler
from shaping.cell.signals import StopReason
from shaping.controller.diagram import MakeEstimator
from shaping.controller.observation import GoalView
from shaping.controller.target import plan_goal

ROOT = Path(__file__).resolve().parent.parent
TASK = (ROOT / "diagrams" / "shaping.yaml", "sponge_bend_z")


@pytest.fixture(scope="module")
def model():
    """The default task's cell, its estimator, and the model's own shape at
    the task's target poses as a goal (a shape the model can reach exactly)."""
    sc = load_scenario(*TASK)
    cell = MakeCellModel(sc)
    est = MakeEstimator(sc, cell)
    X = target_poses(cell.grasp, sc.target)
    x = est.predict(X)[0]
    pts, _ = SurfaceSampler(cell.model_mesh, 0.004, seed=3).points_normals(cell.model_mesh.visual_positions(x))
    return sc, cell, est, X, x, pts


def _ply(path: Path, pts: np.ndarray) -> Path:
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    return path


def _target(**kw):
    return load_scenario(scenario_text="{target: %s}" % ("{" + ", ".join(f"{k}: '{v}'" for k, v in kw.items()) + "}")
                         ).target


def test_each_point_cloud_format_reads_the_same_points(tmp_path, model):
    pts = model[5]
    np.save(tmp_path / "g.npy", pts)
    _ply(tmp_path / "g.ply", pts)
    o3d.io.write_point_cloud(str(tmp_path / "g.pcd"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    for name in ("g.npy", "g.ply", "g.pcd"):
        np.testing.assert_allclose(read_point_cloud(tmp_path / name), pts, atol=1e-6, err_msg=name)


def test_a_mesh_goal_is_sampled_on_its_surface_the_same_way_every_time(tmp_path, model):
    sc, cell, _, _, x, _ = model
    mesh = cell.model_mesh
    surface = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.visual_positions(x)),
                                        o3d.utility.Vector3iVector(mesh.visual_tris))
    for name in ("g.obj", "g.stl", "g.ply"):
        if name.endswith(".stl"):
            surface.compute_triangle_normals()
        o3d.io.write_triangle_mesh(str(tmp_path / name), surface)
        a, b = read_mesh_surface(tmp_path / name), read_mesh_surface(tmp_path / name)
        np.testing.assert_array_equal(a, b)
        assert len(a) > 1000
        # every sample lies on the deformed surface
        d = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a)).compute_point_cloud_distance(
            o3d.geometry.PointCloud(o3d.utility.Vector3dVector(surface.sample_points_uniformly(200000).points)))
        assert np.max(d) < 0.003, name
    write_vtk(tmp_path / "g.vtk", x, mesh.tets)
    tet = read_mesh_surface(tmp_path / "g.vtk")  # a tet mesh: its boundary
    lo, hi = x.min(axis=0), x.max(axis=0)
    assert (tet >= lo - 1e-9).all() and (tet <= hi + 1e-9).all() and len(tet) > 500


def test_a_goal_in_the_cameras_frame_is_placed_with_the_cameras_pose(tmp_path, model):
    sc, cell, _, _, _, pts = model
    X_WC = cell.X_WC
    X_CW = X_WC.inverse()
    np.save(tmp_path / "c.npy", pts @ X_CW.rotation().matrix().T + X_CW.translation())
    goal = load_goal(_target(point_cloud=tmp_path / "c.npy", frame="camera"), X_WC, sc.object.position)
    np.testing.assert_allclose(goal.points_W, pts, atol=1e-9)


@pytest.mark.parametrize("make, message", [
    (lambda d: d / "none.ply", "does not exist"),
    (lambda d: d, "is a directory"),
    (lambda d: (np.save(d / "e.npy", np.zeros((0, 3))), d / "e.npy")[1], "holds no points"),
    (lambda d: (np.save(d / "n.npy", np.full((500, 3), np.nan)), d / "n.npy")[1], "not finite"),
    (lambda d: (np.save(d / "f.npy", np.random.default_rng(0).random((50, 3))), d / "f.npy")[1],
     "needs at least 300"),
    (lambda d: (np.save(d / "s.npy", np.zeros((500, 2))), d / "s.npy")[1], "shape \\(k, 3\\)"),
    (lambda d: ((d / "b.ply").write_text("not a ply\n"), d / "b.ply")[1], "not a PLY file"),
    (lambda d: ((d / "b.npy").write_bytes(b"\x00\x01garbage"), d / "b.npy")[1], "not a NumPy array"),
    (lambda d: ((d / "g.xyz").write_text("1 2 3\n"), d / "g.xyz")[1], "PLY, PCD or NPY"),
])
def test_bad_goal_files_are_refused_naming_the_file_and_the_problem(tmp_path, model, make, message):
    sc, cell = model[0], model[1]
    path = make(tmp_path)
    with pytest.raises(GoalError, match=message) as e:
        load_goal(_target(point_cloud=path), cell.X_WC, sc.object.position)
    assert str(path) in str(e.value)
    assert isinstance(e.value, ScenarioError)  # bad input: exit 2, as a bad scenario


def test_a_goal_out_of_the_arms_reach_is_refused(tmp_path, model):
    sc, cell, pts = model[0], model[1], model[5]
    np.save(tmp_path / "mm.npy", pts * 1000.0)  # in millimetres
    with pytest.raises(GoalError, match="reach .* m from where the object is held.*millimetres"):
        load_goal(_target(point_cloud=tmp_path / "mm.npy"), cell.X_WC, sc.object.position)


def test_targets_are_one_kind_and_an_overlays_target_replaces_the_scenarios():
    s = load_scenario(*TASK, "{target: {point_cloud: g.ply}}")
    assert s.target.point_cloud.endswith("g.ply") and not any(s.target.left.translation)  # not merged
    with pytest.raises(ScenarioError, match="goal shape .* or gripper displacements"):
        load_scenario(scenario_text="{target: {mesh: g.obj, left: {translation: [0, 0.01, 0]}}}")
    with pytest.raises(ScenarioError, match="one goal shape at a time"):
        load_scenario(scenario_text="{target: {mesh: g.obj, point_cloud: g.ply}}")
    with pytest.raises(ScenarioError, match="target.frame must be world or camera"):
        load_scenario(scenario_text="{target: {mesh: g.obj, frame: robot}}")


def test_the_target_fit_recovers_the_poses_of_a_goal_the_model_made(model):
    sc, cell, est, X_true, x_true, pts = model
    # a partial goal too: only the points facing the camera
    eye = cell.X_WC.translation()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    _, seen = pc.hidden_point_removal(eye, 100.0)
    for goal in (GoalShape("point_cloud", "whole", pts), GoalShape("point_cloud", "one view", pts[np.asarray(seen)])):
        plan = plan_goal(cell, est.predict, goal, np.radians(5), [cell.X_WG()], 0.004)
        assert plan.accepted, plan.detail
        d = pose_step(X_true, plan.X_WG)
        assert np.abs(d[[0, 1, 2, 6, 7, 8]]).max() < 1e-3, (goal.source, d)  # within 1 mm
        assert np.degrees(np.abs(d[[3, 4, 5, 9, 10, 11]])).max() < 1.0, (goal.source, d)  # and 1 degree
        assert plan.goal_fit_residual_m < 2e-4
        # e (eq. 28) of m* against the goal's own shape: well under the 0.05 threshold (0.4 mm a node)
        assert np.linalg.norm(plan.m_star - x_true) < 0.02


def test_a_goal_the_model_cannot_take_is_refused_with_its_residual(model):
    sc, cell, est, _, x, pts = model
    c = pts.mean(axis=0)
    fat = c + (pts - c) * np.array([1.0, 1.0, 1.6])  # 60 % thicker: no pose of the grippers does that
    plan = plan_goal(cell, est.predict, GoalShape("point_cloud", "fat.ply", fat), np.radians(5), [cell.X_WG()],
                     0.003, max_nfev=15)
    assert plan.refused == StopReason.TARGET_UNREACHABLE
    assert "fat.ply" in plan.detail and "mm RMS from it" in plan.detail and plan.goal_fit_residual_m > 0.003


def test_the_camera_is_judged_against_the_goal_itself(model):
    sc, cell, _, X, x, pts = model
    view = GoalView(pts, cell.X_WC, lambda p: np.zeros(len(p), bool))
    eye = cell.X_WC.translation()
    seen = pts[np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).hidden_point_removal(
        eye, 100.0)[1])]
    on = view.error(seen)
    assert on.rms_m < 2e-4 and on.coverage > 0.95
    # the object 5 mm off the goal along the camera's view: the error says so; a sliver of it covers little
    off = view.error(seen + 0.005 * (seen.mean(axis=0) - eye) / np.linalg.norm(seen.mean(axis=0) - eye))
    assert 0.003 < off.rms_m < 0.006
    sliver = view.error(seen[seen[:, 1] > np.quantile(seen[:, 1], 0.8)])
    assert sliver.coverage < 0.4
    assert not view.error(np.zeros((0, 3))).seen  # no cloud, no observation


def test_the_loop_shapes_the_object_to_a_goal_point_cloud(tmp_path, model):
    from shaping.closed_loop import run_shaping

    path = _ply(tmp_path / "goal.ply", model[5])
    r = run_shaping(load_scenario(*TASK, "{target: {point_cloud: %s}}" % path), "goal")
    assert r["goal_kind"] == "point_cloud" and r["goal_source"] == str(path)
    assert r["goal_fit_residual_m"] < 2e-4
    assert r["success"] and r["true_success"], (r["stop_reason"], r["final_true_error_m"])
    assert r["final_goal_distance_m"] <= r["observed_error_threshold_m"]
    assert r["true_error_measure"].startswith("the goal's points")
    assert r["final_true_error_m"] < 0.05 / np.sqrt(r["model_nodes"])  # the surface within e's per-node RMS


def test_an_unreachable_goal_stops_before_anything_moves(tmp_path, model):
    from shaping.closed_loop import run_shaping

    pts = model[5]
    c = pts.mean(axis=0)
    path = _ply(tmp_path / "fat.ply", c + (pts - c) * np.array([1.0, 1.0, 1.6]))
    r = run_shaping(load_scenario(*TASK, "{target: {point_cloud: %s}, controller: {num_samples: 4}}" % path), "fat")
    assert r["stop_reason"] == "target_unreachable" and not r["success"] and r["iterations"] == 0
    assert "fat.ply" in r["stop_detail"] and r["goal_fit_residual_m"] > r["observed_error_threshold_m"]


TEACH = ("{scripted_motion: {keyframes: [{time: 2.0, left: {translation: [0, -0.01, 0.01], rpy_deg: [0, 0, 12]}, "
         "right: {translation: [0, 0.01, 0.01], rpy_deg: [0, 0, -12]}}]}, camera: {depth_noise_std_at_1m: 0.0026}}")


def test_a_taught_goal_round_trips_teach_then_shape_to_it(tmp_path):
    """Teach a bend in simulation (keyframes, the camera's fused cloud, the
    measured poses, the plant's true shape for scoring), then shape the
    object to it from rest: the claim holds on ground truth, eq. 28 against
    the taught shape itself."""
    import yaml

    from shaping.closed_loop import run_shaping
    from shaping.teach import teach

    written = teach(load_scenario(scenario_text=TEACH), tmp_path / "bend.ply")
    meta = yaml.safe_load((tmp_path / "bend.yaml").read_text())
    assert meta["points_file"] == "bend.ply" and meta["frame"] == "world" and set(meta["gripper_poses"]) == {
        "left", "right"}
    assert meta["ground_truth_file"] == "bend.sim_ground_truth.npy" and written["points"] > 2000
    r = run_shaping(load_scenario(scenario_text="{target: {taught: %s}, camera: {depth_noise_std_at_1m: 0.0026}}"
                                  % (tmp_path / "bend.yaml")), "taught")
    assert r["goal_kind"] == "taught" and r["true_error_measure"].startswith("eq. 28 against the goal")
    assert r["success"] and r["true_success"], (r["stop_reason"], r["final_true_error_m"])
    assert r["final_true_error_m"] <= 0.05 and r["final_goal_distance_m"] <= r["observed_error_threshold_m"]


def test_the_teach_command_refuses_bad_input_with_exit_2(tmp_path, capsys):
    from shaping.teach import main

    scenario = str(ROOT / "diagrams" / "shaping.yaml")
    assert main(["--scenario_file", scenario, "--scenario_name", "sponge_bend_z", "--out", str(tmp_path / "g.ply")]) == 2
    assert "scripted_motion keyframes" in capsys.readouterr().err  # a target scenario: nothing says where to move
    scripted = str(ROOT / "diagrams" / "station.yaml")
    assert main(["--scenario_file", scripted, "--scenario_name", "sponge_bend_twist", "--out", str(tmp_path / "g.txt")]) == 2
    assert "PLY" in capsys.readouterr().err


def test_m_star_is_refitted_when_the_camera_identifies_another_material(model):
    """GoalRefit: the first material the fit names is the plan's own; a
    different one refits m* through the model with that material, and the
    loads of every iteration do not."""
    import dataclasses

    from shaping.controller.cloud_fit import FitState
    from shaping.controller.target import GoalRefit

    sc, cell, est, X, x, pts = model
    plan = plan_goal(cell, est.predict, GoalShape("point_cloud", "g", pts), np.radians(5), [cell.X_WG()], 0.004)
    refit = GoalRefit(cell, plan, est.predict, 0.01, max_nfev=8)
    ctx = refit.CreateDefaultContext()

    def tick(memory):
        refit.GetInputPort("shape_memory").FixValue(ctx, memory)
        refit.CalcForcedUnrestrictedUpdate(ctx, ctx.get_mutable_state())
        return ctx.get_abstract_state(0).get_value()

    np.testing.assert_array_equal(refit.GetOutputPort("target_shape").Eval(ctx), plan.m_star.ravel())
    first = FitState.initial(5, 0.3)
    assert tick(first).refits == 0  # the model's own material: nothing to refit
    assert tick(dataclasses.replace(first, holding_offsets=np.full((2, 3), 1e-3))).refits == 0  # not a material
    st = tick(dataclasses.replace(first, nu_estimate=0.45, nu_model=0.45))
    assert st.refits == 1 and st.nu == 0.45
    m_new = refit.GetOutputPort("target_shape").Eval(ctx)
    assert 1e-4 < np.linalg.norm(m_new - plan.m_star.ravel()) < 0.05  # m* moved with the material, still near
    # the new m* is the model with nu = 0.45 at the refitted poses
    from shaping.controller.estimator import ShapeCorrection

    np.testing.assert_allclose(est.predict(st.X_WG, ShapeCorrection(poissons_ratio=0.45))[0].ravel(), m_new, atol=1e-5)


def test_teaching_by_sliders_drives_the_arms_through_the_qp_to_the_sliders_poses(tmp_path, monkeypatch, capsys):
    """The sliders (starting at the scenario's displacements) move the
    grippers; the arms follow through the QP; the recorded goal's gripper
    poses are where the sliders say (the recording at a set sim time, as
    scripts do; the button: the next test). A frame in which perception
    finds no object (here the first) is named and replaced by the next."""
    import yaml

    import shaping.controller.perception as perception
    from shaping.cell.goal import read_taught
    from shaping.teach import teach_with_sliders
    from shaping.viewer import make_meshcat

    calls, object_cloud = [], perception.object_cloud

    def first_frame_lost(*args):
        calls.append(1)
        if len(calls) == 1:
            raise perception.PerceptionError("only 0 coloured pixels between the grippers: is the object in view?")
        return object_cloud(*args)

    monkeypatch.setattr(perception, "object_cloud", first_frame_lost)

    sc = load_scenario(scenario_text="{target: {left: {translation: [0, -0.01, 0], rpy_deg: [0, 0, 8]}, "
                                     "right: {translation: [0, 0.01, 0], rpy_deg: [0, 0, -8]}}}")
    meshcat = make_meshcat()
    teach_with_sliders(sc, tmp_path / "s.ply", meshcat, record_after_s=3.0, frames=2)
    goal = read_taught(tmp_path / "s.yaml")
    want = target_poses(MakeCellModel(sc).grasp, sc.target)
    d = pose_step(want, goal.X_WG)
    assert np.abs(d[[0, 1, 2, 6, 7, 8]]).max() < 0.002 and np.degrees(np.abs(d[[3, 4, 5, 9, 10, 11]])).max() < 0.5
    assert "Record" not in meshcat.GetButtonNames() and not meshcat.GetSliderNames()  # the UI is taken down
    assert yaml.safe_load((tmp_path / "s.yaml").read_text())["frames_fused"] == 2 and len(calls) == 3
    assert "teach: a frame without the object (only 0 coloured pixels" in capsys.readouterr().err


def test_the_record_button_records_where_the_user_moved_the_sliders(tmp_path):
    """As a browser would: a websocket client moves the sliders and clicks
    "Record" (Meshcat's own messages) while the arms follow in real time;
    the goal is recorded at the sliders' poses, after the click."""
    import threading
    import time

    import msgpack
    from websockets.sync.client import connect

    from shaping.cell.config import GripperDisplacement, TargetConfig
    from shaping.cell.goal import read_taught
    from shaping.target_picker import slider_name
    from shaping.teach import RECORD, teach_with_sliders
    from shaping.viewer import make_meshcat

    sc = load_scenario(scenario_text="{}")
    meshcat = make_meshcat()
    moves = {("left", "y"): -1.2, ("left", "yaw"): 6.0, ("right", "y"): 0.8, ("right", "z"): 0.5}
    clicked, url = threading.Event(), meshcat.web_url().replace("http", "ws")

    def browser():  # Meshcat's methods belong to the main thread: the user comes over the websocket
        with connect(url) as ws:
            shown = set()
            while RECORD not in shown:  # what the page shows: the sliders, then the button
                msg = msgpack.unpackb(ws.recv(timeout=60))
                if msg.get("type") == "set_control":
                    shown.add(msg["name"])
            assert all(slider_name(side, axis) in shown for side, axis in moves)
            for (side, axis), v in moves.items():
                ws.send(msgpack.packb({"type": "slider", "name": slider_name(side, axis), "value": v}))
            time.sleep(5.0)  # the arms follow at 2 cm/s
            ws.send(msgpack.packb({"type": "button", "name": RECORD}))
            clicked.set()
            time.sleep(0.5)

    thread = threading.Thread(target=browser, daemon=True)
    thread.start()
    teach_with_sliders(sc, tmp_path / "b.ply", meshcat, frames=2, timeout_s=120.0)
    thread.join(5.0)
    assert clicked.is_set()  # recorded on the click, not before it
    goal = read_taught(tmp_path / "b.yaml")
    disp = {s: GripperDisplacement() for s in SIDES}
    for (side, axis), v in moves.items():
        if axis in "xyz":
            disp[side].translation["xyz".index(axis)] = v / 100.0
        else:
            disp[side].rpy_deg[("roll", "pitch", "yaw").index(axis)] = v
    want = target_poses(MakeCellModel(sc).grasp, TargetConfig(left=disp["left"], right=disp["right"]))
    d = pose_step(want, goal.X_WG)
    assert np.abs(d[[0, 1, 2, 6, 7, 8]]).max() < 0.002 and np.degrees(np.abs(d[[3, 4, 5, 9, 10, 11]])).max() < 0.5
    assert RECORD not in meshcat.GetButtonNames()


def test_the_fitted_poses_are_solved_warm_when_rest_is_too_far():
    """A stretched goal's fitted poses may have no equilibrium reachable
    from rest in the solver's iterations while the fit's own small steps
    found one: the plan's solve falls back to the fit's last shape (a
    taught noodle stretch and the S-shaped noodle were refused 'no
    equilibrium' before)."""
    from shaping.controller.fem import FemError
    from shaping.controller.target import solve_at

    calls = []

    def predict(X, correction, x0):
        calls.append(x0)
        if x0 is None:
            raise FemError("did not converge from rest")
        return x0 + 1.0, np.zeros(3)

    x, _ = solve_at(predict, {}, None, np.zeros((2, 3)))
    np.testing.assert_array_equal(x, np.ones((2, 3)))
    assert calls[0] is None and calls[1] is not None  # from rest first: where that works nothing changes
    with pytest.raises(FemError):
        solve_at(predict, {}, None, None)
