#!/usr/bin/env python3
"""The paper's material study (section "Material Parameters Effect on
Simulations", Fig. 4), reproduced with our FEM.

The right gripper is displaced by 0.02 m along each world axis and rotated
by pi/10 about each axis; the left one stays. The equilibrium is solved for
Young's moduli 5e3..5e7 Pa (nu = 0.3) and for Poisson ratios 0.1..0.45
(E = 2.5e6 Pa), and the shapes are compared pairwise. As in the paper,
e_max is the largest L2 norm of the difference of two deformed meshes (the
3n-vector of node positions) and ASE = e_max / 3n. We also print the
largest single-node distance, which does not grow with the mesh.

By default gravity is off, the paper's assumption ("the constraints are
solely geometric"): the shape then cannot depend on E at all (the forces
scale with E), so the E row measures only the solver's tolerance. With
--gravity the sag of a soft object does depend on E, which is when the
paper says the material must be known.

    python benchmarks/material_study.py [--nodes 579] [--gravity]

Prints a table and writes benchmarks/results/material_study[_gravity].json.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

from provenance import provenance

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
PAPER = {"E": {"e_max_m": 5.3e-5}, "nu": {"e_max_m": 0.07, "ase_m": 4.22e-5}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--nodes", type=int, default=579)
    ap.add_argument("--gravity", action="store_true")
    ap.add_argument("--density", type=float, default=10.0)
    args = ap.parse_args()

    from shaping.cell import objects
    from shaping.cell.config import GraspConfig, GripperDisplacement
    from shaping.controller.fem import CorotatedFem
    from shaping.cell.grasp import compute_grasp, displaced_pose, holding_nodes, holding_targets, object_pose

    m = objects.make_object_mesh("sponge", target_nodes=args.nodes)
    g = compute_grasp(m, object_pose([0, 0, 0], [0, 0, 0]), GraspConfig())
    H = holding_nodes(g, m.nodes)
    fixed = np.concatenate([H["left"], H["right"]])
    X = {"left": g.X_WG["left"],
         "right": displaced_pose(g.X_WG["right"], GripperDisplacement([0.02, 0.02, 0.02], [18.0, 18.0, 18.0]))}
    targets = holding_targets(g, m.nodes, H, X)
    sweeps = {
        "E": [(E, 0.3) for E in (5e3, 5e4, 5e5, 5e6, 5e7)],
        "nu": [(2.5e6, nu) for nu in (0.1, 0.2, 0.3, 0.4, 0.45)],
    }
    n = m.num_nodes
    result = {}
    for name, params in sweeps.items():
        shapes = []
        for E, nu in params:
            fem = CorotatedFem(m.nodes, m.tets, E, nu, args.density, gravity=[0, 0, -9.81] if args.gravity else None)
            x, _ = fem.solve(fixed, targets, xtol=1e-9, cg_tol=1e-8, max_iterations=200)
            shapes.append(x)
        pairs = []
        for (i, a), (j, b) in itertools.combinations(enumerate(shapes), 2):
            d = (a - b).ravel()
            pairs.append({"a": params[i], "b": params[j], "l2_m": float(np.linalg.norm(d)),
                          "max_node_m": float(np.linalg.norm((a - b), axis=1).max())})
        worst = max(pairs, key=lambda p: p["l2_m"])
        result[name] = {"values": [p[0] if name == "E" else p[1] for p in params], "e_max_m": worst["l2_m"],
                        "ase_m": worst["l2_m"] / (3 * n), "max_node_m": max(p["max_node_m"] for p in pairs),
                        "worst_pair": [worst["a"], worst["b"]], "pairs": pairs}

    print(f"Fig. 4 displacement on a {n}-node sponge, gravity {'on' if args.gravity else 'off'}")
    print(f"{'sweep':>6} {'range':>18} {'e_max m':>10} {'ASE m':>10} {'max node m':>11} | {'paper e_max':>11} {'paper ASE':>10}")
    for name, r in result.items():
        rng = f"{r['values'][0]:g}..{r['values'][-1]:g}"
        p = PAPER[name]
        print(f"{name:>6} {rng:>18} {r['e_max_m']:10.2e} {r['ase_m']:10.2e} {r['max_node_m']:11.2e} | "
              f"{p['e_max_m']:11.2e} " + (f"{p['ase_m']:10.2e}" if "ase_m" in p else f"{'-':>10}"))
    out = ROOT / "benchmarks" / "results" / f"material_study{'_gravity' if args.gravity else ''}.json"
    out.write_text(json.dumps({
        "benchmark": "material_study", "date": time.strftime("%Y-%m-%d"), "nodes": n, "gravity": args.gravity,
        "density": args.density,
        **provenance(),
        "paper": PAPER, "result": result}, indent=2) + "\n")
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
