# SPDX-License-Identifier: GPL-3.0-or-later
"""Blender's Surface Deform modifier as a retargeting peer (needs bpy).

What a Blender user would try today: bind the target mesh to the source's
rest mesh with a Surface Deform modifier, then deform the source into its pose
and read the target's evaluated mesh. The modifier copies the driver's local
surface motion; it knows nothing of volume, contacts or the ground.
"""

from __future__ import annotations

import bpy
import numpy as np


class SurfaceDeformRefused(RuntimeError):
    """Blender refused to bind (its message is kept verbatim)."""


def _mesh_object(name: str, vertices: np.ndarray, polygons) -> bpy.types.Object:
    polygons = [list(map(int, p)) for p in polygons]
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", np.asarray(vertices, dtype=np.float32).ravel())
    sizes = np.array([len(p) for p in polygons], dtype=np.int32)
    mesh.loops.add(int(sizes.sum()))
    mesh.loops.foreach_set("vertex_index", np.concatenate(polygons).astype(np.int32))
    mesh.polygons.add(len(polygons))
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32)
    mesh.polygons.foreach_set("loop_start", starts)
    mesh.update(calc_edges=True)
    ob = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(ob)
    return ob


class SurfaceDeform:
    """A Surface Deform rig in the current scene: target bound to the source's rest.

    ``source_rest``, ``target_rest``: (n, 3) metres; ``polygons``: the shared
    polygon list (any sizes). The objects are created in the current scene and
    removed by ``close()``. Raises ``SurfaceDeformRefused`` when Blender
    refuses to bind (it does for edges with > 2 faces, concave faces, ...).
    """

    def __init__(self, source_rest, target_rest, polygons, falloff: float = 4.0):
        self.n_vertices = len(target_rest)
        self.source = _mesh_object("csx_sd_source", source_rest, polygons)
        self.target = _mesh_object("csx_sd_target", target_rest, polygons)
        self._rest = np.asarray(source_rest, dtype=np.float32).ravel()
        mod = self.target.modifiers.new("SurfaceDeform", 'SURFACE_DEFORM')
        mod.target = self.source
        mod.falloff = falloff
        self.modifier = mod
        view_layer = bpy.context.view_layer
        view_layer.objects.active = self.target
        with bpy.context.temp_override(object=self.target, active_object=self.target,
                                       selected_objects=[self.target]):
            bpy.ops.object.surfacedeform_bind(modifier=mod.name)
        # The bind itself happens on the next evaluation; errors show up there.
        bpy.context.evaluated_depsgraph_get().update()
        if not mod.is_bound:
            # Blender gives the reason (e.g. "edges with more than two polygons")
            # only in its log and the modifier panel.
            self.close()
            raise SurfaceDeformRefused(
                f"Surface Deform did not bind {self.n_vertices} target vertices to the source")

    def transfer(self, source_posed: np.ndarray) -> np.ndarray:
        """Deform the source into ``source_posed`` (n, 3) and return the target (n, 3) metres."""
        mesh = self.source.data
        mesh.vertices.foreach_set("co", np.asarray(source_posed, dtype=np.float32).ravel())
        mesh.update()
        depsgraph = bpy.context.evaluated_depsgraph_get()
        depsgraph.update()
        evaluated = self.target.evaluated_get(depsgraph)
        emesh = evaluated.to_mesh()
        try:
            out = np.empty(len(emesh.vertices) * 3, dtype=np.float32)
            emesh.vertices.foreach_get("co", out)
        finally:
            evaluated.to_mesh_clear()
        return out.reshape(-1, 3).astype(np.float64)

    def close(self) -> None:
        """Remove the two objects and their meshes."""
        for ob in (getattr(self, "target", None), getattr(self, "source", None)):
            if ob is None:
                continue
            mesh = ob.data
            bpy.data.objects.remove(ob, do_unlink=True)
            bpy.data.meshes.remove(mesh)
        self.target = self.source = None
