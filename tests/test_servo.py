"""The PCA shape servo: pure functions on synthetic data, then the system."""

import dataclasses

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RollPitchYaw

from shaping.cell.config import ControllerConfig
from shaping.cell.poses import SIDES
from shaping.cell.poses import apply_pose_step, bound_step, gripper_distance, pose_step
from shaping.cell.signals import VisionStatus, MotionStatus, ShapeQuality
from shaping.controller.servo import (
    DataWindow,
    PcaServo,
    control_step,
    initial_window,
    inverse_interaction,
    pca,
    sample_poses,
    shape_error,
)

X0 = {"left": RigidTransform(RollPitchYaw(0.1, 0.2, 0.3), [0.6, 0.15, 0.35]),
      "right": RigidTransform(RollPitchYaw(-0.2, 0.1, 0.0), [0.6, -0.15, 0.35])}


def test_pose_step_round_trip():
    rng = np.random.default_rng(0)
    dr = rng.uniform(-0.2, 0.2, 12)
    X1 = apply_pose_step(X0, dr)
    np.testing.assert_allclose(pose_step(X0, X1), dr, atol=1e-12)
    for s in SIDES:  # rotations are about the grasp point, in the world frame
        np.testing.assert_allclose(X1[s].translation() - X0[s].translation(), dr[:3] if s == "left" else dr[6:9])


def test_bound_step_keeps_direction_and_limits():
    dr = np.r_[0.03, 0, 0, 0, 0, 0.2, 0, 0.01, 0, 0, 0, 0]
    b = bound_step(dr, 0.01, np.radians(3))
    assert np.linalg.norm(b[:3]) <= 0.01 + 1e-12 and np.linalg.norm(b[3:6]) <= np.radians(3) + 1e-12
    np.testing.assert_allclose(b / np.linalg.norm(b), dr / np.linalg.norm(dr))
    small = 1e-4 * dr
    np.testing.assert_allclose(bound_step(small, 0.01, 0.05), small)


def _linear_world(rng, n3=300):
    """Shapes that depend linearly on the pose: m = m0 + A r (3n x 12)."""
    A = rng.standard_normal((n3, 12))
    m0 = rng.standard_normal(n3)
    return m0, A


def test_pca_and_inverse_interaction_recover_a_known_linear_map():
    rng = np.random.default_rng(1)
    m0, A = _linear_world(rng)
    R = rng.uniform(-0.05, 0.05, (12, 19))  # 19 poses (D = 18)
    M = m0[:, None] + A @ R
    p = pca(M, 12)
    assert p.cumulative()[11] == pytest.approx(1.0, abs=1e-9)  # rank 12 data: 12 components explain all
    S = p.U.T @ (M - p.mean[:, None])
    L_inv = inverse_interaction(S, np.diff(R, axis=1))
    # The true inverse: s = U^T A r  =>  r = (U^T A)^-1 s
    np.testing.assert_allclose(L_inv, np.linalg.inv(p.U.T @ A), rtol=1e-6, atol=1e-8)
    with pytest.raises(ValueError, match="pose steps"):
        inverse_interaction(S, np.diff(R, axis=1)[:, :-1])
    with pytest.raises(ValueError, match="D >= 1"):
        pca(M[:, :1], 3)


def test_explained_variance_ranks_components():
    rng = np.random.default_rng(2)
    basis = np.linalg.qr(rng.standard_normal((200, 3)))[0]
    M = basis @ (np.diag([10.0, 3.0, 1.0]) @ rng.standard_normal((3, 40)))
    p = pca(M, 3)
    assert (np.diff(p.explained) <= 1e-12).all()
    assert p.explained[0] > 0.8 and p.cumulative()[2] == pytest.approx(1.0)


def test_control_step_points_downhill():
    """On a linear world with an exact L^-1 the step moves the shape 1/n of
    the way to the target; the error falls."""
    rng = np.random.default_rng(3)
    m0, A = _linear_world(rng)
    R = rng.uniform(-0.05, 0.05, (12, 19))
    M = m0[:, None] + A @ R
    p = pca(M, 12)
    L_inv = inverse_interaction(p.U.T @ (M - p.mean[:, None]), np.diff(R, axis=1))
    r, r_star = np.zeros(12), rng.uniform(-0.05, 0.05, 12)
    m_star = m0 + A @ r_star
    errors = []
    for _ in range(30):
        m = m0 + A @ r
        errors.append(shape_error(m, m_star))
        r = r + control_step(m, m_star, p, L_inv, np.ones(12), n=4)
    assert all(b < a for a, b in zip(errors, errors[1:]))
    np.testing.assert_allclose(errors[1] / errors[0], 0.75, rtol=1e-6)  # exactly 1/n of the way per step
    assert errors[-1] < 1e-3 * errors[0]


