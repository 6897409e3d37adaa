"""The command line, as a user runs it."""

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _run(*args):
    return subprocess.run([sys.executable, str(ROOT / "run_diagram.py"), *args], capture_output=True, text=True,
                          timeout=600)


def test_default_cli_shapes_the_sponge(tmp_path):
    report, png = tmp_path / "r.json", tmp_path / "c.png"
    r = _run("--no-meshcat", "--report", str(report), "--camera_png", str(png))
    assert r.returncode == 0, r.stderr
    data = json.loads(report.read_text())
    assert data["scenario"] == "sponge_bend_z"
    assert data["success"] and data["stop_reason"] == "converged"
    assert data["final_estimated_error_m"] < 0.05 and data["final_true_rms_m"] < 0.005
    for key in ("iterations", "estimated_error_m", "true_error_m", "final_true_error_m", "sim_time_s",
                "wall_time_s", "timing_ms"):
        assert key in data
    # one measurement before each step, one at the end, and one more where a just re-identified material
    # was confirmed in place (`remeasured`)
    measurements = data["iterations"] + 1 + sum(data["remeasured"]) + sum(data["returned"])
    assert len(data["true_error_m"]) == len(data["remeasured"]) == len(data["returned"]) == measurements
    import cv2

    img = cv2.imread(str(png))
    assert img is not None and img.shape == (480, 640, 3)
    # one progress line per measurement, and the plots beside the report
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("iteration")]
    assert len(lines) == measurements
    assert "e " in lines[-1] and "observed" in lines[-1] and "fitness" in lines[-1]
    plots = cv2.imread(str(report.with_suffix(".png")))
    assert plots is not None and plots.shape[1] > 600
    # not a terminal: the run does not wait for Ctrl-C (it returned)
    assert "Meshcat is serving" not in r.stdout


def test_cli_plays_a_scripted_scenario(tmp_path):
    report = tmp_path / "r.json"
    r = _run("--no-meshcat", "--scenario_file", str(ROOT / "diagrams" / "station.yaml"), "--scenario_name",
             "sponge_bend_twist", "--duration", "2.0", "--report", str(report), "--camera_png", "")
    assert r.returncode == 0, r.stderr
    data = json.loads(report.read_text())
    assert data["scenario"] == "sponge_bend_twist" and data["sim_time_s"] == 2.0
    # Two seconds into the demo the sponge is visibly bent.
    assert data["object_max_displacement_m"] > 0.01
    assert data["grasp_tracking_error_max_m"] < 0.002


def test_cli_names_a_bad_key():
    r = _run("--no-meshcat", "--scenario_text", "{objekt: {kind: sponge}}")
    assert r.returncode == 2
    assert "unknown scenario key 'objekt'" in r.stderr


def test_cli_names_a_bad_mesh(tmp_path):
    bad = tmp_path / "bad.vtk"
    bad.write_text("# vtk DataFile Version 3.0\nx\nASCII\nDATASET UNSTRUCTURED_GRID\nPOINTS 2 double\n0 0 0\n")
    r = _run("--no-meshcat", "--scenario_text", f"{{object: {{kind: file, mesh_file: '{bad}'}}}}")
    assert r.returncode == 1
    assert "MeshError" in r.stderr and "bad.vtk" in r.stderr


def test_exit_status_and_report_path_are_checked_first(tmp_path):
    # an unwritable report path fails before the run, naming it
    r = _run("--no-meshcat", "--report", "/proc/no/such/r.json", "--camera_png", "")
    assert r.returncode == 2 and "cannot write the report" in r.stderr
    for flag, what in (("--camera_png", "the camera frame"), ("--plots", "the plots"), ("--html", "the HTML replay")):
        r = _run("--no-meshcat", flag, "/proc/no/such/x.png")  # every output, before anything runs
        assert r.returncode == 2 and f"cannot write {what} to /proc/no/such/x.png" in r.stderr, (flag, r.stderr)
    # a bad duration is refused by argparse
    r = _run("--no-meshcat", "--duration", "nan")
    assert r.returncode == 2 and "duration" in r.stderr
    # a run that ends without success exits 3, with a strict-JSON report and the reason
    report = tmp_path / "r.json"
    r = _run("--no-meshcat", "--scenario_text", "{model_mesh: {target_nodes: 135}, vision: {enabled: false}}",
             "--report", str(report), "--camera_png", "")
    assert r.returncode == 3, r.stderr
    data = json.loads(report.read_text(), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    assert data["stop_reason"] == "model_converged" and not data["success"]


@pytest.mark.parametrize("signum", ["SIGINT", "SIGTERM"])
def test_ctrl_c_holds_and_keeps_the_report(tmp_path, signum):
    """Ctrl-C, or a process manager's SIGTERM, mid-run: the report of what
    ran is kept, even when the process was started with SIGINT ignored (a
    background job of a non-interactive shell). The signal comes once the
    run has printed its second iteration (mid-run, however long the build
    took: a fixed 12 s wait had assumed the build of a loaded machine)."""
    import signal
    import threading

    report = tmp_path / "r.json"
    with open(tmp_path / "stderr.txt", "w") as err_file:
        p = subprocess.Popen([sys.executable, str(ROOT / "run_diagram.py"), "--no-meshcat", "--report", str(report),
                              "--camera_png", "", "--realtime_rate", "0.2",
                              # a target it cannot meet and no stall stop: the signal comes mid-run however fast
                              # the controller is
                              "--scenario_text", "{controller: {error_threshold: 0.001, stall_iterations: 0}}"],
                             stdout=subprocess.PIPE, stderr=err_file, text=True,
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
        mid_run = threading.Event()

        def read():
            for line in p.stdout:
                if line.split()[:2] == ["iteration", "1"]:
                    mid_run.set()

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        try:
            # a run that ends before its second iteration fails here at once, with its words, not after 300 s
            deadline = time.monotonic() + 300
            while not mid_run.wait(0.5):
                assert p.poll() is None, f"the run ended (exit {p.returncode}) before its second iteration: " \
                                         + (tmp_path / "stderr.txt").read_text()[-2000:]
                assert time.monotonic() < deadline, "the run printed no second iteration within 300 s"
            assert p.poll() is None
            p.send_signal(getattr(signal, signum))
            # the run stops at the simulator's next step and writes its report (no scoring hold): seconds
            assert p.wait(timeout=60) == 0, (tmp_path / "stderr.txt").read_text()[-3000:]
        finally:
            if p.poll() is None:
                p.kill()
        reader.join(timeout=30)
    err = (tmp_path / "stderr.txt").read_text()
    assert "Traceback" not in err
    data = json.loads(report.read_text())
    assert data["stop_reason"] == "interrupted" and not data["success"]
