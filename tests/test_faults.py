"""Fault injection: whatever the fault, no NaN or out-of-limit
command, a named stop reason, success only where the object met the
target, a strict-JSON report (shaping.faults)."""

import pytest

from shaping.faults import FAULTS, run_fault


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_fault(fault):
    row = run_fault(fault)
    assert row["ok"], row
    if row["stop_reason"] != "ScenarioError":
        assert row["commands_checked"] > 0 or row["stop_reason"] == "target_unreachable"
        assert row["nan_commands"] == 0 and row["commands_outside"] == 0 and row["commands_too_fast"] == 0
        if row["success"]:
            assert row["true_success"]
    else:
        assert row["detail"]  # a clear message naming the key
