"""The observed error (camera cloud vs the target's visible surface) and
the whole-cloud least-squares fit through the FEM, on synthetic clouds with
known answers."""

import numpy as np
import pytest

from shaping.controller.cloud_fit import CloudFit, FitParams, FitState, systematic_residual
from shaping.cell.config import MaterialConfig, Scenario
from shaping.controller.estimator import FemShapeEstimator, ShapeCorrection
from shaping.cell.grasp import forward_kinematics
from shaping.cell.poses import SIDES
from shaping.cell.registration import SurfaceSampler
from shaping.controller.observation import TargetView, default_threshold
from shaping.cell.poses import apply_pose_step

COMPRESS = np.r_[0, -0.02, 0, np.radians(15), 0, 0, 0, 0.02, 0, -np.radians(15), 0, 0]


@pytest.fixture(scope="module")
def cell(default_station):
    st = default_station
    est = FemShapeEstimator(st.model_mesh, st.grasp, Scenario().estimator_material)
    X0 = forward_kinematics(st.arms_plant, st.arms_plant.CreateDefaultContext(), st.q_grasp)
    sampler = SurfaceSampler(st.model_mesh, 0.004)
    return st, est, X0, sampler


def _seen(st, sampler, x, noise=0.0, seed=0):
    pts, nrm = sampler.points_normals(st.model_mesh.visual_positions(x))
    facing = np.einsum("ij,ij->i", nrm, st.X_WC.translation() - pts) > 0
    rng = np.random.default_rng(seed)
    return pts[facing] + noise * rng.standard_normal((facing.sum(), 3))


def _view(st, est, sampler, x):
    held = np.concatenate([est.holding[s] for s in SIDES])
    return TargetView(st.model_mesh, x, st.X_WC, held, *sampler.points_normals(st.model_mesh.visual_positions(x)),
                      image_size=(640, 480), intrinsics=st.camera_info)


def test_the_observed_error_measures_a_known_offset_through_noise(cell):
    st, est, X0, sampler = cell
    x, _ = est.predict(X0)
    view = _view(st, est, sampler, x)
    at_target = view.error(_seen(st, sampler, x, noise=0.0017))
    assert at_target.rms_m < 0.0006 and at_target.coverage > 0.9  # the noise, averaged down
    # the whole object 4 mm off along the camera's line of sight
    ray = st.X_WC.rotation().matrix()[:, 2]
    off = view.error(_seen(st, sampler, x, noise=0.0017) + 0.004 * ray)
    assert 0.0025 < off.rms_m < 0.0045
    # 3 cm off: the cloud no longer covers the target's surface
    assert view.error(_seen(st, sampler, x) + [0, 0, 0.03]).coverage < 0.3


