import dataclasses
import os
import tempfile

import pytest

# Generated meshes are cached per test session, outside the repository.
os.environ.setdefault("SHAPING_CACHE_DIR", os.path.join(tempfile.gettempdir(), "shaping-test-cache"))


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
