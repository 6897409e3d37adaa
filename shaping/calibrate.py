"""Camera extrinsics from the green grippers: X_WC, written as a scenario
overlay.

    python -m shaping.calibrate --scenario_file F --scenario_name N \\
        [--scenario_text T] [--hardware] [--lcm_url U] [--out camera_overlay.yaml]

The arms' kinematics are known, so at each of several arm poses the
grippers' surfaces are known in the world frame (their illustration boxes,
read from the models, placed by forward kinematics of the measured
joints). The camera sees them as green pixels with depth: points in the
camera frame. One point-to-plane ICP (Open3D) over all poses at once finds
the X_WC that puts the camera's points on the grippers' faces that face
the camera, starting from the scenario's camera pose; a second pass with a
tight correspondence distance refines it.

The poses: both grippers moved together, rigidly about their midpoint
(the held object moves rigidly, nothing is strained): a few cm of
translation and turns of 15-25 degrees (`DEFAULT_POSES`), each held
until the arms settle. On hardware the same motion goes through the hardware
station's command gates.

The result is a scenario overlay in Drake's Transform schema:
`camera: {X_WC: {translation: [...], rotation: !Rpy {deg: [...]}}}`
(apply it with `--scenario_text "$(cat camera_overlay.yaml)"` or paste it
into the scenario); the report gives the residual and how far the camera
moved from the scenario's pose.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw

from shaping.cell.config import GripperDisplacement, Keyframe, Scenario, ScriptedMotion
from shaping.cell.loading import add_scenario_arguments, scenario_from_arguments
from shaping.cell.poses import SIDES, camera_pose

# (translation [m], roll-pitch-yaw [deg] about the grippers' midpoint), world frame: the held pair moves rigidly.
# Turns matter: seen from one side only, the faces along the grippers' approach axis are few and small, and a
# translation grid alone left 2.3 mm of bias along that axis (sponge_bend_z camera).
DEFAULT_POSES = [((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), ((0.04, 0.0, 0.0), (0.0, 0.0, 0.0)),
                 ((0.0, 0.0, 0.04), (0.0, 0.0, 0.0)), ((0.0, 0.0, -0.03), (0.0, 0.0, 0.0)),
                 ((0.0, 0.0, 0.0), (0.0, 0.0, 20.0)), ((0.0, 0.0, 0.0), (0.0, 0.0, -20.0)),
                 ((0.0, 0.0, 0.0), (15.0, 0.0, 0.0)), ((0.0, 0.0, 0.0), (-15.0, 0.0, 0.0)),
                 ((0.0, 0.0, 0.0), (0.0, 25.0, 0.0))]


class CalibrationError(RuntimeError):
    """The grippers were not seen well enough to calibrate."""


def gripper_boxes(directives_file: str) -> dict:
    """side -> [(X_BG box pose in the gripper body, size (3,))]: the
    gripper's illustration boxes as its model file gives them."""
    from pydrake.geometry import Box, Role, SceneGraph
    from pydrake.multibody.plant import MultibodyPlant

    from shaping.cell.grasp import GRIPPER, load_arms

    plant = MultibodyPlant(0.0)
    sg = SceneGraph()
    plant.RegisterAsSourceForSceneGraph(sg)
    load_arms(plant, directives_file)
    plant.Finalize()
    inspector = sg.model_inspector()
    out = {}
    for side in SIDES:
        body = plant.GetBodyByName("gripper_body", plant.GetModelInstanceByName(GRIPPER[side]))
        boxes = []
        for gid in inspector.GetGeometries(plant.GetBodyFrameIdOrThrow(body.index()), Role.kIllustration):
            shape = inspector.GetShape(gid)
            if isinstance(shape, Box):
                boxes.append((inspector.GetPoseInFrame(gid), np.array([shape.width(), shape.depth(), shape.height()])))
        if not boxes:
            raise CalibrationError(f"the {side} gripper model has no box geometry to calibrate on")
        out[side] = boxes
    return out


