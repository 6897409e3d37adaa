#!/usr/bin/env python3
"""FEM solve time against mesh size (the controller's quasi-static model).

For each size: a cold solve of the paper's Fig. 4 displacement on the right
gripper (0.02 m and pi/10 on each axis), then 10 control-step solves (the
right gripper moved a further 3 mm and 0.5 deg each step), warm-started from
the previous solution; the median control-step time is the budget number
(10 ms at 579 nodes). The growth exponent is fitted on log(time) vs log(n).

In the same run, for meshes up to --drake_max_nodes, Drake's dynamic
deformable simulation (shaping.sim.validation) is run from rest to the same
Fig. 4 equilibrium: its wall time against our cold solve is the ratio, and
the largest node deviation between the two is printed too.

At the last control step's solution, the preconditioner's parts are timed
as the solve and the fit use them (medians): a tangent factor (the warped
stiffness assembled and factorised by CHOLMOD) made fresh, with its own
symbolic analysis, while the last one is still held, and one refilled
(the last one released first: `CholmodPattern.factorise` refills it with
no new analysis, what a run's factors mostly are), one solve with it, one
Hessian product, and a block of 24 right-hand sides (a fit's loads
design; CVXOPT solves a block one column at a time). A factor's cost in CG
iterations (its time over a solve and a product) is printed beside the
refresh rule's model of it (`SpdFactor.drifted`: 15 + dofs/2000, a count,
not a timing, so that runs repeat). Until 2026-12-24 `factor_ms_median`
was the median of five factors in a row, of which the last three refilled
the factor two before.

    python benchmarks/fem_speed.py [--nodes 100 374 579 1000 2000 5000]

Prints a table and writes benchmarks/results/fem_speed.json.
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
    ap.add_argument("--nodes", type=int, nargs="+", default=[100, 374, 579, 1000, 2000, 5000])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fem_speed.json"))
    ap.add_argument("--drake_max_nodes", type=int, default=2100,
                    help="skip Drake's simulation above this size (its cost grows about as n^2)")
    args = ap.parse_args()

    from pydrake.math import RigidTransform, RollPitchYaw

    from shaping.cell import objects
    from shaping.cell.config import GraspConfig, MaterialConfig
    from shaping.controller.fem import CorotatedFem
    from shaping.cell.grasp import compute_grasp, holding_nodes, holding_targets, object_pose
    from shaping.sim.validation import drake_equilibrium

    # Compile the element loops once (numba caches them on disk) so the
    # first size's timings are not the compiler's.
    warm = objects.make_object_mesh("sponge", target_nodes=100)
    CorotatedFem(warm.nodes, warm.tets, 2.5e6, 0.3).internal_forces(warm.nodes)

    rows = []
    for n in args.nodes:
        m = objects.make_object_mesh("sponge", target_nodes=n)
        g = compute_grasp(m, object_pose([0, 0, 0], [0, 0, 0]), GraspConfig())
        H = holding_nodes(g, m.nodes)
        fixed = np.concatenate([H["left"], H["right"]])

        def targets(X_right):
            return holding_targets(g, m.nodes, H, {"left": g.X_WG["left"], "right": X_right})

        t0 = time.perf_counter()
        fem = CorotatedFem(m.nodes, m.tets, 2.5e6, 0.3)
        setup = time.perf_counter() - t0
        Xr = g.X_WG["right"]
        X = RigidTransform(RollPitchYaw(np.pi / 10, np.pi / 10, np.pi / 10).ToRotationMatrix() @ Xr.rotation(),
                           Xr.translation() + [0.02, 0.02, 0.02])
        t0 = time.perf_counter()
        x, info = fem.solve(fixed, targets(X))
        cold = time.perf_counter() - t0
        drake = None
        if m.num_nodes <= args.drake_max_nodes:
            d = drake_equilibrium(m, g, MaterialConfig(), {"left": g.X_WG["left"], "right": X})
            drake = {"wall_s": d.wall_time_s, "sim_s": d.sim_time_s, "settled": d.settled,
                     "max_deviation_m": float(np.linalg.norm(d.positions - x, axis=1).max())}
        step_R = RollPitchYaw(np.radians(0.5), 0, 0).ToRotationMatrix()
        times, its = [], []
        for _ in range(args.steps):
            X = RigidTransform(step_R @ X.rotation(), X.translation() + [0.003, 0, 0])
            t0 = time.perf_counter()
            x, info = fem.solve(fixed, targets(X), x0=x)
            times.append(time.perf_counter() - t0)
            its.append(info.iterations)
        state, _ = fem._element_state(x.ravel())
        fixed_dofs = (3 * np.sort(fixed)[:, None] + np.arange(3)).ravel()
        fresh_ms, refill_ms, held = [], [], [fem._tangent_factor(state[0], fixed_dofs, at=x)]
        for _ in range(5):  # fresh: every factor made so far still held, so none can be refilled
            t0 = time.perf_counter()
            held.append(fem._tangent_factor(state[0], fixed_dofs, at=x))
            fresh_ms.append(1e3 * (time.perf_counter() - t0))
        lu = held[-1]
        del held
        for _ in range(9):  # refilled: the last factor let go first, as a refreshed preconditioner is
            lu = None
            t0 = time.perf_counter()
            lu = fem._tangent_factor(state[0], fixed_dofs, at=x)
            refill_ms.append(1e3 * (time.perf_counter() - t0))
        b = np.random.default_rng(0).standard_normal((lu.n, 24))
        free = fem._pattern(fixed_dofs)[0]
        v_full, hv = np.zeros(3 * fem.n), np.zeros(3 * fem.n)
        v_full[free] = b[:, 0]
        one_ms, block_ms, product_ms = [], [], []
        for _ in range(20):
            t0 = time.perf_counter()
            lu.solve(b[:, 0])
            one_ms.append(1e3 * (time.perf_counter() - t0))
            t0 = time.perf_counter()
            fem._hessian_vector(state, v_full, hv, True)
            product_ms.append(1e3 * (time.perf_counter() - t0))
        for _ in range(5):
            t0 = time.perf_counter()
            lu.solve(b)
            block_ms.append(1e3 * (time.perf_counter() - t0))
        iteration_ms = float(np.median(one_ms)) + float(np.median(product_ms))  # one CG iteration's two parts
        rows.append({"target_nodes": n, "nodes": m.num_nodes, "tets": m.num_tets, "setup_s": setup,
                     "factor_ms_median": float(np.median(refill_ms)),
                     "factor_fresh_ms_median": float(np.median(fresh_ms)),
                     "factor_solve_ms_median": float(np.median(one_ms)),
                     "hessian_product_ms_median": float(np.median(product_ms)),
                     "factor_cost_iterations": {"refilled": float(np.median(refill_ms)) / iteration_ms,
                                                "fresh": float(np.median(fresh_ms)) / iteration_ms,
                                                "refresh_rule": 15 + len(free) / 2000},
                     "factor_solve_24_ms_median": float(np.median(block_ms)),
                     "cold_fig4_s": cold, "step_ms_median": 1e3 * float(np.median(times)),
                     "step_ms_p95": 1e3 * float(np.percentile(times, 95)),
                     "step_iterations_median": float(np.median(its)), "drake": drake,
                     "drake_over_ours": drake["wall_s"] / cold if drake else None})
    n = np.array([r["nodes"] for r in rows], float)
    t = np.array([r["step_ms_median"] for r in rows])
    slope = float(np.polyfit(np.log(n), np.log(t), 1)[0]) if len(n) > 1 else None
    print(f"{'nodes':>6} {'tets':>6} {'setup s':>8} {'cold s':>7} {'step ms':>8} {'p95 ms':>7} {'iters':>5} "
          f"{'factor':>7} {'fresh':>6} {'solve':>6} {'24 rhs':>7} {'drake s':>8} {'ratio':>7} {'dev mm':>7}")
    for r in rows:
        d = r["drake"]
        tail = (f"{d['wall_s']:8.2f} {r['drake_over_ours']:7.0f} {1e3 * d['max_deviation_m']:7.3f}" if d
                else f"{'-':>8} {'-':>7} {'-':>7}")
        print(f"{r['nodes']:6d} {r['tets']:6d} {r['setup_s']:8.3f} {r['cold_fig4_s']:7.3f} {r['step_ms_median']:8.1f} "
              f"{r['step_ms_p95']:7.1f} {r['step_iterations_median']:5.1f} {r['factor_ms_median']:7.1f} "
              f"{r['factor_fresh_ms_median']:6.1f} {r['factor_solve_ms_median']:6.2f} "
              f"{r['factor_solve_24_ms_median']:7.2f} {tail}")
    print("a factor's cost in CG iterations (its time over a solve and a Hessian product), refilled / fresh, against "
          "the refresh rule's 15 + dofs/2000:")
    for r in rows:
        c = r["factor_cost_iterations"]
        print(f"  {r['nodes']:6d} nodes: {c['refilled']:5.1f} / {c['fresh']:5.1f} against {c['refresh_rule']:5.1f}")
    if slope is not None:
        print(f"control-step time grows as n^{slope:.2f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "benchmark": "fem_speed", "date": time.strftime("%Y-%m-%d"),
        **provenance(),
        "growth_exponent": slope, "rows": rows}, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
