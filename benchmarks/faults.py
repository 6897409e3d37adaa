#!/usr/bin/env python3
"""The fault-injection table: every fault of shaping.faults run
through the loop, with what was checked.

    python benchmarks/faults.py

Columns: fault, stop reason (one of those the fault names), QP commands checked (every tick, against the
robot's hard position and velocity limits), NaN / out-of-limit commands,
the least margin of a command to the hard position limits, success, true
success (ground truth), the final true error and `ok` (every check held, and
the row differs from `none`'s: the fault injected something). Writes
benchmarks/results/faults.json.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from provenance import provenance

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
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
    out = {"benchmark": "faults", "date": time.strftime("%Y-%m-%d"),
           **provenance(),
           "rows": rows, "all_ok": all(r["ok"] for r in rows)}
    path = ROOT / "benchmarks" / "results" / "faults.json"
    path.write_text(json.dumps(strict_json(out), indent=2) + "\n")
    print(f"all checks held: {out['all_ok']}\nwrote {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
