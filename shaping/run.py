"""Running a scenario: the station driven by the scenario's scripted motion,
logged, scored and reported. ``run_diagram.py`` is a thin CLI over this.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat, MeshcatParams
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import Demultiplexer, LogVectorOutput, TrajectorySource

from shaping.config import Scenario
from shaping.images import rgb_array, save_png
from shaping.cell_model import MakeCellModel
from shaping.grasp import SIDES
from shaping.scripted_motion import make_joint_trajectory
from shaping.sim_scoring import SimScoring
from shaping.station import MakeStation


def make_meshcat() -> Meshcat:
    """Meshcat bound to localhost only."""
    return Meshcat(MeshcatParams(host="localhost"))


def build_scripted_diagram(scenario: Scenario, meshcat: Meshcat | None = None, log_period: float = 0.05):
    """Station + joint-trajectory source + loggers, as one diagram; returns
    (diagram, cell, station, logs, trajectory)."""
    cell = MakeCellModel(scenario)
    traj = make_joint_trajectory(
        cell.arms_plant, cell.grasp, cell.q_grasp, scenario.scripted_motion,
        joint_margin=np.radians(scenario.station.ik_joint_margin_deg),
    )
    builder = DiagramBuilder()
    st = builder.AddSystem(MakeStation(scenario, meshcat))
    source = builder.AddSystem(TrajectorySource(traj))
    demux = builder.AddSystem(Demultiplexer([7, 7]))
    builder.Connect(source.get_output_port(), demux.get_input_port())
    logs = {}
    for i, side in enumerate(SIDES):
        builder.Connect(demux.get_output_port(i), st.GetInputPort(f"iiwa_{side}.position"))
        logs[f"cmd_{side}"] = LogVectorOutput(st.GetOutputPort(f"iiwa_{side}.position_commanded"), builder, log_period)
        logs[f"meas_{side}"] = LogVectorOutput(st.GetOutputPort(f"iiwa_{side}.position_measured"), builder, log_period)
    logs["truth"] = LogVectorOutput(st.GetOutputPort("object.sim_ground_truth_positions"), builder, log_period)
    diagram = builder.Build()
    return diagram, cell, st, logs, traj


def advance_recorded(simulator: Simulator, meshcat: Meshcat | None, t_final: float, advance=None) -> float:
    """Simulates to t_final (`advance(simulator, t_final)`, default
    AdvanceTo), recording to Meshcat when there is one (the replay stays in
    the page); returns the wall time [s]."""
    if meshcat is not None:
        meshcat.StartRecording(set_visualizations_while_recording=True)
    t0 = time.perf_counter()
    (advance or Simulator.AdvanceTo)(simulator, t_final)
    wall = time.perf_counter() - t0
    if meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
    return wall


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
    diagram, cell, st, logs, traj = build_scripted_diagram(scenario, meshcat)
    scoring = SimScoring(scenario)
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
    if camera_png is not None:
        rgb = rgb_array(st.GetOutputPort(f"{scenario.camera.name}.rgb_image").Eval(st_ctx))
        save_png(camera_png, rgb)
        report["camera_png"] = str(camera_png)
    return report


def strict_json(value):
    """The report with every non-finite float (a missing value: no cloud,
    no previous step) as None, so that it is strict JSON (null)."""
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return strict_json(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    return value


def write_report(path: Path, report: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(strict_json(report), indent=2, allow_nan=False) + "\n")
