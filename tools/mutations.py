"""Mutation check of the product's guards (issue 27): each mutation breaks one
guard in a scratch copy of the code and runs the tests that stand for the
promise it keeps; the check passes only when those tests fail.

    python tools/mutations.py            # every mutation
    python tools/mutations.py --list
    python tools/mutations.py qp_position_limits stalled_claims_success

The promises: no false success; no command past a joint limit; a stop
that holds the arms and keeps the report. A mutation's edits must each
match the code exactly once: a refactor that moves a guard makes the
mutation fail loudly ("no longer in ..."), so the list follows the code.

The scratch copy (`shaping/`, `tests/`, `models/`, `diagrams/`,
`pyproject.toml`, `run_diagram.py`; the command's is one per user, the test suite's one per
test process) is one folder for all mutations, resynchronised from the
checkout before each, so compiled caches (numba's, of files no mutation
touches) survive from one mutation to the next. Only the named tests run
(`-x`: the first failure is enough), which keeps the whole check to a
couple of minutes. `tests/test_mutations.py` runs each in the test suite.
Exit 0 when every mutation was caught, 1 when one survived or could not
be applied.
"""

from __future__ import annotations

import argparse
import dataclasses
import filecmp
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# what the mutated tests run: run_diagram.py too (until 2026-12-24 it was not copied, and ctrl_c_reraised was
# "caught" after 300 s because the run it interrupts could not start, whatever the mutation)
COPIED = ("shaping", "tests", "models", "diagrams", "pyproject.toml", "run_diagram.py")
IGNORED = shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache")


@dataclasses.dataclass(frozen=True)
class Mutation:
    name: str
    promise: str  # what the mutation breaks, in the user's words
    edits: tuple  # (file, old, new): each `old` must occur exactly once in the file
    tests: tuple  # pytest node ids, of which at least one must fail


