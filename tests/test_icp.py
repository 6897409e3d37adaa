"""CloudCorrection: alignment, correction of a wrong model, and the cases a
real camera produces (no cloud, a jump)."""

import dataclasses

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from shaping.cell.config import Scenario
from shaping.controller.estimator import FemShapeEstimator, ShapeCorrection
from shaping.cell.grasp import forward_kinematics
from shaping.cell.poses import SIDES
from shaping.cell.registration import SurfaceSampler, icp_align
from shaping.controller.cloud_fit import FitParams
from shaping.controller.correction import CloudCorrection, CorrectionParams, correct_shape
from shaping.controller.knn import knn
from shaping.cell.poses import apply_pose_step
from shaping.cell.signals import VisionStatus


@pytest.fixture(scope="module")
def model(default_station):
    st = default_station
    est = FemShapeEstimator(st.model_mesh, st.grasp, Scenario().estimator_material)
    X0 = forward_kinematics(st.arms_plant, st.arms_plant.CreateDefaultContext(), st.q_grasp)
    sampler = SurfaceSampler(st.model_mesh, CorrectionParams().surface_spacing)
    return st, est, X0, sampler


def _seen_cloud(st, sampler, x, keep=0.4, noise=0.0, seed=0):
    """Points of the surface of shape x that the camera faces (a synthetic cloud)."""
    pts, nrm = sampler.points_normals(st.model_mesh.visual_positions(x))
    facing = np.einsum("ij,ij->i", nrm, st.X_WC.translation() - pts) > 0
    rng = np.random.default_rng(seed)
    c = pts[facing][rng.random(facing.sum()) < keep]
    return c + noise * rng.standard_normal(c.shape)


def _predict(est):
    return lambda X, c: est.predict(X, c)[0]


def test_icp_recovers_a_known_rigid_offset(model):
    st, est, X0, sampler = model
    # a bent sponge: its curvature pins every direction (a flat box would slide along itself)
    X = apply_pose_step(X0, np.r_[0, -0.01, 0, 0, 0, np.radians(15), 0, 0.01, 0, 0, 0, -np.radians(15)])
    x, _ = est.predict(X)
    pts, nrm = sampler.points_normals(st.model_mesh.visual_positions(x))
    off = RigidTransform(RollPitchYaw(0.02, -0.015, 0.03), [0.006, -0.004, 0.005])
    cloud = _seen_cloud(st, sampler, x, noise=0.001)
    cloud = cloud @ off.rotation().matrix().T + off.translation()
    T, fit = icp_align(cloud, pts, nrm, CorrectionParams().align)
    residual = RigidTransform(T) @ off
    assert np.linalg.norm(residual.translation()) < 0.002
    assert residual.rotation().ToAngleAxis().angle() < np.radians(0.5)
    assert fit > 0.95


def _sagged(st, est, X0):
    x0, _ = est.predict(X0)
    nodes = st.model_mesh.nodes
    mid = np.flatnonzero(np.abs(nodes[:, 1] - nodes[:, 1].mean()) < 0.01)
    truth, _ = est.predict(X0, ShapeCorrection.translated_slice(mid, x0, [0, 0, -0.012]))  # it sags in the middle
    return x0, truth


def test_a_correction_brings_a_wrong_model_toward_the_truth(model):
    st, est, X0, sampler = model
    x0, truth = _sagged(st, est, X0)
    cloud = _seen_cloud(st, sampler, truth)
    r = correct_shape(x0, cloud, X0, st.model_mesh, est.holding, sampler, _predict(est), CorrectionParams())
    assert r.status == "corrected" and r.corrections >= 1
    assert r.initial_fitness < 0.8 <= r.fitness
    before = np.linalg.norm(x0 - truth, axis=1)
    after = np.linalg.norm(r.corrected - truth, axis=1)
    assert after.mean() < 0.6 * before.mean() and after.max() < 0.6 * before.max()


def test_the_papers_scheme_corrects_in_the_aligned_frame(model):
    """use_transform: the cloud is first aligned by ICP, and the corrected
    mesh matches the cloud after that alignment (eq. 28's T^-1 m~)."""
    st, est, X0, sampler = model
    x0, truth = _sagged(st, est, X0)
    cloud = _seen_cloud(st, sampler, truth)
    r = correct_shape(x0, cloud, X0, st.model_mesh, est.holding, sampler, _predict(est),
                      CorrectionParams(use_transform=True, fitness_threshold=0.9))
    assert r.corrections >= 1 and r.fitness >= 0.9
    back = r.X_MC.inverse()
    in_cloud = r.corrected @ back.rotation().matrix().T + back.translation()
    mid = np.abs(st.model_mesh.nodes[:, 1] - st.model_mesh.nodes[:, 1].mean()) < 0.03
    assert np.linalg.norm(in_cloud - truth, axis=1)[mid].mean() < 0.7 * np.linalg.norm(x0 - truth, axis=1)[mid].mean()


