"""The dual-arm differential-IK QP: limits and realised steps."""

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator

from shaping.cell.config import Scenario
from shaping.controller.diffik import FAULT, REACHED, STUCK, DiffIkLimits, DualArmDiffIk
from shaping.cell.grasp import forward_kinematics, make_arms_plant
from shaping.cell.poses import SIDES
from shaping.cell.poses import apply_pose_step, pose_step


@pytest.fixture(scope="module")
def arms(default_station):
    plant = make_arms_plant(Scenario().station.directives_file)
    return plant, default_station.q_grasp


def _limits(plant):
    return DiffIkLimits.from_plant(plant, 0.3, 5.0, np.radians(5))


def _drive(ik, q, goal, ticks):
    """Integrates the QP like the system does; returns q, v histories and statuses."""
    v = np.zeros_like(q)
    qs, vs, status, stuck = [q], [v], [], 0
    for _ in range(ticks):
        v, code, stuck = ik.step(q, v, goal, stuck)
        q = np.clip(q + v * ik.period, ik.limits.q_lower, ik.limits.q_upper)
        qs.append(q)
        vs.append(v)
        status.append(code)
        if code in (REACHED, STUCK):
            break
    return np.array(qs), np.array(vs), status


def _system_at_rest(plant, q0):
    """The DualArmDiffIk system in a simulator, measured at q0 with its goals where the grippers are."""
    ik = DualArmDiffIk(plant, _limits(plant), q_nominal=q0)
    ctx = ik.CreateDefaultContext()
    X0 = forward_kinematics(plant, plant.CreateDefaultContext(), q0)
    for i, s in enumerate(SIDES):
        ik.GetInputPort(f"iiwa_{s}.position_measured").FixValue(ctx, q0[7 * i:7 * i + 7])
        ik.GetInputPort(f"X_WG_goal_{s}").FixValue(ctx, X0[s])
    sim = Simulator(ik, ctx)
    sim.Initialize()
    return ik, ctx, sim, X0


def _assert_within_limits(ik, qs, vs):
    lim = ik.limits
    assert np.isfinite(qs).all() and np.isfinite(vs).all()
    assert (qs >= lim.q_lower - 1e-12).all() and (qs <= lim.q_upper + 1e-12).all()
    assert (np.abs(vs) <= lim.v_max + 1e-9).all()
    acc = np.abs(np.diff(vs, axis=0)) / ik.period
    assert (acc <= lim.a_max + 1e-6).all(), acc.max()


def test_a_feasible_step_is_realised_on_both_arms_within_limits(arms):
    plant, q0 = arms
    ik = DualArmDiffIk(plant, _limits(plant), q_nominal=q0)
    X0 = forward_kinematics(plant, plant.CreateDefaultContext(), q0)
    dr = np.r_[0.01, -0.005, 0.008, 0.02, -0.03, 0.05, -0.006, 0.01, 0.0, -0.04, 0.02, 0.0]
    goal = apply_pose_step(X0, dr)
    qs, vs, status = _drive(ik, q0, goal, 400)
    assert status[-1] == REACHED
    _assert_within_limits(ik, qs, vs)
    X = forward_kinematics(plant, plant.CreateDefaultContext(), qs[-1])
    err = pose_step(X, goal)
    assert np.abs(err[[0, 1, 2, 6, 7, 8]]).max() < 1e-4
    assert np.abs(err[[3, 4, 5, 9, 10, 11]]).max() < 1e-3
    # the grippers went along the commanded direction the whole way
    for q in qs[1::10]:
        d = pose_step(X0, forward_kinematics(plant, plant.CreateDefaultContext(), q))
        assert d @ dr / (np.linalg.norm(d) * np.linalg.norm(dr) + 1e-15) > 0.95 or np.linalg.norm(d) < 1e-4