def test_the_observed_error_takes_the_correction_s_neighbourhood_of_the_same_points(cell):
    """Given the cloud's own neighbourhood (what the correction made for the
    points its fit judges), the error smooths every point over those
    neighbours: the same number as a search of its own over all the
    points; given another cloud's, it searches its own; and the system's
    optional port does the same."""
    import copy
    import pickle

    from pydrake.common.value import AbstractValue

    from shaping.controller.knn import CloudNeighbourhood
    from shaping.controller.observation import ObservedErrorParams, ObservedShapeError

    st, est, X0, sampler = cell
    x, _ = est.predict(X0)
    ray = st.X_WC.rotation().matrix()[:, 2]
    cloud = _seen(st, sampler, x, noise=0.0017)[:1400] + 0.003 * ray
    hood = CloudNeighbourhood(cloud, 16)
    np.testing.assert_array_equal(hood.knn, CloudNeighbourhood(cloud.copy(), 16).knn)
    assert copy.deepcopy(hood) is hood and pickle.loads(pickle.dumps(hood)).describes(cloud)
    view = _view(st, est, sampler, x)
    every = TargetView(st.model_mesh, x, st.X_WC, np.concatenate([est.holding[s] for s in SIDES]),
                       *sampler.points_normals(st.model_mesh.visual_positions(x)), image_size=(640, 480),
                       intrinsics=st.camera_info, params=ObservedErrorParams(max_evaluated=len(cloud)))
    with_hood = view.error(cloud, hood)
    assert with_hood == every.error(cloud)  # every point smoothed over its own 16 nearest
    assert 0.002 < with_hood.rms_m < 0.004 and with_hood.coverage > 0.5
    other = CloudNeighbourhood(cloud[::-1].copy(), 16)
    assert view.error(cloud, other) == view.error(cloud)  # not this cloud's: ignored
    system = ObservedShapeError(view)
    ctx = system.CreateDefaultContext()
    system.GetInputPort("point_cloud_W").FixValue(ctx, AbstractValue.Make(cloud))
    np.testing.assert_array_equal(system.GetOutputPort("observed_error").Eval(ctx), view.error(cloud).as_vector())
    system.GetInputPort("cloud_neighbourhood").FixValue(ctx, AbstractValue.Make(hood))
    np.testing.assert_array_equal(system.GetOutputPort("observed_error").Eval(ctx), with_hood.as_vector())


def test_no_cloud_is_no_observation(cell):
    st, est, X0, sampler = cell
    x, _ = est.predict(X0)
    e = _view(st, est, sampler, x).error(np.zeros((0, 3)))
    assert not e.seen and np.isnan(e.rms_m) and e.points == 0


def test_the_default_threshold_joins_the_task_threshold_and_the_noise():
    t = default_threshold(0.05, 579, 0.0026, 0.8, 16)
    assert 0.05 / np.sqrt(579) < t < 0.05 / np.sqrt(579) + 0.0026 * 0.64 / 4 + 1e-12
    assert default_threshold(0.05, 579, 0.0, 0.8, 16) == pytest.approx(0.05 / np.sqrt(579))


def test_the_residual_split_measures_the_noise_on_the_data():
    rng = np.random.default_rng(1)
    g = np.stack(np.meshgrid(np.linspace(0, 0.2, 60), np.linspace(0, 0.1, 30)), -1).reshape(-1, 2)
    cloud = np.column_stack([g, np.zeros(len(g))])
    smooth = 0.002 * np.sin(cloud[:, 0] * 20)
    _, systematic, sigma = systematic_residual(cloud, smooth + 0.0015 * rng.standard_normal(len(g)), 16)
    assert sigma == pytest.approx(0.0015, rel=0.15)
    assert systematic == pytest.approx(np.sqrt(np.mean(smooth ** 2)), rel=0.15)


def test_the_fem_sensitivities_match_finite_differences(cell):
    st, est, X0, _ = cell
    X = apply_pose_step(X0, COMPRESS)
    x, _ = est.predict(X)
    n = len(x)
    held = np.concatenate([est.holding[s] for s in SIDES])
    free = np.setdiff1d(np.arange(n), held)
    B = np.zeros((3 * n, 1))
    B[3 * free + 2, 0] = 0.02
    G = est.fem.sensitivities(x, held, B, None, material=True, iterations=5)
    dx = (est.predict(X, ShapeCorrection(loads=B[:, 0].reshape(n, 3)), x0=x)[0] - x).ravel()
    # the solves are a few preconditioned CG iterations, directions for a fit: to 2 %
    assert np.linalg.norm(dx - G[:, 0]) < 0.02 * np.linalg.norm(dx)
    # nu by a central difference of +-0.01 (second order; a one-sided 0.001 moved the nodes by about
    # the solve's own 1e-5 m tolerance, and its result hung on the solver's state): to 5 %
    up, down = (est.predict(X, ShapeCorrection(poissons_ratio=0.3 + h), x0=x)[0] for h in (0.01, -0.01))
    dx = 0.5 * (up - down).ravel()
    assert np.linalg.norm(dx - 0.01 * G[:, 1]) < 0.05 * np.linalg.norm(dx)


