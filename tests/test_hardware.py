"""Hardware mode: the station over LCM, its command and frame gates, and
two-process rehearsals against shaping.sim_server (LCM inside a private
network namespace the test makes: nothing reaches the host's network)."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import drake
import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcm
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U

from shaping.cell.config import Scenario, ScenarioError
from shaping.cell.loading import load_scenario
from shaping.hardware.lcm_station import FrameGate, IiwaCommandGate, IiwaStatusInput, MakeLcmStation, StatusMonitor
from shaping.cell.signals import MotionStatus, RobotFault

ROOT = Path(__file__).resolve().parent.parent


def test_hardware_and_simulated_stations_export_the_same_ports(default_station):
    sim = default_station.diagram
    hw = MakeLcmStation(Scenario(), lcm=DrakeLcm("memq://"))

    def ports(d, out):
        n = d.num_output_ports() if out else d.num_input_ports()
        return {(d.get_output_port(i) if out else d.get_input_port(i)).get_name() for i in range(n)}

    assert ports(hw, False) == ports(sim, False) == {"iiwa_left.position", "iiwa_right.position"}
    # the simulation adds its ground truth, for scoring only
    assert ports(sim, True) - ports(hw, True) == {"object.sim_ground_truth_positions"}
    # the hardware's gates say what they sent (each step held to the robot's clock): the controller's optional inputs
    from shaping.controller.diagram import OPTIONAL_INPUTS

    assert ports(hw, True) - ports(sim, True) == OPTIONAL_INPUTS
    assert {"robot.fault", "camera.rgb_image", "camera.depth_image", "iiwa_left.position_measured"} <= ports(hw, True)


class _Robot:
    """A fake arm on an in-process LCM: publishes status when asked, and
    records the commands the gate sends."""

    def __init__(self, lcm, q):
        self.lcm, self.q, self.commands = lcm, np.asarray(q, float), []
        lcm.Subscribe("CMD", lambda data: self.commands.append(drake.lcmt_iiwa_command.decode(data)))

    def status(self, t):
        m = drake.lcmt_iiwa_status()
        m.utime, m.num_joints = int(t * 1e6), 7
        for f in ("joint_position_measured", "joint_position_commanded", "joint_position_ipo"):
            setattr(m, f, list(self.q))
        for f in ("joint_velocity_estimated", "joint_torque_measured", "joint_torque_commanded",
                  "joint_torque_external"):
            setattr(m, f, [0.0] * 7)
        self.lcm.Publish("STATUS", m.encode())


LIM = np.full(7, 2.0)


def _monitor(lcm, channel="STATUS", timeout=0.05, **kw):
    return StatusMonitor(lcm, channel, -LIM, LIM, np.full(7, 1.0), timeout, arm="iiwa_test", **kw)


def _gate_sim(timeout=0.05, **kw):
    from shaping.hardware.lcm_station import LcmPump

    lcm = DrakeLcm("memq://")
    b = DiagramBuilder()
    b.AddSystem(LcmPump(lcm))
    monitor = _monitor(lcm, timeout=timeout, **kw)
    rec = b.AddSystem(IiwaStatusInput(monitor))
    gate = b.AddSystem(IiwaCommandGate(lcm, "CMD", monitor, -LIM, LIM, np.full(7, 1.0), timeout, 0.01))
    b.Connect(rec.GetOutputPort("position_measured"), gate.GetInputPort("position_measured"))
    b.Connect(rec.GetOutputPort("time_measured"), gate.GetInputPort("time_measured"))
    b.ExportInput(gate.GetInputPort("position"), "position")
    b.ExportOutput(gate.GetOutputPort("fault"), "fault")
    b.ExportOutput(gate.GetOutputPort("fault_detail"), "fault_detail")
    d = b.Build()
    return lcm, d, gate


def _gate_running(timeout: float, q0: float, sim_clock: bool = False):
    """The gate diagram with a fake arm at q0 on every joint, commanded q0,
    initialized. With `sim_clock` the status monitor's wall clock is the
    simulator's time: the timeouts are judged on a clock the test drives,
    not on a loaded machine's wall, where a 50 ms pause between two of the
    test's statuses had timed the arm out (CI, under xdist)."""
    holder = {}
    kw = {"wall_clock": lambda: holder["sim"].get_context().get_time()} if sim_clock else {}
    lcm, d, gate = _gate_sim(timeout=timeout, **kw)
    robot = _Robot(lcm, np.full(7, q0))
    sim = holder["sim"] = Simulator(d)
    ctx = sim.get_mutable_context()
    d.GetInputPort("position").FixValue(ctx, np.full(7, q0))
    sim.Initialize()
    return d, gate, robot, sim, ctx


def test_the_gate_refuses_commands_that_are_not_finite_past_the_limits_or_too_fast():
    lim = np.full(7, 2.0)
    gate = IiwaCommandGate(DrakeLcm("memq://"), "CMD", _monitor(DrakeLcm("memq://")), -lim, lim,
                           np.full(7, 1.0), 0.05, 0.01)
    q = np.zeros(7)
    assert gate.check(q + 0.01, q, 0.01) == ""  # 1 rad/s for 10 ms: allowed
    assert "velocity limit" in gate.check(q + np.r_[0.05, np.zeros(6)], q, 0.01)
    # a long hold does not license a jump: the step is judged over at most the QP period
    assert "velocity limit" in gate.check(q + 0.1, q, 5.0)
    assert "outside" in gate.check(np.r_[2.5, np.zeros(6)], np.r_[2.5, np.zeros(6)], 0.01)
    assert "not finite" in gate.check(np.r_[np.nan, np.zeros(6)], q, 0.01)


def test_no_published_step_outruns_the_robots_clock():
    """A command that moves within the velocity limit on the controller's
    clock, while the robot's status stamps advance unevenly (a status every
    10 ms for a while: two gate ticks under one stamp): each published step
    is held to v_max times the stamps' advance (at most one status period),
    so the command trails without a fault and catches up once the stamps
    come every period again; `position_published` says what went out."""
    d, gate, robot, sim, ctx = _gate_running(1.0, 0.0)
    port = d.GetInputPort("position")
    gctx = gate.GetMyContextFromRoot(ctx)
    t, lag = 0.0, []
    for k in range(120):
        q = np.full(7, 0.004 * min(k, 60))  # 0.8 rad/s (limit 1.0) on the controller's clock, then a stop
        port.FixValue(ctx, q)
        if k >= 60 or k % 2 == 0:  # for 0.3 s a status every other tick, then every tick
            robot.status(t)
        t += 0.005
        sim.AdvanceTo(t)
        lag.append(float(np.abs(q - gate.GetOutputPort("position_published").Eval(gctx)).max()))
    assert d.GetOutputPort("fault").Eval(ctx) == RobotFault.NONE, d.GetOutputPort("fault_detail").Eval(ctx)
    sent = np.array([c.joint_position for c in robot.commands])
    stamps = 1e-6 * np.array([c.utime for c in robot.commands])
    per_stamp = np.abs(np.diff(sent, axis=0)).max(axis=1) / (1.0 * np.maximum(np.diff(stamps), 0.005))
    assert per_stamp.max() <= 1.0 + 1e-9
    assert (np.abs(np.diff(sent, axis=0)).max(axis=1)[np.diff(stamps) == 0] == 0).all()  # no stamp, no step
    assert max(lag[:60]) > 0.05  # it trailed (0.008 asked, 0.005 allowed per 10 ms)
    assert lag[-1] == 0.0  # and caught up
    np.testing.assert_allclose(sent[-1], 0.24)


