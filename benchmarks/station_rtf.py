#!/usr/bin/env python3
"""Station speed: real-time factor (sim seconds per wall second) of the
simulated cell for the sponge at plant meshes of about 100, 374 and 579
nodes, playing the default bend-and-twist motion (camera not rendered; the
camera is measured separately, per frame).

    python benchmarks/station_rtf.py [--duration 3] [--nodes 100 374 579]

Prints a table and writes benchmarks/results/station_rtf.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from provenance import provenance

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--nodes", type=int, nargs="+", default=[100, 374, 579])
    args = ap.parse_args()

    from pydrake.systems.analysis import Simulator

    from shaping.cell.loading import load_scenario
    from shaping.scripted import build_scripted_diagram

    rows = []
    for n in args.nodes:
        scenario = load_scenario(ROOT / "diagrams" / "station.yaml", "sponge_bend_twist",
                                 f"{{plant_mesh: {{target_nodes: {n}}}}}")
        t0 = time.perf_counter()
        diagram, _, st, _, _ = build_scripted_diagram(scenario)
        from shaping.sim.scoring import SimScoring

        plant_mesh = SimScoring(scenario).plant_mesh
        build = time.perf_counter() - t0
        sim = Simulator(diagram)
        sim.Initialize()
        t0 = time.perf_counter()
        sim.AdvanceTo(args.duration)
        wall = time.perf_counter() - t0
        ctx = st.GetMyContextFromRoot(sim.get_context())
        port = st.GetOutputPort("camera.rgb_image")
        port.Eval(ctx)  # first render sets VTK up
        frames = []
        for _ in range(5):
            sim.AdvanceTo(sim.get_context().get_time() + scenario.station.plant.time_step)
            t1 = time.perf_counter()
            port.Eval(ctx)
            frames.append(time.perf_counter() - t1)
        steps = args.duration / scenario.station.plant.time_step
        rows.append({
            "target_nodes": n, "plant_nodes": plant_mesh.num_nodes,
            "plant_tets": plant_mesh.num_tets, "sim_s": args.duration, "wall_s": wall,
            "realtime_factor": args.duration / wall, "ms_per_step": 1e3 * wall / steps,
            "time_step_s": scenario.station.plant.time_step, "build_s": build,
            "camera_frame_ms_median": 1e3 * float(np.median(frames)),
        })
    print(f"{'nodes':>6} {'tets':>6} {'RTF':>7} {'ms/step':>8} {'render ms':>9} {'build s':>8}")
    for r in rows:
        print(f"{r['plant_nodes']:6d} {r['plant_tets']:6d} {r['realtime_factor']:7.2f} {r['ms_per_step']:8.1f} "
              f"{r['camera_frame_ms_median']:9.1f} {r['build_s']:8.2f}")
    out = ROOT / "benchmarks" / "results" / "station_rtf.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "station_rtf", **provenance(),
                               "date": time.strftime("%Y-%m-%d"), "rows": rows}, indent=2) + "\n")
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
