"""The hardware station: the same ports as the simulated one
(`shaping.station`), over LCM to two real IIWAs and a camera.

Each arm speaks Drake's IIWA messages as the FRI driver (drake-iiwa-driver)
does: `lcmt_iiwa_status` at 200 Hz in, `lcmt_iiwa_command` out, echoing the
status `utime`. The status is decoded by Drake's `LcmSubscriberSystem` +
`IiwaStatusReceiver`. Commands go out through `IiwaCommandGate` (below),
not Drake's `IiwaCommandSender` + `LcmPublisherSystem`: a periodic Drake
publisher cannot withhold a message, and a command must never be published

- once the arm's status is older than `hardware.status_timeout_s` (the
  robot or its driver is gone: publish nothing, report
  `RobotFault.STATUS_TIMEOUT`);
- when it is not finite, leaves the robot's hard joint limits, or jumps
  past the joint velocity limits from the last published command (the gate
  holds that command and reports `RobotFault.UNSAFE_COMMAND`).

The camera (`camera.source`): `lcm` receives Drake's `lcmt_image_array`
(colour + depth aligned to it) through `LcmImageArrayToImages`;
`realsense` reads a D435 through pyrealsense2 (`RealSenseCamera`). A frame
older than `hardware.camera_timeout_s` is passed on as an image with no
depth, so the loop's iteration has no cloud (`no_cloud`) and cannot
converge on it.

`HardwareLink.connect(scenario)` waits for both arms' first status and the
first frame (`hardware.connect_timeout_s`, else a `HardwareError` naming
what is missing): the controller starts from where the robot is.
"""

from __future__ import annotations

import dataclasses
import time

import drake
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Meshcat
from pydrake.manipulation import IiwaStatusReceiver, kIiwaLcmStatusPeriod
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.lcm import LcmSubscriberSystem
from pydrake.systems.sensors import CameraInfo, ImageDepth32F, ImageRgba8U, LcmImageArrayToImages

from shaping.cell.buses import LcmBusSet, arm_bus
from shaping.cell.config import Scenario
from shaping.cell.grasp import ARM, make_arms_plant
from shaping.cell.poses import SIDES
from shaping.cell.signals import ARM_SIGNALS, RobotFault
from shaping.hardware.errors import HardwareError



class ArrivalClock:
    """When the last message on a channel arrived (wall clock, monotonic),
    and how many have: a subscription of its own beside the decoding one,
    stamped as the LCM is pumped."""

    def __init__(self, lcm, channel: str):
        self.channel, self.count, self.last = channel, 0, -np.inf
        self._lcm = lcm
        lcm.Subscribe(channel, self._on_message)

    def _on_message(self, data: bytes) -> None:
        self.count += 1
        self.last = time.monotonic()

    def age(self) -> float:
        """Seconds since the last message, after taking what has arrived
        meanwhile: a controller event that computed for 0.4 s has not
        pumped the LCM, and the gates judge in the same step (Drake's
        LcmInterfaceSystem pumps once a step, before its events)."""
        self._lcm.HandleSubscriptions(0)
        return time.monotonic() - self.last


class LcmPump(LeafSystem):
    """Handles one bus's LCM messages every `period` (the FRI's 5 ms), from
    a Python event: the station's stand-in for Drake's LcmInterfaceSystem.

    Why not Drake's: the station's clocks (ArrivalClock, RobotClock) are
    Python handlers, and Drake 1.58's bindings (nanobind) run a Python
    handler without the interpreter lock when C++ code pumps the LCM inside
    `Simulator.AdvanceTo`: a segfault at the first status. Pumped from a
    Python event, the handlers run with the lock held, on both Drakes. The
    latency is the same: LcmInterfaceSystem pumps once a step, and the
    station's steps are its gates' 5 ms ticks; `ArrivalClock.age` pumps too.
    The subscribers see what was pumped at their next update (Drake's
    LcmSubscriberSystem schedules one as soon as a message is in)."""

    def __init__(self, lcm, period: float = kIiwaLcmStatusPeriod):
        super().__init__()
        self._lcm = lcm
        self.DeclarePeriodicPublishEvent(period, 0.0, self._pump)

    def _pump(self, context) -> None:
        self._lcm.HandleSubscriptions(0)


