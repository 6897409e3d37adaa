"""Choosing a target with Meshcat sliders: the preview is the model's shape
at the sliders' displacements, coloured by stress."""

import numpy as np
import pytest
from pydrake.geometry import Meshcat, MeshcatParams

from shaping.cell.config import Scenario
from shaping.controller.estimator import FemShapeEstimator
from shaping.cell.grasp import displaced_pose
from shaping.cell.poses import SIDES
from shaping.target_picker import TargetPicker, slider_name, stress_colors


@pytest.fixture(scope="module")
def picker(default_station):
    st = default_station
    est = FemShapeEstimator(st.model_mesh, st.grasp, Scenario().estimator_material)
    meshcat = Meshcat(MeshcatParams(host="localhost"))
    p = TargetPicker(meshcat, est, st.grasp, von_mises_limit=4e5)
    yield p
    p.close()


def test_sliders_give_the_target_and_its_predicted_shape(picker):
    m = picker.meshcat
    m.SetSliderValue(slider_name("right", "yaw"), 12.0)
    m.SetSliderValue(slider_name("left", "z"), 1.5)
    t = picker.target()
    assert t.right.rpy_deg == [0.0, 0.0, 12.0] and t.left.translation == pytest.approx([0.0, 0.0, 0.015])
    x, vm = picker.preview()
    X = {s: displaced_pose(picker.grasp.X_WG[s], getattr(t, s)) for s in SIDES}
    expect, _ = picker.estimator.predict(X)
    np.testing.assert_allclose(x, expect, atol=1e-4)
    assert vm.max() > 1e4 and "% of the limit" in picker.message
    assert not picker.accepted()
    assert picker.wait(poll_s=0.01, timeout_s=0.05) is None  # nobody pressed the button


def test_stress_colours_run_blue_to_red():
    c = stress_colors(np.array([0.0, 0.5, 1.0, 2.0]), 1.0)
    np.testing.assert_allclose(c[:, 0], [0, 0, 1])
    np.testing.assert_allclose(c[:, 1], [0, 1, 0])
    np.testing.assert_allclose(c[:, 2], [1, 0, 0])
    np.testing.assert_allclose(c[:, 3], [1, 0, 0])  # clipped at the limit


def test_a_displacement_without_equilibrium_is_reported(picker):
    m = picker.meshcat
    for axis in ("x", "y", "z"):
        m.SetSliderValue(slider_name("left", axis), 0.0)
    m.SetSliderValue(slider_name("right", "yaw"), 0.0)
    m.SetSliderValue(slider_name("right", "y"), 8.0)  # both ends pushed 8 cm in: the sponge buckles
    m.SetSliderValue(slider_name("left", "y"), -8.0)
    assert picker.preview() is None and "no equilibrium" in picker.message
    m.SetSliderValue(slider_name("right", "y"), 5.0)  # 5 cm each: a crushed but solvable shape, over the limit
    m.SetSliderValue(slider_name("left", "y"), -5.0)
    x, vm = picker.preview()
    assert vm.max() > 4e5 and "% of the limit" in picker.message
