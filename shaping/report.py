"""A shaping run's report: one typed record, serialised strictly.

`ShapingReport` holds every key a run reports (README: The report). It is
read by key as well as by attribute (`report["success"]`), so a script
that loaded the JSON and one that holds the record read it the same way;
an unknown key is a KeyError, not a silent None. `to_dict` keeps the
fields' order; `strict_json` turns every non-finite float (a missing value:
no cloud, no previous step) into None, so the file is strict JSON (null);
`write_report` writes it atomically (a temporary file, then a rename), so a
reader never sees half a report.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np


class _Unset:
    def __repr__(self) -> str:
        return "UNSET"


UNSET = _Unset()  # a key that does not apply to a run (left out of its JSON)


@dataclasses.dataclass
class ShapingReport:
    scenario: str
    object: str
    model_nodes: int
    plant_nodes: int | None  # simulation only
    hardware: bool
    model_placement: dict
    success: bool  # a claim about the object: the model AND the camera say it is there
    true_success: bool | None  # simulation only: the plant's ground truth meets the threshold
    # simulation only: Yu et al.'s measure, the ground truth under the threshold over the run's last second
    # (every measurement in it and the final hold sampled every 0.1 s: GroundTruthMonitor.sustained)
    true_success_sustained: bool | None
    # simulation only: what true_success_sustained judged, the ground truth's samples {time_s, error_m}
    true_error_samples: dict | None
    stop_reason: str
    stop_detail: str
    iterations: int
    error_threshold_m: float
    observed_error_threshold_m: float | None  # None with the camera off
    estimated_error_m: list
    measured_at_s: list  # sim time of each iteration's measurement
    observed_error_m: list
    observed_coverage: list
    final_observed_error_m: float | None
    iterations_blind: int
    model_explained: list
    material_changed: list  # the fit switched the model's nu at this iteration (no convergence there)
    remeasured: list  # ... and the claim was otherwise met: the arms held, the shape measured again
    # the run was ending without a claim and the arms returned to its best measurement's goal before this
    # measurement (controller.return_to_best; its stop_detail says which)
    returned: list
    nu_estimate: list
    fit_residual_m: list
    # the corrected model's uncertainty in e's norm, per iteration (NaN: not read, no claim in reach, or no
    # posterior); the claim needs e + claim_sigmas * sigma_e under the threshold
    sigma_e_m: list
    final_sigma_e_m: float | None
    step_scale: list  # the trust region's scale of the step bounds at each iteration (1: max_step_translation/rotation)
    step_agreement: list  # the last step's actual over predicted drop of e (what the trust region judges)
    correction: str | None
    reconstruction: dict | None  # model_mesh.from_camera: what the camera measured
    model_refactorisations: int  # the model re-built with an identified material (a new factorisation each)
    true_error_m: list  # simulation only: the plant against m*, per iteration (eq. 28)
    true_rms_m: list
    model_vs_truth_m: list  # simulation only: the corrected model against the object
    final_estimated_error_m: float | None
    final_true_error_m: float | None  # simulation only: after the run's hold (scoring_hold_s), the arms still
    final_true_rms_m: float | None
    true_error_at_stop_m: float | None  # ... and at the last measurement, as the controller saw it
    scoring_hold_s: float | None
    max_von_mises_pa: float | None
    target_max_von_mises_pa: float
    von_mises_limit_pa: float | None
    min_joint_limit_margin_rad: float
    explained_variance_k: list
    step_fraction: list
    discarded_initial_samples: int
    sim_time_s: float
    kinematic_bound_s: float | None  # the least time the arms could take (Toppra at the QP's limits)
    task_time_ratio: float | None
    wall_time_s: float
    build_time_s: float
    vision: bool
    icp_fitness: list
    corrections: list
    total_corrections: int
    vision_status: list
    icp_translation_m: list
    icp_rotation_deg: list
    iterations_without_cloud: int
    timing_ms: dict  # median, p95 and count of reading the shape, the servo, a QP tick, a whole iteration
    # the paper's Table 5 stages (SIM, IMPROC, CORREC, CTRL) and CAMERA (reading the frame), medians per iteration [s]
    stages_s: dict
    # the target: gripper_displacements, or a goal shape (point_cloud, mesh, taught) and its fit
    method: str = "pca_servo"  # controller.method: how the pose step was chosen
    goal_kind: str = "gripper_displacements"
    goal_source: str | None = None
    goal_fit_residual_m: float | None = None  # the goal's smoothed RMS distance from the reachable m*
    goal_distance_m: list = dataclasses.field(default_factory=list)  # the camera's cloud against the goal (observed)
    final_goal_distance_m: float | None = None
    goal_refits: int = 0  # m* refitted to a material the camera identified
    true_error_measure: str = "eq. 28 against m*"  # what true_error_m measures (sim only)
    # the keys below are in a report only where they apply (UNSET: left out)
    correction_passes: int = UNSET  # with the camera on: correction passes run
    correction_refactorisations: int = UNSET  # ... of which built a new material's model
    correction_refactorisation_ms_median: float | None = UNSET  # ... and their median cost
    correction_ms_by_kind: dict = UNSET  # every pass's time [ms] by its kind (CorrectionResult.pass_kind)
    estimator_error: str = UNSET  # the FEM's last failure, if there was one
    camera_png: str = UNSET  # where the camera's last frame was saved
    true_error_vs_fit_m: list = UNSET  # a goal shape in simulation: the plant against the fitted m* (eq. 28)

    def __getitem__(self, key: str):
        if key not in self:
            raise KeyError(f"a shaping report has no key '{key}'")
        return getattr(self, key)

    def get(self, key: str, default=None):
        return getattr(self, key) if key in self else default

    def __contains__(self, key: str) -> bool:
        return key in self.__dataclass_fields__ and getattr(self, key) is not UNSET

    def keys(self):
        return [k for k in self.__dataclass_fields__ if k in self]

    def to_dict(self) -> dict:
        """The report as JSON-able data: the fields in order, those that do
        not apply to this run left out."""
        return {k: getattr(self, k) for k in self.keys()}


def progress_line(log, i: int, true_error: float | None, sim_time: float) -> str:
    """One iteration of a run as a line of text."""
    parts = [f"iteration {i:3d}", f"e {log.estimated_error_m[i]:.4f} m"]
    sigma = log.sigma_e_m[i] if i < len(getattr(log, "sigma_e_m", [])) else None
    if sigma is not None and np.isfinite(sigma):
        parts.append(f"sigma_e {sigma:.4f} m")
    if i < len(log.observed_error_m) and log.observed_error_m[i] is not None and np.isfinite(log.observed_error_m[i]):
        parts.append(f"observed {1e3 * log.observed_error_m[i]:.2f} mm")
    if i < len(log.icp_fitness) and np.isfinite(log.icp_fitness[i]):
        parts.append(f"fitness {log.icp_fitness[i]:.2f}")
    if i < len(log.corrections):
        parts.append(f"corrections {int(log.corrections[i])}")
    if true_error is not None:
        parts.append(f"(sim truth e {true_error:.4f} m)")
    parts.append(f"t {sim_time:.1f} s")
    if i < len(getattr(log, "remeasured", [])) and log.remeasured[i]:
        parts.append("(material re-identified: measured again in place)")
    if i < len(getattr(log, "returned", [])) and log.returned[i]:
        parts.append("(ending unclaimed: measured again at the best measurement's goal)")
    return "  ".join(parts)


def stats(values) -> dict:
    """Median, 95th percentile and count of the finite values."""
    a = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
    if a.size == 0:
        return {"median": None, "p95": None, "n": 0}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "n": int(a.size)}


def strict_json(value):
    """`value` with every non-finite float as None and numpy scalars and
    arrays as Python ones, so that it is strict JSON."""
    if isinstance(value, ShapingReport):
        return strict_json(value.to_dict())
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return strict_json(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    return value


def refusal_report(scenario_name: str, object_kind: str, hardware: bool, refused_by: str, detail: str) -> dict:
    """The report of a run refused before anything moved (on hardware: the
    robot or the camera not answering at connect, a joint past its limit, a
    placement the camera does not confirm): what a reader of reports needs
    to tell it from a run, with the same keys a run's report has for them."""
    return {"scenario": scenario_name, "object": object_kind, "hardware": hardware, "success": False,
            "true_success": None, "true_success_sustained": None, "stop_reason": "refused_before_moving",
            "stop_detail": detail, "refused_by": refused_by, "iterations": 0, "estimated_error_m": [],
            "observed_error_m": [], "true_error_m": [], "final_estimated_error_m": None,
            "final_observed_error_m": None, "final_true_error_m": None, "sim_time_s": 0.0}


def write_report(path: Path, report) -> None:
    """Writes a report (a `ShapingReport` or a dict) as strict JSON,
    atomically: a reader sees the old file or the whole new one."""
    write_text_atomically(path, json.dumps(strict_json(report), indent=2, allow_nan=False) + "\n")


def write_text_atomically(path: Path, text: str) -> None:
    """Writes text through a temporary file beside `path` and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
