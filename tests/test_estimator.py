"""GripperPoses and FemShapeEstimator as systems: context, fixed inputs, outputs."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from shaping.config import Scenario
from shaping.estimator import FemShapeEstimator, GripperPoses
from shaping.grasp import SIDES, make_arms_plant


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
        X = sys.GetOutputPort(f"X_WE_{side}").Eval(ctx)
        np.testing.assert_allclose(X.translation(), st.grasp.X_WG[side].translation(), atol=1e-5)
    sys.GetInputPort("iiwa_left.position_measured").FixValue(ctx, np.full(7, np.nan))
    with pytest.raises(ValueError, match="NaN"):
        sys.GetOutputPort("X_WE_left").Eval(ctx)


def test_estimator_rest_and_displaced(estimator):
    st, est = estimator
    ctx = est.CreateDefaultContext()
    for side in SIDES:
        est.GetInputPort(f"X_WE_{side}").FixValue(ctx, st.grasp.X_WG[side])
    np.testing.assert_allclose(est.GetOutputPort("tet_positions").Eval(ctx).reshape(-1, 3), st.model_mesh.nodes,
                               atol=1e-9)
    assert est.GetOutputPort("von_mises_node").Eval(ctx).max() < 1.0
    Xr = st.grasp.X_WG["right"]
    X = RigidTransform(RollPitchYaw(0.0, np.pi / 10, 0.0).ToRotationMatrix() @ Xr.rotation(),
                       Xr.translation() + [0.0, 0.01, 0.0])
    est.GetInputPort("X_WE_right").FixValue(ctx, X)
    x = est.GetOutputPort("tet_positions").Eval(ctx).reshape(-1, 3)
    H = est.holding["right"]
    rel = X @ Xr.inverse()
    np.testing.assert_allclose(x[H], st.model_mesh.nodes[H] @ rel.rotation().matrix().T + rel.translation(),
                               atol=1e-12)
    np.testing.assert_allclose(x[est.holding["left"]], st.model_mesh.nodes[est.holding["left"]], atol=1e-12)
    vis = est.GetOutputPort("visual_positions").Eval(ctx).reshape(-1, 3)
    np.testing.assert_allclose(vis, st.model_mesh.visual_positions(x), atol=1e-12)
    assert est.GetOutputPort("von_mises_element").Eval(ctx).max() > 1e3