class RobotClock:
    """The robot's own clock: the `utime` of the arm's latest
    `lcmt_iiwa_status` (the FRI driver's time; the simulated cell's sim
    time). The controller's time follows it on hardware
    (`HardwareLink.advance`), as a ROS node follows `/clock`: on a real
    robot it runs with the wall clock, and behind a simulated cell slower
    than real time the controller's motions, settling and timeouts keep
    the robot's pace instead of running ahead of it."""

    def __init__(self, lcm, channel: str):
        self.utime: int | None = None
        self.arrived = -np.inf  # wall clock (monotonic) of the last status
        self._lcm = lcm
        lcm.Subscribe(channel, self._on_message)

    def _on_message(self, data: bytes) -> None:
        self.utime = drake.lcmt_iiwa_status.decode(data).utime
        self.arrived = time.monotonic()

    def pump(self, timeout_ms: int = 0) -> None:
        self._lcm.HandleSubscriptions(timeout_ms)


# The gate's start (state[9]): no status yet; a status seen by the clock (the
# subscriber takes it at its next update, which may come after this tick:
# the clock can see a message first when its pump runs inside the gate's
# update); started from the measured joints one tick later.
_WAITING, _SEEN, _STARTED = 0.0, 0.5, 1.0


class IiwaCommandGate(LeafSystem):
    """One arm's commands to the robot, published only when safe (module
    doc). Every `period` (the FRI's 5 ms) it takes the commanded position,
    checks it against the last published one and the hard limits, and
    publishes `lcmt_iiwa_command` with the latest status's `utime`.

    .. pydrake_system::

        name: IiwaCommandGate
        input_ports:
        - position
        - position_measured
        - time_measured
        output_ports:
        - fault
        - fault_detail

    State: [q_last (7), t_change, fault, started] and the fault's words
    (`fault_detail`, for the report). Before the first
    status nothing is published; one tick after it q_last starts at the
    measured joints.
    A step of |dq| is allowed when |dq| <= v_max * min(t - t_change,
    `max_step_time`) * 1.05 per joint (t_change: when the published command
    last changed; `max_step_time`: the controller's QP period)."""

    def __init__(self, lcm, channel: str, status_clock: ArrivalClock, q_lo: np.ndarray, q_hi: np.ndarray,
                 v_max: np.ndarray, status_timeout: float, max_step_time: float,
                 period: float = kIiwaLcmStatusPeriod):
        super().__init__()
        self._msg_type = drake.lcmt_iiwa_command
        self._lcm, self._channel, self._clock = lcm, channel, status_clock
        self._lo, self._hi, self._v = (np.asarray(a, float) for a in (q_lo, q_hi, v_max))
        self._timeout, self._max_dt = status_timeout, max_step_time
        self._q = self.DeclareVectorInputPort("position", 7)
        self._meas = self.DeclareVectorInputPort("position_measured", 7)
        self._time = self.DeclareVectorInputPort("time_measured", 1)
        self._state = self.DeclareDiscreteState(10)
        self._detail = self.DeclareAbstractState(AbstractValue.Make(""))  # what the fault was, for the report
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.DeclarePeriodicPublishEvent(period, 0.0, self._publish)
        self.DeclareAbstractOutputPort(
            "fault", lambda: AbstractValue.Make(RobotFault.NONE),
            lambda c, o: o.set_value(RobotFault(int(c.get_discrete_state(self._state)[8]))),
            prerequisites_of_calc={self.xd_ticket()})
        self.DeclareAbstractOutputPort(
            "fault_detail", lambda: AbstractValue.Make(""),
            lambda c, o: o.set_value(c.get_abstract_state(self._detail).get_value()),
            prerequisites_of_calc={self.xa_ticket()})

    @property
    def status_clock(self) -> "ArrivalClock":
        """When this arm's status last arrived (the connect check waits on it)."""
        return self._clock

    def check(self, q_cmd: np.ndarray, q_last: np.ndarray, dt: float) -> str:
        """'' when q_cmd may follow q_last after dt seconds, else why not."""
        if not np.isfinite(q_cmd).all():
            return "a command is not finite"
        if ((q_cmd < self._lo) | (q_cmd > self._hi)).any():
            j = int(np.argmax((q_cmd < self._lo) | (q_cmd > self._hi)))
            return f"joint {j + 1} commanded to {q_cmd[j]:.3f} rad, outside [{self._lo[j]:.3f}, {self._hi[j]:.3f}]"
        allowed = self._v * min(max(dt, 0.0), self._max_dt) * 1.05 + 1e-6
        over = np.abs(q_cmd - q_last) > allowed
        if over.any():
            j = int(np.argmax(over))
            return (f"joint {j + 1} would jump {abs(q_cmd[j] - q_last[j]):.4f} rad in {dt:.3f} s, past its "
                    f"velocity limit {self._v[j]:.3f} rad/s")
        return ""

    def _update(self, context, state):
        x = np.array(context.get_discrete_state(self._state).value())
        detail = ""
        t = context.get_time()
        if x[8] == RobotFault.NONE and x[9] == _STARTED and self._clock.age() > self._timeout:
            x[8] = RobotFault.STATUS_TIMEOUT
            detail = f"no status on {self._clock.channel} for {self._clock.age():.3f} s"
        if x[8] == RobotFault.NONE:
            if x[9] == _SEEN:  # a tick after the first status: the subscriber has it, start where the arm is
                x[:7], x[7], x[9] = self._meas.Eval(context), t, _STARTED
            elif x[9] == _WAITING:
                if self._clock.count > 0:
                    x[9] = _SEEN
            elif self._q.HasValue(context):
                q = np.asarray(self._q.Eval(context), float)
                why = self.check(q, x[:7], t - x[7])
                if why:
                    x[8] = RobotFault.UNSAFE_COMMAND  # hold the last published command
                    detail = f"refused on {self._channel}: {why}"
                elif np.any(q != x[:7]):
                    x[:7], x[7] = q, t
        state.get_mutable_discrete_state(self._state).SetFromVector(x)
        if detail:
            state.get_mutable_abstract_state(self._detail).set_value(detail)

    def _send(self, q: np.ndarray, status_time_s: float) -> None:
        msg = self._msg_type()
        msg.utime = int(round(status_time_s * 1e6))
        msg.num_joints = 7
        msg.joint_position = [float(v) for v in q]
        msg.num_torques = 0
        msg.joint_torque = []
        self._lcm.Publish(self._channel, msg.encode())

    def _publish(self, context):
        x = context.get_discrete_state(self._state).value()
        if x[9] == _STARTED and x[8] != RobotFault.STATUS_TIMEOUT:
            self._send(x[:7], float(self._time.Eval(context)[0]))

    def hold(self, context, repeats: int = 5) -> None:
        """Publishes the last command published (the arm stops there, within
        one 5 ms step of where it was going), unless the status has timed
        out (the robot is gone). Not the measured joints: under the
        object's load a position-controlled arm sits a little off its
        command, and commanding where it is measured lets it give way by
        that much again (measured over LCM on the default task: the true e
        went from 0.032 to 0.040 m after such a hold)."""
        x = context.get_discrete_state(self._state).value()
        if x[9] != _STARTED or self._clock.age() > self._timeout:
            return
        q = np.array(x[:7], float)
        if not np.isfinite(q).all():
            return
        for _ in range(repeats):
            self._send(q, float(self._time.Eval(context)[0]))
            time.sleep(kIiwaLcmStatusPeriod)


