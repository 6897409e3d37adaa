"""What the controller's stages took and said at one measurement, gathered
from their outputs so that no system keeps instrumentation on itself.

The estimator's solve (`FemSolution`), the camera frame's processing
(`PerceivedFrame`) and the correction's pass (`CorrectionResult`) each
carry what they took in the Context's cache entry that computed them;
`StageDiagnostics` reads them (cached: reading them computes nothing
again) and the servo logs the result with each measurement
(`ServoLog.diagnostics`). The report's Table 5 stages come from that log.

.. pydrake_system::

    name: StageDiagnostics
    input_ports:
    - fem_solution (optional)
    - perceived_frame (optional)
    - correction_result (optional)
    output_ports:
    - diagnostics
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem


@dataclasses.dataclass(frozen=True)
class Diagnostics:
    """One measurement's instrumentation (NaN: the stage did not run)."""

    fem_ms: float = float("nan")  # the estimator's solve
    fem_error: str = ""  # the FEM's words when it failed, or dropped a correction
    perception_ms: float = float("nan")  # the frame's processing (segmentation to cloud)
    camera_ms: float = float("nan")  # reading the frame: the simulated camera's render; on hardware a hand-over
    correction_ms: float = float("nan")  # the correction's pass
    model_rebuilt: bool = False  # the pass built the FEM model of a new material (a refactorisation)
    correction_kind: str = ""  # the kind of pass (CorrectionResult.pass_kind): what its time bought

    def __eq__(self, other) -> bool:
        """Field by field, a stage that did not run (NaN) equal to one that
        did not run: Python 3.13's dataclass equality compares the fields
        with ==, and NaN == NaN is false (3.11 compared tuples, which check
        identity first)."""
        if not isinstance(other, Diagnostics):
            return NotImplemented
        return all(a == b or (a != a and b != b) for a, b in
                   zip(dataclasses.astuple(self), dataclasses.astuple(other)))

    def __hash__(self) -> int:
        return hash(tuple(None if v != v else v for v in dataclasses.astuple(self)))


class StageDiagnostics(LeafSystem):
    """The stages' instrumentation as one `Diagnostics` value (module doc)."""

    def __init__(self):
        super().__init__()
        # typed defaults (Drake 1.58's AbstractValue.Make refuses None)
        from pydrake.math import RigidTransform

        from shaping.controller.correction import CorrectionResult
        from shaping.controller.estimator import FemSolution, ShapeCorrection
        from shaping.controller.perception import PerceivedFrame

        empty = np.zeros((0, 3))
        self._fem = self.DeclareAbstractInputPort(
            "fem_solution", AbstractValue.Make(FemSolution(empty, np.zeros(0), np.zeros(0), False)))
        self._frame = self.DeclareAbstractInputPort("perceived_frame", AbstractValue.Make(PerceivedFrame(empty)))
        self._correction = self.DeclareAbstractInputPort("correction_result", AbstractValue.Make(
            CorrectionResult(empty, RigidTransform(), float("nan"), float("nan"), 0, None, ShapeCorrection())))
        self.DeclareAbstractOutputPort("diagnostics", lambda: AbstractValue.Make(Diagnostics()), self._calc)

    def _calc(self, context, output) -> None:
        d = {}
        if self._fem.HasValue(context):
            s = self._fem.Eval(context)
            d.update(fem_ms=float(s.solve_ms), fem_error=s.error)
        if self._frame.HasValue(context):
            frame = self._frame.Eval(context)
            d.update(perception_ms=float(frame.process_ms), camera_ms=float(frame.acquire_ms))
        if self._correction.HasValue(context):
            r = self._correction.Eval(context)
            d.update(correction_ms=float(r.correct_ms), model_rebuilt=bool(r.model_rebuilt),
                     correction_kind=r.pass_kind if np.isfinite(r.correct_ms) else "")
        output.set_value(Diagnostics(**d))


def medians(diagnostics: list[Diagnostics]) -> dict:
    """The stages' median times [ms] over a run's measurements; the
    correction's without the passes that built a new material's model
    (counted apart: `rebuilt_ms`), and every pass's time by its kind
    (`by_kind`: kind -> [ms], for a benchmark to pool over runs)."""
    def med(values):
        a = np.asarray([v for v in values if np.isfinite(v)], float)
        return float(np.median(a)) if a.size else None

    plain = [d.correction_ms for d in diagnostics if not d.model_rebuilt]
    by_kind: dict[str, list[float]] = {}
    for d in diagnostics:
        if d.correction_kind and np.isfinite(d.correction_ms):
            by_kind.setdefault(d.correction_kind, []).append(float(d.correction_ms))
    rebuilt = [d.correction_ms for d in diagnostics if d.model_rebuilt and np.isfinite(d.correction_ms)]
    return {"fem_ms": med([d.fem_ms for d in diagnostics]), "perception_ms": med([d.perception_ms for d in diagnostics]),
            "camera_ms": med([d.camera_ms for d in diagnostics]),
            "correction_ms": med(plain), "correction_passes": sum(np.isfinite(d.correction_ms) for d in diagnostics),
            "rebuilt": len(rebuilt), "rebuilt_ms": med(rebuilt), "by_kind": by_kind}
