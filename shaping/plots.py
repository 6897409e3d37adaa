"""Pictures of a run for a person: the errors per iteration and the stage
timings as a PNG, and the camera's frame with the target (red) and the
estimate (blue) drawn on it."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def project_points(points_W: np.ndarray, X_WC, info) -> np.ndarray:
    """Pixel coordinates (k, 2) of world points seen by a pinhole camera
    (Drake camera frame: z forward, x right, y down); NaN behind it."""
    X_CW = X_WC.inverse()
    p = points_W @ X_CW.rotation().matrix().T + X_CW.translation()
    with np.errstate(divide="ignore", invalid="ignore"):
        u = info.focal_x() * p[:, 0] / p[:, 2] + info.center_x()
        v = info.focal_y() * p[:, 1] / p[:, 2] + info.center_y()
    uv = np.column_stack([u, v])
    uv[p[:, 2] <= 0] = np.nan
    return uv


def overlay(rgb: np.ndarray, layers) -> np.ndarray:
    """Draws point layers [(uv (k, 2), (r, g, b))] on a copy of an RGB image."""
    import cv2

    out = np.ascontiguousarray(rgb.copy())
    for uv, color in layers:
        for u, v in uv[np.isfinite(uv).all(axis=1)]:
            cv2.circle(out, (int(round(u)), int(round(v))), 1, tuple(int(c) for c in color), -1)
    return out


def save_plots(report: dict, path) -> str:
    """The errors per iteration (estimated, observed, true) and the stage
    timings of a run, as one PNG; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4))
    est = report["estimated_error_m"]
    ax.plot(range(len(est)), est, "o-", label="estimated e (model, eq. 28)")
    if report.get("true_error_m"):
        ax.plot(range(len(report["true_error_m"])), report["true_error_m"], "s--", label="true e (sim ground truth)")
    ax.axhline(report["error_threshold_m"], color="k", lw=0.8, ls=":", label="threshold")
    obs = [np.nan if v is None else v for v in report.get("observed_error_m") or []]
    if obs and np.isfinite(obs).any():
        ax2 = ax.twinx()
        ax2.plot(range(len(obs)), 1e3 * np.asarray(obs, float), "^-", color="tab:green", label="observed (camera)")
        ax2.set_ylabel("observed error [mm]", color="tab:green")
    ax.set_xlabel("iteration")
    ax.set_ylabel("shape error [m]")
    ax.set_title(f"{report['scenario'] or report['object']}: {report['stop_reason']}")
    handles = ax.get_legend_handles_labels()
    if obs and np.isfinite(obs).any():
        h2 = ax2.get_legend_handles_labels()
        handles = (handles[0] + h2[0], handles[1] + h2[1])
    ax.legend(*handles, loc="upper right", fontsize=8)
    stages = {k: (v or 0.0) * 1e3 for k, v in report["stages_s"].items()}
    colours = {"SIM": "tab:blue", "CAMERA": "tab:purple", "IMPROC": "tab:orange", "CORREC": "tab:green",
               "CTRL": "tab:gray"}
    bx.bar(list(stages), list(stages.values()), color=[colours.get(k, "tab:gray") for k in stages])
    bx.set_ylabel("median per iteration [ms]")
    bx.set_title("stages (SIM: FEM, CAMERA: frame read (render in sim),\nIMPROC: cloud, CORREC: fit, CTRL: rest)",
                 fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return str(path)
