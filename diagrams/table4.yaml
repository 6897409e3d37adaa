# The paper's Table 4 tasks with the camera in the loop and unknown
# material: the plant's object is E = 1e5 Pa, nu = 0.45 (rho 30 kg/m^3)
# while the controller's model keeps the defaults (E = 2.5e6, nu = 0.3,
# rho = 10). The camera has D435-like depth noise and dropout. Targets are
# gripper displacements from the grasp (world frame; the left gripper holds
# the +y end). Run them all with `python benchmarks/vision_tasks.py`.
#
# Every plant here has 400 vertices, not the default 135: with nu = 0.45 a
# coarse linear-tet plant locks, and behaves unlike the continuum that a real
# foam is (benchmarks/reachability.py at 792258b: camera off, sponge_2 ends at
# true e 0.143 m on a 135-vertex plant, 0.064 on 400, where the continuum model
# with the plant's material reaches 0.031 at the target poses).

sponge_1_bending:
  object: {kind: sponge}
  plant_mesh: {target_nodes: 400}  # see the top of this file
  plant_material: {youngs_modulus: 1.0e5, poissons_ratio: 0.45, mass_density: 30.0, mass_damping: 5.0, stiffness_damping: 0.01}
  camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}
  target:
    left: {translation: [0.0, -0.01, 0.0], rpy_deg: [0.0, 0.0, 15.0]}
    right: {translation: [0.0, 0.01, 0.0], rpy_deg: [0.0, 0.0, -15.0]}

sponge_2_compression_rotation:
  object: {kind: sponge}
  plant_mesh: {target_nodes: 400}  # see the top of this file
  plant_material: {youngs_modulus: 1.0e5, poissons_ratio: 0.45, mass_density: 30.0, mass_damping: 5.0, stiffness_damping: 0.01}
  camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}
  target:
    left: {translation: [0.0, -0.02, 0.0], rpy_deg: [15.0, 0.0, 0.0]}
    right: {translation: [0.0, 0.02, 0.0], rpy_deg: [-15.0, 0.0, 0.0]}

sponge_3_torsion:
  object: {kind: sponge}
  plant_mesh: {target_nodes: 400}  # see the top of this file
  plant_material: {youngs_modulus: 1.0e5, poissons_ratio: 0.45, mass_density: 30.0, mass_damping: 5.0, stiffness_damping: 0.01}
  camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}
  target:
    left: {rpy_deg: [0.0, 20.0, 0.0]}
    right: {rpy_deg: [0.0, -20.0, 0.0]}

sponge_4_bending_y:
  object: {kind: sponge}
  plant_mesh: {target_nodes: 400}  # see the top of this file
  plant_material: {youngs_modulus: 1.0e5, poissons_ratio: 0.45, mass_density: 30.0, mass_damping: 5.0, stiffness_damping: 0.01}
  camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}
  target:
    left: {translation: [0.0, -0.01, 0.01], rpy_deg: [20.0, 0.0, 0.0]}
    right: {translation: [0.0, 0.01, 0.01], rpy_deg: [-20.0, 0.0, 0.0]}

sponge_5_bending_rotation:
  object: {kind: sponge}
  plant_mesh: {target_nodes: 400}  # see the top of this file
  plant_material: {youngs_modulus: 1.0e5, poissons_ratio: 0.45, mass_density: 30.0, mass_damping: 5.0, stiffness_damping: 0.01}
  camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}
  target:
    left: {translation: [0.02, -0.01, 0.02], rpy_deg: [10.0, 0.0, 15.0]}
    right: {translation: [-0.02, 0.01, -0.02], rpy_deg: [-10.0, 0.0, -15.0]}

thin_convoluted_foam_1_bending_rotation:
  object: {kind: thin_convoluted_foam}
  plant_mesh: {target_nodes: 400}  # see the top of this file
  plant_material: {youngs_modulus: 1.0e5, poissons_ratio: 0.45, mass_density: 30.0, mass_damping: 5.0, stiffness_damping: 0.01}
  camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}
  target:
    left: {translation: [0.01, -0.01, 0.01], rpy_deg: [15.0, 0.0, 10.0]}
    right: {translation: [0.01, 0.01, 0.01], rpy_deg: [-15.0, 0.0, -10.0]}

thin_convoluted_foam_2_stretching:
  object: {kind: thin_convoluted_foam}
  plant_mesh: {target_nodes: 400}  # see the top of this file
  plant_material: {youngs_modulus: 1.0e5, poissons_ratio: 0.45, mass_density: 30.0, mass_damping: 5.0, stiffness_damping: 0.01}
  camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}
  target:
    left: {translation: [0.0, 0.0075, 0.0]}
    right: {translation: [0.0, -0.0075, 0.0]}

convoluted_foam_1_bending_spinning:
  object: {kind: convoluted_foam}
  plant_mesh: {target_nodes: 400}  # see the top of this file
  plant_material: {youngs_modulus: 1.0e5, poissons_ratio: 0.45, mass_density: 30.0, mass_damping: 5.0, stiffness_damping: 0.01}
  camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}
  target:
    left: {translation: [0.02, -0.01, 0.0], rpy_deg: [0.0, 10.0, 15.0]}
    right: {translation: [-0.02, 0.01, 0.0], rpy_deg: [0.0, 10.0, 15.0]}

convoluted_foam_2_torsion:
  object: {kind: convoluted_foam}
  plant_mesh: {target_nodes: 400}  # see the top of this file
  plant_material: {youngs_modulus: 1.0e5, poissons_ratio: 0.45, mass_density: 30.0, mass_damping: 5.0, stiffness_damping: 0.01}
  camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}
  target:
    left: {rpy_deg: [0.0, 15.0, 0.0]}
    right: {rpy_deg: [0.0, -15.0, 0.0]}

foam_noodle_1_out_of_plane:
  object: {kind: foam_noodle}
  plant_mesh: {target_nodes: 400}  # see the top of this file
  plant_material: {youngs_modulus: 1.0e5, poissons_ratio: 0.45, mass_density: 30.0, mass_damping: 5.0, stiffness_damping: 0.01}
  camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}
  target:
    left: {translation: [0.0, 0.0, 0.04]}
    right: {translation: [0.0, 0.0, -0.04]}

# The paper's fifth noodle run: the model's mesh starts 5 mm off the real
# noodle, which the camera correction has to find.
foam_noodle_2_out_of_plane_rotation:
  object: {kind: foam_noodle}
  plant_mesh: {target_nodes: 400}  # see the top of this file
  plant_material: {youngs_modulus: 1.0e5, poissons_ratio: 0.45, mass_density: 30.0, mass_damping: 5.0, stiffness_damping: 0.01}
  camera: {depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}
  model_offset: {translation: [0.0, 0.0, 0.005]}
  target:
    left: {translation: [0.0, 0.0, 0.04], rpy_deg: [0.0, 0.0, 15.0]}
    right: {translation: [0.0, 0.0, -0.04], rpy_deg: [0.0, 0.0, 15.0]}
