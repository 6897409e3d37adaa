"""The servo's rules for when to claim and how far to step (beyond the
paper; DESIGN "bounded claim" and "trust region"), pure functions of
what the servo measured:

* `claim_in_reach`: the model's part of the stop test, e + k sigma_e under
  the threshold (the fixed margin for a model without a posterior);
* `sigma_decides`: where sigma_e (a linearisation of the fit) is worth
  reading, because a decision depends on it;
* the trust region on the pose step: `initial_step_scale` (where it
  starts: the initial samples' size), `step_bounds` at a scale,
  `predicted_error` (what the window's interaction matrix says a step will
  do) and `trust_region` (the next scale from what the step did).
"""

from __future__ import annotations

import numpy as np

from shaping.cell.config import ControllerConfig


def shape_error(m: np.ndarray, m_star: np.ndarray) -> float:
    """Task error e = ||m* - m|| over all node coordinates (eq. 28), m."""
    return float(np.linalg.norm(np.ravel(m_star) - np.ravel(m)))


# The trust region on the pose step: the step bounds are
# max_step_translation / max_step_rotation_deg times a scale that doubles
# after a step that did what the interaction matrix predicted (its actual
# drop of e at least GROW_AGREEMENT of the predicted one) and wanted more,
# and halves after one that did not (under SHRINK_AGREEMENT, or made e
# worse), within [MIN_STEP_SCALE, max_step_scale] and never past the hard
# limits (HARD_STEP_TRANSLATION, HARD_STEP_ROTATION_DEG).
GROW_AGREEMENT, SHRINK_AGREEMENT, MIN_STEP_SCALE = 0.75, 0.25, 0.5
HARD_STEP_TRANSLATION, HARD_STEP_ROTATION_DEG = 0.05, 15.0


def step_bounds(cfg: ControllerConfig, scale: float) -> tuple[float, float]:
    """The pose step's bounds [m, rad] at a trust-region scale."""
    return (min(cfg.max_step_translation * scale, HARD_STEP_TRANSLATION),
            np.radians(min(cfg.max_step_rotation_deg * scale, HARD_STEP_ROTATION_DEG)))


def predicted_error(m: np.ndarray, m_star: np.ndarray, p, window, dr: np.ndarray) -> float:
    """e after the pose step dr as the window's interaction matrix predicts
    it: the features move by L dr (L = Delta S Delta R^+, the forward map
    of eq. 17-19), the shape by U L dr."""
    S = p.U.T @ (window.M - p.mean[:, None])
    L = np.diff(S, axis=1) @ np.linalg.pinv(window.dR, rcond=1e-6)
    return shape_error(np.ravel(m) + p.U @ (L @ dr), m_star)


def trust_region(scale: float, e_before: float, e_predicted: float, e_now: float, clipped: bool,
                 cfg: ControllerConfig) -> tuple[float, float]:
    """The step bounds' next scale and the last step's agreement (actual
    over predicted drop of e; NaN when nothing was predicted)."""
    predicted = e_before - e_predicted
    if not (np.isfinite(predicted) and predicted > 1e-9 and np.isfinite(e_now)):
        return scale, float("nan")
    agreement = (e_before - e_now) / predicted
    if agreement >= GROW_AGREEMENT and clipped:
        scale = min(2.0 * scale, cfg.max_step_scale)
    elif agreement < SHRINK_AGREEMENT:
        scale = max(0.5 * scale, min(MIN_STEP_SCALE, cfg.max_step_scale))
    return scale, float(agreement)


def initial_step_scale(cfg: ControllerConfig) -> float:
    """The trust region's first scale: the step bounds at the size of the
    initial samples' perturbations (sample_translation, sample_rotation_deg),
    whichever is the smaller multiple of its bound, at least 1 and at most
    max_step_scale. The interaction matrix the first step uses was measured
    from perturbations that large, so a first step of that size is within
    what it has seen; the trust region then judges it as every later one."""
    ratio = min(cfg.sample_translation / cfg.max_step_translation,
                cfg.sample_rotation_deg / cfg.max_step_rotation_deg)
    return float(min(max(1.0, ratio), cfg.max_step_scale))


def claim_in_reach(e: float, sigma: float, cfg: ControllerConfig) -> bool:
    """The model's part of the stop test (DESIGN "bounded claim"): a model
    with a posterior (sigma_e finite) converges when e + k sigma_e is under
    the threshold (k = claim_sigmas); one without (sigma NaN: camera off, no
    cloud, a model the cloud contradicts) at e < (1 -
    convergence_margin) threshold. An infinite sigma never converges."""
    if np.isnan(sigma):
        return e < cfg.error_threshold * (1.0 - cfg.convergence_margin)
    return e + cfg.claim_sigmas * sigma < cfg.error_threshold


def sigma_decides(e: float, seen_at_target: bool, observe: bool, cfg: ControllerConfig) -> bool:
    """Whether the servo reads sigma_e at this measurement (it costs a
    linearisation of the fit, 15-25 ms at 565 nodes): only where a decision
    depends on it. The claim (`claim_in_reach`: e + k sigma_e under the
    threshold) and the `unconfirmed` rule both need e under the threshold
    and, with the camera, its test passed; at e >= threshold no value of
    sigma_e changes what the servo does, so it is not read there. (It was
    read under twice the threshold, which decided nothing more and cost a
    linearisation on the measurement before most claims: controller_rate's
    task read it on its last two measurements, the first of them at e 0.055.)
    With `sigma_every_iteration` (the claims benchmark's calibration) it is
    read wherever e is under twice the threshold, camera's test or not."""
    if cfg.sigma_every_iteration:
        return e < 2.0 * cfg.error_threshold
    return e < cfg.error_threshold and (seen_at_target or not observe)
