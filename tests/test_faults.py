"""Fault injection: whatever the fault, no NaN or out-of-limit command, a
stop reason the fault names, success only where the object met the
target, a strict-JSON report (shaping.faults); `none` succeeds, and every
other fault changes what the run did (a row identical to `none`'s
injected nothing)."""

import pytest

from shaping.faults import FAULTS, SIGNATURE, run_fault, signature


@pytest.fixture(scope="module")
def reference():
    row = run_fault("none")
    assert row["ok"] and row["success"] and row["stop_reason"] == "converged", row
    return row


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_fault(fault, reference):
    row = reference if fault == "none" else run_fault(fault)
    assert row["ok"], row
    assert row["stop_reason"] in FAULTS[fault].stops, (row["stop_reason"], FAULTS[fault].stops)
    if row["stop_reason"] != "ScenarioError":
        assert row["commands_checked"] > 0 or row["stop_reason"] == "target_unreachable"
        assert row["nan_commands"] == 0 and row["commands_outside"] == 0 and row["commands_too_fast"] == 0
        if row["success"]:
            assert row["true_success"]
    else:
        assert row["detail"]  # a clear message naming the key
    if fault != "none":
        assert signature(row) != signature(reference), f"{fault} changed nothing of {SIGNATURE}: it injected nothing"


def test_no_fault_accepts_any_stop_reason():
    from shaping.controller.servo import STOP_REASONS

    for name, f in FAULTS.items():
        assert f.stops and len(f.stops) <= 4, name
        assert set(f.stops) <= set(STOP_REASONS) | {"ScenarioError"}, name
