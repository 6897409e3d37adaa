"""The whole shaping loop on the simulated station: measured joints ->
FEM estimate -> PCA servo -> dual-arm QP -> plant, scored on the plant's
ground truth."""

from pathlib import Path

import numpy as np
import pytest

from shaping.closed_loop import build_shaping_diagram, run_shaping
from shaping.cell.loading import load_scenario

ROOT = Path(__file__).resolve().parent.parent
SMALL_BEND = ("{target: {left: {translation: [0, -0.005, 0], rpy_deg: [0, 0, 10]}, "
              "right: {translation: [0, 0.005, 0], rpy_deg: [0, 0, -10]}}, controller: {max_iterations: 30}}")


@pytest.fixture(scope="module")
def bend_report():
    return run_shaping(load_scenario(scenario_text=SMALL_BEND), "small_bend")


def test_the_loop_converges_on_the_true_shape(bend_report):
    r = bend_report
    assert r["success"] and r["stop_reason"] == "converged", r["stop_reason"]
    assert r["final_estimated_error_m"] < 0.05 * 0.8  # the convergence margin
    # success is a claim about the object: the camera saw it within the
    # observed threshold, and ground truth agrees
    assert r["final_observed_error_m"] <= r["observed_error_threshold_m"]
    assert r["true_success"] and r["final_true_error_m"] <= 0.05
    assert r["iterations_blind"] == 0
    assert r["iterations"] <= 30
    # The plant (its own mesh, material E = 1e5, nu = 0.4, gravity) really took the shape:
    # its error fell to under a third (the rest is the model's mismatch, which
    # the camera corrects) and is a few millimetres per node.
    assert r["final_true_error_m"] < 0.3 * r["true_error_m"][0]
    assert r["final_true_rms_m"] < 0.004
    measurements = r["iterations"] + 1 + sum(r["remeasured"]) + sum(r["returned"])  # a material confirmed in place adds one, a return to the best one
    assert len(r["true_error_m"]) == len(r["estimated_error_m"]) == measurements
    # the errors fell steadily and every step was made by the arms
    assert all(b < a + 1e-3 for a, b in zip(r["estimated_error_m"], r["estimated_error_m"][1:]))
    assert min(f for f in r["step_fraction"][1:] if f == f) > 0.8  # (NaN after a measurement in place)
    t = r["timing_ms"]  # wall times: an iteration holds its shape reading and its servo step, a QP tick is short
    assert 0 < t["shape"]["median"] <= t["shape"]["p95"] < t["iteration"]["p95"] < 60_000
    assert 0 < t["servo"]["median"] < t["iteration"]["median"]
    assert 0 < t["diffik_tick"]["median"] < 100
    # the camera was in the loop: a fitness and a vision status every iteration
    assert r["vision"] and len(r["icp_fitness"]) == measurements
    assert min(r["icp_fitness"]) > 0.8 and r["iterations_without_cloud"] == 0
    assert set(r["vision_status"]) <= {"aligned", "corrected", "kept", "icp_rejected", "fitted"}
    # the calibrated sim camera: the ICP transform stays small every iteration
    assert max(r["icp_translation_m"]) < 0.01 and max(r["icp_rotation_deg"]) < 2.0
    for stage in ("SIM", "IMPROC", "CORREC", "CTRL"):
        assert r["stages_s"][stage] > 0


def test_an_unreachable_target_stops_before_moving():
    sc = load_scenario(scenario_text="{target: {left: {translation: [0.0, 0.0, 1.2]}}}")
    s = build_shaping_diagram(sc)
    r = run_shaping(sc, setup=s)
    assert r["stop_reason"] == "target_unreachable" and not r["success"] and r["iterations"] == 0
    assert r["sim_time_s"] < 0.1