def test_a_slice_at_a_gripper_moves_that_grippers_particle(model):
    """Fig. 19: the model's left grasp sits 1.5 cm too low; the correction
    uses the left gripper's holding nodes, not a slice through them."""
    st, est, X0, sampler = model
    x0, _ = est.predict(X0)
    off = np.zeros((2, 3))
    off[0, 2] = 0.015
    truth, _ = est.predict(X0, ShapeCorrection(holding_offsets=off))
    cloud = _seen_cloud(st, sampler, truth)
    r = correct_shape(x0, cloud, X0, st.model_mesh, est.holding, sampler, _predict(est),
                      CorrectionParams(fitness_threshold=0.95))
    assert r.corrections >= 1
    assert np.linalg.norm(r.correction.holding_offsets[0]) > 0.005
    assert np.allclose(r.correction.holding_offsets[1], 0)


def test_no_cloud_keeps_the_prediction(model):
    st, est, X0, sampler = model
    x0, _ = est.predict(X0)
    for cloud in (np.zeros((0, 3)), np.random.default_rng(0).random((10, 3))):
        r = correct_shape(x0, cloud, X0, st.model_mesh, est.holding, sampler, _predict(est), CorrectionParams())
        assert r.status == "no_cloud" and r.corrections == 0
        assert r.corrected is x0 and r.X_MC.IsExactlyEqualTo(RigidTransform())


def test_a_jumping_icp_is_rejected(model):
    """The rendered flat sponge: point-to-plane ICP is singular along the
    faces and flies off; the jump is not applied."""
    from shaping.controller.perception import object_cloud
    from shaping.cell.images import depth_array, rgb_array

    st, est, X0, sampler = model
    ctx = st.diagram.CreateDefaultContext()
    for i, s in enumerate(SIDES):
        st.GetInputPort(f"iiwa_{s}.position").FixValue(ctx, st.q_grasp[7 * i:7 * i + 7])
    cloud, _ = object_cloud(rgb_array(st.GetOutputPort("camera.rgb_image").Eval(ctx)),
                            depth_array(st.GetOutputPort("camera.depth_image").Eval(ctx)), st.camera_info, st.X_WC,
                            None)
    x0, _ = est.predict(X0)
    pts, nrm = sampler.points_normals(st.model_mesh.visual_positions(x0))
    T, _ = icp_align(cloud, pts, nrm, CorrectionParams(method="point_to_plane", max_translation=0.01).align)
    r = correct_shape(x0, cloud, X0, st.model_mesh, est.holding, sampler, _predict(est),
                      CorrectionParams(use_transform=True))
    assert np.linalg.norm(r.X_MC.translation()) < 0.01  # whatever the raw ICP did, no jump came out
    if np.linalg.norm(T[:3, 3]) > 0.03:  # it did jump here (it does on this frame with Open3D 0.20)
        assert r.icp_rejected or r.status == "aligned"
    assert r.fitness > 0.95 and r.corrections == 0 and r.corrected is x0
    # A cloud 1.5 cm off with a 1 cm limit: the alignment is rejected and the
    # model is corrected against the cloud where the camera put it.
    lifted = _seen_cloud(st, sampler, x0) + [0.0, 0.0, 0.015]
    r = correct_shape(x0, lifted, X0, st.model_mesh, est.holding, sampler, _predict(est),
                      CorrectionParams(max_translation=0.01, use_transform=True))
    assert r.icp_rejected and r.X_MC.IsExactlyEqualTo(RigidTransform())
    assert r.corrections >= 1 and (r.corrected[:, 2] - x0[:, 2]).max() > 0.005


