"""The hardware station: the same ports as the simulated one
(`shaping.station`), over LCM to two real IIWAs and a camera.

Each arm speaks Drake's IIWA messages as the FRI driver (drake-iiwa-driver)
does: `lcmt_iiwa_status` at 200 Hz in, `lcmt_iiwa_command` out, echoing the
status `utime`. Every status is checked where it is decoded
(`StatusMonitor`: it decodes, has 7 finite joints within the hard limits,
its clock advances and does not go back, its joints do not jump) and only
then reaches the station's ports (`IiwaStatusInput`); a status that fails
is a named `RobotFault` (module `shaping.cell.signals`), the gate holds and
the run stops with its name. Commands go out through `IiwaCommandGate` (below),
not Drake's `IiwaCommandSender` + `LcmPublisherSystem`: a periodic Drake
publisher cannot withhold a message, and a command must never be published

- once the arm's status is older than `hardware.status_timeout_s` (the
  robot or its driver is gone: publish nothing, report
  `RobotFault.STATUS_TIMEOUT`);
- when it is not finite, leaves the robot's hard joint limits, or jumps
  past the joint velocity limits from the last published command (the gate
  holds that command and reports `RobotFault.UNSAFE_COMMAND`).

The camera (`camera.source`): `lcm` receives Drake's `lcmt_image_array`
(colour + depth aligned to it), each checked where it is decoded
(`shaping.hardware.frames`: a message that is not a frame of the
scenario's camera stops the run `camera_message_invalid`);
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
from pydrake.manipulation import kIiwaLcmStatusPeriod
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.sensors import CameraInfo, ImageDepth32F, ImageRgba8U

from shaping.cell.buses import LcmBusSet, arm_bus
from shaping.cell.config import DEPTH_16U_ROUNDING, Scenario
from shaping.cell.grasp import ARM, make_arms_plant
from shaping.cell.poses import SIDES
from shaping.cell.signals import ARM_SIGNALS, RobotFault
from shaping.hardware.errors import HardwareError
from shaping.hardware.frames import CameraInput, FrameMonitor



class LcmPump(LeafSystem):
    """Handles one bus's LCM messages every `period` (the FRI's 5 ms), from
    a Python event: the station's stand-in for Drake's LcmInterfaceSystem.

    Why not Drake's: the station's listeners (StatusMonitor, FrameMonitor)
    are Python handlers, and Drake 1.58's bindings (nanobind) run a Python
    handler without the interpreter lock when C++ code pumps the LCM inside
    `Simulator.AdvanceTo`: a segfault at the first status. Pumped from a
    Python event, the handlers run with the lock held, on both Drakes. The
    latency is the same: LcmInterfaceSystem pumps once a step, and the
    station's steps are its gates' 5 ms ticks; the monitors' `age()` pumps
    too. The station's inputs (IiwaStatusInput, CameraInput) take what was
    pumped at their next 5 ms tick."""

    def __init__(self, lcm, period: float = kIiwaLcmStatusPeriod):
        super().__init__()
        self._lcm = lcm
        self.DeclarePeriodicPublishEvent(period, 0.0, self._pump)

    def _pump(self, context) -> None:
        self._lcm.HandleSubscriptions(0)


class StatusMonitor:
    """Every `lcmt_iiwa_status` on one arm's bus and channel, checked where
    it is decoded, before anything believes it. A message that does not
    decode, reports another joint count than 7 or a value that is not
    finite, or whose measured joints jump further from the last status than
    4 times the velocity limits allow in the time between their stamps (at
    most the wall time between their arrivals), is a
    `MESSAGE_INVALID` fault; a stamp that goes back is `DUPLICATE_PUBLISHER`
    (two interleaved sources on one channel, or a driver restarted under a
    running controller); stamps that stop advancing for `stall_timeout`
    (`hardware.clock_stall_s`) while messages keep coming are `CLOCK_STALLED`; a joint measured past
    its hard limit is `JOINT_LIMIT`. The first fault is kept (`fault`,
    `detail`) and nothing after it is believed: the gate holds its last
    command and the run stops with the fault's name.

    What it keeps of the valid statuses: the latest (`latest`, read by the
    station's IiwaStatusInput), how many (`count`), when the last arrived
    (`last`, on `wall_clock`, `time.monotonic` unless a test drives its
    own; `age()`), and the robot's clock
    (`utime` of the latest: the controller's time on hardware follows it,
    as a ROS node follows `/clock`, so behind a simulated cell slower than
    real time the controller keeps the robot's pace). One monitor per bus
    and channel (`monitor_for`): two arms on two buses may use the same
    channel name."""

    JOINT_LIMIT_TOLERANCE = 1e-3  # rad: a measured joint this far past its limit is past it
    JUMP_FACTOR = 4.0  # a measured joint may move at most this times its velocity limit between two stamps
    JUMP_FLOOR = 0.05  # rad: ... plus this (a simulated arm in a rehearsal moved 0.045 rad between 5 ms stamps)

    def __init__(self, lcm, channel: str, q_lo, q_hi, v_max, stall_timeout: float, arm: str = "arm",
                 period: float = kIiwaLcmStatusPeriod, wall_clock=time.monotonic):
        self.channel, self.arm = channel, arm
        self._now = wall_clock  # seconds, monotonic; a test may pass a clock it drives
        self._lo, self._hi, self._v = (np.asarray(a, float) for a in (q_lo, q_hi, v_max))
        self._timeout, self._period = float(stall_timeout), float(period)
        self.count, self.last, self.utime, self.latest = 0, -np.inf, None, None
        self.fault, self.detail = RobotFault.NONE, ""
        self._advanced_at = None  # wall clock when the stamp last advanced
        self._lcm = lcm
        lcm.Subscribe(channel, self._on_message)

    @property
    def arrived(self) -> float:
        return self.last

    def age(self) -> float:
        """Seconds since the last valid status, after taking what has
        arrived meanwhile: a controller event that computed for 0.4 s has not
        pumped the LCM, and the gates judge in the same step."""
        self._lcm.HandleSubscriptions(0)
        return self._now() - self.last

    def pump(self, timeout_ms: int = 0) -> None:
        self._lcm.HandleSubscriptions(timeout_ms)

    def _fail(self, fault: RobotFault, why: str) -> None:
        if self.fault == RobotFault.NONE:
            self.fault, self.detail = fault, f"{self.arm} status on {self.channel}: {why}"

    def _on_message(self, data: bytes) -> None:
        if self.fault != RobotFault.NONE:
            return
        now = self._now()
        try:
            msg = drake.lcmt_iiwa_status.decode(data)
        except Exception as e:  # the generated decoder raises ValueError, struct.error, ...
            return self._fail(RobotFault.MESSAGE_INVALID, f"a message of {len(data)} bytes that does not decode as "
                                                          f"lcmt_iiwa_status ({type(e).__name__}: {e})")
        if msg.num_joints != 7:
            return self._fail(RobotFault.MESSAGE_INVALID, f"a status of {msg.num_joints} joints; the arm has 7")
        fields = ("joint_position_measured", "joint_position_commanded", "joint_velocity_estimated",
                  "joint_torque_measured", "joint_torque_external")
        values = {f: np.asarray(getattr(msg, f), float) for f in fields}
        for f, v in values.items():
            if v.shape != (7,) or not np.isfinite(v).all():
                return self._fail(RobotFault.MESSAGE_INVALID, f"{f} is not 7 finite numbers: {v.tolist()}")
        q = values["joint_position_measured"]
        past = (q < self._lo - self.JOINT_LIMIT_TOLERANCE) | (q > self._hi + self.JOINT_LIMIT_TOLERANCE)
        if past.any():
            j = int(np.argmax(past))
            return self._fail(RobotFault.JOINT_LIMIT, f"joint {j + 1} measured at {q[j]:.4f} rad, past its hard "
                                                      f"limits [{self._lo[j]:.4f}, {self._hi[j]:.4f}]")
        if self.latest is not None:
            if msg.utime < self.utime:
                return self._fail(RobotFault.DUPLICATE_PUBLISHER,
                                  f"the status clock went back from {1e-6 * self.utime:.6f} s to "
                                  f"{1e-6 * msg.utime:.6f} s: a second publisher on this channel (or the driver "
                                  "restarted)")
            # the time the joints had to move: the stamps' difference, but no more than the wall time since
            # the last status (a clock that leaps ahead does not license a leap of the joints)
            dt = max(min(1e-6 * (msg.utime - self.utime), now - self.last + 2 * self._period), self._period)
            step = np.abs(q - np.asarray(self.latest.joint_position_measured))
            over = step > self.JUMP_FACTOR * self._v * dt + self.JUMP_FLOOR
            if over.any():
                j = int(np.argmax(over))
                return self._fail(RobotFault.MESSAGE_INVALID,
                                  f"joint {j + 1} measured {step[j]:.4f} rad from the last status {dt:.3f} s before, "
                                  f"past its velocity limit {self._v[j]:.3f} rad/s: not this arm's motion "
                                  "(a second publisher?)")
            if msg.utime == self.utime:
                if now - self._advanced_at > self._timeout:
                    return self._fail(RobotFault.CLOCK_STALLED,
                                      f"statuses keep coming but their clock has stood at {1e-6 * msg.utime:.6f} s "
                                      f"for {now - self._advanced_at:.3f} s (hardware.clock_stall_s = "
                                      f"{self._timeout:g})")
            else:
                self._advanced_at = now
        else:
            self._advanced_at = now
        self.latest, self.utime, self.last = msg, msg.utime, now
        self.count += 1


def monitor_for(buses: LcmBusSet, bus: str, channel: str, *args, **kw) -> StatusMonitor:
    """The StatusMonitor of a bus and channel, made once per LcmBusSet: the
    connect check's probe station and the station that runs share it (what
    arrived in between is not lost, a fault seen at connect stays seen)."""
    key = ("status", bus, channel)
    if key not in buses.listeners:
        buses.listeners[key] = StatusMonitor(buses[bus], channel, *args, **kw)
    return buses.listeners[key]


class IiwaStatusInput(LeafSystem):
    """One arm's status as the station's output ports, from its
    StatusMonitor's latest valid status: every 5 ms (and at
    initialization) the latest is taken into the state, so a port reads
    where the arm is. Drake's LcmSubscriberSystem + IiwaStatusReceiver do
    this decode, but they cannot refuse a message: a status of another
    joint count stops the process in a Drake assertion, bytes that do not
    decode throw inside `AdvanceTo` (the run then ends with no hold). Here
    only what the monitor checked comes through.

    .. pydrake_system::

        name: IiwaStatusInput
        output_ports:
        - position_commanded
        - position_measured
        - velocity_estimated
        - torque_measured
        - torque_external
        - time_measured
    """

    FIELDS = {"position_commanded": "joint_position_commanded", "position_measured": "joint_position_measured",
              "velocity_estimated": "joint_velocity_estimated", "torque_measured": "joint_torque_measured",
              "torque_external": "joint_torque_external"}

    def __init__(self, monitor: StatusMonitor, period: float = kIiwaLcmStatusPeriod):
        super().__init__()
        self._monitor = monitor
        n = len(self.FIELDS)
        self._state = self.DeclareDiscreteState(7 * n + 1)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._take)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._take)
        for i, name in enumerate(self.FIELDS):
            self.DeclareVectorOutputPort(name, 7, lambda c, o, i=i: o.SetFromVector(
                c.get_discrete_state(self._state).value()[7 * i:7 * i + 7]), prerequisites_of_calc={self.xd_ticket()})
        self.DeclareVectorOutputPort("time_measured", 1, lambda c, o: o.SetFromVector(
            c.get_discrete_state(self._state).value()[7 * n:]), prerequisites_of_calc={self.xd_ticket()})

    @property
    def monitor(self) -> StatusMonitor:
        return self._monitor

    def _take(self, context, state) -> None:
        msg = self._monitor.latest
        if msg is None:
            return
        x = np.concatenate([np.asarray(getattr(msg, f), float) for f in self.FIELDS.values()] + [[1e-6 * msg.utime]])
        state.get_mutable_discrete_state(self._state).SetFromVector(x)


# The gate's start (state[9]): no status yet; started, from the measured
# joints of the monitor's first checked status. Not from the status input's
# port: its state takes a message a tick after the monitor has it, or two
# when the gate's own pump brought it in (updates at one time all read the
# context from before them), and a gate started from that port started at
# zeros and refused the controller's first command as a 0.3 rad jump.
_WAITING, _STARTED = 0.0, 1.0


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
        - position_published

    State: [q_published (7), t_change, fault, started, stamp_published,
    q_controller (7)] and the fault's words (`fault_detail`, for the
    report). Before the first status nothing is published; at the tick that
    sees it both commands start at its measured joints (read from the
    monitor).

    Two checks, on two clocks:

    - the controller's: a step of |dq| from the controller's last command
      is allowed when |dq| <= v_max * min(t - t_change, `max_step_time`) *
      1.05 per joint (t_change: when the controller's command last changed;
      `max_step_time`: the controller's QP period). A larger one is a broken
      controller: refused, UNSAFE_COMMAND, the last published command held.
    - the robot's: what is published moves no joint further from the last
      published command than v_max times the advance of the status stamps
      since it (at most one status period), so the robot, which takes the
      latest command each period, never steps a joint past its velocity
      limit, whatever the controller's clock did. A command further than
      that is published as far as the stamps allow (it trails, it is not a
      fault: a late status, or two QP ticks under one stamp, is the wire's
      jitter), and `position_published` says what went out: the QP
      integrates from it (DualArmDiffIk), so a trailing command is not
      believed reached. Without that feedback the QP ran ahead of the arm
      and said reached while it still moved (3.6 mm of true e on the
      default task over LCM on a loaded machine)."""

    def __init__(self, lcm, channel: str, status_clock: StatusMonitor, q_lo: np.ndarray, q_hi: np.ndarray,
                 v_max: np.ndarray, status_timeout: float, max_step_time: float,
                 period: float = kIiwaLcmStatusPeriod):
        super().__init__()
        self._msg_type = drake.lcmt_iiwa_command
        self._lcm, self._channel, self._clock = lcm, channel, status_clock
        self._lo, self._hi, self._v = (np.asarray(a, float) for a in (q_lo, q_hi, v_max))
        self._timeout, self._max_dt, self._period = status_timeout, max_step_time, period
        self._q = self.DeclareVectorInputPort("position", 7)
        self._meas = self.DeclareVectorInputPort("position_measured", 7)
        self._time = self.DeclareVectorInputPort("time_measured", 1)
        self._state = self.DeclareDiscreteState(18)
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
        # what was published (NaN before the first status: nothing was)
        self.DeclareVectorOutputPort("position_published", 7, self._calc_published,
                                     prerequisites_of_calc={self.xd_ticket()})

    @property
    def status_clock(self) -> "StatusMonitor":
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

    def _calc_published(self, context, out) -> None:
        x = context.get_discrete_state(self._state).value()
        out.SetFromVector(x[:7] if x[9] == _STARTED else np.full(7, np.nan))

    def robot_step(self, q_cmd: np.ndarray, q_last: np.ndarray, stamp_advance: float) -> np.ndarray:
        """q_cmd, or as far toward it from q_last as the robot's clock allows:
        v_max times the status stamps' advance since q_last went out, at most
        one status period (class doc)."""
        budget = self._v * min(max(stamp_advance, 0.0), self._period)
        return q_last + np.clip(q_cmd - q_last, -budget, budget)

    def _latest_stamp(self, context) -> float:
        """The newest checked status's stamp [s]: the monitor's, fresher than
        the status input's port (a tick behind it)."""
        msg = self._clock.latest
        return 1e-6 * msg.utime if msg is not None else float(self._time.Eval(context)[0])

    def _update(self, context, state):
        x = np.array(context.get_discrete_state(self._state).value())
        detail = ""
        t = context.get_time()
        # age() first: it takes what has arrived, so a bad message already in the buffer is judged as what it
        # is, not hidden behind the silence it came after (a busy controller drains both in one pump)
        age = self._clock.age()
        if x[8] == RobotFault.NONE and self._clock.fault != RobotFault.NONE:  # the status itself was wrong
            x[8], detail = self._clock.fault, self._clock.detail
        if x[8] == RobotFault.NONE and x[9] == _STARTED and age > self._timeout:
            x[8] = RobotFault.STATUS_TIMEOUT
            detail = f"no status on {self._clock.channel} for {age:.3f} s"
        if x[8] == RobotFault.NONE:
            if x[9] == _WAITING:
                first = self._clock.latest
                if first is not None:  # start where the arm is, from the checked status itself
                    x[:7], x[7], x[9], x[10] = np.asarray(first.joint_position_measured, float), t, _STARTED, \
                        1e-6 * first.utime
                    x[11:18] = x[:7]
            elif self._q.HasValue(context):
                q = np.asarray(self._q.Eval(context), float)
                why = self.check(q, x[11:18], t - x[7])
                if why:
                    x[8] = RobotFault.UNSAFE_COMMAND  # hold the last published command
                    detail = f"refused on {self._channel}: {why}"
                else:
                    if np.any(q != x[11:18]):
                        x[7], x[11:18] = t, q  # the controller's command changed
                    stamp = max(x[10], self._latest_stamp(context))
                    x[:7] = self.robot_step(q, x[:7], stamp - x[10])  # as far as the robot's clock allows
                    x[10] = stamp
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
            self._send(x[:7], float(x[10]))  # the stamp this command was judged on (class doc)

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
    than `timeout` [s] goes on with no depth, so no cloud comes of it. The
    age is on the robot's clock where the camera's monitor stamps its
    frames on it (its `robot_clock`, the arms' status monitor: the
    controller's time follows that clock), else on the wall clock since the last
    message. On a robot the two agree; behind a simulated robot slower
    than real time a camera period is several of the wall's (Drake's own
    driver with its renderer at a real-time factor of 0.1-0.2 on a loaded
    2-core machine: 0.2-0.3 s a frame), and on the wall clock every frame
    was stale: a CI rehearsal stopped `no_observation` after 12 blind
    iterations. A camera that stops while the robot's clock runs goes
    stale as before; a robot clock that stands is its own fault
    (`clock_stall_s`).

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

    def age(self) -> float:
        """The newest frame's age [s] (class doc), after taking what has arrived."""
        wall = self._clock.age()
        robot, stamp = getattr(self._clock, "robot_clock", None), getattr(self._clock, "arrived_robot_utime", None)
        if robot is None or stamp is None or robot.utime is None:
            return wall
        return 1e-6 * (robot.utime - stamp)

    def fresh(self) -> bool:
        return self.age() <= self._timeout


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
    gates = [_AddArm(builder, scenario, buses, side, [lim[7 * i:7 * i + 7] for lim in limits])
             for i, side in enumerate(SIDES)]
    faults = [g.GetOutputPort("fault") for g in gates]
    camera_fault = _AddCamera(builder, scenario, buses, gates[0].status_clock)
    if camera_fault is not None:
        faults.append(camera_fault)
    worst = builder.AddSystem(WorstFault(len(faults)))
    worst.set_name("robot_fault")
    for i, port in enumerate(faults):
        builder.Connect(port, worst.get_input_port(i))
    builder.ExportOutput(worst.get_output_port(), "robot.fault")
    diagram = builder.Build()
    diagram.set_name("station")
    return diagram


