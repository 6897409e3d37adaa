"""The simulated station: two position-controlled IIWA arms holding a
deformable object, seen by an RGB-D camera.

``MakeStation(scenario, meshcat)`` builds the whole cell as one Diagram
whose exported ports are those a real cell has, named
``{model_instance}.{signal}``:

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
    - object.sim_ground_truth_positions

``object.sim_ground_truth_positions`` (the plant's deformable vertices,
world frame, flattened xyz) exists in simulation only: it is for scoring
and pictures, and no controller may read it.

The world is not the model: the plant's object has its own mesh
(``plant_mesh``) and material (``plant_material``); the controller's FEM
model (``model_mesh``, ``estimator_material``) is built by later systems
from the same catalogue entry. Drake's deformable solve costs about n^2 in
the plant's vertex count, so the plant defaults to ~135 vertices.

The object is held by Drake fixed constraints on the plant-mesh vertices
inside each gripper's holding box, at the grasp configuration found by IK.
Both arms go through Drake's ``SimIiwaDriver`` in position mode, so the sim
takes the commands a real IIWA takes (and lags them as a real one does).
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
from pydrake.math import RollPitchYaw, RigidTransform, RotationMatrix
from pydrake.multibody.fem import DeformableBodyConfig
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import Multiplexer
from pydrake.systems.sensors import CameraConfig, CameraInfo, RgbdSensor

from shaping import objects
from shaping.config import MaterialConfig, MeshConfig, Scenario
from shaping.grasp import (
    ARM,
    GRIPPER,
    SIDES,
    Grasp,
    add_models_package,
    compute_grasp,
    forward_kinematics,
    load_arms,
    make_arms_plant,
    object_pose,
    resolve_url,
    solve_ik,
)
from shaping.mesh import ObjectMesh, boundary_triangles, tet_signed_volumes, write_obj, write_vtk

DEFAULT_KP = np.array([100.0] * 7)


def build_object_mesh(scenario: Scenario, mesh_cfg: MeshConfig) -> ObjectMesh:
    """The catalogue mesh of the scenario's object at the given resolution,
    in the object's own frame."""
    o = scenario.object
    return objects.make_object_mesh(
        o.kind,
        o.size(),
        target_nodes=mesh_cfg.target_nodes,
        element_size=mesh_cfg.element_size,
        visual_refinement=mesh_cfg.visual_refinement,
        mesh_file=o.mesh_file,
    )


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

    from shaping.mesh import barycentric_coordinates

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


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> RigidTransform:
    """Camera pose X_WC (Drake's camera frame: z forward, x right, y down)."""
    p, t, up = (np.asarray(v, float) for v in (position, target, up))
    z = t - p
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:  # looking straight up or down
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return RigidTransform(RotationMatrix(np.column_stack([x, y, z])), p)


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


class DeformableMeshcatVisualizer(LeafSystem):
    """Draws a deformed surface in Meshcat (Drake 1.51's MeshcatVisualizer
    skips deformable geometry). Input: node positions (3n, flattened xyz);
    `surface` maps them to triangles: either the boundary of the tets, or a
    visual mesh through a barycentric map.

    .. pydrake_system::

        name: DeformableMeshcatVisualizer
        input_ports:
        - node_positions
    """

    def __init__(self, meshcat: Meshcat, path: str, mesh: ObjectMesh | None, tris_of_nodes=None,
                 rgba=(0.9, 0.8, 0.2, 1.0), publish_period: float = 1 / 30, num_nodes: int | None = None,
                 wireframe: bool = False):
        super().__init__()
        self._meshcat = meshcat
        self._path = path
        self._mesh = mesh
        self._tris = tris_of_nodes
        self._rgba = Rgba(*rgba)
        self._wireframe = wireframe
        n = num_nodes if num_nodes is not None else mesh.num_nodes
        self.DeclareVectorInputPort("node_positions", 3 * n)
        self.DeclarePeriodicPublishEvent(publish_period, 0.0, self._publish)
        self.DeclareForcedPublishEvent(self._publish)

    def _publish(self, context):
        q = self.get_input_port(0).Eval(context).reshape(-1, 3)
        if self._tris is not None:
            verts, faces = q, self._tris
        else:
            verts, faces = self._mesh.visual_positions(q), self._mesh.visual_tris
        self._meshcat.SetTriangleMesh(self._path, verts.T, faces.T, self._rgba, wireframe=self._wireframe)