def test_an_unreachable_goal_is_met_as_far_as_the_limits_allow(arms):
    plant, q0 = arms
    ik = DualArmDiffIk(plant, _limits(plant), q_nominal=q0)
    X0 = forward_kinematics(plant, plant.CreateDefaultContext(), q0)
    far = {"left": RigidTransform(X0["left"].rotation(), X0["left"].translation() + [0.0, 0.0, 1.5]),
           "right": X0["right"]}
    qs, vs, status = _drive(ik, q0, far, 3000)
    assert status[-1] == STUCK
    _assert_within_limits(ik, qs, vs)
    X = forward_kinematics(plant, plant.CreateDefaultContext(), qs[-1])
    rise = X["left"].translation()[2] - X0["left"].translation()[2]
    assert 0.1 < rise < 1.5  # it went up as far as it could, not to the goal
    np.testing.assert_allclose(X["right"].translation(), X0["right"].translation(), atol=2e-3)


def test_the_system_holds_on_a_nan_goal_and_starts_from_the_measured_joints(arms):
    plant, q0 = arms
    ik, ctx, sim, X0 = _system_at_rest(plant, q0)
    sim.AdvanceTo(0.05)
    q = np.concatenate([ik.GetOutputPort(f"iiwa_{s}.position").Eval(ctx) for s in SIDES])
    np.testing.assert_allclose(q, q0, atol=1e-9)
    assert ik.GetOutputPort("motion_status").Eval(ctx) is REACHED
    bad = RigidTransform()
    bad.set_translation([np.nan, 0.0, 0.0])
    ik.GetInputPort("X_WG_goal_left").FixValue(ctx, bad)
    sim.AdvanceTo(0.1)
    assert ik.GetOutputPort("motion_status").Eval(ctx) is FAULT
    q = np.concatenate([ik.GetOutputPort(f"iiwa_{s}.position").Eval(ctx) for s in SIDES])
    assert np.isfinite(q).all()
    np.testing.assert_allclose(q, q0, atol=1e-9)


def test_no_setting_widens_the_hard_limits():
    from shaping.controller.diffik import HARD_ACCELERATION, DiffIkLimits
    from shaping.cell.grasp import make_arms_plant

    plant = make_arms_plant("package://shaping_models/two_iiwa_green_grippers.dmd.yaml")
    lim = DiffIkLimits.from_plant(plant, velocity_fraction=3.0, acceleration=100.0, position_margin=-0.5)
    assert (lim.q_lower >= plant.GetPositionLowerLimits()).all()
    assert (lim.q_upper <= plant.GetPositionUpperLimits()).all()
    assert (lim.v_max <= plant.GetVelocityUpperLimits()).all() and (lim.a_max <= HARD_ACCELERATION).all()


def test_a_step_comes_to_rest_at_its_goal_without_hunting(arms):
    """A 7 degree turn of each gripper, under way, from a posture the QP's
    centering pulls away from (as after a few steps of a run): at the goal
    the arms brake in the QP holding the pose, so the step is REACHED soon
    after the motion's own time. (Braking in joint space alone moved the
    grippers off the goal again: a limit cycle that took 1.6 s where 0.6 s
    do, measured on sponge_bend_z's third step.)"""
    plant, q0 = arms
    ik = DualArmDiffIk(plant, _limits(plant), q_nominal=q0)
    q = q0 + np.array([0.044, 0., -0.103, -0.102, -0.194, -0.191, 0.226, -0.034, -0.012, 0.08, -0.103, 0.204, -0.182,
                       -0.213])
    v = np.array([0.007, -0.006, -0.026, -0.044, -0.145, -0.071, 0.145, -0.062, 0.047, 0.15, -0.046, 0.054, -0.146,
                  -0.15])
    goal = apply_pose_step(forward_kinematics(plant, plant.CreateDefaultContext(), q),
                           np.r_[0, -0.005, 0, 0, 0, 0.12, 0, 0.005, 0, 0, 0, -0.12])
    qs, vs, status, stuck = [q], [v], [], 0
    for _ in range(300):
        v, code, stuck = ik.step(q, v, goal, stuck)
        q = np.clip(q + v * ik.period, ik.limits.q_lower, ik.limits.q_upper)
        qs.append(q)
        vs.append(v)
        status.append(code)
        if code == REACHED:
            break
    assert status[-1] == REACHED
    _assert_within_limits(ik, np.array(qs), np.array(vs[1:]))
    assert len(status) * ik.period < 0.8, len(status) * ik.period
    err = pose_step(forward_kinematics(plant, plant.CreateDefaultContext(), qs[-1]), goal)
    assert np.abs(err[[0, 1, 2, 6, 7, 8]]).max() < 1e-4 and np.abs(err[[3, 4, 5, 9, 10, 11]]).max() < 1e-3