class WorstFault(LeafSystem):
    """The first fault of several gates (the station's `robot.fault`).

    .. pydrake_system::

        name: WorstFault
        input_ports:
        - fault_0
        - fault_1
        output_ports:
        - fault
    """

    def __init__(self, n: int = 2):
        super().__init__()
        self._ins = [self.DeclareAbstractInputPort(f"fault_{i}", AbstractValue.Make(RobotFault.NONE))
                     for i in range(n)]

        def calc(context, out):
            faults = [p.Eval(context) for p in self._ins]
            out.set_value(next((f for f in faults if f != RobotFault.NONE), RobotFault.NONE))

        self.DeclareAbstractOutputPort("fault", lambda: AbstractValue.Make(RobotFault.NONE), calc)


class FrameGate(LeafSystem):
    """Passes the camera's frames on while they are fresh; an older frame
    than `timeout` [s] (wall clock since the last message) goes on with no
    depth, so no cloud comes of it.

    .. pydrake_system::

        name: FrameGate
        input_ports:
        - rgb_image
        - depth_image
        output_ports:
        - rgb_image
        - depth_image
    """

    def __init__(self, clock, timeout: float, width: int, height: int):
        super().__init__()
        self._clock, self._timeout = clock, timeout
        self._rgb = self.DeclareAbstractInputPort("rgb_image", AbstractValue.Make(ImageRgba8U(width, height)))
        self._depth = self.DeclareAbstractInputPort("depth_image", AbstractValue.Make(ImageDepth32F(width, height)))
        self.DeclareAbstractOutputPort("rgb_image", lambda: AbstractValue.Make(ImageRgba8U(width, height)),
                                       lambda c, o: o.set_value(self._rgb.Eval(c)))
        self._blank = ImageDepth32F(width, height)  # zero depth: no return

        def depth(context, out):
            out.set_value(self._depth.Eval(context) if self.fresh() else self._blank)

        # the decision depends on the wall clock: recomputed every step, not cached on the inputs
        self.DeclareAbstractOutputPort("depth_image", lambda: AbstractValue.Make(ImageDepth32F(width, height)), depth,
                                       prerequisites_of_calc={self.time_ticket(), self.all_input_ports_ticket()})

    @property
    def clock(self):
        """When the last frame arrived (the connect check waits on it)."""
        return self._clock

    def fresh(self) -> bool:
        return self._clock.age() <= self._timeout


