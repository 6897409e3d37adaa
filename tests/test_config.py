"""Scenario loading: typed, strict, with errors that name the key."""

import textwrap

import pytest

from shaping.cell.config import Scenario, ScenarioError
from shaping.cell.loading import load_scenario


def _write(tmp_path, text):
    p = tmp_path / "s.yaml"
    p.write_text(textwrap.dedent(text))
    return p


def test_defaults_and_named_scenario_with_overlay(tmp_path):
    p = _write(tmp_path, """
        a:
          object: {kind: foam_noodle, radius: 0.02}
          plant_material: {youngs_modulus: 2.0e5}
        b:
          object: {kind: rope}
    """)
    s = load_scenario(p, "a", "{plant_material: {poissons_ratio: 0.45}, station: {gravity: false}}")
    assert s.object.kind == "foam_noodle" and s.object.radius == 0.02
    assert s.plant_material.youngs_modulus == 2.0e5
    assert s.plant_material.poissons_ratio == 0.45
    # Defaults not named stay: the paper's unknown-material values for the estimator.
    assert s.estimator_material.youngs_modulus == 2.5e6
    assert s.estimator_material.poissons_ratio == 0.3
    assert s.estimator_material.mass_density == 10.0
    assert s.station.gravity is False
    assert load_scenario(p, "b").object.kind == "rope"
    assert load_scenario().object.kind == Scenario().object.kind


def test_unknown_keys_are_named_with_their_path(tmp_path):
    p = _write(tmp_path, "a:\n  object: {kind: sponge, colour: [1, 0, 0, 1]}\n")
    with pytest.raises(ScenarioError, match=r"unknown scenario key 'object.colour'.*color"):
        load_scenario(p, "a")
    with pytest.raises(ScenarioError, match=r"unknown scenario key 'plant_materials'"):
        load_scenario(scenario_text="{plant_materials: {youngs_modulus: 1}}")
    with pytest.raises(ScenarioError, match=r"scripted_motion.keyframes\[0\].left.rotation"):
        load_scenario(scenario_text="{scripted_motion: {keyframes: [{time: 1, left: {rotation: [0,0,0]}}]}}")


def test_missing_scenario_and_file_are_clear(tmp_path):
    p = _write(tmp_path, "a: {}\nb: {}\n")
    with pytest.raises(ScenarioError, match="no scenario named 'c'.*a, b"):
        load_scenario(p, "c")
    with pytest.raises(ScenarioError, match="pick one with --scenario_name"):
        load_scenario(p)
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(tmp_path / "nope.yaml")


@pytest.mark.parametrize("overlay, message", [
    ("{object: {kind: banana}}", "unknown object kind 'banana'"),
    ("{object: {kind: sponge, radius: 0.1}}", "radius.*does not apply to a sponge"),
    ("{plant_material: {poissons_ratio: 0.5}}", "plant_material.poissons_ratio"),
    ("{estimator_material: {youngs_modulus: -3}}", "estimator_material.youngs_modulus"),
    ("{model_mesh: {target_nodes: 5}}", "model_mesh.target_nodes"),
    ("{plant_mesh: {target_nodes: 100, element_size: 0.01}}", "not both"),
    ("{camera: {look_at: [1.15, 0.0, 0.95]}}", "look_at must differ"),
    ("{camera: {depth_16u_rounding: up}}", "camera.depth_16u_rounding must be one of nearest, down, got 'up'"),
    ("{station: {plant: {time_step: 1.0}}}", "station.plant.time_step"),
    ("{station: {plant: {discrete_contact_approximation: tamsi}}}", "must be sap"),
    ("{object: {position: [1, 2]}}", "object.position must be 3"),
    ("{scripted_motion: {keyframes: [{time: 2}, {time: 1}]}}", "must increase"),
    ("{plant_material: {youngs_modulus: stiff}}", "could not convert|youngs_modulus"),
    ("{object: [1, 2]}", "object must be a mapping"),
])
def test_bad_values_are_refused_by_name(overlay, message):
    with pytest.raises(ScenarioError, match=message):
        load_scenario(scenario_text=overlay)


