"""Task time against the arms' kinematic bound.

Runs every shaping task of diagrams/shaping.yaml (camera on) and reports
the run's sim time, the kinematic bound (`shaping.kinematic_bound`: both
grippers straight to the target poses at the QP's joint limits, Drake's
Toppra), their ratio, the iterations and the true final error; each
`--config` overlay is a row set, so settings compare in one run.

    python benchmarks/task_time.py                                   # the defaults
    python benchmarks/task_time.py --config "{}" "{controller: {interpolation_steps: 2}}"

Prints the table and writes benchmarks/results/task_time.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from provenance import provenance

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", nargs="+", default=["{}"], help="YAML overlays, one row set each")
    ap.add_argument("--tasks", nargs="+", default=None)
    ap.add_argument("--out", default=str(HERE / "results" / "task_time.json"))
    args = ap.parse_args()
    from shaping.controller import threads

    threads.configure()

    from shaping.closed_loop import run_shaping
    from shaping.cell.loading import load_scenario, scenario_names

    path = HERE.parent / "diagrams" / "shaping.yaml"
    tasks = args.tasks or scenario_names(path)
    sets = []
    for overlay in args.config:
        rows = []
        for name in tasks:
            sc = load_scenario(path, name, overlay)
            if sc.target is None:
                continue
            r = run_shaping(sc, name)
            rows.append(dict(task=name, sim_time_s=r["sim_time_s"], kinematic_bound_s=r["kinematic_bound_s"],
                             task_time_ratio=r["task_time_ratio"], iterations=r["iterations"],
                             stop_reason=r["stop_reason"], success=r["success"], true_success=r["true_success"],
                             final_true_error_m=r["final_true_error_m"]))
            x = rows[-1]
            ratio = f"{x['task_time_ratio']:5.2f}" if x["task_time_ratio"] else "  -  "
            bound = f"{x['kinematic_bound_s']:5.2f}" if x["kinematic_bound_s"] else "  -  "
            print(f"{overlay[:40]:40s} {name:28s} sim {x['sim_time_s']:6.2f} s  bound {bound} s  ratio {ratio}  "
                  f"it {x['iterations']:3d}  true e {x['final_true_error_m']:.4f}  {x['stop_reason']}", flush=True)
        ratios = [x["task_time_ratio"] for x in rows if x["task_time_ratio"]]
        summary = dict(overlay=overlay, median_ratio=float(np.median(ratios)) if ratios else None,
                       median_true_error_m=float(np.median([x["final_true_error_m"] for x in rows])),
                       true_successes=sum(x["true_success"] for x in rows), tasks=len(rows),
                       false_successes=sum(x["success"] and not x["true_success"] for x in rows))
        print(json.dumps(summary), flush=True)
        sets.append(dict(summary=summary, rows=rows))
    out = {**provenance(), "sets": sets}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
