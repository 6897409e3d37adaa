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

    python benchmarks/heldout.py [--count 30] [--first 0]

Prints a table and the summary (true-error success rate, success claimed,
false successes, median iterations and task sim time) and writes
benchmarks/results/heldout.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from provenance import provenance

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OBJECTS = ("sponge", "thin_convoluted_foam", "foam_noodle")
KINDS = ("bending", "torsion", "compression", "stretching", "mix")


def _target(kind: str, obj: str, rng: np.random.Generator) -> dict:
    """Gripper displacements (left, right) for one deformation kind."""
    s = rng.choice([-1.0, 1.0])
    t_l, r_l, t_r, r_r = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)
    rod = obj == "foam_noodle"
    if kind == "bending":
        ang = s * rng.uniform(8, 20)
        axis = 2 if rod or rng.random() < 0.5 else 0  # in plane (about z) or out of plane (about x)
        r_l[axis], r_r[axis] = ang, -ang
        shorten = rng.uniform(0.002, 0.01)
        t_l[1], t_r[1] = -shorten, shorten
        if rod:  # a rod bends out of plane too: ends up and down
            dz = rng.uniform(0.0, 0.04) * s
            t_l[2], t_r[2] = dz, -dz
    elif kind == "torsion":
        ang = s * rng.uniform(8, 20)
        r_l[1], r_r[1] = ang, -ang
    elif kind == "compression":
        c = rng.uniform(0.005, 0.02) if not rod else rng.uniform(0.003, 0.01)
        t_l[1], t_r[1] = -c, c
        tilt = s * rng.uniform(0, 15)  # with a tilt, as the paper's compression-with-rotation
        r_l[0], r_r[0] = tilt, -tilt
        if rod:  # a pure push buckles a rod: bend it as it is pushed
            r_l[2], r_r[2] = 10.0 * s, 10.0 * s
    elif kind == "stretching":
        c = rng.uniform(0.003, 0.01)
        t_l[1], t_r[1] = c, -c
    else:  # a mix of all, smaller each
        ang = rng.uniform(-12, 12, 3)
        r_l, r_r = ang.copy(), -ang.copy()
        if rod:
            r_l[1], r_r[1] = 0.0, 0.0
        t = rng.uniform(-0.01, 0.01, 3)
        t_l, t_r = t.copy(), -t.copy()
        t_l[1] = -abs(t_l[1]) if rng.random() < 0.5 else abs(t_l[1]) * 0.5
        t_r[1] = -t_l[1]
    fmt = lambda v: "[" + ", ".join(f"{x:.4f}" for x in v) + "]"  # noqa: E731
    return {"left": {"translation": fmt(t_l), "rpy_deg": fmt(r_l)},
            "right": {"translation": fmt(t_r), "rpy_deg": fmt(r_r)}}


def task(i: int, attempt: int) -> tuple[str, dict]:
    rng = np.random.default_rng([2026, i, attempt])
    obj = OBJECTS[i % len(OBJECTS)]
    kind = KINDS[(i // len(OBJECTS)) % len(KINDS)]
    E = float(np.exp(rng.uniform(np.log(3e4), np.log(3e5))))
    nu = float(rng.uniform(0.2, 0.45))
    rho = float(rng.uniform(10, 60))
    tg = _target(kind, obj, rng)
    # the foams' egg-crate face needs a finer plant mesh to be rendered (as in diagrams/table4.yaml)
    plant_nodes = 400
    text = (f"{{object: {{kind: {obj}}}, plant_mesh: {{target_nodes: {plant_nodes}}}, "
            f"plant_material: {{youngs_modulus: {E:.6g}, poissons_ratio: {nu:.4f}, mass_density: {rho:.3f}, "
            f"mass_damping: 5.0, stiffness_damping: 0.01}}, "
            f"camera: {{depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}}, random_seed: {i}, "
            f"target: {{left: {{translation: {tg['left']['translation']}, rpy_deg: {tg['left']['rpy_deg']}}}, "
            f"right: {{translation: {tg['right']['translation']}, rpy_deg: {tg['right']['rpy_deg']}}}}}}}")
    return text, {"object": obj, "kind": kind, "E": E, "nu": nu, "rho": rho, "target": tg}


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


def overlay_onto(text: str, overlay: str) -> str:
    """Two YAML flow mappings merged (the overlay's keys win at the top level)."""
    import yaml

    a, b = yaml.safe_load(text), yaml.safe_load(overlay)
    for k, v in b.items():
        if isinstance(v, dict) and isinstance(a.get(k), dict):
            a[k].update(v)
        else:
            a[k] = v
    return yaml.safe_dump(a, default_flow_style=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--count", type=int, default=30)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--overlay", default="", help="a YAML overlay on every task (e.g. the camera off)")
    ap.add_argument("--out", default="heldout",
                    help="a name under benchmarks/results/ (.json added), or a path ending in .json")
    args = ap.parse_args()
    from shaping.report import strict_json

    rows = []
    for i in range(args.first, args.first + args.count):
        r = run_task(i, args.overlay)
        rows.append(r)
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
           **provenance(),
           "summary": summary, "rows": rows}
    path = Path(args.out) if args.out.endswith(".json") else ROOT / "benchmarks" / "results" / f"{args.out}.json"
    path.write_text(json.dumps(strict_json(out), indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