@pytest.mark.parametrize("overlay, key", [
    ("{plant_material: {mass_density: .inf}}", "plant_material.mass_density"),
    ("{plant_material: {mass_damping: .nan}}", "plant_material.mass_damping"),
    ("{estimator_material: {youngs_modulus: .inf}}", "estimator_material.youngs_modulus"),
    ("{camera: {depth_noise_std_at_1m: .nan}}", "camera.depth_noise_std_at_1m"),
    ("{controller: {max_step_translation: .inf}}", "controller.max_step_translation"),
    ("{station: {ik_joint_margin_deg: -30}}", "station.ik_joint_margin_deg"),
    ("{controller: {sample_rotation_deg: 170}}", "controller.sample_rotation_deg"),
    ("{controller: {num_samples: many}}", "controller.num_samples"),
    ("{camera: {position: [1, 2, x]}}", "camera.position"),
])
def test_non_finite_out_of_range_and_mistyped_values_name_their_key(overlay, key):
    with pytest.raises(ScenarioError, match=key.replace(".", r"\.")):
        load_scenario(scenario_text=overlay)


def test_malformed_files_name_the_file_and_the_line(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("a:\n  object: {kind: sponge\n  target: x\n")
    with pytest.raises(ScenarioError, match=r"bad\.yaml: line \d+, column \d+: malformed YAML"):
        load_scenario(p, "a")
    q = tmp_path / "latin1.yaml"
    q.write_bytes(b"a:\n  object: {kind: sponge}\n# caf\xe9\n")
    with pytest.raises(ScenarioError, match=r"latin1\.yaml: line 3: not UTF-8"):
        load_scenario(q, "a")
    with pytest.raises(ScenarioError, match="is a directory"):
        load_scenario(tmp_path, "a")


def test_settle_keys_are_checked():
    from shaping.cell.config import ScenarioError
    from shaping.cell.loading import load_scenario

    with pytest.raises(ScenarioError, match="settle_speed"):
        load_scenario(None, None, "{controller: {settle_speed: 0.0}}")
    with pytest.raises(ScenarioError, match="max_settle_time"):
        load_scenario(None, None, "{controller: {settle_time: 0.2, max_settle_time: 0.1}}")


def test_drake_config_types_and_yaml_tags_from_a_file(tmp_path):
    """Drake reads the file itself (filename=, child_name=): its tags select
    a variant (rotation: !Rpy / !AngleAxis), and its config types (IiwaDriver,
    DrakeLcmParams) are the scenario's `model_drivers` and `lcm_buses`."""
    import numpy as np
    from pydrake.math import RollPitchYaw

    from shaping.cell.poses import camera_pose

    p = _write(tmp_path, """
        tagged:
          camera:
            X_WC: {translation: [1.1, 0.1, 0.9], rotation: !Rpy {deg: [-120, 2, 90]}}
          model_drivers:
            iiwa_left: {control_mode: position_only, lcm_bus: left, desired_kp_gains: [90, 90, 90, 90, 90, 90, 90]}
            iiwa_right: {control_mode: position_only, lcm_bus: right}
          lcm_buses:
            left: {lcm_url: "udpm://239.255.76.67:7670?ttl=0"}
            right: {lcm_url: "udpm://239.255.76.67:7671?ttl=0"}
          hardware: {enabled: true}
        angle_axis:
          hardware: true
          camera: {X_WC: {translation: [1, 0, 1], rotation: !AngleAxis {angle_deg: 30, axis: [0, 0, 1]}}}
    """)
    s = load_scenario(p, "tagged")
    X = camera_pose(s.camera)
    np.testing.assert_allclose(X.translation(), [1.1, 0.1, 0.9])
    np.testing.assert_allclose(np.degrees(RollPitchYaw(X.rotation()).vector()), [-120, 2, 90], atol=1e-9)
    assert s.model_drivers["iiwa_left"].lcm_bus == "left"
    np.testing.assert_allclose(s.model_drivers["iiwa_left"].desired_kp_gains, [90] * 7)
    assert s.model_drivers["iiwa_right"].desired_kp_gains is None
    assert s.used_buses() == {"left": ["iiwa_left"], "right": ["iiwa_right"], "default": ["camera"]}
    moved = s.with_lcm_url("udpm://239.255.76.67:7667?ttl=0")
    assert {b.lcm_url for b in moved.lcm_buses.values()} == {"udpm://239.255.76.67:7667?ttl=0"}
    # a shorthand (hardware: true) and a tag in the same scenario
    s = load_scenario(p, "angle_axis")
    assert s.hardware.enabled
    R = camera_pose(s.camera).rotation().matrix()
    np.testing.assert_allclose(R[:2, :2], [[np.cos(np.pi / 6), -np.sin(np.pi / 6)], [np.sin(np.pi / 6), np.cos(np.pi / 6)]],
                               atol=1e-12)
    # the overlay reads tags too
    s = load_scenario(scenario_text="{camera: {X_WC: {translation: [1, 0, 1], rotation: !Rpy {deg: [0, 0, 45]}}}}")
    np.testing.assert_allclose(np.degrees(RollPitchYaw(camera_pose(s.camera).rotation()).vector()), [0, 0, 45],
                               atol=1e-9)


@pytest.mark.parametrize("overlay, message", [
    ("{camera: {X_WC: {rotation: !Quaternion {w: 1}}}}", "camera.X_WC.rotation: unknown tag '!Quaternion'"),
    ("{camera: {X_WC: {rotation: !Rpy {degrees: [0, 0, 1]}}}}", "camera.X_WC.rotation.degrees"),
    ("{camera: {X_WC: {translation: [1, 0, 1], rotation: !Uniform {}}}}", "camera.X_WC must be one pose"),
    ("{camera: {X_WC: {base_frame: iiwa_link_7, translation: [1, 0, 1]}}}", "camera.X_WC.base_frame"),
    ("{camera: {position: !Rpy {deg: [0, 0, 1]}}}", "camera.position: a tag"),
    ("{model_drivers: {iiwa_left: {gains: [1]}}}", "model_drivers.iiwa_left.gains"),
    ("{model_drivers: {iiwa_left: {control_mode: position_and_torque}}}", "control_mode must be position_only"),
    ("{model_drivers: {iiwa_middle: {}}}", "model_drivers must name exactly the two arms"),
    ("{model_drivers: {iiwa_left: {desired_kp_gains: [1, 2]}}}", "model_drivers.iiwa_left.desired_kp_gains"),
    ("{model_drivers: {iiwa_left: {lcm_status_period: 0}}}", "lcm_status_period"),
    ("{hardware: true, model_drivers: {iiwa_left: {lcm_bus: arm}}}", "LCM bus 'arm' is not in lcm_buses"),
    ("{lcm_buses: {default: {url: x}}}", "lcm_buses.default.url"),
])
def test_drake_config_types_are_checked_by_name(overlay, message):
    with pytest.raises(ScenarioError, match=message.replace("(", r"\(").replace("[", r"\[")):
        load_scenario(scenario_text=overlay)


@pytest.mark.parametrize("overlay, message", [
    ("{model_mesh: {target_nodes: null, element_size: 0.0005}}", r"model_mesh.element_size must be in \[0.003, 1\] m"),
    ("{plant_mesh: {target_nodes: 500000}}", r"plant_mesh.target_nodes must be in \[20, 20000\]"),
    ("{controller: {error_threshold: 2.0}}", r"controller.error_threshold must be in \(0, 0.5\] m"),
    ("{camera: {width: 20000}}", r"camera.width must be in \[16, 1920\] px"),
    ("{camera: {height: 100000}}", r"camera.height must be in \[16, 1080\] px"),
])
def test_sizes_counts_and_thresholds_are_bounded(overlay, message):
    """Bounds that keep a run within minutes and memory, and a claim
    meaningful: a finer mesh hung the mesher for minutes, a huge threshold
    claimed success with nothing moved, a huge camera exhausted memory."""
    with pytest.raises(ScenarioError, match=message):
        load_scenario(scenario_text=overlay)


def test_duplicate_keys_and_deep_nesting_are_refused_with_the_line(tmp_path):
    f = tmp_path / "dup.yaml"
    f.write_text("task:\n  object: {kind: sponge}\n  controller: {num_samples: 10}\n  controller: {num_samples: 30}\n")
    with pytest.raises(ScenarioError, match=r"dup.yaml: line 4, column 3: .*'controller' is given twice "
                                            r"\(first on line 3\)"):
        load_scenario(f, "task")
    with pytest.raises(ScenarioError, match=r"--scenario_text: .*'num_samples' is given twice"):
        load_scenario(scenario_text="{controller: {num_samples: 10, num_samples: 20}}")
    deep = "{a: " * 40 + "1" + "}" * 40
    with pytest.raises(ScenarioError, match="YAML nested more than 32 levels deep"):
        load_scenario(scenario_text=deep)
    very_deep = "[" * 5000 + "]" * 5000  # past Python's recursion limit inside PyYAML
    with pytest.raises(ScenarioError, match="nested too deeply|nested more than"):
        load_scenario(scenario_text=very_deep)
