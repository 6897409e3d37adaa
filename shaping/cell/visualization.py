"""Meshcat drawing of deformed meshes, shared by the simulated station (the
plant's object) and the controller (its estimate and target)."""

from __future__ import annotations

from pydrake.geometry import Meshcat, Rgba
from pydrake.systems.framework import LeafSystem

from shaping.cell.mesh import ObjectMesh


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