def test_the_stress_limit_stops_the_loop_before_crossing_it():
    """A bend the model says overstresses (the paper's Fig. 22): the servo
    goes toward it and stops before a step that would cross the limit."""
    sc = load_scenario(scenario_text="{target: {left: {rpy_deg: [0, 0, 25]}, right: {rpy_deg: [0, 0, -25]}}, "
                                     "controller: {von_mises_limit: 3.0e5, max_iterations: 40}}")
    r = run_shaping(sc)
    assert r["target_max_von_mises_pa"] > 3.0e5
    assert r["stop_reason"] == "stress_limit" and not r["success"]
    assert r["iterations"] > 0 and r["final_estimated_error_m"] < r["estimated_error_m"][0]
    assert r["max_von_mises_pa"] <= 3.0e5
    assert r["min_joint_limit_margin_rad"] > 0


def test_a_blind_camera_never_succeeds():
    """The camera looks away from the object: every iteration has no cloud,
    the servo goes on with the model's prediction but cannot converge, and
    stops with no_observation after vision.max_blind_iterations."""
    sc = load_scenario(scenario_text=SMALL_BEND[:-1] + ", camera: {look_at: [0.6, 1.5, 1.5]}, "
                                                       "vision: {max_blind_iterations: 6}}")
    r = run_shaping(sc)
    assert not r["success"] and r["stop_reason"] == "no_observation"
    assert r["iterations_without_cloud"] == r["iterations"] + 1 == r["iterations_blind"] == 6
    assert set(r["vision_status"]) == {"no_cloud"} and r["total_corrections"] == 0
    assert all(v is None or v != v for v in r["observed_error_m"])


def test_with_the_camera_off_the_model_converges_but_nothing_succeeds():
    sc = load_scenario(scenario_text=SMALL_BEND[:-1] + ", vision: {enabled: false}}")
    r = run_shaping(sc)
    assert r["stop_reason"] == "model_converged" and not r["success"]
    assert r["final_estimated_error_m"] < 0.04


def test_a_scenario_without_target_is_refused():
    with pytest.raises(ValueError, match="no target"):
        build_shaping_diagram(load_scenario())


def test_arms_stay_within_joint_limits(bend_report):
    assert bend_report["min_joint_limit_margin_rad"] > 0.0


def test_a_sponge_much_softer_than_the_model_reaches_the_target():
    """Issue 9's case: the plant's sponge is E = 3e4 Pa, nu = 0.2 (the model
    says 2.5e6, 0.3) under torsion. The run used to stop `converged` at a
    true error of 0.063 m; now the object itself gets there."""
    sc = load_scenario(ROOT / "diagrams" / "shaping.yaml", "sponge_torsion",
                       "{plant_material: {youngs_modulus: 3.0e4, poissons_ratio: 0.2}}")
    r = run_shaping(sc)
    assert r["success"] and r["true_success"], (r["stop_reason"], r["final_true_error_m"])
    assert r["final_true_error_m"] <= 0.05


def test_the_poissons_ratio_is_identified_in_the_loop():
    """Compression with the plant's nu = 0.45 against the model's 0.3
    (diagrams/table4.yaml): after 20 iterations the estimate has moved from
    0.3 to within 0.05 of 0.45, stays there, and the model is re-solved with
    it. The plant has 400 vertices: at the default 135 its linear tets lock
    at nu = 0.45 (benchmarks/reachability.py: the model-only loop's true
    error 0.168 m there, 0.094 at 400, 0.031 for the continuum), so no
    material explains it and the estimate wanders with the run's timing."""
    sc = load_scenario(ROOT / "diagrams" / "table4.yaml", "sponge_2_compression_rotation",
                       "{controller: {max_iterations: 20}, plant_mesh: {target_nodes: 400}}")
    r = run_shaping(sc)
    nu = [v for v in r["nu_estimate"] if v == v]
    assert nu and abs(nu[-1] - 0.45) < 0.05, nu
    assert all(abs(v - 0.45) < 0.05 for v in nu[-8:]), nu  # it stays identified
    assert r["model_refactorisations"] >= 1
    # the iterations that switched the model's nu are marked, and none of them is a convergence
    assert 1 <= sum(r["material_changed"]) and len(r["material_changed"]) == len(r["nu_estimate"])
    assert not (r["stop_reason"] == "converged" and r["material_changed"][-1])
    # the correction passes that built those models are counted apart from CORREC's median
    assert 1 <= r["correction_refactorisations"] <= r["model_refactorisations"]
    assert r["correction_passes"] > r["correction_refactorisations"]
    # by kind: those passes are the 'rebuilt' ones, and the fit fired on others
    kinds = r["correction_ms_by_kind"]
    assert len(kinds.get("rebuilt", [])) == r["correction_refactorisations"]
    assert sum(map(len, kinds.values())) == r["correction_passes"] and {"material", "material+loads"} & set(kinds)
    assert not r["success"] or r["true_success"]  # no false success


