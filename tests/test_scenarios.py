"""Every scenario file in diagrams/ builds and runs a short simulation:
scripted ones play 0.3 s, shaping ones run two servo iterations."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from shaping.cell.loading import load_scenario
from shaping.closed_loop import run_shaping
from shaping.scripted import run_scripted

DIAGRAMS = Path(__file__).resolve().parent.parent / "diagrams"
CASES = [(f.name, name) for f in sorted(DIAGRAMS.glob("*.yaml")) for name in yaml.safe_load(f.read_text())]


def test_there_are_scenarios():
    assert len(CASES) >= 5


@pytest.mark.parametrize("file, name", CASES)
def test_scenario_smoke(file, name):
    scenario = load_scenario(DIAGRAMS / file, name)
    if scenario.target is not None:
        scenario.controller.max_iterations = 2
        report = run_shaping(scenario, name)
        assert report["stop_reason"] in ("max_iterations", "converged"), report["stop_reason"]
        assert report["estimated_error_m"][-1] < report["estimated_error_m"][0]
        assert report["min_joint_limit_margin_rad"] > 0
        return
    report = run_scripted(scenario, name, duration=0.3)
    assert report["sim_time_s"] == pytest.approx(0.3)
    assert report["grasp_tracking_error_max_m"] < 0.002
    for side in ("left", "right"):
        assert report["arm_tracking_error_max_rad"][side] < 0.05
    assert np.isfinite(report["object_max_displacement_m"])
