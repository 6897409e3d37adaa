# Closed-loop shaping tasks (the paper's simulated and robot task set):
# the controller reads the measured joints, predicts the whole shape with
# its FEM model, and servos it to the target with PCA features and a
# data-driven inverse interaction matrix; the dual-arm QP moves the arms.
#
# A target is the pair of gripper displacements from the grasp poses
# (world frame; rotations rpy_deg about the grasp point, world axes); the
# target mesh is the model's prediction there. The left gripper holds the
# +y end of the object. Unset keys take the defaults of shaping/cell/config.py
# (controller: D = 17 samples, k = 12 features, e < 0.05 m, 200 iterations;
# plant material E = 1e5 Pa, nu = 0.4; estimator material E = 2.5e6, nu = 0.3).

# The default demo: bend the sponge in its plane (about the world z axis).
sponge_bend_z:
  object: {kind: sponge}
  target:
    left: {translation: [0.0, -0.01, 0.0], rpy_deg: [0.0, 0.0, 15.0]}
    right: {translation: [0.0, 0.01, 0.0], rpy_deg: [0.0, 0.0, -15.0]}

# Bend out of its plane (about the world x axis, across the sponge's width).
sponge_bend_x:
  object: {kind: sponge}
  target:
    left: {translation: [0.0, -0.01, 0.01], rpy_deg: [20.0, 0.0, 0.0]}
    right: {translation: [0.0, 0.01, 0.01], rpy_deg: [-20.0, 0.0, 0.0]}

# Torsion about the long axis.
sponge_torsion:
  object: {kind: sponge}
  target:
    left: {rpy_deg: [0.0, 20.0, 0.0]}
    right: {rpy_deg: [0.0, -20.0, 0.0]}

# Compression with rotation: the ends pushed 2 cm together and tilted.
sponge_compression_rotation:
  object: {kind: sponge}
  target:
    left: {translation: [0.0, -0.02, 0.0], rpy_deg: [15.0, 0.0, 0.0]}
    right: {translation: [0.0, 0.02, 0.0], rpy_deg: [-15.0, 0.0, 0.0]}

# Bending with rotation: an in-plane bend and a tilt of the whole sponge.
sponge_bend_rotation:
  object: {kind: sponge}
  target:
    left: {translation: [0.02, -0.01, 0.02], rpy_deg: [10.0, 0.0, 15.0]}
    right: {translation: [-0.02, 0.01, -0.02], rpy_deg: [-10.0, 0.0, -15.0]}

# Stretching: the ends pulled 1.5 cm apart.
sponge_stretch:
  object: {kind: sponge}
  target:
    left: {translation: [0.0, 0.0075, 0.0]}
    right: {translation: [0.0, -0.0075, 0.0]}

# Out-of-plane deformation of the foam noodle (a DLO): one end up, the
# other down, both turned about z into an S. (Pushing a slender noodle's
# ends together would buckle it: the model then has no unique equilibrium
# and such a target is refused.)
noodle_out_of_plane:
  object: {kind: foam_noodle}
  # 400 plant vertices: at the default 135 the plant's linear tets lock at its nu = 0.4 and its
  # hidden side is no continuum's (the model-only and camera runs then differ from it by 15-20 mm
  # that no camera sees; at 400 the corrected model is within 2 mm of it), as in diagrams/table4.yaml
  plant_mesh: {target_nodes: 400}
  target:
    left: {translation: [0.0, 0.0, 0.04], rpy_deg: [0.0, 0.0, 15.0]}
    right: {translation: [0.0, 0.0, -0.04], rpy_deg: [0.0, 0.0, 15.0]}

# Stress monitoring (the paper's Fig. 21-22): a PLA test piece with PLA's
# known material in the model, bent toward a shape that would take it to
# about 85 MPa; the servo stops before a step the model says would pass
# the 50 MPa limit (stop reason stress_limit). PLA is stiff: small steps,
# and samples that barely stretch it. The thin piece covers little of the
# image, so the depth gate is tightened to keep the table out of the
# colour clustering.
pla_bend_stress_limit:
  object: {kind: pla_test_piece}
  plant_material: {youngs_modulus: 3.12e9, poissons_ratio: 0.36, mass_density: 1240.0, mass_damping: 5.0, stiffness_damping: 0.001}
  estimator_material: {youngs_modulus: 3.12e9, poissons_ratio: 0.36, mass_density: 1240.0}
  target:
    left: {translation: [0.0, -0.0012, 0.0], rpy_deg: [20.0, 0.0, 0.0]}
    right: {translation: [0.0, 0.0012, 0.0], rpy_deg: [-20.0, 0.0, 0.0]}
  controller:
    von_mises_limit: 5.0e7
    max_step_translation: 0.002
    max_step_rotation_deg: 0.5
    sample_translation: 0.002
    sample_rotation_deg: 2.0
    sample_max_stretch: 0.001