def test_a_stalled_run_never_claims_success():
    """A threshold no step can meet (1 mm of e over 579 nodes, with depth
    noise): the servo stops `stalled`, and neither the claim nor the report
    says success."""
    r = run_shaping(load_scenario(scenario_text=(
        "{target: {left: {translation: [0, -0.005, 0], rpy_deg: [0, 0, 10]}, right: {translation: [0, 0.005, 0], "
        "rpy_deg: [0, 0, -10]}}, controller: {max_iterations: 30, error_threshold: 0.001, stall_iterations: 3}, "
        "camera: {depth_noise_std_at_1m: 0.0026}}")), "stall")
    assert r["stop_reason"] == "stalled", r["stop_reason"]
    assert not r["success"]
    assert r["final_true_error_m"] > 0.001 and not r["true_success"]


def test_a_nearly_incompressible_object_is_claimed_only_where_the_models_uncertainty_allows():
    """Issue 26's false success at the edge of the material range: a sponge
    of nu 0.499 and a model told so. Bounded by the fit's sigma_e (the
    default, claim_sigmas 1) the run does not claim: where e comes under the
    threshold, e + sigma_e does not, and the run ends unconfirmed or
    stalled with the object indeed off the target. The same run with the
    claim on e alone (claim_sigmas 0) says success where the truth is over
    the threshold (measured: e 0.050, sigma_e 0.015, true e 0.057): the
    bound is what stops the false claim. (How the bounded run ends is
    chaotic in the solver's last digits, since its e jumps between
    iterations at this nu: unconfirmed after 21 measurements at ab7653f,
    stalled after 24 at 63a608d, on Python 3.12; on 3.11 unconfirmed.)"""
    text = "{plant_material: {poissons_ratio: 0.499}, estimator_material: {poissons_ratio: 0.499}%s}"
    task = (Path(__file__).resolve().parent.parent / "diagrams" / "shaping.yaml", "sponge_bend_z")  # the demo's
    bounded = run_shaping(load_scenario(*task, text % ""), "nu0499")
    thr = bounded["error_threshold_m"]
    assert not bounded["success"] and bounded["stop_reason"] in ("unconfirmed", "stalled"), bounded["stop_reason"]
    assert bounded["final_true_error_m"] > thr  # the refusal was right
    refused = [(e, s) for e, s in zip(bounded["estimated_error_m"], bounded["sigma_e_m"])
               if e < thr and s is not None and np.isfinite(s)]
    assert refused and all(e + s >= thr for e, s in refused), refused  # e alone would have claimed there
    unbounded = run_shaping(load_scenario(*task, text % ", controller: {claim_sigmas: 0}"), "nu0499_e")
    assert unbounded["success"] and not unbounded["true_success"], (unbounded["stop_reason"],
                                                                   unbounded["final_true_error_m"])


def test_a_step_into_the_table_is_refused_before_it_moves_naming_it():
    """The servo's next goal poses are checked as the plan's are: a step that
    takes the grippers, or (on the model's prediction at the goal) the object,
    within controller.obstacle_clearance of the table is refused, named; a
    step well clear costs no FEM solve."""
    from shaping.cell.config import Scenario
    from shaping.cell.model import MakeCellModel
    from shaping.cell.poses import apply_pose_step
    from shaping.controller.diagram import MakeEstimator
    from shaping.controller.target import step_obstacle_refusal

    sc = Scenario()
    cell = MakeCellModel(sc)
    est = MakeEstimator(sc, cell)
    X = cell.X_WG()
    x, _ = est.predict(X)
    solves = []

    def predict(X_goal):
        solves.append(X_goal)
        return est.predict(X_goal)

    def down(dz):
        return apply_pose_step(X, np.r_[0, 0, -dz, 0, 0, 0, 0, 0, -dz, 0, 0, 0])

    check = lambda g: step_obstacle_refusal(cell.obstacles, 0.01, predict, g, x, X)  # noqa: E731
    assert check(down(0.01)) == "" and not solves  # 31 cm above the table: no solve needed
    why = check(down(0.33))  # the grippers 2 cm above the top, the sponge's underside into it
    assert why.startswith("the next step puts the object") and "into the obstacle table::top" in why, why
    assert len(solves) == 1
    why = check(down(0.36))
    assert why.startswith("the next step puts a gripper") and "table::top" in why, why