def _AddArm(builder: DiagramBuilder, scenario: Scenario, buses: LcmBusSet, side: str, limits) -> "IiwaCommandGate":
    """One arm: its status checked (StatusMonitor) and exported as the
    station's outputs (IiwaStatusInput), its commands through an
    IiwaCommandGate; returns the gate."""
    h = scenario.hardware
    cmd_ch, status_ch = h.channels(side)
    bus = arm_bus(scenario, side)
    lo, hi, vmax = limits
    monitor = monitor_for(buses, bus, status_ch, lo, hi, vmax, h.clock_stall_timeout_s, arm=ARM[side])
    status = builder.AddSystem(IiwaStatusInput(monitor))
    status.set_name(f"{ARM[side]}_status")
    for signal in ARM_SIGNALS:
        builder.ExportOutput(status.GetOutputPort(signal), f"{ARM[side]}.{signal}")
    gate = builder.AddSystem(IiwaCommandGate(buses[bus], cmd_ch, monitor, lo, hi, vmax,
                                             h.status_timeout_s, scenario.controller.diffik_period))
    gate.set_name(f"{ARM[side]}_command_gate")
    builder.ExportInput(gate.GetInputPort("position"), f"{ARM[side]}.position")
    builder.ExportOutput(gate.GetOutputPort("position_published"), f"{ARM[side]}.position_published")
    builder.Connect(status.GetOutputPort("position_measured"), gate.GetInputPort("position_measured"))
    builder.Connect(status.GetOutputPort("time_measured"), gate.GetInputPort("time_measured"))
    return gate