def test_the_fit_identifies_nu_and_brings_the_model_to_the_object(cell):
    """The object is the same sponge with nu = 0.45 (the model says 0.3),
    compressed and bent; from a noisy view of its camera side the fit finds
    nu within 0.05 and the whole model (hidden side included) closer."""
    st, est, X0, sampler = cell
    X = apply_pose_step(X0, COMPRESS)
    truth = FemShapeEstimator(st.model_mesh, st.grasp, MaterialConfig(poissons_ratio=0.45)).predict(X)[0]
    cloud = _seen(st, sampler, truth, noise=0.0017)
    fit = CloudFit(st.model_mesh, est.holding, sampler, 0.3, FitParams(point_noise=0.0017))
    state = FitState.initial(5, 0.3)
    x = est.predict(X)[0]
    before = np.linalg.norm(x - truth)
    for _ in range(3):
        r = fit.fit(x, cloud, X, state, est.fem_for, lambda X_, c, x0=None: est.predict(X_, c, x0=x0)[0])
        x, state = r.x, r.state
    assert abs(state.nu_estimate - 0.45) < 0.05
    assert np.linalg.norm(x - truth) < 0.6 * before


def test_the_fit_finds_a_grasp_offset_and_leaves_a_matching_model_alone(cell):
    st, est, X0, sampler = cell
    x0, _ = est.predict(X0)
    fit = CloudFit(st.model_mesh, est.holding, sampler, 0.3, FitParams(point_noise=0.001, identify_material=False))
    pred = lambda X_, c, x0=None: est.predict(X_, c, x0=x0)[0]  # noqa: E731
    # the cloud agrees: nothing fires
    r = fit.fit(x0, _seen(st, sampler, x0, noise=0.001), X0, FitState.initial(5, 0.3), est.fem_for, pred)
    assert not r.fired and r.x is x0
    # the right grasp 6 mm low in the real cell
    off = np.zeros((2, 3))
    off[1, 2] = -0.006
    truth = est.predict(X0, ShapeCorrection(holding_offsets=off))[0]
    cloud = _seen(st, sampler, truth, noise=0.001)
    x, state = x0, FitState.initial(5, 0.3)
    for _ in range(3):
        r = fit.fit(x, cloud, X0, state, est.fem_for, pred)
        x, state = r.x, r.state
    assert r.accepted or not r.fired
    assert np.linalg.norm(x - truth) < 0.4 * np.linalg.norm(x0 - truth)


def test_the_fit_keeps_its_correspondences_for_a_small_move_and_searches_after_a_large_one(cell):
    """The fit's final residuals (its mismatch test, the sigma_e read's
    at_x) keep the correspondences searched at its start, the samples moved
    with the shape, where no node moved more than `research_distance`: the
    same point-to-plane residuals as a new search to within 0.1 mm RMS.
    A larger move is searched anew at the final shape."""
    st, est, X0, sampler = cell
    x0, _ = est.predict(X0)
    pred = lambda X_, c, x0=None: est.predict(X_, c, x0=x0)[0]  # noqa: E731
    seen = []
    for drop, research in ((0.6, 0.002), (6.0, 0.002), (0.6, 0.0)):
        off = np.zeros((2, 3))
        off[1, 2] = -1e-3 * drop  # the right grasp this much low in the real cell
        truth = est.predict(X0, ShapeCorrection(holding_offsets=off))[0]
        cloud = _seen(st, sampler, truth, noise=0.0005, seed=2)
        fit = CloudFit(st.model_mesh, est.holding, sampler, 0.3,
                       FitParams(point_noise=0.0005, identify_material=False, research_distance=research))
        sel = fit.fit_subset(len(cloud))
        judged = cloud if sel is None else cloud[sel]
        r = fit.fit(x0, cloud, X0, FitState.initial(5, 0.3), est.fem_for, pred)
        assert r.fired and r.accepted
        moved = np.linalg.norm(r.x - x0, axis=1).max()
        rr, k, nrm, _ = r.at_x
        fresh = fit.residuals(r.x, judged)[0]
        if moved <= research:  # kept: the moved samples' planes
            np.testing.assert_allclose(rr, np.einsum("ij,ij->i", nrm, judged - fit.S[k] @ r.x), atol=1e-12)
            assert np.sqrt(np.mean((rr - fresh) ** 2)) < 1e-4
        else:
            np.testing.assert_array_equal(rr, fresh)
        seen.append(moved <= research)
    assert seen == [True, False, False]


