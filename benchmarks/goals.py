"""Goal shapes, scored on ground truth: taught goals reproduced from rest,
goals that no FEM of ours made (analytic surfaces, some reachable and some
not), and partial goals (one view, as taught) against whole ones.

1. Taught goals: tasks drawn as the held-out set draws them (sponge, thin
   convoluted foam, noodle; bending, torsion, compression, stretching,
   mixes; plant materials the controller does not know; depth noise on;
   400-vertex plants), from their own seeds (2000 and up, which no tuning
   has seen). Each target's displacements are taught in simulation
   (`shaping.teach`: the camera's fused cloud, one view), then the object
   is shaped to the taught goal from rest. Scored by eq. 28 against the
   goal's true shape (the plant's, when it was taught).
2. The same goals whole: the plant's true surface then, all of it, as a
   point-cloud goal (scored as the goal's points against the true surface).
3. Analytic goals (`ANALYTIC`): a sponge bent to a circular arc, a twisted
   sponge, a noodle in an S, a noodle in a helix, each mild (reachable) and
   extreme (not): reachable ones should be reached, unreachable ones
   refused before anything moves (target_unreachable, with the residual),
   none claimed falsely.

    python benchmarks/goals.py [--count 30] [--first 0] [--no-analytic | --analytic-only] [--out F]

Prints the tables and writes benchmarks/results/goals.json.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from provenance import provenance

import numpy as np

from heldout import task as heldout_task
from shaping.suites import GOAL_SEEDS as SEED0, target_keyframes, without_target  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _row(r, **extra) -> dict:
    return dict(success=r["success"], true_success=r["true_success"], stop_reason=r["stop_reason"],
                stop_detail=r["stop_detail"], iterations=r["iterations"], goal_fit_residual_m=r["goal_fit_residual_m"],
                final_goal_distance_m=r["final_goal_distance_m"], final_true_error_m=r["final_true_error_m"],
                true_error_measure=r["true_error_measure"], goal_refits=r["goal_refits"], sim_time_s=r["sim_time_s"],
                **extra)


def taught_task(i: int, folder: Path) -> dict:
    """Teach task i's target, then shape to it from rest, taught (one view)
    and whole (the plant's true surface then)."""
    from shaping.cell.loading import load_scenario
    from shaping.cell.registration import SURFACE_SPACING, SurfaceSampler
    from shaping.closed_loop import run_shaping
    from shaping.sim.scoring import SimScoring
    from shaping.teach import teach

    for attempt in range(20):
        text, meta = heldout_task(SEED0 + i, attempt)
        base = without_target(text)
        try:
            t0 = time.perf_counter()
            written = teach(load_scenario(scenario_text=base[:-1] + ", " + target_keyframes(meta["target"]) + "}"),
                            folder / f"goal_{i}.ply")
            break
        except (ValueError, RuntimeError) as e:  # the arms cannot make these displacements: draw again
            last = e
    else:
        raise RuntimeError(f"goal task {i}: nothing teachable in 20 draws ({last})")
    teach_s = time.perf_counter() - t0
    meta = {k: meta[k] for k in ("object", "kind", "E", "nu", "rho")}
    meta.update(task=i, attempt=attempt, taught_points=written["points"], teach_s=teach_s)
    r = run_shaping(load_scenario(scenario_text=base[:-1] + ", target: {taught: %s}}" % written["yaml"]),
                    f"goal_{i}")
    out = {"taught": _row(r, **meta)}
    # whole: the plant's true surface when it was taught, all of it
    sc = load_scenario(scenario_text=base)
    scoring = SimScoring(sc)
    truth = np.load(folder / f"goal_{i}.sim_ground_truth.npy")
    pts, _ = SurfaceSampler(scoring.plant_mesh, SURFACE_SPACING, seed=5).points_normals(
        scoring.plant_mesh.visual_positions(truth))
    np.save(folder / f"whole_{i}.npy", pts)
    r = run_shaping(load_scenario(scenario_text=base[:-1] + ", target: {point_cloud: %s}}" % (folder / f"whole_{i}.npy")),
                    f"whole_{i}")
    out["whole"] = _row(r, **meta)
    return out


# name, object, what it is, mild (True: meant reachable) or extreme
ANALYTIC = [
    ("sponge_arc_R0.8", "sponge", "arc", 0.8, True),
    ("sponge_arc_R0.06", "sponge", "arc", 0.06, False),
    ("sponge_twist_10deg", "sponge", "twist", 10.0, True),
    ("sponge_twist_150deg", "sponge", "twist", 150.0, True),  # +-75 deg at the ends: the arms can
    ("noodle_S_5mm", "foam_noodle", "s", 0.005, True),
    ("noodle_S_80mm", "foam_noodle", "s", 0.08, False),
    ("noodle_helix_60mm", "foam_noodle", "helix", 0.06, False),
]


def analytic_points(rest: np.ndarray, centre: np.ndarray, shape: str, p: float, length: float) -> np.ndarray:
    """The object's rest surface points (long axis y) mapped to an analytic shape."""
    q = rest - centre
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    if shape == "arc":  # bent in the horizontal plane to radius p
        th = y / p
        return centre + np.column_stack([p - (p - x) * np.cos(th), (p - x) * np.sin(th), z])
    if shape == "twist":  # the section turned about y, linearly from -p/2 to p/2 degrees end to end
        a = np.radians(p) * y / length
        return centre + np.column_stack([x * np.cos(a) - z * np.sin(a), y, x * np.sin(a) + z * np.cos(a)])
    if shape == "s":  # a full sine along the length, amplitude p, in the horizontal plane
        return centre + np.column_stack([x + p * np.sin(2 * np.pi * y / length), y, z])
    # helix: the centreline on a cylinder of radius p about y, one turn along the length
    a = 2 * np.pi * y / length
    return centre + np.column_stack([x + p * np.cos(a) - p, y, z + p * np.sin(a)])


def analytic_task(name: str, obj: str, shape: str, p: float, folder: Path) -> dict:
    from shaping.cell.loading import load_scenario
    from shaping.cell.model import MakeCellModel
    from shaping.cell.objects import resolve_size
    from shaping.cell.registration import SURFACE_SPACING, SurfaceSampler
    from shaping.closed_loop import run_shaping

    base = (f"{{object: {{kind: {obj}}}, plant_mesh: {{target_nodes: 400}}, camera: {{depth_noise_std_at_1m: 0.0026}}")
    cell = MakeCellModel(load_scenario(scenario_text=base + "}"))
    mesh = cell.model_mesh
    rest, _ = SurfaceSampler(mesh, SURFACE_SPACING, seed=9).points_normals(mesh.visual_nodes)
    centre = mesh.nodes.mean(axis=0)
    pts = analytic_points(rest, centre, shape, p, resolve_size(obj, {})["length"])
    np.save(folder / f"{name}.npy", pts)
    r = run_shaping(load_scenario(scenario_text=base + ", target: {point_cloud: %s}}" % (folder / f"{name}.npy")), name)
    return _row(r, name=name, object=obj, shape=shape, parameter=p)


def _summary(rows: list) -> dict:
    return {"tasks": len(rows), "true_success": sum(bool(r["true_success"]) for r in rows),
            "claimed": sum(bool(r["success"]) for r in rows),
            "false_successes": sum(bool(r["success"]) and not r["true_success"] for r in rows),
            "refused": sum(r["stop_reason"] == "target_unreachable" for r in rows),
            "median_iterations": float(np.median([r["iterations"] for r in rows])) if rows else None,
            "median_sim_time_s": float(np.median([r["sim_time_s"] for r in rows])) if rows else None}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--count", type=int, default=30)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--no-analytic", action="store_true")
    ap.add_argument("--analytic-only", action="store_true", help="only the analytic goals")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "goals.json"))
    args = ap.parse_args()
    from shaping.controller import threads

    threads.configure()
    from shaping.report import strict_json

    folder = Path(tempfile.mkdtemp(prefix="shaping_goals_"))
    taught, whole, analytic = [], [], []
    print(f"{'task':>4} {'object':20s} {'kind':11s} {'view':6s} {'stop':18s} {'it':>3} {'fit mm':>7} {'goal mm':>7} "
          f"{'true':>7} claim true")
    from shaping.progress import Progress

    n_taught = 0 if args.analytic_only else args.count
    bar = Progress(n_taught + (0 if args.no_analytic else len(ANALYTIC)), "goals")
    for i in range(args.first, args.first + n_taught):
        res = taught_task(i, folder)
        bar.step(f"taught task {i}")
        for view, rows in (("taught", taught), ("whole", whole)):
            r = res[view]
            rows.append(r)
            print(f"{i:4d} {r['object']:20s} {r['kind']:11s} {view:6s} {r['stop_reason']:18s} {r['iterations']:3d} "
                  f"{1e3 * (r['goal_fit_residual_m'] or np.nan):7.2f} {1e3 * (r['final_goal_distance_m'] or np.nan):7.2f}"
                  f" {r['final_true_error_m'] if r['final_true_error_m'] is not None else np.nan:7.4f} "
                  f"{str(r['success']):5s} {r['true_success']}", flush=True)
    if not args.no_analytic:
        for name, obj, shape, p, mild in ANALYTIC:
            r = analytic_task(name, obj, shape, p, folder)
            bar.step(name)
            r["meant_reachable"] = mild
            analytic.append(r)
            print(f"{name:22s} {r['stop_reason']:18s} it={r['iterations']:3d} fit "
                  f"{1e3 * (r['goal_fit_residual_m'] or np.nan):7.2f} mm claim={r['success']} true={r['true_success']}"
                  f" {r['stop_detail'][:80]}", flush=True)
    out = {"benchmark": "goals", **provenance(),
           "summary": {"taught": _summary(taught), "whole": _summary(whole), "analytic": _summary(analytic)},
           "taught": taught, "whole": whole, "analytic": analytic}
    print(json.dumps(strict_json(out["summary"]), indent=1))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(strict_json(out), indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
