"""A test helper: what numba loads, checked in a fresh process.

Numba loads (or, with a cold cache, compiles) each specialisation of a
compiled loop at its first call, and specialises on its arrays' layout and
on whether they are writable. A system that computes inside a control step
loads its loops when it is built (`warm_up`); these checks say that the
warm-up loaded what a frame then calls."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def assert_warm_up_loads_all(module: str, warm_up: str, exercise: str, must_load: tuple = ()) -> None:
    """In a fresh Python: `module`'s compiled loops have no code yet; after
    the statement `warm_up`, each loop named in `must_load` has some; the
    statements `exercise` (a frame's calls) then load nothing more. The
    exercise sees numpy as np and the module as `mod`."""
    code = (
        "import numpy as np, numba, importlib\n"
        f"mod = importlib.import_module({module!r})\n"
        "loops = {n: f for n, f in vars(mod).items() if isinstance(f, numba.core.registry.CPUDispatcher)}\n"
        "early = [n for n, f in loops.items() if f.signatures]\n"
        "assert not early, ('loaded on import', early)\n"
        f"{warm_up}\n"
        f"missing = [n for n in {tuple(must_load)!r} if not loops[n].signatures]\n"
        "assert not missing, ('not loaded by the warm-up', missing)\n"
        "loaded = {n: len(f.signatures) for n, f in loops.items()}\n"
        f"{exercise}\n"
        "more = {n: len(f.signatures) - loaded[n] for n, f in loops.items() if len(f.signatures) != loaded[n]}\n"
        "assert not more, ('loaded after the warm-up', more)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=str(ROOT))
    assert out.returncode == 0, out.stderr[-2000:]