def box_surface(X_WB: RigidTransform, size: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points (k, 3) and outward normals on a box's six faces, world frame."""
    pts, nrm = [], []
    half = size / 2
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        na, nb = max(2, int(np.ceil(size[a] / spacing)) + 1), max(2, int(np.ceil(size[b] / spacing)) + 1)
        ga, gb = np.meshgrid(np.linspace(-half[a], half[a], na), np.linspace(-half[b], half[b], nb))
        for sign in (-1.0, 1.0):
            p = np.zeros((ga.size, 3))
            p[:, a], p[:, b], p[:, axis] = ga.ravel(), gb.ravel(), sign * half[axis]
            n = np.zeros((ga.size, 3))
            n[:, axis] = sign
            pts.append(p)
            nrm.append(n)
    p, n = np.vstack(pts), np.vstack(nrm)
    R = X_WB.rotation().matrix()
    return p @ R.T + X_WB.translation(), n @ R.T


def green_points_C(rgb: np.ndarray, depth: np.ndarray, info) -> np.ndarray:
    """The grippers' pixels (perception's green mask), back-projected in
    the camera frame; eroded by one pixel (edge pixels mix colours and
    depths), pixels without depth dropped."""
    import cv2

    from shaping.controller.perception import PerceptionParams, back_project, gripper_mask, hsv_of

    mask = gripper_mask(hsv_of(np.ascontiguousarray(rgb)), PerceptionParams())
    mask = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    mask &= np.isfinite(depth) & (depth > 0)  # no return (a D435's dropped pixels are 0)
    return back_project(depth, mask, info)


def solve_extrinsics(observations, boxes: dict, X_WC0: RigidTransform, spacing: float = 0.002) -> tuple:
    """X_WC from [(points_C (k, 3), {side: X_WB})] by point-to-plane ICP
    of the camera's points onto the grippers' faces that face the camera
    (module doc). Returns (X_WC, rms residual [m], inlier fraction)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src, dst, dst_n = [], [], []
    cam = X_WC0.translation()
    for pts_C, X_WB in observations:
        src.append(pts_C)
        for side in SIDES:
            for X_BG, size in boxes[side]:
                p, n = box_surface(X_WB[side] @ X_BG, size, spacing)
                facing = np.einsum("ij,ij->i", n, cam - p) > 0
                dst.append(p[facing])
                dst_n.append(n[facing])
    src = np.vstack(src)
    if len(src) < 200:
        raise CalibrationError(f"only {len(src)} gripper points seen over {len(observations)} poses (at least 200 "
                               f"are needed): are the green grippers in view?")
    full = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    coarse = full.voxel_down_sample(0.004)  # averages the depth noise for the coarse passes
    t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack(dst)))
    t.normals = o3d.utility.Vector3dVector(np.vstack(dst_n))
    T = X_WC0.GetAsMatrix4()
    # coarse to fine, with a robust (Tukey) loss: noisy points at the boxes' edges otherwise pull a 2 cm / 2 deg
    # start onto the wrong faces (measured: 75 mm off with D435-like noise, converged without it)
    for cloud, distance in ((coarse, 0.03), (coarse, 0.015), (coarse, 0.008), (full, 0.005)):
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=distance / 2))
        res = reg.registration_icp(cloud, t, distance, T, est,
                                   reg.ICPConvergenceCriteria(max_iteration=80, relative_rmse=1e-9,
                                                              relative_fitness=1e-9))
        T = res.transformation
    return RigidTransform(np.asarray(T)), float(res.inlier_rmse), float(res.fitness)


def calibration_motion(X_WG: dict, poses, hold: float = 0.8, move: float = 2.5) -> ScriptedMotion:
    """Both grippers moved to each pose (a rigid motion of the pair about
    their midpoint, module doc) and held."""
    c = 0.5 * (X_WG["left"].translation() + X_WG["right"].translation())
    keys, t = [], 0.0
    for translation, rpy in poses:
        R = RollPitchYaw(np.radians(rpy)).ToRotationMatrix().matrix()
        disp = {s: GripperDisplacement(
            translation=((R - np.eye(3)) @ (X_WG[s].translation() - c) + np.asarray(translation, float)).tolist(),
            rpy_deg=[float(a) for a in rpy]) for s in SIDES}
        t += move
        keys.append(Keyframe(time=t, left=disp["left"], right=disp["right"]))
        t += hold
        keys.append(Keyframe(time=t, left=dataclasses.replace(disp["left"]), right=dataclasses.replace(disp["right"])))
    return ScriptedMotion(keyframes=keys)


def calibrate(scenario: Scenario, poses=DEFAULT_POSES, *, hardware: bool | None = None, lcm=None,
              sim_world: Scenario | None = None) -> dict:
    """Moves the arms through the calibration poses, collects the grippers'
    points and solves X_WC (module doc); returns the report. `sim_world`
    (simulation, tests): the simulated cell's own scenario, where the
    camera really is; `scenario` is what the controller believes."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    from shaping.cell.model import MakeCellModel
    from shaping.cell.grasp import forward_kinematics, grasp_frame
    from shaping.cell.images import depth_array, rgb_array
    from shaping.scripted import AddDrivenStation
    from shaping.scripted_motion import make_joint_trajectory
    from shaping.station import MakeStation

    hardware = scenario.hardware.enabled if hardware is None else hardware
    link = None
    if hardware:
        from shaping.hardware.lcm_station import HardwareLink

        link = HardwareLink.connect(scenario, lcm)
        cell = MakeCellModel(scenario, q_measured=link.first.q)
    else:
        cell = MakeCellModel(scenario)
    motion = calibration_motion(cell.grasp.X_WG, poses)
    traj = make_joint_trajectory(cell.arms_plant, cell.grasp, cell.q_grasp, motion,
                                 joint_margin=np.radians(scenario.station.ik_joint_margin_deg), speed_fraction=0.5)
    builder = DiagramBuilder()
    st = AddDrivenStation(builder, MakeStation(sim_world or scenario, hardware=hardware,
                                               lcm=link.lcm if link else None), traj)
    diagram = builder.Build()
    sim = Simulator(diagram)
    # on hardware on the robot's clock (HardwareLink.advance, as a shaping run and the teach tool do): a
    # wall-clock pace runs the motion ahead of a robot slower than real time and shoots before it settles
    advance = link.advance if link else Simulator.AdvanceTo
    sim.Initialize()
    ctx = st.GetMyContextFromRoot(sim.get_context())
    info = cell.camera_info
    # the gripper body frames from the grasp frames: X_WB = X_WG X_GB
    plant = cell.arms_plant
    pctx = plant.CreateDefaultContext()
    from shaping.cell.grasp import GRIPPER

    X_GB = {}
    for side in SIDES:
        body = plant.GetBodyByName("gripper_body", plant.GetModelInstanceByName(GRIPPER[side]))
        X_GB[side] = grasp_frame(plant, side).CalcPose(pctx, body.body_frame()).inverse()
    observations = []
    for k in range(len(poses)):
        t_hold_end = motion.keyframes[2 * k + 1].time
        advance(sim, t_hold_end - 0.05)  # settled at the pose
        q = np.concatenate([st.GetOutputPort(f"iiwa_{s}.position_measured").Eval(ctx) for s in SIDES])
        X_WG = forward_kinematics(plant, pctx, q)
        rgb = rgb_array(st.GetOutputPort(f"{scenario.camera.name}.rgb_image").Eval(ctx))
        depth = depth_array(st.GetOutputPort(f"{scenario.camera.name}.depth_image").Eval(ctx))
        pts = green_points_C(rgb, depth, info)
        observations.append((pts, {s: X_WG[s] @ X_GB[s] for s in SIDES}))
    boxes = gripper_boxes(scenario.station.directives_file)
    X_WC0 = camera_pose(scenario.camera)
    X_WC, rms, fitness = solve_extrinsics(observations, boxes, X_WC0)
    moved = X_WC0.inverse() @ X_WC
    angle = float(np.degrees(np.arccos(np.clip((np.trace(moved.rotation().matrix()) - 1) / 2, -1, 1))))
    rpy = np.degrees(RollPitchYaw(X_WC.rotation()).vector())
    return {"X_WC": {"translation": X_WC.translation().tolist(), "rpy_deg": rpy.tolist()},
            "residual_rms_m": rms, "inlier_fraction": fitness, "poses": len(observations),
            "points": int(sum(len(o[0]) for o in observations)),
            "moved_from_scenario_m": float(np.linalg.norm(moved.translation())), "moved_from_scenario_deg": angle,
            "X_WC_matrix": X_WC.GetAsMatrix4().tolist()}


def overlay_yaml(report: dict) -> str:
    t, r = report["X_WC"]["translation"], report["X_WC"]["rpy_deg"]
    fmt = lambda v: "[" + ", ".join(f"{x:.6f}" for x in v) + "]"  # noqa: E731
    return f"camera: {{X_WC: {{translation: {fmt(t)}, rotation: !Rpy {{deg: {fmt(r)}}}}}}}\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scenario_arguments(ap)
    ap.add_argument("--out", default="camera_overlay.yaml", help="the scenario overlay written (YAML)")
    args = ap.parse_args(argv)
    from shaping.controller import threads

    threads.configure()
    from shaping.cell.config import ScenarioError

    try:
        scenario = scenario_from_arguments(args)
    except ScenarioError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        report = calibrate(scenario, hardware=args.hardware or scenario.hardware.enabled)
    except Exception as e:  # a clear one-line error: the robot, the camera, the grippers not seen
        if sys.flags.dev_mode:
            raise
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    Path(args.out).write_text(overlay_yaml(report))
    print(f"X_WC: translation {np.round(report['X_WC']['translation'], 4).tolist()} m, rpy "
          f"{np.round(report['X_WC']['rpy_deg'], 3).tolist()} deg; residual {1e3 * report['residual_rms_m']:.2f} mm "
          f"over {report['points']} points at {report['poses']} poses; moved {1e3 * report['moved_from_scenario_m']:.1f}"
          f" mm / {report['moved_from_scenario_deg']:.2f} deg from the scenario's camera")
    print(f"overlay: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
