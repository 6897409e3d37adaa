"""The simulated cell behind LCM, as if it were the robot: for tests and
rehearsals of hardware mode, with no robot on the desk.

    python -m shaping.sim_server --scenario_file F --scenario_name N \\
        [--scenario_text T] [--lcm_url U] [--truth_report PATH] [--duration S]

It runs the simulated station (`MakeStation(..., hardware=False)`) in real
time and speaks what the real cell speaks: each arm takes
`lcmt_iiwa_command` on its command channel (Drake's `IiwaCommandReceiver`:
the arm holds where it is until the first command) and publishes
`lcmt_iiwa_status` at 200 Hz; the camera's colour and depth go out at 30
Hz of sim time as one `lcmt_image_array` (`ImageToLcmImageArrayT`,
zlib-compressed, depth in millimetres as a RealSense driver sends it).

The status goes out at 200 Hz of *wall* time, from a thread, with the
simulated arm's latest state (`StatusRelay`): rendering a 640x480 frame
and compressing it costs ~60 ms here, so the simulated cell runs at about
0.4 of real time, and a status paced by the simulation would stall for
that long at every frame, where a real robot's FRI loop never does (the
controller would stop, rightly, with robot_status_timeout).
Channels are the scenario's `hardware` keys, on the buses its
`model_drivers` and `camera.lcm_bus` name (`lcm_buses`; `--lcm_url` puts
them all on one URL).

`--truth_report` (tests only: a real cell has no ground truth) writes,
every 0.2 s and on exit, the simulated object's true error against the
scenario's target shape m* (the controller's FEM prediction at the target
poses of the scenario's grasp) as JSON. SIGINT / SIGTERM end it cleanly.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import drake
import numpy as np
from pydrake.manipulation import IiwaCommandReceiver, IiwaControlMode, kIiwaLcmStatusPeriod
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem, TriggerType
from pydrake.systems.lcm import LcmInterfaceSystem, LcmPublisherSystem, LcmSubscriberSystem
from pydrake.systems.sensors import ImageToLcmImageArrayT, PixelType

from shaping.config import Scenario
from shaping.grasp import ARM
from shaping.poses import SIDES
from shaping.sim_camera import DepthInMillimetres
from shaping.station import MakeStation

CAMERA_PERIOD = 1.0 / 30.0


class StatusRelay(LeafSystem):
    """One arm's `lcmt_iiwa_status`, encoded every `period` of sim time from
    the station's signals and published by a thread every `period` of
    wall time (module doc).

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

    def __init__(self, lcm, channel: str, period: float = kIiwaLcmStatusPeriod):
        super().__init__()
        self._lcm, self._channel, self._period = lcm, channel, period
        self._ports = {n: self.DeclareVectorInputPort(n, 7) for n in self.SIGNALS}
        self.DeclarePeriodicPublishEvent(period, 0.0, self._encode)
        self.DeclareInitializationPublishEvent(self._encode)
        self._latest: bytes | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"status:{channel}")

    def _encode(self, context):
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
        with self._lock:
            self._latest = msg.encode()
        if not self._thread.is_alive() and not self._stop.is_set():
            self._thread.start()

    def _run(self):
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                data = self._latest
            if data is not None:
                self._lcm.Publish(self._channel, data)
            next_t += self._period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def stop(self):
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()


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


def _target_shape(scenario: Scenario):
    """The scenario's m*: the controller's model predicted at the target
    poses of the planned grasp (what an in-process run scores against)."""
    from shaping.cell_model import MakeCellModel
    from shaping.estimator import FemShapeEstimator
    from shaping.grasp import displaced_pose

    cell = MakeCellModel(scenario)
    est = FemShapeEstimator(cell.model_mesh, cell.grasp, scenario.estimator_material, gravity=scenario.estimator.gravity)
    X = {s: displaced_pose(cell.grasp.X_WG[s], getattr(scenario.target, s)) for s in SIDES}
    return est.predict(X)[0]


def server_buses(scenario: Scenario, lcm=None):
    """The LCM buses the simulated cell serves: the arms' and the camera's
    (the server always publishes frames), one DrakeLcm each, or `lcm` for all."""
    from shaping.hardware import LcmBusSet

    if isinstance(lcm, LcmBusSet):
        return lcm
    return LcmBusSet(dataclasses.replace(scenario, camera=dataclasses.replace(scenario.camera, source="lcm")), lcm)


