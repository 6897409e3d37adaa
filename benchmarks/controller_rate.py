"""The whole controller iteration against the camera's 33 ms.

A shaping task (default: diagrams/shaping.yaml sponge_bend_z, with D435-like
depth noise) is simulated once and, at every measurement of the servo, the
camera's colour and depth frames and both arms' measured joints are kept.
Those frames are then replayed through the controller's own systems, built
as the loop builds them (`build_shaping_diagram`), in the loop's order and
with the loop's feedback (the correction's memory into the next frame's
estimator and correction):

| stage | what runs |
|---|---|
| perception | `CameraPerception`: segmentation, back-projection, voxel grid |
| fem | `GripperPoses` + `FemShapeEstimator`: the corrected model at the measured poses |
| correction | `CloudCorrection` (cloud filter, ICP, the least-squares fit when it fires) + `ObservedShapeError` |
| sigma | the corrected model's sigma_e (`model_sigma`), read as the servo reads it (`stop_rules.sigma_decides`): where e is under the threshold and the camera's test passed |
| servo | PCA of the window, L^-1, the pose step (`servo.control_step`) |
| qp | one `DualArmDiffIk` tick toward the new goal |

at models of about 135, 367, 579 and 1000 nodes. Rendering and the plant are
not the controller's and are not timed, nor is the perception's
initialisation (the object's hue, found once on the first frame when the
loop's Simulator initialises, before its first control step; 17 ms, which
was timed as part of the first frame until 2026-12). Each configuration runs with one
busy process beside it (a robot PC is never idle) and with the thread
counts of `shaping.controller.threads` (`--threads 1`, the controller's setting) or
the libraries' defaults (`--threads 0`).

    python benchmarks/controller_rate.py                  # both thread settings, all sizes
    python benchmarks/controller_rate.py --threads 1 --nodes 579
    python benchmarks/controller_rate.py --threads 1 --nodes 579 --runs 3   # the README's figure

Prints the table and writes benchmarks/results/controller_rate.json
(`rows[].nodes`, `rows[].threads`, `rows[].total_ms_median`, `rows[].total_ms_p95`,
`rows[].stages_ms_median`; `rows[].reference_ms_median` and
`rows[].total_over_reference_median`: a fixed workload of the libraries'
own code timed before and after each replay, and the frame's median over
it, which the VM's other tenants move about half as much as the
milliseconds (`Reference`); with `--runs N`, `rows[].total_ms_run_medians`: each
run's median, sorted; every sample's total and its correction pass,
`rows[].total_ms` and `rows[].pass_kinds`, and the total's median by the kind
of pass, `rows[].total_ms_by_kind`: a frame where the fit fires pays its
passes, and the task's few measurements make the median turn on how many
fire).

Each replay runs the measurements in their order from the run's start, the
first with no memory, as the loop's first is (until 2026-12 the second
replay's first frame met the memory of the first replay's last, a pose
jump no run makes, and fired the fit: three fired samples of 8, where the
run's 4 measurements fire it once).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import subprocess
import sys
import time
from pathlib import Path

from provenance import provenance

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

STAGES = ("perception", "fem", "correction", "sigma", "servo", "qp")
REFERENCE_PASSES = 15  # passes of the reference workload before the replay, and as many after


def _busy():
    while True:
        pass


class Reference:
    """A fixed workload of the libraries' own code, none of ours: a sparse
    product and a sparse LU solve (scipy), a KD-tree built and asked
    (scipy), a small SVD (LAPACK) and a sort (numpy), about the mix of a
    frame's work (memory-bound sparse passes, neighbour searches, small
    dense algebra). It is timed just before and just after the replay
    (not between frames: its caches would evict the controller's), beside
    the same busy neighbour. The VM's other tenants move a run by up to
    1.8x within an hour, and two machines that a VM names alike differ by
    as much; the frame's median over the reference's moves about half as
    much (three runs in one busy quarter hour: 17.9-21.6 ms, 3.42-3.79;
    timed between the frames, four runs gave 16.8-21.8 and 3.30-3.80),
    so it is what compares runs of other hours and machines: a change of
    ours moves the ratio, the VM mostly the milliseconds."""

    def __init__(self):
        import numpy as np
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        rng = np.random.default_rng(0)
        n = 14  # a 3D grid Laplacian of 14^3 = 2744 unknowns (a 565-node model has 1695 dofs)
        lap = sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(n, n))
        eye = sp.identity(n)
        self.A = (sp.kron(sp.kron(lap, eye), eye) + sp.kron(sp.kron(eye, lap), eye)
                  + sp.kron(sp.kron(eye, eye), lap)).tocsc() + 0.1 * sp.identity(n ** 3, format="csc")
        self.lu = spla.splu(self.A)
        self.b = rng.standard_normal(n ** 3)
        self.points = rng.random((3000, 3))
        self.queries = rng.random((1500, 3))
        self.M = rng.standard_normal((200, 40))
        self.values = rng.random(50_000)

    def __call__(self) -> float:
        """One pass of the workload; its time [ms]."""
        import numpy as np
        from scipy.spatial import cKDTree

        t0 = time.perf_counter()
        for _ in range(10):
            self.A @ self.b
        self.lu.solve(self.b)
        cKDTree(self.points).query(self.queries, k=8)
        np.linalg.svd(self.M, full_matrices=False)
        np.sort(self.values)
        return 1e3 * (time.perf_counter() - t0)


def _copy_image(img):
    """A Drake image's own copy (the port's storage is overwritten in place)."""
    import numpy as np

    out = type(img)(img.width(), img.height())
    np.array(out.mutable_data, copy=False)[:] = np.array(img.data, copy=False)
    return out


def record(scenario, max_frames: int):
    """Simulates the task once; the frames and joints at each measurement."""
    import numpy as np
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import EventStatus

    from shaping.closed_loop import build_shaping_diagram
    from shaping.cell.poses import SIDES

    s = build_shaping_diagram(scenario)
    sim = Simulator(s.diagram)
    root = sim.get_mutable_context()
    st_ctx = s.station_system.GetMyContextFromRoot(root)
    servo_ctx = s.servo.GetMyContextFromRoot(root)
    cam = scenario.camera.name
    frames = []

    def monitor(context):
        state = s.servo.GetOutputPort("servo_state").Eval(servo_ctx)
        if len(frames) < len(state.log.estimated_error_m) and len(frames) < max_frames:
            rgb = s.station_system.GetOutputPort(f"{cam}.rgb_image").Eval(st_ctx)
            depth = s.station_system.GetOutputPort(f"{cam}.depth_image").Eval(st_ctx)
            q = [np.array(s.station_system.GetOutputPort(f"iiwa_{side}.position_measured").Eval(st_ctx))
                 for side in SIDES]
            frames.append((_copy_image(rgb), _copy_image(depth), q))
        if state.phase == "stopped" or len(frames) >= max_frames:
            return EventStatus.ReachedTermination(s.servo, "done")
        return EventStatus.DidNothing()

    sim.set_monitor(monitor)
    sim.Initialize()
    sim.AdvanceTo(60.0)
    return frames


def replay(scenario, frames, repeats: int = 1):
    """Per-frame stage times [ms] of the controller's systems on the frames."""
    import numpy as np

    from shaping.closed_loop import build_shaping_diagram
    from shaping.cell.poses import SIDES, apply_pose_step, bound_step
    from shaping.controller.servo import control_step
    from shaping.controller.stop_rules import sigma_decides

    s = build_shaping_diagram(scenario)
    cfg = scenario.controller
    poses, est, icp, per, obs = None, s.estimator, s.correction, s.perception, s.observed
    from shaping.controller.estimator import GripperPoses

    poses = GripperPoses(s.cell.arms_plant)
    c_per, c_pose, c_est, c_icp, c_obs = (x.CreateDefaultContext() for x in (per, poses, est, icp, obs))
    window = s.servo.GetOutputPort("servo_state").Eval(s.servo.CreateDefaultContext()).window
    gains = np.broadcast_to(np.asarray(cfg.gains, float), (cfg.num_features,))
    times = {k: [] for k in STAGES}
    kinds = []  # each sample's correction pass ("not fired", "material", ...: CorrectionResult.pass_kind)
    first = True
    for _ in range(repeats):
        # each replay runs the measurements in their order from the run's start, with no memory: the first
        # frame as the loop's first (until 2026-12 the second replay's first frame met the memory of the
        # first replay's last, a pose jump no run makes, and fired the fit)
        memory = None
        for rgb, depth, q in frames:
            # the frame into the perception's inputs, untimed: FixValue copies the 1.2 MB image (0.5 ms),
            # where the loop's connected port hands over the camera's output by reference
            per.get_input_port(0).FixValue(c_per, rgb)
            per.get_input_port(1).FixValue(c_per, depth)
            if first:  # the object's hue, found on the first frame as in the loop: at the diagram's
                # initialisation (Simulator.Initialize, before the first control step), not in a frame
                per.ExecuteInitializationEvents(c_per)
                first = False
            t0 = time.perf_counter()
            cloud = per.GetOutputPort("point_cloud_W").Eval(c_per)
            t1 = time.perf_counter()
            for side, qs in zip(SIDES, q):
                poses.GetInputPort(f"iiwa_{side}.position_measured").FixValue(c_pose, qs)
            X = {side: poses.GetOutputPort(f"X_WG_{side}").Eval(c_pose) for side in SIDES}
            for side in SIDES:
                est.GetInputPort(f"X_WG_{side}").FixValue(c_est, X[side])
            if memory is not None and scenario.vision.correction == "least_squares":
                est.GetInputPort("correction").FixValue(c_est, memory)
            est.GetInputPort("warm_start").FixValue(c_est, window.M[:, -1])  # the servo's last shape, as in the loop
            tet = est.GetOutputPort("tet_positions").Eval(c_est)
            applied = est.GetOutputPort("correction_applied").Eval(c_est)
            t2 = time.perf_counter()
            icp.GetInputPort("tet_positions").FixValue(c_icp, tet)
            for side in SIDES:
                icp.GetInputPort(f"X_WG_{side}").FixValue(c_icp, X[side])
            icp.GetInputPort("point_cloud_W").FixValue(c_icp, cloud)
            if memory is not None:
                icp.GetInputPort("memory").FixValue(c_icp, memory)
            icp.GetInputPort("correction_applied").FixValue(c_icp, applied)
            m = np.asarray(icp.GetOutputPort("corrected_positions").Eval(c_icp)).ravel()
            quality = icp.GetOutputPort("quality").Eval(c_icp)
            icp.GetOutputPort("von_mises_element").Eval(c_icp)
            memory = icp.GetOutputPort("memory").Eval(c_icp)
            kind = icp.GetOutputPort("result").Eval(c_icp).pass_kind
            obs.GetInputPort("point_cloud_W").FixValue(c_obs, icp.GetOutputPort("object_cloud_W").Eval(c_icp))
            obs.GetInputPort("cloud_neighbourhood").FixValue(
                c_obs, icp.GetOutputPort("object_cloud_neighbourhood").Eval(c_icp))
            rms, coverage, _ = obs.GetOutputPort("observed_error").Eval(c_obs)
            t3a = time.perf_counter()
            # the servo reads sigma_e where it can decide (its own rule): e under the threshold and the
            # camera's test passed
            passed = rms <= s.servo.observed_threshold and coverage >= scenario.vision.min_coverage and quality.explained
            if sigma_decides(float(np.linalg.norm(s.target_mesh.ravel() - m)), passed, True, cfg):
                icp.GetOutputPort("model_sigma").Eval(c_icp)
            t3 = time.perf_counter()
            window.push(m, X)  # the loop slides the window on every measured shape
            p, L_inv = window.model(cfg.num_features)
            dr = control_step(m, s.target_mesh.ravel(), p, L_inv, gains, cfg.interpolation_steps)
            dr = bound_step(dr, cfg.max_step_translation, np.radians(cfg.max_step_rotation_deg))
            goal = apply_pose_step(X, dr)
            t4 = time.perf_counter()
            s.diffik.step(np.concatenate(q), np.zeros(14), goal, 0)
            t5 = time.perf_counter()
            for k, a, b in zip(STAGES, (t0, t1, t2, t3a, t3, t4), (t1, t2, t3a, t3, t4, t5)):
                times[k].append(1e3 * (b - a))
            kinds.append(kind)
    return times, s.cell.model_mesh.num_nodes, kinds


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--nodes", type=int, nargs="+", default=[135, 367, 579, 1000])
    ap.add_argument("--threads", type=int, nargs="+", default=[0, 1],
                    help="numeric threads (shaping.controller.threads): 0 the libraries' defaults, 1 the controller's")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--runs", type=int, default=1,
                    help="measure each configuration this many times, each in a fresh process: the row's median is "
                         "the median of the runs' medians, with their spread")
    ap.add_argument("--no-busy", action="store_true", help="no busy process beside the controller")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=str(HERE / "results" / "controller_rate.json"))
    args = ap.parse_args()
    if args.worker:  # one configuration in a fresh process (thread pools are per process)
        return worker(args)
    rows = []
    busy = None if args.no_busy else multiprocessing.Process(target=_busy, daemon=True)
    if busy:
        busy.start()
    try:
        for threads in args.threads:
            for n in args.nodes:
                env = dict(os.environ, SHAPING_NUMERIC_THREADS=str(threads))
                if threads > 0:
                    env.update(OPENBLAS_NUM_THREADS=str(threads), OMP_NUM_THREADS=str(threads))
                else:
                    for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
                        env.pop(k, None)
                runs = []
                for _ in range(max(args.runs, 1)):
                    out = subprocess.run([sys.executable, __file__, "--worker", "1", "--nodes", str(n),
                                          "--frames", str(args.frames), "--repeats", str(args.repeats)],
                                         capture_output=True, text=True, env=env, timeout=1200)
                    if out.returncode != 0:
                        print(out.stderr[-3000:])
                        raise SystemExit(f"worker failed at {n} nodes, threads {threads}")
                    runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
                row = _combine(runs)
                row.update(threads=threads, busy_neighbour=busy is not None)
                rows.append(row)
                st = row["stages_ms_median"]
                lo, hi = row["total_ms_run_medians"][0], row["total_ms_run_medians"][-1]
                print(f"threads {threads}  nodes {row['nodes']:5d}  total {row['total_ms_median']:7.1f} ms "
                      f"(runs {lo:.1f}-{hi:.1f}, p95 {row['total_ms_p95']:7.1f}, {row['samples']} samples)  "
                      + "  ".join(f"{k} {st[k]:6.1f}" for k in STAGES), flush=True)
                ratio = row["total_over_reference_run_medians"]
                print(f"    over the reference workload ({row['reference_ms_median']:.2f} ms, before and after): "
                      f"{row['total_over_reference_median']:.2f} (runs {ratio[0]:.2f}-{ratio[-1]:.2f})", flush=True)
                print("    by the correction's pass: " + ", ".join(
                    f"{k} {v['median']:.1f} ms ({v['samples']})" for k, v in row["total_ms_by_kind"].items()),
                    flush=True)
    finally:
        if busy:
            busy.terminate()
    res = {**provenance(),
           "task": "sponge_bend_z with depth noise 0.0026 z^2", "goal_ms": 33.0, "stretch_ms": 20.0, "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print(f"wrote {args.out}")


def _combine(runs: list) -> dict:
    """One row of several runs of a configuration: the median of the runs'
    medians (total and per stage), the runs' medians sorted (their spread),
    the largest p95, and the samples in all."""
    import numpy as np

    row = dict(runs[0])
    row["runs"] = len(runs)
    row["total_ms_run_medians"] = sorted(r["total_ms_median"] for r in runs)
    row["total_ms_median"] = float(np.median(row["total_ms_run_medians"]))
    row["total_ms_p95"] = max(r["total_ms_p95"] for r in runs)
    row["samples"] = sum(r["samples"] for r in runs)
    row["stages_ms_median"] = {k: float(np.median([r["stages_ms_median"][k] for r in runs])) for k in STAGES}
    row["stages_ms_p95"] = {k: max(r["stages_ms_p95"][k] for r in runs) for k in STAGES}
    row["reference_ms_median"] = float(np.median([r["reference_ms_median"] for r in runs]))
    row["total_over_reference_run_medians"] = sorted(r["total_over_reference_median"] for r in runs)
    row["total_over_reference_median"] = float(np.median(row["total_over_reference_run_medians"]))
    # every sample of every run with its correction pass: the total's median by kind (a frame where the fit
    # fires pays its passes; where the camera agrees, "not fired", only the fixed part)
    row["total_ms"] = [v for r in runs for v in r["total_ms"]]
    row["pass_kinds"] = [k for r in runs for k in r["pass_kinds"]]
    by = {}
    for v, k in zip(row["total_ms"], row["pass_kinds"]):
        by.setdefault(k, []).append(v)
    row["total_ms_by_kind"] = {k: {"samples": len(v), "median": float(np.median(v))} for k, v in sorted(by.items())}
    return row


def worker(args):
    import numpy as np

    from shaping.controller import threads
    from shaping.cell.loading import load_scenario

    threads.configure()
    n = args.nodes[0]
    text = ("{camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}, model_mesh: {target_nodes: %d}}" % n)
    sc = load_scenario(HERE.parent / "diagrams" / "shaping.yaml", "sponge_bend_z", text)
    frames = record(sc, args.frames)
    ref = Reference()
    ref()  # its first pass pays the imports and the caches
    reference = [ref() for _ in range(REFERENCE_PASSES)]
    times, nodes, kinds = replay(sc, frames, args.repeats)
    reference += [ref() for _ in range(REFERENCE_PASSES)]
    total = np.sum([times[k] for k in STAGES], axis=0)
    row = {"nodes": nodes, "frames": len(frames), "samples": int(len(total)), "total_ms_median": float(np.median(total)),
           "total_ms": [float(v) for v in total], "pass_kinds": kinds,
           "total_ms_p95": float(np.percentile(total, 95)),
           "stages_ms_median": {k: float(np.median(v)) for k, v in times.items()},
           "stages_ms_p95": {k: float(np.percentile(v, 95)) for k, v in times.items()},
           # the fixed workload before and after the replay, and the frames' median over its median
           "reference_ms_median": float(np.median(reference)),
           "total_over_reference_median": float(np.median(total)) / float(np.median(reference))}
    print(json.dumps(row))


if __name__ == "__main__":
    main()
