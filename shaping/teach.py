"""`python -m shaping.teach`: teach a goal shape by showing it to the camera.

    python -m shaping.teach --scenario_file F --scenario_name N [--scenario_text T] \\
        [--hardware] [--lcm_url U] [--frames 5] [--sliders] --out goal.ply

The arms move the held object through the scenario's `scripted_motion`
keyframes (gripper displacements from the grasp, as a scripted run takes
them), or with `--sliders` wherever Meshcat's sliders say (each gripper's
displacement from the grasp; the arms follow slowly through the
controller's dual-arm QP, and the "Record" button records), in
simulation or on the robot (`--hardware`, over LCM: the same station the
shaping run uses), hold at the last one, let the object settle,
and the camera records it: `--frames` frames, each the object's cloud as
the controller's perception finds it (a frame without the object is
named and replaced by the next, up to `--frames` more tries), fused (a 2 mm voxel grid; the one
connected piece the grippers hold, so the table or anything else of the
object's colour is left out; Open3D's statistical outlier removal drops
the stray points). It writes

* `goal.ply`: the fused cloud, world frame, that any point-cloud tool opens;
* `goal.yaml` beside it: what a run needs (`points_file`, `frame: world`,
  the measured `gripper_poses`, where the target fit starts, and the
  camera's pose);
* in simulation only, `goal.sim_ground_truth.npy`: the plant's true shape
  then, named as ground truth, for scoring (`ground_truth_file` in the
  YAML); no controller reads it.

Then `target: {taught: goal.yaml}` shapes the object to it from wherever
it is. Exit status: 0 written, 2 bad input, 1 an internal error.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import yaml
from pydrake.systems.framework import LeafSystem

from shaping.cell.config import Scenario, ScenarioError
from shaping.cell.goal import MIN_POINTS, pose_dict
from shaping.cell.loading import add_scenario_arguments, scenario_from_arguments
from shaping.cell.poses import SIDES


def fuse(clouds: list, grippers_W: np.ndarray, voxel: float = 0.002, neighbours: int = 20, std_ratio: float = 2.0,
         gap: float = 0.01, near: float = 0.08) -> np.ndarray:
    """Several frames' clouds of the object as one: a voxel grid (the
    frames' noise averages within a voxel), the one connected piece that
    the grippers hold (Open3D's DBSCAN with `gap`: the piece with the most
    points within `near` of a grasp point; the table, or anything else of
    the object's colour, is another piece), then statistical outlier
    removal. `grippers_W`: (2, 3) the grasp points."""
    import open3d as o3d

    points = np.concatenate([c for c in clouds if len(c)]) if any(len(c) for c in clouds) else np.zeros((0, 3))
    if len(points) == 0:
        return points
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel)
    labels = np.asarray(pc.cluster_dbscan(eps=gap, min_points=5))
    pts = np.asarray(pc.points)
    held = np.min(np.linalg.norm(pts[:, None, :] - np.asarray(grippers_W)[None], axis=2), axis=1) <= near
    pieces = [k for k in np.unique(labels) if k >= 0]
    if not pieces:
        return np.zeros((0, 3))
    piece = max(pieces, key=lambda k: int(np.sum(held & (labels == k))))
    pc = pc.select_by_index(np.flatnonzero(labels == piece))
    pc, _ = pc.remove_statistical_outlier(nb_neighbors=neighbours, std_ratio=std_ratio)
    return np.asarray(pc.points)


def _connect(scenario: Scenario, hardware: bool, lcm):
    """The cell model (from the measured joints on hardware), the station,
    with the grasp planned once in simulation, and how to advance its
    simulator: on hardware on the robot's clock (`HardwareLink.advance`, as
    a shaping run does: behind a simulated robot slower than real time, a
    wall-clock pace ran the keyframes ahead of the arms and recorded before
    they arrived), else `AdvanceTo`."""
    from shaping.cell.grasp import plan_grasp
    from shaping.cell.model import MakeCellModel
    from shaping.station import MakeStation

    link, grasp = None, None
    if hardware:
        from shaping.hardware.lcm_station import HardwareLink

        link = HardwareLink.connect(scenario, lcm)
        cell = MakeCellModel(scenario, q_measured=link.first.q)
    else:
        grasp = plan_grasp(scenario)
        cell = MakeCellModel(scenario, grasp_plan=grasp)
    station = MakeStation(scenario, hardware=hardware, lcm=link.lcm if link else None, grasp_plan=grasp)
    return cell, station, (link.advance if link else lambda sim, t: sim.AdvanceTo(t))


def teach(scenario: Scenario, out: Path, *, hardware: bool | None = None, lcm=None, frames: int = 5,
          settle_s: float = 0.5) -> dict:
    """Moves the object through the keyframes and records the goal (module
    doc); returns what was written."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    from shaping.scripted import AddDrivenStation
    from shaping.scripted_motion import make_joint_trajectory

    if not scenario.scripted_motion.keyframes:
        raise ScenarioError("teaching needs the shape to move to: give scripted_motion keyframes (or --sliders)")
    hardware = scenario.hardware.enabled if hardware is None else hardware
    cell, station, advance = _connect(scenario, hardware, lcm)
    traj = make_joint_trajectory(cell.arms_plant, cell.grasp, cell.q_grasp, scenario.scripted_motion,
                                 joint_margin=np.radians(scenario.station.ik_joint_margin_deg))
    builder = DiagramBuilder()
    st = AddDrivenStation(builder, station, traj)
    sim = Simulator(builder.Build())
    sim.Initialize()
    advance(sim, traj.end_time() + settle_s)  # at the last keyframe, the object at rest
    return _record(scenario, cell, st, sim, advance, Path(out), frames, hardware)