def test_the_system_outputs(model):
    st, est, X0, sampler = model
    x0, _ = est.predict(X0)
    sys = CloudCorrection(st.model_mesh, est.holding, lambda X, c, x0=None: est.predict(X, c, x0=x0)[0],
                        fem_for=est.fem_for, nu_reference=0.3, stress=lambda x, c: est.fem_for(c).stress(x)[0])
    ctx = sys.CreateDefaultContext()
    sys.GetInputPort("tet_positions").FixValue(ctx, x0.ravel())
    for s in SIDES:
        sys.GetInputPort(f"X_WG_{s}").FixValue(ctx, X0[s])
    sys.GetInputPort("point_cloud_W").FixValue(ctx, _seen_cloud(st, sampler, x0))
    q = sys.GetOutputPort("quality").Eval(ctx)
    assert q.fitness > 0.95 and q.corrections == 0 and isinstance(q.status, VisionStatus) and q.explained
    np.testing.assert_allclose(sys.GetOutputPort("corrected_positions").Eval(ctx), x0.ravel(), atol=1e-4)
    vm = sys.GetOutputPort("von_mises_element").Eval(ctx)
    assert vm.shape == (st.model_mesh.num_tets,) and np.isfinite(vm).all()
    assert np.linalg.norm(sys.GetOutputPort("X_MC").Eval(ctx).translation()) < 0.003
    # the object's cloud is the points the fit judged, with their neighbourhood for the observed error:
    # the same neighbours a search of them finds
    judged = sys.GetOutputPort("object_cloud_W").Eval(ctx)
    hood = sys.GetOutputPort("object_cloud_neighbourhood").Eval(ctx)
    assert 50 <= len(judged) <= FitParams().max_points and hood.describes(judged)
    np.testing.assert_array_equal(hood.knn, knn(judged, judged, FitParams().neighbours)[0])
    sys.GetInputPort("point_cloud_W").FixValue(ctx, np.zeros((0, 3)))  # no cloud: no neighbourhood
    assert len(sys.GetOutputPort("object_cloud_neighbourhood").Eval(ctx).points) == 0


def test_kept_corrections_are_tried_first_and_dropped_when_wrong(model):
    st, est, X0, sampler = model
    x0, truth = _sagged(st, est, X0)
    cloud = _seen_cloud(st, sampler, truth)
    first = correct_shape(x0, cloud, X0, st.model_mesh, est.holding, sampler, _predict(est), CorrectionParams())
    assert first.corrections >= 1 and not first.memory.empty
    # next iteration, same scene: the memory alone explains the cloud
    again = correct_shape(x0, cloud, X0, st.model_mesh, est.holding, sampler, _predict(est), CorrectionParams(),
                          memory=first.memory)
    assert again.memory_used and again.corrections == 0 and again.status == "kept"
    np.testing.assert_allclose(again.corrected, first.corrected, atol=1e-4)
    # the sag is gone (the cloud now shows the straight model): the memory is dropped
    straight = correct_shape(x0, _seen_cloud(st, sampler, x0), X0, st.model_mesh, est.holding, sampler,
                             _predict(est), CorrectionParams(), memory=first.memory)
    assert not straight.memory_used and straight.corrected is x0


def test_the_report_icp_is_taken_where_the_cloud_disagrees_and_measured_when_read(model, monkeypatch):
    """The least-squares correction's ICP is only reported (X_MC): it is
    taken on a run's first pass and where the cloud disagrees with the
    model (the fit fires: a camera moved by 8 mm shows as 8 mm), and where
    the cloud agrees with the model to within its noise the last one is
    carried in the fit's state. Taken, it is not measured in the pass: its
    alignment runs when X_MC is read (the report, after the run), once,
    and gives what measuring it in the pass gave. With the error taken in
    the cloud's frame (`use_transform`) the servo needs it in the frame: it
    is measured in every pass."""
    from shaping.cell import registration
    from shaping.controller import correction as correction_module
    from shaping.controller.cloud_fit import CloudFit

    st, est, X0, sampler = model
    bent = apply_pose_step(X0, np.r_[0, -0.01, 0, 0, 0, np.radians(15), 0, 0.01, 0, 0, 0, -np.radians(15)])
    x0, _ = est.predict(bent)
    calls = []
    real = registration.robust_align
    monkeypatch.setattr(registration, "robust_align", lambda *a, **k: calls.append(a) or real(*a, **k))
    fitter = CloudFit(st.model_mesh, est.holding, sampler, 0.3)

    def correct(cloud, state, p=CorrectionParams()):
        return correction_module.fit_shape(x0, cloud, bent, st.model_mesh, sampler, fitter,
                                           lambda X, c, x=None: est.predict(X, c, x0=x)[0], est.fem_for, p, state)

    cloud = _seen_cloud(st, sampler, x0, noise=0.0005, seed=3)
    first = correct(cloud, None)
    assert first.fit_passes == () and first.memory.icp is first.icp and not first.icp.measured and not calls
    X_first = first.X_MC  # read: measured now, once
    assert len(calls) == 1 and first.icp.measured and first.X_MC.IsExactlyEqualTo(X_first) and len(calls) == 1
    # what the pass would have measured: the same alignment of the same inputs (to the bit at the
    # controller's one thread; Open3D's parallel reductions differ in the last bits from call to call)
    few, targets, normals, align = calls[0]
    T_now, _, _ = real(few, targets, normals, align, evaluate=False)
    np.testing.assert_allclose(first.icp.matrix(), T_now, rtol=0, atol=1e-12)
    import open3d
    before = open3d.utility.get_max_threads()
    open3d.utility.set_max_threads(1)
    try:
        late = correction_module.fit_shape(x0, cloud, bent, st.model_mesh, sampler, fitter,
                                           lambda X, c, x=None: est.predict(X, c, x0=x)[0], est.fem_for,
                                           CorrectionParams(), None).icp
        T_one, _, _ = real(few, targets, normals, align, evaluate=False)
        np.testing.assert_array_equal(late.matrix(), T_one)
    finally:
        open3d.utility.set_max_threads(before)
    calls.clear()
    calls.append(None)
    assert len(few) == CorrectionParams().report_icp_points and align.icp_iterations == CorrectionParams().report_icp_iterations
    again = correct(cloud, first.memory)  # the cloud agrees: nothing to align
    assert again.icp is first.icp and again.X_MC.IsExactlyEqualTo(X_first) and len(calls) == 1
    moved = correct(cloud + [0.008, 0.0, 0.0], again.memory)  # the camera moved 8 mm along x
    assert moved.fit_passes and not moved.icp.measured and len(calls) == 1
    assert abs(np.linalg.norm(moved.X_MC.translation()) - 0.008) < 0.002 and len(calls) == 2
    framed = correct(cloud, first.memory, CorrectionParams(use_transform=True))  # the servo's error needs it
    assert framed.icp.measured and len(calls) == 3


