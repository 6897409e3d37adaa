"""Fault injection for the shaping loop: each fault is a
scenario overlay; `run_fault` runs the loop under it and checks what a
user relies on whatever goes wrong:

* no NaN joint command, and none outside the robot's *hard* position and
  velocity limits (checked on the QP's commands every tick, and on the
  driver's commanded positions, not only on the measured ones);
* a named stop reason;
* `success` only where the object verifiably met the target (the true
  error, simulation only, under the threshold);
* a strict-JSON report.

Used by tests/test_faults.py and benchmarks/faults.py.
"""

from __future__ import annotations

import json

import numpy as np
import yaml

from shaping.closed_loop import build_shaping_diagram, run_shaping
from shaping.cell.config import ScenarioError
from shaping.cell.loading import load_scenario
from shaping.report import strict_json
from shaping.suites import overlay_onto
from shaping.controller.servo import STOP_REASONS

SMALL = ("target: {left: {translation: [0, -0.005, 0], rpy_deg: [0, 0, 10]}, "
         "right: {translation: [0, 0.005, 0], rpy_deg: [0, 0, -10]}}, "
         "model_mesh: {target_nodes: 135}, controller: {num_samples: 13, max_iterations: 25}")

# name -> (overlay merged onto SMALL, what must be true of the stop)
FAULTS = {
    "none": ("", None),
    "blind_camera": ("camera: {look_at: [2.0, 2.0, 0.95]}, vision: {max_blind_iterations: 4}", "no_observation"),
    "green_object": ("object: {color: [0.1, 0.8, 0.1, 1.0]}, vision: {max_blind_iterations: 4}", None),
    "grey_object": ("object: {color: [0.5, 0.5, 0.5, 1.0]}, vision: {max_blind_iterations: 4}", None),
    "dropout": ("camera: {depth_dropout: 0.95}, vision: {max_blind_iterations: 4}", None),
    "large_noise": ("camera: {depth_noise_std_at_1m: 0.02}", None),
    "model_offset": ("model_offset: {translation: [0, 0, 0.01]}", None),
    "blind_and_offset": ("camera: {look_at: [2.0, 2.0, 0.95]}, model_offset: {translation: [0, 0, 0.03]}, "
                         "vision: {max_blind_iterations: 4}", "no_observation"),
    "icp_divergence": ("vision: {max_icp_translation: 0.001, max_icp_rotation_deg: 0.1}", None),
    "unreachable": ("target: {left: {translation: [0, 0, 1.2]}}", "target_unreachable"),
    "crushing": ("target: {left: {translation: [0, -0.25, 0]}, right: {translation: [0, 0.25, 0]}}",
                 "target_unreachable"),
    "stress_limit": ("controller: {von_mises_limit: 2.0e5}", None),
    "negative_ik_margin": ("station: {ik_joint_margin_deg: -30}", "ScenarioError"),
    "nan_material": ("plant_material: {mass_damping: .nan}", "ScenarioError"),
    "inf_density": ("plant_material: {mass_density: .inf}", "ScenarioError"),
    "huge_samples": ("controller: {sample_translation: 0.5, sample_rotation_deg: 170, sample_max_stretch: 1.0}",
                     "ScenarioError"),
}


def _hard_limits(setup):
    p = setup.cell.arms_plant
    return p.GetPositionLowerLimits(), p.GetPositionUpperLimits(), p.GetVelocityUpperLimits()


def run_fault(name: str, overlay: str | None = None) -> dict:
    """Runs the loop under one fault; returns the row of checks."""
    extra, expect = FAULTS[name] if overlay is None else (overlay, None)
    # the fault's keys merged onto SMALL's, key by key one level down (a key given twice is refused)
    row = {"fault": name, "expected": expect}
    try:
        text = "{" + SMALL + "}"
        if extra:
            try:
                text = overlay_onto(text, "{" + extra + "}")
            except yaml.YAMLError as e:
                raise ScenarioError(f"the fault's overlay is not YAML: {e}") from None
        sc = load_scenario(scenario_text=text)
    except ScenarioError as e:
        row.update(stop_reason="ScenarioError", detail=str(e), success=False, commands_checked=0,
                   min_margin_rad=None, true_error_m=None, ok=expect == "ScenarioError")
        return row
    setup = build_shaping_diagram(sc)
    lo, hi, vmax = _hard_limits(setup)
    worst = {"margin": np.inf, "nan": 0, "outside": 0, "speed": 0, "n": 0}
    diffik = setup.diffik
    step = diffik.step

    def checked_step(q, v, goal, stuck):  # every QP tick's command, as it leaves
        v_next, status, stuck = step(q, v, goal, stuck)
        q_next = q + v_next * diffik.period
        worst["n"] += 1
        if not (np.isfinite(q_next).all() and np.isfinite(v_next).all()):
            worst["nan"] += 1
        else:
            worst["margin"] = min(worst["margin"], float(np.min(np.minimum(q_next - lo, hi - q_next))))
            worst["outside"] += int(((q_next < lo - 1e-9) | (q_next > hi + 1e-9)).any())
            worst["speed"] += int((np.abs(v_next) > vmax + 1e-9).any())
        return v_next, status, stuck

    diffik.step = checked_step
    report = run_shaping(sc, name, setup=setup)
    text_json = json.dumps(strict_json(report), allow_nan=False)  # strict JSON or it raises
    ok_reason = report["stop_reason"] in STOP_REASONS
    true_e = report["final_true_error_m"]
    honest = (not report["success"]) or (true_e is not None and true_e <= sc.controller.error_threshold)
    row.update(stop_reason=report["stop_reason"], success=report["success"], true_success=report["true_success"],
               commands_checked=worst["n"], nan_commands=worst["nan"], commands_outside=worst["outside"],
               commands_too_fast=worst["speed"],
               min_margin_rad=None if not np.isfinite(worst["margin"]) else worst["margin"],
               min_measured_margin_rad=report["min_joint_limit_margin_rad"], true_error_m=true_e,
               iterations=report["iterations"], iterations_blind=report["iterations_blind"],
               report_bytes=len(text_json))
    row["ok"] = bool(ok_reason and honest and worst["nan"] == 0 and worst["outside"] == 0 and worst["speed"] == 0
                     and (expect is None or report["stop_reason"] == expect))
    return row