def test_a_small_turn_brakes_as_late_as_the_joints_allow_without_overshoot(arms):
    """A 3 degree turn of each gripper from rest (a first servo step): the
    braking is planned from the joints' own acceleration limit along the
    path (`path_acceleration`), so the step takes within 1.2x of the
    slowest joint's time-optimal motion (accelerate, brake) and the grippers
    do not pass the goal. (Braking at a fixed 2 rad/s^2 of the grippers
    took 1.27x: on sponge_bend_z, a fifth of the task's time.)"""
    plant, q0 = arms
    ik = DualArmDiffIk(plant, _limits(plant), q_nominal=q0)
    X0 = forward_kinematics(plant, plant.CreateDefaultContext(), q0)
    turn = np.radians(3.0)
    goal = apply_pose_step(X0, np.r_[0, 0, 0, 0, 0, turn, 0, 0, 0, 0, 0, -turn])
    e0 = pose_step(X0, goal)
    qs, vs, status = _drive(ik, q0, goal, 200)
    assert status[-1] == REACHED
    _assert_within_limits(ik, qs, vs)
    d, a, vm = np.abs(qs[-1] - q0), ik.limits.a_max, ik.limits.v_max
    optimal = float(np.max(np.where(d < vm ** 2 / a, 2 * np.sqrt(d / a), d / vm + vm / a)))
    took = len(status) * ik.period
    assert took <= 1.2 * optimal + ik.period, (took, optimal)
    past = min(float(pose_step(forward_kinematics(plant, plant.CreateDefaultContext(), q), goal) @ e0) / float(e0 @ e0)
               for q in qs)
    assert past > -0.01, past  # at most 1 % of the step beyond the goal, along it


@pytest.mark.parametrize("side", SIDES)
def test_the_qps_commands_stay_inside_the_hard_limits_with_nothing_clipping_outside_it(arms, side):
    """The system itself, in a simulator, its commanded positions read from
    its output ports (no clip of ours between): a goal that keeps winding
    one gripper about its axis drives that arm's joint 7 into its limit,
    on either arm. The commands come close to the hard limit and never
    pass it, and their velocities and accelerations stay within the hard
    ones."""
    from pydrake.math import RotationMatrix

    from shaping.controller.diffik import HARD_ACCELERATION

    plant, q0 = arms
    ik, ctx, sim, X0 = _system_at_rest(plant, q0)
    axis = X0[side].rotation().col(2)  # the gripper's own axis: joint 7 turns about it
    qs = []
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    for k in range(1, 1400):
        a = 0.004 * k  # 0.4 rad/s, about the QP's pace for joint 7: the goal is never more than pi ahead
        turn = RotationMatrix(np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K)  # Rodrigues
        ik.GetInputPort(f"X_WG_goal_{side}").FixValue(ctx, RigidTransform(turn @ X0[side].rotation(),
                                                                          X0[side].translation()))
        sim.AdvanceTo(k * ik.period)
        q = np.concatenate([ik.GetOutputPort(f"iiwa_{s}.position").Eval(ctx) for s in SIDES])
        for i, s in enumerate(SIDES):  # the arm is where it was commanded (a stiff position-controlled arm)
            ik.GetInputPort(f"iiwa_{s}.position_measured").FixValue(ctx, q[7 * i:7 * i + 7])
        qs.append(q)
    qs = np.array(qs)
    lo, hi = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    assert np.isfinite(qs).all()
    assert (qs >= lo).all() and (qs <= hi).all(), (qs.min(axis=0) - lo, hi - qs.max(axis=0))
    j7 = 7 * SIDES.index(side) + 6
    assert min(hi[j7] - qs[:, j7].max(), qs[:, j7].min() - lo[j7]) < 0.15  # the limit was reached for
    vs = np.diff(qs, axis=0) / ik.period
    assert (np.abs(vs) <= plant.GetVelocityUpperLimits() + 1e-9).all()
    acc = np.abs(np.diff(vs, axis=0)) / ik.period
    k, j = np.unravel_index(acc.argmax(), acc.shape)
    assert (acc <= HARD_ACCELERATION + 1e-6).all(), (acc.max(), k, j, vs[k - 3:k + 4, j], qs[k - 3:k + 5, j])


