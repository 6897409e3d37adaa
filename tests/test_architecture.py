"""The controller/simulation line is checked, not described: the import
contract in pyproject.toml (`lint-imports`, import-linter) holds on the
tree, and a deliberate violation in a scratch copy fails it, naming the
offending import."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(cwd: Path) -> subprocess.CompletedProcess:
    assert LINT.exists(), f"import-linter is not installed beside {sys.executable} (setup.sh installs it)"
    return subprocess.run([str(LINT), "--no-cache", "--config", str(cwd / "pyproject.toml")], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


def test_the_import_contract_holds_on_the_tree():
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout


@pytest.mark.parametrize("module, line, contract", [
    ("controller/servo.py", "from shaping.sim import station", "the controller never reads the simulator"),
    ("controller/perception.py", "from shaping.hardware import lcm_station", "the controller never reads"),
    ("sim/station.py", "from shaping.controller import fem", "the simulation never imports the controller"),
    ("cell/mesh.py", "from shaping import closed_loop", "application > controller | sim | hardware > cell"),
    ("cell/grasp.py", "from shaping.cell import model", "no import circles"),
])
def test_a_forbidden_import_fails_the_contract_and_is_named(tmp_path, module, line, contract):
    shutil.copytree(ROOT / "shaping", tmp_path / "shaping", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / "shaping" / module
    target.write_text(target.read_text() + f"\n{line}  # a deliberate violation\n")
    r = _lint(tmp_path)
    assert r.returncode != 0, r.stdout
    broken = r.stdout[r.stdout.index("Broken contracts"):]
    assert contract in broken, broken
    importer = "shaping." + module[:-3].replace("/", ".")
    package, leaf = importer.rsplit(".", 1)
    # the offending module is named (a cycle names the package and its members)
    assert importer in broken or (package in broken and f".{leaf}" in broken), broken


def test_a_module_outside_every_layer_fails_the_contract(tmp_path):
    shutil.copytree(ROOT / "shaping", tmp_path / "shaping", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    (tmp_path / "shaping" / "stray.py").write_text("X = 1\n")
    r = _lint(tmp_path)
    assert r.returncode != 0 and "stray" in r.stdout + r.stderr, r.stdout + r.stderr
