"""`python -m shaping.sim_server`: the simulated cell behind LCM, as if it
were the robot, for rehearsals and tests of hardware mode.

    python -m shaping.sim_server --scenario_file F --scenario_name N \\
        [--scenario_text T] [--lcm_url U] [--truth_report PATH] [--duration S]

The diagram is `shaping.sim.lcm_robot`'s (its doc says what goes on the
wire). `--truth_report` (tests only: a real cell has no ground truth)
writes, every 0.2 s and on exit, the simulated object's true error against
the scenario's target shape m*, the controller's FEM prediction at the
target poses of the scenario's grasp (the same m* an in-process run scores
against; it is computed here, in the application, because the simulation
never imports the controller). SIGINT / SIGTERM end it cleanly.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

from shaping.cell.loading import add_scenario_arguments, scenario_from_arguments


def _target_shape(scenario):
    """The scenario's m*, as an in-process run plans it (a goal shape's
    target fit included)."""
    from shaping.cell.model import MakeCellModel
    from shaping.closed_loop import plan_and_window
    from shaping.controller.diagram import MakeEstimator

    cell = MakeCellModel(scenario)
    return plan_and_window(scenario, cell, MakeEstimator(scenario, cell))[0].m_star


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scenario_arguments(ap, hardware=False)
    ap.add_argument("--truth_report", default=None, help="tests only: the true error against the target, as JSON")
    ap.add_argument("--duration", type=float, default=float("inf"), help="sim seconds to run (default: until stopped)")
    ap.add_argument("--camera_stops_at", type=float, default=float("inf"),
                    help="tests only: no camera frame after this sim time [s] (a camera fault)")
    args = ap.parse_args(argv)

    from shaping.controller import threads

    threads.configure()
    from pydrake.systems.analysis import Simulator

    from shaping.cell.config import ScenarioError
    from shaping.sim.lcm_robot import CAMERA_PERIOD, build_sim_server, server_buses, status_relays

    try:
        scenario = scenario_from_arguments(args)
    except ScenarioError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.truth_report and scenario.target is None:
        print("error: --truth_report needs a scenario with a target", file=sys.stderr)
        return 2
    lcm = server_buses(scenario)
    truth_path = Path(args.truth_report) if args.truth_report else None
    diagram, truth = build_sim_server(scenario, lcm, truth_path, _target_shape(scenario) if truth_path else None)
    simulator = Simulator(diagram)
    simulator.set_target_realtime_rate(1.0)
    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(True))
    simulator.Initialize()
    print(f"sim_server: serving on {lcm.describe()}", flush=True)
    t0 = time.perf_counter()
    root = simulator.get_context()
    pub = diagram.GetSubsystemByName("camera_publisher")
    pub_ctx = pub.GetMyContextFromRoot(root)
    while not stop and root.get_time() < args.duration:
        if root.get_time() < args.camera_stops_at:
            pub.ForcedPublish(pub_ctx)
        simulator.AdvanceTo(min(root.get_time() + CAMERA_PERIOD, args.duration))
    relays = status_relays(diagram)
    for relay in relays:  # the robot goes silent
        relay.stop()
    relays[0].publisher.close()  # its status process stops, its board is removed
    if truth is not None:
        truth.write(truth.GetMyContextFromRoot(simulator.get_context()))
    t = simulator.get_context().get_time()
    print(f"sim_server: stopped at sim time {t:.2f} s (real-time factor {t / (time.perf_counter() - t0):.2f})",
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
