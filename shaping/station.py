"""The station hand-off: the cell as a Diagram, simulated or real.

``MakeStation(scenario, meshcat, hardware=...)`` builds the simulated
station (`shaping.sim.station`) or the real cell over LCM
(`shaping.hardware.lcm_station`), with the same ports either way (the
simulation adds ``object.sim_ground_truth_positions``, for scoring only).
It is the one place that knows both: the controller imports neither.
"""

from __future__ import annotations

from pathlib import Path

from pydrake.geometry import Meshcat
from pydrake.systems.framework import Diagram

from shaping.cell.config import Scenario
from shaping.cell.grasp import GraspPlan


def MakeStation(scenario: Scenario, meshcat: Meshcat | None = None, *, hardware: bool | None = None,
                lcm=None, grasp_plan: GraspPlan | None = None, mesh_dir: Path | None = None) -> Diagram:
    """The station diagram for a scenario. `hardware` (default: the
    scenario's `hardware.enabled`) builds it over LCM (`lcm`: a DrakeLcm
    for every bus, or a `shaping.cell.buses.LcmBusSet`; default the
    scenario's `lcm_buses`). In simulation the object is held at
    `grasp_plan` (default: planned from the scenario), and `mesh_dir` is
    where its meshes are written (default a temporary folder); on hardware
    the robot holds it where it does."""
    if scenario.hardware.enabled if hardware is None else hardware:
        from shaping.hardware.lcm_station import MakeLcmStation

        return MakeLcmStation(scenario, meshcat, lcm=lcm)
    from shaping.sim.station import MakeSimulatedStation

    return MakeSimulatedStation(scenario, meshcat, grasp_plan=grasp_plan, mesh_dir=mesh_dir)