MUTATIONS = (
    Mutation(
        "qp_position_limits", "no command past a joint limit: the QP's position limits 10 rad wider, its clips gone",
        (("shaping/controller/diffik.py", "p.set_joint_position_limits((limits.q_lower, limits.q_upper))",
          "p.set_joint_position_limits((limits.q_lower - 10.0, limits.q_upper + 10.0))"),
         ("shaping/controller/diffik.py",
          "q_next = np.clip(q + v_next * self.period, self.limits.q_lower, self.limits.q_upper)",
          "q_next = q + v_next * self.period"),
         ("shaping/controller/diffik.py", "q_next = np.clip(q_next, lo, hi)", "q_next = q_next"),
         ("shaping/controller/diffik.py",
          "return np.clip(v_next, (self.limits.q_lower - q) / self.period, (self.limits.q_upper - q) / self.period)",
          "return v_next"),
         ("shaping/controller/diffik.py", "-brake(q - self.limits.q_lower)", "-brake(q - self.limits.q_lower + 10.0)"),
         ("shaping/controller/diffik.py", "brake(self.limits.q_upper - q)", "brake(self.limits.q_upper + 10.0 - q)")),
        ("tests/test_diffik.py::test_the_qps_commands_stay_inside_the_hard_limits_with_nothing_clipping_outside_it",)),
    Mutation(
        "qp_velocity_limits", "no joint faster than its limit: the QP's velocity limits 10x wider, its clips gone",
        (("shaping/controller/diffik.py", "p.set_joint_velocity_limits((-limits.v_max, limits.v_max))",
          "p.set_joint_velocity_limits((-10.0 * limits.v_max, 10.0 * limits.v_max))"),
         ("shaping/controller/diffik.py", "return (np.maximum(-self.limits.v_max, -brake(",
          "return (np.maximum(-10.0 * self.limits.v_max, -brake("),
         ("shaping/controller/diffik.py", "np.minimum(self.limits.v_max, brake(",
          "np.minimum(10.0 * self.limits.v_max, brake("),
         ("shaping/controller/diffik.py",
          "v_next = np.clip(v_next, np.maximum(-self.limits.v_max, v - a_dt), np.minimum(self.limits.v_max, v + a_dt))",
          "v_next = np.clip(v_next, v - a_dt, v + a_dt)"),
         ("shaping/controller/diffik.py", "v_next = np.clip(v_next, -vmax, vmax)", "v_next = v_next")),
        ("tests/test_diffik.py::test_a_fast_goal_is_followed_no_faster_than_the_joints_allow",)),
    Mutation(
        "qp_acceleration_limits", "no joint accelerating past its limit: the QP's acceleration 10x, its clip gone",
        (("shaping/controller/diffik.py", "p.set_joint_acceleration_limits((-limits.a_max, limits.a_max))",
          "p.set_joint_acceleration_limits((-10.0 * limits.a_max, 10.0 * limits.a_max))"),
         ("shaping/controller/diffik.py", "a_dt = self.limits.a_max * self.period",
          "a_dt = 10.0 * self.limits.a_max * self.period")),
        ("tests/test_diffik.py::test_a_fast_goal_is_followed_no_faster_than_the_joints_allow",)),
    Mutation(
        "stalled_claims_success", "no false success: a stalled run counted as a success",
        (("shaping/closed_loop.py", "success=stop == StopReason.CONVERGED,",
          "success=stop in (StopReason.CONVERGED, StopReason.STALLED),"),),
        ("tests/test_closed_loop.py::test_a_stalled_run_never_claims_success",)),
    Mutation(
        "observed_gate_open", "no false success: the camera's verdict ignored (the observed-error gate forced open)",
        (("shaping/controller/servo.py", "seen_at_target = seen and explained and obs[0] <= self._obs_thr",
          "seen_at_target = True or seen and explained and obs[0] <= self._obs_thr"),),
        ("tests/test_servo.py::test_success_needs_the_camera_to_see_the_object_at_the_target",)),
    Mutation(
        "model_error_ignored", "no false success: the stop test's model-error condition always holds",
        (("shaping/controller/stop_rules.py", "    if np.isnan(sigma):\n        return e < cfg.error_threshold",
          "    return True\n    if np.isnan(sigma):\n        return e < cfg.error_threshold"),),
        ("tests/test_servo.py::test_the_claim_is_bounded_by_the_models_uncertainty",
         "tests/test_servo.py::test_servo_system_steps_toward_the_target_and_stops_converged")),
    Mutation(
        "no_observation_rule", "a blind run stops: the no-observation rule removed",
        (("shaping/controller/servo.py", "if self._observe and st.blind_run >= self._max_blind:",
          "if False and self._observe and st.blind_run >= self._max_blind:"),),
        ("tests/test_servo.py::test_success_needs_the_camera_to_see_the_object_at_the_target",)),
    Mutation(
        "gate_position_check", "no command past a joint limit: the hardware gate's position check removed",
        (("shaping/hardware/lcm_station.py", "if ((q_cmd < self._lo) | (q_cmd > self._hi)).any():",
          "if False:"),),
        ("tests/test_hardware.py::test_the_gate_refuses_commands_that_are_not_finite_past_the_limits_or_too_fast",)),
    Mutation(
        "gate_velocity_check", "no joint jump on the wire: the hardware gate's velocity check removed",
        (("shaping/hardware/lcm_station.py", "over = np.abs(q_cmd - q_last) > allowed",
          "over = np.zeros(len(q_cmd), bool)"),),
        ("tests/test_hardware.py::test_the_gate_refuses_commands_that_are_not_finite_past_the_limits_or_too_fast",)),
    Mutation(
        "gate_robot_clock", "no joint past its limit per status period: the gate's step on the robot's clock unbounded",
        (("shaping/hardware/lcm_station.py", "budget = self._v * min(max(stamp_advance, 0.0), self._period)",
          "budget = np.full(7, np.inf)"),),
        ("tests/test_hardware.py::test_no_published_step_outruns_the_robots_clock",)),
    Mutation(
        "qp_ignores_what_was_sent", "a reached pose was sent: the QP integrating its own command, not the gate's",
        (("shaping/controller/diffik.py", "        if sent is not None:  # integrate from what went out",
          "        if False:  # integrate from what went out"),),
        ("tests/test_diffik.py::test_the_qp_integrates_from_what_the_station_sent",)),
    Mutation(
        "published_left_open", "a reached pose was sent: the station's published commands never wired to the QP",
        (("shaping/closed_loop.py",
          "if port.get_name() in OPTIONAL_INPUTS and not station.HasOutputPort(port.get_name()):",
          "if port.get_name() in OPTIONAL_INPUTS:"),),
        ("tests/test_controller_diagram.py::test_over_lcm_the_qp_reads_what_the_gates_sent_and_in_simulation_nothing",)),
    Mutation(
        # the first Ctrl-C is a StopRequest that the loop's monitor honours (a KeyboardInterrupt comes only with a
        # second): the monitor that ignores it breaks the promise (until 2026-12-24 this mutation re-raised the
        # KeyboardInterrupt, which the first Ctrl-C never reaches, and was "caught" only because the scratch copy
        # lacked run_diagram.py)
        "ctrl_c_reraised", "Ctrl-C holds the arms and keeps the report: the loop's monitor ignores the stop request",
        (("shaping/closed_loop.py", "        if request.signal is not None:  # Ctrl-C: the loop ends at this step",
          "        if False:  # Ctrl-C: the loop ends at this step"),),
        ("tests/test_run_diagram.py::test_ctrl_c_holds_and_keeps_the_report[SIGINT]",)),
    Mutation(
        "report_written_in_place", "the report is kept whole: written in place, not through a rename",
        (("shaping/report.py", "        tmp.write_text(text)\n        os.replace(tmp, path)",
          "        path.write_text(text)"),),
        ("tests/test_report.py::test_a_report_cut_short_by_a_full_disk_leaves_the_old_one_whole",)),
)


