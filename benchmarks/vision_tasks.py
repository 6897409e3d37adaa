#!/usr/bin/env python3
"""Closed-loop shaping with the camera in the loop (paper: Experiments with
Unknown Material Parameters, Tables 4 and 5, Fig. 20).

1. Table 4's tasks (diagrams/table4.yaml): plant material E = 1e5 Pa,
   nu = 0.45 against the estimator's defaults, D435-like depth noise.
   Success (eq. 28 below 0.05 m), iterations, final estimated and *true*
   error (the plant's ground truth at the model's nodes against the target),
   corrections, and the median time per stage: SIM (FEM solve), IMPROC
   (render + cloud), CORREC (ICP and corrections), CTRL (the rest of an
   iteration: servo, QP, the arms' motion and settling, in wall time of the
   simulation).
2. The ICP-threshold study (Fig. 20): thresholds 0.6, 0.8, 0.9 on
   --threshold_task: corrections, final estimated and true error.

    python benchmarks/vision_tasks.py [--tasks NAME ...] [--thresholds 0.6 0.8 0.9]

Prints the tables and writes benchmarks/results/vision_tasks.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
TASKS = ROOT / "diagrams" / "table4.yaml"
PAPER_TABLE5 = {"SIM": 1.884, "IMPROC": 0.045, "CORREC": 0.02, "CTRL": 0.958}


def run(name, overlay="{}"):
    from shaping.closed_loop import run_shaping
    from shaping.config import load_scenario

    t0 = time.perf_counter()
    r = run_shaping(load_scenario(TASKS, name, overlay), name)
    return {"task": name, "success": r["success"], "stop_reason": r["stop_reason"], "iterations": r["iterations"],
            "final_estimated_error_m": r["final_estimated_error_m"], "final_true_error_m": r["final_true_error_m"],
            "final_true_rms_m": r["final_true_rms_m"], "initial_true_error_m": r["true_error_m"][0],
            "total_corrections": r["total_corrections"], "min_icp_fitness": float(np.nanmin(r["icp_fitness"])),
            "stages_s": r["stages_s"], "iteration_ms_median": r["timing_ms"]["iteration"]["median"],
            "wall_time_s": time.perf_counter() - t0, "sim_time_s": r["sim_time_s"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="*", default=None)
    ap.add_argument("--thresholds", type=float, nargs="*", default=[0.6, 0.8, 0.9])
    ap.add_argument("--threshold_task", default="foam_noodle_2_out_of_plane_rotation")
    args = ap.parse_args()
    names = args.tasks or list(yaml.safe_load(TASKS.read_text()))
    out = {"benchmark": "vision_tasks", "date": time.strftime("%Y-%m-%d"),
           "machine": {"cores": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
           "paper_table5_s": PAPER_TABLE5}
    rows = []
    for name in names:
        rows.append(run(name))
        r = rows[-1]
        print(f"  {name}: {r['stop_reason']} it={r['iterations']} true={r['final_true_error_m']:.3f} m "
              f"({r['wall_time_s']:.0f} s)", flush=True)
    out["tasks"] = rows
    print("\nTable 4 tasks with vision (plant E = 1e5 Pa, nu = 0.45; model E = 2.5e6, nu = 0.3)")
    print(f"{'task':42s} {'success':>7} {'stop':>15} {'it':>4} {'est e m':>8} {'true e0 m':>9} {'true e m':>8} "
          f"{'rms mm':>6} {'corr':>5} {'min fit':>7}")
    for r in rows:
        print(f"{r['task']:42s} {str(r['success']):>7} {r['stop_reason']:>15} {r['iterations']:4d} "
              f"{r['final_estimated_error_m']:8.3f} {r['initial_true_error_m']:9.3f} {r['final_true_error_m']:8.3f} "
              f"{1e3 * r['final_true_rms_m']:6.1f} {r['total_corrections']:5d} {r['min_icp_fitness']:7.2f}")
    print("\nTable 5: median time per iteration and stage [s]")
    print(f"{'task':42s} {'SIM':>7} {'IMPROC':>7} {'CORREC':>7} {'CTRL':>7} {'total':>7}")
    for r in rows:
        st = r["stages_s"]
        print(f"{r['task']:42s} " + " ".join(f"{st[k]:7.3f}" for k in PAPER_TABLE5) + f" {r['iteration_ms_median'] / 1e3:7.3f}")
    avg = {k: float(np.mean([r["stages_s"][k] for r in rows])) for k in PAPER_TABLE5}
    out["average_stages_s"] = avg
    print(f"{'average (ours)':42s} " + " ".join(f"{avg[k]:7.3f}" for k in PAPER_TABLE5))
    print(f"{'paper (Table 5)':42s} " + " ".join(f"{PAPER_TABLE5[k]:7.3f}" for k in PAPER_TABLE5))
    if args.thresholds:
        study = []
        for thr in args.thresholds:
            r = run(args.threshold_task, f"{{vision: {{fitness_threshold: {thr}}}}}")
            r["threshold"] = thr
            study.append(r)
        out["threshold_study"] = {"task": args.threshold_task, "rows": study}
        print(f"\nICP fitness threshold study (Fig. 20) on {args.threshold_task}")
        print(f"{'threshold':>9} {'success':>7} {'stop':>15} {'it':>4} {'corrections':>11} {'est e m':>8} {'true e m':>8}")
        for r in study:
            print(f"{r['threshold']:9.2f} {str(r['success']):>7} {r['stop_reason']:>15} {r['iterations']:4d} "
                  f"{r['total_corrections']:11d} {r['final_estimated_error_m']:8.3f} {r['final_true_error_m']:8.3f}")
    path = ROOT / "benchmarks" / "results" / "vision_tasks.json"
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
