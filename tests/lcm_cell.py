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

Writes what happened (exit codes, the controller's report, the server's
truth report, when commands were seen on the bus) as JSON to OUT.json.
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

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
URL = "udpm://239.255.76.67:7667?ttl=0"
PY = sys.executable
SCENARIO = ["--scenario_file", str(ROOT / "diagrams" / "shaping.yaml"), "--scenario_name", "sponge_bend_z"]


class CommandListener:
    """Records the wall time of every IIWA command on the bus."""

    def __init__(self):
        from pydrake.lcm import DrakeLcm

        self.times = {"IIWA_COMMAND_LEFT": [], "IIWA_COMMAND_RIGHT": [], "IIWA_STATUS_LEFT": []}
        self._lcm = DrakeLcm(URL)
        for ch in self.times:
            self._lcm.Subscribe(ch, lambda data, ch=ch: self.times[ch].append(time.monotonic()))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            self._lcm.HandleSubscriptions(5)

    def stop(self):
        self._stop.set()
        self._thread.join()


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


def controller(report: Path, hardware: str = "", other: str = ""):
    text = "{hardware: {status_timeout_s: %g, clock_stall_s: %g%s}%s}" % (
        STATUS_TIMEOUT_S, CLOCK_STALL_S, (", " + hardware) if hardware else "", (", " + other) if other else "")
    return subprocess.Popen([PY, str(ROOT / "run_diagram.py"), *SCENARIO, "--hardware", "--lcm_url", URL,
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
    if mode != "no_robot":
        srv = server(truth, ["--camera_stops_at", "0.3"] if mode == "camera_stops" else [])
        time.sleep(0.5)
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
    elif mode == "camera_stops":
        ctl = controller(report, other="vision: {max_blind_iterations: 2}")
    elif mode in ("server_killed", "interrupt", "malformed", "camera_malformed"):
        # a target it cannot meet and no stall stop: the event comes mid-run however fast the
        # controller is
        ctl = controller(report, other="controller: {error_threshold: 0.001, stall_iterations: 0}")
    else:
        ctl = controller(report, other=os.environ.get("LCM_CELL_OVERLAY", ""))
    event_at = None
    if mode in ("server_killed", "interrupt", "malformed", "camera_malformed"):
        # mid-run: once the controller is commanding the arms
        while time.monotonic() - t0 < 120 and not listener.times["IIWA_COMMAND_LEFT"]:
            time.sleep(0.05)
        time.sleep(1.5)
        event_at = time.monotonic()
        first = listener.times["IIWA_COMMAND_LEFT"]
        result["event_after_first_command_s"] = event_at - first[0] if first else None
        if mode == "server_killed":
            srv.kill()
        elif mode in ("malformed", "camera_malformed"):
            from pydrake.lcm import DrakeLcm

            bad = DrakeLcm(URL)
            channel = "IIWA_STATUS_LEFT" if mode == "malformed" else "CAMERA_IMAGES"
            # a broken publisher keeps sending: every 20 ms until the controller stops (at most 5 s), so a
            # datagram dropped on a busy machine, or one drained in the same pump as a late status, does
            # not leave the run going on to max_iterations (seen once in CI)
            sent = 0
            while ctl.poll() is None and time.monotonic() - event_at < 5.0:
                bad.Publish(channel, os.urandom(37))
                sent += 1
                time.sleep(0.02)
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
    if mode == "teach" and (work / "goal.yaml").is_file():
        import yaml

        result["goal_yaml"] = yaml.safe_load((work / "goal.yaml").read_text())
        result["goal_dir"] = str(work)
    result.update(controller_rc=ctl.returncode, controller_stdout=stdout[-4000:], controller_stderr=stderr[-4000:],
                  report=_read(report), truth=_read(truth))
    status = np.diff(listener.times["IIWA_STATUS_LEFT"])  # the simulated robot's status rate, as heard
    result["status_gap_s"] = {"max": float(status.max()), "p99": float(np.percentile(status, 99)),
                              "median": float(np.median(status)), "count": int(len(status) + 1)} if len(status) else None
    cmds = listener.times["IIWA_COMMAND_LEFT"] + listener.times["IIWA_COMMAND_RIGHT"]
    result["commands"] = len(cmds)
    if event_at is not None:
        result["commands_after_event"] = sorted(t - event_at for t in cmds if t > event_at)
    Path(out_path).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    os.environ["LCM_DEFAULT_URL"] = URL
    sys.exit(main(sys.argv[1], sys.argv[2]))