class MutationError(RuntimeError):
    """A mutation that cannot be applied (its guard is no longer where it was)."""


def sync(scratch: Path) -> None:
    """The scratch copy made equal to the checkout (changed files only)."""
    for name in COPIED:
        src, dst = ROOT / name, scratch / name
        if src.is_file():
            if not dst.exists() or not filecmp.cmp(src, dst, shallow=False):
                shutil.copy2(src, dst)
            continue
        for path in src.rglob("*"):
            rel = path.relative_to(ROOT)
            if "__pycache__" in rel.parts or ".pytest_cache" in rel.parts or path.suffix == ".pyc":
                continue
            target = scratch / rel
            if path.is_dir():
                target.mkdir(parents=True, exist_ok=True)
            elif not target.exists() or not filecmp.cmp(path, target, shallow=False):
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(path, target)


def apply(scratch: Path, m: Mutation) -> None:
    for file, old, new in m.edits:
        path = scratch / file
        text = path.read_text()
        n = text.count(old)
        if n != 1:
            raise MutationError(f"{m.name}: the guard {old[:70]!r} is {'no longer' if n == 0 else f'{n} times'} in "
                                f"{file}; update tools/mutations.py to where the guard is now")
        path.write_text(text.replace(old, new))


@dataclasses.dataclass
class Outcome:
    name: str
    caught: bool
    returncode: int
    seconds: float
    tail: str


def run(m: Mutation, scratch: Path, timeout: float = 600.0) -> Outcome:
    """Applies `m` in the scratch copy, runs its tests there; caught when
    they fail on an assertion (pytest exit 1), not when they cannot run."""
    sync(scratch)
    t0 = time.perf_counter()
    try:
        apply(scratch, m)
        p = run_tests(scratch, m.tests, timeout)
        return Outcome(m.name, p.returncode == 1, p.returncode, time.perf_counter() - t0,
                       (p.stdout + p.stderr)[-3000:])
    finally:
        sync(scratch)  # the mutated files back as they were


def run_tests(scratch: Path, tests, timeout: float = 600.0) -> subprocess.CompletedProcess:
    """The named tests run in the scratch copy as it is (`-x`: the first
    failure is enough); the control, unmutated, must pass them all."""
    env = {**os.environ, "PYTHONPATH": str(scratch), "PYTHONDONTWRITEBYTECODE": "1"}
    # -n 0: the few tests of one mutation in one process (the suite's two workers would only add start-up)
    return subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-n", "0", "-p", "no:cacheprovider", *tests],
                          cwd=scratch, env=env, capture_output=True, text=True, timeout=timeout)


def scratch_folder() -> Path:
    path = Path(tempfile.gettempdir()) / f"shaping_mutations_{os.getuid()}"
    path.mkdir(parents=True, exist_ok=True)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help="mutations to run (default: all)")
    ap.add_argument("--list", action="store_true")
    args = ap.parse_args(argv)
    by_name = {m.name: m for m in MUTATIONS}
    if args.list:
        for m in MUTATIONS:
            print(f"{m.name:26s} {m.promise}")
        return 0
    unknown = [n for n in args.names if n not in by_name]
    if unknown:
        print(f"error: unknown mutation(s) {unknown}; --list shows them", file=sys.stderr)
        return 2
    scratch = scratch_folder()
    bad = 0
    for m in [by_name[n] for n in args.names] or MUTATIONS:
        try:
            o = run(m, scratch)
        except MutationError as e:
            print(f"{m.name:26s} NOT APPLIED  {e}")
            bad += 1
            continue
        word = "caught" if o.caught else ("SURVIVED" if o.returncode == 0 else f"ERROR (pytest exit {o.returncode})")
        print(f"{m.name:26s} {word:9s} {o.seconds:6.1f} s  {m.promise}", flush=True)
        if not o.caught:
            bad += 1
            print(o.tail)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
