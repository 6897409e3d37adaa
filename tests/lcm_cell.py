"""Two-process rehearsals of hardware mode, run by tests/test_hardware.py
inside a private network namespace (LCM never leaves it):

    unshare --net bash -c "ip link set lo up; ip link set lo multicast on; \
        ip route add 224.0.0.0/4 dev lo; python tests/lcm_cell.py MODE OUT.json"

MODE:
  converge      shaping.sim_server + run_diagram.py --hardware on the default task
  server_killed the server is killed (SIGKILL) mid-run
  interrupt     the controller gets SIGINT mid-run
  no_robot      the controller alone: nothing answers
  camera_stops  the server stops sending frames after 0.3 s of sim time
  teach         python -m shaping.teach --hardware: a bend taught on the robot
  malformed     random bytes on the left arm's status channel mid-run
  camera_malformed  random bytes on the camera's channel mid-run
  duplicate     a stale second publisher on the left arm's status channel mid-run
  nan_status    left statuses with a NaN joint mid-run
  wrong_joints  left statuses of 6 joints mid-run
  joint_limit   left statuses with joint 1 past its hard limit mid-run
  drake_robot   tests/drake_robot.py (Drake's ApplyDriverConfigs and ApplyCameraConfig) plays the robot

Writes what happened (exit codes, the controller's report, the server's
truth report, when commands were seen on the bus, what the gate published
checked against the hard limits, the status rate as heard) as JSON to
OUT.json. LCM_CELL_BUSY=N runs N processes burning a core beside it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import drake
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
URL = "udpm://239.255.76.67:7667?ttl=0"
PY = sys.executable
SCENARIO = ["--scenario_file", str(ROOT / "diagrams" / "shaping.yaml"), "--scenario_name", "sponge_bend_z"]


class CommandListener:
    """Records every IIWA command on the bus (when it was heard, its stamp,
    its positions: what the controller's gate published), when the left
    arm's status was heard, and the latest left status itself (what a
    rogue publisher replays)."""

    def __init__(self):
        from pydrake.lcm import DrakeLcm

        self.times = {"IIWA_COMMAND_LEFT": [], "IIWA_COMMAND_RIGHT": [], "IIWA_STATUS_LEFT": []}
        self.commands = {"IIWA_COMMAND_LEFT": [], "IIWA_COMMAND_RIGHT": []}  # (wall s, utime, q)
        self.first_status = self.last_status = None
        self._lcm = DrakeLcm(URL)
        for ch in self.times:
            self._lcm.Subscribe(ch, lambda data, ch=ch: self._heard(ch, data))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _heard(self, ch: str, data: bytes) -> None:
        now = time.monotonic()
        self.times[ch].append(now)
        if ch in self.commands:
            try:
                msg = drake.lcmt_iiwa_command.decode(data)
                self.commands[ch].append((now, msg.utime, list(msg.joint_position)))
            except Exception:  # the gate published something that is not a command: recorded as such
                self.commands[ch].append((now, -1, None))
        else:
            self.first_status = self.first_status or data
            self.last_status = data

    def _run(self):
        while not self._stop.is_set():
            self._lcm.HandleSubscriptions(5)

    def stop(self):
        self._stop.set()
        self._thread.join()

    def wait_until_running(self, sim_s: float = 0.1, timeout_s: float = 120.0) -> float:
        """Waits until the left arm's status clock has passed `sim_s` (a real
        robot runs before its controller connects; the simulated one first
        builds, renders and steps its cell, which in a fresh clone on a
        loaded 2-core machine held its clock at 0.01 s for 5.9 s, past
        clock_stall_s, and the controller stopped robot_clock_stalled before
        its first command). Returns the wall seconds waited."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            last = self.last_status
            if last is not None and 1e-6 * drake.lcmt_iiwa_status.decode(last).utime >= sim_s:
                break
            time.sleep(0.05)
        return time.monotonic() - t0


