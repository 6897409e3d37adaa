"""The field's baselines side by side (issue 23; DESIGN "servo methods"):
every `controller.method` and the camera-off row on the same tasks, through
`shaping-evaluate` (each (task, method) pair a Ray task on this machine).

    python benchmarks/baselines.py [--suites table4 heldout goals] [--count 10]
        [--methods default model_jacobian broyden open_loop camera_off] [--workers 2]
    python benchmarks/baselines.py --markdown goals     # an entry's README table, from the JSON

`--count` is the held-out tasks (or goal shapes, `goals`) per object kind
(sponge, thin convoluted foam, noodle; the 100-goal protocol is `--count
100`; a count other than 10 is an entry and a folder of its own, `heldout100`). Each suite's entry in the JSON keeps its own provenance: a run of
some suites updates theirs and leaves the others as they were. The runs stream to
benchmarks/results/baselines/<suite>/results.jsonl (`--resume` there goes
on with them); the tables are printed and written, with their provenance,
to benchmarks/results/baselines.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from provenance import provenance

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

COLUMNS = ("tasks", "errors", "true_success", "sustained_success", "claimed", "false_successes", "missed_claims",
           "final_true_error_median_m", "final_true_error_p90_m", "iterations_median", "task_time_ratio_median")


def table(summary: dict) -> str:
    head = (f"{'method':14s} {'object':22s} {'tasks':>5} {'true':>5} {'1s':>4} {'claim':>5} {'false':>5} "
            f"{'med e':>7} {'p90 e':>7} {'iters':>5} {'time x':>6}")
    lines = [head]
    for m, s in summary["methods"].items():
        for obj, o in [("all", s), *s["by_object"].items()]:
            f = [o[k] if o[k] is not None else float("nan") for k in COLUMNS]
            lines.append(f"{m:14s} {obj:22s} {f[0]:5d} {f[2]:5d} {f[3]:4d} {f[4]:5d} {f[5]:5d} {f[7]:7.4f} "
                         f"{f[8]:7.4f} {f[9]:5.0f} {f[10]:6.2f}")
    return "\n".join(lines)


def markdown(summary: dict) -> str:
    """The README's table of one suite's summary: per method, true / claimed /
    false successes, Yu et al.'s sustained successes, the final true error's
    median and p90, median iterations and task time over the kinematic
    bound, and true / claimed / false per object kind."""
    methods = summary["methods"]
    objects = list(dict.fromkeys(o for s in methods.values() for o in s["by_object"]))

    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    head = ["method", "tasks", "true / claimed / false", "sustained", "median e", "p90 e", "iterations", "time x",
            *objects]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for m, s in methods.items():
        name = "`default` (pca_servo)" if m == "default" else f"`{m}`"
        per = [f"{o['true_success']} / {o['claimed']} / {o['false_successes']}" if o else "-"
               for o in (s["by_object"].get(k) for k in objects)]
        lines.append("| " + " | ".join([
            name, str(s["tasks"]), f"{s['true_success']} / {s['claimed']} / {s['false_successes']}",
            str(s["sustained_success"]), f(s["final_true_error_median_m"], ".3f"), f(s["final_true_error_p90_m"], ".3f"),
            f(s["iterations_median"], ".0f"), f(s["task_time_ratio_median"], ".2f"), *per]) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suites", nargs="+", default=["table4", "heldout"])
    ap.add_argument("--count", type=int, default=10, help="held-out tasks per object kind")
    ap.add_argument("--methods", nargs="+", default=["default", "model_jacobian", "broyden", "open_loop",
                                                      "camera_off"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--out", default=str(HERE / "results" / "baselines.json"))
    ap.add_argument("--markdown", metavar="ENTRY", default=None,
                    help="print ENTRY's table (a suite of --out, e.g. heldout100) as the README has it; run nothing")
    args = ap.parse_args()
    if args.markdown:
        entry = json.loads(Path(args.out).read_text())["suites"].get(args.markdown)
        if entry is None:
            print(f"error: {args.out} has no entry {args.markdown!r}", file=sys.stderr)
            return 2
        print(markdown(entry))
        return 0
    old = json.loads(Path(args.out).read_text()) if Path(args.out).is_file() else {}
    out = {"provenance": provenance(), "suites": old.get("suites", {})}
    for entry in out["suites"].values():  # a suite from before each kept its own: the file's then
        entry.setdefault("provenance", old.get("provenance"))
        entry.setdefault("count_per_object", old.get("count_per_object"))
        entry.setdefault("methods", old.get("methods"))
    rc = 0
    for suite in args.suites:
        # a held-out set or goal set of another size is an entry of its own (`heldout100`: the 100-goal protocol)
        name = f"{suite}{args.count}" if suite in ("heldout", "goals") and args.count != 10 else suite
        folder = HERE / "results" / "baselines" / name
        cmd = [sys.executable, "-m", "shaping.evaluate", "--suite", suite, "--methods", *args.methods,
               "--out", str(folder), "--workers", str(args.workers)]
        if suite in ("heldout", "goals"):
            cmd += ["--count", str(args.count)]
        if args.resume or (folder / "results.jsonl").exists():
            cmd.append("--resume")
        p = subprocess.run(cmd, cwd=ROOT)
        rc = max(rc, p.returncode)
        summary = json.loads((folder / "summary.json").read_text())
        out["suites"][name] = {"provenance": provenance(), "count_per_object": args.count, "methods": args.methods,
                                "command": " ".join(cmd[1:]), "exit": p.returncode, **summary}
        print(f"\n== {name} ==\n{table(summary)}", flush=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"\n(true: final true error under the threshold; 1s: under it over the last second, Yu et al.; "
          f"time x: task time over the arms' kinematic bound)\nwrote {args.out}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
