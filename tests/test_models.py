"""Our authored robot models and the grasp IK."""

import os

import numpy as np
import pytest

from shaping.cell import objects
from shaping.cell.config import GraspConfig, StationConfig
from shaping.cell.poses import SIDES
from shaping.cell.grasp import (UnreachableError, compute_grasp, forward_kinematics, make_arms_plant,
                           object_pose, solve_ik)

DIRECTIVES = StationConfig().directives_file


def test_models_resolve_from_the_package_not_the_working_directory(tmp_path):
    cwd = os.getcwd()
    try:
        os.chdir(tmp_path)
        plant = make_arms_plant(DIRECTIVES)
    finally:
        os.chdir(cwd)
    assert plant.num_positions() == 14 and plant.num_actuators() == 14


def test_iiwa_model_matches_the_data_sheet():
    plant = make_arms_plant(DIRECTIVES)
    ranges = np.radians([170, 120, 170, 120, 170, 120, 175])
    speeds = np.radians([85, 85, 100, 75, 130, 135, 135])
    torques = np.array([320, 320, 176, 176, 110, 40, 40], float)
    np.testing.assert_allclose(plant.GetPositionUpperLimits()[:7], ranges, rtol=1e-6)
    np.testing.assert_allclose(plant.GetPositionLowerLimits()[7:], -ranges, rtol=1e-6)
    np.testing.assert_allclose(plant.GetVelocityUpperLimits()[:7], speeds, rtol=1e-6)
    np.testing.assert_allclose(plant.GetEffortUpperLimits()[7:], torques)
    ctx = plant.CreateDefaultContext()
    arm = plant.GetModelInstanceByName("iiwa_left")
    base = plant.GetFrameByName("iiwa_link_0", arm).CalcPoseInWorld(ctx).translation()
    flange = plant.GetFrameByName("iiwa_flange", arm).CalcPoseInWorld(ctx).translation()
    assert flange[2] - base[2] == pytest.approx(1.306, abs=1e-9)  # base to flange, zero configuration
    elbow = plant.GetBodyByName("iiwa_link_4", arm).EvalPoseInWorld(ctx).translation()
    assert elbow[2] - base[2] == pytest.approx(0.78, abs=1e-9)
    masses = [plant.GetBodyByName(f"iiwa_link_{i}", arm).default_mass() for i in range(8)]
    assert 25 < sum(masses) < 35


@pytest.mark.parametrize("kind", ["sponge", "foam_noodle", "rope", "pla_test_piece", "convoluted_foam"])
def test_both_arms_reach_the_grasp(kind):
    plant = make_arms_plant(DIRECTIVES)
    mesh = objects.make_object_mesh(kind, target_nodes=100)
    grasp = compute_grasp(mesh, object_pose([0.6, 0.0, 0.35], [0, 0, 0]), GraspConfig())
    q = solve_ik(plant, grasp.X_WG, position_tolerance=1e-6, angle_tolerance=1e-5)
    assert (q <= plant.GetPositionUpperLimits() - np.radians(5) + 1e-9).all()
    assert (q >= plant.GetPositionLowerLimits() + np.radians(5) - 1e-9).all()
    X = forward_kinematics(plant, plant.CreateDefaultContext(), q)
    for side in SIDES:
        assert np.linalg.norm(X[side].translation() - grasp.X_WG[side].translation()) < 2e-6
        dR = X[side].rotation().inverse() @ grasp.X_WG[side].rotation()
        assert dR.ToAngleAxis().angle() < 2e-5
    # Jaws point into the object: left gripper approaches along -y, right along +y.
    np.testing.assert_allclose(X["left"].rotation().matrix()[:, 2], [0, -1, 0], atol=1e-4)
    np.testing.assert_allclose(X["right"].rotation().matrix()[:, 2], [0, 1, 0], atol=1e-4)


def test_unreachable_grasp_is_named():
    plant = make_arms_plant(DIRECTIVES)
    mesh = objects.make_object_mesh("sponge", target_nodes=100)
    grasp = compute_grasp(mesh, object_pose([2.5, 0.0, 0.35], [0, 0, 0]), GraspConfig())
    with pytest.raises(UnreachableError, match="arm cannot reach"):
        solve_ik(plant, grasp.X_WG)


def test_holding_boxes_cover_the_ends_only():
    mesh = objects.make_object_mesh("sponge", target_nodes=374)
    X_WO = object_pose([0.6, 0.0, 0.35], [0, 0, 0])
    grasp = compute_grasp(mesh, X_WO, GraspConfig(depth=0.03))
    nodes_W = mesh.nodes + [0.6, 0.0, 0.35]
    left = grasp.box["left"].contains(grasp.X_WG["left"], nodes_W)
    right = grasp.box["right"].contains(grasp.X_WG["right"], nodes_W)
    assert left.any() and right.any() and not (left & right).any()
    y = mesh.nodes[:, 1]
    assert y[left].min() >= 0.15 - 0.03 - 1e-9 and y[right].max() <= -0.15 + 0.03 + 1e-9
    # Every node at the very end is held.
    assert left[np.isclose(y, 0.15)].all() and right[np.isclose(y, -0.15)].all()
    with pytest.raises(ValueError, match="leaves nothing between the grippers"):
        compute_grasp(mesh, X_WO, GraspConfig(depth=0.2))
