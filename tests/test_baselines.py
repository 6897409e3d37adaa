"""The field's baselines as servos on the same loop (`controller.method`):
each method's step on its own, each servo system on a synthetic world,
each method in the whole simulated diagram, and Yu et al.'s sustained
success measure."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform

from shaping.cell.config import ControllerConfig, ScenarioError
from shaping.cell.poses import SIDES, apply_pose_step, pose_step
from shaping.cell.signals import MotionStatus
from shaping.controller.baselines import (
    POSE_METRIC,
    BroydenServo,
    MakeServo,
    OpenLoopServo,
    damped_step,
)
from shaping.controller.servo import initial_window
from shaping.controller.stop_rules import step_bounds
from tests.test_servo import X0

ROOT = Path(__file__).resolve().parent.parent
N_NODES = 20


def _world(curvature: float):
    """A known smooth 'object': nodes move with the pose step through a
    saturating map (linear for small steps, bending by `curvature`), so a
    fixed interaction matrix is right only near where it was measured."""
    rng = np.random.default_rng(6)
    A = rng.standard_normal((3 * N_NODES, 12))
    base = rng.standard_normal(3 * N_NODES)
    s = 1.0 / curvature if curvature else np.inf

    def shape(dr):
        z = POSE_METRIC * dr
        return base + A @ (((np.tanh(z / s) * s) if np.isfinite(s) else z) / POSE_METRIC)

    def predict(X, *unused, **kw):
        dr = pose_step(X0, X)
        return shape(dr).reshape(-1, 3), np.full(N_NODES, 1e4 * np.linalg.norm(dr))

    def sensitivity(X, x, correction=None):  # the exact Jacobian, by central differences
        r, h = pose_step(X0, X), 1e-6
        return np.column_stack([(shape(r + h * e) - shape(r - h * e)) / (2 * h) for e in np.eye(12)])

    return predict, sensitivity


TARGET = np.r_[0.02, 0.0, 0.01, 0.0, 0.0, 0.1, 0.0, -0.02, 0.0, 0.05, 0.0, 0.0]


def _make(method, cfg, predict, sensitivity, target=TARGET, **kw):
    window, _ = initial_window(predict, X0, cfg, np.random.default_rng(0))
    X_target = apply_pose_step(X0, target)
    m_star = predict(X_target)[0]
    servo = MakeServo(method, m_star, window, cfg, predict=predict, observe=True, observed_threshold=0.002,
                      sensitivity=sensitivity, target_poses=X_target, **kw)
    return servo, X_target


def _drive(servo, predict, observed=(0.001, 0.9, 500), iterations=60):
    """The servo over the synthetic world, the arms making every step
    exactly; returns the final state and each commanded step."""
    ctx = servo.CreateDefaultContext()
    X, steps = X0, []

    def fix(m, vm, X, status):
        servo.GetInputPort("shape").FixValue(ctx, np.ravel(m))
        servo.GetInputPort("von_mises").FixValue(ctx, vm)
        for s in SIDES:
            servo.GetInputPort(f"X_WG_{s}").FixValue(ctx, X[s])
        servo.GetInputPort("motion_status").FixValue(ctx, AbstractValue.Make(MotionStatus(status)))
        servo.GetInputPort("observed_error").FixValue(ctx, list(observed))

    for _ in range(iterations):
        m, vm = predict(X)
        fix(m, vm, X, MotionStatus.REACHED)
        servo.CalcForcedUnrestrictedUpdate(ctx, ctx.get_mutable_state())
        st = servo.GetOutputPort("servo_state").Eval(ctx)
        if st.phase == "stopped":
            return st, steps
        # copies: Eval returns the output cache's storage, overwritten when it is recomputed
        goal = {s: RigidTransform(servo.GetOutputPort(f"X_WG_goal_{s}").Eval(ctx)) for s in SIDES}
        steps.append(pose_step(X, goal))
        X = goal
        fix(m, vm, X, MotionStatus.MOVING)
        servo.CalcForcedUnrestrictedUpdate(ctx, ctx.get_mutable_state())
    return servo.GetOutputPort("servo_state").Eval(ctx), steps


def test_the_damped_step_is_least_squares_where_the_matrix_is_well_posed_and_still_where_it_is_blind():
    rng = np.random.default_rng(0)
    J = rng.standard_normal((60, 12))
    r = rng.standard_normal(60)
    np.testing.assert_allclose(damped_step(J, r), np.linalg.lstsq(J, r, rcond=None)[0], rtol=2e-3, atol=1e-6)
    J[:, 4] = 0.0  # a pose direction the shape does not respond to (a rod's twist)
    z = damped_step(J, r)
    assert z[4] == 0.0 and np.isfinite(z).all()
    np.testing.assert_allclose(np.delete(z, 4), np.linalg.lstsq(np.delete(J, 4, 1), r, rcond=None)[0], rtol=2e-3)


@pytest.mark.parametrize("method", ["pca_servo", "model_jacobian", "broyden", "open_loop"])
def test_every_method_reaches_a_target_on_a_curved_world_and_claims_it(method):
    predict, sensitivity = _world(curvature=8.0)
    cfg = ControllerConfig(num_samples=15, error_threshold=1e-3, settle_time=0.0, method=method)
    servo, X_target = _make(method, cfg, predict, sensitivity)
    assert servo.method == method
    st, steps = _drive(servo, predict)
    assert st.stop_reason == "converged", (method, st.stop_reason, st.log.estimated_error_m)
    e = st.log.estimated_error_m
    assert e[-1] < 0.8e-3 < e[0]
    max_t, max_r = step_bounds(cfg, cfg.max_step_scale)
    for dr in steps:  # every step inside the hard step bounds, whatever the method proposed
        for i in (0, 6):
            assert np.linalg.norm(dr[i:i + 3]) <= max_t + 1e-9
            assert np.linalg.norm(dr[i + 3:i + 6]) <= max_r + 1e-9


def test_broydens_update_makes_the_matrix_explain_the_step_just_measured():
    """The secant condition: after a step dz with measured feature change
    ds, the updated J maps dz to ds exactly, and changes nothing
    orthogonal to dz."""
    predict, sensitivity = _world(curvature=8.0)
    cfg = ControllerConfig(num_samples=15, error_threshold=1e-3, settle_time=0.0, method="broyden")
    servo, _ = _make("broyden", cfg, predict, sensitivity)
    st, _ = _drive(servo, predict, iterations=3)
    b = st.method_state
    assert b.updates >= 1
    # one more step by hand: the model before, the measured change, the model after
    J0 = b.J.copy()
    X_before = st.window.X_last
    dz_pose = np.r_[0.004, -0.002, 0.001, 0.01, 0.0, -0.02, 0.0, 0.003, 0.002, 0.0, 0.02, 0.01]
    X_after = apply_pose_step(X_before, dz_pose)
    s_before = b.features.features(predict(X_before)[0])
    st2 = dataclasses.replace(st, method_state=dataclasses.replace(b, s_start=s_before))
    st2.window = dataclasses.replace(st.window)
    st2.window.push(predict(X_after)[0], X_after)
    servo._learn(st2)
    J1 = st2.method_state.J
    dz = POSE_METRIC * pose_step(X_before, X_after)
    ds = b.features.features(predict(X_after)[0]) - s_before
    np.testing.assert_allclose(J1 @ dz, ds, rtol=1e-9, atol=1e-12)
    other = np.linalg.svd(dz[None, :])[2][1:].T  # directions orthogonal to dz
    np.testing.assert_allclose(J1 @ other, J0 @ other, atol=1e-12)
    assert st2.method_state.updates == b.updates + 1


def test_open_loop_goes_to_the_target_poses_and_stops_there_when_it_cannot_claim():
    predict, sensitivity = _world(curvature=8.0)
    cfg = ControllerConfig(num_samples=15, error_threshold=1e-3, settle_time=0.0, method="open_loop")
    servo, X_target = _make("open_loop", cfg, predict, sensitivity)
    # the camera never agrees: the run goes all the way and stops open_loop_done, not a success
    st, steps = _drive(servo, predict, observed=(0.05, 0.9, 500))
    assert st.stop_reason == "open_loop_done"
    np.testing.assert_allclose(pose_step(st.goal, X_target), 0.0, atol=1e-9)  # at the target poses
    assert len(steps) >= 2  # in bounded steps (2 cm and more than 3 deg away)
    trans = [0, 1, 2, 6, 7, 8]
    np.testing.assert_allclose(np.sum(steps, axis=0)[trans], TARGET[trans], atol=1e-9)  # translations add up
    for dr in steps:  # straight there, no detour: every step along the way to the target
        assert dr[trans] @ TARGET[trans] > 0.999 * np.linalg.norm(dr[trans]) * np.linalg.norm(TARGET[trans])


def test_open_loop_needs_target_poses_and_model_jacobian_the_sensitivities():
    predict, sensitivity = _world(curvature=0.0)
    cfg = ControllerConfig(num_samples=15)
    window, _ = initial_window(predict, X0, cfg, np.random.default_rng(0))
    m_star = predict(X0)[0]
    with pytest.raises(ValueError, match="target's gripper poses"):
        OpenLoopServo(m_star, window, cfg)
    with pytest.raises(ValueError, match="pose sensitivities"):
        MakeServo("model_jacobian", m_star, window, cfg)
    with pytest.raises(ScenarioError, match="unknown controller.method 'magic'"):
        MakeServo("magic", m_star, window, cfg)
    with pytest.raises(ScenarioError, match="controller.method 'magic' is not one of pca_servo, model_jacobian"):
        ControllerConfig(method="magic").check()


def test_the_models_pose_sensitivities_match_its_finite_differences():
    """dx/dr of the real FEM estimator (holding nodes moved rigidly, the rest
    through the tangent) against central differences of its solves."""
    from shaping.cell.config import Scenario
    from shaping.cell.model import MakeCellModel
    from shaping.controller.diagram import MakeEstimator

    sc = Scenario()
    est = MakeEstimator(sc, MakeCellModel(sc))
    X = apply_pose_step(MakeCellModel(sc).X_WG(), np.r_[0.01, 0, 0.005, 0, 0.05, 0, -0.01, 0, 0, 0, 0, 0.05])
    x, _ = est.predict(X)
    J = est.pose_sensitivities(X, x)
    assert J.shape == (x.size, 12)
    h = 1e-4
    for j in (0, 4, 8, 11):  # translations and rotations of both grippers
        d = np.zeros(12)
        d[j] = h
        fd = (est.predict(apply_pose_step(X, d), x0=x)[0] - est.predict(apply_pose_step(X, -d), x0=x)[0]).ravel()
        fd /= 2 * h
        assert np.linalg.norm(J[:, j] - fd) < 0.01 * np.linalg.norm(fd), j


def test_sustained_success_needs_every_sample_of_the_last_second_under_the_threshold():
    from shaping.sim.scoring import GroundTruthMonitor

    g = GroundTruthMonitor.__new__(GroundTruthMonitor)
    g.time_s, g.sample_error_m = [], []
    assert g.sustained(0.05) is None  # nothing sampled: no verdict
    g.time_s = [0.0, 0.4, 0.8, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7]
    g.sample_error_m = [0.2, 0.09, 0.06, 0.04, 0.04, 0.04, 0.04, 0.04, 0.04]
    assert g.sustained(0.05) is False  # 0.06 at 0.8 s is inside the last second (0.7-1.7 s)
    g.sample_error_m[2] = 0.049
    assert g.sustained(0.05) is True  # 0.09 at 0.4 s is before it
    g.sample_error_m[-1] = np.nan
    assert g.sustained(0.05) is False


@pytest.mark.parametrize("method", ["model_jacobian", "broyden", "open_loop"])
def test_each_baseline_shapes_the_default_sponge_in_the_simulated_cell(method):
    """The whole diagram with the baseline as its servo: the same camera,
    correction and stop test; a claim is true, and Yu et al.'s measure is
    the report's own samples judged."""
    from shaping.cell.loading import load_scenario
    from shaping.closed_loop import run_shaping
    sc = load_scenario(ROOT / "diagrams" / "shaping.yaml", "sponge_bend_z",
                       scenario_text="{controller: {method: %s}}" % method)
    r = run_shaping(sc, progress=False)
    assert r["method"] == method
    assert r["stop_reason"] == "converged" and r["success"] and r["true_success"], r["stop_reason"]
    assert r["final_true_error_m"] < 0.8 * r["error_threshold_m"]
    t, e = (np.asarray(r["true_error_samples"][k]) for k in ("time_s", "error_m"))
    assert t[-1] == pytest.approx(r["sim_time_s"] + r["scoring_hold_s"], abs=1e-6)
    assert r["true_success_sustained"] == bool((e[t >= t[-1] - 1.0 - 1e-9] <= r["error_threshold_m"]).all())