def test_window_slides():
    rng = np.random.default_rng(4)
    M = rng.standard_normal((30, 4))
    w = DataWindow(M.copy(), rng.standard_normal((12, 3)), X0)
    X1 = apply_pose_step(X0, np.full(12, 0.01))
    w.push(np.ones(30), X1)
    np.testing.assert_allclose(w.M[:, :3], M[:, 1:])
    np.testing.assert_allclose(w.M[:, 3], 1.0)
    np.testing.assert_allclose(w.dR[:, 2], 0.01, atol=1e-12)
    assert w.X_last is X1


def test_samples_respect_spans_and_stretch():
    rng = np.random.default_rng(5)
    poses = sample_poses(X0, 50, rng, 0.02, np.radians(10), 0.005)
    d0 = gripper_distance(X0)
    for X in poses:
        dr = pose_step(X0, X)
        assert abs(gripper_distance(X) - d0) <= 0.005 + 1e-12
        assert np.abs(dr[[0, 1, 2, 6, 7, 8]]).max() <= 0.02 + 1e-12
    with pytest.raises(ValueError, match="sample_max_stretch"):
        sample_poses(X0, 5, rng, 0.5, 0.0, 1e-9, max_tries=50)


def _fake_predictor(n_nodes=20, stress_scale=1e4):
    """A smooth, known 'model': nodes move linearly with the pose step,
    stress grows with the step size."""
    rng = np.random.default_rng(6)
    A = rng.standard_normal((3 * n_nodes, 12))
    base = rng.standard_normal(3 * n_nodes)

    def predict(X):
        dr = pose_step(X0, X)
        return (base + A @ dr).reshape(-1, 3), np.full(n_nodes, stress_scale * np.linalg.norm(dr))

    return predict


def test_initial_window_discards_overstressed_samples():
    cfg = ControllerConfig(num_samples=13, von_mises_limit=2.5e3)
    seen = []
    base = _fake_predictor()

    def predict(X):
        x, vm = base(X)
        seen.append(vm.max())
        return x, vm

    window, discarded = initial_window(predict, X0, cfg, np.random.default_rng(0))
    assert window.M.shape == (60, 14) and window.dR.shape == (12, 13)
    assert discarded > 0 and sum(v > cfg.von_mises_limit for v in seen) == discarded
    np.testing.assert_allclose(window.M[:, -1], predict(X0)[0].ravel())  # it ends at the current pose
    with pytest.raises(ValueError, match="von Mises"):
        initial_window(predict, X0, ControllerConfig(num_samples=13, von_mises_limit=1.0),
                       np.random.default_rng(0))


def _servo(cfg, predict, target_dr, **kw):
    window, _ = initial_window(predict, X0, cfg, np.random.default_rng(0))
    m_star = predict(apply_pose_step(X0, target_dr))[0]
    return PcaServo(m_star, window, cfg, predict=predict, **kw), m_star


def _fix(servo, ctx, m, vm, X, status):
    servo.GetInputPort("shape").FixValue(ctx, np.ravel(m))
    servo.GetInputPort("von_mises").FixValue(ctx, vm)
    for s in SIDES:
        servo.GetInputPort(f"X_WG_{s}").FixValue(ctx, X[s])
    servo.GetInputPort("motion_status").FixValue(ctx, AbstractValue.Make(MotionStatus(status)))


def _run_until_stopped(servo, predict, observed_e, ticks, each=None, moving_between=False):
    """Measures the model's shape at the arms' poses, ticks the servo and
    makes its step exactly (the arms at its goal), until it stops or
    `ticks` run out; `each(state, ctx, m)` after every step it made. The
    last servo state, and the poses the arms were last at."""
    from shaping.controller.diffik import MOVING, REACHED

    ctx = servo.CreateDefaultContext()
    X = X0
    for _ in range(ticks):
        m, vm = predict(X)
        _fix(servo, ctx, m, vm, X, REACHED)
        servo.GetInputPort("observed_error").FixValue(ctx, [observed_e, 0.9, 500])
        _tick(servo, ctx)
        st = servo.GetOutputPort("servo_state").Eval(ctx)
        if st.phase == "stopped":
            break
        if each is not None:
            each(st, ctx, m)
        X = {s: RigidTransform(servo.GetOutputPort(f"X_WG_goal_{s}").Eval(ctx)) for s in SIDES}
        if moving_between:
            _fix(servo, ctx, m, vm, X, MOVING)
    return st, X


