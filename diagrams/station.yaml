# Station scenarios: scripted gripper motions (no controller yet) that show
# the object deforming. Each top-level key is one scenario; unset keys take
# the defaults of shaping/cell/config.py. Displacements are in the world frame
# from each gripper's grasp pose; rotations (rpy_deg) are about the grasp
# point. The left gripper holds the +y end.

# The default demo: a bend (both ends tilted about x, moved in a little),
# then a twist about the long axis, then back.
sponge_bend_twist:
  simulation_duration: 6.0
  object: {kind: sponge}
  scripted_motion:
    keyframes:
    - time: 1.5
      left: {translation: [0.0, -0.01, 0.01], rpy_deg: [20.0, 0.0, 0.0]}
      right: {translation: [0.0, 0.01, 0.01], rpy_deg: [-20.0, 0.0, 0.0]}
    - time: 3.0
      left: {translation: [0.0, -0.01, 0.01], rpy_deg: [20.0, 25.0, 0.0]}
      right: {translation: [0.0, 0.01, 0.01], rpy_deg: [-20.0, -25.0, 0.0]}
    - time: 4.5
      left: {translation: [0.0, 0.0, 0.0], rpy_deg: [0.0, 0.0, 0.0]}
      right: {translation: [0.0, 0.0, 0.0], rpy_deg: [0.0, 0.0, 0.0]}

# A 2 cm stretch of the sponge (1 cm each side), held.
sponge_stretch:
  simulation_duration: 2.0
  object: {kind: sponge}
  scripted_motion:
    keyframes:
    - time: 1.0
      left: {translation: [0.0, 0.01, 0.0]}
      right: {translation: [0.0, -0.01, 0.0]}

# The foam noodle (a DLO) waved out of plane.
noodle_wave:
  simulation_duration: 4.0
  object: {kind: foam_noodle}
  scripted_motion:
    keyframes:
    - time: 2.0
      left: {translation: [0.0, -0.05, 0.06], rpy_deg: [-20.0, 0.0, 0.0]}
      right: {translation: [0.0, 0.05, -0.02], rpy_deg: [10.0, 0.0, 0.0]}

# Convoluted foam bent about the z axis, gravity off.
convoluted_foam_bend_z:
  simulation_duration: 3.0
  object: {kind: convoluted_foam}
  station: {gravity: false}
  scripted_motion:
    keyframes:
    - time: 2.0
      left: {translation: [0.03, -0.02, 0.0], rpy_deg: [0.0, 0.0, -20.0]}
      right: {translation: [0.03, 0.02, 0.0], rpy_deg: [0.0, 0.0, 20.0]}

# The PLA test piece held still, with PLA's material in the plant.
pla_hold:
  simulation_duration: 1.0
  object: {kind: pla_test_piece}
  plant_material: {youngs_modulus: 3.12e9, poissons_ratio: 0.36, mass_density: 1240.0}
  estimator_material: {youngs_modulus: 3.12e9, poissons_ratio: 0.36, mass_density: 1240.0}
