"""The controller's k-NN questions, timed on its own frames: the grid index
(`shaping.controller.knn`) against Open3D's tensor KD-tree and scipy's
cKDTree, each at one thread (the controller's setting), index built and
asked as the controller does every frame.

A shaping task (diagrams/shaping.yaml sponge_bend_z with depth noise, as
benchmarks/controller_rate.py) is simulated and replayed once through the
controller's systems, and Table 4's foam_noodle_1 is run (its model starts
6 cm off, so many cloud points are far from its surface samples); the k-NN
questions the correction asks are kept:

| question | what |
|---|---|
| nearest sample | each cloud point's nearest model-surface sample (k 1), none looked for beyond the outlier distance (5 cm; Open3D's is unbounded) |
| neighbourhood | the fitted points' 16 nearest fitted points |

    python benchmarks/knn_rate.py [--repeats 30] [--out benchmarks/results/knn_rate.json]

Prints the table (median ms per question, build + ask) and writes the JSON
(`rows[].task`, `rows[].question`, `rows[].points`, `rows[].queries`,
`rows[].k`, `rows[].max_distance`, `rows[].ms_median`: {grid, open3d,
ckdtree}; `rows[].same`: whether all three found the same neighbours'
distances within the bound).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from provenance import provenance

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def questions():
    """The correction's k-NN questions on two tasks, replayed or run:
    [(task, name, points, queries, k, max_distance)]."""
    import numpy as np

    import controller_rate as cr
    import shaping.controller.correction as correction
    import shaping.controller.knn as knn_module
    from shaping.cell.loading import load_scenario
    from shaping.closed_loop import run_shaping

    asked = []
    plain_knn, plain_hood = correction.knn, knn_module.CloudNeighbourhood.__init__

    def nearest(points, queries, k, max_distance=np.inf):
        asked.append(("nearest sample", np.array(points), np.array(queries), k, max_distance))
        return plain_knn(points, queries, k, max_distance=max_distance)

    def hood(self, points, k, knn=None):
        if len(points):
            asked.append(("neighbourhood", np.array(points), np.array(points), k, np.inf))
        return plain_hood(self, points, k, knn)

    out = []
    correction.knn, knn_module.CloudNeighbourhood.__init__ = nearest, hood
    try:
        # a sponge (controller_rate's task, replayed) and a noodle (Table 4's first, whose model starts
        # 6 cm off: many cloud points far from its surface samples)
        text = "{camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}, model_mesh: {target_nodes: 579}}"
        sc = load_scenario(HERE.parent / "diagrams" / "shaping.yaml", "sponge_bend_z", text)
        frames = cr.record(sc, 4)
        asked.clear()
        cr.replay(sc, frames, 1)
        out += [("sponge_bend_z",) + q for q in _one_of_each(asked)]
        asked.clear()
        task = "foam_noodle_1_out_of_plane"
        run_shaping(load_scenario(HERE.parent / "diagrams" / "table4.yaml", task,
                                  "{vision: {correction: least_squares}}"), task)
        out += [(task,) + q for q in _one_of_each(asked[:2])]  # the run's first measurement's
    finally:
        correction.knn, knn_module.CloudNeighbourhood.__init__ = plain_knn, plain_hood
    return out


def _one_of_each(asked):
    last = {}
    for q in asked:  # the last of each kind
        last[q[0]] = q
    return list(last.values())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--out", default=str(HERE / "results" / "knn_rate.json"))
    args = ap.parse_args()
    os.environ.setdefault("SHAPING_NUMERIC_THREADS", "1")
    from shaping.controller import threads

    threads.configure()
    import numpy as np
    import open3d as o3d
    from scipy.spatial import cKDTree

    from shaping.controller.knn import knn

    def open3d_knn(points, queries, k, max_distance):  # unbounded: Open3D's k-NN has no bound
        nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points))
        nns.knn_index()
        i, d2 = nns.knn_search(o3d.core.Tensor(queries), k)
        return i.numpy(), np.sqrt(d2.numpy())

    def ckdtree_knn(points, queries, k, max_distance):
        d, i = cKDTree(points).query(queries, k, workers=1, distance_upper_bound=np.nextafter(max_distance, np.inf))
        return i.reshape(len(queries), k), d.reshape(len(queries), k)

    methods = {"grid": knn, "open3d": open3d_knn, "ckdtree": ckdtree_knn}
    rows = []
    for task, name, points, queries, k, bound in questions():
        ms, dists = {}, {}
        for m, f in methods.items():
            dists[m] = f(points, queries, k, bound)[1]
            ts = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                f(points, queries, k, bound)
                ts.append(1e3 * (time.perf_counter() - t))
            ms[m] = float(np.median(ts))
        within = dists["ckdtree"] <= bound
        same = all(np.allclose(dists[m][within], dists["ckdtree"][within], rtol=0, atol=1e-9) for m in methods)
        rows.append({"task": task, "question": name, "points": len(points), "queries": len(queries), "k": k,
                     "max_distance": None if not np.isfinite(bound) else float(bound), "ms_median": ms,
                     "same": bool(same)})
        print(f"{task:28s} {name:15s} {len(points):5d} points {len(queries):5d} queries k {k:2d}  "
              + "  ".join(f"{m} {v:6.2f} ms" for m, v in ms.items()) + f"  same {same}", flush=True)
    res = {**provenance(), "threads": 1, "repeats": args.repeats, "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
