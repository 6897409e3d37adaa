"""The simulated station: two position-controlled IIWA arms holding a
deformable object, seen by an RGB-D camera.

``MakeSimulatedStation(scenario, meshcat)`` returns a Diagram and nothing
else (``shaping.station.MakeStation`` hands off to it, or to the LCM
station on hardware). Its ports are those a real cell has, named
``{model_instance}.{signal}``, the same as the hardware station's:

.. pydrake_system::

    name: station
    input_ports:
    - iiwa_left.position
    - iiwa_right.position
    output_ports:
    - iiwa_left.position_commanded
    - iiwa_left.position_measured
    - iiwa_left.velocity_estimated
    - iiwa_left.torque_measured
    - iiwa_left.torque_external
    - iiwa_right.position_commanded
    - iiwa_right.position_measured
    - iiwa_right.velocity_estimated
    - iiwa_right.torque_measured
    - iiwa_right.torque_external
    - camera.rgb_image
    - camera.depth_image
    - robot.fault
    - object.sim_ground_truth_positions

``robot.fault`` is a `shaping.signals.RobotFault` (0: none): on hardware
the command gate's (no status, an unsafe command refused); in simulation
always none. ``object.sim_ground_truth_positions`` (the plant's deformable
vertices, world frame, flattened xyz) exists in simulation only: it is for
scoring (`shaping.sim.scoring`) and pictures, and no controller may read it.
On hardware (`shaping.hardware`) the arms and the camera come over LCM.

The simulated world is not the controller's model: the plant's object has
its own mesh (``plant_mesh``) and material (``plant_material``); the
controller's model (`shaping.cell.model`) is built from the same catalogue
entry. Drake's deformable solve costs about n^1.5-2 in the plant's vertex
count, so the plant defaults to ~135 vertices and renders a fine embedded
visual surface. The object is held by Drake fixed constraints on the
plant-mesh vertices inside each gripper's holding box, at the scenario's
grasp (`grasp.plan_grasp`). Both arms go through Drake's ``SimIiwaDriver``
in position mode, so the sim takes the commands a real IIWA takes (and lags
them as a real one does). The module imports nothing of the controller.
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    GeometryConfigurationVector,
    GeometryInstance,
    IllustrationProperties,
    MakeRenderEngineVtk,
    Mesh,
    Meshcat,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    PerceptionProperties,
    ProximityProperties,
    RenderEngineVtkParams,
    Rgba,
    Role,
)
from pydrake.manipulation import IiwaDriver, SimIiwaDriver
from pydrake.multibody.fem import DeformableBodyConfig
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant
from pydrake.multibody.tree import PdControllerGains
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantValueSource, Multiplexer, SharedPointerSystem
from pydrake.systems.sensors import CameraConfig, RgbdSensor

from shaping.cell import objects
from shaping.cell.config import MaterialConfig, Scenario
from shaping.cell.grasp import (
    ARM,
    GRIPPER,
    GraspPlan,
    add_models_package,
    forward_kinematics,
    load_arms,
    make_arms_plant,
    plan_grasp,
    resolve_url,
)
from shaping.cell.mesh import ObjectMesh, boundary_triangles, tet_signed_volumes, write_obj, write_vtk
from shaping.cell.poses import SIDES, camera_pose
from shaping.cell.signals import ARM_SIGNALS, RobotFault
from shaping.cell.compat import MESHCAT_DRAWS_DEFORMABLES
from shaping.cell.visualization import DeformableMeshcatVisualizer

DEFAULT_KP = np.array([100.0] * 7)


def _boundary_scene(nodes: np.ndarray, tris: np.ndarray):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(nodes.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
    return scene


def enclose_visual_surface(mesh: ObjectMesh, max_push: float = 0.002, max_push_fraction: float = 0.03,
                           tolerance: float = 5e-5, passes: int = 6) -> ObjectMesh:
    """The plant's tet mesh with its boundary nodes pushed out along their
    normals, where needed and by at most `max_push` (and
    `max_push_fraction` of the object's smallest extent: a rope or a thin
    piece must not grow by much), so that the visual vertices lie inside it: Drake renders a deformable body's embedded
    visual mesh only from inside its tets, and a fine curved surface (a
    noodle's circle around a coarse polygon) sticks out of a coarse mesh by
    a few mm. A pass that would invert a tet is not taken. What still sticks
    out (a foam's egg-crate crests, which a coarse mesh cannot carry) is
    left to `embedded_surface`."""
    import open3d as o3d

    nodes = mesh.nodes.copy()
    tris = boundary_triangles(mesh.tets, nodes)
    on_boundary = np.unique(tris)
    total = np.zeros(len(nodes))
    lo, hi = mesh.extent()
    max_push = min(max_push, max_push_fraction * float(np.min(hi - lo)))
    q = o3d.core.Tensor(mesh.visual_nodes.astype(np.float32))
    for _ in range(passes):
        scene = _boundary_scene(nodes, tris)
        sd = scene.compute_signed_distance(q).numpy().astype(float)  # > 0 outside
        out = sd > tolerance
        if not out.any():
            break
        prim = scene.compute_closest_points(q)["primitive_ids"].numpy()
        fn = np.cross(nodes[tris[:, 1]] - nodes[tris[:, 0]], nodes[tris[:, 2]] - nodes[tris[:, 0]])
        vn = np.zeros_like(nodes)
        for k in range(3):
            np.add.at(vn, tris[:, k], fn)
        vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
        push = np.zeros(len(nodes))
        for v in np.flatnonzero(out):
            for a in tris[prim[v]]:
                push[a] = max(push[a], sd[v] + tolerance)
        push = np.minimum(push, max_push - total)
        if not push.any():
            break
        trial = nodes.copy()
        trial[on_boundary] += push[on_boundary, None] * vn[on_boundary]
        if (tet_signed_volumes(trial, mesh.tets) <= 0).any():
            break
        nodes, total = trial, total + push
    return ObjectMesh.from_arrays(nodes, mesh.tets, mesh.visual_nodes, mesh.visual_tris, kind=mesh.kind)


def embedded_surface(mesh: ObjectMesh, inset: float = 1e-3) -> np.ndarray:
    """The visual vertices as the plant can render them: those outside the
    tet mesh (what `enclose_visual_surface` left: a foam's crests) moved to
    the closest point of its boundary, then every vertex put strictly inside
    its tet (barycentric weights clamped and blended by `inset` toward the
    tet's centre: a few hundredths of a mm)."""
    import open3d as o3d

    from shaping.cell.mesh import barycentric_coordinates

    tris = boundary_triangles(mesh.tets, mesh.nodes)
    scene = _boundary_scene(mesh.nodes, tris)
    pts = mesh.visual_nodes.copy()
    sd = scene.compute_signed_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy().astype(float)
    far = sd > 0
    if far.any():
        ans = scene.compute_closest_points(o3d.core.Tensor(pts[far].astype(np.float32)))
        pts[far] = ans["points"].numpy().astype(float)
    tet, w = barycentric_coordinates(mesh.nodes, mesh.tets, pts)
    w = np.clip(w, 0.0, None)
    w /= w.sum(axis=1, keepdims=True)
    w = (1.0 - inset) * w + inset / 4.0
    return np.einsum("sk,skj->sj", w, mesh.nodes[mesh.tets[tet]])


def deformable_config(m: MaterialConfig) -> DeformableBodyConfig:
    c = DeformableBodyConfig()
    c.set_youngs_modulus(m.youngs_modulus)
    c.set_poissons_ratio(m.poissons_ratio)
    c.set_mass_density(m.mass_density)
    c.set_mass_damping_coefficient(m.mass_damping)
    c.set_stiffness_damping_coefficient(m.stiffness_damping)
    return c


class ObjectGroundTruth(LeafSystem):
    """Sim-only ground truth: the plant's deformable vertex positions.

    .. pydrake_system::

        name: ObjectGroundTruth
        input_ports:
        - deformable_body_configuration
        output_ports:
        - positions
    """

    def __init__(self, geometry_id, num_vertices: int):
        super().__init__()
        self._gid = geometry_id
        self.DeclareAbstractInputPort(
            "deformable_body_configuration", AbstractValue.Make(GeometryConfigurationVector())
        )
        self.DeclareVectorOutputPort("positions", 3 * num_vertices, self._calc)

    def _calc(self, context, output):
        output.SetFromVector(self.get_input_port(0).Eval(context).value(self._gid))


def _controller_plant(directives_file: str, gravity: bool) -> MultibodyPlant:
    """One arm with its gripper welded on, base at the origin: the model the
    IIWA driver's inverse dynamics uses (it does not know about the object)."""
    plant = MultibodyPlant(0.0)
    parser = Parser(plant)
    add_models_package(parser)
    arm = parser.AddModels(resolve_url("package://shaping_models/iiwa14.sdf"))[0]
    grip = parser.AddModels(resolve_url("package://shaping_models/green_gripper.sdf"))[0]
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("iiwa_link_0", arm))
    plant.WeldFrames(plant.GetFrameByName("iiwa_flange", arm), plant.GetFrameByName("gripper_body", grip))
    if not gravity:
        plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, 0.0])
    plant.Finalize()
    return plant


def camera_config(scenario: Scenario) -> CameraConfig:
    c = scenario.camera
    cfg = CameraConfig()
    cfg.name = c.name
    cfg.width, cfg.height = c.width, c.height
    cfg.focal = CameraConfig.FocalLength(x=c.fx, y=c.fy)
    # The scenario's principal point is in OpenCV's convention (pixel u's
    # centre at u; default the image centre). Drake's VTK renderer puts
    # pixel u's centre at u + 0.5 from the principal point it is given
    # (measured: back-projected planes 0.65 mm off at 0.8 m, half a pixel,
    # until shifted), so the rendered camera is given half a pixel more.
    cfg.center_x = ((c.width - 1) / 2.0 if c.cx is None else c.cx) + 0.5
    cfg.center_y = ((c.height - 1) / 2.0 if c.cy is None else c.cy) + 0.5
    cfg.z_near, cfg.z_far = c.z_near, c.z_far
    cfg.clipping_near, cfg.clipping_far = min(0.05, c.z_near), c.z_far + 1.0
    cfg.renderer_name = "vtk"
    cfg.background = Rgba(*c.background)
    return cfg


_SIM_MESHES: dict = {}


def sim_object_mesh(scenario: Scenario) -> ObjectMesh:
    """The simulated object's tet mesh in its own frame: the catalogue mesh
    at the plant's resolution, enclosing its visual surface (which the
    camera renders). Cached: the station and the sim scoring share it."""
    key = repr((dataclasses.asdict(scenario.object), dataclasses.asdict(scenario.plant_mesh)))
    if key not in _SIM_MESHES:
        if len(_SIM_MESHES) >= 8:
            _SIM_MESHES.pop(next(iter(_SIM_MESHES)))
        _SIM_MESHES[key] = enclose_visual_surface(_plant_mesh(scenario))
    return _SIM_MESHES[key]


WAVY = ("thin_convoluted_foam", "convoluted_foam")


def _plant_mesh(scenario: Scenario) -> ObjectMesh:
    """The catalogue mesh at the plant's resolution. A convoluted foam's
    tets fill the slab up to its crests (thickness t + a, the egg-crate's
    envelope), with the egg-crate as the embedded visual surface: a coarse
    tet mesh that follows the wave samples it too sparsely, and the crests
    between its nodes, which the renderer can only draw from inside the
    tets, were flattened by up to 12 mm (1.9 mm RMS over the surface), so the
    camera saw a flatter foam than the object. The filled troughs make the
    plant stiffer in bending (by up to (1 + a/t)^3), a material the
    controller does not know anyway."""
    obj = scenario.object
    mesh = objects.scenario_mesh(obj, scenario.plant_mesh)
    if obj.kind not in WAVY or obj.mesh_file:
        return mesh
    size = objects.resolve_size(obj.kind, obj.size())
    a = size["wave_amplitude"]
    slab = objects.make_object_mesh(
        "sponge", {"length": size["length"], "width": size["width"], "thickness": size["thickness"] + a},
        target_nodes=scenario.plant_mesh.target_nodes, element_size=scenario.plant_mesh.element_size,
        visual_refinement=1.0)
    nodes = slab.nodes + np.array([0.0, 0.0, a / 2.0])
    return ObjectMesh.from_arrays(nodes, slab.tets, mesh.visual_nodes, mesh.visual_tris, kind=mesh.kind)


def held_vertices(arms_plant: MultibodyPlant, plan: GraspPlan, plant_mesh_W: ObjectMesh) -> dict:
    """side -> the plant-mesh vertices (world frame, at rest) inside that
    gripper's holding box at the planned grasp: the fixed constraint's."""
    X_WG = forward_kinematics(arms_plant, arms_plant.CreateDefaultContext(), plan.q_grasp)
    held = {s: np.flatnonzero(plan.grasp.box[s].contains(X_WG[s], plant_mesh_W.nodes)) for s in SIDES}
    for s in SIDES:
        if len(held[s]) == 0:
            raise ValueError(f"the {s} holding box contains no vertex of the plant mesh; enlarge grasp.depth")
    if np.intersect1d(held["left"], held["right"]).size:
        raise ValueError("the two holding boxes overlap: the object is too short for this grasp.depth")
    return held


def MakeSimulatedStation(scenario: Scenario, meshcat: Meshcat | None = None, *, grasp_plan: GraspPlan | None = None,
                         mesh_dir: Path | None = None) -> Diagram:
    """The simulated station diagram for a scenario (module doc), its
    object held at `grasp_plan` (default: planned here, `plan_grasp`)."""
    if scenario.camera.source not in ("auto", "sim"):
        raise ValueError(f"camera.source '{scenario.camera.source}' needs the hardware station (hardware: true); "
                         f"the simulated station renders its own camera")
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(scenario.station.plant, builder)  # Drake's MultibodyPlantConfig
    load_arms(plant, scenario.station.directives_file)
    if not scenario.station.gravity:
        plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, 0.0])
    arms_plant = make_arms_plant(scenario.station.directives_file)
    plan = grasp_plan or plan_grasp(scenario, arms_plant)
    body_id, plant_mesh_W, rgba = _AddObject(plant, scenario, plan, mesh_dir)
    _AddGraspConstraints(plant, arms_plant, body_id, plan, plant_mesh_W)
    _AddJointServos(plant, scenario)
    plant.Finalize()
    for i, side in enumerate(SIDES):
        plant.SetDefaultPositions(plant.GetModelInstanceByName(ARM[side]), plan.q_grasp[7 * i:7 * i + 7])
    _AddSimDrivers(builder, plant, scenario)
    _AddSimCamera(builder, scene_graph, scenario)
    gt = _AddGroundTruth(builder, plant, body_id, plant_mesh_W.num_nodes)
    fault = builder.AddSystem(ConstantValueSource(AbstractValue.Make(RobotFault.NONE)))
    fault.set_name("robot_fault")
    builder.ExportOutput(fault.get_output_port(), "robot.fault")
    if meshcat is not None:
        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat, MeshcatVisualizerParams(role=Role.kIllustration))
        if not MESHCAT_DRAWS_DEFORMABLES:  # Drake < 1.55 skips deformable bodies: draw it ourselves
            viz = builder.AddSystem(DeformableMeshcatVisualizer(
                meshcat, "/object/plant_ground_truth", None, tris_of_nodes=boundary_triangles(plant_mesh_W.tets),
                rgba=rgba, num_nodes=plant_mesh_W.num_nodes))
            viz.set_name("object_meshcat")
            builder.Connect(gt.get_output_port(0), viz.get_input_port(0))
    diagram = builder.Build()
    diagram.set_name("station")
    return diagram


