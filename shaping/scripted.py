"""Running a scripted motion (a scenario's `scripted_motion` keyframes, no
target): the station driven open-loop through the keyframes, logged,
scored on ground truth in simulation and reported. ``run_diagram.py``
runs this when a scenario has no target, and the shaping loop
(`shaping.closed_loop`) when it has one.
"""

from __future__ import annotations

import sys

import time
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import Demultiplexer, LogVectorOutput, TrajectorySource

from shaping.cell.config import Scenario
from shaping.cell.images import rgb_array, save_png
from shaping.cell.grasp import GraspPlan, plan_grasp
from shaping.cell.model import MakeCellModel
from shaping.cell.poses import SIDES
from shaping.scripted_motion import make_joint_trajectory
from shaping.sim.scoring import SimScoring
from shaping.station import MakeStation
from shaping.viewer import advance_recorded


def AddDrivenStation(builder: DiagramBuilder, station, trajectory):
    """The station, its arms commanded along a joint trajectory (14:
    left then right); returns the station as added."""
    st = builder.AddSystem(station)
    source = builder.AddSystem(TrajectorySource(trajectory))
    demux = builder.AddSystem(Demultiplexer([7, 7]))
    builder.Connect(source.get_output_port(), demux.get_input_port())
    for i, side in enumerate(SIDES):
        builder.Connect(demux.get_output_port(i), st.GetInputPort(f"iiwa_{side}.position"))
    return st


def build_scripted_diagram(scenario: Scenario, meshcat: Meshcat | None = None, log_period: float = 0.05,
                           grasp_plan: GraspPlan | None = None):
    """Station + joint-trajectory source + loggers, as one diagram; returns
    (diagram, cell, station, logs, trajectory). The grasp (`grasp_plan`,
    default planned here) is handed to the station and the cell model."""
    grasp = grasp_plan or plan_grasp(scenario)
    cell = MakeCellModel(scenario, grasp_plan=grasp)
    traj = make_joint_trajectory(
        cell.arms_plant, cell.grasp, cell.q_grasp, scenario.scripted_motion,
        joint_margin=np.radians(scenario.station.ik_joint_margin_deg),
    )
    builder = DiagramBuilder()
    st = AddDrivenStation(builder, MakeStation(scenario, meshcat, hardware=False, grasp_plan=grasp), traj)
    logs = {}
    for side in SIDES:
        logs[f"cmd_{side}"] = LogVectorOutput(st.GetOutputPort(f"iiwa_{side}.position_commanded"), builder, log_period)
        logs[f"meas_{side}"] = LogVectorOutput(st.GetOutputPort(f"iiwa_{side}.position_measured"), builder, log_period)
    logs["truth"] = LogVectorOutput(st.GetOutputPort("object.sim_ground_truth_positions"), builder, log_period)
    diagram = builder.Build()
    return diagram, cell, st, logs, traj


def run_scripted(
    scenario: Scenario,
    scenario_name: str = "",
    meshcat: Meshcat | None = None,
    duration: float | None = None,
    camera_png: Path | None = None,
    realtime_rate: float = 0.0,
) -> dict:
    """Simulates the scripted motion; returns the report (a JSON-able dict)."""
    t_build = time.perf_counter()
    grasp = plan_grasp(scenario)  # once: the station, the cell model and the scoring take it
    diagram, cell, st, logs, traj = build_scripted_diagram(scenario, meshcat, grasp_plan=grasp)
    scoring = SimScoring(scenario, grasp_plan=grasp)
    build_s = time.perf_counter() - t_build
    duration = scenario.simulation_duration if duration is None else duration
    if not duration > 0:
        raise ValueError(f"duration must be positive, got {duration}")
    simulator = Simulator(diagram)
    simulator.set_target_realtime_rate(realtime_rate)
    context = simulator.get_mutable_context()
    simulator.Initialize()
    wall = advance_recorded(simulator, meshcat, duration)

    st_ctx = st.GetMyContextFromRoot(context)
    report = {
        "scenario": scenario_name,
        "object": scenario.object.kind,
        "plant_nodes": scoring.plant_mesh.num_nodes,
        "model_nodes": cell.model_mesh.num_nodes,
        "sim_time_s": float(context.get_time()),
        "wall_time_s": wall,
        "build_time_s": build_s,
        "realtime_factor": float(context.get_time() / wall) if wall > 0 else None,
    }
    log_ctx = {k: v.FindLog(context) for k, v in logs.items()}
    lag = {}
    for side in SIDES:
        cmd, meas = log_ctx[f"cmd_{side}"].data(), log_ctx[f"meas_{side}"].data()
        n = min(cmd.shape[1], meas.shape[1])
        lag[side] = float(np.abs(cmd[:, :n] - meas[:, :n]).max()) if n else 0.0
    report["arm_tracking_error_max_rad"] = lag
    truth = log_ctx["truth"].data()
    meas = np.vstack([log_ctx["meas_left"].data(), log_ctx["meas_right"].data()])
    n = min(truth.shape[1], meas.shape[1])
    report["grasp_tracking_error_max_m"] = max(
        (scoring.grasp_tracking_error(meas[:, i], truth[:, i]) for i in range(0, n, max(1, n // 40))),
        default=0.0,
    )
    final = st.GetOutputPort("object.sim_ground_truth_positions").Eval(st_ctx).reshape(-1, 3)
    report["object_max_displacement_m"] = float(np.linalg.norm(final - scoring.plant_mesh.nodes, axis=1).max())
    if camera_png is not None:  # a picture that cannot be written does not cost the report
        rgb = rgb_array(st.GetOutputPort(f"{scenario.camera.name}.rgb_image").Eval(st_ctx))
        try:
            save_png(camera_png, rgb)
            report["camera_png"] = str(camera_png)
        except OSError as e:
            print(f"error: the camera frame could not be written to {camera_png}: {e.strerror or e}",
                  file=sys.stderr)
    return report