def test_a_fast_goal_is_followed_no_faster_than_the_joints_allow(arms):
    """The system itself, its commands read from its output ports: grippers
    allowed 2 m/s and 3 rad/s toward goals 25 cm and 0.6 rad away, so the
    joints' own limits are what bind. Every commanded joint moves within the
    QP's velocity limit and accelerates within its acceleration limit, and
    the motion comes near the velocity limit (the test exercises it)."""
    plant, q0 = arms
    ik = DualArmDiffIk(plant, _limits(plant), max_speed=2.0, max_angular_speed=3.0, q_nominal=q0)
    ctx = ik.CreateDefaultContext()
    X0 = forward_kinematics(plant, plant.CreateDefaultContext(), q0)
    for i, s in enumerate(SIDES):
        ik.GetInputPort(f"iiwa_{s}.position_measured").FixValue(ctx, q0[7 * i:7 * i + 7])
    goal = apply_pose_step(X0, np.r_[0.0, 0.25, -0.05, 0.0, 0.0, 0.6, 0.0, -0.25, -0.05, 0.0, 0.0, -0.6])
    for s in SIDES:
        ik.GetInputPort(f"X_WG_goal_{s}").FixValue(ctx, goal[s])
    sim = Simulator(ik, ctx)
    sim.Initialize()
    qs = []
    for k in range(1, 150):
        sim.AdvanceTo(k * ik.period)
        q = np.concatenate([ik.GetOutputPort(f"iiwa_{s}.position").Eval(ctx) for s in SIDES])
        for i, s in enumerate(SIDES):  # a stiff position-controlled arm is where it was commanded
            ik.GetInputPort(f"iiwa_{s}.position_measured").FixValue(ctx, q[7 * i:7 * i + 7])
        qs.append(q)
    qs = np.array([q0, *qs])
    vs = np.vstack([np.zeros(len(q0)), np.diff(qs, axis=0) / ik.period])  # from rest
    lim = ik.limits
    ratio = np.abs(vs) / lim.v_max
    assert ratio.max() <= 1.0 + 1e-9, (ratio.max(), np.unravel_index(ratio.argmax(), ratio.shape))
    assert ratio.max() > 0.5  # the joints' limit was what bound the motion
    acc = np.abs(np.diff(vs, axis=0)) / ik.period
    assert (acc <= lim.a_max + 1e-6).all(), acc.max()


