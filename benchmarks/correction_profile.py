"""Where the correction's time goes, pass by pass, on Table 4 tasks.

`vision_tasks.py` gives CORREC per task and by the kind of pass; this says
what a pass of each kind spends its time on. Each task runs as
vision_tasks runs it in the least-squares mode (diagrams/table4.yaml with
`{vision: {correction: least_squares}}`), in this process, with the
controller's thread counts, and these parts are timed inside every
correction pass (`CloudCorrection`'s result, what the report's CORREC
counts), and inside every sigma_e read (the servo reads it where a claim
is in reach; CORREC leaves it out):

| part | what |
|---|---|
| fit | `CloudFit.fit`: the linearised passes, their line searches and re-solves |
| design | the fit's sensitivities (`CorotatedFem.sensitivities`, columns per call counted) |
| block CG | their conjugate gradients (`_block_pcg`), of which: |
| . preconditioner | its block solves (`SpdFactor.solve` within the sensitivities: CVXOPT solves a block one column at a time) |
| . Hessian products | its block products (`hessian_vectors`) |
| tangent factor | a new warped-tangent factor (`_tangent_factor`) |
| FEM solve | a nonlinear solve (the fit's re-solve with a kept correction, a material switch) |
| model build | a new material's model (`with_material`) |
| k-NN | the nearest-sample search and the fitted points' neighbourhood (`knn`, `CloudNeighbourhood`) |
| residuals | the point-to-plane residuals at a shape (`CloudFit.residuals`) |
| ICP | the report's ICP measured in the pass (with `use_icp_transform` only: else it is measured after the run) |

Times are inclusive (a block CG's preconditioner solves are in its time,
and its time in the design's), medians over a kind's passes, with calls a
pass. Two sessions found their speed-ups this way; the scripts that did it
were lost with their machines, so it is kept here.

    python benchmarks/correction_profile.py [--tasks foam_noodle_2_out_of_plane_rotation ...]

Prints a table a task and writes benchmarks/results/correction_profile.json
(`tasks[].task`, `tasks[].stop_reason`, `tasks[].correc_ms`: the report's
CORREC; `tasks[].kinds[kind]`: `passes`, `total_ms` (each pass's),
`parts[part]`: `ms_median`, `calls_per_pass`; `tasks[].design_columns`:
the column count of each sensitivity call, in order).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from pathlib import Path

from provenance import provenance

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

DEFAULT_TASKS = ("foam_noodle_2_out_of_plane_rotation", "thin_convoluted_foam_1_bending_rotation",
                 "convoluted_foam_1_bending_spinning", "sponge_2_compression_rotation")
PARTS = ("fit", "design", "block CG", ". preconditioner", ". Hessian products", "tangent factor", "FEM solve",
         "model build", "k-NN", "residuals", "ICP")


class Profile:
    """Inclusive times of the named parts, attributed to the pass (or
    sigma_e read) running when they ran."""

    def __init__(self):
        self.current = None  # the open pass's {part: [ms, calls]}
        self.in_design = 0
        self.passes = []  # (kind, total ms, {part: (ms, calls)})
        self.columns = []

    def timed(self, part: str, fn, design: bool = False):
        @functools.wraps(fn)
        def wrapper(*a, **k):
            if self.current is None or (part == ". preconditioner" and not self.in_design):
                return fn(*a, **k)
            self.in_design += design
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                slot = self.current.setdefault(part, [0.0, 0])
                slot[0] += 1e3 * (time.perf_counter() - t)
                slot[1] += 1
                self.in_design -= design
        return wrapper

    def around_pass(self, fn, kind_of, total_of=None):
        """`fn` a system's calc (obj, context, value); its inputs are
        evaluated first, outside the pass (upstream work: the estimator's
        solve, the perception), as the pass's own timing leaves them out;
        `total_of(value)`: the pass's own time where it keeps one."""
        @functools.wraps(fn)
        def wrapper(obj, context, value):
            for i in range(obj.num_input_ports()):
                port = obj.get_input_port(i)
                if port.HasValue(context):
                    port.Eval(context)  # cached: the calc's own Eval is free
            outer, self.current = self.current, {}
            t = time.perf_counter()
            try:
                return fn(obj, context, value)
            finally:
                total = total_of(value) if total_of else 1e3 * (time.perf_counter() - t)
                self.passes.append((kind_of(value), total, self.current))
                self.current = outer
        return wrapper


