"""The command line, as a user runs it."""

import json
import subprocess
import sys
from pathlib import Path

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
    assert len(data["true_error_m"]) == data["iterations"] + 1
    import cv2

    img = cv2.imread(str(png))
    assert img is not None and img.shape == (480, 640, 3)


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