def test_the_gate_echoes_the_status_and_stops_publishing_when_the_status_stops():
    d, gate, robot, sim, ctx = _gate_running(0.05, 0.3, sim_clock=True)
    t = 0.0
    while t < 0.2:  # the robot answers for 0.2 s
        robot.status(t)
        t += 0.005
        sim.AdvanceTo(t)
    n_alive = len(robot.commands)
    assert n_alive > 20
    assert robot.commands[-1].utime >= int(0.18 * 1e6)  # commands echo the status time
    np.testing.assert_allclose(robot.commands[-1].joint_position, 0.3)
    assert d.GetOutputPort("fault").Eval(ctx) == RobotFault.NONE
    sim.AdvanceTo(t + 0.3)  # the robot is silent
    assert d.GetOutputPort("fault").Eval(ctx) == RobotFault.STATUS_TIMEOUT
    # nothing after the timeout: at most the ticks within 0.05 s (+ one step)
    assert len(robot.commands) - n_alive <= 12
    n = len(robot.commands)
    sim.AdvanceTo(t + 0.5)
    assert len(robot.commands) == n
    detail = d.GetOutputPort("fault_detail").Eval(ctx)
    assert "IIWA" not in detail and "no status on STATUS" in detail


def test_the_gate_holds_the_last_safe_command_on_a_jump():
    d, gate, robot, sim, ctx = _gate_running(1.0, 0.0)
    port = d.GetInputPort("position")
    t = 0.0
    for k in range(40):
        q = np.full(7, 0.005 * min(k, 10))  # 0.5 rad/s, then a stop
        if k == 20:
            q = np.full(7, 0.5)  # a 0.45 rad jump
        port.FixValue(ctx, q)
        robot.status(t)
        t += 0.01
        sim.AdvanceTo(t)
    assert d.GetOutputPort("fault").Eval(ctx) == RobotFault.UNSAFE_COMMAND
    sent = np.array([c.joint_position for c in robot.commands])
    assert sent.max() <= 0.05 + 1e-12  # the jump never left the controller
    np.testing.assert_allclose(sent[-1], 0.05)  # holding
    assert "velocity limit" in d.GetOutputPort("fault_detail").Eval(ctx)


def _status_bytes(t, q, num_joints=7, **fields):
    m = drake.lcmt_iiwa_status()
    m.utime, m.num_joints = int(round(t * 1e6)), num_joints
    qq = list(np.resize(np.asarray(q, float), num_joints))
    for f in ("joint_position_measured", "joint_position_commanded", "joint_position_ipo"):
        setattr(m, f, qq)
    for f in ("joint_velocity_estimated", "joint_torque_measured", "joint_torque_commanded", "joint_torque_external"):
        setattr(m, f, [0.0] * num_joints)
    for f, v in fields.items():
        setattr(m, f, v)
    return m.encode()


def _feed(messages, timeout=0.05, gap_s=0.0):
    """A StatusMonitor fed these status messages (bytes), pumped after each."""
    lcm = DrakeLcm("memq://")
    mon = _monitor(lcm, timeout=timeout)
    for data in messages:
        lcm.Publish("STATUS", data)
        lcm.HandleSubscriptions(0)
        time.sleep(gap_s)
    return mon


GOOD = [_status_bytes(0.005 * k, np.full(7, 0.1)) for k in range(3)]


@pytest.mark.parametrize("bad, fault, words", [
    (b"\x00" * 5, RobotFault.MESSAGE_INVALID, "does not decode"),
    (bytes(np.random.default_rng(0).integers(0, 256, 37, dtype=np.uint8)), RobotFault.MESSAGE_INVALID,
     "does not decode"),
    (_status_bytes(0.015, np.full(6, 0.1), num_joints=6), RobotFault.MESSAGE_INVALID, "a status of 6 joints"),
    (_status_bytes(0.015, [0.1] * 6 + [np.nan]), RobotFault.MESSAGE_INVALID, "not 7 finite numbers"),
    (_status_bytes(0.015, np.full(7, 0.1), joint_torque_external=[np.inf] + [0.0] * 6), RobotFault.MESSAGE_INVALID,
     "joint_torque_external"),
    (_status_bytes(0.015, [0.1, 0.1, 0.1, 0.1, 1.4, 0.1, 0.1]), RobotFault.MESSAGE_INVALID, "joint 5 measured 1.3"),
    (_status_bytes(0.001, np.full(7, 0.1)), RobotFault.DUPLICATE_PUBLISHER, "went back"),
    (_status_bytes(0.015, [0.1, 0.1, 0.1, 2.0105, 0.1, 0.1, 0.1]), RobotFault.JOINT_LIMIT,
     "joint 4 measured at 2.0105 rad, past its hard limits"),
])
def test_every_status_is_checked_where_it_is_decoded(bad, fault, words):
    """Bytes that do not decode, the wrong joint count, a value that is not
    finite, a joint that jumps, a clock that goes back, a joint past its
    limit: each a named fault, and nothing after it is believed."""
    mon = _feed(GOOD + [bad] + [_status_bytes(0.02, np.full(7, 0.1))])
    assert mon.fault == fault, mon.detail
    assert words in mon.detail and mon.detail.startswith("iiwa_test status on STATUS: ")
    assert mon.count == 3 and mon.latest.utime == 10_000  # the last good one; the one after the fault is ignored


