#!/usr/bin/env python3
"""A held-out task set: tasks no scenario file names, generated
with fixed seeds, run with the default controller and the camera in the
loop, scored on ground truth.

Each task draws:
* an object: sponge, thin convoluted foam or foam noodle (cycled);
* a deformation: bending (in or out of plane), torsion, compression,
  stretching, or a mix of them (cycled), with random magnitudes and signs;
  a target the arms cannot reach, or that gives the model no equilibrium,
  is redrawn (the loop refuses those before moving; they are not tasks);
* the plant's material: E in [3e4, 3e5] Pa (log-uniform), nu in
  [0.2, 0.45], density in [10, 60] kg/m^3; the controller's model keeps
  its defaults (E = 2.5e6, nu = 0.3, rho = 10): the material is unknown;
* D435-like depth noise and dropout; every plant mesh at 400 vertices, as
  in diagrams/table4.yaml: at the default 135, linear tets lock at the high
  end of nu (0.40-0.45) and the plant stops behaving like a continuum (the
  three failures of the 135-vertex run all had nu >= 0.40).

    python benchmarks/heldout.py [--count 30] [--split dev|test] [--first N]

Two splits: `dev` (seeds 0-999, with Table 4 what every tuning choice was
judged on) and `test` (seeds 1000 and up, which no choice has seen; run
once per change meant to generalise, and reported as it falls).

Prints a table and the summary (true-error success rate, success claimed,
false successes, median iterations and task sim time) and writes
benchmarks/results/heldout.json.

The runs use the controller's thread counts (`shaping.controller.threads`,
as run_diagram.py and claims.py set them; until 2026-12-24 they ran with
the libraries' defaults, OpenBLAS and Open3D on both cores, whose
reductions round differently); the JSON's `threads` says what was set.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from provenance import provenance

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

# The draws live in the package (shaping.suites), so `shaping-evaluate --suite heldout` runs the same tasks.
from shaping.suites import HELDOUT_KINDS as KINDS, HELDOUT_OBJECTS as OBJECTS  # noqa: E402,F401
from shaping.suites import heldout_task as task, overlay_onto  # noqa: E402,F401


# The test split's first seed: tasks from here on have never been run while a choice was made
TEST_SEEDS = 1000


def run_task(i: int, overlay: str = "") -> dict:
    from shaping.closed_loop import build_shaping_diagram, run_shaping
    from shaping.cell.loading import load_scenario

    for attempt in range(20):
        text, meta = task(i, attempt)
        sc = load_scenario(scenario_text=text)
        if overlay:
            sc = load_scenario(scenario_text=overlay_onto(text, overlay))
        setup = build_shaping_diagram(sc)
        if not setup.target_check:
            break
    else:
        raise RuntimeError(f"task {i}: no reachable target in 20 draws")
    t0 = time.perf_counter()
    r = run_shaping(sc, f"heldout_{i}", setup=setup)
    meta.update(task=i, attempt=attempt, scenario_text=text, success=r["success"], true_success=r["true_success"],
                stop_reason=r["stop_reason"], iterations=r["iterations"],
                final_estimated_error_m=r["final_estimated_error_m"], final_observed_error_m=r["final_observed_error_m"],
                final_true_error_m=r["final_true_error_m"], initial_true_error_m=r["true_error_m"][0],
                final_nu_estimate=r["nu_estimate"][-1] if r["nu_estimate"] else None,
                sim_time_s=r["sim_time_s"], wall_time_s=time.perf_counter() - t0,
                correc_ms=r["stages_s"]["CORREC"] * 1e3)
    return meta


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--count", type=int, default=30)
    ap.add_argument("--first", type=int, default=None,
                    help="the first task's seed (default: the split's, 0 for dev and 1000 for test)")
    ap.add_argument("--split", choices=("dev", "test"), default="dev",
                    help="dev: seeds from 0, what choices have been tuned on (with Table 4); test: seeds from "
                         f"{TEST_SEEDS}, which no tuning has seen: run once per change that is meant to "
                         "generalise, and reported as it falls")
    ap.add_argument("--overlay", default="", help="a YAML overlay on every task (e.g. the camera off)")
    ap.add_argument("--out", default="heldout",
                    help="a name under benchmarks/results/ (.json added), or a path ending in .json")
    args = ap.parse_args()
    if args.first is None:
        args.first = TEST_SEEDS if args.split == "test" else 0
    elif (args.split == "test") != (args.first >= TEST_SEEDS):
        ap.error(f"--first {args.first} is not in the {args.split} split (test: {TEST_SEEDS} and up)")
    from shaping.controller import threads
    from shaping.report import strict_json

    found = threads.configure()  # the controller's thread counts (module doc), before anything is built
    from shaping.progress import Progress

    rows = []
    bar = Progress(args.count, "heldout")
    for i in range(args.first, args.first + args.count):
        r = run_task(i, args.overlay)
        rows.append(r)
        bar.step(f"task {i}")
        print(f"  {i:3d} {r['object']:21s} {r['kind']:11s} E={r['E']:8.3g} nu={r['nu']:.2f} -> {r['stop_reason']:15s} "
              f"it={r['iterations']:3d} true e {r['initial_true_error_m']:.3f} -> {r['final_true_error_m']:.3f} "
              f"success={r['success']} true={r['true_success']} ({r['wall_time_s']:.0f} s)", flush=True)
    n = len(rows)
    ok = sum(r["true_success"] for r in rows)
    claimed = sum(r["success"] for r in rows)
    false = sum(r["success"] and not r["true_success"] for r in rows)
    summary = {"tasks": n, "true_success_rate": ok / n, "success_claimed": claimed, "false_successes": false,
               "median_iterations": float(np.median([r["iterations"] for r in rows])),
               "median_sim_time_s": float(np.median([r["sim_time_s"] for r in rows])),
               "median_correc_ms": float(np.median([r["correc_ms"] for r in rows]))}
    by = {}
    for key in ("object", "kind"):
        for v in sorted({r[key] for r in rows}):
            sel = [r for r in rows if r[key] == v]
            by[f"{key}={v}"] = f"{sum(r['true_success'] for r in sel)}/{len(sel)}"
    summary["by"] = by
    print(f"\ntrue e <= 0.05 m: {ok}/{n} ({100 * ok / n:.0f} %); success claimed {claimed}, false successes {false}; "
          f"median iterations {summary['median_iterations']:.0f}, median task sim time "
          f"{summary['median_sim_time_s']:.1f} s, median CORREC {summary['median_correc_ms']:.0f} ms")
    print("  " + ", ".join(f"{k}: {v}" for k, v in by.items()))
    out = {"benchmark": "heldout", "date": time.strftime("%Y-%m-%d"), "overlay": args.overlay,
           "split": args.split, "first": args.first, "count": args.count,
           **provenance(), "threads": found,
           "summary": summary, "rows": rows}
    path = Path(args.out) if args.out.endswith(".json") else ROOT / "benchmarks" / "results" / f"{args.out}.json"
    path.write_text(json.dumps(strict_json(out), indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