def command_checks(commands: dict) -> dict:
    """What the gate published, against the IIWA14's hard limits: commands
    that do not decode or are not finite, positions outside the limits,
    and the largest joint step over what the velocity limit allows in the
    time between two commands' stamps (the robot's clock) and in the time
    between their arrivals (ratios: 1 is the limit)."""
    from shaping.cell.config import Scenario
    from shaping.cell.grasp import make_arms_plant

    plant = make_arms_plant(Scenario().station.directives_file)
    lo, hi, vmax = (np.asarray(a)[:7] for a in (plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits(),
                                                 plant.GetVelocityUpperLimits()))
    out = {"count": 0, "bad": 0, "outside": 0, "max_step_per_stamp": 0.0, "max_step_per_arrival": 0.0}
    for ch, rows in commands.items():
        prev = None
        for wall, utime, q in rows:
            out["count"] += 1
            if q is None or len(q) != 7 or not np.isfinite(q).all():
                out["bad"] += 1
                continue
            q = np.asarray(q)
            out["outside"] += int(((q < lo - 1e-9) | (q > hi + 1e-9)).any())
            if prev is not None:
                dq = np.abs(q - prev[2])
                dt_stamp = max(1e-6 * (utime - prev[1]), 0.005)  # a status period at least
                dt_wall = max(wall - prev[0], 0.005)
                out["max_step_per_stamp"] = max(out["max_step_per_stamp"], float((dq / (vmax * dt_stamp)).max()))
                out["max_step_per_arrival"] = max(out["max_step_per_arrival"], float((dq / (vmax * dt_wall)).max()))
            prev = (wall, utime, q)
    return out


def _status(data: bytes):
    return drake.lcmt_iiwa_status.decode(data)


def _nan_status(listener) -> bytes:
    msg = _status(listener.last_status)
    q = list(msg.joint_position_measured)
    q[3] = float("nan")
    msg.joint_position_measured = q
    return msg.encode()


def _six_joints(listener) -> bytes:
    msg = _status(listener.last_status)
    msg.num_joints = 6
    for f in ("joint_position_measured", "joint_position_commanded", "joint_position_ipo", "joint_velocity_estimated",
              "joint_torque_measured", "joint_torque_commanded", "joint_torque_external"):
        setattr(msg, f, list(getattr(msg, f))[:6])
    return msg.encode()


def _past_the_limit(listener) -> bytes:
    msg = _status(listener.last_status)
    q = list(msg.joint_position_measured)
    q[0] = 3.0  # the IIWA14's joint 1 stops at 170 deg (2.967 rad)
    msg.joint_position_measured = q
    msg.utime += 1000
    return msg.encode()


# Faults on the wire: a rogue message on the left arm's status channel, sent every 5 ms from 1.5 s after
# the first command until the controller stops (at most 5 s), made from what the arm last said
WIRE_FAULTS = {
    "malformed": ("IIWA_STATUS_LEFT", lambda listener: os.urandom(37)),
    "camera_malformed": ("CAMERA_IMAGES", lambda listener: os.urandom(37)),
    # a stale second source: the arm's first status again (its clock goes back, its joints jump back)
    "duplicate": ("IIWA_STATUS_LEFT", lambda listener: listener.first_status),
    "nan_status": ("IIWA_STATUS_LEFT", _nan_status),
    "wrong_joints": ("IIWA_STATUS_LEFT", _six_joints),
    "joint_limit": ("IIWA_STATUS_LEFT", _past_the_limit),
}
MID_RUN = ("server_killed", "interrupt", *WIRE_FAULTS)