@dataclasses.dataclass
class Station:
    """The built station and what a user of it needs to know."""

    diagram: Diagram
    plant: MultibodyPlant
    scene_graph: object
    arms_plant: MultibodyPlant  # kinematics only: the controller's view
    plant_mesh: ObjectMesh  # the simulated object's mesh, world frame at rest
    model_mesh: ObjectMesh  # the controller's model mesh, world frame at rest (where the controller believes)
    model_material_points: np.ndarray  # (n, 3) where the model's nodes really are on the object at rest
    grasp: Grasp
    q_grasp: np.ndarray  # (14,) joint positions at the grasp
    X_WC: RigidTransform  # camera pose (a calibrated, known quantity)
    camera_info: CameraInfo
    object_body_id: object
    held_vertices: dict  # side -> indices of plant-mesh vertices under fixed constraint
    meshcat: Meshcat | None = None

    def __post_init__(self):
        from shaping.mesh import barycentric_coordinates

        # Model nodes embedded in the plant's rest mesh, for scoring the
        # controller's model against the plant's (different) mesh.
        self._truth_tet, self._truth_w = barycentric_coordinates(
            self.plant_mesh.nodes, self.plant_mesh.tets, self.model_material_points
        )

    def truth_at_model_nodes(self, ground_truth_positions: np.ndarray) -> np.ndarray:
        """Sim-only scoring: the plant's deformed object (the
        `object.sim_ground_truth_positions` vector) interpolated at the
        controller model's nodes, (n_model, 3), through the plant tets."""
        q = np.asarray(ground_truth_positions, float).reshape(-1, 3)
        if q.shape != self.plant_mesh.nodes.shape:
            raise ValueError(f"expected {self.plant_mesh.num_nodes} plant vertices, got {q.shape}")
        return np.einsum("sk,skj->sj", self._truth_w, q[self.plant_mesh.tets[self._truth_tet]])

    def GetInputPort(self, name):
        return self.diagram.GetInputPort(name)

    def GetOutputPort(self, name):
        return self.diagram.GetOutputPort(name)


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
    cfg.center_x = c.cx
    cfg.center_y = c.cy
    cfg.z_near, cfg.z_far = c.z_near, c.z_far
    cfg.clipping_near, cfg.clipping_far = min(0.05, c.z_near), c.z_far + 1.0
    cfg.renderer_name = "vtk"
    cfg.background = Rgba(*c.background)
    return cfg


def pixel_centred_intrinsics(info: CameraInfo) -> CameraInfo:
    """The intrinsics in the convention the controller uses (pixel (u, v)
    has its centre at (u, v), as OpenCV's): Drake's VTK renderer puts pixel
    u's centre at u + 0.5 from the principal point it is given (measured:
    back-projected planes land 0.65 mm off at 0.8 m, half a pixel, until
    shifted), so the sim camera's principal point is half a pixel less."""
    return CameraInfo(info.width(), info.height(), info.focal_x(), info.focal_y(),
                      info.center_x() - 0.5, info.center_y() - 0.5)


