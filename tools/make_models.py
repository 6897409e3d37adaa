#!/usr/bin/env python3
"""Writes the robot models in models/ from public kinematic data.

Run once after changing a number here: `python tools/make_models.py`; the
SDFs it writes are committed, so users never run it. Sources: KUKA LBR iiwa 14
R820 data sheet (see ../shared/reference/hardware-facts.md): joint offsets,
ranges, speeds, torques. Masses are rounded public estimates (about 30 kg in
all, 4-6 kg near the base, 1-2 kg near the flange); inertias are those of
solid cylinders of the link's length and a 6.5 cm radius.
"""

from __future__ import annotations

import math
from pathlib import Path

MODELS = Path(__file__).resolve().parent.parent / "models"

# (joint name, offset from the previous joint along z [m], axis, range [deg],
#  max speed [deg/s], max torque [N m], mass of the link it moves [kg])
JOINTS = [
    ("iiwa_joint_1", 0.1575, (0, 0, 1), 170, 85, 320, 5.8),
    ("iiwa_joint_2", 0.2025, (0, 1, 0), 120, 85, 320, 5.4),
    ("iiwa_joint_3", 0.2045, (0, 0, 1), 170, 100, 176, 3.2),
    ("iiwa_joint_4", 0.2155, (0, -1, 0), 120, 75, 176, 3.9),
    ("iiwa_joint_5", 0.1845, (0, 0, 1), 170, 130, 110, 2.3),
    ("iiwa_joint_6", 0.2155, (0, 1, 0), 120, 135, 40, 2.1),
    ("iiwa_joint_7", 0.0810, (0, 0, 1), 175, 135, 40, 0.5),
]
FLANGE = 0.045  # A7 -> flange
BASE_MASS = 5.0
RADIUS = 0.065


def _inertia(mass: float, length: float, r: float = RADIUS) -> str:
    ixx = mass * (3 * r * r + length * length) / 12.0
    izz = mass * r * r / 2.0
    return (
        f"<inertia><ixx>{ixx:.6f}</ixx><ixy>0</ixy><ixz>0</ixz>"
        f"<iyy>{ixx:.6f}</iyy><iyz>0</iyz><izz>{izz:.6f}</izz></inertia>"
    )


def _cyl(name: str, length: float, z0: float, r: float, rgba: str, collision: bool) -> str:
    pose = f"<pose>0 0 {z0 + length / 2:.5f} 0 0 0</pose>"
    vis = (
        f'<visual name="{name}_visual">{pose}<geometry><cylinder><radius>{r}</radius>'
        f"<length>{length:.5f}</length></cylinder></geometry>"
        f"<material><diffuse>{rgba}</diffuse></material></visual>"
    )
    if not collision:
        return vis
    col = (
        f'<collision name="{name}_collision">{pose}<geometry><capsule><radius>{r * 0.9:.4f}</radius>'
        f"<length>{max(length - 2 * r * 0.9, 0.01):.5f}</length></capsule></geometry></collision>"
    )
    return vis + col


def iiwa_sdf() -> str:
    grey, dark = "0.78 0.78 0.80 1", "0.35 0.35 0.38 1"
    out = ['<?xml version="1.0"?>', '<sdf version="1.7">', '<model name="iiwa14">',
           "<!-- Authored by tools/make_models.py from the KUKA LBR iiwa 14 R820 data sheet. -->"]
    lengths = [j[1] for j in JOINTS[1:]] + [FLANGE]
    out.append(
        '<link name="iiwa_link_0"><inertial><pose>0 0 0.07 0 0 0</pose>'
        f"<mass>{BASE_MASS}</mass>{_inertia(BASE_MASS, 0.1575, 0.09)}</inertial>"
        + _cyl("base", JOINTS[0][1], 0.0, 0.09, dark, True)
        + "</link>"
    )
    for i, ((name, offset, axis, rng, vel, eff, mass), length) in enumerate(zip(JOINTS, lengths), start=1):
        parent = f"iiwa_link_{i - 1}"
        child = f"iiwa_link_{i}"
        body = _cyl(f"link{i}", length, 0.0, RADIUS if i < 7 else 0.045, grey if i % 2 else dark, True)
        joint_ball = (
            f'<visual name="joint{i}_visual"><geometry><sphere><radius>{RADIUS * 1.05 if i < 7 else 0.05:.4f}'
            f"</radius></sphere></geometry><material><diffuse>{dark}</diffuse></material></visual>"
        )
        out.append(
            f'<link name="{child}"><pose relative_to="{parent}">0 0 {offset} 0 0 0</pose>'
            f"<inertial><pose>0 0 {length / 2:.5f} 0 0 0</pose><mass>{mass}</mass>"
            f"{_inertia(mass, length)}</inertial>{body}{joint_ball}</link>"
        )
        out.append(
            f'<joint name="{name}" type="revolute"><parent>{parent}</parent><child>{child}</child>'
            f"<axis><xyz>{axis[0]} {axis[1]} {axis[2]}</xyz><limit>"
            f"<lower>{-math.radians(rng):.6f}</lower><upper>{math.radians(rng):.6f}</upper>"
            f"<effort>{eff}</effort><velocity>{math.radians(vel):.6f}</velocity></limit>"
            f"<dynamics><damping>0.5</damping></dynamics></axis></joint>"
        )
    out.append(f'<frame name="iiwa_flange" attached_to="iiwa_link_7"><pose>0 0 {FLANGE} 0 0 0</pose></frame>')
    out += ["</model>", "</sdf>", ""]
    return "\n".join(out)


