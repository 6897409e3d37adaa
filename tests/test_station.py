"""The simulated station: ports, grasp, constraints, camera, Meshcat."""

import cv2
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from shaping.cell.config import Keyframe, GripperDisplacement, Scenario, ScriptedMotion
from shaping.cell.loading import load_scenario
from shaping.cell.grasp import forward_kinematics
from shaping.cell.poses import SIDES
from shaping.cell.images import depth_array, rgb_array
from shaping.scripted import build_scripted_diagram
from shaping.cell.poses import look_at
from shaping.station import MakeStation

HARDWARE_PORTS = [
    "iiwa_left.position_measured", "iiwa_right.position_measured", "iiwa_left.position_commanded",
    "iiwa_left.velocity_estimated", "iiwa_left.torque_measured", "iiwa_left.torque_external",
    "camera.rgb_image", "camera.depth_image",
]


def test_ports_follow_the_naming_convention(default_station):
    d = default_station.diagram
    inputs = {d.get_input_port(i).get_name() for i in range(d.num_input_ports())}
    outputs = {d.get_output_port(i).get_name() for i in range(d.num_output_ports())}
    assert inputs == {"iiwa_left.position", "iiwa_right.position"}
    assert set(HARDWARE_PORTS) <= outputs
    # The only port beyond what hardware gives says it is simulation ground truth.
    extra = outputs - set(HARDWARE_PORTS) - {"iiwa_right.position_commanded", "iiwa_right.velocity_estimated",
                                              "iiwa_right.torque_measured", "iiwa_right.torque_external",
                                              "robot.fault"}
    assert extra == {"object.sim_ground_truth_positions"}


def test_held_at_rest_and_plant_mesh_differs_from_model(default_station):
    st = default_station
    assert abs(st.plant_mesh.num_nodes - 135) <= 14 and abs(st.model_mesh.num_nodes - 579) <= 58
    d = st.diagram
    ctx = d.CreateDefaultContext()
    d.GetInputPort("iiwa_left.position").FixValue(ctx, st.q_grasp[:7])
    d.GetInputPort("iiwa_right.position").FixValue(ctx, st.q_grasp[7:])
    truth0 = d.GetOutputPort("object.sim_ground_truth_positions").Eval(ctx).reshape(-1, 3)
    np.testing.assert_allclose(truth0, st.plant_mesh.nodes, atol=1e-12)
    Simulator(d, ctx).AdvanceTo(0.5)
    for side in SIDES:
        q = d.GetOutputPort(f"iiwa_{side}.position_measured").Eval(ctx)
        np.testing.assert_allclose(q, st.q_grasp[:7] if side == "left" else st.q_grasp[7:], atol=2e-3)
    # Scoring interpolates the plant's mesh at the model's nodes: exact at rest.
    np.testing.assert_allclose(st.truth_at_model_nodes(truth0), st.model_mesh.nodes, atol=1e-12)
    truth = d.GetOutputPort("object.sim_ground_truth_positions").Eval(ctx).reshape(-1, 3)
    # Light sponge under gravity, held at both ends: it barely sags.
    assert np.linalg.norm(truth - truth0, axis=1).max() < 0.005


def test_a_commanded_stretch_moves_the_held_vertices_with_the_grippers():
    scenario = load_scenario("diagrams/station.yaml", "sponge_stretch")
    diagram, cell, st, logs, _ = build_scripted_diagram(scenario)
    from shaping.sim.scoring import SimScoring

    scoring = SimScoring(scenario)
    sim = Simulator(diagram)
    sim.AdvanceTo(1.6)
    ctx = st.GetMyContextFromRoot(sim.get_context())
    q = np.concatenate([st.GetOutputPort(f"iiwa_{s}.position_measured").Eval(ctx) for s in SIDES])
    truth = st.GetOutputPort("object.sim_ground_truth_positions").Eval(ctx)
    # The grippers really moved 1 cm apart each (a 2 cm stretch) ...
    arms = cell.arms_plant
    X0 = forward_kinematics(arms, arms.CreateDefaultContext(), cell.q_grasp)
    X = forward_kinematics(arms, arms.CreateDefaultContext(), q)
    dl = X["left"].translation() - X0["left"].translation()
    dr = X["right"].translation() - X0["right"].translation()
    np.testing.assert_allclose(dl, [0, 0.01, 0], atol=1e-3)
    np.testing.assert_allclose(dr, [0, -0.01, 0], atol=1e-3)
    # ... and the held vertices followed them within 2 mm.
    assert scoring.grasp_tracking_error(q, truth) < 0.002
    # The free middle stretched less than the ends moved (it is elastic, not rigid).
    t = truth.reshape(-1, 3)
    mid = np.abs(scoring.plant_mesh.nodes[:, 1]) < 0.02
    assert np.abs(t[mid, 1] - scoring.plant_mesh.nodes[mid, 1]).max() < 0.004
    # The model-node interpolation of the truth sees the same stretch.
    tm = scoring.truth_at_model_nodes(truth)
    end = cell.model_mesh.nodes[:, 1] > 0.14
    assert np.median(tm[end, 1] - cell.model_mesh.nodes[end, 1]) == pytest.approx(0.01, abs=0.002)


