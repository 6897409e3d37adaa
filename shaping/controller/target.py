"""The target plan (paper: Target Selection), made once per run before
anything moves: the target gripper poses, the model's shape there (m*)
and its stress, or why the target is refused.

A target the arms cannot reach, or one where the model has no equilibrium
(it would buckle or crush the object), is refused with a stop reason and a
detail, and the servo starts stopped. A target over the stress limit is not
refused: the servo goes toward it and stops before a step that would cross
the limit (the paper's Fig. 22).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from shaping.cell.grasp import UnreachableError, solve_ik, target_poses
from shaping.cell.model import CellModel
from shaping.cell.signals import StopReason
from shaping.controller.fem import FemError


@dataclasses.dataclass(frozen=True)
class TargetPlan:
    X_WG: dict  # side -> RigidTransform: the target gripper poses
    m_star: np.ndarray  # (n, 3) the model's shape at X_WG (its rest shape when refused)
    max_von_mises_pa: float  # the element peak of m* (0 when refused)
    refused: StopReason | None = None  # None, or why the target was refused before moving
    detail: str = ""  # which arm cannot reach it, or the FEM's failure

    @property
    def accepted(self) -> bool:
        return self.refused is None


def plan_target(cell: CellModel, predict, target, joint_margin: float) -> TargetPlan:
    """The plan for a target of gripper displacements (`TargetConfig`):
    IK for both arms within `joint_margin` [rad] of the hard limits, then
    the model's shape there (`predict(X_WG) -> (x, von Mises per element)`)."""
    X = target_poses(cell.grasp, target)
    rest = cell.model_mesh.nodes.copy()
    try:
        solve_ik(cell.arms_plant, X, q_guess=cell.q_grasp, joint_margin=joint_margin)
    except UnreachableError as e:
        # the model's shape at poses the arms cannot reach is not computed
        return TargetPlan(X, rest, 0.0, StopReason.TARGET_UNREACHABLE, str(e))
    try:
        m_star, vm_star = predict(X)
    except FemError as e:
        return TargetPlan(X, rest, 0.0, StopReason.TARGET_UNREACHABLE,
                          f"the target gripper poses give the model no equilibrium shape ({e}); "
                          "choose a target that does not buckle or crush the object")
    return TargetPlan(X, m_star, float(np.max(vm_star)))
