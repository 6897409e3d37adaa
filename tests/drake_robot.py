"""A robot process built from Drake's own drivers, for the controller to
shape against (issue 26): the cell's plant (the arms, grippers and table of
models/, the sponge a Drake deformable body held by fixed constraints),
its arms driven by Drake's `ApplyDriverConfigs` (one `IiwaDriver` per arm,
each on its own LCM bus, Drake's channel names IIWA_COMMAND / IIWA_STATUS),
its camera by `ApplyCameraConfig` (DRAKE_RGBD_CAMERA_IMAGES_<name>), paced
by Drake's simulator at real time. Nothing of the controller, and nothing
of our LCM station (no StatusRelay, no sim_server): what a user's Drake
hardware_sim gives.

    python tests/drake_robot.py OUT.json SECONDS

Runs until SIGINT/SIGTERM or SECONDS of sim time; records every command
the robot received (wall time, stamp, positions) and each status stamp it
sent, and at the end, after holding the last command for the simulated
runs' scoring hold, scores the object against the default task's m*
(ground truth, this process only). Writes OUT.json.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path

import drake
import numpy as np
from pydrake.common.schema import Transform
from pydrake.geometry import MakeRenderEngineVtk, RenderEngineVtkParams
from pydrake.lcm import DrakeLcm, DrakeLcmParams
from pydrake.manipulation import ApplyDriverConfigs, IiwaDriver
from pydrake.multibody.plant import AddMultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.lcm import ApplyLcmBusConfig
from pydrake.systems.sensors import ApplyCameraConfig

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shaping.cell.grasp import ARM, GRIPPER, load_arms, make_arms_plant, plan_grasp  # noqa: E402
from shaping.cell.poses import SIDES, camera_pose  # noqa: E402
from shaping.scenarios import scenario_path  # noqa: E402
from shaping.sim.station import (  # noqa: E402
    _AddGraspConstraints,
    _AddGroundTruth,
    _AddObject,
    camera_config,
)

URLS = {"left": "udpm://239.255.76.67:7667?ttl=0", "right": "udpm://239.255.76.67:7668?ttl=0"}
TASK = ("shaping.yaml", "sponge_bend_z")
# The controller's settings for this robot (run_diagram.py --hardware --scenario_text): Drake's channel
# names, one bus per arm, Drake's camera channel on the left arm's bus, its depth's millimetres truncated
# (ApplyCameraConfig publishes RgbdSensor's depth_image_16u, which ConvertDepth32FTo16U truncates)
HARDWARE_KEYS = ("left_command_channel: IIWA_COMMAND, left_status_channel: IIWA_STATUS, "
                 "right_command_channel: IIWA_COMMAND, right_status_channel: IIWA_STATUS")
OTHER_KEYS = ("lcm_buses: {left: {lcm_url: '%s'}, right: {lcm_url: '%s'}}, "
              "model_drivers: {iiwa_left: {lcm_bus: left}, iiwa_right: {lcm_bus: right}}, "
              "camera: {lcm_bus: left, lcm_channel: DRAKE_RGBD_CAMERA_IMAGES_%%s, depth_16u_rounding: down}"
              % (URLS["left"], URLS["right"]))


def build(scenario):
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(scenario.station.plant, builder)
    models = load_arms(plant, scenario.station.directives_file)
    arms_plant = make_arms_plant(scenario.station.directives_file)
    plan = plan_grasp(scenario, arms_plant)
    body_id, plant_mesh_W, _ = _AddObject(plant, scenario, plan, None)
    _AddGraspConstraints(plant, arms_plant, body_id, plan, plant_mesh_W)
    # no joint servos of ours (shaping.sim.station's stiffness): Drake's driver alone holds the arms, through its
    # inverse dynamics controller (its PD gains on the mass matrix)
    plant.Finalize()
    for i, side in enumerate(SIDES):
        plant.SetDefaultPositions(plant.GetModelInstanceByName(ARM[side]), plan.q_grasp[7 * i:7 * i + 7])
    buses = ApplyLcmBusConfig({side: DrakeLcmParams(lcm_url=URLS[side]) for side in SIDES}, builder)
    drivers = {ARM[side]: IiwaDriver(control_mode="position_only", lcm_bus=side, hand_model_name=GRIPPER[side])
               for side in SIDES}
    ApplyDriverConfigs(driver_configs=drivers, sim_plant=plant, models_from_directives=models, lcm_buses=buses,
                       builder=builder)
    scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    cam = camera_config(scenario)
    cam.X_PB = Transform(camera_pose(scenario.camera))
    cam.fps, cam.rgb, cam.depth, cam.lcm_bus = 10.0, True, True, "left"
    ApplyCameraConfig(config=cam, builder=builder, lcm_buses=buses, plant=plant, scene_graph=scene_graph)
    gt = _AddGroundTruth(builder, plant, body_id, plant_mesh_W.num_nodes)
    return builder.Build(), gt


class Recorder:
    """Every command the robot received and every status stamp it sent, per arm."""

    def __init__(self):
        self.commands = {side: [] for side in SIDES}
        self.status_utimes = {side: [] for side in SIDES}
        self._lcms = {side: DrakeLcm(URLS[side]) for side in SIDES}
        for side, lcm in self._lcms.items():
            lcm.Subscribe("IIWA_COMMAND", lambda data, s=side: self._command(s, data))
            lcm.Subscribe("IIWA_STATUS", lambda data, s=side: self.status_utimes[s].append(
                drake.lcmt_iiwa_status.decode(data).utime))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _command(self, side, data):
        msg = drake.lcmt_iiwa_command.decode(data)
        self.commands[side].append((time.monotonic(), msg.utime, list(msg.joint_position)))

    def _run(self):
        while not self._stop.is_set():
            for lcm in self._lcms.values():
                lcm.HandleSubscriptions(2)

    def stop(self):
        self._stop.set()
        self._thread.join()


def main(out: str, seconds: float) -> int:
    from shaping.cell.loading import load_scenario
    from shaping.sim.scoring import HOLD_SAMPLE_S, SCORING_HOLD_S, SimScoring
    from shaping.sim_server import _target_shape

    scenario = load_scenario(scenario_path(TASK[0]), TASK[1])
    diagram, gt = build(scenario)
    m_star = _target_shape(scenario)
    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(True))
    recorder = Recorder()
    simulator = Simulator(diagram)
    simulator.set_target_realtime_rate(1.0)
    simulator.Initialize()
    print("drake_robot: serving", flush=True)
    t0 = time.perf_counter()
    root = simulator.get_context()
    gt_context = gt.GetMyContextFromRoot(root)
    scoring = SimScoring(scenario)

    def true_error() -> float:
        return scoring.true_error(gt.get_output_port(0).Eval(gt_context), m_star)[0]

    while not stop and root.get_time() < seconds:
        simulator.AdvanceTo(root.get_time() + 0.05)
    # The score waits for the object, as the simulated runs' (SCORING_HOLD_S after the servo stops) and the
    # LCM server's do: Drake's driver holds the last command received, and the sponge settles from the last
    # step. Scored at once, the truth was the last step's transient (CI once: 0.052 where the controller had
    # claimed 0.05, in a run that ended 5 s of sim time after it began)
    t_stop, at_stop = root.get_time(), true_error()
    trail = [(0.0, at_stop)]
    simulator.set_target_realtime_rate(0.0)  # the controller has gone: the hold need not keep the wall clock
    for k in range(1, int(round(SCORING_HOLD_S / HOLD_SAMPLE_S)) + 1):
        simulator.AdvanceTo(t_stop + min(k * HOLD_SAMPLE_S, SCORING_HOLD_S))
        trail.append((root.get_time() - t_stop, true_error()))
    recorder.stop()
    Path(out).write_text(json.dumps({
        "sim_time_s": t_stop, "realtime_factor": t_stop / (time.perf_counter() - t0),
        "true_error_m": trail[-1][1], "true_error_at_stop_m": at_stop, "scoring_hold_s": trail[-1][0],
        "hold_trail": trail, "commands": recorder.commands, "status_utimes": recorder.status_utimes}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], float(sys.argv[2]) if len(sys.argv) > 2 else 120.0))
