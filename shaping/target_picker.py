"""Choosing a target in Meshcat (paper: Target Selection): sliders move each
gripper from its grasp pose, the controller's FEM model shows the shape it
predicts there, coloured by von Mises stress, and a button hands the
displacements to the shaping loop as the scenario's `target`.

    python run_diagram.py --pick_target
"""

from __future__ import annotations

import time

import numpy as np
from pydrake.geometry import Meshcat

from shaping.cell.config import GripperDisplacement, TargetConfig
from shaping.controller.estimator import FemShapeEstimator
from shaping.controller.fem import FemError
from shaping.cell.grasp import Grasp, target_poses
from shaping.cell.poses import SIDES

AXES = (("x", "translation", 0), ("y", "translation", 1), ("z", "translation", 2),
        ("roll", "rpy_deg", 0), ("pitch", "rpy_deg", 1), ("yaw", "rpy_deg", 2))
BUTTON = "Shape it"


def slider_name(side: str, axis: str) -> str:
    return f"{side} {axis} [{'cm' if axis in 'xyz' else 'deg'}]"


def stress_colors(values: np.ndarray, vmax: float) -> np.ndarray:
    """RGB (3, n) in [0, 1]: blue at zero stress, through green, to red at vmax."""
    t = np.clip(np.asarray(values, float) / max(vmax, 1e-12), 0.0, 1.0)
    r = np.clip(2 * t - 1, 0, 1)
    g = 1 - np.abs(2 * t - 1)
    b = np.clip(1 - 2 * t, 0, 1)
    return np.vstack([r, g, b])


def add_displacement_sliders(meshcat: Meshcat, max_translation_cm: float = 8.0, max_rotation_deg: float = 45.0):
    """Sliders for both grippers' displacements from the grasp (cm and
    degrees; world frame, rotations about the grasp point), at zero."""
    for side in SIDES:
        for axis, _, _ in AXES:
            span = max_translation_cm if axis in "xyz" else max_rotation_deg
            meshcat.AddSlider(slider_name(side, axis), -span, span, 0.1 if axis in "xyz" else 0.5, 0.0)


def slider_displacements(meshcat: Meshcat) -> TargetConfig:
    """The displacements the sliders say now."""
    d = {}
    for side in SIDES:
        g = GripperDisplacement()
        for axis, field, i in AXES:
            v = meshcat.GetSliderValue(slider_name(side, axis))
            getattr(g, field)[i] = v / 100.0 if axis in "xyz" else v
        d[side] = g
    return TargetConfig(left=d["left"], right=d["right"])


def set_displacement_sliders(meshcat: Meshcat, target: TargetConfig) -> None:
    """The sliders moved to a target's displacements."""
    for side in SIDES:
        d = getattr(target, side)
        for axis, field, i in AXES:
            v = getattr(d, field)[i]
            meshcat.SetSliderValue(slider_name(side, axis), 100.0 * v if axis in "xyz" else v)


def delete_displacement_sliders(meshcat: Meshcat) -> None:
    for side in SIDES:
        for axis, _, _ in AXES:
            meshcat.DeleteSlider(slider_name(side, axis))


class TargetPicker:
    """Sliders for both grippers' displacements (cm, degrees; world frame,
    rotations about the grasp point), a stress-coloured preview of the
    model's shape there, and a button that accepts it. The colour scale
    tops out at `von_mises_limit` when one is set, so red means 'at the
    limit'."""

    def __init__(self, meshcat: Meshcat, estimator: FemShapeEstimator, grasp: Grasp,
                 von_mises_limit: float | None = None, max_translation_cm: float = 8.0, max_rotation_deg: float = 45.0,
                 path: str = "/target_picker"):
        self.meshcat, self.estimator, self.grasp = meshcat, estimator, grasp
        self.limit = von_mises_limit
        self.path = path
        add_displacement_sliders(meshcat, max_translation_cm, max_rotation_deg)
        meshcat.AddButton(BUTTON)
        self._clicks = meshcat.GetButtonClicks(BUTTON)
        self.message = ""

    def target(self) -> TargetConfig:
        """The displacements the sliders say now."""
        return slider_displacements(self.meshcat)

    def preview(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Solves and draws the model's shape at the sliders' poses; returns
        (nodes (n, 3), von Mises per node) or None when the model has no
        equilibrium there (the message says why). The message gives the
        element peak, which is what the stress limit is checked on."""
        t = self.target()
        X = target_poses(self.grasp, t)
        try:
            x, vm_element = self.estimator.predict(X)
        except FemError as e:
            self.message = f"no equilibrium for these displacements: {e}"
            return None
        vm = self.estimator.fem.stress(x)[1]  # per node, for the colours
        peak = float(vm_element.max())
        mesh = self.estimator.mesh
        vmax = self.limit if self.limit else max(float(vm.max()), 1.0)
        self.message = f"max von Mises {peak / 1e3:.0f} kPa" + (
            f" ({100 * peak / self.limit:.0f} % of the limit)" if self.limit else "")
        self.meshcat.SetTriangleColorMesh(self.path, mesh.visual_positions(x).T, mesh.visual_tris.T.astype(np.int32),
                                          stress_colors(mesh.visual_values(vm), vmax))
        return x, vm

    def accepted(self) -> bool:
        return self.meshcat.GetButtonClicks(BUTTON) > self._clicks

    def wait(self, poll_s: float = 0.1, timeout_s: float | None = None) -> TargetConfig | None:
        """Previews whenever a slider moves, until the button is pressed
        (returns the target) or the timeout passes (returns None)."""
        start, last = time.monotonic(), None
        while timeout_s is None or time.monotonic() - start < timeout_s:
            t = self.target()
            key = repr(t)
            if key != last:
                self.preview()
                last = key
            if self.accepted():
                return t
            time.sleep(poll_s)
        return None

    def close(self) -> None:
        delete_displacement_sliders(self.meshcat)
        self.meshcat.DeleteButton(BUTTON)
        self.meshcat.Delete(self.path)