def _AddObject(plant: MultibodyPlant, scenario: Scenario, plan: GraspPlan, mesh_dir):
    """The deformable object, registered at rest at the planned pose; the
    camera sees its fine visual surface (a foam's egg-crate face), embedded
    in and driven by the coarse tet mesh the plant simulates (without it
    the coarse tet surface renders flat)."""
    mesh_O = sim_object_mesh(scenario)
    X_WO = plan.X_WO
    mesh_dir = Path(mesh_dir or tempfile.mkdtemp(prefix="shaping_plant_mesh_"))
    vtk_path = mesh_dir / "object_plant.vtk"
    write_vtk(vtk_path, mesh_O.nodes, mesh_O.tets)
    rgba = scenario.object.color or objects.default_color(mesh_O.kind)
    instance = GeometryInstance(X_WO, Mesh(str(vtk_path)), "object")
    instance.set_proximity_properties(ProximityProperties())
    illus = IllustrationProperties()
    illus.AddProperty("phong", "diffuse", Rgba(*rgba))
    instance.set_illustration_properties(illus)
    percep = PerceptionProperties()
    percep.AddProperty("phong", "diffuse", Rgba(*rgba))
    obj_path = mesh_dir / "object_visual.obj"
    write_obj(obj_path, embedded_surface(mesh_O), mesh_O.visual_tris)
    percep.AddProperty("deformable", "embedded_mesh", str(obj_path))
    instance.set_perception_properties(percep)
    body_id = plant.mutable_deformable_model().RegisterDeformableBody(
        instance, deformable_config(scenario.plant_material), 1.0)
    mesh_W = mesh_O.transformed(X_WO.rotation().matrix(), X_WO.translation())
    return body_id, mesh_W, rgba


