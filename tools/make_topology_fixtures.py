# SPDX-License-Identifier: GPL-3.0-or-later
"""Remesh fixture bodies into other topologies with Blender's own modifiers (issue #13).

Run with a venv that has bpy:
    .venv/blender-5.0.1/bin/python tools/make_topology_fixtures.py
Writes ``tests/data/remesh_<body>_<variant>.npz`` (see ``tests/data/README.md``):
``vertices`` (m, 3) float32 metres, ``polygons`` flat corner list int32 with
``polygon_sizes`` int32 (n-gons), ``body`` and ``modifiers`` strings.
The correspondence to the body's own hm08 mesh is not stored: tests recover it by
projecting each vertex on the original body's surface (exact up to the smoothing of
the Subdivision surface; Decimate keeps its vertices on or near the input surface).
Deterministic: the same bodies and Blender version give the same meshes.
"""

from __future__ import annotations

import importlib.util
import os
import pathlib
import sys
import tempfile

_tmp = tempfile.mkdtemp(prefix="cst-topofix-")
os.environ.setdefault("BLENDER_USER_RESOURCES", os.path.join(_tmp, "resources"))
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_tmp, "cache"))

import bpy  # noqa: E402
import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _load_body_data():
    spec = importlib.util.spec_from_file_location("_body_data", ROOT / "core" / "body_data.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["_body_data"] = mod
    spec.loader.exec_module(mod)
    return mod


bd = _load_body_data()

# name -> (body, modifier stack: list of (type, settings))
VARIANTS = {
    # Catmull-Clark level 1: 4x the quads, every original vertex kept (smoothed) -> ~53k vertices
    "fat_male_subdiv": ("fat_male", [("SUBSURF", dict(levels=1, render_levels=1))]),
    # subdivided then collapsed to ~1/3: triangles, a topology unrelated to hm08 (~18k vertices)
    "child_subdiv_decimate": ("child", [("SUBSURF", dict(levels=1, render_levels=1)),
                                        ("DECIMATE", dict(decimate_type="COLLAPSE", ratio=0.33))]),
    # decimate only, to about half the vertices (~6.7k, triangles and quads)
    "fat_female_decimate": ("fat_female", [("DECIMATE", dict(decimate_type="COLLAPSE", ratio=0.5))]),
    # a voxel remesh (7 mm: the fingers fused into a mitten, no hm08 vertex kept), decimated
    # to keep the file small
    "fat_female_voxel": ("fat_female", [("REMESH", dict(mode="VOXEL", voxel_size=0.007, adaptivity=0.0)),
                                        ("DECIMATE", dict(decimate_type="COLLAPSE", ratio=0.3))]),
}


def remesh(vertices, polygons, stack):
    """Apply a modifier stack to a mesh; returns (vertices (m, 3), corners, sizes)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    me = bpy.data.meshes.new("body")
    n, m = len(vertices), len(polygons)
    me.vertices.add(n)
    me.vertices.foreach_set("co", np.asarray(vertices, dtype=np.float32).ravel())
    me.loops.add(polygons.size)
    me.loops.foreach_set("vertex_index", polygons.astype(np.int32).ravel())
    me.polygons.add(m)
    me.polygons.foreach_set("loop_start", (np.arange(m) * polygons.shape[1]).astype(np.int32))
    me.update(calc_edges=True)
    ob = bpy.data.objects.new("body", me)
    bpy.context.scene.collection.objects.link(ob)
    for kind, settings in stack:
        mod = ob.modifiers.new(kind.lower(), kind)
        for k, v in settings.items():
            setattr(mod, k, v)
    dg = bpy.context.evaluated_depsgraph_get()
    ev = ob.evaluated_get(dg).to_mesh()
    co = np.empty(len(ev.vertices) * 3, dtype=np.float32)
    ev.vertices.foreach_get("co", co)
    corners = np.empty(len(ev.loops), dtype=np.int32)
    ev.loops.foreach_get("vertex_index", corners)
    sizes = np.empty(len(ev.polygons), dtype=np.int32)
    ev.polygons.foreach_get("loop_total", sizes)
    starts = np.empty(len(ev.polygons), dtype=np.int32)
    ev.polygons.foreach_get("loop_start", starts)
    order = np.argsort(starts, kind="stable")
    if not np.all(order == np.arange(len(order))):  # keep corners in polygon order
        corners = np.concatenate([corners[starts[i]:starts[i] + sizes[i]] for i in order])
        sizes = sizes[order]
    return co.reshape(-1, 3), corners, sizes


def main(names=None):
    topo = bd.load_topology()
    out_dir = ROOT / "tests" / "data"
    for name, (body_name, stack) in VARIANTS.items():
        if names and name not in names:
            continue
        body = bd.load_body(body_name)
        v, corners, sizes = remesh(body.rest, topo.polygons, stack)
        path = out_dir / f"remesh_{name}.npz"
        np.savez_compressed(path, vertices=v.astype(np.float32), polygons=corners.astype(np.int32),
                            polygon_sizes=sizes.astype(np.int32), body=np.array(body_name),
                            modifiers=np.array(repr(stack)))
        print(f"{path.name}: {len(v)} vertices, {len(sizes)} polygons "
              f"({np.bincount(sizes).nonzero()[0].tolist()}-gons), {path.stat().st_size / 1e6:.2f} MB")


if __name__ == "__main__":
    main(sys.argv[1:])     # names of variants, or none for all
