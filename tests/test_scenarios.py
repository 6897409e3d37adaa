"""Every scenario file in diagrams/ builds and runs a short simulation."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from shaping.config import load_scenario
from shaping.run import run_scripted

DIAGRAMS = Path(__file__).resolve().parent.parent / "diagrams"
CASES = [(f.name, name) for f in sorted(DIAGRAMS.glob("*.yaml")) for name in yaml.safe_load(f.read_text())]


def test_there_are_scenarios():
    assert len(CASES) >= 5


@pytest.mark.parametrize("file, name", CASES)
def test_scenario_smoke(file, name):
    scenario = load_scenario(DIAGRAMS / file, name)
    report = run_scripted(scenario, name, duration=0.3)
    assert report["sim_time_s"] == pytest.approx(0.3)
    assert report["grasp_tracking_error_max_m"] < 0.002
    for side in ("left", "right"):
        assert report["arm_tracking_error_max_rad"][side] < 0.05
    assert np.isfinite(report["object_max_displacement_m"])
