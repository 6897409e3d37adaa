"""The controller as one Diagram: its ports mirror the station's (simulated
and over LCM), its subsystems are found by name, the target is planned
once before anything moves, and what each stage took reaches the servo's
log, not the systems."""

import math

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcm

from shaping.cell import grasp as grasp_module
from shaping.cell.loading import load_scenario
from shaping.cell.model import MakeCellModel
from shaping.cell.signals import StopReason
from shaping.controller.diagnostics import Diagnostics, StageDiagnostics, medians
from shaping.controller.diagram import MakeController, MakeEstimator
from shaping.controller.estimator import FemSolution
from shaping.controller.perception import PerceivedFrame
from shaping.controller.servo import initial_window
from shaping.controller.target import plan_target
from shaping.hardware.lcm_station import MakeLcmStation
from shaping.station import MakeStation

FAST = "{controller: {num_samples: 4}}"


def _ports(system, kind):
    n = system.num_input_ports() if kind == "in" else system.num_output_ports()
    get = system.get_input_port if kind == "in" else system.get_output_port
    return {get(i).get_name() for i in range(n)}


@pytest.fixture(scope="module")
def built():
    scenario = load_scenario(scenario_text="{target: {left: {translation: [0, -0.01, 0]}}, " + FAST[1:])
    cell = MakeCellModel(scenario)
    estimator = MakeEstimator(scenario, cell)
    plan = plan_target(cell, estimator.predict, scenario.target, np.radians(scenario.station.ik_joint_margin_deg))
    window, _ = initial_window(estimator.predict, cell.X_WG(), scenario.controller, np.random.default_rng(0))
    return scenario, cell, plan, MakeController(scenario, cell, plan, estimator, window)


def test_the_controllers_ports_are_the_stations_in_simulation_and_over_lcm(built):
    scenario, _, _, controller = built
    sim = MakeStation(scenario, hardware=False)
    lcm = MakeLcmStation(scenario, lcm=DrakeLcm("memq://"))
    from shaping.controller.diagram import OPTIONAL_INPUTS

    for station in (sim, lcm):
        # every input is a station output, by name, but for the optional ones that a station may not have
        assert _ports(controller, "in") - OPTIONAL_INPUTS <= _ports(station, "out")
        assert _ports(station, "in") <= _ports(controller, "out")  # every station input is commanded
    # what the gates sent: the LCM station says, and the QP integrates from it; the simulation sends the command
    assert OPTIONAL_INPUTS <= _ports(controller, "in") and OPTIONAL_INPUTS <= _ports(lcm, "out")
    assert not OPTIONAL_INPUTS & _ports(sim, "out")
    assert "object.sim_ground_truth_positions" not in _ports(controller, "in")  # it never reads ground truth
    assert {"camera.rgb_image", "camera.depth_image", "robot.fault"} <= _ports(controller, "in")


def test_over_lcm_the_qp_reads_what_the_gates_sent_and_in_simulation_nothing(built):
    """The optional inputs are connected by name where the station has them:
    over LCM the QP integrates from the gates' published commands; the
    simulated station has no such port and the QP integrates its own."""
    from pydrake.systems.framework import DiagramBuilder

    from shaping.closed_loop import _ConnectByName
    from shaping.controller.diagram import OPTIONAL_INPUTS

    scenario, cell, plan, _ = built
    for hardware in (False, True):
        estimator = MakeEstimator(scenario, cell)
        window, _ = initial_window(estimator.predict, cell.X_WG(), scenario.controller, np.random.default_rng(0))
        controller = MakeController(scenario, cell, plan, estimator, window)
        station = MakeLcmStation(scenario, lcm=DrakeLcm("memq://")) if hardware else MakeStation(scenario,
                                                                                                hardware=False)
        b = DiagramBuilder()
        b.AddSystem(station)
        b.AddSystem(controller)
        _ConnectByName(b, station, controller)
        for name in OPTIONAL_INPUTS:
            assert b.IsConnectedOrExported(controller.GetInputPort(name)) == hardware, (name, hardware)
        assert b.IsConnectedOrExported(controller.GetInputPort("iiwa_left.position_measured"))
        b.Build()  # an optional input left open is allowed