def _AddGraspConstraints(plant, arms_plant, body_id, plan: GraspPlan, plant_mesh_W: ObjectMesh) -> None:
    """Fixed constraints: the vertices inside each holding box follow the gripper."""
    held_vertices(arms_plant, plan, plant_mesh_W)  # refuses an empty or overlapping box, naming it
    ctx = arms_plant.CreateDefaultContext()
    X_WG = forward_kinematics(arms_plant, ctx, plan.q_grasp)
    dm = plant.mutable_deformable_model()
    for side in SIDES:
        gripper_body = plant.GetBodyByName("gripper_body", plant.GetModelInstanceByName(GRIPPER[side]))
        X_WB = arms_plant.GetBodyByName("gripper_body", arms_plant.GetModelInstanceByName(GRIPPER[side])
                                        ).EvalPoseInWorld(ctx)
        box = plan.grasp.box[side]
        dm.AddFixedConstraint(body_id, gripper_body, X_WB.inverse() @ plan.X_WO, box.shape(),
                              X_WB.inverse() @ X_WG[side] @ box.X_GB)


def _AddJointServos(plant: MultibodyPlant, scenario: Scenario) -> None:
    """Joint servo stiffness: an IIWA's position controller is stiff (the
    object's load barely deflects it). The IIWA driver's inverse dynamics
    scales its gains by the arm's mass matrix, which leaves the light wrist
    joints soft under an object's torque, so the plant's own PD actuators
    (integrated implicitly by SAP, hence stable at any gain) supply the
    stiffness and the driver supplies gravity/Coriolis feed-forward. Effort
    limits still clamp the total."""
    st = scenario.station
    kp = np.asarray(st.joint_stiffness, float)
    for side in SIDES:
        inst = plant.GetModelInstanceByName(ARM[side])
        for j in range(7):
            plant.GetJointActuatorByName(f"iiwa_joint_{j + 1}", inst).set_controller_gains(
                PdControllerGains(p=kp[j], d=st.joint_damping_ratio * kp[j]))


