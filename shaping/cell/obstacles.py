"""The cell's fixed obstacles: the collision geometry of the directives
file that is not on an arm or a gripper (the table, and whatever else a
cell's directives weld to the world), as Drake's SceneGraph sees it. The
target plan refuses a target whose shape or gripper poses come within
`controller.obstacle_clearance` of one (`target_unreachable`, naming it)."""

from __future__ import annotations

import functools

import numpy as np
from pydrake.geometry import Role
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder

from shaping.cell.grasp import ARM, GRIPPER, load_arms
from shaping.cell.poses import SIDES

REACH = 0.5  # m: distances are computed to obstacles within this of a point (farther ones are clear)


class Obstacles:
    """Signed distances from points to the fixed obstacles (module doc)."""

    def __init__(self, directives_file: str):
        builder = DiagramBuilder()
        plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
        load_arms(plant, directives_file)
        plant.Finalize()
        self._diagram = builder.Build()
        self._context = self._diagram.CreateDefaultContext()
        self._query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(self._context))
        inspector = self._query.inspector()
        robot = {plant.GetModelInstanceByName(n) for s in SIDES for n in (ARM[s], GRIPPER[s])}
        self.names = {}
        for gid in inspector.GetAllGeometryIds(Role.kProximity):
            body = plant.GetBodyFromFrameId(inspector.GetFrameId(gid))
            if body is not None and body.model_instance() not in robot:
                self.names[gid] = inspector.GetName(gid)  # scoped: "table::top"

    def nearest(self, points: np.ndarray) -> tuple[float, str, int]:
        """(the least signed distance [m] from any of the points to an
        obstacle, its name, the point's index); (inf, "", -1) when none is
        within REACH."""
        best = (np.inf, "", -1)
        for i, p in enumerate(np.asarray(points, float).reshape(-1, 3)):
            d, name, _ = self.nearest_to(p)
            if d < best[0]:
                best = (d, name, i)
        return best

    def nearest_to(self, point: np.ndarray) -> tuple[float, str, np.ndarray]:
        """(the signed distance [m] from one point to its nearest obstacle,
        its name, the distance's gradient in the world: the unit direction
        away from it); (inf, "", 0) when none is within REACH."""
        best = (np.inf, "", np.zeros(3))
        for d in self._query.ComputeSignedDistanceToPoint(np.asarray(point, float), REACH):
            if d.id_G in self.names and d.distance < best[0]:
                best = (float(d.distance), self.names[d.id_G], np.asarray(d.grad_W, float).ravel())
        return best


@functools.lru_cache(maxsize=4)
def cell_obstacles(directives_file: str) -> Obstacles:
    """The obstacles of a directives file, made once (they do not move)."""
    return Obstacles(directives_file)