def test_a_second_publisher_is_caught_before_a_command_follows_it():
    """Two sources interleaved on one channel (a stale robot, a replayed
    log): the first of its messages whose clock is behind is the fault."""
    robot = [_status_bytes(10.0 + 0.005 * k, np.full(7, 0.1)) for k in range(6)]
    stale = [_status_bytes(3.0 + 0.005 * k, np.full(7, 1.4)) for k in range(6)]
    mon = _feed([m for pair in zip(robot, stale) for m in pair])
    assert mon.fault == RobotFault.DUPLICATE_PUBLISHER and mon.count == 1
    np.testing.assert_allclose(mon.latest.joint_position_measured, 0.1)  # never the other robot's joints
    ahead = [_status_bytes(20.0 + 0.005 * k, np.full(7, 1.4)) for k in range(6)]  # the other's clock ahead
    mon = _feed([m for pair in zip(robot, ahead) for m in pair])
    assert mon.fault in (RobotFault.MESSAGE_INVALID, RobotFault.DUPLICATE_PUBLISHER) and mon.count == 1
    np.testing.assert_allclose(mon.latest.joint_position_measured, 0.1)


def test_a_clock_that_stands_still_while_statuses_keep_coming_is_a_fault():
    """Statuses every 5 ms whose clock stands: the stall is a fault once it
    has lasted the stall timeout, while the last status is still fresh (by
    its age alone the arm looks alive). The monitor's wall clock is one the
    test drives, 5 ms a message: on the machine's own, a loaded CI worker's
    sleep had aged the last accepted status past the timeout (50.7 ms)."""
    lcm = DrakeLcm("memq://")
    wall = [0.0]
    mon = _monitor(lcm, timeout=0.05, wall_clock=lambda: wall[0])
    frozen = _status_bytes(1.0, np.full(7, 0.1))
    for k in range(100):
        lcm.Publish("STATUS", frozen)
        lcm.HandleSubscriptions(0)
        if mon.fault != RobotFault.NONE:
            break
        wall[0] += 0.005
    assert mon.fault == RobotFault.CLOCK_STALLED and "stood at 1.000000 s" in mon.detail
    assert k == 11  # the first status more than 50 ms after the clock last advanced
    assert mon.age() == pytest.approx(0.005)  # fresh messages: without the stall check the status looks alive


def test_after_a_status_fault_the_gate_holds_its_last_command_and_names_the_fault():
    d, gate, robot, sim, ctx = _gate_running(1.0, 0.3)
    lcm = robot.lcm
    t = 0.0
    for _ in range(10):
        robot.status(t)
        t += 0.005
        sim.AdvanceTo(t)
    assert d.GetOutputPort("fault").Eval(ctx) == RobotFault.NONE and len(robot.commands) > 3
    lcm.Publish("STATUS", _status_bytes(t, np.full(6, 0.3), num_joints=6))  # Drake's receiver would abort here
    for k in range(20):
        d.GetInputPort("position").FixValue(ctx, np.full(7, 0.3 + 0.001 * k))  # the controller goes on
        robot.status(t)
        t += 0.005
        sim.AdvanceTo(t)
    assert d.GetOutputPort("fault").Eval(ctx) == RobotFault.MESSAGE_INVALID
    assert RobotFault.MESSAGE_INVALID.stop_reason == "robot_message_invalid"
    assert "a status of 6 joints" in d.GetOutputPort("fault_detail").Eval(ctx)
    late = robot.commands[-10:]
    assert late and all(np.allclose(c.joint_position, 0.3) for c in late)  # holding, not following


def _frame_bytes(w=4, h=3, depth_mm=800, compress=True, **change):
    """An lcmt_image_array as a RealSense driver over LCM sends it: RGBA and
    16-bit depth in mm, zlib-compressed."""
    import zlib

    img = drake.lcmt_image
    out = drake.lcmt_image_array()
    for fmt, ctype, px in ((img.PIXEL_FORMAT_RGBA, img.CHANNEL_TYPE_UINT8, np.full((h, w, 4), 200, np.uint8)),
                           (img.PIXEL_FORMAT_DEPTH, img.CHANNEL_TYPE_UINT16, np.full((h, w), depth_mm, "<u2"))):
        m = img()
        m.width, m.height, m.row_stride = w, h, px.nbytes // h
        m.pixel_format, m.channel_type, m.bigendian = fmt, ctype, False
        data = px.tobytes()
        m.compression_method = img.COMPRESSION_METHOD_ZLIB if compress else img.COMPRESSION_METHOD_NOT_COMPRESSED
        m.data = zlib.compress(data) if compress else data
        m.size = len(m.data)
        out.images.append(m)
    out.num_images = 2
    for k, v in change.items():
        setattr(out.images[1], k, v)
    return out.encode()


def test_camera_frames_are_decoded_and_checked_where_they_arrive():
    from shaping.hardware.frames import FrameError, FrameMonitor, decode_frame

    for compress in (True, False):
        rgba, depth = decode_frame(_frame_bytes(compress=compress), 4, 3)
        assert rgba.shape == (3, 4, 4) and (rgba == 200).all()
        assert depth.dtype == np.float32 and np.allclose(depth, 0.8)
    # millimetres a sender truncated (camera.depth_16u_rounding: down, as Drake's RgbdSensor sends them) are read
    # half a millimetre deeper; no return (0) stays none
    assert np.allclose(decode_frame(_frame_bytes(depth_mm=800), 4, 3, 0.5)[1], 0.8005, atol=1e-7)
    assert (decode_frame(_frame_bytes(depth_mm=0), 4, 3, 0.5)[1] == 0).all()
    from pydrake.systems.sensors import ConvertDepth32FTo16U, ImageDepth16U, ImageDepth32F

    # the convention is Drake's: 0.8009 m goes out as 800 mm
    metres, mm = ImageDepth32F(1, 1), ImageDepth16U(1, 1)
    np.array(metres.mutable_data, copy=False)[:] = 0.8009
    ConvertDepth32FTo16U(metres, mm)
    assert int(mm.data[0, 0, 0]) == 800
    for data, words in ((b"\x00" * 9, "does not decode as lcmt_image_array"),
                        (_frame_bytes(w=5), "the colour image is 5x3; the scenario's camera is 4x3"),
                        (_frame_bytes(data=b"abc", size=3), "zlib data do not decompress"),
                        (_frame_bytes(compress=False, data=b"\x01" * 10, size=10), "do not fill 4x3 pixels"),
                        (_frame_bytes(pixel_format=drake.lcmt_image.PIXEL_FORMAT_GRAY), "needs a colour")):
        with pytest.raises(FrameError, match=words.replace("(", r"\(")):
            decode_frame(data, 4, 3)
    lcm = DrakeLcm("memq://")
    mon = FrameMonitor(lcm, "CAM", 4, 3)
    for data in (_frame_bytes(), _frame_bytes(w=2, h=2), _frame_bytes()):
        lcm.Publish("CAM", data)
        lcm.HandleSubscriptions(0)
    assert mon.count == 1 and mon.fault == RobotFault.CAMERA_MESSAGE_INVALID  # nothing believed after it
    assert mon.detail.startswith("camera frames on CAM: the colour image is 2x2")
    assert RobotFault.CAMERA_MESSAGE_INVALID.stop_reason == "camera_message_invalid"