def _AddSimDrivers(builder: DiagramBuilder, plant: MultibodyPlant, scenario: Scenario) -> None:
    """Drake's simulated IIWA interface per arm, configured by the
    scenario's `model_drivers` (position mode); the controller plants the
    drivers reference live in the diagram (Drake's `SharedPointerSystem`). Drake's `ApplyDriverConfigs` is not used:
    it wires each IiwaDriver through LCM on the fixed channels IIWA_COMMAND
    / IIWA_STATUS (one bus per arm), where the simulated station takes the
    commands on its ports, and the cell over LCM names a channel per arm
    on one bus as drake-iiwa-driver allows (`shaping.sim_server`,
    `shaping.hardware`, whose command gate must be able to withhold a
    message, which Drake's periodic publisher cannot)."""
    st = scenario.station
    for side in SIDES:
        cp = _controller_plant(st.directives_file, st.gravity)
        SharedPointerSystem.AddToBuilder(builder, cp)  # the driver references it: it lives with the diagram
        d = scenario.model_drivers[ARM[side]]  # Drake's IiwaDriver config (the sim needs no LCM bus)
        cfg = IiwaDriver(control_mode=d.control_mode, ext_joint_filter_tau=d.ext_joint_filter_tau,
                         desired_kp_gains=DEFAULT_KP if d.desired_kp_gains is None else d.desired_kp_gains,
                         lcm_status_period=d.lcm_status_period)
        inst = plant.GetModelInstanceByName(ARM[side])
        driver = SimIiwaDriver.AddToBuilder(builder, plant, inst, cfg, cp)
        driver.set_name(f"{ARM[side]}_driver")
        builder.ExportInput(driver.GetInputPort("position"), f"{ARM[side]}.position")
        mux = builder.AddSystem(Multiplexer([7, 7]))
        builder.Connect(driver.GetOutputPort("position_commanded"), mux.get_input_port(0))
        builder.Connect(driver.GetOutputPort("velocity_commanded"), mux.get_input_port(1))
        builder.Connect(mux.get_output_port(), plant.get_desired_state_input_port(inst))
        for signal in ARM_SIGNALS:
            builder.ExportOutput(driver.GetOutputPort(signal), f"{ARM[side]}.{signal}")