def _tick(servo, ctx):
    """One periodic update of the servo, applied to its context."""
    servo.CalcForcedUnrestrictedUpdate(ctx, ctx.get_mutable_state())


def _run_servo(observed=None, max_blind=10, iterations=40):
    """Drives a servo over the fake model; `observed(i)` gives the observed
    error vector fed at measurement i (None: the camera is off)."""
    from shaping.controller.diffik import MOVING, REACHED

    cfg = ControllerConfig(num_samples=15, error_threshold=1e-3, settle_time=0.0)
    predict = _fake_predictor()
    target_dr = np.r_[0.01, 0, 0, 0, 0, 0.02, 0, -0.01, 0, 0, 0, 0]
    servo, m_star = _servo(cfg, predict, target_dr, observe=observed is not None, observed_threshold=0.002,
                           min_coverage=0.5, max_blind=max_blind)
    ctx = servo.CreateDefaultContext()
    X = X0
    errors = []
    for i in range(iterations):
        m, vm = predict(X)
        _fix(servo, ctx, m, vm, X, REACHED)
        if observed is not None:
            servo.GetInputPort("observed_error").FixValue(ctx, observed(i))
        _tick(servo, ctx)
        st = servo.GetOutputPort("servo_state").Eval(ctx)
        if st.phase == "stopped":
            break
        X = {s: servo.GetOutputPort(f"X_WG_goal_{s}").Eval(ctx) for s in SIDES}
        errors.append(st.log.estimated_error_m[-1])
        _fix(servo, ctx, m, vm, X, MOVING)
        _tick(servo, ctx)
    return st, errors


def test_success_needs_the_camera_to_see_the_object_at_the_target():
    # the camera agrees (observed error under its threshold, good coverage): converged
    st, _ = _run_servo(lambda i: [0.001, 0.9, 500])
    assert st.stop_reason == "converged" and st.log.estimated_error_m[-1] < 0.8e-3
    # the camera sees the object off the target: the model converges, the run does not
    st, _ = _run_servo(lambda i: [0.01, 0.9, 500], iterations=60)
    assert st.stop_reason != "converged" and min(st.log.estimated_error_m) < 0.8e-3
    # too little of the target's visible surface is covered: not converged either
    st, _ = _run_servo(lambda i: [0.001, 0.2, 500], iterations=60)
    assert st.stop_reason != "converged"
    # blind: no cloud at all, never converged; stopped after max_blind in a row
    st, _ = _run_servo(lambda i: [np.nan, 0.0, 0], max_blind=5)
    assert st.stop_reason == "no_observation" and len(st.log.estimated_error_m) == 5 and all(st.log.blind)
    # a blind spell shorter than max_blind does not stop it, and it converges once it sees again
    st, _ = _run_servo(lambda i: [np.nan, 0.0, 0] if 2 <= i < 6 else [0.001, 0.9, 500], max_blind=5)
    assert st.stop_reason == "converged" and sum(st.log.blind) == 4
    # the camera off: the model's convergence is reported as such, never as success
    st, _ = _run_servo(None)
    assert st.stop_reason == "model_converged"


def test_servo_system_steps_toward_the_target_and_stops_converged():
    from shaping.controller.diffik import MOVING, REACHED

    cfg = ControllerConfig(num_samples=15, error_threshold=1e-3, settle_time=0.0)
    predict = _fake_predictor()
    target_dr = np.r_[0.01, 0, 0, 0, 0, 0.02, 0, -0.01, 0, 0, 0, 0]
    servo, m_star = _servo(cfg, predict, target_dr, observe=True, observed_threshold=0.002)
    errors = []

    def each(st, ctx, m):
        if st.iteration > 1:  # the window's newest shape is the one just measured
            np.testing.assert_allclose(servo.GetOutputPort("last_shape").Eval(ctx), np.ravel(m))
        errors.append(st.log.estimated_error_m[-1])

    st, _ = _run_until_stopped(servo, predict, 0.001, 40, each=each, moving_between=True)
    assert st.stop_reason == "converged"
    assert st.log.estimated_error_m[-1] < 0.8e-3  # under the threshold with the convergence margin
    assert errors[-1] < 0.1 * errors[0]


