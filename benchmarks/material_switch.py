#!/usr/bin/env python3
"""What a new material's FEM model costs the controller.

When the whole-cloud fit moves its Poisson ratio by `material_switch`, the
estimator needs a model of that material (`FemShapeEstimator.fem_for`) and
solves with it at once. This times, at each mesh size, that model's making
plus its first warm-started solve two ways, interleaved in one process so
that a busy machine slows both alike: built from scratch by the constructor,
and made from the estimator's own model by `CorotatedFem.with_material`
(which shares what does not depend on the material: the shape functions,
the loads, the stiffness's sparsity patterns). Both give the same numbers
to the bit (tests/test_fem.py).

    python benchmarks/material_switch.py [--nodes 135 374 579 1000] [--repeats 15]

Prints a table and writes benchmarks/results/material_switch.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from provenance import provenance

ROOT = Path(__file__).resolve().parent.parent


def measure(target_nodes: int, repeats: int) -> dict:
    from shaping.cell import objects
    from shaping.cell.config import GraspConfig
    from shaping.cell.grasp import compute_grasp, holding_nodes, holding_targets, object_pose
    from shaping.controller.fem import CorotatedFem

    m = objects.make_object_mesh("sponge", target_nodes=target_nodes)
    g = compute_grasp(m, object_pose([0, 0, 0], [0, 0, 0]), GraspConfig())
    H = holding_nodes(g, m.nodes)
    nodes = np.concatenate([H["left"], H["right"]])
    pos = holding_targets(g, m.nodes, H, g.X_WG)
    kw = dict(mass_density=30.0, gravity=[0, 0, -9.81])
    base = CorotatedFem(m.nodes, m.tets, 2.5e6, 0.3, **kw)
    x0, _ = base.solve(nodes, pos)  # the estimator's own model has solved: its patterns exist
    fresh, sibling = [], []
    for i in range(repeats):
        nu = 0.31 + 0.005 * i  # a new material every time, as the fit's switches are
        t0 = time.perf_counter()
        CorotatedFem(m.nodes, m.tets, 2.5e6, nu, **kw).solve(nodes, pos, x0=x0)
        fresh.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        base.with_material(2.5e6, nu).solve(nodes, pos, x0=x0)
        sibling.append(time.perf_counter() - t0)
    return {"nodes": m.num_nodes, "repeats": repeats, "constructor_ms_median": 1e3 * float(np.median(fresh)),
            "with_material_ms_median": 1e3 * float(np.median(sibling))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--nodes", type=int, nargs="+", default=[135, 374, 579, 1000])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "material_switch.json"))
    args = ap.parse_args()
    from shaping.controller import threads

    threads.configure()
    rows = []
    print(f"{'nodes':>6} {'constructor ms':>15} {'with_material ms':>17} {'ratio':>6}")
    for n in args.nodes:
        r = measure(n, args.repeats)
        rows.append(r)
        print(f"{r['nodes']:6d} {r['constructor_ms_median']:15.1f} {r['with_material_ms_median']:17.1f} "
              f"{r['constructor_ms_median'] / r['with_material_ms_median']:6.2f}", flush=True)
    out = {"benchmark": "material_switch", **provenance(),
           "what": "a new material's model and its first warm solve, medians of interleaved repeats", "rows": rows}
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
