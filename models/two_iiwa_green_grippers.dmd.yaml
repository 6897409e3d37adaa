# Two IIWA14 arms side by side on a table, facing +x, each with a green
# gripper. The object is not here: Drake's directives have no deformable
# bodies, so the station registers it. A scenario may name another
# directive file to move the arms.
directives:
- add_model:
    name: table
    file: package://shaping_models/table.sdf
- add_weld:
    parent: world
    child: table::table_top
    X_PC:
      translation: [0.45, 0.0, -0.025]
- add_model:
    name: iiwa_left
    file: package://shaping_models/iiwa14.sdf
- add_weld:
    parent: world
    child: iiwa_left::iiwa_link_0
    X_PC:
      translation: [0.0, 0.65, 0.0]
- add_model:
    name: gripper_left
    file: package://shaping_models/green_gripper.sdf
- add_weld:
    parent: iiwa_left::iiwa_flange
    child: gripper_left::gripper_body
- add_model:
    name: iiwa_right
    file: package://shaping_models/iiwa14.sdf
- add_weld:
    parent: world
    child: iiwa_right::iiwa_link_0
    X_PC:
      translation: [0.0, -0.65, 0.0]
- add_model:
    name: gripper_right
    file: package://shaping_models/green_gripper.sdf
- add_weld:
    parent: iiwa_right::iiwa_flange
    child: gripper_right::gripper_body