def test_the_first_frame_is_the_newest_that_arrived_however_long_the_connect_took(monkeypatch):
    """The connect check takes the first measurements once both arms and the
    camera have spoken. A frame that arrived earlier than camera_timeout_s
    before that (the camera first, a slow status next, on a loaded machine)
    is still the scene before anything moved: it is the first frame, not
    the station's blanked stale one (which once refused a rehearsal before
    moving: "no object between the grippers")."""
    from shaping.cell.buses import LcmBusSet, arm_bus
    from shaping.hardware.lcm_station import HardwareLink

    sc = load_scenario(scenario_text="{hardware: {enabled: true, connect_timeout_s: 5.0}, "
                                     "camera: {width: 16, height: 16}}")
    buses = LcmBusSet(sc, DrakeLcm("memq://"))
    real_pump, calls = buses.pump, [0]
    q0 = {"left": 0.1, "right": -0.1}

    def pump(timeout_ms):  # the camera speaks first; both arms 0.4 s later (twice camera_timeout_s)
        calls[0] += 1
        lcm = buses[sc.camera.lcm_bus]
        if calls[0] == 1:
            lcm.Publish(sc.camera.lcm_channel, _frame_bytes(w=16, h=16, depth_mm=800))
        elif calls[0] == 2:
            time.sleep(2 * sc.hardware.camera_timeout_s)
            for side in ("left", "right"):
                status = _status_bytes(0.0, np.full(7, q0[side]))
                buses[arm_bus(sc, side)].Publish(sc.hardware.channels(side)[1], status)
        real_pump(timeout_ms)

    monkeypatch.setattr(buses, "pump", pump)
    link = HardwareLink.connect(sc, buses)
    first = link.first
    np.testing.assert_allclose(first.depth, 0.8, atol=1e-6)  # the frame itself, not a blank
    assert (first.rgb == 200).all()
    np.testing.assert_allclose(first.q, np.r_[np.full(7, 0.1), np.full(7, -0.1)])


def _frame_gate(robot=None):
    """A FrameGate (timeout 0.1 s) on a FrameMonitor over memq, its inputs a
    4x3 frame of depth 0.8 m, and one frame published: (lcm, clock, gate,
    context)."""
    from shaping.hardware.frames import FrameMonitor

    lcm = DrakeLcm("memq://")
    clock = FrameMonitor(lcm, "CAM", 4, 3)
    clock.robot_clock = robot
    gate = FrameGate(clock, 0.1, 4, 3)
    ctx = gate.CreateDefaultContext()
    depth = ImageDepth32F(4, 3)
    np.array(depth.mutable_data, copy=False)[:] = 0.8
    gate.GetInputPort("rgb_image").FixValue(ctx, ImageRgba8U(4, 3))
    gate.GetInputPort("depth_image").FixValue(ctx, depth)
    lcm.Publish("CAM", _frame_bytes())
    return lcm, clock, gate, ctx


def test_a_stale_camera_frame_goes_on_without_depth():
    _, _, gate, ctx = _frame_gate()
    ctx.SetTime(0.01)
    assert np.array(gate.GetOutputPort("depth_image").Eval(ctx).data).min() == pytest.approx(0.8)
    time.sleep(0.15)
    ctx.SetTime(0.02)
    assert np.array(gate.GetOutputPort("depth_image").Eval(ctx).data).max() == 0.0


def test_a_frame_is_judged_stale_on_the_robots_clock_where_the_monitor_stamps_it():
    """Behind a simulated robot slower than real time: a frame 0.15 s old on
    the wall but 0.03 s on the robot's clock is fresh; 0.2 s on the
    robot's clock, stale (timeout 0.1 s)."""
    class RobotClock:
        utime = 1_000_000

    robot = RobotClock()
    _, clock, gate, ctx = _frame_gate(robot)
    ctx.SetTime(0.01)
    assert np.array(gate.GetOutputPort("depth_image").Eval(ctx).data).min() == pytest.approx(0.8)
    assert clock.arrived_robot_utime == 1_000_000
    time.sleep(0.15)  # over the timeout on the wall
    robot.utime += 30_000
    ctx.SetTime(0.02)
    assert gate.age() == pytest.approx(0.03) and np.array(gate.GetOutputPort("depth_image").Eval(ctx).data).min() > 0
    robot.utime += 170_000
    ctx.SetTime(0.03)
    assert np.array(gate.GetOutputPort("depth_image").Eval(ctx).data).max() == 0.0


def test_the_servo_stops_on_a_robot_fault():
    from shaping.closed_loop import build_shaping_diagram

    s = build_shaping_diagram(load_scenario(ROOT / "diagrams" / "shaping.yaml", "sponge_bend_z",
                                            "{vision: {enabled: false}}"))
    ctx = s.servo.CreateDefaultContext()
    for name in ("shape", "von_mises"):
        p = s.servo.GetInputPort(name)
        p.FixValue(ctx, np.zeros(p.size()))
    s.servo.GetInputPort("motion_status").FixValue(ctx, AbstractValue.Make(MotionStatus.MOVING))
    for side in ("left", "right"):
        s.servo.GetInputPort(f"X_WG_{side}").FixValue(ctx, s.cell.grasp.X_WG[side])
    s.servo.GetInputPort("robot_fault").FixValue(ctx, AbstractValue.Make(RobotFault.STATUS_TIMEOUT))
    s.servo.CalcForcedUnrestrictedUpdate(ctx, ctx.get_mutable_state())
    st = s.servo.GetOutputPort("servo_state").Eval(ctx)
    assert (st.phase, st.stop_reason) == ("stopped", "robot_status_timeout")


