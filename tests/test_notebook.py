"""The walkthrough notebook runs, cell by cell, from its own folder."""

import json
from pathlib import Path

NOTEBOOK = Path(__file__).resolve().parent.parent / "notebooks" / "walkthrough.ipynb"


def test_walkthrough_runs(monkeypatch):
    nb = json.loads(NOTEBOOK.read_text())
    monkeypatch.chdir(NOTEBOOK.parent)
    namespace: dict = {}
    cells = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert len(cells) >= 5
    for i, cell in enumerate(cells):
        exec(compile("".join(cell["source"]), f"{NOTEBOOK.name}[{i}]", "exec"), namespace)
    assert namespace["result"].corrections >= 1 and namespace["result"].fitness > namespace["result"].initial_fitness
    r = namespace["report"]
    assert r["iterations"] >= 1 and r["estimated_error_m"][-1] < r["estimated_error_m"][0]
