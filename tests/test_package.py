"""The package as a user installs it: a wheel built from this checkout,
installed in a fresh virtual environment, runs the demo from a folder that
is not the checkout, with every console command there.

The fresh environment takes the dependencies (Drake, Open3D, ...) from
this one through a .pth line rather than downloading them again (over a
gigabyte, minutes per CI run): what is tested is the wheel's own content,
its package data (models, scenarios) and its entry points."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
COMMANDS = ("shaping-run", "shaping-teach", "shaping-evaluate", "shaping-sim-server", "shaping-calibrate")


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp / "dist"), str(ROOT)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    (wheel,) = (tmp / "dist").glob("shaping-*.whl")
    venv = tmp / "fresh"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    (site / "_shaping_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")  # this env's dependencies
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", str(wheel)], capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    return venv, wheel


def test_the_wheel_carries_the_models_and_the_scenarios(installed):
    import zipfile

    _, wheel = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in ("shaping/models/package.xml", "shaping/models/iiwa14.sdf", "shaping/models/two_iiwa_green_grippers.dmd.yaml",
              "shaping/diagrams/shaping.yaml", "shaping/diagrams/table4.yaml", "shaping/run.py"):
        assert f in names, f
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry).decode()
    for c in COMMANDS:
        assert f"{c} = " in text


def test_the_installed_commands_run_the_demo_from_any_folder(installed, tmp_path):
    venv, _ = installed
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    where = subprocess.run([str(venv / "bin" / "python"), "-c", "import shaping; print(shaping.__file__)"],
                           capture_output=True, text=True, cwd=tmp_path, env=env, check=True).stdout
    assert str(venv) in where and str(ROOT) not in where  # the installed package, not the checkout
    for c in COMMANDS:
        r = subprocess.run([str(venv / "bin" / c), "--help"], capture_output=True, text=True, cwd=tmp_path, env=env,
                           timeout=120)
        assert r.returncode == 0 and "usage:" in r.stdout, (c, r.stdout, r.stderr)
    r = subprocess.run([str(venv / "bin" / "shaping-run"), "--no-meshcat", "--scenario_text",
                        "{controller: {max_iterations: 3}}", "--report", "r.json", "--html", "run.html"],
                       capture_output=True, text=True, cwd=tmp_path, env=env, timeout=600)
    assert r.returncode in (0, 3), r.stdout + r.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["scenario"] == "sponge_bend_z" and report["iterations"] >= 1  # the packaged default scenario
    assert (tmp_path / "out" / "camera.png").stat().st_size > 10_000
    assert (tmp_path / "run.html").stat().st_size > 100_000
