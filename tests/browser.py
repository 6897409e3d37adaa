"""A headless browser for the Meshcat UI tests: Debian's chromium driven by
Playwright (`executable_path`, no browser download), WebGL through
SwiftShader. A test that cannot find the browser fails: setup.sh installs
it (apt's `chromium`, pip's `playwright`)."""

from __future__ import annotations

import contextlib
import os
import shutil
import time

import cv2
import numpy as np

CHROMIUM_ARGS = ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox",
                 "--disable-dev-shm-usage"]


def chromium_path() -> str:
    for name in (os.environ.get("SHAPING_CHROMIUM", ""), "chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name) if name else None
        if path:
            return path
    raise AssertionError("no chromium on PATH: the browser tests need it (bash setup.sh installs Debian's "
                         "chromium; or set SHAPING_CHROMIUM)")


@contextlib.contextmanager
def browser_page(width: int = 1000, height: int = 700):
    """A page of a headless chromium (Playwright's sync API)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium_path(), headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            yield page
        finally:
            browser.close()


def screenshot(page) -> np.ndarray:
    """The page as an RGB image (h, w, 3) uint8."""
    bgr = cv2.imdecode(np.frombuffer(page.screenshot(), np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


# Hue ranges (OpenCV's 0-180 scale) of the colours the scene uses, on saturated pixels only
# (the background, the floor grid and the arms are grey).
HUES = {"red": ((0, 8), (172, 180)), "yellow": ((22, 36),), "green": ((45, 80),), "blue": ((100, 130),)}


def colour_fraction(rgb: np.ndarray, colour: str, min_saturation: int = 110, min_value: int = 60) -> float:
    """The fraction of the image's pixels that are of `colour` (HUES)."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    sat = (s >= min_saturation) & (v >= min_value)
    hit = np.zeros(h.shape, bool)
    for lo, hi in HUES[colour]:
        hit |= (h >= lo) & (h <= hi)
    return float((hit & sat).mean())


def colour_box(rgb: np.ndarray, colour: str, percentile: float = 2.0) -> np.ndarray:
    """The part of the image around the pixels of `colour` (between their
    2nd and 98th percentiles in x and y); an empty image if there are none."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    hit = (hsv[..., 1] >= 110) & (hsv[..., 2] >= 60)
    hue = np.zeros(hit.shape, bool)
    for lo, hi in HUES[colour]:
        hue |= (hsv[..., 0] >= lo) & (hsv[..., 0] <= hi)
    ys, xs = np.nonzero(hit & hue)
    if len(xs) <= 50:
        return rgb[:0, :0]
    x0, x1 = np.percentile(xs, [percentile, 100 - percentile]).astype(int)
    y0, y1 = np.percentile(ys, [percentile, 100 - percentile]).astype(int)
    return rgb[y0:y1 + 1, x0:x1 + 1]


def wait_rendered(page, timeout_s: float = 60.0, settle_s: float = 1.5) -> np.ndarray:
    """Waits until Meshcat's canvas is there and two screenshots `settle_s`
    apart agree (the scene has loaded and stopped changing); returns the last."""
    page.wait_for_selector("canvas", timeout=timeout_s * 1000)
    deadline, last = time.monotonic() + timeout_s, None
    while time.monotonic() < deadline:
        img = screenshot(page)
        if last is not None and np.abs(img.astype(int) - last.astype(int)).mean() < 0.05:
            return img
        last = img
        time.sleep(settle_s)
    return last


def wait_until(page, holds, what: str, timeout_s: float = 90.0, poll_s: float = 0.5) -> np.ndarray:
    """Screenshots until `holds(image)` is true (the scene drawn as
    expected: a loaded machine draws late); returns that image, or fails
    saying what never showed."""
    page.wait_for_selector("canvas", timeout=timeout_s * 1000)
    deadline = time.monotonic() + timeout_s
    while True:
        img = screenshot(page)
        if holds(img):
            return img
        if time.monotonic() > deadline:
            raise AssertionError(f"the page never showed {what} in {timeout_s:.0f} s")
        time.sleep(poll_s)


def open_controls(page) -> None:
    """Opens Meshcat's control panel (dat.GUI), closed when the page loads."""
    button = page.locator(".close-button", has_text="Open Controls")
    if button.count():
        button.first.click()


def set_slider(page, name: str, value: float) -> None:
    """Types a value into a Meshcat slider's number box and presses Enter,
    as a user does; the page sends it to the server."""
    row = page.locator("li.cr.number", has=page.locator("span.property-name", has_text=name))
    box = row.locator("input").first
    box.click()
    box.fill(f"{value:g}")
    box.press("Enter")


def click_button(page, name: str) -> None:
    page.locator("li.cr.function", has=page.locator("span.property-name", has_text=name)).first.click()
