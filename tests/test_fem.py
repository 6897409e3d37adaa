"""The controller's quasi-static corotated FEM (pure functions)."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from shaping.cell import objects
from shaping.cell.config import GraspConfig
from shaping.controller.fem import CorotatedFem, FemError, rigid_fit
from shaping.cell.grasp import compute_grasp, holding_nodes, holding_targets, object_pose
from shaping.cell.mesh import MeshError, tet_signed_volumes


@pytest.fixture(scope="module")
def sponge():
    m = objects.make_object_mesh("sponge", target_nodes=374)
    g = compute_grasp(m, object_pose([0, 0, 0], [0, 0, 0]), GraspConfig())
    return m, g, holding_nodes(g, m.nodes)


def _targets(m, g, H, X_left, X_right):
    return (np.concatenate([H["left"], H["right"]]),
            holding_targets(g, m.nodes, H, {"left": X_left, "right": X_right}))


def _deformed(m, seed: int, rpy, jiggle: float):
    """The sponge's model, a rotated and jiggled configuration of its nodes
    (flattened), its random generator and its element state there."""
    fem = CorotatedFem(m.nodes, m.tets, 2.5e6, 0.3)
    rng = np.random.default_rng(seed)
    x = (m.nodes @ RollPitchYaw(*rpy).ToRotationMatrix().matrix().T
         + jiggle * rng.standard_normal(m.nodes.shape)).ravel()
    state, forces = fem._element_state(x)
    return fem, rng, x, state, forces


def test_element_rotations_are_the_polar_factor(sponge):
    """The compiled element loop's R is the rotation of each F = R S (S
    symmetric positive definite), against a batched SVD."""
    m, _, _ = sponge
    fem = CorotatedFem(m.nodes, m.tets, 2.5e6, 0.3)
    rng = np.random.default_rng(1)
    x = m.nodes @ RollPitchYaw(0.3, -1.2, 2.5).ToRotationMatrix().matrix().T + 0.002 * rng.standard_normal(m.nodes.shape)
    (R, S, _, _), _ = fem._element_state(x.ravel())
    Ds = np.stack([x[m.tets[:, k]] - x[m.tets[:, 0]] for k in (1, 2, 3)], axis=2)
    U, _, Vt = np.linalg.svd(Ds @ fem.Dm_inv)
    np.testing.assert_allclose(R, U @ Vt, atol=1e-9)
    assert (np.linalg.eigvalsh(S) > 0).all()


def test_tangent_is_the_symmetric_derivative_of_the_forces(sponge):
    """The exact corotated tangent against central finite differences of the
    assembled forces, and its symmetry (it is an energy's Hessian)."""
    m, _, _ = sponge
    fem, rng, x, state, _ = _deformed(m, 0, (0.2, 0.4, -0.3), 0.001)
    v, u = rng.standard_normal((2, x.size))
    h = 1e-7
    fd = (fem._element_state(x + h * v)[1] - fem._element_state(x - h * v)[1]) / (2 * h)
    hv = fem._hessian_vector(state, v, np.empty_like(v))
    assert np.abs(fd - hv).max() < 1e-6 * np.abs(fd).max()
    hu = fem._hessian_vector(state, u, np.empty_like(u))
    assert abs(u @ hv - v @ hu) < 1e-9 * abs(u @ hv)
    warped = fem._hessian_vector(state, v, np.empty_like(v), exact=False)
    assert np.abs(warped - hv).max() > 1e-3 * np.abs(hv).max()  # the rotation term is not negligible here


def test_the_batched_tangent_products_are_the_single_ones(sponge):
    """hessian_vectors (all columns in one pass, vectorised over them) gives
    each column's hessian_vector."""
    from shaping.controller import _fem_kernels as k

    m, _, _ = sponge
    fem, rng, x, state, _ = _deformed(m, 2, (0.5, -0.2, 0.1), 0.002)
    V = rng.standard_normal((x.size, 7))
    out = np.empty_like(V)
    k.hessian_vectors(V, fem.tets, fem.Dm_inv, fem.vol, fem.grads, fem.lam, fem.mu, *state, out)
    for j in range(V.shape[1]):
        single = fem._hessian_vector(state, V[:, j].copy(), np.empty(x.size))
        assert np.abs(out[:, j] - single).max() < 1e-12 * np.abs(single).max()


def test_the_tangent_kernels_give_the_same_bits(sponge):
    """hessian_vectors picks the per-column kernel for a few columns and
    the block kernel for many; the Newton solve's single-vector kernel
    shares the per-column one's formula: each column's product is the same
    to the bit in all three, and the single-vector kernel's warped product
    (rotation held) is the exact one without its rotation terms."""
    from shaping.controller import _fem_kernels as k

    m, _, _ = sponge
    fem, rng, x, state, _ = _deformed(m, 4, (-0.3, 0.6, 1.1), 0.003)
    args = (fem.tets, fem.Dm_inv, fem.vol, fem.grads, fem.lam, fem.mu, *state)
    for P in (1, 5, k.COLUMN_KERNEL_MAX, k.COLUMN_KERNEL_MAX + 1, 25):
        V = rng.standard_normal((x.size, P))
        block, cols, picked = np.empty_like(V), np.empty_like(V), np.empty_like(V)
        k._hessian_block(V, *args, block)
        k._hessian_columns(V, *args, cols)
        k.hessian_vectors(V, *args, picked)
        np.testing.assert_array_equal(cols, block)
        np.testing.assert_array_equal(picked, block)
        single = np.empty(x.size)
        k.hessian_vector(np.ascontiguousarray(V[:, -1]), *args, True, single)
        np.testing.assert_array_equal(single, block[:, -1])
    v = rng.standard_normal(x.size)
    exact, warped = np.empty_like(v), np.empty_like(v)
    k.hessian_vector(v, *args, True, exact)
    k.hessian_vector(v, *args, False, warped)
    # held rotation: zero Ainv (no rotation rate) gives the same product
    R, S, sig, _ = state
    held = np.empty_like(v)
    k.hessian_vector(v, fem.tets, fem.Dm_inv, fem.vol, fem.grads, fem.lam, fem.mu, R, S, sig, np.zeros_like(R), True,
                     held)
    np.testing.assert_array_equal(warped, held)
    assert np.abs(exact - warped).max() > 1e-3 * np.abs(exact).max()


def test_the_forces_per_lame_parameter_are_the_element_loops_at_unit_parameters(sponge):
    """lame_forces (the sensitivities' d/d nu right-hand side, from one
    element_state's R and S) gives, to the bit, the forces element_state
    assembles at lam = 1, mu = 0 and at lam = 0, mu = 1, and the model's own
    forces are lam f_lam + mu f_mu."""
    from shaping.controller import _fem_kernels as k

    m, _, _ = sponge
    fem, rng, x, state, forces = _deformed(m, 3, (-0.4, 0.7, 0.2), 0.003)
    f_lam, f_mu = np.empty(x.size), np.empty(x.size)
    k.lame_forces(state[0], state[1], fem.tets, fem.vol, fem.grads, f_lam, f_mu)
    for lam, mu, f in ((1.0, 0.0, f_lam), (0.0, 1.0, f_mu)):
        R, S, sig, Ainv = (np.empty((len(fem.tets), 3, 3)) for _ in range(4))
        ref = np.empty(x.size)
        k.element_state(x.reshape(-1, 3), fem.tets, fem.Dm_inv, fem.vol, fem.grads, lam, mu, R, S, sig, Ainv, ref)
        np.testing.assert_array_equal(f, ref)
    np.testing.assert_allclose(fem.lam * f_lam + fem.mu * f_mu, forces, rtol=0, atol=1e-9 * np.abs(forces).max())


def test_a_sequence_of_solves_repeats_exactly(sponge):
    """The preconditioner's refresh follows an iteration count, not a clock:
    the same solves on two fresh models give the same bits (a timed rule had
    made whole shaping runs differ from one run to the next)."""
    m, g, H = sponge
    Xr = g.X_WG["right"]
    runs = []
    for _ in range(2):
        fem = CorotatedFem(m.nodes, m.tets, 2.5e6, 0.3)
        x, out = None, []
        for i in range(12):  # far enough for the preconditioner to be refreshed
            X = RigidTransform(RollPitchYaw(0.02 * i, 0.01 * i, 0).ToRotationMatrix() @ Xr.rotation(),
                               Xr.translation() + [0.004 * i, 0.002 * i, 0])
            x, info = fem.solve(*_targets(m, g, H, g.X_WG["left"], X), x0=x)
            out.append((x.copy(), info.cg_iterations))
        runs.append(out)
    assert getattr(fem, "_pre", None) is not None  # a refresh happened
    for (xa, ca), (xb, cb) in zip(*runs):
        assert ca == cb and np.array_equal(xa, xb)


def test_a_model_of_another_material_from_a_sibling_is_the_constructors_to_the_bit(sponge):
    """`with_material` (an identified nu's model, built from the estimator's
    own) shares what does not depend on the material; without the
    sibling's preconditioners it gives the same solves and sensitivities,
    bit for bit, as a model built from scratch; the first model is left as
    it was."""
    m, g, H = sponge
    base = CorotatedFem(m.nodes, m.tets, 2.5e6, 0.3, mass_density=30.0, gravity=[0, 0, -9.81])
    Xr = g.X_WG["right"]
    X = RigidTransform(RollPitchYaw(0.1, 0.05, 0).ToRotationMatrix() @ Xr.rotation(), Xr.translation() + [0.01, 0, 0])
    x_base, _ = base.solve(*_targets(m, g, H, g.X_WG["left"], X))  # the base has its patterns and factors now
    sibling = base.with_material(1.2e5, 0.42, borrow_preconditioners=False)
    fresh = CorotatedFem(m.nodes, m.tets, 1.2e5, 0.42, mass_density=30.0, gravity=[0, 0, -9.81])
    assert sibling._patterns is base._patterns  # the mesh's, made once
    assert np.array_equal(sibling.Ke, fresh.Ke) and np.array_equal(sibling.f_ext, fresh.f_ext)
    for fem in (sibling, fresh):
        fem.x, _ = fem.solve(*_targets(m, g, H, g.X_WG["left"], X))
        fem.G = fem.sensitivities(fem.x, np.concatenate([H["left"], H["right"]]), None,
                                  np.eye(3 * m.num_nodes)[:, :4], material=True)
    assert np.array_equal(sibling.x, fresh.x) and np.array_equal(sibling.G, fresh.G)
    assert not np.allclose(sibling.x, x_base, atol=1e-4)  # another material, another shape
    assert (base.lam, base.mu, base.poissons_ratio) != (sibling.lam, sibling.mu, sibling.poissons_ratio)
    x_again, _ = base.solve(*_targets(m, g, H, g.X_WG["left"], X))
    assert np.allclose(x_again, x_base, atol=1e-6)
    with pytest.raises(FemError, match="material"):
        base.with_material(1e5, 0.5)


def test_a_new_materials_model_starts_from_its_siblings_factors(sponge):
    """A model of a new nu made by `with_material` preconditions with the
    sibling's tangent factors instead of factorising three times (its rest
    stiffness, a tangent, a sensitivity factor): it solves to the
    constructor's equilibrium within the solve's tolerance, its
    sensitivities agree with the constructor's model's to a fraction of a
    percent, it makes no factor of its own in those calls, and the sibling's
    factor keeps its own drift accounting."""
    from shaping.controller import fem as fem_module

    m, g, H = sponge
    kw = dict(mass_density=30.0, gravity=[0, 0, -9.81])
    base = CorotatedFem(m.nodes, m.tets, 2.5e6, 0.3, **kw)
    Xr = g.X_WG["right"]
    X = RigidTransform(RollPitchYaw(0.1, 0.05, 0).ToRotationMatrix() @ Xr.rotation(), Xr.translation() + [0.02, 0, 0])
    targets = _targets(m, g, H, g.X_WG["left"], X)
    x_base, _ = base.solve(*targets)
    nodes = np.concatenate([H["left"], H["right"]])
    D = np.eye(3 * m.num_nodes)[:, :4]
    base.sensitivities(x_base, nodes, None, D, material=True)  # the base's factors are at x_base now
    assert not hasattr(base, "_pre")  # one cold solve: the rest factor did; the sensitivities made a tangent's
    drift = base._sens_factor[1]._drift
    made = []
    real_init = fem_module.SpdFactor.__init__

    def counting(self, *a, **k):
        made.append(1)
        real_init(self, *a, **k)

    fem_module.SpdFactor.__init__ = counting
    try:
        sibling = base.with_material(2.5e6, 0.33)
        x_sib, info = sibling.solve(*targets, x0=x_base)
        G_sib = sibling.sensitivities(x_sib, nodes, None, D, material=True)
    finally:
        fem_module.SpdFactor.__init__ = real_init
    assert made == []
    assert sibling._pre[1] is not base._sens_factor[1] and base._sens_factor[1]._drift == drift
    fresh = CorotatedFem(m.nodes, m.tets, 2.5e6, 0.33, **kw)
    x_fresh, _ = fresh.solve(*targets, x0=x_base)
    gap = np.abs(x_sib - x_fresh).max()
    assert gap < 2e-5  # both within xtol = 1e-5 of the equilibrium
    assert np.abs(x_sib - x_base).max() > 5 * gap  # another material, another shape, told apart
    G_fresh = fresh.sensitivities(x_fresh, nodes, None, D, material=True)
    for j in range(G_fresh.shape[1]):
        assert np.linalg.norm(G_sib[:, j] - G_fresh[:, j]) < 5e-3 * np.linalg.norm(G_fresh[:, j])


def test_a_preconditioner_is_refreshed_once_its_drift_pays_for_it():
    import scipy.sparse as sp

    from shaping.controller.fem import SpdFactor

    f = SpdFactor(sp.identity(1800, format="csc") * 2.0)
    assert np.allclose(f.solve(np.ones(1800)), 0.5)
    budget = 15 + 1800 / 2000  # a new factor's cost, in CG iterations
    assert not f.drifted(4)  # its best so far: no drift
    assert not any(f.drifted(4 + 3) for _ in range(int(budget // 3)))
    assert f.drifted(4 + 3)  # 3 extra iterations a solve, past the budget


def test_rigid_fit_recovers_a_rigid_motion():
    rng = np.random.default_rng(3)
    A = rng.standard_normal((20, 3))
    R = RollPitchYaw(0.7, -0.2, 2.0).ToRotationMatrix().matrix()
    fit = rigid_fit(A, A @ R.T + [1.0, 2.0, 3.0])
    np.testing.assert_allclose(fit.R, R, atol=1e-12)
    np.testing.assert_allclose(fit.t, [1.0, 2.0, 3.0], atol=1e-12)


def test_rigid_motion_of_both_grippers_is_rigid_and_stress_free(sponge):
    m, g, H = sponge
    fem = CorotatedFem(m.nodes, m.tets, 2.5e6, 0.3)
    T = RigidTransform(RollPitchYaw(0.4, -0.3, 0.9), [0.1, -0.05, 0.2])
    nodes, pos = _targets(m, g, H, T @ g.X_WG["left"], T @ g.X_WG["right"])
    x, _ = fem.solve(nodes, pos)
    np.testing.assert_allclose(x, m.nodes @ T.rotation().matrix().T + T.translation(), atol=1e-6)
    # Residual elastic force at the solver tolerance (1e-5 m x ~5e4 N/m) is tiny;
    # a 1 mm error would show up as ~50 N.
    assert np.abs(fem.internal_forces(x)).max() < 5e-3
    vm, vm_node = fem.stress(x)
    assert vm.max() < 1e-3 * 2.5e6 * 1e-3  # far below any strain of interest
    # The barycentric map carries the visual mesh along.
    np.testing.assert_allclose(m.visual_positions(x), m.visual_nodes @ T.rotation().matrix().T + T.translation(),
                               atol=1e-6)


def test_stretch_matches_the_analytic_bar():
    """A bar whose end faces are clamped and pulled apart, nu = 0: exactly
    uniaxial, which P1 elements reproduce (the patch test); the bar strains
    uniformly by d/L and the stress is E * strain."""
    m = objects.make_object_mesh("sponge", {"length": 0.4, "width": 0.04, "thickness": 0.04}, element_size=0.02)
    E, d = 1e5, 0.004
    fem = CorotatedFem(m.nodes, m.tets, E, 0.0)
    y = m.nodes[:, 1]
    lo, hi = y.min(), y.max()
    held_r, held_l = np.flatnonzero(np.isclose(y, lo)), np.flatnonzero(np.isclose(y, hi))
    pos = np.vstack([m.nodes[held_l] + [0, d / 2, 0], m.nodes[held_r] - [0, d / 2, 0]])
    x, info = fem.solve(np.concatenate([held_l, held_r]), pos, xtol=1e-10)
    strain = d / (hi - lo)
    np.testing.assert_allclose(x[:, 1] - y, strain * y, atol=1e-7)
    np.testing.assert_allclose(x[:, [0, 2]], m.nodes[:, [0, 2]], atol=1e-7)
    vm, vm_node = fem.stress(x)
    np.testing.assert_allclose(vm, E * strain, rtol=1e-3)
    np.testing.assert_allclose(vm_node, E * strain, rtol=1e-3)


def test_the_stress_of_the_last_shape_is_kept_and_only_for_that_shape_and_material(sponge):
    """A frame asks for the stress twice at one shape (the estimator, the
    correction): the second answer is the first, read-only; another shape,
    or the same shape in another material's model, is computed anew."""
    m, g, H = sponge
    fem = CorotatedFem(m.nodes, m.tets, 2.5e6, 0.3)
    Xr = g.X_WG["right"]
    X = RigidTransform(RollPitchYaw(0.3, 0.0, 0.0).ToRotationMatrix() @ Xr.rotation(), Xr.translation())
    x, _ = fem.solve(*_targets(m, g, H, g.X_WG["left"], X))
    fresh = CorotatedFem(m.nodes, m.tets, 2.5e6, 0.3).stress(x)
    vm, node = fem.stress(x)
    again = fem.stress(x.copy())
    assert again[0] is vm and again[1] is node
    np.testing.assert_array_equal(vm, fresh[0])
    np.testing.assert_array_equal(node, fresh[1])
    with pytest.raises(ValueError):
        vm[0] = 0.0  # a caller cannot spoil the kept answer
    x2 = x.copy()
    x2[0] += 1e-4
    assert not np.array_equal(fem.stress(x2)[0], vm)
    np.testing.assert_array_equal(fem.stress(x)[0], fresh[0])
    softer = fem.with_material(2.5e6, 0.45)
    np.testing.assert_array_equal(softer.stress(x)[0], CorotatedFem(m.nodes, m.tets, 2.5e6, 0.45).stress(x)[0])
    assert not np.allclose(softer.stress(x)[0], vm)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_rotating_one_gripper_keeps_the_volume(sponge, axis):
    m, g, H = sponge
    fem = CorotatedFem(m.nodes, m.tets, 2.5e6, 0.3)
    rpy = np.zeros(3)
    rpy[axis] = np.pi / 10
    Xr = g.X_WG["right"]
    X = RigidTransform(RollPitchYaw(rpy).ToRotationMatrix() @ Xr.rotation(), Xr.translation())
    x, _ = fem.solve(*_targets(m, g, H, g.X_WG["left"], X))
    v0, v = fem.vol.sum(), tet_signed_volumes(x, m.tets).sum()
    assert abs(v / v0 - 1) < 0.01
    assert fem.stress(x)[0].max() > 1e3  # it did deform


def test_warm_start_converges_faster(sponge):
    m, g, H = sponge
    fem = CorotatedFem(m.nodes, m.tets, 2.5e6, 0.3)
    Xr = g.X_WG["right"]
    X1 = RigidTransform(RollPitchYaw(0.2, 0.1, 0.1).ToRotationMatrix() @ Xr.rotation(), Xr.translation() + [0.01, 0.01, 0])
    X2 = RigidTransform(X1.rotation(), X1.translation() + [0.003, 0, 0])
    x1, cold = fem.solve(*_targets(m, g, H, g.X_WG["left"], X1))
    x2, warm = fem.solve(*_targets(m, g, H, g.X_WG["left"], X2), x0=x1)
    x2c, _ = fem.solve(*_targets(m, g, H, g.X_WG["left"], X2))
    assert warm.iterations < cold.iterations
    np.testing.assert_allclose(x2, x2c, atol=1e-4)


def test_bad_setups_give_clear_errors(sponge):
    m, g, H = sponge
    fem = CorotatedFem(m.nodes, m.tets, 2.5e6, 0.3)
    with pytest.raises(FemError, match="no fixed nodes"):
        fem.solve(np.array([], int), np.zeros((0, 3)))
    with pytest.raises(FemError, match="out of range"):
        fem.solve(np.array([10**6]), np.zeros((1, 3)))
    with pytest.raises(FemError, match="did not converge"):
        nodes, pos = _targets(m, g, H, g.X_WG["left"],
                              RigidTransform(RollPitchYaw(0.5, 0.5, 0.5).ToRotationMatrix() @ g.X_WG["right"].rotation(),
                                             g.X_WG["right"].translation()))
        fem.solve(nodes, pos, max_iterations=1, xtol=1e-12)
    bad = m.tets.copy()
    bad[0] = bad[0][[0, 2, 1, 3]]
    with pytest.raises(MeshError, match="inverted"):
        CorotatedFem(m.nodes, bad, 2.5e6, 0.3)
    with pytest.raises(FemError, match="material"):
        CorotatedFem(m.nodes, m.tets, 2.5e6, 0.5)


@pytest.mark.parametrize("warm", [False, True])
def test_pcg_is_scipys_cg_to_the_bit(warm):
    """The Newton solve's CG (`fem.pcg`) makes SciPy's iteration without its
    wrappers: on an SPD system with a preconditioner, from zero and from a
    start, the same iterate to the bit and the same iteration count."""
    import scipy.sparse.linalg as spla

    from shaping.controller.fem import pcg

    rng = np.random.default_rng(3)
    n = 60
    Q = rng.normal(size=(n, n))
    A = Q @ Q.T + n * np.eye(n)
    Minv = np.diag(1.0 / np.diag(A))
    b = rng.normal(size=n)
    x0 = rng.normal(size=n) * 0.1 if warm else None
    for rtol, maxiter in ((1e-3, 200), (1e-12, 5), (0.5, 200)):
        count = [0]
        ref, _ = spla.cg(spla.LinearOperator((n, n), matvec=lambda v: A @ v), b, x0=x0, rtol=rtol, atol=0.0,
                         maxiter=maxiter, M=spla.LinearOperator((n, n), matvec=lambda v: Minv @ v),
                         callback=lambda _: count.__setitem__(0, count[0] + 1))
        x, its = pcg(lambda v: A @ v, lambda v: Minv @ v, b, x0, rtol, maxiter)
        np.testing.assert_array_equal(x, ref)
        assert its == count[0]
    x, its = pcg(lambda v: A @ v, lambda v: Minv @ v, np.zeros(n), None, 1e-3, 10)
    assert its == 0 and not x.any()


def test_the_factor_solves_vectors_and_blocks_and_falls_back_on_an_indefinite_matrix():
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from shaping.controller.fem import SpdFactor

    rng = np.random.default_rng(0)
    n = 400  # a 3-D grid Laplacian, shifted: sparse, SPD, with fill
    lap = sp.diags([6.0 * np.ones(n), -np.ones(n - 1), -np.ones(n - 1), -np.ones(n - 20), -np.ones(n - 20)],
                   [0, 1, -1, 20, -20])
    K = (lap + 0.1 * sp.identity(n)).tocsc()
    f = SpdFactor(K)
    assert f._chol
    b, B = rng.normal(size=n), rng.normal(size=(n, 7))
    np.testing.assert_allclose(f.solve(b), spla.spsolve(K, b), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(f.solve(B), spla.spsolve(K, B), rtol=1e-10, atol=1e-12)
    assert f.solve(B).shape == (n, 7) and f.solve(b).shape == (n,)
    with pytest.raises(ValueError, match="rows"):
        f.solve(np.ones(n + 1))
    ind = (K - 3.0 * sp.identity(n)).tocsc()  # indefinite: CHOLMOD refuses it, SuperLU solves it
    g = SpdFactor(ind)
    assert not g._chol
    np.testing.assert_allclose(ind @ g.solve(b), b, atol=1e-8)


def test_a_pattern_refills_a_released_factor_to_the_bit_and_never_one_still_held():
    """A factor of a pattern that no SpdFactor holds any more (a refreshed
    preconditioner, and every sibling that borrowed it) is refilled by the
    pattern's next factorisation, with no new symbolic analysis: its solves
    are a new factor's to the bit. A factor still held, by its owner or by
    a borrower, is never refilled under it; an indefinite matrix leaves the
    refilled factor usable."""
    import scipy.sparse as sp

    from shaping.controller.fem import CholmodPattern, SpdFactor

    rng = np.random.default_rng(1)
    n = 400
    lap = sp.diags([6.0 * np.ones(n), -np.ones(n - 1), -np.ones(n - 1), -np.ones(n - 20), -np.ones(n - 20)],
                   [0, 1, -1, 20, -20]).tocsc()
    lap.sort_indices()

    def K(shift):  # one pattern, other values
        return (lap + shift * sp.identity(n)).tocsc()

    b = rng.normal(size=(n, 3))
    fresh = {s: SpdFactor(K(s)).solve(b) for s in (0.1, 0.7, 2.0)}  # each with its own pattern: analysed anew
    pat = CholmodPattern(K(0.1).indptr, K(0.1).indices, n, K(0.1).data)
    first = SpdFactor(K(0.1), pattern=pat)
    kept = first.borrowed()
    held = first._f
    del first  # the borrower still holds it: not the pattern's to refill
    second = SpdFactor(K(0.7), pattern=pat)
    assert second._f.F is not held.F
    np.testing.assert_array_equal(kept.solve(b), fresh[0.1])
    np.testing.assert_array_equal(second.solve(b), fresh[0.7])
    released = held.F
    del kept, held  # the last holder goes: the factor is the pattern's spare
    third = SpdFactor(K(2.0), pattern=pat)
    assert third._f.F is released  # refilled, not analysed again
    np.testing.assert_array_equal(third.solve(b), fresh[2.0])
    np.testing.assert_array_equal(second.solve(b), fresh[0.7])  # the factor still held is untouched
    refused = SpdFactor((K(0.1) - 3.0 * sp.identity(n)).tocsc(), pattern=pat)  # indefinite: SuperLU
    assert not refused._chol
    del third
    again = SpdFactor(K(0.1), pattern=pat)  # the spare that CHOLMOD refused is refilled as before
    np.testing.assert_array_equal(again.solve(b), fresh[0.1])


def test_warm_up_loads_every_compiled_loop_a_control_step_uses():
    """In a fresh process nothing is loaded; after `warm_up` (called by the
    estimator and the correction when they are built) every element loop
    has its compiled code, and a sponge's solve and a fit's sensitivities
    (24 load and offset columns, then nu's) load nothing more: no control
    step pays numba's load (30 ms for the block product, in a fit's first
    loads pass) or, with a cold cache, its compile."""
    from compiled_loads import assert_warm_up_loads_all

    assert_warm_up_loads_all(
        "shaping.controller._fem_kernels",
        "from shaping.controller import fem\nfem.warm_up()",
        "from shaping.cell import objects\n"
        "m = objects.make_object_mesh('sponge', target_nodes=135)\n"
        "model = fem.CorotatedFem(m.nodes, m.tets, 2.5e6, 0.3)\n"
        "fixed = np.arange(6)\n"
        "x, _ = model.solve(fixed, m.nodes[fixed] + [0.0, 0.0, 1e-3])\n"
        "x, _ = model.solve(fixed, m.nodes[fixed] + [0.0, 0.0, 2e-3], x0=x)\n"
        "n3 = 3 * model.n\n"
        "model.sensitivities(x, fixed, np.random.default_rng(0).random((n3, 20)), np.ones((n3, 4)))\n"
        "model.sensitivities(x, fixed, None, np.ones((n3, 4)), material=True)\n"
        "model.stress(x)",
        must_load=("element_state", "warped_stiffness", "hessian_vector", "_hessian_columns", "_hessian_block",
                   "lame_forces", "any_inverted"))


def test_the_inversion_check_is_the_signed_volumes_test(sponge):
    """`any_inverted` (the solve's last check, compiled) says what
    ``(tet_signed_volumes(x) <= 0).any()`` says, on shapes from a small
    jiggle (none inverted) to one that inverts many elements, and on a
    single element flipped."""
    from shaping.controller import _fem_kernels as k

    m = sponge[0]
    seen = set()
    for scale in (0.0, 1e-3, 4e-3, 8e-3, 2e-2):
        for seed in range(40):
            y = m.nodes + np.random.default_rng(seed).normal(0.0, scale, m.nodes.shape)
            want = bool((tet_signed_volumes(y, m.tets) <= 0).any())
            assert k.any_inverted(y, m.tets) == want
            seen.add(want)
    assert seen == {False, True}
    flipped = m.tets.copy()
    flipped[17, [1, 2]] = flipped[17, [2, 1]]
    assert k.any_inverted(m.nodes, flipped) and not k.any_inverted(m.nodes, m.tets)