def gripper_sdf() -> str:
    """A green two-finger gripper; its body frame is the flange, the frame
    `grasp` is at the centre of the jaws, z along the approach direction and
    the fingers on either side along x. Visual geometry only: the object is
    held by fixed constraints, and a finger volume overlapping the object
    would otherwise push on it through contact."""
    green = "0.10 0.75 0.15 1"
    palm = 0.03
    finger_len, finger_w, finger_t, gap = 0.08, 0.05, 0.015, 0.06
    grasp_z = palm + finger_len - 0.03
    fingers = "".join(
        f'<visual name="finger_{side}"><pose>{s * (gap / 2 + finger_t / 2):.4f} 0 '
        f"{palm + finger_len / 2:.4f} 0 0 0</pose><geometry><box><size>{finger_t} {finger_w} {finger_len}"
        f"</size></box></geometry><material><diffuse>{green}</diffuse></material></visual>"
        for side, s in (("a", 1), ("b", -1))
    )
    return "\n".join([
        '<?xml version="1.0"?>', '<sdf version="1.7">', '<model name="green_gripper">',
        "<!-- Authored by tools/make_models.py. Green so that perception finds it by colour. -->",
        '<link name="gripper_body"><inertial><pose>0 0 0.04 0 0 0</pose><mass>0.6</mass>',
        "<inertia><ixx>0.0008</ixx><ixy>0</ixy><ixz>0</ixz><iyy>0.0008</iyy><iyz>0</iyz><izz>0.0005</izz></inertia>",
        "</inertial>",
        f'<visual name="palm"><pose>0 0 {palm / 2} 0 0 0</pose><geometry><box><size>{gap + 2 * finger_t} '
        f"0.07 {palm}</size></box></geometry><material><diffuse>{green}</diffuse></material></visual>",
        fingers,
        "</link>",
        f'<frame name="grasp" attached_to="gripper_body"><pose>0 0 {grasp_z:.4f} 0 0 0</pose></frame>',
        "</model>", "</sdf>", "",
    ])


def table_sdf() -> str:
    return "\n".join([
        '<?xml version="1.0"?>', '<sdf version="1.7">', '<model name="table">',
        '<link name="table_top">',
        '<visual name="top"><geometry><box><size>1.4 1.6 0.05</size></box></geometry>',
        "<material><diffuse>0.45 0.33 0.22 1</diffuse></material></visual>",
        '<collision name="top"><geometry><box><size>1.4 1.6 0.05</size></box></geometry></collision>',
        "</link>", "</model>", "</sdf>", "",
    ])


PACKAGE_XML = """<?xml version="1.0"?>
<package format="2">
  <name>shaping_models</name>
  <version>0.1.0</version>
  <description>Robot, gripper and table models of the shaping project, authored from public data.</description>
  <maintainer email="shaping@localhost">shaping</maintainer>
  <license>BSD-3-Clause</license>
</package>
"""

DIRECTIVES = """# Two IIWA14 arms side by side on a table, facing +x, each with a green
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
"""


def main() -> None:
    MODELS.mkdir(exist_ok=True)
    (MODELS / "iiwa14.sdf").write_text(iiwa_sdf())
    (MODELS / "green_gripper.sdf").write_text(gripper_sdf())
    (MODELS / "table.sdf").write_text(table_sdf())
    (MODELS / "package.xml").write_text(PACKAGE_XML)
    (MODELS / "two_iiwa_green_grippers.dmd.yaml").write_text(DIRECTIVES)
    print(f"wrote models to {MODELS}")


if __name__ == "__main__":
    main()
