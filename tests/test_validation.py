"""The controller's FEM against an independent one: Drake's dynamic
deformable simulation of the same tet mesh, material and gripper motion,
run to quasi-equilibrium (shaping.sim.validation).

Tolerance: 0.2 mm on a 30 cm sponge whose nodes move up to 5 cm. Both
sides solve the same linear corotated law on the same P1 mesh, so what is
left is solver tolerance: ours stops at 1e-5 m steps, Drake's settles until
no vertex moves 2 um per 0.1 s; measured deviations are 0.004-0.024 mm.
Mishandled rotations (plain linear elasticity) miss by millimetres, which
the last test shows this check would catch.
"""

import numpy as np
import pytest

from shaping.cell import objects
from shaping.cell.config import GraspConfig, GripperDisplacement, MaterialConfig
from shaping.controller.fem import CorotatedFem
from shaping.cell.grasp import compute_grasp, displaced_pose, holding_nodes, holding_targets, object_pose
from shaping.cell.poses import SIDES
from shaping.sim.validation import blended_start, drake_equilibrium

TOL_M = 2e-4
CASES = {
    "translation": ([0.02, 0.0, 0.0], [0, 0, 0]),
    "rotation_x": ([0, 0, 0], [18, 0, 0]),
    "rotation_y": ([0, 0, 0], [0, 18, 0]),
    "rotation_z": ([0, 0, 0], [0, 0, 18]),
    "fig4": ([0.02, 0.02, 0.02], [18, 18, 18]),
}


@pytest.fixture(scope="module")
def setup():
    X_WO = object_pose([0.6, 0.0, 0.35], [0, 0, 0])
    mO = objects.make_object_mesh("sponge", target_nodes=135)
    m = mO.transformed(X_WO.rotation().matrix(), X_WO.translation())
    g = compute_grasp(mO, X_WO, GraspConfig())
    return m, g, holding_nodes(g, m.nodes)


def _ours(m, g, H, mat, X, gravity=False):
    fem = CorotatedFem(m.nodes, m.tets, mat.youngs_modulus, mat.poissons_ratio, mat.mass_density,
                       gravity=[0, 0, -9.81] if gravity else None)
    x, _ = fem.solve(np.concatenate([H[s] for s in SIDES]), holding_targets(g, m.nodes, H, X))
    return x


def _displaced(g, case):
    t, r = CASES[case]
    return {"left": g.X_WG["left"], "right": displaced_pose(g.X_WG["right"], GripperDisplacement(t, r))}


@pytest.mark.parametrize("case", list(CASES))
def test_matches_drake_deformable_equilibrium(setup, case):
    m, g, H = setup
    mat = MaterialConfig()  # the estimator's defaults: E 2.5e6, nu 0.3, rho 10
    X = _displaced(g, case)
    x = _ours(m, g, H, mat, X)
    d = drake_equilibrium(m, g, mat, X)
    assert d.settled
    dev = np.linalg.norm(d.positions - x, axis=1)
    assert dev.max() < TOL_M, f"{case}: max deviation {dev.max() * 1e3:.3f} mm"
    assert np.linalg.norm(x - m.nodes, axis=1).max() > 0.01  # a real deformation was compared


def test_matches_drake_with_gravity_on_a_soft_heavy_sponge(setup):
    m, g, H = setup
    mat = MaterialConfig(youngs_modulus=1e4, poissons_ratio=0.4, mass_density=60.0)
    X = _displaced(g, "rotation_z")
    x = _ours(m, g, H, mat, X, gravity=True)
    x_no_g = _ours(m, g, H, mat, X, gravity=False)
    assert (x_no_g - x)[:, 2].max() > 1.5e-3  # gravity visibly sags this one
    d = drake_equilibrium(m, g, mat, X, gravity=True)
    assert np.linalg.norm(d.positions - x, axis=1).max() < TOL_M


def test_the_check_catches_plain_linear_elasticity(setup):
    m, g, H = setup
    mat = MaterialConfig()
    X = _displaced(g, "fig4")
    d = drake_equilibrium(m, g, mat, X, material_model="linear")
    assert np.linalg.norm(d.positions - _ours(m, g, H, mat, X), axis=1).max() > 1e-3


def test_blended_start_puts_held_nodes_on_their_grippers(setup):
    m, g, H = setup
    X = _displaced(g, "fig4")
    x0 = blended_start(m, g, X)
    idx = np.concatenate([H[s] for s in SIDES])
    np.testing.assert_allclose(x0[idx], holding_targets(g, m.nodes, H, X), atol=1e-12)
    with pytest.raises(ValueError, match="material_model"):
        drake_equilibrium(m, g, MaterialConfig(), X, material_model="rubber")