@dataclasses.dataclass
class FirstMeasurements:
    q: np.ndarray  # (14,) measured joints, left then right
    rgb: np.ndarray  # (h, w, 3) uint8
    depth: np.ndarray  # (h, w) float32 [m]
    camera_info: CameraInfo | None = None  # the device's own intrinsics (RealSense), else None: the scenario's


def MakeLcmStation(scenario: Scenario, meshcat: Meshcat | None = None, *, lcm=None) -> Diagram:
    """The station over LCM (module doc), with the simulated station's ports
    (less the simulation's ground truth). `lcm`: an `LcmBusSet`, one
    DrakeLcm for every bus, or None (the scenario's `lcm_buses`)."""
    buses = lcm if isinstance(lcm, LcmBusSet) else LcmBusSet(scenario, lcm)
    builder = DiagramBuilder()
    for i, bus_lcm in enumerate(buses.unique()):
        builder.AddSystem(LcmPump(bus_lcm)).set_name("lcm" if i == 0 else f"lcm_{i}")
    arms = make_arms_plant(scenario.station.directives_file)
    limits = arms.GetPositionLowerLimits(), arms.GetPositionUpperLimits(), arms.GetVelocityUpperLimits()
    worst = builder.AddSystem(WorstFault(len(SIDES)))
    worst.set_name("robot_fault")
    for i, side in enumerate(SIDES):
        gate = _AddArm(builder, scenario, buses[arm_bus(scenario, side)], side,
                       [lim[7 * i:7 * i + 7] for lim in limits])
        builder.Connect(gate.GetOutputPort("fault"), worst.get_input_port(i))
    builder.ExportOutput(worst.get_output_port(), "robot.fault")
    _AddCamera(builder, scenario, buses)
    diagram = builder.Build()
    diagram.set_name("station")
    return diagram


def _AddArm(builder: DiagramBuilder, scenario: Scenario, lcm, side: str, limits) -> "IiwaCommandGate":
    """One arm: its status decoded (Drake's IiwaStatusReceiver) and exported
    as the station's outputs, its commands through an IiwaCommandGate;
    returns the gate."""
    h = scenario.hardware
    cmd_ch, status_ch = h.channels(side)
    # Initialize waits for a message: the controller's first tick reads where the arm is, not zeros
    sub = builder.AddSystem(LcmSubscriberSystem.Make(
        status_ch, drake.lcmt_iiwa_status, lcm, use_cpp_serializer=True,
        wait_for_message_on_initialization_timeout=h.connect_timeout_s))
    sub.set_name(f"{ARM[side]}_status_subscriber")
    rec = builder.AddSystem(IiwaStatusReceiver(7))
    rec.set_name(f"{ARM[side]}_status_receiver")
    builder.Connect(sub.get_output_port(), rec.get_input_port())
    for signal in ARM_SIGNALS:
        builder.ExportOutput(rec.GetOutputPort(signal), f"{ARM[side]}.{signal}")
    lo, hi, vmax = limits
    gate = builder.AddSystem(IiwaCommandGate(lcm, cmd_ch, ArrivalClock(lcm, status_ch), lo, hi, vmax,
                                             h.status_timeout_s, scenario.controller.diffik_period))
    gate.set_name(f"{ARM[side]}_command_gate")
    builder.ExportInput(gate.GetInputPort("position"), f"{ARM[side]}.position")
    builder.Connect(rec.GetOutputPort("position_measured"), gate.GetInputPort("position_measured"))
    builder.Connect(rec.GetOutputPort("time_measured"), gate.GetInputPort("time_measured"))
    return gate


