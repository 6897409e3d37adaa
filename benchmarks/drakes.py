#!/usr/bin/env python3
"""The two Drakes side by side (issue 25): `fem_speed.py` and
`controller_rate.py` run under each interpreter in turn, in one run on one
machine, alternating so that the machine's load falls on both alike.

    python benchmarks/drakes.py --pythons .venv/bin/python /path/to/py312/bin/python [--repeats 2]

Each interpreter runs this checkout's code (PYTHONPATH). Per run: the FEM's
control-step and cold solve times and Drake's own deformable simulation to
the same equilibrium (fem_speed, 579 nodes), and the controller's time per
camera frame with its stages (controller_rate, 579 nodes, one thread, a
busy neighbour). Prints the table of medians per Drake and writes
benchmarks/results/drakes.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from provenance import provenance

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def _versions(python: str) -> dict:
    code = ("import sys, json; from importlib.metadata import version; "
            "print(json.dumps({'python': sys.version.split()[0], 'drake': version('drake'), "
            "'numpy': version('numpy'), 'open3d': version('open3d')}))")
    return json.loads(subprocess.run([python, "-c", code], capture_output=True, text=True, check=True).stdout)


def _run(python: str, script: str, args: list[str], out: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([python, script, *args, "--out", str(out)], cwd=HERE, env=env, capture_output=True,
                       text=True, timeout=1800)
    if r.returncode != 0:
        raise SystemExit(f"{python} {script} failed:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}")
    return json.loads(out.read_text())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pythons", nargs="+", required=True, help="interpreters, each with its own Drake")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--nodes", type=int, default=579)
    ap.add_argument("--out", default=str(HERE / "results" / "drakes.json"))
    args = ap.parse_args()
    from shaping.progress import Progress

    envs = {p: _versions(p) for p in args.pythons}
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="shaping_drakes_"))
    with Progress(args.repeats * len(args.pythons), "drakes") as bar:
        for rep in range(args.repeats):
            for i, py in enumerate(args.pythons):
                fem = _run(py, "fem_speed.py", ["--nodes", str(args.nodes)], tmp / f"fem_{rep}_{i}.json")["rows"][0]
                ctl = _run(py, "controller_rate.py", ["--threads", "1", "--nodes", str(args.nodes)],
                           tmp / f"ctl_{rep}_{i}.json")["rows"][0]
                rows.append({"repeat": rep, **envs[py], "interpreter": py, "fem_nodes": fem["nodes"],
                             "fem_step_ms": fem["step_ms_median"], "fem_cold_s": fem["cold_fig4_s"],
                             "drake_deformable_s": (fem["drake"] or {}).get("wall_s"),
                             "fem_vs_drake_max_deviation_m": (fem["drake"] or {}).get("max_deviation_m"),
                             "controller_ms_per_frame": ctl["total_ms_median"],
                             "controller_ms_p95": ctl["total_ms_p95"], "controller_stages_ms": ctl["stages_ms_median"]})
                bar.step(f"Drake {envs[py]['drake']} repeat {rep}")
    summary = {}
    for py in args.pythons:
        sel = [r for r in rows if r["interpreter"] == py]
        med = lambda k: float(np.median([r[k] for r in sel if r[k] is not None]))  # noqa: E731
        summary[envs[py]["drake"]] = {"python": envs[py]["python"], "runs": len(sel),
                                      **{k: med(k) for k in ("fem_step_ms", "fem_cold_s", "drake_deformable_s",
                                                             "fem_vs_drake_max_deviation_m",
                                                             "controller_ms_per_frame", "controller_ms_p95")}}
    print(f"{'Drake':>7} {'Python':>7} {'FEM step ms':>11} {'cold s':>7} {'Drake sim s':>11} {'dev mm':>7} "
          f"{'ctrl ms/frame':>13} {'p95':>6}  (medians over {args.repeats} runs, {args.nodes} nodes)")
    for d, s in summary.items():
        print(f"{d:>7} {s['python']:>7} {s['fem_step_ms']:11.1f} {s['fem_cold_s']:7.3f} {s['drake_deformable_s']:11.2f} "
              f"{1e3 * s['fem_vs_drake_max_deviation_m']:7.3f} {s['controller_ms_per_frame']:13.1f} "
              f"{s['controller_ms_p95']:6.1f}")
    out = {"benchmark": "drakes", **provenance(), "summary": summary, "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
