#!/usr/bin/env python3
"""The paper's Tables 2 and 3 on our simulated station (no camera,
`vision: {enabled: false}`: the servo reads the FEM estimate, as in the
paper's simulated experiments).

Table 2: success of the shaping loop for D (number of samples) in
{13, 15, 25, 40} on three targets in the spirit of Fig. 15 (1: translate
and bend; 2: twist and stretch; 3: bend, twist and translate together),
3 seeds each (the initial random samples differ), 200 iterations at most.
We print success per seed, the median sim and wall time per task, and the
final true error (plant ground truth against the target).

Table 3: cumulative explained variance CP(k) (eq. 26-27) for
k in {6, 8, 10, 12}, PCA of D = 17 random samples, 4 trials.

    python benchmarks/servo_tables.py [--table 2 3] [--seeds 3] [--samples 13 15 25 40]

Prints both tables and writes benchmarks/results/servo_tables.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from provenance import provenance

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

TARGETS = {
    1: "{left: {translation: [0.02, -0.01, 0.02], rpy_deg: [0, 0, 15]}, "
       "right: {translation: [0.02, 0.01, 0.02], rpy_deg: [0, 0, -15]}}",
    2: "{left: {translation: [0.0, 0.006, 0.0], rpy_deg: [0, 20, 0]}, "
       "right: {translation: [0.0, -0.006, 0.0], rpy_deg: [0, -20, 0]}}",
    3: "{left: {translation: [0.03, -0.01, 0.03], rpy_deg: [15, 15, 10]}, "
       "right: {translation: [-0.01, 0.01, 0.02], rpy_deg: [-15, -15, -10]}}",
}
PAPER_TABLE2 = {  # D -> target -> (average total time s, successes)
    13: {1: (50, "yes, yes, no"), 2: (64, "yes, yes, yes"), 3: (105, "yes, no, yes")},
    15: {1: (48, "yes, yes, yes"), 2: (64, "yes, yes, yes"), 3: (104, "yes, yes, yes")},
    25: {1: (81, "yes, yes, yes"), 2: (71, "yes, yes, yes"), 3: (119, "yes, yes, yes")},
    40: {1: (114, "yes, yes, yes"), 2: (89, "yes, yes, yes"), 3: (None, "no, no, no")},
}
PAPER_TABLE3 = {6: 0.9, 8: 0.97, 10: 0.98, 12: 0.99}  # averages over 4 trials


def table2(samples, seeds, max_iterations):
    from shaping.closed_loop import run_shaping
    from shaping.cell.loading import load_scenario

    rows = []
    for D in samples:
        for tid, target in TARGETS.items():
            runs = []
            for seed in range(seeds):
                sc = load_scenario(scenario_text=f"{{random_seed: {seed}, target: {target}, vision: {{enabled: false}}, "
                                                 f"controller: {{num_samples: {D}, max_iterations: {max_iterations}}}}}")
                t0 = time.perf_counter()
                r = run_shaping(sc, f"D{D}_target{tid}_seed{seed}")
                # camera off, a run never claims success: the table's success is the object's (ground truth)
                runs.append({"seed": seed, "success": r["success"], "true_success": r["true_success"],
                             "stop_reason": r["stop_reason"],
                             "iterations": r["iterations"], "sim_time_s": r["sim_time_s"],
                             "wall_time_s": time.perf_counter() - t0,
                             "iteration_ms_median": r["timing_ms"]["iteration"]["median"],
                             "final_estimated_error_m": r["final_estimated_error_m"],
                             "final_true_error_m": r["final_true_error_m"],
                             "final_true_rms_m": r["final_true_rms_m"]})
                print(f"  D={D:2d} target {tid} seed {seed}: {r['stop_reason']:15s} it={r['iterations']:3d} "
                      f"true={r['final_true_error_m']:.3f} m wall={runs[-1]['wall_time_s']:.1f} s", flush=True)
            rows.append({"D": D, "target": tid, "runs": runs})
    return rows


def table3(trials, D, ks):
    from shaping.cell.config import ControllerConfig
    from shaping.cell.loading import load_scenario
    from shaping.controller.estimator import FemShapeEstimator
    from shaping.cell.grasp import forward_kinematics
    from shaping.controller.servo import initial_window, pca
    from shaping.cell.model import MakeCellModel

    sc = load_scenario()
    st = MakeCellModel(sc)
    est = FemShapeEstimator(st.model_mesh, st.grasp, sc.estimator_material)
    X0 = forward_kinematics(st.arms_plant, st.arms_plant.CreateDefaultContext(), st.q_grasp)
    rows = []
    for trial in range(trials):
        window, _ = initial_window(est.predict, X0, ControllerConfig(num_samples=D), np.random.default_rng(100 + trial))
        cp = pca(window.M, max(ks)).cumulative()
        rows.append({"trial": trial + 1, "cp": {k: float(cp[k - 1]) for k in ks}})
    return rows, st.model_mesh.num_nodes


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--table", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--samples", type=int, nargs="+", default=[13, 15, 25, 40])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--max_iterations", type=int, default=200)
    ap.add_argument("--trials", type=int, default=4)
    args = ap.parse_args()
    out = {"benchmark": "servo_tables", "date": time.strftime("%Y-%m-%d"),
           **provenance(),
           "targets": TARGETS}
    if 2 in args.table:
        print("Table 2 runs:")
        rows = table2(args.samples, args.seeds, args.max_iterations)
        out["table2"] = rows
        out["paper_table2"] = {str(k): {str(t): v for t, v in d.items()} for k, d in PAPER_TABLE2.items()}
        print("\nTable 2: true success (ground truth e <= threshold; camera off, no run claims success) per seed, "
              "median sim / wall time per task, median ms per iteration, true error")
        print(f"{'D':>3} {'target':>6} {'true success':>16} {'sim s':>6} {'wall s':>7} {'ms/it':>6} {'true e m':>9} {'rms mm':>7} | "
              f"{'paper s':>7} {'paper success':>14}")
        for r in rows:
            ok = ", ".join("yes" if x["true_success"] else "no" for x in r["runs"])
            med = lambda key: float(np.median([x[key] for x in r["runs"] if x[key] is not None]))  # noqa: E731
            p = PAPER_TABLE2.get(r["D"], {}).get(r["target"], (None, "-"))
            print(f"{r['D']:3d} {r['target']:6d} {ok:>16} {med('sim_time_s'):6.1f} {med('wall_time_s'):7.1f} "
                  f"{med('iteration_ms_median'):6.0f} {med('final_true_error_m'):9.3f} {1e3 * med('final_true_rms_m'):7.1f} | "
                  f"{p[0] if p[0] else '-':>7} {p[1]:>14}")
    if 3 in args.table:
        ks = [6, 8, 10, 12]
        rows, n = table3(args.trials, 17, ks)
        out["table3"] = {"nodes": n, "D": 17, "rows": rows, "paper_average": PAPER_TABLE3}
        print(f"\nTable 3: cumulative explained variance CP(k), D = 17, {n}-node sponge")
        print(f"{'trial':>8} " + " ".join(f"{'k=' + str(k):>6}" for k in ks))
        for r in rows:
            print(f"{r['trial']:8d} " + " ".join(f"{r['cp'][k]:6.3f}" for k in ks))
        avg = {k: float(np.mean([r["cp"][k] for r in rows])) for k in ks}
        out["table3"]["average"] = avg
        print(f"{'average':>8} " + " ".join(f"{avg[k]:6.3f}" for k in ks))
        print(f"{'paper':>8} " + " ".join(f"{PAPER_TABLE3[k]:6.2f}" for k in ks))
    path = ROOT / "benchmarks" / "results" / "servo_tables.json"
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
