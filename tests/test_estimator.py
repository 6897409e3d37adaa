"""GripperPoses and FemShapeEstimator as systems: context, fixed inputs, outputs."""

import dataclasses

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from shaping.cell.config import Scenario
from shaping.controller.estimator import FemShapeEstimator, GripperPoses, ShapeCorrection
from shaping.cell.grasp import make_arms_plant
from shaping.cell.poses import SIDES


@pytest.fixture(scope="module")
def estimator(default_station):
    st = default_station
    return st, FemShapeEstimator(st.model_mesh, st.grasp, Scenario().estimator_material)


def test_gripper_poses_from_measured_joints(default_station):
    st = default_station
    sys = GripperPoses(make_arms_plant(Scenario().station.directives_file))
    ctx = sys.CreateDefaultContext()
    sys.GetInputPort("iiwa_left.position_measured").FixValue(ctx, st.q_grasp[:7])
    sys.GetInputPort("iiwa_right.position_measured").FixValue(ctx, st.q_grasp[7:])
    for side in SIDES:
        X = sys.GetOutputPort(f"X_WG_{side}").Eval(ctx)
        np.testing.assert_allclose(X.translation(), st.grasp.X_WG[side].translation(), atol=1e-5)
    sys.GetInputPort("iiwa_left.position_measured").FixValue(ctx, np.full(7, np.nan))
    assert np.isnan(sys.GetOutputPort("X_WG_left").Eval(ctx).translation()).all()


def test_a_nan_pose_gives_a_nan_shape_not_a_crash(estimator):
    st, est = estimator
    ctx = est.CreateDefaultContext()
    bad = RigidTransform()
    bad.set_translation([np.nan, 0.0, 0.0])
    est.GetInputPort("X_WG_left").FixValue(ctx, bad)
    est.GetInputPort("X_WG_right").FixValue(ctx, st.grasp.X_WG["right"])
    assert np.isnan(est.GetOutputPort("tet_positions").Eval(ctx)).all()
    assert "finite" in est.solution(ctx).error


def test_estimator_rest_and_displaced(estimator):
    st, est = estimator
    ctx = est.CreateDefaultContext()
    for side in SIDES:
        est.GetInputPort(f"X_WG_{side}").FixValue(ctx, st.grasp.X_WG[side])
    np.testing.assert_allclose(est.GetOutputPort("tet_positions").Eval(ctx).reshape(-1, 3), st.model_mesh.nodes,
                               atol=1e-9)
    assert est.GetOutputPort("von_mises_node").Eval(ctx).max() < 1.0
    Xr = st.grasp.X_WG["right"]
    X = RigidTransform(RollPitchYaw(0.0, np.pi / 10, 0.0).ToRotationMatrix() @ Xr.rotation(),
                       Xr.translation() + [0.0, 0.01, 0.0])
    est.GetInputPort("X_WG_right").FixValue(ctx, X)
    x = est.GetOutputPort("tet_positions").Eval(ctx).reshape(-1, 3)
    H = est.holding["right"]
    rel = X @ Xr.inverse()
    np.testing.assert_allclose(x[H], st.model_mesh.nodes[H] @ rel.rotation().matrix().T + rel.translation(),
                               atol=1e-12)
    np.testing.assert_allclose(x[est.holding["left"]], st.model_mesh.nodes[est.holding["left"]], atol=1e-12)
    vis = est.GetOutputPort("visual_positions").Eval(ctx).reshape(-1, 3)
    np.testing.assert_allclose(vis, st.model_mesh.visual_positions(x), atol=1e-12)
    assert est.GetOutputPort("von_mises_element").Eval(ctx).max() > 1e3


