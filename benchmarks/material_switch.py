#!/usr/bin/env python3
"""What a new material's FEM model costs the controller.

When the whole-cloud fit moves its Poisson ratio by `material_switch`, the
estimator needs a model of that material (`FemShapeEstimator.fem_for`) and
solves with it at once. This times, at each mesh size, that model's making
plus its first warm-started solve and its first sensitivities (the fit's
material pass: 4 offsets and nu), three ways, interleaved in one process so
that a busy machine slows all alike: built from scratch by the constructor;
made from the estimator's own model by `CorotatedFem.with_material` without
its preconditioners (`borrow_preconditioners=False`: it shares what does
not depend on the material, the shape functions, the loads, the stiffness's
sparsity patterns, and gives the constructor's numbers to the bit,
tests/test_fem.py); and by `with_material` as the controller makes it,
starting from the estimator's model's warped-tangent factors as
preconditioners (its solve within the solve's tolerance of the
constructor's, tests/test_fem.py). The estimator's model is in the state a
fired fit leaves it: solved at the grasp and linearised there.

    python benchmarks/material_switch.py [--nodes 135 374 579 1000] [--repeats 15]

Prints a table and writes benchmarks/results/material_switch.json
(`rows[].constructor_ms_median`, `rows[].shared_ms_median`,
`rows[].borrowed_ms_median`).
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
    D = np.zeros((3 * m.num_nodes, 4))
    for j, side in enumerate(("left", "right")):
        for k in range(2):
            col = np.zeros((m.num_nodes, 3))
            col[H[side], k] = 1e-3
            D[:, 2 * j + k] = col.ravel()
    held = np.concatenate([H["left"], H["right"]])
    base.sensitivities(x0, held, None, D, material=True)  # ... and the fit has linearised it there

    def switch(make):
        t0 = time.perf_counter()
        fem = make()
        x, _ = fem.solve(nodes, pos, x0=x0)
        fem.sensitivities(x, held, None, D, material=True)
        return time.perf_counter() - t0

    times = {"constructor": [], "shared": [], "borrowed": []}
    for i in range(repeats):
        nu = 0.31 + 0.005 * i  # a new material every time, as the fit's switches are
        times["constructor"].append(switch(lambda: CorotatedFem(m.nodes, m.tets, 2.5e6, nu, **kw)))
        times["shared"].append(switch(lambda: base.with_material(2.5e6, nu, borrow_preconditioners=False)))
        times["borrowed"].append(switch(lambda: base.with_material(2.5e6, nu)))
    return {"nodes": m.num_nodes, "repeats": repeats,
            **{f"{k}_ms_median": 1e3 * float(np.median(v)) for k, v in times.items()}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--nodes", type=int, nargs="+", default=[135, 374, 579, 1000])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "material_switch.json"))
    args = ap.parse_args()
    from shaping.controller import threads

    threads.configure()
    rows = []
    print(f"{'nodes':>6} {'constructor ms':>15} {'shared ms':>10} {'borrowed ms':>12}")
    for n in args.nodes:
        r = measure(n, args.repeats)
        rows.append(r)
        print(f"{r['nodes']:6d} {r['constructor_ms_median']:15.1f} {r['shared_ms_median']:10.1f} "
              f"{r['borrowed_ms_median']:12.1f}", flush=True)
    out = {"benchmark": "material_switch", **provenance(),
           "what": "a new material's model, its first warm solve and material sensitivities, medians of interleaved repeats", "rows": rows}
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