def test_a_fit_near_the_last_design_takes_it_and_lands_where_a_new_linearisation_does(cell, monkeypatch):
    """A fit whose passes start within fit_reuse_distance of the last
    design made with every parameter free (a sigma_e read's here), with
    the same FEM model, linearises nothing and lands within 0.1 mm (RMS
    over the nodes) of where a fit that linearises anew lands; with the
    reuse off it linearises every pass."""
    from shaping.controller.fem import CorotatedFem

    st, est, X0, sampler = cell
    X = apply_pose_step(X0, COMPRESS)
    truth = FemShapeEstimator(st.model_mesh, st.grasp, MaterialConfig(poissons_ratio=0.4)).predict(X)[0]
    cloud = _seen(st, sampler, truth, noise=0.0017)
    x = est.predict(X)[0]
    state = FitState.initial(5, 0.3)
    pred = lambda X_, c, x0=None: est.predict(X_, c, x0=x0)[0]  # noqa: E731
    made = []
    real = CorotatedFem.sensitivities
    monkeypatch.setattr(CorotatedFem, "sensitivities", lambda *a, **k: made.append(1) or real(*a, **k))

    def fitter(reuse):
        f = CloudFit(st.model_mesh, est.holding, sampler, 0.3, FitParams(point_noise=0.0017, fit_reuse_distance=reuse))
        f.uncertainty(x + [0.0, 0.0, 0.001], cloud, X, state, est.fem_for)  # a design made 1 mm from x, kept
        made.clear()
        return f

    reused = fitter(0.005).fit(x, cloud, X, state, est.fem_for, pred)
    assert made == [] and reused.fired and reused.accepted
    anew = fitter(0.0).fit(x, cloud, X, state, est.fem_for, pred)
    assert len(made) == len(anew.passes) >= 1
    n = len(x)
    assert np.linalg.norm(reused.x - anew.x) / np.sqrt(n) < 1e-4
    assert np.linalg.norm(reused.x - truth) < np.linalg.norm(x - truth)


def test_the_fit_recovers_a_known_slice_displacement(cell):
    """The object's middle slice sits 8 mm lower than the model says (as a
    sag would put it): fitted through the FEM, the model's whole mesh, the
    hidden underside included, comes most of the way to it."""
    st, est, X0, sampler = cell
    x0, _ = est.predict(X0)
    nodes = st.model_mesh.nodes
    mid = np.flatnonzero(np.abs(nodes[:, 1] - nodes[:, 1].mean()) < 0.01)
    truth, _ = est.predict(X0, ShapeCorrection.translated_slice(mid, x0, [0, 0, -0.008]))
    cloud = _seen(st, sampler, truth, noise=0.0017)
    fit = CloudFit(st.model_mesh, est.holding, sampler, 0.3, FitParams(point_noise=0.0017))
    pred = lambda X_, c, x0=None: est.predict(X_, c, x0=x0)[0]  # noqa: E731
    x, state = x0, FitState.initial(5, 0.3)
    for _ in range(3):
        r = fit.fit(x, cloud, X0, state, est.fem_for, pred)
        x, state = r.x, r.state
    assert np.linalg.norm(x - truth) < 0.4 * np.linalg.norm(x0 - truth)
    sag = (x - x0)[mid, 2]
    assert -0.010 < sag.mean() < -0.005  # the slice came down by about the 8 mm