def _project(points_W, X_WC, info):
    p_C = (points_W - X_WC.translation()) @ X_WC.rotation().matrix()
    u = info.focal_x() * p_C[:, 0] / p_C[:, 2] + info.center_x()
    v = info.focal_y() * p_C[:, 1] / p_C[:, 2] + info.center_y()
    return np.column_stack([u, v]), p_C[:, 2]


def test_camera_sees_the_object_where_the_geometry_says(default_station):
    st = default_station
    d = st.diagram
    ctx = d.CreateDefaultContext()
    d.GetInputPort("iiwa_left.position").FixValue(ctx, st.q_grasp[:7])
    d.GetInputPort("iiwa_right.position").FixValue(ctx, st.q_grasp[7:])
    rgb = rgb_array(d.GetOutputPort("camera.rgb_image").Eval(ctx))
    depth = depth_array(d.GetOutputPort("camera.depth_image").Eval(ctx))
    assert rgb.shape == (480, 640, 3) and depth.shape == (480, 640)
    info = st.camera_info
    assert (info.width(), info.height()) == (640, 480) and info.focal_x() == pytest.approx(615.0)
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    # The sponge's yellow (hue ~ 24 deg on OpenCV's 0-180 scale), saturated.
    mask = (np.abs(hsv[..., 0].astype(int) - 24) <= 6) & (hsv[..., 1] > 100) & (hsv[..., 2] > 60)
    # Antialiased green/brown edge pixels can be yellowish: open the mask.
    mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)).astype(bool)
    assert mask.sum() > 3000
    uv, z = _project(st.plant_mesh.nodes, st.X_WC, info)
    ys, xs = np.nonzero(mask)
    # Object pixels sit inside the projected object's bounding box ...
    assert xs.min() >= uv[:, 0].min() - 3 and xs.max() <= uv[:, 0].max() + 3
    assert ys.min() >= uv[:, 1].min() - 3 and ys.max() <= uv[:, 1].max() + 3
    # ... with valid depth in the object's range of distances.
    dz = depth[mask]
    assert np.isfinite(dz).mean() > 0.99
    assert z.min() - 0.01 <= np.median(dz) <= z.max() + 0.01
    # Grippers are green and visible.
    green = (np.abs(hsv[..., 0].astype(int) - 62) <= 10) & (hsv[..., 1] > 100)
    assert green.sum() > 1000


def test_look_at_builds_a_drake_camera_frame():
    X = look_at([1, 0, 0], [0, 0, 0])
    R = X.rotation().matrix()
    np.testing.assert_allclose(R[:, 2], [-1, 0, 0])  # z forward
    np.testing.assert_allclose(R[:, 1], [0, 0, -1])  # y down
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_meshcat_shows_the_deformed_object():
    from shaping.viewer import make_meshcat

    meshcat = make_meshcat()
    assert meshcat.web_url().startswith("http://localhost")
    d = MakeStation(Scenario(), meshcat)
    ctx = d.CreateDefaultContext()
    for side in SIDES:
        d.GetInputPort(f"iiwa_{side}.position").FixValue(ctx, d.GetOutputPort(f"iiwa_{side}.position_measured").Eval(ctx))
    d.ForcedPublish(ctx)
    from shaping.cell.compat import MESHCAT_DRAWS_DEFORMABLES

    # Drake 1.55+ draws the deformable body itself (tests/test_browser.py sees it yellow on the page);
    # before, the station draws it
    assert meshcat.HasPath("/object/plant_ground_truth") == (not MESHCAT_DRAWS_DEFORMABLES)
    assert meshcat.HasPath("/drake/visualizer/iiwa_left")


def test_unreachable_or_too_fast_motion_is_refused_before_moving():
    from shaping.scripted_motion import MotionError

    far = Scenario(scripted_motion=ScriptedMotion(keyframes=[
        Keyframe(time=1.0, left=GripperDisplacement(translation=[1.5, 0, 0]))]))
    with pytest.raises(MotionError, match="keyframe 0.*unreachable"):
        build_scripted_diagram(far)
    fast = Scenario(scripted_motion=ScriptedMotion(keyframes=[
        Keyframe(time=0.05, left=GripperDisplacement(rpy_deg=[40, 0, 0]))]))
    with pytest.raises(MotionError, match="rad/s.*space the keyframes"):
        build_scripted_diagram(fast)


