"""What a camera's 16-bit millimetre depth does to the controller, and what
`camera.depth_16u_rounding` undoes.

Over LCM the depth comes as 16-bit millimetres (or 32-bit metres). Drake's
own camera (`ApplyCameraConfig` publishes `RgbdSensor`'s `depth_image_16u`)
truncates them: Drake's `ConvertDepth32FTo16U` casts the millimetres to an
integer, so every reading is 0-1 mm short of the surface, 0.5 mm on
average. A RealSense driver and `shaping.sim_server` round them. Each
`diagrams/shaping.yaml` task (or `--tasks`) runs in simulation with its
depth image as one of:

* `float`: the renderer's metres, as the simulated camera gives them;
* `drake_16u_as_nearest`: Drake's conversion, read as rounded (the
  default `depth_16u_rounding: nearest`): the cloud sits 0.5 mm toward the
  camera;
* `drake_16u_as_down`: Drake's conversion, read with
  `depth_16u_rounding: down` (half a millimetre added, as `decode_frame`
  does);
* `rounded_16u_as_nearest`: rounded millimetres (`DepthInMillimetres`, what
  `shaping.sim_server` sends), read as rounded.

The frames go through the conversion and the reading the hardware path
applies (`ConvertDepth32FTo16U` or `DepthInMillimetres`, then
`shaping.hardware.frames`' offset), in place of the simulated camera's
depth errors, which are turned off (`depth_noise_std_at_1m` 0, no
dropout) so that the quantisation is the only difference between rows.

    python benchmarks/depth_quantisation.py [--tasks sponge_bend_z ...]

Prints, per task and row, the stop, the iterations, e, the corrected
model's distance from the object (`model_vs_truth`) and the true e, and
writes benchmarks/results/depth_quantisation.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from provenance import provenance

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

ROWS = ("float", "drake_16u_as_nearest", "drake_16u_as_down", "rounded_16u_as_nearest")
DEFAULT_TASKS = ("sponge_bend_z", "sponge_torsion", "sponge_bend_rotation", "noodle_out_of_plane")


def quantiser(row: str):
    """The depth image [m] as the row's sender and reader make it."""
    from pydrake.systems.sensors import ConvertDepth32FTo16U, ImageDepth16U, ImageDepth32F

    from shaping.cell.config import DEPTH_16U_ROUNDING

    def drake_16u(d: np.ndarray) -> np.ndarray:
        h, w = d.shape
        metres, mm = ImageDepth32F(w, h), ImageDepth16U(w, h)
        np.array(metres.mutable_data, copy=False)[:, :, 0] = d
        ConvertDepth32FTo16U(metres, mm)
        return np.array(mm.data, copy=False)[:, :, 0].astype(np.float32)

    def rounded_16u(d: np.ndarray) -> np.ndarray:  # DepthInMillimetres' conversion
        ok = np.isfinite(d) & (d > 0) & (d < 65.5)
        return np.where(ok, np.round(d * 1000.0), 0.0).astype(np.uint16).astype(np.float32)

    def read(mm: np.ndarray, rounding: str) -> np.ndarray:  # shaping.hardware.frames.decode_frame's reading
        mm = mm.copy()
        mm[mm > 0] += np.float32(DEPTH_16U_ROUNDING[rounding])
        return mm * np.float32(1e-3)

    if row == "float":
        return None
    send, rounding = {"drake_16u_as_nearest": (drake_16u, "nearest"), "drake_16u_as_down": (drake_16u, "down"),
                      "rounded_16u_as_nearest": (rounded_16u, "nearest")}[row]
    return lambda d: read(send(d), rounding)


def run(task: str, row: str) -> dict:
    import shaping.sim.camera as sim_camera
    from shaping.cell.loading import load_scenario
    from shaping.closed_loop import run_shaping
    from shaping.scenarios import scenario_path

    q = quantiser(row)
    # the simulated camera's DepthNoise system, with no noise and no dropout, applies the row's conversion: it
    # is in the diagram wherever depth errors are configured, so a noise of 1e-12 m at 1 m keeps it there
    plain = sim_camera.noisy_depth
    sim_camera.noisy_depth = (lambda d, p, rng: q(np.asarray(d, np.float32))) if q is not None else plain
    try:
        sc = load_scenario(scenario_path("shaping.yaml"), task,
                           "{camera: {depth_noise_std_at_1m: 1.0e-12, depth_dropout: 0.0}}")
        rep = run_shaping(sc, task)
    finally:
        sim_camera.noisy_depth = plain

    def last(v):
        return None if not v else (float(v[-1]) if v[-1] is not None else None)

    return {"task": task, "row": row, "stop_reason": rep.stop_reason, "iterations": rep.iterations,
            "success": rep.success, "true_success": rep.true_success,
            "final_estimated_error_m": rep.final_estimated_error_m, "final_sigma_e_m": rep.final_sigma_e_m,
            "final_model_vs_truth_m": last(rep.model_vs_truth_m), "final_true_error_m": rep.final_true_error_m}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    ap.add_argument("--out", default=str(HERE / "results" / "depth_quantisation.json"))
    args = ap.parse_args()
    from shaping.controller import threads

    found = threads.configure()  # the controller's thread counts, before anything is built
    rows = []
    print(f"{'task':24s} {'row':24s} {'stop':>16s} {'it':>3s} {'e':>7s} {'model-truth':>11s} {'true e':>7s}")
    for task in args.tasks:
        for row in ROWS:
            r = run(task, row)
            rows.append(r)
            print(f"{task:24s} {row:24s} {r['stop_reason']:>16s} {r['iterations']:3d} "
                  f"{r['final_estimated_error_m']:7.4f} {r['final_model_vs_truth_m']:11.4f} "
                  f"{r['final_true_error_m']:7.4f}", flush=True)
    summary = {}
    for row in ROWS:
        mine = [r for r in rows if r["row"] == row]
        base = {r["task"]: r for r in rows if r["row"] == "float"}
        summary[row] = {
            "median_model_vs_truth_change_m": float(np.median([r["final_model_vs_truth_m"]
                                                               - base[r["task"]]["final_model_vs_truth_m"]
                                                               for r in mine])),
            "median_true_error_change_m": float(np.median([r["final_true_error_m"]
                                                           - base[r["task"]]["final_true_error_m"] for r in mine])),
            "false_successes": sum(bool(r["success"]) and not r["true_success"] for r in mine)}
    print("\nagainst float depth, median over the tasks [m]:")
    for row, s in summary.items():
        print(f"  {row:24s} model-truth {s['median_model_vs_truth_change_m']:+.4f}  "
              f"true e {s['median_true_error_change_m']:+.4f}  false successes {s['false_successes']}")
    out = {"benchmark": "depth_quantisation", **provenance(), "threads": found, "tasks": args.tasks,
           "rows": rows, "summary": summary}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
