"""The bounded claim, scored on ground truth (issue 24; DESIGN "bounded
claim"): does a run that says `converged` have the object there, and does
e + k sigma_e bound the true error wherever the controller computed it?

Sets (each run with the default controller: least-squares correction,
k = controller.claim_sigmas):

* `table4`: diagrams/table4.yaml's 11 tasks (plant E = 1e5, nu = 0.45);
* `heldout`: the held-out set's 30 tasks (benchmarks/heldout.py: materials
  the controller does not know, depth noise and dropout);
* `shaping`: diagrams/shaping.yaml's sponge and noodle tasks, with the
  catalogue's model and with the model from the camera
  (`model_mesh: {from_camera: true}`): the rods among them.

For every run: the claim (success), the truth (true_success), the final e,
sigma_e and true e. For every iteration where sigma_e was computed (the
controller reads it once e is under twice the threshold): the calibration
of k, z = (true e - e) / sigma_e, and the iterations where the model's
bound held (e + k sigma_e < threshold) while the true e was over it (what
would be a false claim if the camera's test passed too).

    python benchmarks/claims.py [--sets table4 heldout shaping] [--workers 2] [--overlay YAML]

Prints the tables and writes benchmarks/results/claims.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from provenance import provenance

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))


def _jobs(sets: list[str]) -> list[tuple]:
    import yaml

    jobs = []
    if "table4" in sets:
        for name in yaml.safe_load((ROOT / "diagrams" / "table4.yaml").read_text()):
            jobs.append(("table4", name, "catalogue"))
    if "heldout" in sets:
        jobs += [("heldout", i, "catalogue") for i in range(30)]
    if "shaping" in sets:
        doc = yaml.safe_load((ROOT / "diagrams" / "shaping.yaml").read_text())
        for name, v in doc.items():
            if isinstance(v, dict) and v.get("object", {}).get("kind") in ("sponge", "foam_noodle") and v.get("target"):
                jobs += [("shaping", name, "catalogue"), ("shaping", name, "camera")]
    return jobs


def _scenario(job: tuple, overlay: str):
    from heldout import overlay_onto, task

    from shaping.cell.loading import load_scenario
    from shaping.closed_loop import build_shaping_diagram

    kind, name, model = job
    # sigma_e read wherever e is under twice the threshold, not only where the camera's test passed:
    # the calibration of k on every such iteration (no decision changes, only the log)
    overlay = overlay_onto(overlay, "{controller: {sigma_every_iteration: true}}")
    extra = "{model_mesh: {from_camera: true}}" if model == "camera" else "{}"
    if kind == "table4":
        sc = load_scenario(ROOT / "diagrams" / "table4.yaml", name, overlay_onto(overlay, extra))
        return sc, None
    if kind == "shaping":
        sc = load_scenario(ROOT / "diagrams" / "shaping.yaml", name, overlay_onto(overlay, extra))
        return sc, None
    for attempt in range(20):  # the held-out set's own draw (benchmarks/heldout.py)
        text, _ = task(name, attempt)
        sc = load_scenario(scenario_text=overlay_onto(text, overlay))
        setup = build_shaping_diagram(sc)
        if not setup.target_check:
            return sc, setup
    raise RuntimeError(f"held-out task {name}: no reachable target in 20 draws")


def run(job: tuple, overlay: str = "{}") -> dict:
    from shaping.controller import threads

    threads.configure()
    from shaping.closed_loop import run_shaping

    sc, setup = _scenario(job, overlay)
    t0 = time.perf_counter()
    r = run_shaping(sc, f"{job[0]}_{job[1]}", setup=setup)
    thr, k = r["error_threshold_m"], sc.controller.claim_sigmas
    its = []
    for i, (e, s, t) in enumerate(zip(r["estimated_error_m"], r["sigma_e_m"], r["true_error_m"])):
        if s is not None and np.isfinite(s) and t is not None:
            its.append(dict(iteration=i, e=e, sigma=s, true_e=t, z=(t - e) / s if s > 0 else None,
                            bound_held=e + k * s < thr, truly_there=t <= thr))
    return dict(set=job[0], task=job[1], model=job[2], success=r["success"], true_success=r["true_success"],
                stop_reason=r["stop_reason"], iterations=r["iterations"], final_e=r["final_estimated_error_m"],
                final_sigma_e=r["final_sigma_e_m"], final_true_e=r["final_true_error_m"],
                final_observed_error_m=r["final_observed_error_m"], sim_time_s=r["sim_time_s"],
                task_time_ratio=r["task_time_ratio"], wall_s=time.perf_counter() - t0, sigma_iterations=its)


def summary(rows: list[dict]) -> dict:
    z = [it["z"] for r in rows for it in r["sigma_iterations"] if it["z"] is not None]
    wrong = [(r["set"], r["task"], r["model"], it["iteration"]) for r in rows for it in r["sigma_iterations"]
             if it["bound_held"] and not it["truly_there"]]
    return {"runs": len(rows), "claimed": sum(bool(r["success"]) for r in rows),
            "true_success": sum(bool(r["true_success"]) for r in rows),
            "false_successes": sum(bool(r["success"]) and not r["true_success"] for r in rows),
            "missed_claims": sum(bool(r["true_success"]) and not r["success"] for r in rows),
            "sigma_iterations": len(z), "z_max": max(z) if z else None,
            "z_p95": float(np.percentile(z, 95)) if z else None, "z_median": float(np.median(z)) if z else None,
            "bound_held_truth_over": len(wrong), "bound_held_truth_over_at": wrong[:20]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", nargs="+", default=["table4", "heldout", "shaping"])
    ap.add_argument("--workers", type=int, default=2, help="runs in parallel (each single-threaded)")
    ap.add_argument("--overlay", default="{}", help="a YAML overlay on every run (a setting to compare)")
    ap.add_argument("--out", default=str(HERE / "results" / "claims.json"))
    args = ap.parse_args()
    jobs = _jobs(args.sets)
    rows = []
    print(f"{'set':8s} {'task':40s} {'model':9s} {'stop':16s} {'it':>3} {'e':>7} {'sigma':>7} {'true e':>7} claim true",
          flush=True)
    from shaping.progress import Progress

    with ProcessPoolExecutor(max_workers=args.workers) as pool, Progress(len(jobs), "claims") as bar:
        for r in pool.map(run, jobs, [args.overlay] * len(jobs)):
            rows.append(r)
            bar.step(f"{r['set']} {r['task']}")
            s = r["final_sigma_e"]
            print(f"{r['set']:8s} {str(r['task']):40s} {r['model']:9s} {r['stop_reason']:16s} {r['iterations']:3d} "
                  f"{r['final_e']:7.4f} {s if s is not None and np.isfinite(s) else float('nan'):7.4f} "
                  f"{r['final_true_e']:7.4f} {str(r['success']):5s} {r['true_success']}", flush=True)
    out = {"benchmark": "claims", **provenance(), "overlay": args.overlay,
           "summary": {name: summary([r for r in rows if r["set"] == name]) for name in args.sets},
           "summary_all": summary(rows), "rows": rows}
    from shaping.report import strict_json

    print(json.dumps(strict_json(out["summary"]), indent=1))
    print("all:", json.dumps(strict_json(out["summary_all"])))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(strict_json(out), indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