def test_two_arms_on_one_wire_are_refused():
    """Drake's channel naming (IIWA_STATUS, IIWA_COMMAND on one bus per arm)
    needs a bus per arm; on one URL each arm's status would be the other's."""
    same = ("{hardware: {enabled: true, left_status_channel: IIWA_STATUS, right_status_channel: IIWA_STATUS, "
            "left_command_channel: IIWA_COMMAND, right_command_channel: IIWA_COMMAND}")
    with pytest.raises(ScenarioError, match="iiwa_left and iiwa_right both use LCM channel 'IIWA_COMMAND'"):
        load_scenario(scenario_text=same + "}")
    two_buses = same + (", lcm_buses: {left: {lcm_url: 'udpm://239.241.129.92:20185?ttl=0'}, "
                        "right: {lcm_url: 'udpm://239.241.129.93:20185?ttl=0'}}, "
                        "model_drivers: {iiwa_left: {lcm_bus: left}, iiwa_right: {lcm_bus: right}}}")
    sc = load_scenario(scenario_text=two_buses)
    assert {d.lcm_bus for d in sc.model_drivers.values()} == {"left", "right"}
    with pytest.raises(ScenarioError, match="both use LCM channel"):  # --lcm_url puts both on one URL again
        sc.with_lcm_url("udpm://239.255.76.67:7667?ttl=0").check()


def test_hardware_keys_are_checked():
    assert load_scenario(scenario_text="{hardware: true}").hardware.enabled
    with pytest.raises(ScenarioError, match="hardware.status_timeout_s"):
        load_scenario(scenario_text="{hardware: {status_timeout_s: 0}}")
    with pytest.raises(ScenarioError, match="hardware.clock_stall_s"):
        load_scenario(scenario_text="{hardware: {clock_stall_s: 100.0}}")
    assert load_scenario(scenario_text="{hardware: {status_timeout_s: 0.1}}").hardware.clock_stall_timeout_s == 0.1
    with pytest.raises(ScenarioError, match="channel"):
        load_scenario(scenario_text="{hardware: {left_status_channel: 'A B'}}")
    with pytest.raises(ScenarioError, match="camera.source"):
        load_scenario(scenario_text="{camera: {source: webcam}}")
    with pytest.raises(ScenarioError, match="unknown scenario key 'hardware.url'"):
        load_scenario(scenario_text="{hardware: {url: x}}")


def test_the_simulated_station_refuses_a_hardware_camera():
    from shaping.station import MakeStation

    with pytest.raises(ValueError, match="needs the hardware station"):
        MakeStation(load_scenario(scenario_text="{camera: {source: lcm}}"))


def _rehearse(mode: str, tmp_path, busy: int = 0) -> dict:
    """One rehearsal (tests/lcm_cell.py) in a private network namespace;
    `busy` processes burning a core each run beside it."""
    out = tmp_path / f"{mode}.json"
    proc = subprocess.run(["unshare", "--net", "bash", str(ROOT / "tests" / "netns.sh"), sys.executable,
                           str(ROOT / "tests" / "lcm_cell.py"), mode, str(out)],
                          capture_output=True, text=True, timeout=400,
                          env={**os.environ, "LCM_CELL_BUSY": str(busy)})
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


def _assert_wire_row(name: str, r: dict) -> None:
    """shaping.faults' judgement of a wire fault: the named stop, the report,
    and what the gate published (finite, inside the hard limits, no step past
    the velocity limits on the status clock, nothing but the hold after)."""
    from shaping.faults import judge_wire

    row = judge_wire(name, r)
    assert row["ok"], _timeline(r, row)


def _claim_trail(rep: dict, robot: dict) -> str:
    """What a claim the robot's truth contradicts needs to be read: each
    measurement's model error, its sigma_e, the observed error and the
    vision status, with the robot's scoring (as text, as `_timeline`)."""
    keys = ("estimated_error_m", "sigma_e_m", "observed_error_m", "observed_coverage", "vision_status", "measured_at_s")
    return json.dumps({"robot": {k: robot.get(k) for k in ("true_error_m", "true_error_at_stop_m", "hold_trail",
                                                           "sim_time_s", "realtime_factor")},
                       "threshold": rep.get("error_threshold_m"), "iterations": rep.get("iterations"),
                       **{k: rep.get(k) for k in keys}}, indent=1, default=str)


def _timeline(r: dict, *more) -> str:
    """What a rehearsal that stopped for the wrong reason needs to be read,
    as text: pytest cuts the repr of a dict or tuple in an assertion's
    message to 240 characters (CI showed `'commands': 0, ...` and hid the
    stop reason), never a string."""
    rep = r["report"] or {}
    keys = ("event_after_first_command_s", "garbage_messages_sent", "controller_wall_s", "commands",
            "controller_timed_out", "controller_rc")
    return json.dumps({**{k: r.get(k) for k in keys}, "stop": rep.get("stop_reason"), "detail": rep.get("stop_detail"),
                       "iterations": rep.get("iterations"), "stderr": r["controller_stderr"][-1500:],
                       "stdout": r.get("controller_stdout", "")[-1000:], "server": r.get("server_output", "")[-800:],
                       "more": more}, indent=1, default=str)


