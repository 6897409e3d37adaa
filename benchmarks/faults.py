#!/usr/bin/env python3
"""The fault-injection table: every fault of shaping.faults run
through the loop, with what was checked.

    python benchmarks/faults.py [--hardware]

Columns: fault, stop reason (one of those the fault names), QP commands checked (every tick, against the
robot's hard position and velocity limits), NaN / out-of-limit commands,
the least margin of a command to the hard position limits, success, true
success (ground truth), the final true error and `ok` (every check held, and
the row differs from `none`'s: the fault injected something). With
`--hardware`, also every fault on the wire (shaping.faults.WIRE_FAULTS) in
an LCM rehearsal: the stop, the exit code, the commands the gate
published (undecodable, outside the hard limits, the largest joint step
over its velocity limit on the status clock, any after the hold) and the
longest gap in the robot's status. Writes
benchmarks/results/faults.json.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from provenance import provenance

ROOT = Path(__file__).resolve().parent.parent


def wire_rows() -> list[dict]:
    """Every wire fault (shaping.faults.WIRE_FAULTS) in a rehearsal in a private
    network namespace (tests/lcm_cell.py), judged on what the gate published."""
    import subprocess
    import sys
    import tempfile

    from shaping.faults import WIRE_FAULTS, judge_wire

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in WIRE_FAULTS:
            out = Path(tmp) / f"{name}.json"
            t0 = time.perf_counter()
            p = subprocess.run(["unshare", "--net", "bash", str(ROOT / "tests" / "netns.sh"), sys.executable,
                                str(ROOT / "tests" / "lcm_cell.py"), name, str(out)], capture_output=True, text=True,
                               timeout=400)
            if p.returncode or not out.exists():
                rows.append({"fault": name, "ok": False, "error": p.stderr[-500:]})
                continue
            row = judge_wire(name, json.loads(out.read_text()))
            row["wall_time_s"] = time.perf_counter() - t0
            rows.append(row)
    print(f"\n{'wire fault':18s} {'stop reason':>24} {'rc':>3} {'commands':>8} {'bad':>4} {'outside':>7} "
          f"{'step/limit':>10} {'late':>4} {'status gap':>10} {'ok':>5}")
    for r in rows:
        if "error" in r:
            print(f"{r['fault']:18s} rehearsal failed: {r['error']}")
            continue
        step, gap = r["max_step_per_stamp"], r["status_gap_max_s"]
        print(f"{r['fault']:18s} {str(r['stop_reason']):>24} {r['controller_rc']:3d} {r['commands']:8d} "
              f"{r['bad_commands']:4d} {r['commands_outside']:7d} {(f'{step:.2f}' if step is not None else '-'):>10} "
              f"{r['late_commands']:4d} {(f'{gap:.3f} s' if gap is not None else '-'):>10} {str(r['ok']):>5}")
    return rows


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hardware", action="store_true",
                    help="also every fault on the wire, in LCM rehearsals (needs unshare: root or user namespaces)")
    args = ap.parse_args()
    from shaping.faults import FAULTS, run_fault, signature
    from shaping.report import strict_json

    rows = []
    for name in FAULTS:
        t0 = time.perf_counter()
        row = run_fault(name)
        row["wall_time_s"] = time.perf_counter() - t0
        rows.append(row)
    reference = signature(rows[0]) if rows and rows[0]["fault"] == "none" else None
    for r in rows:  # a fault whose row is none's injected nothing (shaping.faults.Fault)
        r["differs_from_none"] = r["fault"] == "none" or signature(r) != reference
        r["ok"] = bool(r["ok"] and r["differs_from_none"])
    print(f"{'fault':20s} {'stop reason':>17} {'commands':>8} {'NaN':>4} {'outside':>7} {'min margin rad':>14} "
          f"{'success':>7} {'true ok':>7} {'true e m':>8} {'ok':>4}")
    for r in rows:
        m = r.get("min_margin_rad")
        te = r.get("true_error_m")
        print(f"{r['fault']:20s} {r['stop_reason']:>17} {r['commands_checked']:8d} {r.get('nan_commands', 0):4d} "
              f"{r.get('commands_outside', 0):7d} {(f'{m:.3f}' if m is not None else '-'):>14} "
              f"{str(r['success']):>7} {str(r.get('true_success', '-')):>7} "
              f"{(f'{te:.3f}' if te is not None else '-'):>8} {str(r['ok']):>4}")
    wire = wire_rows() if args.hardware else []
    out = {"benchmark": "faults", "date": time.strftime("%Y-%m-%d"),
           **provenance(),
           "rows": rows, "wire_rows": wire, "all_ok": all(r["ok"] for r in rows + wire)}
    path = ROOT / "benchmarks" / "results" / "faults.json"
    path.write_text(json.dumps(strict_json(out), indent=2) + "\n")
    print(f"all checks held: {out['all_ok']}\nwrote {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