def _AddCamera(builder: DiagramBuilder, scenario: Scenario, buses: LcmBusSet, robot_clock: "StatusMonitor"):
    """The camera's frames (Drake's lcmt_image_array over LCM, each checked
    where it is decoded: `shaping.hardware.frames`, or a RealSense on this
    PC) through a FrameGate that judges their age on the robot's clock
    (`robot_clock`, over LCM), exported as the station's; returns the port
    of the camera's fault (LCM), else None."""
    cam, h = scenario.camera, scenario.hardware
    fault = None
    if cam.source in ("auto", "lcm"):
        key = ("frames", cam.lcm_bus, cam.lcm_channel, cam.depth_16u_rounding)
        if key not in buses.listeners:
            buses.listeners[key] = FrameMonitor(buses[cam.lcm_bus], cam.lcm_channel, cam.width, cam.height,
                                                DEPTH_16U_ROUNDING[cam.depth_16u_rounding])
        buses.listeners[key].robot_clock = robot_clock
        frames = builder.AddSystem(CameraInput(buses.listeners[key]))
        frames.set_name("camera_frames")
        rgb_port, depth_port, fault = (frames.GetOutputPort(p) for p in ("rgb_image", "depth_image", "fault"))
        clock = frames.clock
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
    return fault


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

    def __init__(self, lcm, first: FirstMeasurements, scenario: Scenario, robot_clock: "StatusMonitor"):
        self.lcm, self.first, self.scenario = lcm, first, scenario
        self.robot_clock = robot_clock  # the left arm's status time: the controller's clock

    @staticmethod
    def connect(scenario: Scenario, lcm=None) -> "HardwareLink":
        """Waits for both arms' status and a camera frame (module doc). `lcm`
        as MakeLcmStation's."""
        lcm = lcm if isinstance(lcm, LcmBusSet) else LcmBusSet(scenario, lcm)
        probe = MakeLcmStation(scenario, lcm=lcm)
        robot_clock = command_gates(probe)[0].status_clock  # the left arm's StatusMonitor (shared with the run's)
        timeout = scenario.hardware.connect_timeout_s
        deadline = time.monotonic() + timeout
        clocks = arrival_clocks(probe)

        def faults() -> list[str]:
            return [g.status_clock.detail for g in command_gates(probe) if g.status_clock.fault != RobotFault.NONE]

        while time.monotonic() < deadline and not all(c.count for c in clocks.values()) and not faults():
            lcm.pump(10)
            for c in clocks.values():
                if hasattr(c, "poll"):  # a camera read directly, not over LCM
                    c.poll()
        if faults():  # e.g. an arm that starts past its joint limits: nothing moves
            raise HardwareError("; ".join(faults()))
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
            # the newest frame as it arrived, not through the station's FrameGate: the gate blanks a frame
            # older than camera_timeout_s (0.2 s), and building this probe's context on a loaded machine took
            # longer than that once, so the first frame came out empty and the run was refused before moving
            # ("no object between the grippers"); before anything moves, the newest frame is the arms' pose
            frames = probe.GetSubsystemByName("camera_frames")
            fctx = frames.GetMyContextFromRoot(ctx)
            rgb = np.array(frames.GetOutputPort("rgb_image").Eval(fctx).data, copy=True)[:, :, :3]
            depth = np.array(frames.GetOutputPort("depth_image").Eval(fctx).data, copy=True)[:, :, 0]
        c = scenario.camera
        if rgb.shape[:2] != (c.height, c.width) or depth.shape != (c.height, c.width):
            raise HardwareError(f"the camera sends {rgb.shape[1]}x{rgb.shape[0]} colour and "
                                f"{depth.shape[1] if depth.ndim == 2 else '?'}x{depth.shape[0]} depth; the scenario "
                                f"says camera {c.width}x{c.height}")
        return HardwareLink(lcm, FirstMeasurements(np.asarray(q, float), rgb, depth, info), scenario, robot_clock)

    def advance(self, simulator, t_final: float) -> None:
        """Runs the controller's simulator on the robot's clock (StatusMonitor)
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
            if clock.utime is None or clock.age() > timeout or clock.fault != RobotFault.NONE:
                target = ctx.get_time() + (now - wall)  # silent or faulted: wall-clock time, so the gates judge it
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
        if station.HasSubsystemNamed("camera_frames"):
            words.append(station.GetSubsystemByName("camera_frames").clock.detail)
        return "; ".join(w for w in words if w)

    @staticmethod
    def hold(station: Diagram, station_context) -> None:
        """The arms hold (Ctrl-C, the end of a run): each gate publishes its
        last command again."""
        for gate in command_gates(station):
            gate.hold(station.GetSubsystemContext(gate, station_context))
