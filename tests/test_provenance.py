"""Every committed benchmark result says where it came from (issue 27): the
machine, the software, the commit (with no uncommitted code changes) and
the command line; one made with a scenario overlay records it. A figure
quoted in the README can then be traced and re-made."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT / "benchmarks"))
import provenance  # noqa: E402

# the benchmarks that take a scenario overlay for every task record it (the empty one included);
# task_time.py takes one per row set, and records each with its set
TAKE_OVERLAYS = ("heldout", "claims")


def _record(data: dict) -> dict:
    """A results file's provenance: at its top, or under `provenance`."""
    return data["provenance"] if isinstance(data.get("provenance"), dict) else data


def _results() -> list[Path]:
    # (benchmarks/results/baselines/*/ are shaping-evaluate's own folders: baselines.json, which gathers
    # them, carries the benchmark's provenance)
    return sorted(RESULTS.glob("*.json"))


@pytest.mark.parametrize("path", _results(), ids=lambda p: str(p.relative_to(RESULTS)))
def test_each_result_names_its_machine_commit_and_command(path):
    data = json.loads(path.read_text())
    rec = _record(data)
    missing = {"machine", "software", "commit", "dirty", "command"} - set(rec)
    assert not missing, f"{path.name}: no {sorted(missing)}: re-run it (benchmarks/provenance.py)"
    assert re.fullmatch(r"[0-9a-f]{40}", rec["commit"]), rec["commit"]
    assert rec["dirty"] is False, f"{path.name} was made with uncommitted code changes: re-run it from a clean tree"
    assert rec["command"].strip() and rec["machine"].get("cpu"), rec
    if path.stem.split("_")[0] in TAKE_OVERLAYS:
        assert "overlay" in data, f"{path.name} does not record its overlay"
    for row_set in data.get("sets", []):
        assert "overlay" in row_set["summary"], f"{path.name}: a row set without its overlay"


def test_the_commit_named_is_in_the_history():
    """A results file names a commit this repository has (not one of a branch since lost)."""
    known = set(subprocess.run(["git", "rev-list", "--all"], cwd=ROOT, capture_output=True, text=True,
                               check=True).stdout.split())
    shallow = (ROOT / ".git" / "shallow").exists()
    for path in _results():
        commit = _record(json.loads(path.read_text()))["commit"]
        assert commit in known or shallow, f"{path.name} names {commit}, which is not in this repository"


def test_provenance_records_the_script_from_the_root(monkeypatch):
    monkeypatch.setattr(sys, "argv", [str(ROOT / "benchmarks" / "fem_speed.py"), "--nodes", "100"])
    rec = provenance.provenance()
    assert rec["command"] == "python benchmarks/fem_speed.py --nodes 100"
    assert rec["machine"]["cores"] >= 1 and rec["software"]["python"].count(".") == 2