def _AddCamera(builder: DiagramBuilder, scenario: Scenario, buses: LcmBusSet) -> None:
    """The camera's frames (Drake's lcmt_image_array over LCM, or a
    RealSense on this PC) through a FrameGate, exported as the station's."""
    cam, h = scenario.camera, scenario.hardware
    if cam.source in ("auto", "lcm"):
        lcm = buses[cam.lcm_bus]
        sub = builder.AddSystem(LcmSubscriberSystem.Make(
            cam.lcm_channel, drake.lcmt_image_array, lcm, use_cpp_serializer=True,
            wait_for_message_on_initialization_timeout=h.connect_timeout_s))
        sub.set_name("camera_subscriber")
        images = builder.AddSystem(LcmImageArrayToImages())
        builder.Connect(sub.get_output_port(), images.GetInputPort("image_array_t"))
        rgb_port, depth_port = images.GetOutputPort("color_image"), images.GetOutputPort("depth_image")
        clock = ArrivalClock(lcm, cam.lcm_channel)
    elif cam.source == "realsense":
        from shaping.hardware.realsense import RealSenseCamera

        rs = builder.AddSystem(RealSenseCamera(cam.width, cam.height, cam.realsense_serial, int(round(cam.fps))))
        rs.set_name("realsense")
        rgb_port, depth_port, clock = rs.GetOutputPort("rgb_image"), rs.GetOutputPort("depth_image"), rs.clock
    else:
        raise HardwareError(f"camera.source '{cam.source}' is the simulation's; on hardware use lcm or realsense")
    gate = builder.AddSystem(FrameGate(clock, h.camera_timeout_s, cam.width, cam.height))
    gate.set_name("camera_frame_gate")
    builder.Connect(rgb_port, gate.GetInputPort("rgb_image"))
    builder.Connect(depth_port, gate.GetInputPort("depth_image"))
    builder.ExportOutput(gate.GetOutputPort("rgb_image"), f"{cam.name}.rgb_image")
    builder.ExportOutput(gate.GetOutputPort("depth_image"), f"{cam.name}.depth_image")


def command_gates(station: Diagram) -> list:
    """The arms' command gates of an LCM station, found by name."""
    return [station.GetSubsystemByName(f"{ARM[s]}_command_gate") for s in SIDES]


def arrival_clocks(station: Diagram) -> dict:
    """What the connect check waits for -> when it last arrived: each arm's
    status and the camera's frames, from the station's gates (named by arm
    and channel: two arms may share a channel name on two buses)."""
    clocks = {f"{ARM[s]} status on {g.status_clock.channel}": g.status_clock
              for s, g in zip(SIDES, command_gates(station))}
    frames = station.GetSubsystemByName("camera_frame_gate").clock
    clocks[f"camera frames on {getattr(frames, 'channel', 'the RealSense')}"] = frames
    return clocks


