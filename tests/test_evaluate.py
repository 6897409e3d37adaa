"""shaping-evaluate: methods side by side on a suite, streamed to JSON lines
that survive a kill and resume; the summary's counts are the rows' counts;
the suites are the benchmarks' own tasks."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from shaping.evaluate import read_rows, summarize
from shaping.suites import heldout_task, load_task, suite_tasks

ROOT = Path(__file__).resolve().parent.parent
# Two small tasks on the default sponge: a bend and a twist, a few iterations each.
SUITE = """\
bend_small: {controller: {max_iterations: 3}, target: {left: {translation: [0, -0.005, 0], rpy_deg: [0, 0, 8]},
             right: {translation: [0, 0.005, 0], rpy_deg: [0, 0, -8]}}}
twist_small: {controller: {max_iterations: 3}, target: {left: {translation: [0, 0, 0], rpy_deg: [0, 8, 0]},
              right: {translation: [0, 0, 0], rpy_deg: [0, -8, 0]}}}
"""


def _evaluate(*args, **kw):
    return subprocess.run([sys.executable, "-m", "shaping.evaluate", *args], capture_output=True, text=True,
                          timeout=600, **kw)


def _check_summary(out: Path, methods, n_tasks):
    rows = read_rows(out / "results.jsonl")
    assert sorted((r["task"], r["method"]) for r in rows) == sorted(
        (t, m) for t in ("bend_small", "twist_small")[:n_tasks] for m in methods)  # each pair once
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True
    assert summary["methods"] == json.loads(json.dumps(summarize(rows)))["methods"]
    for m in methods:
        s, sel = summary["methods"][m], [r for r in rows if r["method"] == m]
        assert s["tasks"] == len(sel) == n_tasks
        assert s["claimed"] == sum(r["success"] for r in sel)
        assert s["true_success"] == sum(r["true_success"] for r in sel)
        assert s["false_successes"] == sum(r["success"] and not r["true_success"] for r in sel) == 0
        assert s["by_object"]["sponge"]["tasks"] == n_tasks
    assert (out / "summary.png").stat().st_size > 10_000
    return rows, summary


def test_two_tasks_by_two_methods_stream_rows_and_a_summary_that_counts_them(tmp_path):
    suite = tmp_path / "small.yaml"
    suite.write_text(SUITE)
    r = _evaluate("--suite", str(suite), "--methods", "default", "camera_off", "--out", str(tmp_path / "ev"),
                  "--workers", "2", "--runs-per-worker", "1")
    assert r.returncode == 0, r.stdout + r.stderr
    rows, summary = _check_summary(tmp_path / "ev", ["default", "camera_off"], 2)
    # each run in a worker process of its own: a replaced worker frees what its runs left behind
    assert len({row["worker_pid"] for row in rows}) == 4
    by = {(row["task"], row["method"]): row for row in rows}
    for task in ("bend_small", "twist_small"):
        assert by[(task, "default")]["success"] is True  # the camera confirms these small shapes
        assert by[(task, "default")]["final_true_error_m"] < by[(task, "default")]["error_threshold_m"]
        assert by[(task, "camera_off")]["success"] is False  # a blind run never succeeds
        assert by[(task, "camera_off")]["stop_reason"] == "model_converged"
        assert "vision: {enabled: false}" in by[(task, "camera_off")]["scenario_text"]
    # what ran is recorded: the method's overlay on the task's own
    assert "max_iterations: 3" in by[("bend_small", "default")]["scenario_text"]


def test_a_killed_evaluation_keeps_its_finished_rows_and_resume_runs_only_the_rest(tmp_path):
    suite = tmp_path / "small.yaml"
    suite.write_text(SUITE)
    out = tmp_path / "ev"
    args = ["--suite", str(suite), "--methods", "default", "paper", "--out", str(out), "--workers", "1"]
    p = subprocess.Popen([sys.executable, "-m", "shaping.evaluate", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and len(read_rows(out / "results.jsonl")) < 1:
            time.sleep(0.2)
            assert p.poll() is None, p.stdout.read()
    finally:
        os.killpg(p.pid, signal.SIGKILL)  # the command and its workers, mid-run
        p.wait(timeout=30)
    with open(out / "results.jsonl", "a") as f:
        f.write('{"suite": "small", "task": "twist_sm')  # a line cut short by the kill
    before = read_rows(out / "results.jsonl")
    assert 1 <= len(before) < 4
    assert not (out / "summary.json").exists()
    assert _evaluate(*args).returncode == 2  # results there: no silent overwrite without --resume
    r = _evaluate(*args, "--resume")
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"{len(before)} done, {4 - len(before)} to run" in r.stdout
    rows, _ = _check_summary(out, ["default", "paper"], 2)
    kept = {(b["task"], b["method"]): b for b in before}
    for row in rows:  # the rows from before the kill are kept as they were, not run again
        if (row["task"], row["method"]) in kept:
            assert row == kept[(row["task"], row["method"])]


@pytest.mark.parametrize("args, words", [
    (["--suite", "table5", "--methods", "default"], "unknown suite 'table5'"),
    (["--suite", "table4", "--methods", "default", "magic"], "unknown method(s) ['magic']"),
    (["--suite", "heldout", "--count", "0"], "--count must be in [1, 10000]"),
    (["--suite", "table4", "--first", "11"], "has no tasks"),
    (["--suite", "table4", "--runs-per-worker", "0"], "--runs-per-worker must be in [1, 10000]"),
])
def test_bad_arguments_are_refused_by_name(tmp_path, args, words):
    r = _evaluate(*args, "--out", str(tmp_path / "ev"))
    assert r.returncode == 2
    assert words in r.stderr


def test_the_suites_are_the_benchmarks_tasks():
    assert len(suite_tasks("table4")) == 11
    held = suite_tasks("heldout", count=2)
    assert [t.object for t in held] == ["sponge", "thin_convoluted_foam", "foam_noodle"] * 2
    # the held-out draws are the ones the committed held-out results ran (same seeds, same text)
    rows = json.loads((ROOT / "benchmarks" / "results" / "heldout.json").read_text())["rows"]
    for row in rows:
        assert heldout_task(row["task"], row["attempt"])[0] == row["scenario_text"]
    assert {t.object for t in suite_tasks("shaping")} == {"sponge", "foam_noodle"}


def test_progress_is_plain_lines_in_a_log_and_a_bar_in_a_terminal():
    import io

    from shaping.progress import Progress

    log = io.StringIO()
    with Progress(3, "work", stream=log) as p:
        p.step("first")
        p.step("second")
    lines = log.getvalue().splitlines()
    assert len(lines) == 2 and lines[0].startswith("work: 1/3 (") and lines[0].endswith("first")
    assert lines[1].startswith("work: 2/3 (") and "left)" in lines[1]

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    term = Terminal()
    with Progress(2, "work", stream=term) as p:
        p.step()
        p.step("done")
    assert "100%" in term.getvalue() and "2/2" in term.getvalue() and "\r" in term.getvalue()  # tqdm's bar


def test_a_goal_task_is_taught_once_per_machine_then_shaped_to(tmp_path, monkeypatch):
    """The goals suite: held-out draws from their own seeds, each target
    taught in simulation where the task runs (the camera's fused cloud, one
    view, with the plant's true shape kept for scoring), cached so that the
    methods of one goal share it, then shaped to from rest; the open loop
    ends where the target fit's poses put it and claims nothing the camera
    contradicts."""
    from shaping.evaluate import run_pair

    monkeypatch.setenv("SHAPING_GOAL_CACHE", str(tmp_path / "goals"))
    tasks = suite_tasks("goals", count=1)
    assert [t.name for t in tasks] == ["goal_0", "goal_1", "goal_2"]
    assert sorted(t.object for t in tasks) == ["foam_noodle", "sponge", "thin_convoluted_foam"]
    assert all("target:" not in t.scenario_text for t in tasks)  # the target is what gets taught
    sponge = next(t for t in tasks if t.object == "sponge")
    t0 = time.perf_counter()
    scenario, _, text = load_task(sponge)
    first_s = time.perf_counter() - t0
    goal = Path(scenario.target.taught)
    assert goal.is_file() and goal.parent.parent == tmp_path / "goals"
    taught = yaml.safe_load(goal.read_text())
    assert taught["frame"] == "world" and (goal.parent / taught["ground_truth_file"]).is_file()
    # the second method of the same goal reads it from the cache: nothing taught again
    before = sorted(p.name for p in (tmp_path / "goals").iterdir())
    t0 = time.perf_counter()
    again = load_task(sponge, "{controller: {method: open_loop}}")
    assert again[0].target.taught == str(goal) and time.perf_counter() - t0 < 0.5 * first_s
    assert sorted(p.name for p in (tmp_path / "goals").iterdir()) == before
    row = run_pair(sponge.as_dict(), "open_loop")
    assert "error" not in row, row.get("error")
    assert row["suite"] == "goals" and row["task"] == sponge.name and row["final_true_error_m"] is not None
    assert not row["success"] or row["true_success"]  # never a false claim


def test_the_readme_table_is_the_summarys_counts():
    """benchmarks/baselines.py --markdown: the README's table of a suite,
    made from the summary the evaluation wrote (no figure typed by hand)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from baselines import markdown

    def row(task, obj, method, success, true_success, e):
        return {"suite": "s", "task": task, "object": obj, "method": method, "success": success,
                "true_success": true_success, "true_success_sustained": true_success, "final_true_error_m": e,
                "iterations": 3, "task_time_ratio": 2.0}

    rows = [row("a", "sponge", "default", True, True, 0.01), row("b", "foam_noodle", "default", False, True, 0.03),
            row("a", "sponge", "open_loop", True, False, 0.06), row("b", "foam_noodle", "open_loop", False, False, 0.2)]
    lines = markdown(summarize(rows)).splitlines()
    assert lines[0].split(" | ")[-2:] == ["sponge", "foam_noodle |"]
    assert lines[2] == ("| `default` (pca_servo) | 2 | 2 / 1 / 0 | 2 | 0.020 | 0.028 | 3 | 2.00 | 1 / 1 / 0 | "
                        "1 / 0 / 0 |")
    assert lines[3].startswith("| `open_loop` | 2 | 0 / 1 / 1 |")
