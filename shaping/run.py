"""Runs a shaping scenario on the simulated dual-arm station (or the real
cell with --hardware): the `shaping-run` command; `run_diagram.py` in a
checkout is the same.

    shaping-run                                             # the default demo: bend the sponge
    shaping-run --scenario_name sponge_torsion --report out/report.json --html out/run.html
    shaping-run --scenario_file diagrams/station.yaml --scenario_name noodle_wave
    shaping-run --scenario_text "{controller: {num_samples: 25}}" --no-meshcat
    shaping-run --scenario_name noodle_out_of_plane --reconstruct --no-meshcat   # the model from the camera

A scenario with a `target` is shaped in closed loop: the controller reads
the measured joints, predicts the object's shape with its FEM model, servos
it toward the target (PCA features, data-driven inverse interaction
matrix) and moves both arms through a QP, until the error is below the
threshold or it stops for a stated reason. A scenario with a
`scripted_motion` plays it open loop. Meshcat (localhost) shows the plant's
object (yellow), the controller's estimate (blue wireframe) and the target
(red wireframe); the camera's last frame is saved as a PNG with the target
(red) and estimate (blue) nodes drawn on it. `--html FILE` writes the whole
recorded run as one self-contained HTML page (Drake's Meshcat.StaticHtml):
it opens in a browser with no server, to share.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from shaping.scenarios import scenario_path

DEFAULT_FILE = scenario_path("shaping.yaml")
DEFAULT_NAME = "sponge_bend_z"


EXIT_SUCCESS, EXIT_ERROR, EXIT_BAD_INPUT, EXIT_NOT_REACHED = 0, 1, 2, 3


def _positive_seconds(text: str) -> float:
    v = float(text)
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive, finite number of seconds, got {text}")
    return v


def _check_writable(path: Path) -> None:
    """Fails now, not after the run, if the report cannot be written there."""
    path.parent.mkdir(parents=True, exist_ok=True)
    existed = path.exists()
    with open(path, "a"):
        pass
    if not existed:
        path.unlink()


def save_html(meshcat, path: Path) -> int:
    """The run's Meshcat scene and recorded animation as one self-contained
    HTML file (no server needed to open it); returns its size in bytes."""
    from shaping.report import write_text_atomically

    html = meshcat.StaticHtml()
    write_text_atomically(path, html)
    return len(html)


def _stop_on_signals() -> None:
    """Ctrl-C (SIGINT) and a process manager's stop (SIGTERM) both end a run
    as Ctrl-C does: the arms hold and the report of what ran is kept.
    Installed explicitly: Python keeps SIGINT ignored when the process was
    started with it ignored (a background job of a non-interactive shell,
    some launchers), and a run then went on to its end through a SIGINT."""
    import signal

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, interrupt)


def main(argv=None) -> int:
    """Exit status: 0 the object reached the target (success) or the user
    interrupted the run; 3 the run ended without success (any other stop
    reason, or refused before moving); 2 bad input (scenario, flags, an
    output path that cannot be written, checked before the run); 1 an
    internal error, or an output that could not be written after the run
    (the others are written)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario_file", default=None, help="scenario YAML (default: the packaged shaping.yaml, "
                                                          "diagrams/shaping.yaml in a checkout)")
    ap.add_argument("--scenario_name", default=None, help=f"scenario in the file (default {DEFAULT_NAME})")
    ap.add_argument("--scenario_text", default="{}", help="YAML overlay applied on top of the scenario")
    ap.add_argument("--meshcat", dest="meshcat", action="store_true", default=True, help="show in Meshcat (default)")
    ap.add_argument("--no-meshcat", dest="meshcat", action="store_false")
    ap.add_argument("--duration", type=_positive_seconds, default=None,
                    help="sim seconds (scripted: default the scenario's; shaping: a cap, default generous)")
    ap.add_argument("--report", default=None, help="write a JSON report here")
    ap.add_argument("--camera_png", default="out/camera.png", help="save the camera's last frame here ('' for none)")
    ap.add_argument("--realtime_rate", type=float, default=None,
                    help="target real-time rate (default 1 with Meshcat, else as fast as possible)")
    ap.add_argument("--keep_open", dest="keep_open", action="store_true", default=None,
                    help="keep Meshcat serving after the run until Ctrl-C (default: when run in a terminal)")
    ap.add_argument("--no-keep_open", dest="keep_open", action="store_false")
    ap.add_argument("--plots", default=None,
                    help="PNG of the errors per iteration and stage timings (default: beside the report, else "
                         "out/errors.png; '' for none)")
    ap.add_argument("--html", default=None,
                    help="write the run's Meshcat animation here as one self-contained HTML file (opens with no "
                         "server; works with --no-meshcat too)")
    ap.add_argument("--quiet", action="store_true", help="no progress line per iteration")
    ap.add_argument("--hardware", action="store_true",
                    help="drive the real cell over LCM (the scenario's hardware keys; see README: Running on your robot)")
    ap.add_argument("--lcm_url", default=None, help="with --hardware: the URL of every LCM bus (default the scenario's "
                                                    "lcm_buses)")
    ap.add_argument("--reconstruct", action="store_true",
                    help="only measure the object's model on the camera's first frame and report it")
    ap.add_argument("--pick_target", action="store_true",
                    help="choose the target with Meshcat sliders (stress-coloured preview), then shape it")
    args = ap.parse_args(argv)
    _stop_on_signals()

    from shaping.controller import threads

    threads.configure()  # single-threaded numerics: see shaping/controller/threads.py
    from shaping.cell.config import ScenarioError
    from shaping.cell.loading import load_scenario
    from shaping.closed_loop import run_shaping
    from shaping.report import write_report
    from shaping.scripted import run_scripted
    from shaping.viewer import make_meshcat

    scenario_file = args.scenario_file
    scenario_name = args.scenario_name
    if scenario_file is None:
        scenario_file = DEFAULT_FILE
        scenario_name = scenario_name or DEFAULT_NAME
    try:
        scenario = load_scenario(scenario_file, scenario_name, args.scenario_text)
        if args.hardware or args.lcm_url is not None:
            import dataclasses

            if args.lcm_url is not None and not (args.hardware or scenario.hardware.enabled):
                raise ScenarioError("--lcm_url needs --hardware (or hardware: true in the scenario)")
            scenario = dataclasses.replace(scenario, hardware=dataclasses.replace(scenario.hardware, enabled=True))
            if args.lcm_url is not None:
                scenario = scenario.with_lcm_url(args.lcm_url)
            scenario.check()
    except ScenarioError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    outputs = (("the report", args.report), ("the HTML replay", args.html), ("the camera frame", args.camera_png),
               ("the plots", args.plots))
    for what, path in outputs:  # before the run: a finished run must not lose what it made
        if path:
            try:
                _check_writable(Path(path))
            except OSError as e:
                print(f"error: cannot write {what} to {path}: {e.strerror or e}", file=sys.stderr)
                return EXIT_BAD_INPUT
    meshcat = None
    if args.meshcat or args.html:  # --html records into a Meshcat of its own (localhost) even without a viewer
        meshcat = make_meshcat()
        if args.meshcat:
            print(f"Meshcat: {meshcat.web_url()}", flush=True)
    rate = args.realtime_rate if args.realtime_rate is not None else (1.0 if args.meshcat else 0.0)
    if args.pick_target:
        if not args.meshcat:
            print("error: --pick_target needs Meshcat (drop --no-meshcat)", file=sys.stderr)
            return 2
        from shaping.viewer import frame_meshcat_view

        frame_meshcat_view(meshcat, scenario)  # the preview fills the view, as the run will
        scenario = pick_target(scenario, meshcat)
    png = Path(args.camera_png) if args.camera_png else None
    from shaping.cell.model import CellModelError
    from shaping.controller.reconstruction import ReconstructionError
    from shaping.hardware.errors import HardwareError

    if args.reconstruct:
        return reconstruct_only(scenario, scenario_name or "", meshcat, args.report)
    try:
        if scenario.target is not None:
            if meshcat is not None:
                from shaping.viewer import frame_meshcat_view

                frame_meshcat_view(meshcat, scenario)
            report = run_shaping(scenario, scenario_name or "", meshcat, args.duration, rate, camera_png=png,
                                 progress=not args.quiet)
        else:
            report = run_scripted(scenario, scenario_name or "", meshcat, args.duration, png, rate)
    except KeyboardInterrupt:  # before the loop ran (building): nothing to report
        print("interrupted", file=sys.stderr)
        return EXIT_SUCCESS
    except ReconstructionError as e:  # model_mesh.from_camera: no run starts with a wrong model
        print(f"error: the object's model from the camera: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (CellModelError, HardwareError) as e:  # on hardware, at connect: nothing moved
        print(f"refused before moving: {e}", file=sys.stderr)
        if args.report:  # the refusal is a result too: a report that says so, with the reason
            from shaping.report import refusal_report

            refused_by = "the robot or the camera at connect" if isinstance(e, HardwareError) else "the cell model"
            try:
                write_report(Path(args.report), refusal_report(scenario_name or "", scenario.object.kind,
                                                               scenario.hardware.enabled, refused_by, str(e)))
                print(f"report: {args.report}")
            except OSError as w:
                print(f"error: the report could not be written: {w.strerror or w}", file=sys.stderr)
        return EXIT_NOT_REACHED
    except ScenarioError as e:  # a goal file that cannot be a goal (shaping.cell.goal.GoalError)
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Exception as e:  # a clear one-line error for users; the trace with -X dev
        if sys.flags.dev_mode:
            raise
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return EXIT_ERROR
    if scenario.target is not None:
        keys = ("scenario", "object", "success", "true_success", "stop_reason", "stop_detail", "iterations",
                "iterations_blind", "final_estimated_error_m", "final_observed_error_m",
                "observed_error_threshold_m", "final_true_error_m", "final_true_rms_m", "max_von_mises_pa",
                "sim_time_s", "wall_time_s")
        summary = {k: report[k] for k in keys}
        summary["iteration_ms_median"] = report["timing_ms"]["iteration"]["median"]
    else:
        summary = {k: report[k] for k in ("scenario", "object", "sim_time_s", "wall_time_s", "realtime_factor",
                                          "arm_tracking_error_max_rad", "grasp_tracking_error_max_m",
                                          "object_max_displacement_m")}
    from shaping.report import strict_json

    print(json.dumps(strict_json(summary), indent=1))
    if "camera_png" in report:
        print(f"camera frame: {report['camera_png']}")
    # each output on its own: one that cannot be written (a full disk) does not cost the others
    lost = []

    def output(what: str, write) -> None:
        try:
            print(f"{what}: {write()}")
        except OSError as e:
            lost.append(what)
            print(f"error: {what} could not be written: {e.strerror or e}", file=sys.stderr)

    if args.report:
        output("report", lambda: (write_report(Path(args.report), report), args.report)[1])
    if args.html:
        output("HTML replay", lambda: f"{args.html} ({save_html(meshcat, Path(args.html)) / 1e6:.1f} MB)")
    if scenario.target is not None:
        plots = args.plots
        if plots is None:
            plots = str(Path(args.report).with_suffix(".png")) if args.report else "out/errors.png"
        if plots:
            from shaping.plots import save_plots

            output("plots", lambda: save_plots(report, plots))
    keep_open = args.keep_open
    if keep_open is None:  # a newcomer at a terminal gets time to open the page; scripts and CI do not wait
        keep_open = sys.stdin.isatty() and sys.stdout.isatty()
    if args.meshcat and keep_open:
        print(f"Meshcat is serving the run's replay at {meshcat.web_url()} (use the page's animation "
              "controls to play it again); Ctrl-C to stop.", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
    if lost:
        return EXIT_ERROR
    if scenario.target is not None and not report["success"] and report["stop_reason"] != "interrupted":
        return EXIT_NOT_REACHED
    return EXIT_SUCCESS


def reconstruct_only(scenario, scenario_name: str, meshcat, report_path) -> int:
    """--reconstruct: the object's model from the station's first frame;
    prints and reports `reconstruction` (with the errors against the
    scenario's object: simulation only)."""
    from shaping.controller.camera_model import reconstruct_at_station, reconstruction_report
    from shaping.controller.reconstruction import ReconstructionError
    from shaping.report import strict_json, write_report
    from shaping.cell.model import MakeCellModel
    from shaping.station import MakeStation

    t0 = time.perf_counter()
    station = MakeStation(scenario, meshcat, hardware=False)
    try:
        rec = reconstruct_at_station(station, MakeCellModel(scenario), scenario)
    except ReconstructionError as e:
        print(f"error: the object's model from the camera: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    report = {"scenario": scenario_name, "object": scenario.object.kind,
              "reconstruction": reconstruction_report(rec, scenario), "wall_time_s": time.perf_counter() - t0}
    print(json.dumps(strict_json(report), indent=1))
    if report_path:
        write_report(Path(report_path), report)
        print(f"report: {report_path}")
    return EXIT_SUCCESS


def pick_target(scenario, meshcat):
    """Sliders in Meshcat for both grippers' displacements, with the model's
    predicted shape coloured by stress; returns the scenario with that target."""
    import dataclasses

    from shaping.controller.estimator import FemShapeEstimator
    from shaping.cell.model import MakeCellModel
    from shaping.target_picker import BUTTON, TargetPicker

    cell = MakeCellModel(scenario)
    estimator = FemShapeEstimator(cell.model_mesh, cell.grasp, scenario.estimator_material)
    picker = TargetPicker(meshcat, estimator, cell.grasp, scenario.controller.von_mises_limit)
    print(f"Move the sliders in Meshcat ({meshcat.web_url()}), then press '{BUTTON}'.", flush=True)
    target = picker.wait()
    print(f"target: {target}", flush=True)
    picker.close()
    return dataclasses.replace(scenario, target=target,
                               scripted_motion=dataclasses.replace(scenario.scripted_motion, keyframes=[]))


if __name__ == "__main__":
    sys.exit(main())