def test_over_lcm_the_default_task_converges_as_in_process(tmp_path):
    """shaping.sim_server plays the robot; run_diagram.py --hardware shapes
    the default task through LCM to about the in-process result, with two
    processes burning a core each beside it on this machine: the simulated
    robot's status keeps its 200 Hz (its own process publishes it, not a
    thread that waits for the physics' interpreter)."""
    from shaping.closed_loop import run_shaping

    r = _rehearse("converge", tmp_path, busy=2)
    rep = r["report"]
    # The controller judges every status gap that matters: its monitor stops the run (robot_status_timeout,
    # rc 3) on a gap of lcm_cell.STATUS_TIMEOUT_S (0.25 s) as it hears them, so a run that converged heard none.
    assert r["controller_rc"] == 0, _timeline(r)
    assert rep["hardware"] and rep["stop_reason"] == "converged" and rep["success"], _timeline(r)
    assert rep["true_error_m"] == [] and rep["final_true_error_m"] is None  # no ground truth on hardware
    # The rate, as a listener thread in the rehearsal's own process heard it: beside 4 busy processes
    # median 5.0 ms, max 23 ms; in a full test session (the other pytest worker's tests beside the two
    # busy ones) p99 17-18 ms. Its longest gap is not judged: it is the listener's own time off the cores as
    # much as the publisher's (121 and 154 ms twice in a day here; once 363 ms in CI, where the listener's
    # socket, which the camera's frames share, can also overflow while it waits).
    gap = r["status_gap_s"]
    assert gap["count"] > 100 and abs(gap["median"] - 0.005) < 0.001 and gap["p99"] < 0.03, gap
    e_lcm = r["truth"]["true_error_m"]  # the server's ground truth
    assert e_lcm <= 0.05
    # The reference: the in-process run under three realisations of the camera's depth noise. Over LCM the
    # server renders every frame, so the frames the controller measures carry other draws of the noise than
    # the in-process camera's, which renders only when asked: another realisation, not the same run. Its
    # spread is the promise's width: seeds 0-8 in process ended at true e 0.0137-0.0184 after 3 iterations
    # (seed 3 at 0.0268 after 2), where this test once asked the LCM run for 0.0140 +- 3 mm and CI's
    # rehearsals ended at 0.0182 and 0.0194 (both claims true); beside 2 and 4 busy processes here,
    # 0.0138-0.0144 (3.11 + Drake 1.51, at 5c09826).
    runs = [run_shaping(load_scenario(ROOT / "diagrams" / "shaping.yaml", "sponge_bend_z",
                                      scenario_text="{random_seed: %d}" % seed)) for seed in (0, 1, 2)]
    assert all(x["stop_reason"] == "converged" and x["success"] and x["true_success"] for x in runs)
    # (the server scores after the controller stops, the arms holding; in process the run scores after
    # its own 0.5 s hold: the same instant)
    history = r["truth"]["history"]  # the server's truth every 0.2 s of sim time
    why = json.dumps({"e_lcm": e_lcm, "in_process": [[x["iterations"], x["final_true_error_m"]] for x in runs],
                      "history": history[-8:], **{k: rep[k] for k in (
                          "iterations", "measured_at_s", "estimated_error_m", "sigma_e_m", "step_scale",
                          "material_changed", "nu_estimate", "model_vs_truth_m")}}, default=str)
    # The runs may part by one iteration: a measured e crosses a threshold (the claim's bound, the trust
    # region's agreement, a material switch) a step apart. The object ends inside the in-process runs'
    # spread, widened by 10 % (3 mm at least), after as many steps as they took, one more or one fewer.
    its = [x["iterations"] for x in runs]
    assert min(its) - 1 <= rep["iterations"] <= max(its) + 1, why
    lo, hi = min(x["final_true_error_m"] for x in runs), max(x["final_true_error_m"] for x in runs)
    assert lo - max(0.10 * lo, 0.003) <= e_lcm <= hi + max(0.10 * hi, 0.003), why
    # the hold at the end does not move the object: the server's last samples are all of the hold (it runs
    # 0.6 s of sim after the controller exits: lcm_cell), its first sample of the hold being at the exit
    assert r["server_hold_after_exit_s"] >= 0.6, why
    assert abs(history[-1][1] - history[-3][1]) < 0.003, why


def test_over_lcm_a_dead_robot_stops_the_controller_and_its_commands(tmp_path):
    r = _rehearse("server_killed", tmp_path)
    _assert_wire_row("server_killed", r)
    rep = r["report"]
    assert r["controller_rc"] == 3
    assert rep["stop_reason"] == "robot_status_timeout" and not rep["success"]
    assert "no status on IIWA_STATUS" in rep["stop_detail"]
    assert r["commands"] > 100  # the arms were commanded until then
    # nothing published once the status is older than the timeout (0.25 s): counted from the last status
    # the bus heard, not from the kill (its status process outlives the server by the kernel's teardown,
    # 0.09 s once beside a second test worker), with 0.1 s for a controller tick that a loaded machine
    # runs late
    after = r["commands_after_last_status"]
    assert not after or max(after) <= 0.25 + 0.1, (after[-5:], r["commands_after_event"][-5:])


def test_over_lcm_ctrl_c_holds_the_arms_and_keeps_the_report(tmp_path):
    r = _rehearse("interrupt", tmp_path)
    _assert_wire_row("interrupt", r)
    assert r["controller_rc"] == 0, (r["controller_stderr"], r["event_after_first_command_s"], r["commands"],
                                     r["report"] and (r["report"]["stop_reason"], r["report"]["iterations"]))
    assert r["report"]["stop_reason"] == "interrupted"
    after = r["commands_after_event"]
    assert 2 <= len(after) <= 30 and max(after) < 1.0  # the hold commands, then silence


def test_over_lcm_no_robot_is_a_clear_error(tmp_path):
    r = _rehearse("no_robot", tmp_path)
    _assert_wire_row("no_robot", r)
    assert r["controller_rc"] == 3  # refused before moving
    rep = r["report"]  # and the report says so, with why
    assert rep["stop_reason"] == "refused_before_moving" and not rep["success"] and rep["iterations"] == 0
    assert rep["hardware"] is True and rep["true_success"] is None
    assert rep["refused_by"] == "the robot or the camera at connect" and "IIWA_STATUS_LEFT" in rep["stop_detail"]
    err = r["controller_stderr"]
    assert "nothing received within hardware.connect_timeout_s = 1 s on iiwa_left status on IIWA_STATUS_LEFT" in err
    assert "iiwa_right status on IIWA_STATUS_RIGHT" in err and "camera frames on" in err  # each one missing, named
    assert "Traceback" not in r["controller_stderr"]


def test_over_lcm_a_camera_that_stops_means_no_cloud_and_no_success(tmp_path):
    r = _rehearse("camera_stops", tmp_path)
    _assert_wire_row("camera_stops", r)
    rep = r["report"]
    assert rep["stop_reason"] == "no_observation" and not rep["success"]
    assert "no_cloud" in rep["vision_status"]


def test_calibration_recovers_a_camera_moved_2_cm_and_2_degrees():
    """The simulated camera sits 2 cm and 2 degrees from where the scenario
    says; the grippers seen at nine arm poses give it back."""
    from pydrake.math import RigidTransform, RollPitchYaw

    from shaping.calibrate import calibrate, overlay_yaml
    from shaping.cell.poses import camera_pose

    noise = "camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}"
    believed = load_scenario(ROOT / "diagrams" / "shaping.yaml", "sponge_bend_z", "{%s}" % noise)
    X0 = camera_pose(believed.camera)
    d = RigidTransform(RollPitchYaw(np.radians([1.2, -1.0, 1.2])), [0.012, -0.011, 0.012])
    assert np.linalg.norm(d.translation()) == pytest.approx(0.02, abs=5e-4)
    assert np.degrees(np.arccos((np.trace(d.rotation().matrix()) - 1) / 2)) == pytest.approx(2.0, abs=0.05)
    X_true = X0 @ d
    rpy = np.degrees(RollPitchYaw(X_true.rotation()).vector())
    world = load_scenario(ROOT / "diagrams" / "shaping.yaml", "sponge_bend_z", "{camera: {%s, X_WC: {translation: %s, "
                          "rotation: !Rpy {deg: %s}}}}" % (noise[9:-1], X_true.translation().tolist(), rpy.tolist()))
    report = calibrate(believed, sim_world=world)
    X = RigidTransform(np.array(report["X_WC_matrix"]))
    e = X_true.inverse() @ X
    assert np.linalg.norm(e.translation()) < 0.003
    assert np.degrees(np.arccos(np.clip((np.trace(e.rotation().matrix()) - 1) / 2, -1, 1))) < 0.3
    assert report["moved_from_scenario_m"] == pytest.approx(0.02, abs=0.003)
    # the overlay it writes is a scenario overlay that puts the camera there
    fixed = load_scenario(ROOT / "diagrams" / "shaping.yaml", "sponge_bend_z", overlay_yaml(report))
    np.testing.assert_allclose(camera_pose(fixed.camera).GetAsMatrix4(), X.GetAsMatrix4(), atol=1e-5)


