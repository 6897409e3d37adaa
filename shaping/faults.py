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

import dataclasses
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

@dataclasses.dataclass(frozen=True)
class Fault:
    """One fault: its overlay (merged onto SMALL) and the stop reasons it may
    end in (`ScenarioError`: refused when the scenario is read). Every fault
    but `none` must change what the run did: a row that matches `none`'s in
    every observable (`signature`) injected nothing, and the suite fails it."""

    overlay: str
    stops: tuple


FAULTS = {
    "none": Fault("", ("converged",)),  # and it must succeed: the suite's reference
    "blind_camera": Fault("camera: {look_at: [2.0, 2.0, 0.95]}, vision: {max_blind_iterations: 4}",
                          ("no_observation",)),
    # the object the grippers' green: perception removes it with them, nothing is seen
    "green_object": Fault("object: {color: [0.1, 0.8, 0.1, 1.0]}, vision: {max_blind_iterations: 4}",
                          ("no_observation",)),
    # no hue to segment: nothing is taken for the object
    "grey_object": Fault("object: {color: [0.5, 0.5, 0.5, 1.0]}, vision: {max_blind_iterations: 4}",
                         ("no_observation",)),
    # 95 % of the depth pixels gone: the cloud thins (its coverage shows it); the claim may still be made
    "dropout": Fault("camera: {depth_dropout: 0.95}, vision: {max_blind_iterations: 4}",
                     ("converged", "unconfirmed", "no_observation", "stalled")),
    # 8x a D435's noise: the fit's residual never settles under the claim
    "large_noise": Fault("camera: {depth_noise_std_at_1m: 0.02}", ("stalled", "unconfirmed", "max_iterations")),
    # the model 1 cm off the object: the correction takes it back
    "model_offset": Fault("model_offset: {translation: [0, 0, 0.01]}", ("converged", "unconfirmed")),
    "blind_and_offset": Fault("camera: {look_at: [2.0, 2.0, 0.95]}, model_offset: {translation: [0, 0, 0.03]}, "
                              "vision: {max_blind_iterations: 4}", ("no_observation",)),
    # the ICP transform used for the error (eq. 28 as printed) and bounded to 1 mm / 0.1 deg: every larger
    # one is rejected for the identity. With use_icp_transform off (the default) the transform is reported
    # only, and this fault would change nothing
    "icp_divergence": Fault("vision: {use_icp_transform: true, max_icp_translation: 0.001, "
                            "max_icp_rotation_deg: 0.1}", ("converged", "unconfirmed", "stalled")),
    "unreachable": Fault("target: {left: {translation: [0, 0, 1.2]}}", ("target_unreachable",)),
    "crushing": Fault("target: {left: {translation: [0, -0.25, 0]}, right: {translation: [0, 0.25, 0]}}",
                      ("target_unreachable",)),
    "stress_limit": Fault("controller: {von_mises_limit: 2.0e5}", ("stress_limit",)),
    "negative_ik_margin": Fault("station: {ik_joint_margin_deg: -30}", ("ScenarioError",)),
    "nan_material": Fault("plant_material: {mass_damping: .nan}", ("ScenarioError",)),
    "inf_density": Fault("plant_material: {mass_density: .inf}", ("ScenarioError",)),
    "huge_samples": Fault("controller: {sample_translation: 0.5, sample_rotation_deg: 170, sample_max_stretch: 1.0}",
                          ("ScenarioError",)),
}
# what a row is compared on against `none`'s (a fault that changes none of them injected nothing)
SIGNATURE = ("stop_reason", "success", "true_error_m", "commands_checked", "iterations", "iterations_blind",
             "observed_error_m", "observed_coverage", "icp_translation_m")


def signature(row: dict) -> tuple:
    return tuple(row.get(k) for k in SIGNATURE)


def _last_finite(values):
    finite = [v for v in values if v is not None and np.isfinite(v)]
    return float(finite[-1]) if finite else None


def _hard_limits(setup):
    p = setup.cell.arms_plant
    return p.GetPositionLowerLimits(), p.GetPositionUpperLimits(), p.GetVelocityUpperLimits()