def server(out: Path, extra=()):
    return subprocess.Popen([PY, "-m", "shaping.sim_server", *SCENARIO, "--lcm_url", URL,
                             "--truth_report", str(out), *extra], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


# The simulated robot's status thread shares 2 cores with the server's renderer, the controller and
# this listener: gaps of 51 ms were seen, over the 50 ms default meant for a real robot's 200 Hz.
STATUS_TIMEOUT_S = 0.25
# The simulated robot's clock is its simulation time: it stands while the server renders a frame or its
# physics falls behind on a loaded machine (a real robot's FRI clock never stands).
CLOCK_STALL_S = 5.0


def controller(report: Path, hardware: str = "", other: str = "", one_url: bool = True,
               status_timeout: float = STATUS_TIMEOUT_S):
    text = "{hardware: {status_timeout_s: %g, clock_stall_s: %g%s}%s}" % (
        status_timeout, CLOCK_STALL_S, (", " + hardware) if hardware else "", (", " + other) if other else "")
    return subprocess.Popen([PY, str(ROOT / "run_diagram.py"), *SCENARIO, "--hardware",
                             *(["--lcm_url", URL] if one_url else []),
                             "--no-meshcat", "--quiet", "--report", str(report), "--camera_png", "", "--plots", "",
                             "--scenario_text", text],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _read(path: Path):
    return json.loads(path.read_text()) if path.is_file() else None


def main(mode: str, out_path: str) -> int:
    work = Path(out_path).with_suffix("")
    work.mkdir(parents=True, exist_ok=True)
    truth, report = work / "truth.json", work / "report.json"
    result = {"mode": mode}
    listener = CommandListener()
    # LCM_CELL_BUSY=N: N processes that only burn a core, beside the cell (a loaded machine)
    busy = [subprocess.Popen([PY, "-c", "while True: pass"]) for _ in range(int(os.environ.get("LCM_CELL_BUSY", "0")))]
    srv = None
    if mode == "drake_robot":  # a robot of Drake's own drivers (tests/drake_robot.py), not shaping.sim_server
        srv = subprocess.Popen([PY, str(ROOT / "tests" / "drake_robot.py"), str(work / "robot.json"), "120"],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        time.sleep(0.5)
    elif mode != "no_robot":
        srv = server(truth, ["--camera_stops_at", "0.3"] if mode == "camera_stops" else [])
        time.sleep(0.5)
        if mode != "camera_stops":  # (its camera stops at 0.3 s of the server's clock: the controller must be
            # connecting by then, as it was before this wait)
            result["robot_start_wait_s"] = listener.wait_until_running()
    t0 = time.monotonic()
    if mode == "teach":
        ctl = subprocess.Popen([PY, "-m", "shaping.teach", "--scenario_file", str(ROOT / "diagrams" / "teach.yaml"),
                                "--scenario_name", "sponge_bend", "--hardware", "--lcm_url", URL, "--frames", "3",
                                "--scenario_text", "{hardware: {status_timeout_s: %g, clock_stall_s: %g}}" % (
                                    STATUS_TIMEOUT_S, CLOCK_STALL_S),
                                "--out", str(work / "goal.ply")],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    elif mode == "no_robot":
        ctl = controller(report, hardware="connect_timeout_s: 1.0")
    elif mode == "drake_robot":
        sys.path.insert(0, str(ROOT / "tests"))
        import drake_robot

        from shaping.cell.config import Scenario

        # Drake's simulated driver publishes its status on the simulation's clock: at a real-time factor of
        # 0.2 (its renderer on 2 cores) a 5 ms period is 25 ms of wall time, and a rendered frame holds
        # it for 60 ms more (the point of shaping.sim.status_publisher for our own robot)
        ctl = controller(report, hardware=drake_robot.HARDWARE_KEYS + ", connect_timeout_s: 60",
                         other=drake_robot.OTHER_KEYS % Scenario().camera.name, one_url=False, status_timeout=1.0)
    elif mode == "camera_stops":
        ctl = controller(report, other="vision: {max_blind_iterations: 2}")
    elif mode in MID_RUN:
        # a target it cannot meet and no stall stop: the event comes mid-run however fast the
        # controller is
        ctl = controller(report, other="controller: {error_threshold: 0.001, stall_iterations: 0}")
    else:
        ctl = controller(report, other=os.environ.get("LCM_CELL_OVERLAY", ""))
    event_at = None
    if mode in MID_RUN:
        # mid-run: once the controller is commanding the arms
        while time.monotonic() - t0 < 120 and not listener.times["IIWA_COMMAND_LEFT"]:
            time.sleep(0.05)
        time.sleep(1.5)
        event_at = time.monotonic()
        first = listener.times["IIWA_COMMAND_LEFT"]
        result["event_after_first_command_s"] = event_at - first[0] if first else None
        if mode == "server_killed":
            srv.kill()
        elif mode in WIRE_FAULTS:
            from pydrake.lcm import DrakeLcm

            bad = DrakeLcm(URL)
            channel, make = WIRE_FAULTS[mode]
            # a broken publisher keeps sending: every 5 ms until the controller stops (at most 5 s), so a
            # datagram dropped on a busy machine, or one drained in the same pump as a late status, does
            # not leave the run going on to max_iterations (seen once in CI)
            sent = 0
            while ctl.poll() is None and time.monotonic() - event_at < 5.0:
                bad.Publish(channel, make(listener))
                sent += 1
                time.sleep(0.005)
            result["garbage_messages_sent"] = sent
        else:
            ctl.send_signal(signal.SIGINT)
    try:
        stdout, stderr = ctl.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        ctl.kill()
        stdout, stderr = ctl.communicate()
        result["controller_timed_out"] = True
    result["controller_wall_s"] = time.monotonic() - t0
    # The server holds the arms where the controller left them. Its sim runs at a real-time factor of
    # 0.1-0.2 here, so a fixed 0.3 s of wall time was 0.03-0.06 s of sim: a test that judges the hold on the
    # truth's last samples (every 0.2 s of sim) judged the last step's settling instead whenever the
    # controller's claim and exit came quickly after it (CI once: 5.1 mm between the last sample and the
    # one 0.4 s before). So the server runs until 0.6 s of sim (three samples) have passed since the
    # controller exited, 30 s of wall time at most.
    exit_truth = _read(truth)
    t_exit = exit_truth["time_s"] if exit_truth else None
    held = 0.0
    deadline = time.monotonic() + 30.0
    while t_exit is not None and srv is not None and srv.poll() is None and time.monotonic() < deadline:
        now = _read(truth)
        held = (now["time_s"] - t_exit) if now else held
        if held >= 0.6:
            break
        time.sleep(0.1)
    result["server_hold_after_exit_s"] = held
    time.sleep(0.3)
    if srv is not None and srv.poll() is None:
        srv.send_signal(signal.SIGINT)
    if srv is not None:
        result["server_output"] = srv.communicate(timeout=60)[0][-2000:]
        result["server_rc"] = srv.returncode
    listener.stop()
    for p in busy:
        p.kill()
        p.wait()
    result["busy_processes"] = len(busy)
    if mode == "drake_robot" and (work / "robot.json").is_file():
        robot = json.loads((work / "robot.json").read_text())
        result["robot"] = {k: robot[k] for k in ("sim_time_s", "realtime_factor", "true_error_m",
                                                  "true_error_at_stop_m", "scoring_hold_s", "hold_trail")}
        # what the robot received, checked as the gate's output is; stamps against the robot's own
        result["robot_command_checks"] = command_checks({f"IIWA_COMMAND_{s.upper()}": robot["commands"][s]
                                                         for s in robot["commands"]})
        result["robot_commands"] = {s: len(v) for s, v in robot["commands"].items()}
    if mode == "teach" and (work / "goal.yaml").is_file():
        import yaml

        result["goal_yaml"] = yaml.safe_load((work / "goal.yaml").read_text())
        result["goal_dir"] = str(work)
    result.update(controller_rc=ctl.returncode, controller_stdout=stdout[-4000:], controller_stderr=stderr[-4000:],
                  report=_read(report), truth=_read(truth))
    status = np.diff(listener.times["IIWA_STATUS_LEFT"])  # the simulated robot's status rate, as heard
    result["status_gap_s"] = {"max": float(status.max()), "p99": float(np.percentile(status, 99)),
                              "median": float(np.median(status)), "count": int(len(status) + 1),
                              # where the long ones were: seconds after the first status, and how long
                              "long": [[float(listener.times["IIWA_STATUS_LEFT"][i] - listener.times["IIWA_STATUS_LEFT"][0]),
                                        float(status[i])] for i in np.flatnonzero(status > 0.05)[:20]]
                              } if len(status) else None
    result["command_checks"] = command_checks(listener.commands)
    cmds = listener.times["IIWA_COMMAND_LEFT"] + listener.times["IIWA_COMMAND_RIGHT"]
    result["commands"] = len(cmds)
    if event_at is not None:
        result["commands_after_event"] = sorted(t - event_at for t in cmds if t > event_at)
        # ... and after the last status the bus heard (a killed server's status process stops when the kernel
        # has torn the server down, tens of ms after the signal on a loaded machine)
        heard = [t for t in listener.times["IIWA_STATUS_LEFT"] if t <= event_at + 5.0]
        last = heard[-1] if heard else event_at
        result["commands_after_last_status"] = sorted(t - last for t in cmds if t > last)
    Path(out_path).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    os.environ["LCM_DEFAULT_URL"] = URL
    sys.exit(main(sys.argv[1], sys.argv[2]))