def test_sigma_e_bounds_the_fitted_models_error_and_grows_with_what_the_camera_cannot_see(cell):
    """The posterior's sigma_e: after the fit of a sponge whose nu the model
    does not know, it bounds the corrected model's true error (hidden side
    included) without being vacuous; it falls as the camera sees more of
    the object (a third of the camera's side, the camera's side, all
    around); and a round rod seen all around keeps more of it than a
    sponge does (its twist about the axis moves no surface)."""
    from conftest import make_sim_cell
    from shaping.cell.loading import load_scenario

    st, est, X0, sampler = cell
    X = apply_pose_step(X0, COMPRESS)
    truth = FemShapeEstimator(st.model_mesh, st.grasp, MaterialConfig(poissons_ratio=0.45)).predict(X)[0]
    cloud = _seen(st, sampler, truth, noise=0.0017)
    fit = CloudFit(st.model_mesh, est.holding, sampler, 0.3, FitParams(point_noise=0.0017))
    x, state = est.predict(X)[0], FitState.initial(5, 0.3)
    pred = lambda X_, c, x0=None: est.predict(X_, c, x0=x0)[0]  # noqa: E731
    first = None
    for _ in range(3):
        r = fit.fit(x, cloud, X, state, est.fem_for, pred)
        first = first or r
        x, state = r.x, r.state
    err, sigma = np.linalg.norm(x - truth), fit.uncertainty(x, cloud, X, state, est.fem_for)
    assert err <= sigma <= 3 * err, (err, sigma)
    # the fit's own residuals at its x (what the correction hands on) give the same sigma, bit for bit
    assert fit.uncertainty(x, cloud, X, state, est.fem_for, r.at_x) == sigma
    # a fit that switched the material on the way hands on no sensitivities (they are the old model's)
    assert first.fired and first.state.nu_model != 0.3 and first.design is None
    # one whose loads pass ran at the material it ends with (the same cloud, the material held at the
    # model's: both passes run) hands on its last sensitivities, made a Gauss-Newton step from its x,
    # which give the sigma of a new linearisation to 2 %: every parameter's column, nu's too (the
    # loads pass leaves it zero, the material pass fills it)
    for identify in (True, False):
        f = CloudFit(st.model_mesh, est.holding, sampler, 0.3,
                     FitParams(point_noise=0.0017, identify_material=identify, material_switch=1.0))
        r = f.fit(est.predict(X)[0], cloud, X, FitState.initial(5, 0.3), est.fem_for, pred)
        assert r.fired and r.state.nu_model == 0.3 and r.design is not None, (r.fired, r.state.nu_model)
        G, scale, nl = r.design
        assert G.shape[1] == nl + 4 + identify and np.abs(G[:, nl:]).sum(axis=0).min() > 0  # offsets, nu
        # (a new linearisation: a fitter that has made none, which keeps nothing)
        fresh = CloudFit(st.model_mesh, est.holding, sampler, 0.3, f.params)
        anew = fresh.uncertainty(r.x, cloud, X, r.state, est.fem_for, r.at_x)
        reused = f.uncertainty(r.x, cloud, X, r.state, est.fem_for, r.at_x, r.design)
        assert np.isfinite(anew) and reused != anew and abs(reused - anew) < 0.02 * anew, (identify, reused, anew)
        # a read handed no design takes the one the fit made (kept: `kept_design`), as if it were handed it
        assert f.uncertainty(r.x, cloud, X, r.state, est.fem_for, r.at_x) == reused

    def views(station, estimator, smp):
        X_ = apply_pose_step(forward_kinematics(station.arms_plant, station.arms_plant.CreateDefaultContext(),
                                                station.q_grasp), COMPRESS)
        x_ = estimator.predict(X_)[0]
        pts, nrm = smp.points_normals(station.model_mesh.visual_positions(x_))
        facing = np.einsum("ij,ij->i", nrm, station.X_WC.translation() - pts) > 0
        third = facing & (pts[:, 1] < np.percentile(pts[:, 1], 33))
        f = CloudFit(station.model_mesh, estimator.holding, smp, 0.3, FitParams(point_noise=0.0017))
        rng = np.random.default_rng(0)
        return [f.uncertainty(x_, pts[sel] + 0.0017 * rng.standard_normal((sel.sum(), 3)), X_,
                              FitState.initial(5, 0.3), estimator.fem_for)
                for sel in (np.ones(len(pts), bool), facing, third)]

    around, side, third = views(st, est, sampler)
    assert around < side < third and third > 3 * side
    rod = make_sim_cell(load_scenario(scenario_text="{object: {kind: foam_noodle}}"))
    rod_est = FemShapeEstimator(rod.model_mesh, rod.grasp, Scenario().estimator_material)
    rod_around = views(rod, rod_est, SurfaceSampler(rod.model_mesh, 0.004))[0]
    assert rod_around > 1.3 * around