def test_the_controllers_subsystems_are_found_by_name(built):
    controller = built[3]
    for name in ("gripper_poses", "estimator", "perception", "correction", "observed_error", "servo", "diffik",
                 "diagnostics"):
        assert controller.HasSubsystemNamed(name), name
    assert controller.get_name() == "controller"


def test_with_the_camera_off_the_controller_takes_no_images():
    scenario = load_scenario(scenario_text="{target: {}, vision: {enabled: false}, " + FAST[1:])
    cell = MakeCellModel(scenario)
    est = MakeEstimator(scenario, cell)
    plan = plan_target(cell, est.predict, scenario.target, 0.1)
    window, _ = initial_window(est.predict, cell.X_WG(), scenario.controller, np.random.default_rng(0))
    c = MakeController(scenario, cell, plan, est, window)
    assert not {"camera.rgb_image", "camera.depth_image"} & _ports(c, "in")
    assert not c.HasSubsystemNamed("perception") and not c.HasSubsystemNamed("correction")


def test_the_target_plan_is_the_models_shape_there_or_a_refusal_with_its_reason(built):
    scenario, cell, plan, _ = built
    assert plan.accepted and plan.detail == ""
    assert plan.m_star.shape == cell.model_mesh.nodes.shape and plan.max_von_mises_pa > 0
    # the left gripper went 1 cm along -y: so did the nodes it holds
    held = MakeEstimator(scenario, cell).holding["left"]
    np.testing.assert_allclose((plan.m_star - cell.model_mesh.nodes)[held].mean(axis=0), [0, -0.01, 0], atol=1e-6)
    far = load_scenario(scenario_text="{target: {left: {translation: [0, 0, 1.5]}}}").target
    refused = plan_target(cell, MakeEstimator(scenario, cell).predict, far, 0.1)
    assert refused.refused == StopReason.TARGET_UNREACHABLE and "reach" in refused.detail
    np.testing.assert_array_equal(refused.m_star, cell.model_mesh.nodes)  # no shape at poses it cannot reach


def test_the_grasp_is_planned_once_and_the_arms_parsed_once_per_run(monkeypatch):
    from shaping.closed_loop import build_shaping_diagram

    calls = []
    real = grasp_module.compute_grasp  # what plan_grasp plans with, before its IK
    monkeypatch.setattr(grasp_module, "compute_grasp", lambda *a, **k: calls.append(1) or real(*a, **k))
    grasp_module.make_arms_plant.cache_clear()
    build_shaping_diagram(load_scenario(scenario_text="{target: {}, " + FAST[1:]))
    assert len(calls) == 1  # the grasp: planned once, handed to the station, the cell model and the scoring
    assert grasp_module.make_arms_plant.cache_info().misses == 1


def test_the_stages_diagnostics_come_from_what_computed_them():
    d = StageDiagnostics()
    ctx = d.CreateDefaultContext()
    assert d.GetOutputPort("diagnostics").Eval(ctx) == Diagnostics()  # nothing connected: nothing measured
    d.GetInputPort("fem_solution").FixValue(ctx, AbstractValue.Make(
        FemSolution(np.zeros((4, 3)), np.zeros(1), np.zeros(4), False, "the correction was dropped", 3.0)))
    d.GetInputPort("perceived_frame").FixValue(ctx, AbstractValue.Make(PerceivedFrame(np.zeros((0, 3)), 7.0, 40.0)))
    out = d.GetOutputPort("diagnostics").Eval(ctx)
    assert (out.fem_ms, out.fem_error, out.perception_ms, out.camera_ms) == (3.0, "the correction was dropped", 7.0,
                                                                             40.0)
    assert math.isnan(out.correction_ms)
    # the correction's median leaves out the passes that built a new material's model
    m = medians([Diagnostics(correction_ms=10.0, correction_kind="not fired"),
                 Diagnostics(correction_ms=12.0, correction_kind="material"),
                 Diagnostics(correction_ms=500.0, model_rebuilt=True, correction_kind="rebuilt"), Diagnostics()])
    assert (m["correction_ms"], m["rebuilt"], m["rebuilt_ms"], m["correction_passes"]) == (11.0, 1, 500.0, 3)
    # ... and every pass's time by its kind, for a benchmark to pool
    assert m["by_kind"] == {"not fired": [10.0], "material": [12.0], "rebuilt": [500.0]}


