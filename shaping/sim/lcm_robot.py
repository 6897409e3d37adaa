"""The simulated cell behind LCM, as if it were the robot: for tests and
rehearsals of hardware mode, with no robot on the desk (the command is
`python -m shaping.sim_server`, which builds this diagram and runs it).

It runs the simulated station (`MakeSimulatedStation`) in real
time and speaks what the real cell speaks: each arm takes
`lcmt_iiwa_command` on its command channel (Drake's `IiwaCommandReceiver`:
the arm holds where it is until the first command) and publishes
`lcmt_iiwa_status` at 200 Hz; the camera's colour and depth go out at 30
Hz of sim time as one `lcmt_image_array` (`ImageToLcmImageArrayT`,
zlib-compressed, depth in millimetres as a RealSense driver sends it).

The status goes out at 200 Hz of *wall* time, from a process of its own
(`shaping.sim.status_publisher`), with the simulated arm's latest state
(`StatusRelay` writes it there): rendering a 640x480 frame and compressing
it costs ~60 ms here, so the simulated cell runs at about 0.4 of real time,
and a status paced by the simulation would stall for that long at every
frame, where a real robot's FRI loop never does (the controller would
stop, rightly, with robot_status_timeout). A thread beside the physics was
not enough: it needs the interpreter the physics holds, and on a loaded
2-core machine it was starved past 50 ms.
Channels are the scenario's `hardware` keys, on the buses its
`model_drivers` and `camera.lcm_bus` name (`lcm_buses`; `--lcm_url` puts
them all on one URL).

`TruthReport` (tests only: a real cell has no ground truth) writes, every
0.2 s and on exit, the simulated object's true error against a target
shape m* that the caller gives (the sim side computes no model shapes) as
JSON.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import drake
import numpy as np
from pydrake.manipulation import IiwaCommandReceiver, IiwaControlMode, kIiwaLcmStatusPeriod
from pydrake.systems.framework import DiagramBuilder, LeafSystem, TriggerType
from pydrake.systems.lcm import LcmInterfaceSystem, LcmPublisherSystem, LcmSubscriberSystem
from pydrake.systems.sensors import ImageToLcmImageArrayT, PixelType

from shaping.cell.buses import LcmBusSet, arm_bus
from shaping.cell.config import Scenario
from shaping.cell.grasp import ARM
from shaping.cell.poses import SIDES
from shaping.sim.camera import DepthInMillimetres
from shaping.sim.status_publisher import StatusPublisher
from shaping.sim.station import MakeSimulatedStation

CAMERA_PERIOD = 1.0 / 30.0


class StatusRelay(LeafSystem):
    """One arm's `lcmt_iiwa_status`, encoded every `period` of sim time from
    the station's signals into its slot of a `StatusPublisher`, whose own
    process publishes it every `period` of wall time (module doc).

    .. pydrake_system::

        name: StatusRelay
        input_ports:
        - position_commanded
        - position_measured
        - velocity_estimated
        - torque_measured
        - torque_external
    """

    SIGNALS = ("position_commanded", "position_measured", "velocity_estimated", "torque_measured", "torque_external")

    def __init__(self, publisher: StatusPublisher, slot: int, period: float = kIiwaLcmStatusPeriod):
        super().__init__()
        self._publisher, self._slot, self._period = publisher, slot, period
        self._ports = {n: self.DeclareVectorInputPort(n, 7) for n in self.SIGNALS}
        self.DeclarePeriodicPublishEvent(period, 0.0, self._encode)
        self.DeclareInitializationPublishEvent(self._encode)
        self._silent = False

    @property
    def publisher(self) -> StatusPublisher:
        return self._publisher

    def _encode(self, context):
        if self._silent:
            return
        v = {n: [float(x) for x in p.Eval(context)] for n, p in self._ports.items()}
        msg = drake.lcmt_iiwa_status()
        msg.utime = int(round(context.get_time() * 1e6))
        msg.num_joints = 7
        msg.joint_position_measured = v["position_measured"]
        msg.joint_velocity_estimated = v["velocity_estimated"]
        msg.joint_position_commanded = v["position_commanded"]
        msg.joint_position_ipo = v["position_commanded"]
        msg.joint_torque_measured = v["torque_measured"]
        msg.joint_torque_commanded = v["torque_measured"]  # position mode: the driver's own
        msg.joint_torque_external = v["torque_external"]
        self._publisher.write(self._slot, msg.encode())

    def stop(self):
        """The arm goes silent: nothing more is published on its channel."""
        self._silent = True
        self._publisher.silence(self._slot)


class TruthReport(LeafSystem):
    """Tests only: writes the simulated object's true error against m* to a
    JSON file every `period` of sim time (atomically).

    .. pydrake_system::

        name: TruthReport
        input_ports:
        - sim_ground_truth_positions
    """

    def __init__(self, path: Path, scoring, m_star: np.ndarray, num_plant_vertices: int, period: float = 0.2):
        super().__init__()
        self._path, self._scoring, self._m_star = Path(path), scoring, m_star
        self._in = self.DeclareVectorInputPort("sim_ground_truth_positions", 3 * num_plant_vertices)
        self.DeclarePeriodicPublishEvent(period, 0.0, self.write)
        self.DeclareForcedPublishEvent(self.write)
        self._history: list = []  # (sim time, true e): a test's record, not the controller's

    def write(self, context):
        e, rms = self._scoring.true_error(self._in.Eval(context), self._m_star)
        self._history.append([context.get_time(), e])
        self._path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self._path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"time_s": context.get_time(), "true_error_m": e, "true_rms_m": rms,
                                   "history": self._history}) + "\n")
        os.replace(tmp, self._path)


def server_buses(scenario: Scenario, lcm=None):
    """The LCM buses the simulated cell serves: the arms' and the camera's
    (the server always publishes frames), one DrakeLcm each, or `lcm` for all."""
    if isinstance(lcm, LcmBusSet):
        return lcm
    return LcmBusSet(dataclasses.replace(scenario, camera=dataclasses.replace(scenario.camera, source="lcm")), lcm)


def build_sim_server(scenario: Scenario, lcm, truth_report: Path | None = None, m_star: np.ndarray | None = None):
    """The simulated station wired to LCM (module doc); returns (diagram,
    TruthReport or None). `lcm`: a `shaping.cell.buses.LcmBusSet` or one
    DrakeLcm for every bus. `truth_report` needs `m_star`, the target shape
    (n, 3) to score the object against. The subsystems a caller drives
    are found by name: `camera_publisher`, `iiwa_{left,right}_status_relay`."""
    h = scenario.hardware
    buses = server_buses(scenario, lcm)
    publisher = StatusPublisher([(buses[arm_bus(scenario, side)].get_lcm_url(), h.channels(side)[1])
                                 for side in SIDES], kIiwaLcmStatusPeriod)
    builder = DiagramBuilder()
    station = builder.AddSystem(MakeSimulatedStation(scenario))
    for i, bus_lcm in enumerate(buses.unique()):
        builder.AddSystem(LcmInterfaceSystem(bus_lcm)).set_name("lcm" if i == 0 else f"lcm_{i}")
    for side in SIDES:
        cmd_ch, status_ch = h.channels(side)
        lcm = buses[arm_bus(scenario, side)]
        sub = builder.AddSystem(LcmSubscriberSystem.Make(cmd_ch, drake.lcmt_iiwa_command, lcm,
                                                         use_cpp_serializer=True))
        rec = builder.AddSystem(IiwaCommandReceiver(7, IiwaControlMode.kPositionOnly))
        builder.Connect(sub.get_output_port(), rec.GetInputPort("lcmt_iiwa_command"))
        builder.Connect(station.GetOutputPort(f"{ARM[side]}.position_measured"), rec.GetInputPort("position_measured"))
        builder.Connect(rec.GetOutputPort("position"), station.GetInputPort(f"{ARM[side]}.position"))
        relay = builder.AddSystem(StatusRelay(publisher, SIDES.index(side)))
        relay.set_name(f"{ARM[side]}_status_relay")
        for signal_name in StatusRelay.SIGNALS:
            builder.Connect(station.GetOutputPort(f"{ARM[side]}.{signal_name}"), relay.GetInputPort(signal_name))
    cam = scenario.camera
    lcm = buses[cam.lcm_bus]
    # zlib-compressed, depth in mm (16U) as a RealSense driver sends it. (Drake 1.51's
    # LcmImageArrayToImages decodes an uncompressed image array wrongly: it copies
    # width x height bytes, a quarter of a 32F depth image, half of a 16U one.)
    images = builder.AddSystem(ImageToLcmImageArrayT(do_compress=True))
    color = images.DeclareImageInputPort[PixelType.kRgba8U]("color")
    depth = images.DeclareImageInputPort[PixelType.kDepth16U]("depth")
    to_mm = builder.AddSystem(DepthInMillimetres(cam.width, cam.height))
    builder.Connect(station.GetOutputPort(f"{cam.name}.rgb_image"), color)
    builder.Connect(station.GetOutputPort(f"{cam.name}.depth_image"), to_mm.get_input_port())
    builder.Connect(to_mm.get_output_port(), depth)
    # published by the main loop every CAMERA_PERIOD of sim time (main: frames can be made to stop)
    camera_pub = builder.AddSystem(LcmPublisherSystem.Make(cam.lcm_channel, drake.lcmt_image_array, lcm,
                                                           use_cpp_serializer=True,
                                                           publish_triggers={TriggerType.kForced}))
    camera_pub.set_name("camera_publisher")
    builder.Connect(images.get_output_port(), camera_pub.get_input_port())
    truth = None
    if truth_report is not None:
        from shaping.sim.scoring import SimScoring

        if m_star is None:
            raise ValueError("a truth report needs the target shape m_star to score against")
        scoring = SimScoring(scenario)
        truth = builder.AddSystem(TruthReport(truth_report, scoring, np.asarray(m_star, float),
                                              scoring.plant_mesh.num_nodes))
        builder.Connect(station.GetOutputPort("object.sim_ground_truth_positions"), truth.get_input_port())
    return builder.Build(), truth


def status_relays(diagram) -> list:
    """The arms' status relays of a `build_sim_server` diagram (stopped when
    the robot goes silent; their publisher is closed at the end)."""
    return [diagram.GetSubsystemByName(f"{ARM[side]}_status_relay") for side in SIDES]