def MakeStation(scenario: Scenario, meshcat: Meshcat | None = None, mesh_dir: Path | None = None) -> Station:
    """Builds the simulated station diagram for a scenario (see module doc)."""
    st = scenario.station
    X_WO = object_pose(scenario.object.position, scenario.object.rpy_deg)
    # the simulated object encloses its visual surface, which its camera renders
    plant_mesh_O = enclose_visual_surface(build_object_mesh(scenario, scenario.plant_mesh))
    model_mesh_O = build_object_mesh(scenario, scenario.model_mesh)
    R, p = X_WO.rotation().matrix(), X_WO.translation()
    plant_mesh = plant_mesh_O.transformed(R, p)
    model_true = model_mesh_O.transformed(R, p)  # the model's nodes as material points of the real object
    # The controller's belief of where the object sits: off by model_offset
    # (rotation about the object's centre, then translation; world frame).
    off = scenario.model_offset
    R_off = RollPitchYaw(np.radians(off.rpy_deg)).ToRotationMatrix().matrix()
    c = p
    model_mesh = model_true.transformed(R_off, c - R_off @ c + np.asarray(off.translation, float))

    # Grasp: poses from the object's geometry, joint positions by IK.
    arms_plant = make_arms_plant(st.directives_file)
    grasp = compute_grasp(model_mesh_O, X_WO, scenario.grasp)
    q_grasp = solve_ik(arms_plant, grasp.X_WG, joint_margin=np.radians(st.ik_joint_margin_deg),
                       position_tolerance=1e-6, angle_tolerance=1e-5)

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=st.time_step, discrete_contact_approximation="sap"), builder
    )
    load_arms(plant, st.directives_file)
    if not st.gravity:
        plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, 0.0])

    # The deformable object, registered at rest in the world frame.
    mesh_dir = Path(mesh_dir or tempfile.mkdtemp(prefix="shaping_plant_mesh_"))
    vtk_path = mesh_dir / "object_plant.vtk"
    write_vtk(vtk_path, plant_mesh_O.nodes, plant_mesh_O.tets)
    rgba = scenario.object.color or objects.default_color(plant_mesh_O.kind)
    instance = GeometryInstance(X_WO, Mesh(str(vtk_path)), "object")
    instance.set_proximity_properties(ProximityProperties())
    illus = IllustrationProperties()
    illus.AddProperty("phong", "diffuse", Rgba(*rgba))
    instance.set_illustration_properties(illus)
    percep = PerceptionProperties()
    percep.AddProperty("phong", "diffuse", Rgba(*rgba))
    # The camera sees the object's fine visual surface (a foam's egg-crate
    # face), embedded in and driven by the coarse tet mesh that the plant
    # simulates; without it the coarse tet surface is rendered flat.
    obj_path = mesh_dir / "object_visual.obj"
    write_obj(obj_path, embedded_surface(plant_mesh_O), plant_mesh_O.visual_tris)
    percep.AddProperty("deformable", "embedded_mesh", str(obj_path))
    instance.set_perception_properties(percep)
    dm = plant.mutable_deformable_model()
    body_id = dm.RegisterDeformableBody(instance, deformable_config(scenario.plant_material), 1.0)

    # Fixed constraints: vertices inside each holding box follow the gripper.
    ctx = arms_plant.CreateDefaultContext()
    X_WG_actual = forward_kinematics(arms_plant, ctx, q_grasp)
    held = {}
    for side in SIDES:
        gripper_body = plant.GetBodyByName("gripper_body", plant.GetModelInstanceByName(GRIPPER[side]))
        X_WB = arms_plant.GetBodyByName(
            "gripper_body", arms_plant.GetModelInstanceByName(GRIPPER[side])
        ).EvalPoseInWorld(ctx)
        X_BG = X_WB.inverse() @ X_WG_actual[side]
        box = grasp.box[side]
        held[side] = np.flatnonzero(box.contains(X_WG_actual[side], plant_mesh.nodes))
        if len(held[side]) == 0:
            raise ValueError(f"the {side} holding box contains no vertex of the plant mesh; enlarge grasp.depth")
        dm.AddFixedConstraint(body_id, gripper_body, X_WB.inverse() @ X_WO, box.shape(), X_BG @ box.X_GB)
    if np.intersect1d(held["left"], held["right"]).size:
        raise ValueError("the two holding boxes overlap: the object is too short for this grasp.depth")

    # Joint servo stiffness: an IIWA's position controller is stiff (the
    # object's load barely deflects it). The IIWA driver's inverse dynamics
    # (below) scales its gains by the arm's mass matrix, which leaves the
    # light wrist joints soft under an object's torque, so the plant's own
    # PD actuators (integrated implicitly by SAP, hence stable at any gain)
    # supply the stiffness and the driver supplies gravity/Coriolis
    # feed-forward. Effort limits still clamp the total.
    from pydrake.multibody.tree import PdControllerGains

    kp_joint = np.asarray(st.joint_stiffness, float)
    for side in SIDES:
        inst = plant.GetModelInstanceByName(ARM[side])
        for j in range(7):
            plant.GetJointActuatorByName(f"iiwa_joint_{j + 1}", inst).set_controller_gains(
                PdControllerGains(p=kp_joint[j], d=st.joint_damping_ratio * kp_joint[j])
            )
    plant.Finalize()
    for i, side in enumerate(SIDES):
        plant.SetDefaultPositions(plant.GetModelInstanceByName(ARM[side]), q_grasp[7 * i : 7 * i + 7])

    # Drivers: Drake's simulated IIWA interface, position mode.
    kp = np.asarray(st.iiwa_kp_gains if st.iiwa_kp_gains is not None else DEFAULT_KP, float)
    controller_plants = []
    for side in SIDES:
        cp = _controller_plant(st.directives_file, st.gravity)
        controller_plants.append(cp)
        cfg = IiwaDriver(control_mode="position_only", desired_kp_gains=kp, lcm_status_period=st.time_step)
        driver = SimIiwaDriver.AddToBuilder(
            builder, plant, plant.GetModelInstanceByName(ARM[side]), cfg, cp
        )
        driver.set_name(f"{ARM[side]}_driver")
        builder.ExportInput(driver.GetInputPort("position"), f"{ARM[side]}.position")
        mux = builder.AddSystem(Multiplexer([7, 7]))
        builder.Connect(driver.GetOutputPort("position_commanded"), mux.get_input_port(0))
        builder.Connect(driver.GetOutputPort("velocity_commanded"), mux.get_input_port(1))
        builder.Connect(mux.get_output_port(), plant.get_desired_state_input_port(plant.GetModelInstanceByName(ARM[side])))
        for signal in ("position_commanded", "position_measured", "velocity_estimated",
                       "torque_measured", "torque_external"):
            builder.ExportOutput(driver.GetOutputPort(signal), f"{ARM[side]}.{signal}")

    # Camera (RealSense-D435-like, colour and aligned depth).
    scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    cam_cfg = camera_config(scenario)
    color_camera, depth_camera = cam_cfg.MakeCameras()
    X_WC = look_at(scenario.camera.position, scenario.camera.look_at)
    sensor = builder.AddSystem(
        RgbdSensor(scene_graph.world_frame_id(), X_WC, color_camera, depth_camera)
    )
    sensor.set_name("rgbd_sensor")
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    builder.ExportOutput(sensor.color_image_output_port(), f"{scenario.camera.name}.rgb_image")
    depth_port = sensor.depth_image_32F_output_port()
    cam = scenario.camera
    if cam.depth_noise_std_at_1m > 0 or cam.depth_dropout > 0:
        from shaping.perception import DepthNoise, DepthNoiseParams

        noise = builder.AddSystem(DepthNoise(
            DepthNoiseParams(cam.depth_noise_std_at_1m, cam.depth_dropout, scenario.random_seed), cam.width, cam.height))
        noise.set_name("depth_noise")
        builder.Connect(depth_port, noise.get_input_port(0))
        depth_port = noise.get_output_port(0)
    builder.ExportOutput(depth_port, f"{scenario.camera.name}.depth_image")

    # Sim-only ground truth of the object.
    gt = builder.AddSystem(ObjectGroundTruth(dm.GetGeometryId(body_id), plant_mesh.num_nodes))
    gt.set_name("object_ground_truth")
    builder.Connect(plant.get_deformable_body_configuration_output_port(), gt.get_input_port(0))
    builder.ExportOutput(gt.get_output_port(0), "object.sim_ground_truth_positions")

    if meshcat is not None:
        MeshcatVisualizer.AddToBuilder(
            builder, scene_graph, meshcat, MeshcatVisualizerParams(role=Role.kIllustration)
        )
        viz = builder.AddSystem(
            DeformableMeshcatVisualizer(
                meshcat, "/object/plant_ground_truth", None,
                tris_of_nodes=boundary_triangles(plant_mesh.tets), rgba=rgba,
                num_nodes=plant_mesh.num_nodes,
            )
        )
        viz.set_name("object_meshcat")
        builder.Connect(gt.get_output_port(0), viz.get_input_port(0))

    diagram = builder.Build()
    diagram.set_name("station")
    station = Station(
        diagram=diagram, plant=plant, scene_graph=scene_graph, arms_plant=arms_plant,
        plant_mesh=plant_mesh, model_mesh=model_mesh, model_material_points=model_true.nodes, grasp=grasp,
        q_grasp=q_grasp, X_WC=X_WC,
        camera_info=pixel_centred_intrinsics(color_camera.core().intrinsics()), object_body_id=body_id, held_vertices=held,
        meshcat=meshcat,
    )
    station._keepalive = controller_plants  # the drivers reference these plants
    return station
