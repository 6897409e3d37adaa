# Shapes to teach (python -m shaping.teach): scripted gripper motions that
# end at the wanted shape and hold it there; the teach tool records the
# camera's cloud of the object at the last keyframe. Displacements are in
# the world frame from each gripper's grasp pose, rotations (rpy_deg) about
# the grasp point; the left gripper holds the +y end. Then shape to it:
#   run_diagram.py --scenario_text "{target: {taught: out/goal.yaml}}"

# An in-plane bend with the ends raised a centimetre.
sponge_bend:
  simulation_duration: 3.0
  object: {kind: sponge}
  camera: {depth_noise_std_at_1m: 0.0026}
  scripted_motion:
    keyframes:
    - time: 2.0
      left: {translation: [0.0, -0.01, 0.01], rpy_deg: [0.0, 0.0, 12.0]}
      right: {translation: [0.0, 0.01, 0.01], rpy_deg: [0.0, 0.0, -12.0]}

# A twist about the long axis.
sponge_twist:
  simulation_duration: 3.0
  object: {kind: sponge}
  camera: {depth_noise_std_at_1m: 0.0026}
  scripted_motion:
    keyframes:
    - time: 2.0
      left: {rpy_deg: [0.0, 15.0, 0.0]}
      right: {rpy_deg: [0.0, -15.0, 0.0]}