class HardwareLink:
    """The controller's connection to the real cell: the LCM, the first
    measurements, and the arms' command gates (to hold on Ctrl-C)."""

    def __init__(self, lcm, first: FirstMeasurements, scenario: Scenario, robot_clock: "RobotClock"):
        self.lcm, self.first, self.scenario = lcm, first, scenario
        self.robot_clock = robot_clock  # the left arm's status time: the controller's clock

    @staticmethod
    def connect(scenario: Scenario, lcm=None) -> "HardwareLink":
        """Waits for both arms' status and a camera frame (module doc). `lcm`
        as MakeLcmStation's."""
        lcm = lcm if isinstance(lcm, LcmBusSet) else LcmBusSet(scenario, lcm)
        robot_clock = RobotClock(lcm[arm_bus(scenario, SIDES[0])], scenario.hardware.channels(SIDES[0])[1])
        probe = MakeLcmStation(scenario, lcm=lcm)
        timeout = scenario.hardware.connect_timeout_s
        deadline = time.monotonic() + timeout
        clocks = arrival_clocks(probe)
        while time.monotonic() < deadline and not all(c.count for c in clocks.values()):
            lcm.pump(10)
            for c in clocks.values():
                if hasattr(c, "poll"):  # a camera read directly, not over LCM
                    c.poll()
        missing = [ch for ch, c in clocks.items() if not c.count]
        if missing:
            raise HardwareError(f"nothing received within hardware.connect_timeout_s = {timeout:g} s on "
                                f"{', '.join(missing)} (LCM {lcm.describe()}): is the "
                                f"robot driver (and the camera) running on this network?")
        ctx = probe.CreateDefaultContext()
        probe.ExecuteInitializationEvents(ctx)  # the received messages into the subscribers' state
        q = np.concatenate([probe.GetOutputPort(f"{ARM[s]}.position_measured").Eval(ctx) for s in SIDES])
        if not np.isfinite(q).all():
            raise HardwareError(f"the arms' status gives non-finite joint positions: {q}")
        cam = scenario.camera.name
        info = None
        if scenario.camera.source == "realsense":
            rs = probe.GetSubsystemByName("realsense")
            (rgb, depth), info = rs.latest(), rs.info
        else:
            rgb = np.array(probe.GetOutputPort(f"{cam}.rgb_image").Eval(ctx).data, copy=True)[:, :, :3]
            depth = np.array(probe.GetOutputPort(f"{cam}.depth_image").Eval(ctx).data, copy=True)[:, :, 0]
        c = scenario.camera
        if rgb.shape[:2] != (c.height, c.width) or depth.shape != (c.height, c.width):
            raise HardwareError(f"the camera sends {rgb.shape[1]}x{rgb.shape[0]} colour and "
                                f"{depth.shape[1] if depth.ndim == 2 else '?'}x{depth.shape[0]} depth; the scenario "
                                f"says camera {c.width}x{c.height}")
        return HardwareLink(lcm, FirstMeasurements(np.asarray(q, float), rgb, depth, info), scenario, robot_clock)

    def advance(self, simulator, t_final: float) -> None:
        """Runs the controller's simulator on the robot's clock (RobotClock)
        to t_final or until a monitor stops it. While the robot is silent
        past `hardware.status_timeout_s` the controller's time goes on with
        the wall clock, so that the command gates see the silence, stop
        publishing and the servo stops (robot_status_timeout).

        The controller's time never runs faster than the wall clock (its
        commands could otherwise sweep faster than the joint velocity
        limits in real time), and a jump of the robot's clock (backwards, or
        ahead by more than the wall time passed plus 0.5 s: a driver
        restart, a clock resync) re-anchors it instead of stalling the
        controller or fast-forwarding it."""
        from pydrake.systems.analysis import SimulatorStatus

        clock = self.robot_clock
        timeout = self.scenario.hardware.status_timeout_s
        ctx = simulator.get_context()
        clock.pump()
        start_utime, start_t, prev_utime = clock.utime, ctx.get_time(), clock.utime
        self.clock_jumps = 0
        wall = time.monotonic()
        while ctx.get_time() < t_final:
            clock.pump(1)
            now = time.monotonic()
            if clock.utime is None or now - clock.arrived > timeout:
                target = ctx.get_time() + (now - wall)  # silent: wall-clock time, so the gates judge it
            else:
                jumped = prev_utime is not None and (
                    clock.utime < prev_utime or 1e-6 * (clock.utime - prev_utime) > (now - wall) + 0.5)
                if start_utime is None or jumped:
                    self.clock_jumps += int(jumped)
                    start_utime, start_t = clock.utime, ctx.get_time()
                prev_utime = clock.utime
                target = min(start_t + 1e-6 * (clock.utime - start_utime), ctx.get_time() + (now - wall) + 0.005)
            wall = now
            if target <= ctx.get_time() + 1e-9:
                continue
            status = simulator.AdvanceTo(min(target, t_final))
            if status.reason() == SimulatorStatus.ReturnReason.kReachedTerminationCondition:
                return

    @staticmethod
    def fault_detail(station: Diagram, station_context) -> str:
        """What the command gates refused or missed, in words (the report's
        `stop_detail` for a robot fault)."""
        words = [g.GetOutputPort("fault_detail").Eval(station.GetSubsystemContext(g, station_context))
                 for g in command_gates(station)]
        return "; ".join(w for w in words if w)

    @staticmethod
    def hold(station: Diagram, station_context) -> None:
        """The arms hold (Ctrl-C, the end of a run): each gate publishes its
        last command again."""
        for gate in command_gates(station):
            gate.hold(station.GetSubsystemContext(gate, station_context))