def test_servo_stops_on_stress_fault_and_budget():
    from shaping.controller.diffik import REACHED

    predict = _fake_predictor(stress_scale=1e4)
    target_dr = np.r_[0.02, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
    # stress: the look-ahead refuses a step the model says crosses the limit
    cfg = ControllerConfig(num_samples=13, von_mises_limit=30.0, sample_translation=0.001, sample_rotation_deg=0.1)
    servo, _ = _servo(cfg, predict, target_dr)
    ctx = servo.CreateDefaultContext()
    m, vm = predict(X0)
    _fix(servo, ctx, m, vm, X0, REACHED)
    _tick(servo, ctx)
    st = servo.GetOutputPort("servo_state").Eval(ctx)
    assert st.stop_reason == "stress_limit" and st.iteration == 0
    for s in SIDES:  # stopped: the goal is where the arms are
        assert servo.GetOutputPort(f"X_WG_goal_{s}").Eval(ctx).IsExactlyEqualTo(X0[s])
    # fault: a NaN shape
    servo, _ = _servo(ControllerConfig(num_samples=13), predict, target_dr)
    ctx = servo.CreateDefaultContext()
    _fix(servo, ctx, np.full_like(m, np.nan), vm, X0, REACHED)
    _tick(servo, ctx)
    assert servo.GetOutputPort("servo_state").Eval(ctx).stop_reason == "fault"
    # budget (where it ends: the return to the best measurement is tested on its own)
    servo, _ = _servo(ControllerConfig(num_samples=13, max_iterations=1, settle_time=0.0, return_to_best=False),
                      predict, target_dr)
    ctx = servo.CreateDefaultContext()
    _fix(servo, ctx, m, vm, X0, REACHED)
    _tick(servo, ctx)
    X1 = {s: servo.GetOutputPort(f"X_WG_goal_{s}").Eval(ctx) for s in SIDES}
    m1, vm1 = predict(X1)
    _fix(servo, ctx, m1, vm1, X1, REACHED)
    _tick(servo, ctx)
    st = servo.GetOutputPort("servo_state").Eval(ctx)
    assert st.stop_reason == "max_iterations" and st.iteration == 1


def test_servo_refuses_mismatched_sizes():
    predict = _fake_predictor()
    window, _ = initial_window(predict, X0, ControllerConfig(num_samples=13), np.random.default_rng(0))
    with pytest.raises(ValueError, match="coordinates"):
        PcaServo(np.zeros(9), window, ControllerConfig(num_samples=13))
    with pytest.raises(ValueError, match="stop reason"):
        PcaServo(np.zeros(60), window, ControllerConfig(num_samples=13), stop_reason="tired")


def test_no_success_while_the_camera_contradicts_the_model():
    """The observed error is under its threshold but the shape source says
    its corrected model does not explain the cloud (a fit rejected): the
    model's e is not evidence, so the run does not converge."""
    from shaping.controller.diffik import REACHED

    cfg = ControllerConfig(num_samples=15, error_threshold=1e-3, settle_time=0.0)
    predict = _fake_predictor()
    servo, m_star = _servo(cfg, predict, np.zeros(12), observe=True, observed_threshold=0.002)
    ctx = servo.CreateDefaultContext()
    m, vm = predict(X0)  # already at the target: e = 0
    for explained, expect in ((0.0, "measure"), (1.0, "stopped")):
        _fix(servo, ctx, m, vm, X0, REACHED)
        servo.GetInputPort("observed_error").FixValue(ctx, [0.001, 0.9, 500])
        servo.GetInputPort("shape_quality").FixValue(ctx, AbstractValue.Make(ShapeQuality(
            1.0, 0, VisionStatus.FITTED, 0.3, 0.0005, bool(explained))))
        _tick(servo, ctx)
        st = servo.GetOutputPort("servo_state").Eval(ctx)
        assert (st.phase == "stopped") == (expect == "stopped"), (explained, st.phase, st.stop_reason)
    assert st.stop_reason == "converged" and st.log.model_explained == [False, True]


def test_no_success_on_the_measurement_that_re_identified_the_material():
    """The model's e and the camera both say the target is met, but the fit
    switched the model's nu on this measurement: the claim waits for a
    model that has settled. The first such measurement is repeated where
    the arms are (they hold: no step, no iteration); a material that
    changes again on the repeat gets a step as before; an unchanged one
    is claimed."""
    from shaping.controller.diffik import REACHED

    cfg = ControllerConfig(num_samples=15, error_threshold=1e-3, settle_time=0.0)
    predict = _fake_predictor()
    servo, m_star = _servo(cfg, predict, np.zeros(12), observe=True, observed_threshold=0.002)
    ctx = servo.CreateDefaultContext()
    m, vm = predict(X0)  # already at the target: e = 0
    goal0 = servo.GetOutputPort("X_WG_goal_left").Eval(ctx)
    phases = []
    for changed in (True, True, False):
        _fix(servo, ctx, m, vm, X0, REACHED)
        servo.GetInputPort("observed_error").FixValue(ctx, [0.001, 0.9, 500])
        servo.GetInputPort("shape_quality").FixValue(ctx, AbstractValue.Make(ShapeQuality(
            1.0, 0, VisionStatus.FITTED, 0.4, 0.0005, True, changed)))
        _tick(servo, ctx)
        st = servo.GetOutputPort("servo_state").Eval(ctx)
        phases.append((st.phase, st.iteration, st.commanded_step is None))
    # the repeat: settling again at the same goal, no step commanded, no iteration counted
    assert phases[0] == ("settling", 0, True), phases
    assert servo.GetOutputPort("X_WG_goal_left").Eval(ctx).IsExactlyEqualTo(goal0)
    # changed again on the repeat: no second hold, a step (an iteration) as before
    assert phases[1][0] == "moving" and phases[1][1] == 1 and not phases[1][2], phases
    assert st.stop_reason == "converged" and st.log.material_changed == [True, True, False]
    assert st.log.remeasured == [True, False, False]


def test_the_shape_is_measured_once_the_grippers_have_come_to_rest():
    """After a step the servo waits at least settle_time, then until the
    measured grippers move slower than settle_speed (at most
    max_settle_time): a gripper still swinging is not measured."""
    from shaping.controller.diffik import MOVING, REACHED

    cfg = ControllerConfig(num_samples=15, settle_time=0.02, settle_speed=0.002, max_settle_time=0.2)
    predict = _fake_predictor()
    servo, _ = _servo(cfg, predict, np.r_[0.01, 0, 0, 0, 0, 0, 0, -0.01, 0, 0, 0, 0])
    ctx = servo.CreateDefaultContext()
    m, vm = predict(X0)
    _fix(servo, ctx, m, vm, X0, REACHED)
    _tick(servo, ctx)  # the first measurement, then the first step is commanded
    assert servo.GetOutputPort("servo_state").Eval(ctx).phase == "moving"
    measured = len(servo.GetOutputPort("servo_state").Eval(ctx).log.estimated_error_m)

    def tick_at(t, X, status):
        ctx.SetTime(t)
        _fix(servo, ctx, m, vm, X, status)
        _tick(servo, ctx)
        return servo.GetOutputPort("servo_state").Eval(ctx)

    Xg = {s: RigidTransform(servo.GetOutputPort(f"X_WG_goal_{s}").Eval(ctx)) for s in SIDES}
    tick_at(0.01, Xg, REACHED)  # reached: settling starts
    # the grippers still swing by 0.1 mm per 10 ms tick (10 mm/s): past settle_time, not measured
    t = 0.02
    for k in range(5):
        Xk = {s: RigidTransform(Xg[s].rotation(), Xg[s].translation() + [1e-4 * (k % 2), 0, 0]) for s in SIDES}
        st = tick_at(t, Xk, REACHED)
        assert st.phase == "settling" and len(st.log.estimated_error_m) == measured
        t += 0.01
    # at rest: measured within two ticks (the first compares with the last swing)
    for j in range(2):
        st = tick_at(t + 0.01 * j, Xg, REACHED)
        if len(st.log.estimated_error_m) == measured + 1:
            break
    assert len(st.log.estimated_error_m) == measured + 1
    assert st.phase == "moving"  # the next step
    t += 0.01 * j
    # never waits past max_settle_time, however the grippers move
    Xg = {s: RigidTransform(servo.GetOutputPort(f"X_WG_goal_{s}").Eval(ctx)) for s in SIDES}
    tick_at(t + 0.02, Xg, MOVING)
    st = tick_at(t + 0.03, Xg, REACHED)
    t0 = t + 0.03
    for k in range(30):
        Xk = {s: RigidTransform(Xg[s].rotation(), Xg[s].translation() + [1e-4 * (k % 2), 0, 0]) for s in SIDES}
        st = tick_at(t0 + 0.01 * (k + 1), Xk, REACHED)
        if len(st.log.estimated_error_m) == measured + 2:
            break
    assert len(st.log.estimated_error_m) == measured + 2 and 0.01 * (k + 1) <= 0.2 + 1e-9


def test_the_claim_is_bounded_by_the_models_uncertainty():
    """At the target (e = 0) with the camera agreeing, a model whose sigma_e
    says its hidden shape is uncertain by more than the threshold does not
    converge; once sigma_e is small, it does. Without a posterior (NaN) the
    fixed margin decides; an infinite sigma never converges."""
    from shaping.controller.diffik import REACHED
    from shaping.controller.stop_rules import claim_in_reach

    cfg = ControllerConfig(num_samples=15, error_threshold=1e-3, settle_time=0.0)
    assert claim_in_reach(0.79e-3, np.nan, cfg) and not claim_in_reach(0.81e-3, np.nan, cfg)  # the 0.2 margin
    assert claim_in_reach(0.6e-3, 0.39e-3, cfg) and not claim_in_reach(0.6e-3, 0.41e-3, cfg)  # e + 1 sigma
    assert not claim_in_reach(0.0, np.inf, cfg)
    assert claim_in_reach(0.6e-3, 0.19e-3, dataclasses.replace(cfg, claim_sigmas=2.0))
    assert not claim_in_reach(0.6e-3, 0.21e-3, dataclasses.replace(cfg, claim_sigmas=2.0))
    predict = _fake_predictor()
    servo, m_star = _servo(cfg, predict, np.zeros(12), observe=True, observed_threshold=0.002)
    ctx = servo.CreateDefaultContext()
    m, vm = predict(X0)  # already at the target: e = 0
    for sigma, stopped in ((2e-3, False), (np.inf, False), (0.5e-3, True)):
        _fix(servo, ctx, m, vm, X0, REACHED)
        servo.GetInputPort("observed_error").FixValue(ctx, [0.001, 0.9, 500])
        servo.GetInputPort("model_sigma").FixValue(ctx, [sigma])
        _tick(servo, ctx)
        st = servo.GetOutputPort("servo_state").Eval(ctx)
        assert (st.phase == "stopped") == stopped, (sigma, st.phase, st.stop_reason)
    assert st.stop_reason == "converged" and st.log.sigma_e_m == [2e-3, np.inf, 0.5e-3]


def test_a_target_the_camera_cannot_confirm_stops_unconfirmed():
    """At the target with the camera agreeing, but sigma_e keeps e + k
    sigma_e over the threshold: after confirm_iterations measurements
    without the bound improving the run stops `unconfirmed`, holding, and
    claims nothing."""
    from shaping.controller.diffik import REACHED

    cfg = ControllerConfig(num_samples=15, error_threshold=1e-3, settle_time=0.0, confirm_iterations=3)
    predict = _fake_predictor()
    servo, m_star = _servo(cfg, predict, np.zeros(12), observe=True, observed_threshold=0.002)
    ctx = servo.CreateDefaultContext()
    m, vm = predict(X0)  # e = 0
    phases = []
    for _ in range(6):
        _fix(servo, ctx, m, vm, X0, REACHED)
        servo.GetInputPort("observed_error").FixValue(ctx, [0.001, 0.9, 500])
        servo.GetInputPort("model_sigma").FixValue(ctx, [1.5e-3])
        _tick(servo, ctx)
        st = servo.GetOutputPort("servo_state").Eval(ctx)
        phases.append(st.phase)
        if st.phase == "stopped":
            break
    # the first sets the best bound, three more without improving it stop the run
    assert phases[-1] == "stopped" and st.stop_reason == "unconfirmed" and len(st.log.estimated_error_m) == 4
    # with the camera disagreeing, nothing is unconfirmed: the servo goes on
    servo, _ = _servo(cfg, predict, np.zeros(12), observe=True, observed_threshold=0.002)
    ctx = servo.CreateDefaultContext()
    for _ in range(6):
        _fix(servo, ctx, m, vm, X0, REACHED)
        servo.GetInputPort("observed_error").FixValue(ctx, [0.01, 0.9, 500])
        servo.GetInputPort("model_sigma").FixValue(ctx, [1.5e-3])
        _tick(servo, ctx)
    assert servo.GetOutputPort("servo_state").Eval(ctx).phase != "stopped"


def test_a_step_the_obstacle_check_refuses_stops_the_servo_with_its_words():
    """The servo asks its obstacle check about every goal before it commands
    it: a refusal stops it target_unreachable, settled where it is, with the
    check's words kept for the report."""
    from shaping.controller.diffik import REACHED

    cfg = ControllerConfig(num_samples=15, error_threshold=1e-3, settle_time=0.0)
    predict = _fake_predictor()
    asked = []

    def check(X_goal, m, X_from):
        asked.append(X_goal)
        return "the next step puts a gripper 1.0 cm into the obstacle table::top" if len(asked) > 2 else ""

    target_dr = np.r_[0.03, 0, 0, 0, 0, 0.05, 0, -0.03, 0, 0, 0, 0]
    servo, _ = _servo(cfg, predict, target_dr, observe=True, observed_threshold=0.002, obstacle_check=check)
    st, X = _run_until_stopped(servo, predict, 0.01, 10)
    assert st.stop_reason == "target_unreachable" and "table::top" in st.detail
    assert len(asked) == 3 and st.iteration == 2  # two steps made, the third refused
    for s in SIDES:  # it holds the last goal it commanded, not the refused one
        np.testing.assert_allclose(st.goal[s].GetAsMatrix4(), X[s].GetAsMatrix4())


def test_the_trust_region_starts_at_the_samples_size_grows_on_agreement_and_shrinks_on_surprise():
    """The first step may be as large as the initial samples' perturbations
    (the interaction matrix was measured from them), no smaller than the
    bounds and no larger than max_step_scale; a clipped step that did what
    was predicted doubles the scale, one that did under a quarter of it
    halves it, and an unclipped or unpredicted step leaves it."""
    from shaping.controller.stop_rules import MIN_STEP_SCALE, initial_step_scale, step_bounds, trust_region

    cfg = ControllerConfig()  # samples 2 cm / 10 deg against bounds 1 cm / 3 deg: translation decides
    assert initial_step_scale(cfg) == pytest.approx(2.0)
    assert initial_step_scale(dataclasses.replace(cfg, sample_rotation_deg=4.5)) == pytest.approx(1.5)
    assert initial_step_scale(dataclasses.replace(cfg, sample_translation=0.005)) == 1.0
    assert initial_step_scale(dataclasses.replace(cfg, max_step_scale=1.0)) == 1.0
    t, r = step_bounds(cfg, initial_step_scale(cfg))
    assert t == pytest.approx(0.02) and np.degrees(r) == pytest.approx(6.0)
    assert trust_region(2.0, 0.3, 0.2, 0.21, True, cfg) == (4.0, pytest.approx(0.9))
    assert trust_region(4.0, 0.3, 0.2, 0.2, True, cfg)[0] == cfg.max_step_scale  # capped
    assert trust_region(2.0, 0.3, 0.2, 0.21, False, cfg)[0] == 2.0  # it did not want more
    assert trust_region(2.0, 0.3, 0.2, 0.32, True, cfg)[0] == 1.0  # e grew: halved
    assert trust_region(MIN_STEP_SCALE, 0.3, 0.2, 0.32, True, cfg)[0] == MIN_STEP_SCALE
    scale, agreement = trust_region(2.0, 0.3, float("nan"), 0.1, True, cfg)
    assert scale == 2.0 and np.isnan(agreement)


def test_a_servo_starts_its_trust_region_at_the_samples_size():
    predict = _fake_predictor()
    cfg = ControllerConfig(num_samples=15, sample_translation=0.015)
    servo, _ = _servo(cfg, predict, np.r_[0.05, 0, 0, 0, 0, 0, 0, -0.05, 0, 0, 0, 0])
    st = servo.GetOutputPort("servo_state").Eval(servo.CreateDefaultContext())
    assert st.step_scale == pytest.approx(1.5)


def test_sigma_e_is_read_exactly_where_a_decision_depends_on_it():
    """`sigma_decides` against the rules that use sigma_e: wherever it does
    not read, no value of sigma_e (none, zero, any, infinite) changes the
    claim, and `unconfirmed` needs e under the threshold; wherever e is
    under the threshold with the camera's test passed (or no camera), it
    reads, and some sigma_e would claim there. With sigma_every_iteration
    it reads under twice the threshold, the camera's test or not."""
    from shaping.controller.stop_rules import claim_in_reach, sigma_decides

    cfg = ControllerConfig(num_samples=15, error_threshold=0.05)
    thr = cfg.error_threshold
    sigmas = (np.nan, 0.0, 1e-6, 0.2 * thr, 0.99 * thr, np.inf)
    for e in np.linspace(0.0, 3.0 * thr, 121):
        for seen in (False, True):
            for observe in (False, True):
                reads = sigma_decides(e, seen, observe, cfg)
                can_decide = e < thr and (seen or not observe)
                assert reads == can_decide, (e, seen, observe)
                if not reads and e >= thr:
                    assert {claim_in_reach(e, s, cfg) for s in sigmas} == {False}, e
                if reads:
                    assert claim_in_reach(e, 0.0, cfg) and not claim_in_reach(e, np.inf, cfg)
                every = sigma_decides(e, seen, observe, dataclasses.replace(cfg, sigma_every_iteration=True))
                assert every == (e < 2.0 * thr)


@pytest.mark.parametrize("every", [False, True])
def test_sigma_e_is_read_only_where_it_can_decide(every):
    """sigma_e costs a linearisation of the fit: the servo reads it where e
    is under the threshold and the camera's test passed (the claim and
    `unconfirmed` both need that), and, with sigma_every_iteration (the
    claims benchmark's calibration), wherever e is under twice the
    threshold. The decisions are the same either way: a camera that
    disagrees claims nothing."""
    from shaping.controller.diffik import REACHED

    cfg = ControllerConfig(num_samples=15, error_threshold=1e-3, settle_time=0.0, sigma_every_iteration=every)
    predict = _fake_predictor()
    servo, m_star = _servo(cfg, predict, np.zeros(12), observe=True, observed_threshold=0.002)
    ctx = servo.CreateDefaultContext()
    m, vm = predict(X0)  # at the target: e = 0
    servo.GetInputPort("model_sigma").FixValue(ctx, [1e-4])
    for rms in (0.005, 0.001):  # the camera's test fails, then passes
        _fix(servo, ctx, m, vm, X0, REACHED)
        servo.GetInputPort("observed_error").FixValue(ctx, [rms, 0.9, 500])
        servo.GetInputPort("shape_quality").FixValue(ctx, AbstractValue.Make(ShapeQuality(
            1.0, 0, VisionStatus.FITTED, 0.3, 0.0005, True)))
        _tick(servo, ctx)
        st = servo.GetOutputPort("servo_state").Eval(ctx)
        if st.phase == "moving":  # the step it made: the arms are back at X0 for the test (e stays 0)
            _fix(servo, ctx, m, vm, X0, REACHED)
            _tick(servo, ctx)
            st = servo.GetOutputPort("servo_state").Eval(ctx)
    first, last = st.log.sigma_e_m[0], st.log.sigma_e_m[-1]
    assert (first == pytest.approx(1e-4)) if every else np.isnan(first)
    assert last == pytest.approx(1e-4)
    assert st.stop_reason == "converged" and not st.log.observed_error_m[0] <= 0.002


@pytest.mark.parametrize("back", [True, False])
def test_a_run_ending_unclaimed_returns_to_its_best_measurement_first(back):
    """A run that stalls (no claim) after its best measurement returns the
    arms to that measurement's goal and measures once more there (no step,
    no iteration; the log's `returned`), then stops as it was stopping,
    holding that goal; with `return_to_best` off it stops where it is."""
    from shaping.controller.diffik import MOVING, REACHED

    cfg = ControllerConfig(num_samples=15, error_threshold=1e-3, settle_time=0.0, stall_iterations=3,
                           return_to_best=back)
    predict = _fake_predictor()
    servo, m_star = _servo(cfg, predict, np.r_[0.01, 0, 0, 0, 0, 0.02, 0, -0.01, 0, 0, 0, 0])
    ctx = servo.CreateDefaultContext()
    d = np.random.default_rng(3).standard_normal(m_star.size)
    d /= np.linalg.norm(d)
    vm = np.zeros(len(m_star))
    X, at = X0, []
    for e in (0.02, 0.004, 0.01, 0.011, 0.012):  # the second is the best; three without gain stall it
        _fix(servo, ctx, m_star.ravel() + e * d, vm, X, REACHED)
        _tick(servo, ctx)
        st = servo.GetOutputPort("servo_state").Eval(ctx)
        at.append(X)
        X = {s: RigidTransform(servo.GetOutputPort(f"X_WG_goal_{s}").Eval(ctx)) for s in SIDES}
        if st.phase == "stopped":
            break
        _fix(servo, ctx, m_star.ravel() + e * d, vm, X, MOVING)
        _tick(servo, ctx)
    if not back:
        assert st.phase == "stopped" and st.stop_reason == "stalled" and not any(st.log.returned)
        assert all(X[s].IsExactlyEqualTo(at[-1][s]) for s in SIDES)  # it holds where it measured last
        return
    assert st.phase == "moving" and st.returning == "stalled" and st.commanded_step is None
    assert all(X[s].IsExactlyEqualTo(at[1][s]) for s in SIDES)  # back to the best measurement's goal
    iterations = st.iteration
    _fix(servo, ctx, m_star.ravel() + 0.004 * d, vm, X, REACHED)
    _tick(servo, ctx)
    st = servo.GetOutputPort("servo_state").Eval(ctx)
    assert st.phase == "stopped" and st.stop_reason == "stalled" and st.iteration == iterations
    assert st.log.returned == [False] * 5 + [True] and "measurement 1" in st.detail
    assert st.log.estimated_error_m[-1] == pytest.approx(0.004)
    held = {s: RigidTransform(servo.GetOutputPort(f"X_WG_goal_{s}").Eval(ctx)) for s in SIDES}
    assert all(held[s].IsExactlyEqualTo(at[1][s]) for s in SIDES)
