"""Is a Table 4 target reachable for the real material, and how far is the
simulated object from the continuum?

For each task of diagrams/table4.yaml:

- `e_true_material_at_target_m`: the controller's FEM (579 nodes) with the
  *plant's* material and gravity, at the target gripper poses, against the
  target m* (the model's prediction with the configured material);
- `e_best_reachable_m`: the least e over the 12 gripper pose coordinates
  around the target (scipy least_squares on that same FEM): what an ideal
  controller that knew the material could reach;
- `camera_off_true_e_m` at plant meshes of 135 (the default) and 400
  vertices: the simulated object's true error where the model-only loop
  ends (near the target poses). Where this falls with the plant's
  resolution toward the continuum numbers, the gap is the coarse plant's
  (linear tets lock at nu = 0.45), not the controller's.

    python benchmarks/reachability.py [--tasks sponge_2_compression_rotation ...]

Prints the table and writes benchmarks/results/reachability.json.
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
    ap.add_argument("--tasks", nargs="+", default=None)
    ap.add_argument("--plant_nodes", type=int, nargs="+", default=[135, 400])
    ap.add_argument("--out", default=str(HERE / "results" / "reachability.json"))
    args = ap.parse_args()
    from shaping.controller import threads

    threads.configure()
    from scipy.optimize import least_squares

    from shaping.cell.grasp import target_poses
    from shaping.closed_loop import run_shaping
    from shaping.cell.loading import load_scenario, scenario_names
    from shaping.controller.estimator import FemShapeEstimator
    from shaping.cell.poses import apply_pose_step
    from shaping.cell.model import MakeCellModel

    path = HERE.parent / "diagrams" / "table4.yaml"
    tasks = args.tasks or scenario_names(path)
    rows = []
    for name in tasks:
        sc = load_scenario(path, name)
        st = MakeCellModel(sc)
        model = FemShapeEstimator(st.model_mesh, st.grasp, sc.estimator_material, gravity=sc.estimator.gravity)
        real = FemShapeEstimator(st.model_mesh, st.grasp, sc.plant_material, gravity=sc.station.gravity)
        Xt = target_poses(st.grasp, sc.target)
        m_star = model.predict(Xt)[0]
        at_target = float(np.linalg.norm(real.predict(Xt)[0] - m_star))
        w = np.tile(np.r_[np.ones(3), np.full(3, 0.1)], 2)  # rotations weighed at 0.1 m per rad

        def residual(z):
            return (real.predict(apply_pose_step(Xt, z / w))[0] - m_star).ravel()

        try:
            sol = least_squares(residual, np.zeros(12), diff_step=1e-3, max_nfev=200, x_scale=0.01)
            best = float(np.linalg.norm(sol.fun))
        except Exception as e:  # no equilibrium on the way: say so
            best, sol = float("nan"), None
            print(f"  {name}: the search failed ({e})")
        row = dict(task=name, e_true_material_at_target_m=at_target, e_best_reachable_m=best)
        for n in args.plant_nodes:
            r = run_shaping(load_scenario(path, name, "{vision: {enabled: false}, plant_mesh: {target_nodes: %d}}" % n),
                            name)
            row[f"camera_off_true_e_m_plant_{n}"] = r["final_true_error_m"]
        rows.append(row)
        print(f"{name:40s} at target {at_target:.3f}  best {best:.3f}  camera off: "
              + "  ".join(f"plant {n}: {row[f'camera_off_true_e_m_plant_{n}']:.3f}" for n in args.plant_nodes),
              flush=True)
    out = {**provenance(), "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
