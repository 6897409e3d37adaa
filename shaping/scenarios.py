"""The scenario files that ship with the package (`diagrams/` in a checkout,
`shaping.diagrams` once installed): the commands' defaults find them here,
so an installed `shaping-run` works from any folder."""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def scenario_path(name: str) -> Path:
    """The path of a packaged scenario file, e.g. `scenario_path("shaping.yaml")`."""
    path = Path(str(resources.files("shaping.diagrams") / name))
    if not path.is_file():
        known = sorted(p.name for p in path.parent.glob("*.yaml"))
        raise FileNotFoundError(f"no packaged scenario file {name!r}; the package has {known}")
    return path
