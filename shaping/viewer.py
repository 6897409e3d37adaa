"""Meshcat for a run: bound to localhost, recorded so the replay stays in
the page, and pointed at the object."""

from __future__ import annotations

import time

import numpy as np
from pydrake.geometry import Meshcat, MeshcatParams
from pydrake.systems.analysis import Simulator

from shaping.cell.config import Scenario


def make_meshcat() -> Meshcat:
    """Meshcat bound to localhost only."""
    return Meshcat(MeshcatParams(host="localhost"))


def advance_recorded(simulator: Simulator, meshcat: Meshcat | None, t_final: float, advance=None) -> float:
    """Simulates to t_final (`advance(simulator, t_final)`, default
    AdvanceTo), recording to Meshcat when there is one (the replay stays in
    the page); returns the wall time [s]."""
    if meshcat is not None:
        meshcat.StartRecording(set_visualizations_while_recording=True)
    t0 = time.perf_counter()
    (advance or Simulator.AdvanceTo)(simulator, t_final)
    wall = time.perf_counter() - t0
    if meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
    return wall


def frame_meshcat_view(meshcat: Meshcat, scenario: Scenario) -> None:
    """Points Meshcat's camera at the object, from the front and above,
    close enough that the object, both grippers, the target and the
    estimate fill the view."""
    centre = np.asarray(scenario.object.position, float)
    meshcat.SetCameraPose(centre + np.array([0.5, -0.3, 0.28]), centre)