def test_a_correction_pass_is_named_by_what_it_ran():
    """CorrectionResult.pass_kind: the fit's linearised stages, a rebuilt
    model before them, else what the status says."""
    from pydrake.math import RigidTransform

    from shaping.cell.signals import VisionStatus
    from shaping.controller.correction import CorrectionResult
    from shaping.controller.estimator import ShapeCorrection

    def kind(status, **kw):
        return CorrectionResult(np.zeros((4, 3)), RigidTransform(), 1.0, 1.0, 0, status, ShapeCorrection(),
                                **kw).pass_kind

    assert kind(VisionStatus.ALIGNED) == kind(VisionStatus.KEPT) == "not fired"
    assert kind(VisionStatus.FITTED, fit_passes=("material",)) == "material"
    assert kind(VisionStatus.FITTED, fit_passes=("material", "loads", "material")) == "material+loads"
    assert kind(VisionStatus.FIT_REJECTED, fit_passes=("loads",)) == "loads"
    assert kind(VisionStatus.FITTED, fit_passes=("material",), model_rebuilt=True) == "rebuilt"
    assert kind(VisionStatus.CORRECTED) == "slices" and kind(VisionStatus.NO_CLOUD) == "no cloud"


def test_a_run_logs_what_each_stage_took_in_the_servos_log():
    from shaping.closed_loop import run_shaping

    r = run_shaping(load_scenario(scenario_text="{target: {left: {translation: [0, -0.005, 0]}}, "
                                                "controller: {num_samples: 4, max_iterations: 2}}"))
    st = r["stages_s"]
    assert st["SIM"] > 0 and st["IMPROC"] > 0 and st["CORREC"] > 0
    # the simulated camera renders when the controller reads its frame: timed apart from the processing
    # (until 2026-12-24 IMPROC counted the render, 40-60 ms, where the processing takes 1-3), and out of CTRL
    assert st["CAMERA"] > st["IMPROC"]
    assert math.isclose(sum(st[k] for k in ("SIM", "CAMERA", "IMPROC", "CORREC", "CTRL")),
                        r["timing_ms"]["iteration"]["median"] / 1e3, rel_tol=1e-9)
    assert r["timing_ms"]["diffik_tick"]["n"] > r["iterations"]  # one QP time a tick, many ticks a step
    assert r["correction_passes"] == len(r["estimated_error_m"])  # one pass a measurement
    kinds = r["correction_ms_by_kind"]  # ... each counted once, by its kind
    assert sum(map(len, kinds.values())) == r["correction_passes"]
    assert set(kinds) <= {"not fired", "material", "loads", "material+loads", "rebuilt", "failed", "no cloud"}


def test_the_controller_threads_limit_every_pool_it_names():
    """threads.configure(1) leaves numpy's and scipy's BLAS and Open3D's
    TBB (which threadpoolctl does not see) at one thread each, and says so;
    run in a fresh interpreter, as the controller's process sets it."""
    import json
    import subprocess
    import sys

    code = ("import json; from shaping.controller import threads; import open3d; found = threads.configure(1); "
            "print(json.dumps([found, open3d.utility.get_max_threads()]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    found, o3d_threads = json.loads(out.stdout.strip().splitlines()[-1])
    assert o3d_threads == 1 and found["tbb:open3d"] == 1
    assert any(k.startswith("openblas") for k in found) and all(v == 1 for v in found.values())
