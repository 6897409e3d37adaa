import dataclasses
import os
import tempfile

import pytest

# Generated meshes are cached per test session, outside the repository.
os.environ.setdefault("SHAPING_CACHE_DIR", os.path.join(tempfile.gettempdir(), "shaping-test-cache"))

# The suite runs in two xdist workers (pyproject's addopts: `-n 2 --dist
# loadgroup`). The modules that own processes, ports, a browser or the wall
# clock (LCM rehearsals in their network namespaces, Ray, Chromium, a pip
# install, Ctrl-C timing) run one at a time, all in one worker: each then has
# one in-process test beside it, as a robot PC has other work beside the
# controller, and never another of its kind. `-n 0` runs everything in one
# process.
ONE_AT_A_TIME = frozenset({"test_hardware.py", "test_evaluate.py", "test_browser.py", "test_package.py",
                           "test_run_diagram.py"})


@pytest.hookimpl(tryfirst=True)  # before xdist reads the groups
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in ONE_AT_A_TIME:
            item.add_marker(pytest.mark.xdist_group("one_at_a_time"))


@dataclasses.dataclass
class SimCell:
    """A simulated station with what the tests read about it: the
    controller's cell model and the simulation's scoring facts."""

    diagram: object
    cell: object
    scoring: object

    def __getattr__(self, name):  # the cell's and the scoring's facts by name (tests only)
        for part in (self.cell, self.scoring):
            if hasattr(part, name):
                return getattr(part, name)
        raise AttributeError(name)

    def GetInputPort(self, name):
        return self.diagram.GetInputPort(name)

    def GetOutputPort(self, name):
        return self.diagram.GetOutputPort(name)


def make_sim_cell(scenario) -> SimCell:
    from shaping.cell.model import MakeCellModel
    from shaping.sim.scoring import SimScoring
    from shaping.station import MakeStation

    return SimCell(MakeStation(scenario), MakeCellModel(scenario), SimScoring(scenario))


@pytest.fixture(scope="session")
def default_station():
    from shaping.cell.config import Scenario

    return make_sim_cell(Scenario())