def instrument(prof: Profile) -> None:
    """Wraps the parts where the correction and the fit look them up (module
    and class attributes), before any diagram is built."""
    import shaping.cell.registration as registration
    import shaping.controller._fem_kernels as kernels
    import shaping.controller.cloud_fit as cloud_fit
    import shaping.controller.correction as correction
    import shaping.controller.fem as fem

    orig_sens = fem.CorotatedFem.sensitivities

    @functools.wraps(orig_sens)
    def sensitivities(self, x, fixed_nodes, load_basis, prescribed=None, material=False, iterations=3):
        out = orig_sens(self, x, fixed_nodes, load_basis, prescribed, material, iterations)
        if prof.current is not None:
            prof.columns.append(int(out.shape[1]))
        return out

    fem.CorotatedFem.sensitivities = prof.timed("design", sensitivities, design=True)
    fem.CorotatedFem._block_pcg = prof.timed("block CG", fem.CorotatedFem._block_pcg)
    fem.SpdFactor.solve = prof.timed(". preconditioner", fem.SpdFactor.solve)
    kernels.hessian_vectors = prof.timed(". Hessian products", kernels.hessian_vectors)
    fem.CorotatedFem._tangent_factor = prof.timed("tangent factor", fem.CorotatedFem._tangent_factor)
    fem.CorotatedFem.solve = prof.timed("FEM solve", fem.CorotatedFem.solve)
    fem.CorotatedFem.with_material = prof.timed("model build", fem.CorotatedFem.with_material)
    correction.knn = prof.timed("k-NN", correction.knn)
    cloud_fit.knn = prof.timed("k-NN", cloud_fit.knn)
    correction.CloudNeighbourhood.__init__ = prof.timed("k-NN", correction.CloudNeighbourhood.__init__)
    cloud_fit.CloudFit.residuals = prof.timed("residuals", cloud_fit.CloudFit.residuals)
    cloud_fit.CloudFit.fit = prof.timed("fit", cloud_fit.CloudFit.fit)
    registration.robust_align = prof.timed("ICP", registration.robust_align)
    correction.robust_align = prof.timed("ICP", correction.robust_align)
    C = correction.CloudCorrection
    C._calc = prof.around_pass(C._calc, lambda value: value.get_value().pass_kind,
                               lambda value: value.get_value().correct_ms)
    C._calc_sigma = prof.around_pass(C._calc_sigma, lambda value: "sigma_e read")


def summarise(passes: list) -> dict:
    import numpy as np

    kinds = {}
    for kind, total, parts in passes:
        kinds.setdefault(kind, []).append((total, parts))
    out = {}
    for kind, rows in sorted(kinds.items()):
        n = len(rows)
        parts = {}
        for part in PARTS:
            ms = [p[part][0] if part in p else 0.0 for _, p in rows]
            calls = sum(p[part][1] for _, p in rows if part in p)
            if calls:
                parts[part] = {"ms_median": float(np.median(ms)), "calls_per_pass": calls / n}
        out[kind] = {"passes": n, "total_ms": [float(t) for t, _ in rows], "parts": parts}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    ap.add_argument("--out", default=str(HERE / "results" / "correction_profile.json"))
    args = ap.parse_args()

    from shaping.controller import threads

    threads.configure()
    import numpy as np

    prof = Profile()
    instrument(prof)
    from shaping.cell.loading import load_scenario
    from shaping.closed_loop import run_shaping

    rows = []
    for task in args.tasks:
        prof.passes, prof.columns = [], []
        sc = load_scenario(HERE.parent / "diagrams" / "table4.yaml", task, "{vision: {correction: least_squares}}")
        r = run_shaping(sc, task)
        kinds = summarise(prof.passes)
        rows.append({"task": task, "stop_reason": r["stop_reason"], "iterations": r["iterations"],
                     "final_true_error_m": r["final_true_error_m"], "correc_ms": 1e3 * r["stages_s"]["CORREC"],
                     "kinds": kinds, "design_columns": list(prof.columns)})
        print(f"\n{task}: {r['stop_reason']} after {r['iterations']} measurements, CORREC "
              f"{1e3 * r['stages_s']['CORREC']:.1f} ms (the median of the passes that built no new model)")
        print(f"{'kind':>16} {'passes':>6} {'median ms':>9}  " + "  ".join(f"{p.strip('. '):>12}" for p in PARTS))
        for kind, k in kinds.items():
            cells = []
            for part in PARTS:
                v = k["parts"].get(part)
                cells.append(f"{v['ms_median']:5.1f} x{v['calls_per_pass']:4.1f}" if v else f"{'-':>12}")
            print(f"{kind:>16} {k['passes']:6d} {np.median(k['total_ms']):9.1f}  " + "  ".join(cells))
        print(f"sensitivity columns per call: {prof.columns}")
    res = {**provenance(), "parts": list(PARTS), "tasks": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    os.environ.setdefault("SHAPING_NUMERIC_THREADS", "1")
    main()