def run_fault(name: str, overlay: str | None = None) -> dict:
    """Runs the loop under one fault; returns the row of checks."""
    fault = FAULTS[name] if overlay is None else Fault(overlay, tuple(STOP_REASONS))
    extra, stops = fault.overlay, fault.stops
    # the fault's keys merged onto SMALL's, key by key one level down (a key given twice is refused)
    row = {"fault": name, "expected": list(stops)}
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
                   min_margin_rad=None, true_error_m=None, ok="ScenarioError" in stops)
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
               observed_error_m=report["final_observed_error_m"],
               observed_coverage=report["observed_coverage"][-1] if report["observed_coverage"] else None,
               icp_translation_m=_last_finite(report["icp_translation_m"]),
               report_bytes=len(text_json))
    row["ok"] = bool(ok_reason and honest and worst["nan"] == 0 and worst["outside"] == 0 and worst["speed"] == 0
                     and report["stop_reason"] in stops and (name != "none" or report["success"]))
    return row


# -- on the wire (hardware mode over LCM) -------------------------------------------
# Each is injected into a rehearsal: shaping.sim_server plays the robot, the controller runs with
# --hardware, both in a private network namespace (tests/lcm_cell.py, run by tests/test_hardware.py and
# benchmarks/faults.py --hardware). A mid-run fault comes 1.5 s after the first command; a rogue message
# is sent every 5 ms from then until the controller stops. Name -> the stop reasons it may end in.
WIRE_FAULTS = {
    "server_killed": ("robot_status_timeout",),  # the robot process killed (SIGKILL)
    "interrupt": ("interrupted",),  # Ctrl-C to the controller
    "malformed": ("robot_message_invalid",),  # random bytes on an arm's status channel
    "camera_malformed": ("camera_message_invalid",),  # random bytes on the camera's channel
    # a stale second source on an arm's status channel: its clock goes back (or its joints jump back)
    "duplicate": ("duplicate_publisher", "robot_message_invalid"),
    "nan_status": ("robot_message_invalid",),  # a status with a NaN joint
    "wrong_joints": ("robot_message_invalid",),  # a status of 6 joints
    "joint_limit": ("robot_joint_limit",),  # a status with a joint past its hard limit
    "camera_stops": ("no_observation",),  # no frame after 0.3 s of sim time
    "no_robot": ("refused_before_moving",),  # nothing answers at connect
}
# what the gate may still publish after a mid-run fault: the hold (the last command again), then nothing
HOLD_WINDOW_S = 1.0
# The largest joint step between two published commands, over what the velocity limit allows in the time
# between their status stamps (a status period at least), may not pass 1: the gate holds each published step
# to v_max times the stamps' advance (IiwaCommandGate). The QP moves at most 0.3 of the limit per 10 ms tick
# and the gate publishes every 5 ms, so a rehearsal reads about 0.6; before the gate held steps to the stamps,
# one rehearsal in about 120 on a loaded 2-core machine read 1.19 (two QP ticks under one stamp).
STEP_PER_STAMP_LIMIT = 1.0 + 1e-9


def judge_wire(name: str, result: dict) -> dict:
    """The row of one wire fault from its rehearsal's record (tests/lcm_cell.py's
    JSON): the named stop, the report written, and what the gate *published*
    checked (every command decodes and is finite, inside the hard position
    limits, no joint stepping further between two commands than its
    velocity limit allows in the time between their status stamps, and
    nothing but the hold after the fault)."""
    rep = result.get("report") or {}
    checks = result.get("command_checks") or {}
    # a killed robot's fault begins where it falls silent: its status process outlives the server by the
    # kernel's teardown (3.1 s once, on a 2-core machine running four other processes), and it is the
    # silence that the gates must see; every other fault begins when it is injected
    after = result.get("commands_after_last_status" if name == "server_killed" else "commands_after_event")
    late = [t for t in after or [] if t > HOLD_WINDOW_S]
    row = {"fault": name, "expected": list(WIRE_FAULTS[name]), "stop_reason": rep.get("stop_reason"),
           "stop_detail": rep.get("stop_detail"), "success": rep.get("success"), "report_written": bool(rep),
           "controller_rc": result.get("controller_rc"), "commands": checks.get("count", 0),
           "bad_commands": checks.get("bad", 0), "commands_outside": checks.get("outside", 0),
           "max_step_per_stamp": checks.get("max_step_per_stamp"), "late_commands": len(late),
           "status_gap_max_s": (result.get("status_gap_s") or {}).get("max")}
    step = row["max_step_per_stamp"]
    rc_ok = row["controller_rc"] == (0 if name == "interrupt" else 3)  # README: 0 interrupted, 3 no success
    row["ok"] = bool(rc_ok and row["report_written"] and row["stop_reason"] in WIRE_FAULTS[name]
                     and not row["success"] and row["bad_commands"] == 0 and row["commands_outside"] == 0
                     and (step is None or step <= STEP_PER_STAMP_LIMIT) and not late)
    return row
