"""Evaluation throughput (issue 23): the same suite through `shaping-evaluate`
serially (Ray on 1 CPU), on Ray on this machine's cores, and on a two-node
Ray cluster started here (`ray start --head` and a second `ray start
--address`, one CPU each), with the results compared row by row.

    python benchmarks/throughput.py [--suite table4] [--count 6] [--methods default]

It runs itself in a private network namespace (loopback only: `unshare
--net`, as the LCM tests do), so the cluster reaches nothing outside this
machine. Each cluster node is a `ray start --block` process of ours,
stopped by its process id at the end (never a machine-wide `ray stop`). Prints tasks per
minute for each (the cluster with this checkout shipped as a wheel, and
with its nodes importing this machine's own `shaping`) and whether they agree (same stop reason, claim and
true success per row; final true error within 1 mm), and writes
benchmarks/results/throughput.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from provenance import provenance

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RAY = Path(sys.executable).with_name("ray")
PORT = 6391


def evaluate(out: Path, args, extra: list[str]) -> tuple[float, list[dict]]:
    cmd = [sys.executable, "-m", "shaping.evaluate", "--suite", args.suite, "--count", str(args.count),
           "--methods", *args.methods, "--out", str(out), *extra]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode not in (0, 3):
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines() if line.strip()]
    return wall, sorted(rows, key=lambda r: (r["task"], r["method"]))


def start_node(args_: list[str], env) -> subprocess.Popen:
    return subprocess.Popen([str(RAY), "start", "--block", "--num-cpus=1", "--disable-usage-stats", *args_],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def stop_node(p: subprocess.Popen) -> None:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGTERM)  # `ray start --block` stops its own processes on SIGTERM
        try:
            p.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    # a stopped head leaves its address in Ray's current-cluster file, which a later bare ray.init() would
    # try to join: ours is removed (anyone else's is left alone)
    current = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
    if current.is_file() and current.read_text().strip().endswith(f":{PORT}"):
        current.unlink()


def agree(a: list[dict], b: list[dict]) -> list[str]:
    """Differences between two result sets, row by row."""
    out = []
    if [(r["task"], r["method"]) for r in a] != [(r["task"], r["method"]) for r in b]:
        return ["the rows are not the same pairs"]
    for x, y in zip(a, b):
        for k in ("stop_reason", "success", "true_success"):
            if x.get(k) != y.get(k):
                out.append(f"{x['task']}/{x['method']} {k}: {x.get(k)} vs {y.get(k)}")
        ex, ey = x.get("final_true_error_m"), y.get("final_true_error_m")
        if (ex is None) != (ey is None) or (ex is not None and abs(ex - ey) > 1e-3):
            out.append(f"{x['task']}/{x['method']} final true e {ex} vs {ey}")
    return out


def in_private_network() -> bool:
    """Whether this process sees no network but loopback (a namespace of
    its own): a Ray cluster started here then cannot be reached from, or
    reach, the host's network."""
    names = [p.name for p in Path("/sys/class/net").iterdir()] if Path("/sys/class/net").is_dir() else []
    return names == ["lo"]


def main() -> int:
    if not in_private_network() and os.environ.get("THROUGHPUT_NETNS") != "1":
        # the cluster's nodes talk over the network: run them in a namespace with loopback only
        netns = ROOT / "tests" / "netns.sh"
        os.environ["THROUGHPUT_NETNS"] = "1"
        os.execvp("unshare", ["unshare", "--net", "bash", str(netns), sys.executable, *sys.argv])
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="table4")
    ap.add_argument("--count", type=int, default=6)
    ap.add_argument("--methods", nargs="+", default=["default"])
    ap.add_argument("--out", default=str(HERE / "results" / "throughput.json"))
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="throughput_"))
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    results, walls = {}, {}
    try:
        cores = os.cpu_count() or 1
        walls["serial"], results["serial"] = evaluate(work / "serial", args, ["--workers", "1"])
        walls["ray_local"], results["ray_local"] = evaluate(work / "local", args, ["--workers", str(cores)])
        head = start_node(["--head", f"--port={PORT}", "--node-ip-address=127.0.0.1", "--include-dashboard=false"],
                          env)
        nodes = [head]
        try:
            time.sleep(8)
            nodes.append(start_node([f"--address=127.0.0.1:{PORT}", "--node-ip-address=127.0.0.1"], env))
            time.sleep(8)
            walls["ray_two_nodes"], results["ray_two_nodes"] = evaluate(
                work / "cluster", args, ["--address", f"127.0.0.1:{PORT}"])
            # the same nodes importing this machine's own shaping: what shipping the wheel costs
            walls["ray_two_nodes_no_ship"], results["ray_two_nodes_no_ship"] = evaluate(
                work / "cluster_no_ship", args, ["--address", f"127.0.0.1:{PORT}", "--no-ship"])
        finally:
            for p in reversed(nodes):
                stop_node(p)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    n = len(results["serial"])
    table = {k: {"tasks": n, "wall_s": walls[k], "tasks_per_minute": 60.0 * n / walls[k]} for k in walls}
    diffs = {k: agree(results["serial"], results[k]) for k in results if k != "serial"}
    print(f"{'how':15s} {'tasks':>5} {'wall s':>8} {'tasks/min':>9} {'speed-up':>8}")
    for k, t in table.items():
        print(f"{k:15s} {t['tasks']:5d} {t['wall_s']:8.1f} {t['tasks_per_minute']:9.2f} "
              f"{walls['serial'] / t['wall_s']:8.2f}")
    for k, d in diffs.items():
        print(f"{k} against serial: {'the same results' if not d else '; '.join(d)}")
    Path(args.out).write_text(json.dumps({"provenance": provenance(), "suite": args.suite, "count": args.count,
                                          "methods": args.methods, "cores": os.cpu_count(), "runs": table,
                                          "differences_from_serial": diffs}, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
