"""The controller's k-NN questions, timed on its own frames: the grid index
(`shaping.controller.knn`) against Open3D's tensor KD-tree and scipy's
cKDTree, each at one thread (the controller's setting), index built and
asked as the controller does every frame.

A shaping task (diagrams/shaping.yaml sponge_bend_z with depth noise, as
benchmarks/controller_rate.py) is simulated and replayed once through the
controller's systems; the k-NN questions the correction asks on those
frames are kept:

| question | what |
|---|---|
| nearest sample | each cloud point's nearest model-surface sample (k 1) |
| neighbourhood | the fitted points' 16 nearest fitted points |

    python benchmarks/knn_rate.py [--repeats 30] [--out benchmarks/results/knn_rate.json]

Prints the table (median ms per question, build + ask) and writes the JSON
(`rows[].question`, `rows[].points`, `rows[].queries`, `rows[].k`,
`rows[].ms_median`: {grid, open3d, ckdtree}; `rows[].same`: whether all
three found the same neighbours' distances).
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
    """The correction's k-NN questions on a replayed task: [(name, points, queries, k)]."""
    import numpy as np

    import controller_rate as cr
    import shaping.controller.correction as correction
    import shaping.controller.knn as knn_module
    from shaping.cell.loading import load_scenario

    asked = []
    plain_knn, plain_hood = correction.knn, knn_module.CloudNeighbourhood.__init__

    def nearest(points, queries, k):
        asked.append(("nearest sample", np.array(points), np.array(queries), k))
        return plain_knn(points, queries, k)

    def hood(self, points, k, knn=None):
        if len(points):
            asked.append(("neighbourhood", np.array(points), np.array(points), k))
        return plain_hood(self, points, k, knn)

    text = "{camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}, model_mesh: {target_nodes: 579}}"
    sc = load_scenario(HERE.parent / "diagrams" / "shaping.yaml", "sponge_bend_z", text)
    frames = cr.record(sc, 4)
    correction.knn, knn_module.CloudNeighbourhood.__init__ = nearest, hood
    try:
        cr.replay(sc, frames, 1)
    finally:
        correction.knn, knn_module.CloudNeighbourhood.__init__ = plain_knn, plain_hood
    firsts = {}
    for q in asked:  # one of each kind, from a frame past the first
        firsts[q[0]] = q
    return list(firsts.values())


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

    def open3d_knn(points, queries, k):
        nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points))
        nns.knn_index()
        i, d2 = nns.knn_search(o3d.core.Tensor(queries), k)
        return i.numpy(), np.sqrt(d2.numpy())

    def ckdtree_knn(points, queries, k):
        d, i = cKDTree(points).query(queries, k, workers=1)
        return i.reshape(len(queries), k), d.reshape(len(queries), k)

    methods = {"grid": knn, "open3d": open3d_knn, "ckdtree": ckdtree_knn}
    rows = []
    for name, points, queries, k in questions():
        ms, dists = {}, {}
        for m, f in methods.items():
            dists[m] = f(points, queries, k)[1]
            ts = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                f(points, queries, k)
                ts.append(1e3 * (time.perf_counter() - t))
            ms[m] = float(np.median(ts))
        same = all(np.allclose(dists[m], dists["ckdtree"], rtol=0, atol=1e-9) for m in methods)
        rows.append({"question": name, "points": len(points), "queries": len(queries), "k": k, "ms_median": ms,
                     "same": bool(same)})
        print(f"{name:15s} {len(points):5d} points {len(queries):5d} queries k {k:2d}  "
              + "  ".join(f"{m} {v:6.2f} ms" for m, v in ms.items()) + f"  same {same}", flush=True)
    res = {**provenance(), "threads": 1, "repeats": args.repeats, "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