def build_sim_server(scenario: Scenario, lcm, truth_report: Path | None = None):
    """The simulated station wired to LCM (module doc); returns the diagram.
    `lcm`: a `shaping.hardware.LcmBusSet` or one DrakeLcm for every bus."""
    from shaping.hardware import arm_bus

    h = scenario.hardware
    buses = server_buses(scenario, lcm)
    builder = DiagramBuilder()
    station = builder.AddSystem(MakeStation(scenario, hardware=False))
    for i, bus_lcm in enumerate(buses.unique()):
        builder.AddSystem(LcmInterfaceSystem(bus_lcm)).set_name("lcm" if i == 0 else f"lcm_{i}")
    relays = []
    for side in SIDES:
        cmd_ch, status_ch = h.channels(side)
        lcm = buses[arm_bus(scenario, side)]
        sub = builder.AddSystem(LcmSubscriberSystem.Make(cmd_ch, drake.lcmt_iiwa_command, lcm,
                                                         use_cpp_serializer=True))
        rec = builder.AddSystem(IiwaCommandReceiver(7, IiwaControlMode.kPositionOnly))
        builder.Connect(sub.get_output_port(), rec.GetInputPort("lcmt_iiwa_command"))
        builder.Connect(station.GetOutputPort(f"{ARM[side]}.position_measured"), rec.GetInputPort("position_measured"))
        builder.Connect(rec.GetOutputPort("position"), station.GetInputPort(f"{ARM[side]}.position"))
        relay = builder.AddSystem(StatusRelay(lcm, status_ch))
        relay.set_name(f"{ARM[side]}_status_relay")
        relays.append(relay)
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
        from shaping.sim_scoring import SimScoring

        if scenario.target is None:
            raise ValueError("--truth_report needs a scenario with a target")
        scoring = SimScoring(scenario)
        truth = builder.AddSystem(TruthReport(truth_report, scoring, _target_shape(scenario),
                                              scoring.plant_mesh.num_nodes))
        builder.Connect(station.GetOutputPort("object.sim_ground_truth_positions"), truth.get_input_port())
    diagram = builder.Build()
    diagram._relays, diagram._camera_pub = relays, camera_pub
    return diagram, truth


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario_file", required=True)
    ap.add_argument("--scenario_name", default=None)
    ap.add_argument("--scenario_text", default="{}")
    ap.add_argument("--lcm_url", default=None, help="the URL of every LCM bus (default: the scenario's lcm_buses)")
    ap.add_argument("--truth_report", default=None, help="tests only: the true error against the target, as JSON")
    ap.add_argument("--duration", type=float, default=float("inf"), help="sim seconds to run (default: until stopped)")
    ap.add_argument("--camera_stops_at", type=float, default=float("inf"),
                    help="tests only: no camera frame after this sim time [s] (a camera fault)")
    args = ap.parse_args(argv)

    from shaping import threads

    threads.configure()
    from shaping.config import ScenarioError, load_scenario

    try:
        scenario = load_scenario(args.scenario_file, args.scenario_name, args.scenario_text)
    except ScenarioError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.lcm_url is not None:
        scenario = scenario.with_lcm_url(args.lcm_url)
    lcm = server_buses(scenario)
    diagram, truth = build_sim_server(scenario, lcm, Path(args.truth_report) if args.truth_report else None)
    simulator = Simulator(diagram)
    simulator.set_target_realtime_rate(1.0)
    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(True))
    simulator.Initialize()
    print(f"sim_server: serving on {lcm.describe()}", flush=True)
    t0 = time.perf_counter()
    root = simulator.get_context()
    pub, pub_ctx = diagram._camera_pub, diagram._camera_pub.GetMyContextFromRoot(root)
    while not stop and root.get_time() < args.duration:
        if root.get_time() < args.camera_stops_at:
            pub.ForcedPublish(pub_ctx)
        simulator.AdvanceTo(min(root.get_time() + CAMERA_PERIOD, args.duration))
    for relay in diagram._relays:  # the robot goes silent
        relay.stop()
    if truth is not None:
        truth.write(truth.GetMyContextFromRoot(simulator.get_context()))
    t = simulator.get_context().get_time()
    print(f"sim_server: stopped at sim time {t:.2f} s (real-time factor {t / (time.perf_counter() - t0):.2f})",
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
