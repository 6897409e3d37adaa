import os
import tempfile

import pytest

# Generated meshes are cached per test session, outside the repository.
os.environ.setdefault("SHAPING_CACHE_DIR", os.path.join(tempfile.gettempdir(), "shaping-test-cache"))


@pytest.fixture(scope="session")
def default_station():
    from shaping.config import Scenario
    from shaping.station import MakeStation

    return MakeStation(Scenario())
