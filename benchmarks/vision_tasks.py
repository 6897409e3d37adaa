#!/usr/bin/env python3
"""Closed-loop shaping with the camera in the loop (paper: Experiments with
Unknown Material Parameters, Tables 4 and 5, Fig. 20).

1. Table 4's tasks (diagrams/table4.yaml): plant material E = 1e5 Pa,
   nu = 0.45 against the estimator's defaults, D435-like depth noise.
   Success (eq. 28 below 0.05 m), iterations, final estimated and *true*
   error (the plant's ground truth at the model's nodes against the target),
   corrections, and the median time per stage: SIM (FEM solve), IMPROC
   (the frame's processing into the cloud), CORREC (ICP and corrections),
   CTRL (the rest of an iteration: servo, QP, the arms' motion and
   settling, in wall time of the simulation), and CAMERA, which the
   paper's table has not: reading the frame, here the simulated camera's
   render (until 2026-12-24 IMPROC counted it: 40-53 ms of its 41-54).
   Each task runs three ways: camera off, the paper's correction (eq.
   11-12) and the default whole-cloud least-squares fit; with the observed
   error, the true success and the false successes (success claimed while
   ground truth says no).
   CORREC is also pooled over the tasks by the kind of pass (not fired,
   the fit's material pass, material and loads, a new material's model
   built): count, median, p90 and the share under 20 ms
   (`correction_by_kind` in the JSON).
2. The ICP-threshold study (Fig. 20) with the paper's correction (the
   least-squares fit has no fitness gate): thresholds on --threshold_task.

The runs use the controller's thread counts (`shaping.controller.threads`,
as `run_diagram.py`, claims.py and task_time.py do), so that CORREC is what
the controller takes; until 2026-12-24 they ran with the libraries'
defaults (OpenBLAS and Open3D on both cores; at one thread two tasks'
iteration counts differ, their claims and stops not, the least-squares
CORREC is alike, 24.8 and 22.7 ms on the noodle 2, and the paper's
correction, whose ICP Open3D ran on both cores, takes a third longer).
The JSON's `threads` says what was set.

    python benchmarks/vision_tasks.py [--tasks NAME ...] [--thresholds 0.6 0.8 0.9]

Prints the tables and writes benchmarks/results/vision_tasks.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from provenance import provenance

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
TASKS = ROOT / "diagrams" / "table4.yaml"
PAPER_TABLE5 = {"SIM": 1.884, "IMPROC": 0.045, "CORREC": 0.02, "CTRL": 0.958}


def run(name, overlay="{}"):
    from shaping.closed_loop import run_shaping
    from shaping.cell.loading import load_scenario

    t0 = time.perf_counter()
    r = run_shaping(load_scenario(TASKS, name, overlay), name)
    fit = [f for f in r["icp_fitness"] if f is not None and np.isfinite(f)]
    return {"task": name, "success": r["success"], "true_success": r["true_success"],
            "stop_reason": r["stop_reason"], "iterations": r["iterations"],
            "final_estimated_error_m": r["final_estimated_error_m"], "final_true_error_m": r["final_true_error_m"],
            "final_observed_error_m": r["final_observed_error_m"],
            "observed_error_threshold_m": r["observed_error_threshold_m"],
            "final_nu_estimate": r["nu_estimate"][-1] if r["nu_estimate"] else None,
            "final_model_vs_truth_m": r["model_vs_truth_m"][-1] if r["model_vs_truth_m"] else None,
            "final_true_rms_m": r["final_true_rms_m"], "initial_true_error_m": r["true_error_m"][0],
            "total_corrections": r["total_corrections"], "min_icp_fitness": float(min(fit)) if fit else None,
            "correct_ms_median": r["stages_s"]["CORREC"] * 1e3,
            "correction_ms_by_kind": r.get("correction_ms_by_kind", {}),
            "stages_s": r["stages_s"], "iteration_ms_median": r["timing_ms"]["iteration"]["median"],
            "wall_time_s": time.perf_counter() - t0, "sim_time_s": r["sim_time_s"]}


def correction_by_kind(rows: list[dict]) -> dict:
    """Every correction pass of the runs pooled by its kind
    (`CorrectionResult.pass_kind`): how many, median, p90, the share under
    20 ms; and 'counted' (all but 'rebuilt'), what CORREC's median takes.
    A task of 2-3 measurements has its CORREC decided by one pass; pooled,
    the kinds show what a pass costs and why."""
    kinds: dict[str, list[float]] = {}
    for r in rows:
        for kind, ms in (r.get("correction_ms_by_kind") or {}).items():
            kinds.setdefault(kind, []).extend(ms)
    kinds["counted"] = [v for k, ms in kinds.items() if k != "rebuilt" for v in ms]

    def row(ms):
        a = np.asarray(ms, float)
        if not a.size:
            return {"passes": 0, "median_ms": None, "p90_ms": None, "share_under_20ms": None}
        return {"passes": int(a.size), "median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)),
                "share_under_20ms": float(np.mean(a <= 20.0))}

    return {k: row(v) for k, v in sorted(kinds.items(), key=lambda kv: (kv[0] == "counted", kv[0]))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="*", default=None)
    ap.add_argument("--thresholds", type=float, nargs="*", default=[0.6, 0.8, 0.9])
    ap.add_argument("--threshold_task", default="foam_noodle_2_out_of_plane_rotation")
    ap.add_argument("--min_plant_nodes", type=int, default=None,
                    help="run every task on a plant of at least this many vertices (see benchmarks/reachability.py)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "vision_tasks.json"))
    args = ap.parse_args()
    from shaping.controller import threads

    found = threads.configure()  # the controller's thread counts (module doc), before anything is built
    names = args.tasks or list(yaml.safe_load(TASKS.read_text()))
    out = {"benchmark": "vision_tasks", "date": time.strftime("%Y-%m-%d"),
           **provenance(), "threads": found,
           "paper_table5_s": PAPER_TABLE5}
    modes = {"off": "{vision: {enabled: false}}", "paper": "{vision: {correction: paper}}",
             "least_squares": "{vision: {correction: least_squares}}"}
    from shaping.progress import Progress

    rows = []
    bar = Progress(len(names) * len(modes), "vision_tasks")
    for name in names:
        for mode, overlay in modes.items():
            if args.min_plant_nodes:
                from shaping.cell.loading import load_scenario

                n = max(args.min_plant_nodes, load_scenario(TASKS, name).plant_mesh.target_nodes or 0)
                overlay = overlay[:-1] + ", plant_mesh: {target_nodes: %d}}" % n
            r = run(name, overlay)
            r["mode"] = mode
            rows.append(r)
            bar.step(f"{name} [{mode}]")
            print(f"  {name} [{mode}]: {r['stop_reason']} it={r['iterations']} true={r['final_true_error_m']:.3f} m "
                  f"({r['wall_time_s']:.0f} s)", flush=True)
    out["tasks"] = rows

    def f(v, w=7, d=3):
        return f"{v:{w}.{d}f}" if isinstance(v, (int, float)) and v == v else f"{'-':>{w}}"

    print("\nTable 4 tasks (plant E = 1e5 Pa, nu = 0.45; model E = 2.5e6, nu = 0.3; depth noise on):"
          " camera off / paper correction / least-squares correction")
    print(f"{'task':40s} {'mode':>13} {'success':>7} {'true ok':>7} {'stop':>15} {'it':>4} {'est e':>7} "
          f"{'obs mm':>7} {'true e':>7} {'corr':>5} {'nu':>6} {'CORREC ms':>9}")
    for r in rows:
        obs = r["final_observed_error_m"]
        print(f"{r['task']:40s} {r['mode']:>13} {str(r['success']):>7} {str(r['true_success']):>7} "
              f"{r['stop_reason']:>15} {r['iterations']:4d} {f(r['final_estimated_error_m'])} "
              f"{f(obs * 1e3 if obs is not None else None, 7, 2)} {f(r['final_true_error_m'])} "
              f"{r['total_corrections']:5d} {f(r['final_nu_estimate'], 6, 3)} {f(r['correct_ms_median'], 9, 1)}")
    for mode in modes:
        sel = [r for r in rows if r["mode"] == mode]
        print(f"{mode}: true e <= 0.05 m in {sum(r['true_success'] for r in sel)}/{len(sel)}, "
              f"success claimed in {sum(r['success'] for r in sel)}, false successes "
              f"{sum(r['success'] and not r['true_success'] for r in sel)}")
    rows_cam = [r for r in rows if r["mode"] == "least_squares"]
    print("\nTable 5: median time per iteration and stage [s] (least-squares mode)")
    print(f"{'task':42s} {'SIM':>7} {'IMPROC':>7} {'CORREC':>7} {'CTRL':>7} {'total':>7} {'CAMERA':>7}")
    for r in rows_cam:
        st = r["stages_s"]
        print(f"{r['task']:42s} " + " ".join(f"{st[k]:7.3f}" for k in PAPER_TABLE5)
              + f" {r['iteration_ms_median'] / 1e3:7.3f} {st['CAMERA']:7.3f}")
    avg = {k: float(np.mean([r["stages_s"][k] for r in rows_cam])) for k in (*PAPER_TABLE5, "CAMERA")}
    out["average_stages_s"] = avg
    print(f"{'average (ours)':42s} " + " ".join(f"{avg[k]:7.3f}" for k in PAPER_TABLE5) + f" {'':7s} {avg['CAMERA']:7.3f}")
    print(f"{'paper (Table 5)':42s} " + " ".join(f"{PAPER_TABLE5[k]:7.3f}" for k in PAPER_TABLE5))
    print("CAMERA (not in the paper's table): reading the frame, the simulated camera's render; CTRL is without it")
    out["correction_by_kind"] = pooled = correction_by_kind(rows_cam)
    print("\nCORREC by the kind of pass, pooled over the tasks (least-squares mode) [ms]; 'counted' is what"
          " CORREC's median counts (every pass but those that built a new material's model)")
    print(f"{'kind':>16} {'passes':>6} {'median':>7} {'p90':>7} {'<= 20 ms':>8}")
    for kind, row in pooled.items():
        print(f"{kind:>16} {row['passes']:6d} {f(row['median_ms'], 7, 1)} {f(row['p90_ms'], 7, 1)} "
              f"{f(100 * row['share_under_20ms'] if row['passes'] else None, 7, 0)}%")
    if args.thresholds:
        study = []
        for thr in args.thresholds:
            r = run(args.threshold_task, f"{{vision: {{correction: paper, fitness_threshold: {thr}}}}}")
            r["threshold"] = thr
            study.append(r)
        out["threshold_study"] = {"task": args.threshold_task, "rows": study}
        print(f"\nICP fitness threshold study (Fig. 20) on {args.threshold_task}")
        print(f"{'threshold':>9} {'success':>7} {'stop':>15} {'it':>4} {'corrections':>11} {'est e m':>8} {'true e m':>8}")
        for r in study:
            print(f"{r['threshold']:9.2f} {str(r['success']):>7} {r['stop_reason']:>15} {r['iterations']:4d} "
                  f"{r['total_corrections']:11d} {r['final_estimated_error_m']:8.3f} {r['final_true_error_m']:8.3f}")
    path = Path(args.out).resolve()
    out["min_plant_nodes"] = args.min_plant_nodes
    from shaping.report import strict_json

    path.write_text(json.dumps(strict_json(out), indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