def test_a_realsense_camera_that_is_not_there_is_a_clear_error():
    from shaping.hardware.lcm_station import HardwareError

    sc = load_scenario(scenario_text="{hardware: true, camera: {source: realsense}}")
    with pytest.raises(HardwareError, match="no RealSense camera found|pip install pyrealsense2"):
        MakeLcmStation(sc, lcm=DrakeLcm("memq://"))


def _clocked_controller(status_timeout: float = 0.1):
    """A fake arm on an in-process LCM, a trivial controller simulator, and
    the HardwareLink that paces it on the arm's RobotClock."""

    from pydrake.systems.primitives import ConstantVectorSource

    from shaping.hardware.lcm_station import HardwareLink

    lcm = DrakeLcm("memq://")
    robot = _Robot(lcm, np.zeros(7))
    b = DiagramBuilder()
    b.AddSystem(ConstantVectorSource([0.0]))
    sim = Simulator(b.Build())
    sim.Initialize()
    link = HardwareLink(None, None, load_scenario(scenario_text="{hardware: {status_timeout_s: %g}}" % status_timeout),
                        _monitor(lcm, timeout=status_timeout))
    return robot, sim, link


def test_the_controller_follows_the_robots_clock():
    """HardwareLink.advance: the controller's time is the robot's status
    utime (here a robot at half of real time), and runs on with the wall
    clock once the robot is silent past status_timeout_s (so the gates can
    see it)."""
    import threading

    robot, sim, link = _clocked_controller()
    stop_at, t_robot = [1.0], [0.0]

    def robot_loop():  # status every 5 ms of wall time, its clock at half speed, silent after stop_at[0] s
        t0 = time.monotonic()
        while time.monotonic() - t0 < stop_at[0]:
            t_robot[0] = 0.5 * (time.monotonic() - t0)
            robot.status(100.0 + t_robot[0])  # the robot's clock does not start at zero
            time.sleep(0.005)

    thread = threading.Thread(target=robot_loop)
    thread.start()
    t0 = time.monotonic()
    link.advance(sim, 0.3)
    wall = time.monotonic() - t0
    assert sim.get_context().get_time() == pytest.approx(0.3)
    assert 0.55 <= wall <= 0.9  # 0.3 s of the robot's time at half speed (less the first status's wait)
    thread.join()
    # the robot is silent now: the controller's time goes on with the wall clock
    t0 = time.monotonic()
    link.advance(sim, 0.6)
    wall = time.monotonic() - t0
    assert sim.get_context().get_time() == pytest.approx(0.6)
    assert 0.25 <= wall <= 0.6


def test_a_hold_sends_the_last_command_not_the_measured_joints():
    """Under the object's load the arm sits off its command; holding the
    measured joints would let it give way by that much again."""
    lcm, d, gate = _gate_sim(timeout=1.0)
    robot = _Robot(lcm, np.full(7, 0.29))  # measured: 0.01 rad short of the command
    sim = Simulator(d)
    ctx = sim.get_mutable_context()
    sim.Initialize()
    t = 0.0
    for k in range(20):
        d.GetInputPort("position").FixValue(ctx, np.full(7, 0.29 + 0.0005 * min(k, 20)))
        robot.status(t)
        t += 0.005
        sim.AdvanceTo(t)
    last = np.full(7, 0.29 + 0.0005 * 19)  # the last command the gate took
    assert np.abs(np.array(robot.commands[-1].joint_position) - last).max() <= 0.0005 + 1e-12
    n = len(robot.commands)
    gate.hold(gate.GetMyContextFromRoot(ctx))
    lcm.HandleSubscriptions(0)
    held = robot.commands[n:]
    assert len(held) == 5
    for m in held:
        np.testing.assert_allclose(m.joint_position, last)
    assert np.abs(last - 0.29).max() > 0.005


def test_a_jump_of_the_robots_clock_neither_stalls_nor_fast_forwards_the_controller():
    """A driver restart or a clock resync makes the status utime jump: back
    (the controller must not wait for the old time to come again) or ahead
    (it must not sweep through the jump faster than real time)."""
    import threading

    robot, sim, link = _clocked_controller()

    def robot_loop(jump_at: float, jump: float, stop_at: float):  # a real-time robot whose clock jumps once
        t0 = time.monotonic()
        while (t := time.monotonic() - t0) < stop_at:
            robot.status(50.0 + t + (jump if t >= jump_at else 0.0))
            time.sleep(0.005)

    for jump in (+100.0, -40.0):
        thread = threading.Thread(target=robot_loop, args=(0.2, jump, 0.8))
        thread.start()
        t_start, t0 = sim.get_context().get_time(), time.monotonic()
        link.advance(sim, t_start + 0.5)
        wall = time.monotonic() - t0
        thread.join()
        assert sim.get_context().get_time() == pytest.approx(t_start + 0.5)
        assert 0.45 <= wall <= 0.75, (jump, wall)  # on the wall clock's pace through the jump
        if jump > 0:
            assert link.clock_jumps == 1 and link.robot_clock.fault == RobotFault.NONE
        else:  # a clock that goes back is a fault (a second publisher or a restarted driver): the gates stop
            assert link.robot_clock.fault == RobotFault.DUPLICATE_PUBLISHER
            assert "the status clock went back" in link.robot_clock.detail


def test_a_goal_is_taught_on_the_robot_over_lcm(tmp_path):
    """python -m shaping.teach --hardware against the simulated robot: the
    keyframes played through the command gates, the camera's frames over
    LCM, the goal written with the measured gripper poses and no ground
    truth (a real cell has none)."""
    from shaping.cell.goal import read_taught
    from shaping.cell.grasp import target_poses
    from shaping.cell.model import MakeCellModel
    from shaping.cell.poses import pose_step

    r = _rehearse("teach", tmp_path)
    assert r["controller_rc"] == 0, r["controller_stderr"]
    meta = r["goal_yaml"]
    assert "ground_truth_file" not in meta and meta["frames_fused"] == 3, r["controller_stderr"]
    goal = read_taught(Path(r["goal_dir"]) / "goal.yaml")
    assert goal.num_points > 1000 and goal.sim_ground_truth_W is None
    sc = load_scenario(ROOT / "diagrams" / "teach.yaml", "sponge_bend")
    kf = sc.scripted_motion.keyframes[-1]
    want = target_poses(MakeCellModel(sc).grasp, type("T", (), {"left": kf.left, "right": kf.right})())
    d = pose_step(want, goal.X_WG)
    assert np.abs(d[[0, 1, 2, 6, 7, 8]]).max() < 0.003  # the arms went where the keyframes say