def test_an_icp_measurement_is_a_value():
    """An IcpMeasurement copies as itself (Drake copies the abstract values
    it holds), pickles measured, says which of its two forms it was given
    wrongly, and hands each reader a transform of its own."""
    import copy
    import pickle

    from shaping.cell.registration import AlignParams, IcpMeasurement

    rng = np.random.default_rng(0)
    targets = rng.random((400, 3)) * [0.2, 0.1, 0.0]
    normals = np.tile([0.0, 0.0, 1.0], (400, 1))
    cloud = targets[:200] + [0.0, 0.0, 0.002]
    m = IcpMeasurement(inputs=(cloud, targets, normals, AlignParams(0.005, 0.02, 30, 0.03, 10.0, "point_to_plane")))
    assert copy.deepcopy(m) is m and not m.measured
    back = pickle.loads(pickle.dumps(m))
    assert m.measured and back.measured
    np.testing.assert_array_equal(back.matrix(), m.matrix())
    assert abs(m.matrix()[2, 3] + 0.002) < 2e-4  # the cloud 2 mm above the plane comes down to it
    with pytest.raises(ValueError):
        m.matrix()[0, 0] = 2.0  # read-only
    X = m.transform()
    X.set_translation([1.0, 2.0, 3.0])
    assert not m.transform().IsExactlyEqualTo(X)
    assert IcpMeasurement.identity().transform().IsExactlyEqualTo(RigidTransform())
    with pytest.raises(ValueError, match="one of them"):
        IcpMeasurement()
    with pytest.raises(ValueError, match="one of them"):
        IcpMeasurement(np.eye(4), inputs=(cloud, targets, normals, None))


def test_a_fresh_fit_does_not_solve_the_model_again(model):
    """A run's first least-squares pass starts from a fresh fit state (no
    loads, no offsets, the configured nu): with the estimator's own model
    that is the prediction as it is, and nothing is re-solved; a kept state
    (an offset learnt) is solved with once the estimator has not applied it."""
    from shaping.controller import correction as correction_module
    from shaping.controller.cloud_fit import CloudFit

    st, est, X0, sampler = model
    x0, _ = est.predict(X0)
    solves = []

    def predict(X, c, x=None):
        solves.append(c)
        return est.predict(X, c, x0=x)[0]

    fitter = CloudFit(st.model_mesh, est.holding, sampler, est.material.poissons_ratio)
    cloud = _seen_cloud(st, sampler, x0, noise=0.0005, seed=5)
    first = correction_module.fit_shape(x0, cloud, X0, st.model_mesh, sampler, fitter, predict, est.fem_for,
                                        CorrectionParams(), None)
    assert solves == [] and first.corrected is x0 and not first.memory_used
    kept = dataclasses.replace(first.memory, holding_offsets=np.array([[0.0, 0.0, 0.002], [0.0, 0.0, 0.0]]))
    again = correction_module.fit_shape(x0, cloud, X0, st.model_mesh, sampler, fitter, predict, est.fem_for,
                                        CorrectionParams(), kept)
    assert len(solves) == 1 and again.memory_used
