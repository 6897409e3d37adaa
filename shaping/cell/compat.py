"""Where the Drakes we support differ, in one place: Drake 1.51 (the newest
wheel for Python 3.11) and Drake 1.58 (Python 3.12+).

What is the same code on both, found while porting (DESIGN: Drake 1.58):
an abstract port or state never holds None (1.58's `AbstractValue.Make(None)`
and `set_value(None)` raise: typed defaults and `NO_MEMORY`); and no Python
LCM handler is pumped by C++ code (1.58's nanobind bindings run it without
the interpreter lock: `shaping.hardware.lcm_station.LcmPump`)."""

from __future__ import annotations


def _drake_version() -> tuple[int, int]:
    from importlib.metadata import PackageNotFoundError, version

    try:
        text = version("drake")
    except PackageNotFoundError:  # a Drake built from source or from a binary package: no pip metadata
        import pydrake

        text = getattr(pydrake, "__version__", "") or "0.0"
    parts = [int(p) for p in text.split(".")[:2] if p.isdigit()]
    return (parts + [0, 0])[0], (parts + [0, 0])[1]


DRAKE_VERSION = _drake_version()

# Drake 1.55+ MeshcatVisualizer draws deformable bodies itself (illustration
# role, its surface moving with the simulation). Before that it skipped them
# and the station drew the plant's object with our DeformableMeshcatVisualizer.
# The estimate and target wireframes are always ours (Drake does not draw
# what is not in the plant).
MESHCAT_DRAWS_DEFORMABLES = DRAKE_VERSION >= (1, 55)