def test_a_sigma_read_takes_the_last_design_made_near_its_shape(cell):
    """A sigma_e read handed no design of a fit takes the last one made
    with the same FEM model where no node has moved by more than
    sensitivity_reuse_distance (5 mm) since, and makes and keeps a new one
    elsewhere: at the shape it was made at, the same sigma_e to the bit as
    a new linearisation; 2.5 mm of a pose step away, within 1 % of it; past
    the distance, or with another material's model, a new one."""
    st, est, X0, sampler = cell
    fp = FitParams(point_noise=0.0017)
    X1 = apply_pose_step(X0, COMPRESS)
    x1 = est.predict(X1)[0]
    cloud = _seen(st, sampler, x1, noise=0.0017)
    state = FitState.initial(5, 0.3)
    f = CloudFit(st.model_mesh, est.holding, sampler, 0.3, fp)

    def anew(x, X, fem_for=est.fem_for, s=state):  # a fitter that has made no design
        return CloudFit(st.model_mesh, est.holding, sampler, 0.3, fp).uncertainty(x, cloud, X, s, fem_for)

    s1 = f.uncertainty(x1, cloud, X1, state, est.fem_for)
    assert s1 == anew(x1, X1) and np.isfinite(s1)
    fem = est.fem_for(state.correction())
    assert f.kept_design(x1 + [0.0, 0.0, 0.0049], fem) is not None
    assert f.kept_design(x1 + [0.0, 0.0, 0.0051], fem) is None
    assert f.kept_design(x1, fem.with_material(fem.youngs_modulus, 0.35)) is None
    # the pose 5 % of that step on: the nodes 2.5 mm from x1 (sigma_e 0.12 % off a new linearisation)
    X2 = apply_pose_step(X0, 1.05 * np.asarray(COMPRESS))
    x2 = est.predict(X2)[0]
    moved = np.linalg.norm(x2 - x1, axis=1).max()
    assert 0.001 < moved < 0.005, moved
    s2, s2_new = f.uncertainty(x2, cloud, X2, state, est.fem_for), anew(x2, X2)
    assert s2 != s2_new and abs(s2 - s2_new) < 0.01 * s2_new, (s2, s2_new)
    # a whole step on (nodes over 5 mm away): a new design, kept from then on
    X3 = apply_pose_step(X0, 3.0 * np.asarray(COMPRESS))
    x3 = est.predict(X3)[0]
    assert np.linalg.norm(x3 - x1, axis=1).max() > 0.005
    assert f.uncertainty(x3, cloud, X3, state, est.fem_for) == anew(x3, X3)
    assert f.kept_design(x3, fem) is not None and f.kept_design(x1, fem) is None