def teach_with_sliders(scenario: Scenario, out: Path, meshcat, *, hardware: bool | None = None, lcm=None,
                       frames: int = 5, settle_s: float = 0.5, max_speed: float = 0.02,
                       record_after_s: float | None = None, timeout_s: float = 3600.0) -> dict:
    """Meshcat sliders move each gripper from its grasp (cm, degrees); the
    arms follow slowly (at most `max_speed` m/s) through the controller's
    dual-arm QP, in real time; the "Record" button records the goal there
    (`record_after_s`: at that sim time instead, for scripts and tests).
    The sliders start at the scenario's target displacements, if it has
    them."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    from shaping.controller.diffik import DiffIkLimits, DualArmDiffIk
    from shaping.target_picker import add_displacement_sliders, delete_displacement_sliders, set_displacement_sliders

    hardware = scenario.hardware.enabled if hardware is None else hardware
    cell, station, advance = _connect(scenario, hardware, lcm)
    cfg, margin = scenario.controller, np.radians(scenario.station.ik_joint_margin_deg)
    limits = DiffIkLimits.from_plant(cell.arms_plant, cfg.joint_velocity_fraction, cfg.joint_acceleration_limit,
                                     margin)
    builder = DiagramBuilder()
    st = builder.AddSystem(station)
    goals = builder.AddSystem(SliderGoals(meshcat, cell.grasp))
    # the sliders are the user's hands on the arms: no step check stands between them and the table, the QP does
    qp = builder.AddSystem(DualArmDiffIk(cell.arms_plant, limits, period=cfg.diffik_period, max_speed=max_speed,
                                         q_nominal=cell.q_grasp, obstacles=cell.obstacles,
                                         clearance=cfg.obstacle_clearance))
    for s in SIDES:
        builder.Connect(goals.GetOutputPort(f"X_WG_goal_{s}"), qp.GetInputPort(f"X_WG_goal_{s}"))
        builder.Connect(st.GetOutputPort(f"iiwa_{s}.position_measured"), qp.GetInputPort(f"iiwa_{s}.position_measured"))
        builder.Connect(qp.GetOutputPort(f"iiwa_{s}.position"), st.GetInputPort(f"iiwa_{s}.position"))
        if st.HasOutputPort(f"iiwa_{s}.position_published"):  # over LCM: what the gate sent (DualArmDiffIk)
            builder.Connect(st.GetOutputPort(f"iiwa_{s}.position_published"),
                            qp.GetInputPort(f"iiwa_{s}.position_published"))
    add_displacement_sliders(meshcat)
    if scenario.target is not None and not scenario.target.goal_file:  # the sliders start at the scenario's target
        set_displacement_sliders(meshcat, scenario.target)
    meshcat.AddButton(RECORD)
    clicks = meshcat.GetButtonClicks(RECORD)
    try:
        sim = Simulator(builder.Build())
        # the user's hands on the sliders: in real time (on hardware the robot's clock paces it)
        sim.set_target_realtime_rate(1.0 if record_after_s is None and not hardware else 0.0)
        sim.Initialize()
        print(f"teach: move the sliders in Meshcat ({meshcat.web_url()}), then press '{RECORD}'", flush=True)
        while (meshcat.GetButtonClicks(RECORD) == clicks if record_after_s is None
               else sim.get_context().get_time() < record_after_s):
            if sim.get_context().get_time() > timeout_s:
                raise RuntimeError(f"nothing recorded within {timeout_s:.0f} s")
            advance(sim, sim.get_context().get_time() + 0.05)
        advance(sim, sim.get_context().get_time() + settle_s)
        return _record(scenario, cell, st, sim, advance, Path(out), frames, hardware)
    finally:
        delete_displacement_sliders(meshcat)
        meshcat.DeleteButton(RECORD)


RECORD = "Record"


class SliderGoals(LeafSystem):
    """Both grippers' goal poses from Meshcat's displacement sliders,
    read at every evaluation (the user moves them as the arms follow).

    .. pydrake_system::

        name: SliderGoals
        output_ports:
        - X_WG_goal_left
        - X_WG_goal_right
    """

    def __init__(self, meshcat, grasp):
        super().__init__()
        from pydrake.common.value import AbstractValue
        from pydrake.math import RigidTransform

        self._meshcat, self._grasp = meshcat, grasp
        for s in SIDES:
            self.DeclareAbstractOutputPort(f"X_WG_goal_{s}", lambda: AbstractValue.Make(RigidTransform()),
                                           lambda c, o, s=s: o.set_value(self._poses()[s]),
                                           prerequisites_of_calc={self.time_ticket()})

    def _poses(self) -> dict:
        from shaping.cell.grasp import target_poses
        from shaping.target_picker import slider_displacements

        return target_poses(self._grasp, slider_displacements(self._meshcat))


def _record(scenario: Scenario, cell, st, sim, advance, out: Path, frames: int, hardware: bool) -> dict:
    """`frames` camera frames of the held object, fused, and the goal
    written (module doc). A frame in which perception finds no object (a
    frame lost or torn on the wire, a hand in the view) is named and
    replaced by the next, up to `frames` more tries."""
    from shaping.cell.grasp import forward_kinematics
    from shaping.cell.images import depth_array, rgb_array
    from shaping.controller.perception import PerceptionError, PerceptionParams, object_cloud

    ctx = st.GetMyContextFromRoot(sim.get_context())
    cam, params = scenario.camera, PerceptionParams(depth_margin=scenario.vision.depth_margin)
    clouds, hue = [], None
    for _ in range(2 * frames):
        if len(clouds) == frames:
            break
        rgb = rgb_array(st.GetOutputPort(f"{cam.name}.rgb_image").Eval(ctx))
        depth = depth_array(st.GetOutputPort(f"{cam.name}.depth_image").Eval(ctx))
        try:
            cloud, hue = object_cloud(rgb, depth, cell.camera_info, cell.X_WC, hue, params)
            if not len(cloud):
                raise PerceptionError("the grippers are not in view")
            clouds.append(cloud)
        except PerceptionError as e:
            print(f"teach: a frame without the object ({e}); the next frame is tried", file=sys.stderr)
        advance(sim, sim.get_context().get_time() + 1.0 / cam.fps)
    q = np.concatenate([st.GetOutputPort(f"iiwa_{s}.position_measured").Eval(ctx) for s in SIDES])
    X_WG = forward_kinematics(cell.arms_plant, cell.arms_plant.CreateDefaultContext(), q)
    points = fuse(clouds, np.array([X_WG[s].translation() for s in SIDES]))
    if len(points) < MIN_POINTS:
        raise RuntimeError(f"the camera saw {len(points)} points of the held object over {frames} frames (a goal "
                           f"needs {MIN_POINTS}): is the object in view, between the grippers?")
    return write_goal(out, points, X_WG, cell.X_WC, len(clouds),
                      None if hardware else st.GetOutputPort("object.sim_ground_truth_positions").Eval(ctx))


def write_goal(out: Path, points: np.ndarray, X_WG: dict, X_WC, frames: int, sim_ground_truth=None) -> dict:
    """The taught goal's PLY, its YAML and (simulation) its ground truth."""
    import open3d as o3d

    if out.suffix.lower() != ".ply":
        raise ScenarioError(f"--out {out}: a taught goal is written as a PLY file (goal.ply)")
    out.parent.mkdir(parents=True, exist_ok=True)
    o3d.io.write_point_cloud(str(out), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    meta = {"points_file": out.name, "frame": "world", "frames_fused": int(frames),
            "gripper_poses": {s: pose_dict(X_WG[s]) for s in SIDES}, "camera_pose": pose_dict(X_WC)}
    if sim_ground_truth is not None:
        truth = out.with_suffix(".sim_ground_truth.npy")
        np.save(truth, np.asarray(sim_ground_truth, float).reshape(-1, 3))
        meta["ground_truth_file"] = truth.name
    out.with_suffix(".yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    return {"points": int(len(points)), "ply": str(out), "yaml": str(out.with_suffix(".yaml")), **meta}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scenario_arguments(ap)
    ap.add_argument("--frames", type=int, default=5, help="camera frames fused into the goal")
    ap.add_argument("--sliders", action="store_true",
                    help="move the grippers with Meshcat sliders (the arms follow through the QP), then 'Record'")
    ap.add_argument("--out", required=True, help="the goal's PLY (a YAML is written beside it)")
    args = ap.parse_args(argv)
    from shaping.controller import threads

    threads.configure()
    try:
        scenario = scenario_from_arguments(args)
        if not 1 <= args.frames <= 100:
            raise ScenarioError(f"--frames must be in [1, 100], got {args.frames}")
        if Path(args.out).suffix.lower() != ".ply":
            raise ScenarioError(f"--out {args.out}: a taught goal is written as a PLY file (goal.ply)")
        if args.sliders:
            from shaping.viewer import make_meshcat

            written = teach_with_sliders(scenario, Path(args.out), make_meshcat(), hardware=args.hardware or None,
                                         frames=args.frames)
        else:
            written = teach(scenario, Path(args.out), hardware=args.hardware or None, frames=args.frames)
    except ScenarioError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # a clear one-line error: the robot, the camera, an object not seen
        if sys.flags.dev_mode:
            raise
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    print(f"taught goal: {written['points']} points from {written['frames_fused']} frames -> {written['ply']}, "
          f"{written['yaml']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