def test_a_target_into_the_table_is_refused_naming_it():
    """The IK reaches gripper poses in the table's plane (it does not know
    the table): the plan refuses a target whose shape or grippers come
    within controller.obstacle_clearance of a fixed obstacle, before moving."""
    from shaping.cell.config import Scenario
    from shaping.cell.obstacles import cell_obstacles
    from shaping.closed_loop import build_shaping_diagram
    from shaping.scenarios import scenario_path

    table = cell_obstacles(Scenario().station.directives_file)
    assert set(table.names.values()) == {"table::top"}
    d, name, i = table.nearest(np.array([[0.6, 0.0, 0.3], [0.6, 0.0, 0.004], [0.6, 0.1, -0.01]]))
    assert (d, name, i) == (pytest.approx(-0.01), "table::top", 2)

    def plan(dz: float, extra: str = ""):
        sc = load_scenario(scenario_path("shaping.yaml"), "sponge_bend_z",
                           "{target: {left: {translation: [0, 0, %g]}, right: {translation: [0, 0, %g]}}%s}"
                           % (dz, dz, extra))
        return build_shaping_diagram(sc).plan

    low = plan(-0.33)  # the sponge's underside 5 mm into the table top
    assert low.refused == "target_unreachable"
    assert "the target puts the object 0.5 cm into the obstacle table::top" in low.detail
    assert plan(-0.30).accepted  # 2 cm above it
    assert not plan(-0.30, ", controller: {obstacle_clearance: 0.03}").accepted  # a wider clearance refuses it


def test_a_signal_mid_loop_is_a_request_the_loop_honours():
    """StopRequest: inside the loop a SIGINT sets the request and returns (no
    exception to be dropped), a second raises KeyboardInterrupt, the
    previous handlers come back after; an ignored SIGINT stays ignored."""
    import signal

    from shaping.closed_loop import StopRequest

    before = signal.getsignal(signal.SIGINT)
    with StopRequest() as request:
        assert request.signal is None
        signal.raise_signal(signal.SIGINT)
        assert request.signal == "SIGINT"
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is before
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        with StopRequest() as request:
            signal.raise_signal(signal.SIGINT)
        assert request.signal is None and signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)


def test_ctrl_c_inside_a_finalizer_still_stops_the_run(monkeypatch):
    """A Ctrl-C whose handler runs inside a finalizer (where Python prints
    and drops any exception it raises: a CI rehearsal once ran to
    max_iterations through one) stops the run at its next step: stop reason
    `interrupted`, the report of what ran kept, no success claimed."""
    import signal

    import shaping.closed_loop as closed_loop

    class SignalsWhenCollected:
        def __del__(self):
            signal.raise_signal(signal.SIGINT)

    line = closed_loop.progress_line

    def progress_then_signal(log, i, *args):
        if i == 1:
            SignalsWhenCollected()  # collected at once: the handler runs inside __del__
        return line(log, i, *args)

    monkeypatch.setattr(closed_loop, "progress_line", progress_then_signal)
    sc = load_scenario(scenario_text="{target: {left: {translation: [0, -0.03, 0]}}, "
                                     "controller: {error_threshold: 0.001, stall_iterations: 0}}")
    r = run_shaping(sc, "interrupted", progress=True)
    assert r["stop_reason"] == "interrupted" and not r["success"]
    assert r["iterations"] in (1, 2) and len(r["estimated_error_m"]) >= 2