def test_a_goal_below_the_table_stops_the_gripper_at_the_clearance(arms):
    """A goal 1 m down through the table: given the cell's obstacles, the QP
    brings the left grasp frame to rest no nearer the table than
    controller.obstacle_clearance (within a millimetre), still moves it
    sideways as asked, keeps every joint limit and ends STUCK; without them
    the same goal takes the gripper through the table (the guard is what
    stops it)."""
    from shaping.cell.obstacles import cell_obstacles

    plant, q0 = arms
    table, clearance = cell_obstacles(Scenario().station.directives_file), 0.02
    X0 = forward_kinematics(plant, plant.CreateDefaultContext(), q0)
    d0, name, _ = table.nearest_to(X0["left"].translation())
    assert name.startswith("table") and 0.05 < d0 < 0.5, (name, d0)
    down = {"left": RigidTransform(X0["left"].rotation(), X0["left"].translation() + [0.0, 0.05, -1.0]),
            "right": X0["right"]}
    guarded = DualArmDiffIk(plant, _limits(plant), q_nominal=q0, obstacles=table, clearance=clearance)
    qs, vs, status = _drive(guarded, q0, down, 3000)
    _assert_within_limits(guarded, qs, vs)
    assert status[-1] == STUCK
    gaps = [table.nearest_to(forward_kinematics(plant, plant.CreateDefaultContext(), q)["left"].translation())[0]
            for q in qs[::5]] + [table.nearest_to(forward_kinematics(plant, plant.CreateDefaultContext(),
                                                                       qs[-1])["left"].translation())[0]]
    assert min(gaps) > clearance - 1e-3, min(gaps)
    assert gaps[-1] < clearance + 5e-3  # it went down to the clearance, not short of it
    X = forward_kinematics(plant, plant.CreateDefaultContext(), qs[-1])
    assert X["left"].translation()[1] - X0["left"].translation()[1] > 0.04  # the sideways part was kept
    np.testing.assert_allclose(X["right"].translation(), X0["right"].translation(), atol=2e-3)
    free = DualArmDiffIk(plant, _limits(plant), q_nominal=q0)
    qs, _, _ = _drive(free, q0, down, 3000)
    ctx = plant.CreateDefaultContext()
    assert min(table.nearest_to(forward_kinematics(plant, ctx, q)["left"].translation())[0] for q in qs) < 0.0


def test_the_qp_integrates_from_what_the_station_sent(arms):
    """Over LCM the gate may send less than the QP asked for (each step held
    to the robot's clock). With `position_published` connected the QP steps
    from what went out, so it never runs ahead of the arm, and it says
    reached only when what was sent is at the goal."""
    plant, q0 = arms
    ik, ctx, sim, X0 = _system_at_rest(plant, q0)
    goal = apply_pose_step(X0, np.r_[np.zeros(3), 0.0, 0.0, 0.03, np.zeros(6)])  # the left gripper up 3 cm
    ik.GetInputPort("X_WG_goal_left").FixValue(ctx, goal["left"])
    sent = [ik.GetInputPort(f"iiwa_{s}.position_published") for s in SIDES]

    def command():
        return np.concatenate([ik.GetOutputPort(f"iiwa_{s}.position").Eval(ctx) for s in SIDES])

    sim.AdvanceTo(0.2)  # unconnected: the QP integrates its own command
    q_moving = command()
    assert np.abs(q_moving - q0).max() > 1e-3
    for i in range(2):  # the station says it sent only where the arms were at 0.1 s less
        sent[i].FixValue(ctx, q0[7 * i:7 * i + 7])
    sim.AdvanceTo(0.21)  # one tick
    q_next = command()
    v = ctx.get_discrete_state(0).value()[14:28]
    np.testing.assert_allclose(q_next, np.clip(q0 + v * ik.period, ik.limits.q_lower, ik.limits.q_upper), atol=1e-12)
    assert np.abs(q_next - q0).max() < np.abs(q_moving - q0).max()  # from what went out, not from its own
    # what was sent stays put: the QP is not at the goal, however long it runs
    sim.AdvanceTo(3.0)
    assert ik.GetOutputPort("motion_status").Eval(ctx) != REACHED
    np.testing.assert_allclose(command(), np.clip(q0 + ctx.get_discrete_state(0).value()[14:28] * ik.period,
                                                  ik.limits.q_lower, ik.limits.q_upper), atol=1e-12)
    # a station that has sent nothing yet (NaN) leaves the QP on its own command
    for i in range(2):
        sent[i].FixValue(ctx, np.full(7, np.nan))
    sim.AdvanceTo(6.0)
    assert ik.GetOutputPort("motion_status").Eval(ctx) == REACHED
