"""The Meshcat UI as a user sees it: a headless chromium (tests/browser.py)
opens the pages, moves the sliders, clicks the buttons and the tests read
the pixels of its screenshots. The screenshots are kept under
out/browser/ for a look."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from browser import (browser_page, click_button, colour_box, colour_fraction, open_controls, set_slider,
                     wait_rendered, wait_until)

ROOT = Path(__file__).resolve().parent.parent
SHOTS = ROOT / "out" / "browser"


def _save(name: str, rgb: np.ndarray) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(SHOTS / f"{name}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


class _Command:
    """A command of ours in a subprocess, its output collected as it comes."""

    def __init__(self, *args):
        self.p = subprocess.Popen([sys.executable, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True, cwd=ROOT)
        self.lines: list[str] = []
        threading.Thread(target=lambda: [self.lines.append(line) for line in self.p.stdout], daemon=True).start()

    def wait_for(self, pattern: str, timeout_s: float = 180.0) -> re.Match:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in list(self.lines):
                m = re.search(pattern, line)
                if m:
                    return m
            assert self.p.poll() is None, "".join(self.lines)
            time.sleep(0.1)
        raise AssertionError(f"no {pattern!r} in {timeout_s} s:\n" + "".join(self.lines))

    def finish(self, timeout_s: float = 300.0) -> int:
        try:
            return self.p.wait(timeout=timeout_s)
        finally:
            if self.p.poll() is None:
                self.p.kill()


def _scene(rgb: np.ndarray) -> np.ndarray:
    """The 3D view left of Meshcat's control panel (its sliders are blue)."""
    return rgb[:, : int(rgb.shape[1] * 0.74)]


def test_the_target_picker_previews_in_stress_colours_and_shape_it_starts_the_loop(tmp_path):
    report = tmp_path / "report.json"
    cmd = _Command("-m", "shaping.run", "--pick_target", "--realtime_rate", "0", "--no-keep_open", "--camera_png", "",
                   "--plots", "", "--report", str(report), "--scenario_text",
                   "{controller: {max_iterations: 3}}")
    try:
        url = cmd.wait_for(r"Move the sliders in Meshcat \((http://\S+)\)").group(1)
        with browser_page() as page:
            page.goto(url)
            warm = lambda img: colour_fraction(img, "green") + colour_fraction(img, "red")  # noqa: E731
            # at rest the preview is unstressed: blue, nothing near the limit
            rest = _scene(wait_until(page, lambda img: colour_fraction(_scene(img), "blue") > 0.003,
                                     "the blue preview at rest"))
            rest = _scene(wait_rendered(page))
            _save("picker_rest", rest)
            assert colour_fraction(rest, "blue") > 0.003
            assert colour_fraction(rest, "red") < 0.2 * colour_fraction(rest, "blue")
            open_controls(page)
            set_slider(page, "right yaw", 30)
            set_slider(page, "left yaw", -30)
            # the preview moved and its colours followed the stress: blue at rest, green to red where it bends
            wait_until(page, lambda img: warm(_scene(img)) > max(0.003, 3 * warm(rest)), "the stressed preview")
            bent = _scene(wait_rendered(page))
            _save("picker_bent", bent)
            assert warm(bent) > 0.003
            assert warm(bent) > 3 * warm(rest)
            assert colour_fraction(bent, "blue") < colour_fraction(rest, "blue")
            click_button(page, "Shape it")
            target = cmd.wait_for(r"target: (.*)", timeout_s=30).group(1)
            assert "30.0" in target and "-30.0" in target
        assert cmd.finish() in (0, 3), "".join(cmd.lines)  # the loop ran to a stop, reported
    finally:
        if cmd.p.poll() is None:
            cmd.p.kill()
    r = json.loads(report.read_text())
    assert r["iterations"] >= 1 and r["stop_reason"]
    assert r["estimated_error_m"][0] > 0.05  # it set out for the picked, bent target, not the scenario's


def _run_with_meshcat(tmp_path):
    from shaping.cell.loading import load_scenario
    from shaping.closed_loop import run_shaping
    from shaping.run import save_html
    from shaping.viewer import frame_meshcat_view, make_meshcat

    from shaping.scenarios import scenario_path

    sc = load_scenario(scenario_path("shaping.yaml"), "sponge_bend_z", "{controller: {max_iterations: 2}}")
    meshcat = make_meshcat()
    frame_meshcat_view(meshcat, sc)
    report = run_shaping(sc, "browser", meshcat)
    html = tmp_path / "run.html"
    size = save_html(meshcat, html)
    return meshcat, report, html, size


def _shows_object_estimate_and_target(rgb: np.ndarray) -> bool:
    """Where the target is drawn (red wireframe), the controller's estimate
    (blue wireframe) and the plant's object (yellow: simulation ground
    truth, for the picture) are drawn too."""
    if colour_fraction(rgb, "red") <= 0.002:
        return False
    there = colour_box(rgb, "red")
    return (there.shape[0] > 40 and there.shape[1] > 80  # the object fills a good part of the view
            and colour_fraction(there, "blue") > 0.015 and colour_fraction(there, "yellow") > 0.02)


def test_the_replay_page_and_its_static_html_show_the_object_the_estimate_and_the_target(tmp_path):
    meshcat, report, html, size = _run_with_meshcat(tmp_path)
    assert report["iterations"] >= 1
    with browser_page() as page:
        page.goto(meshcat.web_url())
        live = wait_until(page, _shows_object_estimate_and_target, "the object, the estimate and the target")
        _save("replay_live", live)
        assert page.locator("li.title", has_text="Animations").count() == 1
    del meshcat  # the server is gone: the file must stand alone
    assert size > 100_000 and "<html" in html.read_text()[:2000].lower()
    with browser_page() as page:
        page.goto(html.as_uri())
        static = wait_until(page, _shows_object_estimate_and_target, "the object, the estimate and the target")
        _save("replay_static_html", static)


def test_the_teach_tools_record_button_in_a_browser_records_where_the_sliders_put_the_grippers(tmp_path):
    from shaping.cell.goal import read_taught
    from shaping.cell.loading import load_scenario
    from shaping.cell.model import MakeCellModel
    from shaping.cell.poses import pose_step

    out = tmp_path / "goal.ply"
    cmd = _Command("-m", "shaping.teach", "--sliders", "--frames", "2", "--out", str(out))
    try:
        url = cmd.wait_for(r"move the sliders in Meshcat \((http://\S+)\)").group(1)
        with browser_page() as page:
            page.goto(url)
            wait_rendered(page)
            open_controls(page)
            set_slider(page, "left y", -1.5)
            set_slider(page, "right y", 1.5)
            time.sleep(5.0)  # the arms follow at 2 cm/s
            click_button(page, "Record")
            assert cmd.finish(120) == 0, "".join(cmd.lines)
    finally:
        if cmd.p.poll() is None:
            cmd.p.kill()
    assert yaml.safe_load(out.with_suffix(".yaml").read_text())["frames_fused"] == 2
    goal = read_taught(out.with_suffix(".yaml"))
    rest = MakeCellModel(load_scenario(scenario_text="{}")).grasp.X_WG
    d = pose_step(rest, goal.X_WG)  # (left xyz, left rpy, right xyz, right rpy) from rest
    np.testing.assert_allclose(d[[1, 7]], [-0.015, 0.015], atol=0.002)
    assert np.abs(d[[0, 2, 6, 8]]).max() < 0.002