def test_correction_moves_its_nodes_and_the_rest_follows(estimator):
    st, est = estimator
    ctx = est.CreateDefaultContext()
    for side in SIDES:
        est.GetInputPort(f"X_WG_{side}").FixValue(ctx, st.grasp.X_WG[side])
    x0 = est.GetOutputPort("tet_positions").Eval(ctx).reshape(-1, 3).copy()
    nodes = st.model_mesh.nodes
    mid = np.flatnonzero(np.abs(nodes[:, 1] - nodes[:, 1].mean()) < 0.01)  # a slice across the middle
    held = est.holding["left"][:3]  # held nodes in a correction stay with their gripper
    corr = ShapeCorrection.translated_slice(np.concatenate([mid, held]), x0, [0.0, 0.0, 0.01])
    est.GetInputPort("correction").FixValue(ctx, corr)
    x = est.GetOutputPort("tet_positions").Eval(ctx).reshape(-1, 3)
    np.testing.assert_allclose(x[mid], x0[mid] + [0, 0, 0.01], atol=1e-12)
    np.testing.assert_allclose(x[held], x0[held], atol=1e-12)
    # Neighbours of the slice are dragged up part of the way, the grippers' ends not at all.
    near = np.flatnonzero((np.abs(nodes[:, 1] - nodes[:, 1].mean()) > 0.02) & (np.abs(nodes[:, 1] - nodes[:, 1].mean()) < 0.05))
    dz = x[near, 2] - x0[near, 2]
    assert (dz > 1e-3).all() and (dz < 0.01).all()
    assert est.GetOutputPort("von_mises_node").Eval(ctx).max() > 1e3
    with pytest.raises(ValueError, match="one position per node"):
        ShapeCorrection(np.array([1, 2]), np.zeros((1, 3)))
    est.GetInputPort("correction").FixValue(ctx, ShapeCorrection(np.array([10**6]), np.zeros((1, 3))))
    with pytest.raises(ValueError, match="out of range"):
        est.GetOutputPort("tet_positions").Eval(ctx)


def test_empty_holding_box_is_refused(default_station):
    st = default_station
    g = st.grasp
    far = dataclasses.replace(g, X_WG={**g.X_WG, "left": RigidTransform(g.X_WG["left"].rotation(), [5.0, 5.0, 5.0])})
    with pytest.raises(ValueError, match="left holding box contains no node"):
        FemShapeEstimator(st.model_mesh, far, Scenario().estimator_material)


def test_the_estimators_state_is_in_the_context(estimator):
    """Two contexts of one estimator do not share a solve or a warm start:
    each context's outputs depend only on its own inputs, whatever was
    evaluated in another, and a warm start changes the work, not the shape."""
    st, est = estimator
    # each gripper turned 0.3 rad about the vertical, in place: a bend
    X_bent = {s: RigidTransform(RollPitchYaw(0, 0, 0.3 if s == "left" else -0.3).ToRotationMatrix()
                                @ st.grasp.X_WG[s].rotation(), st.grasp.X_WG[s].translation()) for s in SIDES}
    a, b = est.CreateDefaultContext(), est.CreateDefaultContext()
    for s in SIDES:
        est.GetInputPort(f"X_WG_{s}").FixValue(a, st.grasp.X_WG[s])
        est.GetInputPort(f"X_WG_{s}").FixValue(b, X_bent[s])
    rest = est.GetOutputPort("tet_positions").Eval(a).copy()
    bent = est.GetOutputPort("tet_positions").Eval(b).copy()
    np.testing.assert_allclose(rest.reshape(-1, 3), st.model_mesh.nodes, atol=1e-6)
    assert np.abs(bent - rest).max() > 0.005
    # evaluating b did not touch a's cached solve, and a fresh context agrees with b
    np.testing.assert_array_equal(est.GetOutputPort("tet_positions").Eval(a), rest)
    c = est.CreateDefaultContext()
    for s in SIDES:
        est.GetInputPort(f"X_WG_{s}").FixValue(c, X_bent[s])
    np.testing.assert_allclose(est.GetOutputPort("tet_positions").Eval(c), bent, atol=1e-4)
    # a warm start from the shape itself: the same shape, with (almost) no work
    solution_a, solution_c = est.solution(a), est.solution(c)
    est.GetInputPort("warm_start").FixValue(c, bent)
    np.testing.assert_allclose(est.GetOutputPort("tet_positions").Eval(c), bent, atol=1e-4)
    # the new input is a new solve (timed in the Context's cache entry), in this context only
    assert est.solution(c) is not solution_c and np.isfinite(est.solution(c).solve_ms)
    assert est.solution(a) is solution_a
    assert est.GetOutputPort("solution").Eval(c).solve_ms == est.solution(c).solve_ms
    np.testing.assert_allclose(est.predict(X_bent)[0].ravel(), bent, atol=1e-4)  # predict: a pure function