def _AddSimCamera(builder: DiagramBuilder, scene_graph, scenario: Scenario) -> None:
    """The RealSense-D435-like camera (colour and aligned depth), with the
    scenario's depth noise (`shaping.sim.camera`). Drake's CameraConfig
    makes the cameras; `ApplyCameraConfig` does not add the sensor: it
    adds one only with an LCM publisher, which samples and renders at `fps`
    whether or not anything reads the frame (~60 ms a render here), where
    this camera renders when the controller measures."""
    scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    color_camera, depth_camera = camera_config(scenario).MakeCameras()
    cam = scenario.camera
    sensor = builder.AddSystem(RgbdSensor(scene_graph.world_frame_id(), camera_pose(cam), color_camera, depth_camera))
    sensor.set_name("rgbd_sensor")
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    builder.ExportOutput(sensor.color_image_output_port(), f"{cam.name}.rgb_image")
    depth_port = sensor.depth_image_32F_output_port()
    if cam.depth_noise_std_at_1m > 0 or cam.depth_dropout > 0:
        from shaping.sim.camera import DepthNoise, DepthNoiseParams

        noise = builder.AddSystem(DepthNoise(
            DepthNoiseParams(cam.depth_noise_std_at_1m, cam.depth_dropout, scenario.random_seed), cam.width, cam.height))
        noise.set_name("depth_noise")
        builder.Connect(depth_port, noise.get_input_port(0))
        depth_port = noise.get_output_port(0)
    builder.ExportOutput(depth_port, f"{cam.name}.depth_image")


def _AddGroundTruth(builder: DiagramBuilder, plant: MultibodyPlant, body_id, num_vertices: int):
    gt = builder.AddSystem(ObjectGroundTruth(plant.deformable_model().GetGeometryId(body_id), num_vertices))
    gt.set_name("object_ground_truth")
    builder.Connect(plant.get_deformable_body_configuration_output_port(), gt.get_input_port(0))
    builder.ExportOutput(gt.get_output_port(0), "object.sim_ground_truth_positions")
    return gt
