"""The controller's shape estimator: gripper poses from measured joints, and
the FEM prediction of the whole object from the two gripper poses.

Thin LeafSystems over ``shaping.controller.fem`` and the arms' kinematic plant; they
read only what a real cell gives (measured joint positions).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import LeafSystem, ValueProducer

from shaping.cell.config import MaterialConfig
from shaping.controller.fem import CorotatedFem, FemError, warm_up as fem_warm_up
from shaping.cell.grasp import Grasp, forward_kinematics, holding_nodes, holding_targets
from shaping.cell.poses import SIDES
from shaping.cell.mesh import ObjectMesh


class ShapeMemory:
    """What a shape correction keeps from one measurement to the next: the
    one type that the loop's memory ports carry (the correction's `memory`
    out, the servo's `shape_memory` in and out, the estimator's
    `correction` in). The servo holds it in its state and hands it back,
    since a system's outputs cannot write its own state. `correction`
    gives the model's correction it stands for; this base is the empty
    memory (`NO_MEMORY`): no correction."""

    @property
    def empty(self) -> bool:
        return True

    def correction(self, x_pred: np.ndarray | None = None) -> "ShapeCorrection":
        return ShapeCorrection()


@dataclasses.dataclass(frozen=True)
class ShapeCorrection(ShapeMemory):
    """Extra Dirichlet sets for the FEM model: tet nodes `nodes` (k,) placed
    at world positions `positions` (k, 3); and `holding_offsets` (2, 3), a
    translation of each gripper's holding nodes (left, right) from where
    the measured gripper pose puts them: the correction of a model whose
    grasp sits off the real one (the paper's Fig. 19). Nodes that a gripper
    holds stay with the gripper in `nodes`: its pose is measured, the
    cloud is not."""

    nodes: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    positions: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    holding_offsets: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((2, 3)))
    # The whole-cloud fit's parts (shaping.controller.cloud_fit): extra nodal loads
    # (n, 3) [N] or none, and the material the model is solved with (NaN:
    # the estimator's own).
    loads: np.ndarray | None = None
    poissons_ratio: float = float("nan")
    youngs_modulus: float = float("nan")

    def __post_init__(self):
        nodes = np.asarray(self.nodes, np.int64).ravel()
        pos = np.asarray(self.positions, float).reshape(-1, 3)
        off = np.asarray(self.holding_offsets, float)
        if len(nodes) != len(pos):
            raise ValueError(f"a correction needs one position per node ({len(nodes)} nodes, {len(pos)} positions)")
        if off.shape != (2, 3):
            raise ValueError(f"holding_offsets must be (2, 3) (left, right), got {off.shape}")
        if not (np.isfinite(pos).all() and np.isfinite(off).all()):
            raise ValueError("correction positions and offsets must be finite")
        if self.loads is not None:
            loads = np.asarray(self.loads, float)
            if loads.ndim != 2 or loads.shape[1] != 3 or not np.isfinite(loads).all():
                raise ValueError(f"correction loads must be a finite (n, 3) array, got {loads.shape}")
            object.__setattr__(self, "loads", loads)
        for name in ("poissons_ratio", "youngs_modulus"):
            v = float(getattr(self, name))
            if np.isinf(v):
                raise ValueError(f"correction {name} must be finite or NaN (none)")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "holding_offsets", off)

    @staticmethod
    def translated_slice(nodes, x: np.ndarray, translation) -> "ShapeCorrection":
        """The nodes `nodes` of the current shape x (n, 3), all moved by `translation`."""
        nodes = np.asarray(nodes, np.int64).ravel()
        return ShapeCorrection(nodes, x[nodes] + np.asarray(translation, float))

    def combined(self, later: "ShapeCorrection") -> "ShapeCorrection":
        """This correction and a later one (which wins on shared nodes)."""
        keep = ~np.isin(self.nodes, later.nodes)
        loads = self.loads if later.loads is None else (later.loads if self.loads is None else self.loads + later.loads)
        pick = lambda a, b: b if np.isfinite(b) else a  # noqa: E731
        return ShapeCorrection(np.concatenate([self.nodes[keep], later.nodes]),
                               np.vstack([self.positions[keep], later.positions]),
                               self.holding_offsets + later.holding_offsets, loads,
                               pick(self.poissons_ratio, later.poissons_ratio),
                               pick(self.youngs_modulus, later.youngs_modulus))

    @property
    def empty(self) -> bool:
        return (len(self.nodes) == 0 and not self.holding_offsets.any() and (self.loads is None or not self.loads.any())
                and not np.isfinite(self.poissons_ratio) and not np.isfinite(self.youngs_modulus))

    def correction(self, x_pred: np.ndarray | None = None) -> "ShapeCorrection":
        return self  # a fixed correction stands for itself

    def key(self) -> bytes:
        return (self.nodes.tobytes() + self.positions.tobytes() + self.holding_offsets.tobytes()
                + (b"" if self.loads is None else self.loads.tobytes())
                + np.array([self.poissons_ratio, self.youngs_modulus]).tobytes())


NO_MEMORY = ShapeMemory()


def as_correction(value: ShapeMemory | None) -> "ShapeCorrection":
    """The ShapeCorrection a memory port's value stands for (a fixed
    ShapeCorrection stands for itself)."""
    if value is None:
        return ShapeCorrection()
    if not isinstance(value, ShapeMemory):
        raise TypeError(f"a correction port carries a ShapeMemory, not a {type(value).__name__}")
    return value.correction()


class GripperPoses(LeafSystem):
    """Grasp-frame poses of both grippers from measured joint positions,
    through the arms' kinematic plant. Non-finite joint measurements give
    poses with a NaN position (a fault the servo stops on), not an error
    deep in the kinematics.

    .. pydrake_system::

        name: GripperPoses
        input_ports:
        - iiwa_left.position_measured
        - iiwa_right.position_measured
        - iiwa_left.velocity_estimated (optional)
        - iiwa_right.velocity_estimated (optional)
        output_ports:
        - X_WG_left
        - X_WG_right
        - gripper_speed

    `gripper_speed` (1): how fast the grippers move by the robot's own
    velocity estimates, the largest component of |V_WG| over both grippers
    with rotations weighed at 0.1 m per rad (the servo's settle measure);
    NaN without velocity inputs. A robot whose status repeats (a driver
    that stalls) still reports the velocity it had, where differences of
    positions on the controller's clock would read rest.
    """

    def __init__(self, arms_plant: MultibodyPlant):
        super().__init__()
        self._plant = arms_plant
        self._ctx = arms_plant.CreateDefaultContext()
        self._q = [self.DeclareVectorInputPort(f"iiwa_{s}.position_measured", 7) for s in SIDES]
        self._v = [self.DeclareVectorInputPort(f"iiwa_{s}.velocity_estimated", 7) for s in SIDES]
        for side in SIDES:
            self.DeclareAbstractOutputPort(
                f"X_WG_{side}", lambda: AbstractValue.Make(RigidTransform()),
                lambda context, out, side=side: out.set_value(self._poses(context)[side]),
            )
        self.DeclareVectorOutputPort("gripper_speed", 1, lambda c, o: o.SetAtIndex(0, self._speed(c)))

    def _speed(self, context) -> float:
        if not all(p.HasValue(context) for p in self._v):
            return float("nan")
        q = np.concatenate([p.Eval(context) for p in self._q])
        v = np.concatenate([p.Eval(context) for p in self._v])
        if not (np.isfinite(q).all() and np.isfinite(v).all()):
            return float("nan")
        from pydrake.multibody.tree import JacobianWrtVariable

        from shaping.cell.grasp import grasp_frame, set_arm_positions

        set_arm_positions(self._plant, self._ctx, q)
        w = np.r_[np.full(3, 0.1), np.ones(3)]  # Drake's [angular; linear]
        worst = 0.0
        for side in SIDES:
            J = self._plant.CalcJacobianSpatialVelocity(self._ctx, JacobianWrtVariable.kV, grasp_frame(self._plant, side),
                                                        np.zeros(3), self._plant.world_frame(), self._plant.world_frame())
            worst = max(worst, float(np.abs(w * (J @ v)).max()))
        return worst

    def _poses(self, context) -> dict:
        q = np.concatenate([p.Eval(context) for p in self._q])
        if not np.isfinite(q).all():
            # A sensor fault: poses with a NaN position, which the estimator
            # turns into a NaN shape and the servo into a `fault` stop (the
            # QP then holds the arms where they were commanded).
            bad = RigidTransform()
            bad.set_translation(np.full(3, np.nan))
            return {s: bad for s in SIDES}
        return forward_kinematics(self._plant, self._ctx, q)


@dataclasses.dataclass
class FemSolution:
    """One solve of the estimator (its cache entry, in the Context)."""

    x: np.ndarray  # (n, 3) tet node positions (NaN: no equilibrium)
    von_mises_element: np.ndarray  # (m,)
    von_mises_node: np.ndarray  # (n,)
    correction_applied: bool
    error: str = ""  # why the correction was dropped, or why there is no shape
    solve_ms: float = float("nan")  # instrumentation: what this solve took (no computation reads it)


class FemShapeEstimator(LeafSystem):
    """Predicted object shape (quasi-static corotated FEM) from the two
    gripper poses: the holding nodes (inside each gripper's box at the
    grasp) move rigidly with their gripper, the nodes of an optional
    ``correction`` (a ShapeCorrection) are placed where it says, and the
    rest settles. An unconnected correction port means no correction.

    .. pydrake_system::

        name: FemShapeEstimator
        input_ports:
        - X_WG_left
        - X_WG_right
        - correction (optional)
        - warm_start (optional)
        output_ports:
        - tet_positions
        - visual_positions
        - von_mises_node
        - von_mises_element
        - correction_applied
        - solution

    `solution` is the whole solve (a FemSolution: the shape, its stress,
    the failure's words, what it took), for the controller's diagnostics.
    The system keeps nothing between evaluations on itself: the solve is a
    cache entry of the Context (per context, recomputed when an input
    changes), and the Newton solve starts from `warm_start` (the servo's
    last measured shape, which the servo's state holds), or from rest when
    it is unconnected. `predict` depends on its arguments to within the
    solver's tolerance, not to the last bit: the FEM's preconditioner
    follows its solves (it is refactored when the drift has paid for it),
    so the order of a run's solves moves its numbers by micrometres, and a
    run repeats exactly only when its solves come in the same order. What
    the object holds is what does not change: the mesh, the grasp and one
    FEM model (with its factorisations) per material.
    """

    def __init__(self, mesh: ObjectMesh, grasp: Grasp, material: MaterialConfig, gravity: bool = False):
        super().__init__()
        self.mesh = mesh
        self.grasp = grasp
        self.material = material
        self.gravity = gravity
        self.fem = CorotatedFem(mesh.nodes, mesh.tets, material.youngs_modulus, material.poissons_ratio,
                                material.mass_density, gravity=[0, 0, -9.81] if gravity else None)
        fem_warm_up()  # the solve's and the fit's compiled loops loaded now, not in the first control step
        # FEM models of other materials (a correction's identified one), by
        # material: a cache of what does not change, each with its own LUs
        self._fems = {(material.youngs_modulus, material.poissons_ratio): self.fem}
        self._misses = 0
        self.holding = holding_nodes(grasp, mesh.nodes)
        for s in SIDES:
            if len(self.holding[s]) == 0:
                raise ValueError(f"the {s} holding box contains no node of the model mesh")
        if np.intersect1d(self.holding["left"], self.holding["right"]).size:
            raise ValueError("the holding boxes overlap")
        self._fixed = np.concatenate([self.holding[s] for s in SIDES])
        self._inputs = [self.DeclareAbstractInputPort(f"X_WG_{s}", AbstractValue.Make(RigidTransform()))
                        for s in SIDES]
        # a ShapeCorrection, or what the camera correction keeps between
        # iterations (a FitState: anything with .correction()), so that the
        # estimator solves the corrected model directly
        self._correction = self.DeclareAbstractInputPort("correction", AbstractValue.Make(NO_MEMORY))
        n, v, m = mesh.num_nodes, len(mesh.visual_nodes), mesh.num_tets
        self._warm = self.DeclareVectorInputPort("warm_start", 3 * n)
        blank = FemSolution(mesh.nodes.copy(), np.zeros(m), np.zeros(n), True)
        self._solution = self.DeclareCacheEntry(
            "fem_solution", ValueProducer(allocate=lambda: AbstractValue.Make(blank), calc=self._calc),
            prerequisites_of_calc={self.all_input_ports_ticket()})
        dep = {self._solution.ticket()}
        self.DeclareVectorOutputPort("tet_positions", 3 * n, lambda c, o: o.SetFromVector(self.solution(c).x.ravel()),
                                     prerequisites_of_calc=dep)
        self.DeclareVectorOutputPort(
            "visual_positions", 3 * v, lambda c, o: o.SetFromVector(self.mesh.visual_positions(self.solution(c).x).ravel()),
            prerequisites_of_calc=dep)
        self.DeclareVectorOutputPort("von_mises_node", n, lambda c, o: o.SetFromVector(self.solution(c).von_mises_node),
                                     prerequisites_of_calc=dep)
        self.DeclareVectorOutputPort("von_mises_element", m,
                                     lambda c, o: o.SetFromVector(self.solution(c).von_mises_element),
                                     prerequisites_of_calc=dep)
        # 1 when the correction input was solved with, 0 when it had to be dropped
        self.DeclareVectorOutputPort("correction_applied", 1,
                                     lambda c, o: o.SetAtIndex(0, 1.0 if self.solution(c).correction_applied else 0.0),
                                     prerequisites_of_calc=dep)
        self.DeclareAbstractOutputPort("solution", lambda: AbstractValue.Make(blank),
                                       lambda c, o: o.set_value(self.solution(c)), prerequisites_of_calc=dep)

    @property
    def models_built(self) -> int:
        """FEM models built for materials other than the estimator's own (an
        identified material: a new factorisation each): the model cache's
        misses, which the report counts."""
        return self._misses

    def solution(self, context) -> FemSolution:
        """The solve at this context's inputs (cached in the context)."""
        return self._solution.Eval(context)

    def _calc(self, context, value) -> None:
        t0 = time.perf_counter()
        X = {s: RigidTransform(p.Eval(context)) for s, p in zip(SIDES, self._inputs)}
        corr = as_correction(self._correction.Eval(context)) if self._correction.HasValue(context) \
            else ShapeCorrection()
        x0 = None
        if self._warm.HasValue(context):
            w = self._warm.Eval(context).reshape(-1, 3)
            x0 = w.copy() if np.isfinite(w).all() else None
        applied, error = True, ""
        try:
            x, fem = self._solve_with(X, corr, x0)
        except FemError as e:
            try:
                if corr.empty:
                    raise
                # the model has no equilibrium with this correction: the
                # prediction without it (correction_applied says so)
                x, fem = self._solve_with(X, ShapeCorrection(), x0)
                applied, error = False, f"the correction was dropped: {e}"
            except FemError as e2:
                # No shape for these poses (e.g. a buckling load): say so with
                # NaN outputs, which the servo treats as a fault and stops on.
                value.set_value(FemSolution(np.full_like(self.mesh.nodes, np.nan), np.full(self.mesh.num_tets, np.nan),
                                            np.full(self.mesh.num_nodes, np.nan), False, str(e2),
                                            1e3 * (time.perf_counter() - t0)))
                return
        vm_e, vm_n = fem.stress(x)
        value.set_value(FemSolution(x, vm_e, vm_n, applied, error, 1e3 * (time.perf_counter() - t0)))

    def _solve_with(self, X: dict, corr: ShapeCorrection, x0: np.ndarray | None):
        nodes, pos = self.dirichlet(X, corr)
        fem = self.fem_for(corr)
        x, _ = fem.solve(nodes, pos, x0=x0, loads=corr.loads)
        return x, fem

    def predict(self, X_WG: dict, correction: ShapeCorrection | None = None,
                x0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The model's shape (n, 3) and element von Mises stress (m,) at gripper
        poses X_WG (the stress limit is judged on the element peak: the
        node average runs 15-19 % lower): for initial samples, target
        selection, look-ahead checks and the camera's corrections. Solves
        from rest, or from `x0` (a correction's re-solve starts from the
        shape it corrects). Raises FemError when there is no equilibrium."""
        c = correction or ShapeCorrection()
        nodes, pos = self.dirichlet(X_WG, c)
        fem = self.fem_for(c)
        x, _ = fem.solve(nodes, pos, x0=x0, loads=c.loads)
        return x, fem.stress(x)[0]

    def pose_sensitivities(self, X_WG: dict, x: np.ndarray, correction: ShapeCorrection | None = None,
                           iterations: int = 10) -> np.ndarray:
        """How the model's equilibrium x (n, 3) at poses X_WG moves, to first
        order, per unit of each pose-step coordinate (12, `shaping.cell.poses`:
        [p_l, rho_l, p_r, rho_r], rotations applied in the world frame about
        the grasp point): dx/dr (3n, 12). Each gripper's holding nodes move
        rigidly (dx_h = dp + drho x (x_h - p)); a correction's own nodes stay
        where it puts them; the rest follow through the tangent at x
        (`CorotatedFem.sensitivities`, `iterations` of preconditioned CG).
        For the `model_jacobian` servo: a Gauss-Newton step on the model."""
        c = correction or ShapeCorrection()
        x = np.asarray(x, float).reshape(-1, 3)
        nodes, _ = self.dirichlet(X_WG, c)
        D = np.zeros((x.size, 12))
        for i, s in enumerate(SIDES):
            h = self.holding[s]
            rel = x[h] - X_WG[s].translation()  # (nh, 3): the nodes about the grasp point
            for k in range(3):
                D[3 * h + k, 6 * i + k] = 1.0
                axis = np.zeros(3)
                axis[k] = 1.0
                D[(3 * h[:, None] + np.arange(3)).ravel(), 6 * i + 3 + k] = np.cross(axis, rel).ravel()
        return self.fem_for(c).sensitivities(x, nodes, None, D, iterations=iterations)

    def fem_for(self, correction: ShapeCorrection) -> CorotatedFem:
        """The FEM model with the correction's material (the estimator's own
        where the correction names none); built once per material."""
        E = correction.youngs_modulus if np.isfinite(correction.youngs_modulus) else self.material.youngs_modulus
        nu = correction.poissons_ratio if np.isfinite(correction.poissons_ratio) else self.material.poissons_ratio
        fem = self._fems.get((E, nu))
        if fem is None:
            if len(self._fems) > 8:
                self._fems.pop(next(k for k in self._fems if self._fems[k] is not self.fem))
            fem = self.fem.with_material(E, nu)  # the mesh's part shared with the estimator's own model
            self._fems[(E, nu)] = fem
            self._misses += 1
        return fem

    def dirichlet(self, X_WG: dict, correction: ShapeCorrection) -> tuple[np.ndarray, np.ndarray]:
        """All prescribed nodes and their positions: the held nodes with
        their grippers, then the correction's nodes that no gripper holds."""
        c = correction
        if len(c.nodes) and (c.nodes.min() < 0 or c.nodes.max() >= self.mesh.num_nodes):
            raise ValueError(f"correction node index out of range 0..{self.mesh.num_nodes - 1}")
        keep = ~np.isin(c.nodes, self._fixed)
        nodes, first = np.unique(c.nodes[keep], return_index=True)
        held = holding_targets(self.grasp, self.mesh.nodes, self.holding, X_WG)
        nl = len(self.holding["left"])
        held[:nl] += c.holding_offsets[0]
        held[nl:] += c.holding_offsets[1]
        return np.concatenate([self._fixed, nodes]), np.vstack([held, c.positions[keep][first]])