def test_a_malformed_status_mid_run_holds_the_arms_and_keeps_the_report(tmp_path):
    """Random bytes on an arm's status channel: caught where the status is
    decoded, the run stops `robot_message_invalid` naming the channel, the
    arms hold (the last command is sent again, then nothing), and the
    report is written."""
    r = _rehearse("malformed", tmp_path)
    _assert_wire_row("malformed", r)
    rep = r["report"]
    assert rep is not None, r["controller_stderr"]
    assert rep["stop_reason"] == "robot_message_invalid" and not rep["success"], _timeline(r)
    assert "iiwa_left status on IIWA_STATUS_LEFT" in rep["stop_detail"]
    assert "does not decode as lcmt_iiwa_status" in rep["stop_detail"]
    assert r["controller_rc"] == 3  # the run ended without success
    late = [t for t in r["commands_after_event"] if t > 1.0]
    assert not late, late  # nothing commanded a second after the fault


def test_a_malformed_camera_message_mid_run_holds_the_arms_and_keeps_the_report(tmp_path):
    """Random bytes on the camera's channel: caught where the frame is
    decoded (Drake's converter would throw inside AdvanceTo), the run stops
    `camera_message_invalid` naming the channel, the arms hold, the report
    is written."""
    r = _rehearse("camera_malformed", tmp_path)
    _assert_wire_row("camera_malformed", r)
    rep = r["report"]
    assert rep is not None, r["controller_stderr"]
    assert rep["stop_reason"] == "camera_message_invalid" and not rep["success"], _timeline(r)
    assert "camera frames on CAMERA_IMAGES" in rep["stop_detail"] and "does not decode" in rep["stop_detail"]
    assert r["controller_rc"] == 3
    late = [t for t in r["commands_after_event"] if t > 1.0]
    assert not late, late


def test_a_placement_the_camera_does_not_confirm_is_refused_before_anything_moves():
    """Empty grippers: perception takes the table between them for the
    object. The placement ICP finds nothing of the model there (fitness 0)
    and the cell model is refused with words that say why."""
    from shaping.cell.model import CellModelError, align_to_cloud, scenario_mesh
    from shaping.cell.registration import SurfaceSampler

    sc = Scenario()
    mesh = scenario_mesh(sc.object, sc.model_mesh).transformed(np.eye(3), np.array([0.6, 0.0, 0.9]))
    surface = SurfaceSampler(mesh, 0.004).points_normals(mesh.visual_positions(mesh.nodes))[0]
    top = surface[surface[:, 2] > surface[:, 2].max() - 0.002]  # what a camera above sees: the top face
    placed, icp = align_to_cloud(mesh, top, 0.03, np.radians(10.0), min_fitness=0.5)
    assert icp["icp_fitness"] > 0.9
    lo = mesh.nodes[:, 2].min()
    xs, ys = np.meshgrid(np.linspace(0.45, 0.75, 40), np.linspace(-0.1, 0.1, 30))
    table = np.c_[xs.ravel(), ys.ravel(), np.full(xs.size, lo - 0.08)]  # 8 cm under the (absent) object
    with pytest.raises(CellModelError, match=r"the camera does not confirm the object between the grippers: 0 %"):
        align_to_cloud(mesh, table, 0.03, np.radians(10.0), min_fitness=0.5)
    assert load_scenario(scenario_text="{}").vision.min_placement_fitness == 0.5
    with pytest.raises(ScenarioError, match="vision.min_placement_fitness"):
        load_scenario(scenario_text="{vision: {min_placement_fitness: 1.5}}")


@pytest.mark.parametrize("fault", ["duplicate", "nan_status", "wrong_joints", "joint_limit"])
def test_a_rogue_status_on_the_wire_is_a_named_stop_with_the_arms_held(fault, tmp_path):
    """A second, stale publisher on an arm's status channel; statuses with a
    NaN joint, with 6 joints, with a joint past its hard limit: each caught
    where the status is decoded, named, the arms held with the last safe
    command and the report written (shaping.faults.WIRE_FAULTS)."""
    from shaping.faults import WIRE_FAULTS

    r = _rehearse(fault, tmp_path)
    _assert_wire_row(fault, r)
    rep = r["report"]
    assert rep["stop_reason"] in WIRE_FAULTS[fault] and "IIWA_STATUS_LEFT" in rep["stop_detail"]
    assert r["garbage_messages_sent"] >= 1


def test_against_a_robot_of_drakes_own_drivers_the_task_converges_within_the_limits(tmp_path):
    """tests/drake_robot.py plays the robot with nothing of ours: Drake's
    ApplyDriverConfigs (an IiwaDriver per arm, each on its own bus, Drake's
    channel names) and ApplyCameraConfig, the sponge a Drake deformable body
    held by fixed constraints. The controller connects by a scenario overlay
    alone and shapes the default task; the commands the robot received
    never step a joint further than its velocity limit allows between two
    status stamps, nor leave the hard limits."""
    r = _rehearse("drake_robot", tmp_path)
    rep = r["report"]
    assert rep is not None, r["controller_stderr"]
    assert r["controller_rc"] == 0 and rep["stop_reason"] == "converged" and rep["success"], _timeline(r)
    assert rep["true_success"] is None  # on hardware the controller has no ground truth
    robot = r["robot"]
    # the robot's own scoring agrees: its truth after the simulated runs' scoring hold (the last command held,
    # once the controller has exited), the instant the in-process runs and the LCM server score
    from shaping.sim.scoring import SCORING_HOLD_S

    assert robot["scoring_hold_s"] == pytest.approx(SCORING_HOLD_S), robot
    assert robot["true_error_m"] <= rep["error_threshold_m"], _claim_trail(rep, robot)
    received = r["robot_command_checks"]
    assert min(r["robot_commands"].values()) > 50, r["robot_commands"]  # both arms were driven
    assert received["bad"] == 0 and received["outside"] == 0, received
    from shaping.faults import STEP_PER_STAMP_LIMIT  # 1: the gate holds each step to the stamps

    assert received["max_step_per_stamp"] <= STEP_PER_STAMP_LIMIT, received
