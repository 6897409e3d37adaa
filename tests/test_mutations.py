"""Each promise has a test that a broken guard fails (issue 27): every
mutation in tools/mutations.py, applied in a scratch copy, must make its
tests fail. A mutation that survives is a promise no test keeps."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import mutations  # noqa: E402

# The guards the audit broke, and the ones issue 27 adds: the list must keep naming them all.
REQUIRED = {"qp_position_limits", "qp_velocity_limits", "qp_acceleration_limits", "stalled_claims_success",
            "observed_gate_open", "model_error_ignored", "no_observation_rule", "gate_position_check",
            "gate_velocity_check", "gate_robot_clock", "qp_ignores_what_was_sent", "published_left_open",
            "ctrl_c_reraised",
            "report_written_in_place"}


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    # one scratch copy per test process: the suite's xdist workers would edit one shared copy at once
    return tmp_path_factory.mktemp("mutation_scratch")


def test_the_mutations_cover_every_guard_the_promises_rest_on():
    names = [m.name for m in mutations.MUTATIONS]
    assert len(names) == len(set(names))
    assert REQUIRED <= set(names), REQUIRED - set(names)
    for m in mutations.MUTATIONS:
        assert m.tests and all("::" in t for t in m.tests), m.name  # named tests, not whole files


def test_a_mutation_whose_guard_moved_is_refused_by_name(scratch):
    moved = mutations.Mutation("moved", "a guard that is no longer there",
                               (("shaping/report.py", "this text is in no file", "x"),), ("tests/test_report.py::x",))
    mutations.sync(scratch)
    with pytest.raises(mutations.MutationError, match="moved: the guard 'this text is in no file' is no longer in "
                                                      "shaping/report.py"):
        mutations.apply(scratch, moved)


def test_each_mutations_tests_pass_in_the_scratch_copy_without_it(scratch):
    """The control: a mutation is caught only where its tests pass without
    it. Until 2026-12-24 the scratch copy lacked run_diagram.py, and the
    Ctrl-C test failed there whatever the mutation (after 300 s)."""
    mutations.sync(scratch)
    p = mutations.run_tests(scratch, sorted({t for m in mutations.MUTATIONS for t in m.tests}), timeout=900)
    assert p.returncode == 0, (p.stdout + p.stderr)[-3000:]


@pytest.mark.parametrize("mutation", mutations.MUTATIONS, ids=lambda m: m.name)
def test_a_broken_guard_fails_its_tests(mutation, scratch):
    outcome = mutations.run(mutation, scratch)
    assert outcome.caught, f"{mutation.name} ({mutation.promise}) survived: pytest exit {outcome.returncode}\n" \
                           f"{outcome.tail}"
    # and the scratch copy is the checkout again
    for file, old, _ in mutation.edits:
        assert (scratch / file).read_text() == (ROOT / file).read_text()
