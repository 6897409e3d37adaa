"""The scenario's LCM buses, as both the controller's hardware station and
the simulated robot behind LCM (`shaping.sim.lcm_robot`) open them."""

from __future__ import annotations

from pydrake.lcm import DrakeLcm

from shaping.cell.config import Scenario
from shaping.cell.grasp import ARM


class LcmBusSet:
    """The scenario's LCM buses that the cell uses (Drake's `lcm_buses`,
    `DrakeLcmParams` each): bus name -> DrakeLcm, one per bus, or one given
    DrakeLcm for all (tests, a caller that owns the LCM). Built here, not by
    Drake's `ApplyLcmBusConfig`, because the connection outlives one diagram:
    `HardwareLink.connect` listens on it before the station that runs is
    built, so nothing the robot sent in between is lost."""

    def __init__(self, scenario: Scenario, lcm=None):
        self.users = scenario.used_buses()
        self.listeners = {}  # what listens on the buses for as long as the connection lives (by kind, bus, channel)
        if lcm is not None:
            self.by_bus = {bus: lcm for bus in self.users}
        else:
            self.by_bus = {bus: DrakeLcm(scenario.lcm_buses[bus]) for bus in self.users}

    def __getitem__(self, bus: str):
        return self.by_bus[bus]

    def unique(self) -> list:
        out = []
        for lcm in self.by_bus.values():
            if all(lcm is not o for o in out):
                out.append(lcm)
        return out

    def pump(self, timeout_ms: int) -> None:
        lcms = self.unique()
        for i, lcm in enumerate(lcms):
            lcm.HandleSubscriptions(timeout_ms if i == 0 else 0)

    def describe(self) -> str:
        return ", ".join(f"{bus} {lcm.get_lcm_url()}" for bus, lcm in self.by_bus.items())


def arm_bus(scenario: Scenario, side: str) -> str:
    return scenario.model_drivers[ARM[side]].lcm_bus
