"""Where a benchmark's figures came from: the machine (CPU model, cores),
the software (Python, Drake), the commit (and whether the tree had
uncommitted changes) and the exact command line. Every benchmark JSON
carries it, so a figure quoted anywhere can be traced to what made it."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_id() -> dict:
    """The CPU's family, model and stepping numbers and its clock [MHz], as
    /proc/cpuinfo gives them: a VM's model name hides the part ("AMD EPYC"
    named both the 2.45 GHz machine of the results until 2026-12-24 and a
    2.6 GHz one of family 26, Zen 5, that ran the controller's frame 2x
    faster), the numbers do not. Empty where /proc/cpuinfo is not there."""
    keys = {"cpu family": "family", "model": "model", "stepping": "stepping", "cpu MHz": "mhz"}
    out = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            name, _, value = (part.strip() for part in line.partition(":"))
            if name in keys and keys[name] not in out:
                out[keys[name]] = float(value) if name == "cpu MHz" else int(value)
            if not line.strip() and out:  # the first processor's block only
                break
    except (OSError, ValueError):
        pass
    return out


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def provenance() -> dict:
    """`machine`, `software`, `commit`, `dirty` and `command` for a results JSON."""
    try:
        import pydrake

        drake = getattr(pydrake, "__version__", "") or _drake_version()
    except ImportError:
        drake = ""
    return {
        "machine": {"cpu": cpu_model(), "cpu_id": cpu_id(), "cores": os.cpu_count(), "platform": platform.platform()},
        "software": {"python": platform.python_version(), "drake": drake},
        "commit": _git("rev-parse", "HEAD"),
        # uncommitted changes to the code; results files (this or an earlier benchmark of the same run
        # rewriting them) do not make the code dirty
        "dirty": bool(_git("status", "--porcelain", "--untracked-files=no", "--", ".", ":!benchmarks/results")),
        "command": " ".join(["python", _script(), *sys.argv[1:]]),
    }


def _script() -> str:
    """The script's path from the repository's root, wherever it was run from."""
    path = Path(sys.argv[0]).resolve()
    try:
        return path.relative_to(ROOT).as_posix()
    except ValueError:
        return Path(sys.argv[0]).as_posix()


def _drake_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("drake")
    except PackageNotFoundError:
        return ""