def test_the_camera_sees_the_fine_visual_surface():
    """The plant renders the object's embedded visual mesh (a convoluted
    foam's egg-crate face), not its coarse tet surface: the rendered depth
    over the foam's top matches a ray cast of the fine surface, and not one
    of the tet mesh's boundary."""
    import numpy as np
    import open3d as o3d
    from pydrake.systems.analysis import Simulator

    from shaping.cell.loading import load_scenario
    from shaping.cell.mesh import barycentric_coordinates, boundary_triangles
    from shaping.cell.images import depth_array
    from shaping.sim.station import embedded_surface, sim_object_mesh

    from conftest import make_sim_cell

    sc = load_scenario(scenario_text="{object: {kind: convoluted_foam}, plant_mesh: {target_nodes: 135}, "
                                     "camera: {position: [0.6, 0.0, 1.1], look_at: [0.6, 0.0, 0.35]}, "
                                     "station: {gravity: false}}")
    st = make_sim_cell(sc)
    sim = Simulator(st.diagram)
    sim.Initialize()
    d = depth_array(st.GetOutputPort("camera.depth_image").Eval(sim.get_context()))
    h, w = d.shape
    v, u = np.mgrid[h // 2 - 20:h // 2 + 20, w // 2 - 60:w // 2 + 60]
    info, X_WC = st.camera_info, st.X_WC
    dirs_C = np.column_stack([(u.ravel() - info.center_x()) / info.focal_x(),
                              (v.ravel() - info.center_y()) / info.focal_y(), np.ones(u.size)])
    dirs_W = dirs_C @ X_WC.rotation().matrix().T

    def cast(verts, tris):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
        rays = np.hstack([np.tile(X_WC.translation(), (len(dirs_W), 1)), dirs_W]).astype(np.float32)
        return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()  # = z, as dirs_C has z = 1

    pm = st.plant_mesh
    fine = cast(pm.visual_nodes, pm.visual_tris)  # the object's own egg-crate surface
    coarse = cast(pm.nodes, boundary_triangles(pm.tets, pm.nodes))
    seen = d[v, u].ravel()
    assert np.isfinite(seen).all() and np.isfinite(fine).all()
    err_fine = np.sqrt(np.mean((seen - fine) ** 2))
    err_coarse = np.sqrt(np.mean((seen - coarse) ** 2))
    # whole, crests included (they used to be flattened onto a coarse tet surface by up to 12 mm)
    assert err_fine < 0.0005 and err_coarse > 3 * err_fine, (err_fine, err_coarse)
    # the plant's tets contain the whole visual surface, so embedding it (Drake's requirement: inside
    # the tets) moves no vertex by more than a hundredth of a mm
    pm_O = sim_object_mesh(sc)
    emb = embedded_surface(pm_O)
    assert np.abs(emb - pm_O.visual_nodes).max() < 5e-5
    _, wts = barycentric_coordinates(pm_O.nodes, pm_O.tets, emb)
    assert wts.min() > -1e-9


def _board_writer(path: str, count: int) -> None:
    from shaping.sim.status_publisher import StatusBoard

    board = StatusBoard(path, 2, create=False)
    for k in range(count):
        n = 40 + (k * 37) % 460  # lengths change every write, as a torn head would show
        board.write(k % 2, bytes([k % 251]) * n + n.to_bytes(2, "little"))
    board.close()


def test_the_status_board_never_hands_the_publisher_a_torn_or_empty_status():
    """The simulated robot's status board (sim/status_publisher.py) read
    while another process writes it as fast as it can: every read is
    nothing or a whole status one write made (non-empty, its length and its
    bytes agreeing), never a mix of two and never 0 bytes (a head written
    with struct.pack_into, which zero-fills it first, once put an empty
    message on the bus)."""
    import multiprocessing

    from shaping.sim.status_publisher import StatusBoard

    board = StatusBoard.create(2)
    try:
        writer = multiprocessing.get_context("spawn").Process(target=_board_writer, args=(str(board.path), 300_000))
        writer.start()
        reads = whole = 0
        while writer.is_alive() or reads == 0:
            for slot in (0, 1):
                data = board.read(slot)
                reads += 1
                if data is None:
                    continue
                assert len(data) >= 42, len(data)
                n = int.from_bytes(data[-2:], "little")
                assert len(data) == n + 2 and data[:n] == bytes([data[0]]) * n, (len(data), n)
                whole += 1
        writer.join()
        assert writer.exitcode == 0 and whole > 1000, (writer.exitcode, whole, reads)
    finally:
        board.close(unlink=True)
