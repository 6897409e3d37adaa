"""Evaluates methods side by side on a suite of tasks: `shaping-evaluate`.

    shaping-evaluate --suite table4 --methods default model_jacobian broyden open_loop --out out/eval
    shaping-evaluate --suite heldout --count 100 --methods default broyden --out out/heldout100
    shaping-evaluate --suite goals --count 3 --methods default open_loop --out out/goals
    shaping-evaluate --suite my_tasks.yaml --methods default --out out/mine --resume
    shaping-evaluate --suite heldout --count 100 --out out/big --address ray://head:10001

Every (task, method) pair is one Ray task: one run of the closed loop in
simulation, scored on ground truth. Without `--address` Ray runs on this
machine (`ray.init` on `--workers` CPUs, default all cores, bound to
127.0.0.1, no dashboard, no usage reporting), and the runtime is shut down
at the end. With `--address` the pairs go to that Ray cluster, with this
`shaping` package shipped to its nodes (`py_modules`); its dependencies
(Drake, Open3D, ...) must be installed there. Each task asks for one CPU and
runs single-threaded (`shaping.controller.threads`). A method is a product
setting, a scenario overlay on every task (`METHODS`). The task function
(`run_pair`) takes plain data (the task's scenario text and the method's
name) and returns the report's row, nothing global, so any node can run it.

Results stream to `OUT/results.jsonl` as each run ends, one report per line
with its `suite`, `task`, `object` and `method` (flushed and synced: a
crash or a kill loses at most the runs in flight); `--resume` keeps what is
there and runs only the rest. At the end: `OUT/summary.json` (per method:
tasks, true_success, sustained_success (Yu et al.: the true error under the
threshold over the run's last second), claimed, false_successes, missed
claims, final true error median and p90, median iterations and task time
over the kinematic bound; also per object kind) and `OUT/summary.png`.

Exit status: 0 when every run ran (whatever its outcome) and no method
claimed a false success; 3 when a method claimed a false success; 1 when a
run failed with an error (its row says which); 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from shaping.report import strict_json, write_text_atomically
from shaping.suites import SUITES, Task, load_task, suite_tasks

# The methods (product settings) compared: each an overlay on every task.
METHODS = {
    "default": "{}",  # pca_servo: PCA features and the sampled L^-1, the whole cloud's least-squares correction
    "model_jacobian": "{controller: {method: model_jacobian}}",  # Gauss-Newton on the corrected FEM model
    "broyden": "{controller: {method: broyden}}",  # a model-free interaction matrix, rank-one updated
    "open_loop": "{controller: {method: open_loop}}",  # straight to the target poses, judged by the camera
    "paper": "{vision: {correction: paper}}",  # the paper's ICP and slice correction
    "camera_off": "{vision: {enabled: false}}",  # the FEM model alone (never claims: a blind run)
}
# The report's keys each results row keeps (the per-iteration arrays make the rest large).
ROW_KEYS = ("scenario", "object", "success", "true_success", "true_success_sustained", "stop_reason", "stop_detail", "iterations",
            "final_estimated_error_m", "final_observed_error_m", "final_true_error_m", "error_threshold_m",
            "observed_error_threshold_m", "final_sigma_e_m", "task_time_ratio", "sim_time_s", "wall_time_s",
            "estimated_error_m", "observed_error_m", "true_error_m")
EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT, EXIT_FALSE_SUCCESS = 0, 1, 2, 3
# Runs one worker process makes before Ray replaces it (RayPairs): a fresh one costs its imports (about 3 s)
RUNS_PER_WORKER = 20


def run_pair(task: dict, method: str) -> dict:
    """Runs one task (a `Task` as a dict) with one method; returns its row:
    the report's main keys, the task, the method and the scenario text that
    ran. An error is a row with `error` (the run is not lost silently)."""
    from shaping.controller import threads

    threads.configure()
    from shaping.closed_loop import run_shaping

    t = Task(**task)
    row = {"suite": t.suite, "task": t.name, "object": t.object, "method": method}
    t0 = time.perf_counter()
    try:
        scenario, setup, text = load_task(t, METHODS[method])
        report = run_shaping(scenario, t.name, setup=setup, progress=False)
        row.update({k: report[k] for k in ROW_KEYS if k in report}, scenario_text=text)
    except Exception as e:  # one broken task must not take the evaluation with it
        row.update(error=f"{type(e).__name__}: {e}")
    row["worker_wall_s"] = time.perf_counter() - t0
    row["worker_pid"] = os.getpid()
    return strict_json(row)


def shippable(package: Path) -> str:
    """What a Ray cluster's nodes are sent of `shaping` (`py_modules`): the
    package directory as a wheel of it lays it out (its models and scenario
    files inside it: in a checkout they sit beside it, mapped in by
    pyproject). Not the wheel itself: Ray pip-installs a shipped wheel with
    its dependencies, which fetches Drake and Open3D from the index on every
    node (a minute per node here, and a failure on a node without the
    internet), where the nodes have them already."""
    root = package.parent
    if not ((root / "pyproject.toml").is_file() and (root / "models").is_dir()):
        return str(package)  # installed: already laid out so
    import subprocess
    import tempfile
    import zipfile

    out = Path(tempfile.mkdtemp(prefix="shaping_ship_"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(root)],
                       capture_output=True, text=True)
    wheels = list(out.glob("shaping-*.whl"))
    if r.returncode or not wheels:
        raise RuntimeError(f"building the package to ship to the cluster failed: {r.stderr[-500:]}")
    with zipfile.ZipFile(wheels[0]) as z:
        z.extractall(out / "unpacked", [n for n in z.namelist() if n.startswith("shaping/")])
    return str(out / "unpacked" / "shaping")


class RayPairs:
    """The (task, method) pairs as Ray tasks (module doc): a context that
    starts Ray on this machine (or joins `address`), and `results(pairs)`,
    each pair's row as it ends. A task that dies (its worker killed, out of
    memory) is an error row, not a lost one; on leaving, what is still
    running is cancelled, and a Ray started here is shut down."""

    def __init__(self, workers: int, address: str | None = None, ship: bool = True,
                 runs_per_worker: int = RUNS_PER_WORKER):
        self.workers, self.address, self.ship = workers, address, ship
        self.runs_per_worker = runs_per_worker
        self._ray = self._remote = None
        self._pending: list = []
        self._shipped: str | None = None

    def __enter__(self) -> "RayPairs":
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # before Ray is imported: no usage reporting
        try:
            import ray
        except ImportError:
            raise SystemExit("error: shaping-evaluate runs on Ray, which is not installed: "
                             "pip install 'shaping[eval]' (or pip install ray)") from None

        package = Path(__file__).resolve().parent
        threads = {"SHAPING_NUMERIC_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                   "MKL_NUM_THREADS": "1", "RAY_USAGE_STATS_ENABLED": "0"}
        if self.address:  # a cluster: ship this package to its nodes
            if self.ship:
                self._shipped = shippable(package)
            env = {"env_vars": threads, **({"py_modules": [self._shipped]} if self.ship else {})}
            ray.init(address=self.address, runtime_env=env, log_to_driver=False)
        else:  # this machine only: its loopback, no dashboard; workers import shaping from where we did
            path = os.pathsep.join(p for p in (str(package.parent), os.environ.get("PYTHONPATH", "")) if p)
            # address="local": a new Ray of our own, never a cluster some other `ray start` left recorded
            # in /tmp/ray/ray_current_cluster (seen: a stale one from a stopped head made ray.init join it)
            ray.init(address="local", num_cpus=self.workers, include_dashboard=False, _node_ip_address="127.0.0.1",
                     runtime_env={"env_vars": {**threads, "PYTHONPATH": path}}, log_to_driver=False,
                     configure_logging=False)
        self._ray = ray
        # a worker process is replaced after runs_per_worker runs: a run's whole diagram stays alive in it
        # (pydrake: a Python LeafSystem's bound-method event callbacks make a cycle through C++ that the
        # collector cannot see, Drake #23930; measured 50-75 MB a run, 4.9 GB after 60 held-out runs),
        # and that must not pile up over a long evaluation
        self._remote = ray.remote(num_cpus=1, max_retries=0, max_calls=self.runs_per_worker)(run_pair)
        return self

    def results(self, pairs: list[tuple[dict, str]]):
        ray = self._ray
        refs = {self._remote.remote(task, method): (task, method) for task, method in pairs}
        self._pending = list(refs)
        while self._pending:
            done, self._pending = ray.wait(self._pending, num_returns=1)
            ref = done[0]
            try:
                yield ray.get(ref)
            except (ray.exceptions.RayError, ray.exceptions.RayTaskError) as e:
                task, method = refs[ref]
                yield strict_json({"suite": task["suite"], "task": task["name"], "object": task["object"],
                                   "method": method, "error": f"{type(e).__name__}: {str(e).splitlines()[0]}"})

    def __exit__(self, *exc) -> None:
        ray = self._ray
        if ray is None:
            return
        for ref in self._pending:
            ray.cancel(ref, force=True)
        ray.shutdown()
        if self._shipped and "shaping_ship_" in self._shipped:  # the copy built to ship (shippable)
            import shutil

            shutil.rmtree(Path(self._shipped).parents[1], ignore_errors=True)


def read_rows(path: Path) -> list[dict]:
    """The complete rows of a results file; a line cut short by a kill is dropped."""
    rows = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(row, dict) and "task" in row and "method" in row:
                rows.append(row)
    return rows


def _summary_of(rows: list[dict]) -> dict:
    ran = [r for r in rows if "error" not in r]
    true_e = [r["final_true_error_m"] for r in ran if r.get("final_true_error_m") is not None]
    ratio = [r["task_time_ratio"] for r in ran if r.get("task_time_ratio") is not None]
    return {
        "tasks": len(rows), "errors": len(rows) - len(ran),
        "true_success": sum(bool(r.get("true_success")) for r in ran),
        "sustained_success": sum(bool(r.get("true_success_sustained")) for r in ran),  # Yu et al.'s measure
        "claimed": sum(bool(r.get("success")) for r in ran),
        "false_successes": sum(bool(r.get("success")) and not r.get("true_success") for r in ran),
        "missed_claims": sum(bool(r.get("true_success")) and not r.get("success") for r in ran),
        "final_true_error_median_m": float(np.median(true_e)) if true_e else None,
        "final_true_error_p90_m": float(np.percentile(true_e, 90)) if true_e else None,
        "iterations_median": float(np.median([r["iterations"] for r in ran])) if ran else None,
        "task_time_ratio_median": float(np.median(ratio)) if ratio else None,
    }


def summarize(rows: list[dict], order: list[str] | None = None) -> dict:
    """`methods: {name: {...counts..., by_object: {kind: {...}}}}` from the
    rows, the methods in `order` (default: as they first appear)."""
    out = {}
    seen = list(dict.fromkeys(r["method"] for r in rows))
    for m in [m for m in (order or []) if m in seen] + [m for m in seen if m not in (order or [])]:
        sel = [r for r in rows if r["method"] == m]
        s = _summary_of(sel)
        s["by_object"] = {o: _summary_of([r for r in sel if r["object"] == o])
                          for o in dict.fromkeys(r["object"] for r in sel)}
        out[m] = s
    return {"methods": out}


def save_summary_png(rows: list[dict], summary: dict, path: Path) -> None:
    """True success rate per method and object kind (bars) and the final
    true error per method (box plots)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(summary["methods"])
    objects = list(dict.fromkeys(r["object"] for r in rows))
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    w = 0.8 / max(len(objects), 1)
    for j, o in enumerate(objects):
        rates = []
        for m in methods:
            s = summary["methods"][m]["by_object"].get(o)
            rates.append(s["true_success"] / s["tasks"] if s and s["tasks"] else 0.0)
        a.bar(np.arange(len(methods)) + (j - (len(objects) - 1) / 2) * w, rates, w, label=o)
    # the methods' names are long beside each other: slanted, they do not run together
    a.set_xticks(range(len(methods)), methods, rotation=25, ha="right")
    a.set_ylim(0, 1.05)
    a.set_ylabel("true success rate")
    a.legend(fontsize=8)
    data = [[r["final_true_error_m"] for r in rows if r["method"] == m and r.get("final_true_error_m") is not None]
            for m in methods]
    b.boxplot([d if d else [np.nan] for d in data])
    b.set_xticks(range(1, len(methods) + 1), methods, rotation=25, ha="right")
    b.set_ylabel("final true error [m]")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", required=True, help=f"{', '.join(SUITES)}, or a YAML file of named scenario overlays")
    ap.add_argument("--count", type=int, default=None,
                    help="heldout: tasks per object kind (default 10); others: at most this many tasks")
    ap.add_argument("--first", type=int, default=0, help="skip the suite's first tasks (heldout: the first index)")
    ap.add_argument("--methods", nargs="+", default=["default"], help=f"of {', '.join(METHODS)}")
    ap.add_argument("--out", required=True, help="folder for results.jsonl, summary.json, summary.png")
    ap.add_argument("--resume", action="store_true", help="keep the rows in OUT/results.jsonl, run only the rest")
    ap.add_argument("--workers", type=int, default=max(1, os.cpu_count() or 1),
                    help="this machine's CPUs for Ray: runs in parallel, each single-threaded (default: the cores)")
    ap.add_argument("--address", default=None,
                    help="an existing Ray cluster's address (ray://host:10001, or auto); default: Ray on this machine")
    ap.add_argument("--runs-per-worker", type=int, default=RUNS_PER_WORKER,
                    help="runs one worker process makes before it is replaced (its memory freed)")
    ap.add_argument("--no-ship", dest="ship", action="store_false",
                    help="with --address: the nodes import their own installed shaping (of this version); "
                         "default: this checkout is built into a wheel and shipped to them")
    args = ap.parse_args(argv)
    unknown = [m for m in args.methods if m not in METHODS]
    if unknown:
        print(f"error: unknown method(s) {unknown}; known: {', '.join(METHODS)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.count is not None and not 1 <= args.count <= 10_000:
        print(f"error: --count must be in [1, 10000], got {args.count}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not 1 <= args.runs_per_worker <= 10_000:
        print(f"error: --runs-per-worker must be in [1, 10000], got {args.runs_per_worker}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not 1 <= args.workers <= 256:
        print(f"error: --workers must be in [1, 256], got {args.workers}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        tasks = suite_tasks(args.suite, args.count, args.first)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not tasks:
        print(f"error: suite {args.suite!r} has no tasks (--first {args.first}, --count {args.count})",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    out = Path(args.out)
    results = out / "results.jsonl"
    try:
        out.mkdir(parents=True, exist_ok=True)
        if results.exists() and not args.resume:
            print(f"error: {results} exists: --resume to go on with it, or another --out", file=sys.stderr)
            return EXIT_BAD_INPUT
        kept = [r for r in read_rows(results) if "error" not in r]  # errors run again
        write_text_atomically(results, "".join(json.dumps(r) + "\n" for r in kept))
    except OSError as e:
        print(f"error: cannot write to {out}: {e.strerror or e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    done = {(r["suite"], r["task"], r["method"]) for r in kept}
    todo = [(t, m) for t in tasks for m in args.methods if (t.suite, t.name, m) not in done]
    where = args.address or f"Ray on this machine, {min(args.workers, max(len(todo), 1))} CPUs"
    print(f"{len(tasks)} tasks x {len(args.methods)} methods: {len(done)} done, {len(todo)} to run on {where} "
          f"-> {results}", flush=True)

    from shaping.progress import Progress

    rows = list(kept)
    interrupted = False
    try:
        with open(results, "a") as f, Progress(len(todo), "evaluate") as bar:
            if todo:
                with RayPairs(min(args.workers, len(todo)), args.address, args.ship, args.runs_per_worker) as runner:
                    for row in runner.results([(t.as_dict(), m) for t, m in todo]):
                        f.write(json.dumps(row) + "\n")
                        f.flush()
                        os.fsync(f.fileno())
                        rows.append(row)
                        what = row.get("error") or f"{row['stop_reason']}, true e {row.get('final_true_error_m')}"
                        bar.step(f"{row['task']} / {row['method']}: {what}")
    except KeyboardInterrupt:
        interrupted = True
        print("interrupted: the finished runs are in the results; --resume runs the rest", file=sys.stderr)
    except ConnectionError as e:
        print(f"error: cannot reach the Ray cluster at {args.address}: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    selected = {(t.suite, t.name) for t in tasks}
    rows = [r for r in rows if (r["suite"], r["task"]) in selected and r["method"] in args.methods]
    summary = {"suite": args.suite, "count": args.count, "first": args.first, "methods_run": args.methods,
               "complete": not interrupted and len(rows) == len(tasks) * len(args.methods),
               **summarize(rows, args.methods)}
    write_text_atomically(out / "summary.json", json.dumps(strict_json(summary), indent=1) + "\n")
    save_summary_png(rows, summary, out / "summary.png")
    print(f"{'method':14s} {'tasks':>5} {'true':>5} {'1s':>5} {'claimed':>7} {'false':>5} {'med true e':>10} "
          f"{'p90':>7} {'time ratio':>10}")
    for m, s in summary["methods"].items():
        med, p90, ratio = (s[k] if s[k] is not None else float("nan") for k in (
            "final_true_error_median_m", "final_true_error_p90_m", "task_time_ratio_median"))
        print(f"{m:14s} {s['tasks']:5d} {s['true_success']:5d} {s['sustained_success']:5d} {s['claimed']:7d} "
              f"{s['false_successes']:5d} {med:10.4f} {p90:7.4f} {ratio:10.2f}")
    print("(true: the final true error under the threshold; 1s: under it over the run's last second, Yu et al.)")
    print(f"summary: {out / 'summary.json'}, {out / 'summary.png'}")
    if interrupted:
        return EXIT_OK
    if any(s["false_successes"] for s in summary["methods"].values()):
        return EXIT_FALSE_SUCCESS
    if any(s["errors"] for s in summary["methods"].values()):
        return EXIT_ERROR
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
