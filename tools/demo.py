# SPDX-License-Identifier: GPL-3.0-or-later
"""The demo main job (``make demo``): build the demo scene from the shipped data and
retarget the average male's motion to the fat male and the child, and a motion-capture
clip (the shipped CMU walk) to the fat male.

Scene (``build_scene``: the add-on's ``operators/demo_characters.build_characters``
plus one contact pose), all from ``data/`` through ``core.body_data``:
  ``average_male``       the source mesh in its rest A-pose, deformed by the armature
                         ``average_male_rig`` (MakeHuman default rig, skin weights as
                         vertex groups) that plays the walk cycle as a keyed action
  ``average_male_hand_on_belly``  the same body posed with its hand on the belly, as a
                         plain mesh (only when that pose's data exists)
  ``fat_male``, ``child``  the targets in their rest A-pose
  ``child_remeshed``     the child remeshed (Subdivision + Decimate, 17,660 vertices, no
                         parts): a character of another topology (``tests/data``; skipped
                         when absent or with ``--no-remeshed``)
  ``average_male_cmu``   the source body on MPFB2's ``cmu_mb`` rig (``average_male_cmu_rig``,
                         left of the others) playing the shipped CMU motion-capture walk
                         (``data/mocap/cmu_12_01_walk.bvh``, Load Motion: 131 frames at
                         30 fps); its bake onto ``CMU_TARGET`` is a job and a sheet row
Every mesh carries the 17 parts as vertex groups. MakeHuman bones named like a part
(``head``, ``foot.L``, ``foot.R``) are renamed ``head_bone``, ``foot_bone.L``, ...: a
vertex group is either a part or a bone's skin weights, never both.

The main job: ``batch.py`` runs once per job (two processes at a time), the
average male's walk and hand-on-belly pose to each target, and the hand-on-belly pose
to the remeshed child with ``--fit`` (template fit, then its own mesh driven; its
numbers on its own mesh are printed and saved under ``other_topology``); the skeletal-copy baseline
(``body_data.skeletal_copy``) is measured with the same metrics; the results and the
copies go into ``out/demo.blend`` (one collection per job), a summary table is
printed and saved as ``out/demo_report.json``, and ``out/demo_contact_sheet.png``
shows source, skeletal copy and our result side by side (Workbench render).

Run: ``python tools/demo.py --output out/demo.blend`` with the ``bpy`` module
installed (``make demo``); ``--scene-only`` stops after building the scene.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import pathlib
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent

# Blender's user folders go to a temporary directory, never the home folder (before bpy).
if "bpy" not in sys.modules:
    import atexit
    import shutil as _shutil
    _user = tempfile.mkdtemp(prefix="cst-demo-user-")
    atexit.register(_shutil.rmtree, _user, True)
    os.environ.setdefault("BLENDER_USER_RESOURCES", os.path.join(_user, "resources"))
    os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_user, "cache"))

import bpy  # noqa: E402
import numpy as np  # noqa: E402


def _package():
    """This checkout as a package: the venv's ``contact_shape_transfer`` link (Makefile) if it
    points here, else loaded from this folder (another clone may own that name)."""
    init = ROOT / "__init__.py"
    try:
        import contact_shape_transfer as pkg
        if os.path.samefile(pkg.__file__, init):
            return pkg
    except ImportError:
        pass
    import importlib.util
    spec = importlib.util.spec_from_file_location("cst_checkout", init,
                                                  submodule_search_locations=[str(ROOT)])
    pkg = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = pkg
    spec.loader.exec_module(pkg)
    return pkg


PKG = _package()
from importlib import import_module  # noqa: E402

body_data = import_module(PKG.__name__ + ".core.body_data")
demo_characters = import_module(PKG.__name__ + ".operators.demo_characters")

SOURCE = "average_male"
CONTACT_POSE = "hand_on_belly"
SPACING = 1.0  # metres between characters along X
CMU_POSE = "cmu_walk"          # the CMU clip's job and sheet row (pose name in the jobs)
CMU_SOURCE = f"{SOURCE}_cmu"
CMU_TARGET = "fat_male"
DEEP = 0.002  # metres: penetration the contact sheet makes visible around the entry


def build_scene(frames: int | None = None, log=print):
    """Build the demo scene into the current (emptied) file; return a dict of what was made."""
    t0 = time.perf_counter()
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    topology = body_data.load_topology()
    source = body_data.load_body(SOURCE)
    # The same characters as the add-on's "Add Demo Characters" (without its settings).
    src, rig, targets, (start, end) = demo_characters.build_characters(
        bpy.context, frames=frames, collection=scene.collection)
    made = {"source": src.name, "rig": rig.name, "frames": (start, end),
            "targets": [obj.name for obj in targets]}

    if CONTACT_POSE in body_data.list_poses(SOURCE):
        posed = body_data.skin(topology, source, body_data.load_pose(SOURCE, CONTACT_POSE))
        obj = demo_characters.body_mesh(f"{SOURCE}_{CONTACT_POSE}", topology, posed, scene.collection)
        obj.location.y = SPACING  # behind the walker; world space is what the batch reads
        made["contact_pose"] = obj.name
    else:
        made["contact_pose"] = None
    made["remeshed"] = add_remeshed(scene, len(targets) + 1, log)
    made["cmu_source"], (a, b) = add_cmu_source(topology, source, (start, end))
    made["cmu_frames"] = (a, b if frames is None else min(b, a + frames - 1))   # --frames: the first N
    made["seconds"] = time.perf_counter() - t0
    log(f"demo: scene built in {made['seconds']:.1f} s: source '{src.name}' on rig '{rig.name}' "
        f"(walk, frames {start}-{end}), targets {', '.join(made['targets'])}"
        + (f", contact pose '{made['contact_pose']}'" if made["contact_pose"]
           else f"; no '{CONTACT_POSE}' data for {SOURCE} yet")
        + f"; '{made['cmu_source']}' plays the CMU walk (frames {made['cmu_frames'][0]}-{made['cmu_frames'][1]})")
    return made


#: A character of another topology (issue #13): the child through Subdivision + Decimate
#: (17,660 vertices, triangles and quads), driven through a template fit (batch --fit).
REMESHED = "child_subdiv_decimate"


def add_remeshed(scene, slot, log=print):
    """The remeshed character as its own mesh (no parts, no rig), next to the targets;
    its name, or None when its data is not here (the fixtures are not in the package)."""
    if REMESHED not in body_data.list_remeshed():
        log(f"demo: no '{REMESHED}' data: no character of another topology")
        return None
    ch = body_data.load_remeshed(REMESHED)
    sizes = np.array([len(p) for p in ch.polygons], dtype=np.int64)
    mesh = bpy.data.meshes.new(f"{ch.body}_remeshed")
    mesh.vertices.add(len(ch.vertices))
    mesh.vertices.foreach_set("co", ch.vertices.astype(np.float32).ravel())
    mesh.loops.add(int(sizes.sum()))
    mesh.loops.foreach_set("vertex_index", np.concatenate(ch.polygons).astype(np.int32))
    mesh.polygons.add(len(sizes))
    mesh.polygons.foreach_set("loop_start", np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32))
    mesh.polygons.foreach_set("use_smooth", np.ones(len(sizes), dtype=bool))
    mesh.update(calc_edges=True)
    obj = bpy.data.objects.new(mesh.name, mesh)
    obj.location.x = SPACING * slot
    scene.collection.objects.link(obj)
    return obj.name


def remeshed_jobs(made):
    """The contact pose onto the character of another topology (batch --fit)."""
    if not made.get("remeshed") or not made["contact_pose"]:
        return []
    start = made["frames"][0]
    return [(f"{CONTACT_POSE}_to_{made['remeshed']}", CONTACT_POSE, made["remeshed"],
             ["--source", made["source"], "--posed-source", made["contact_pose"], "--target", made["remeshed"],
              "--frame", str(start), "--fit"])]


def add_remeshed_results(jobs, solved, log=print):
    """The fitted character's results (its own mesh, a shape key per frame), one collection per
    job; one line each: the fit and what was measured on the character's own mesh."""
    mesh_io = import_module(PKG.__name__ + ".operators.mesh_io")
    for name, pose, target, _args in jobs:
        col = bpy.data.collections.new(name)
        bpy.context.scene.collection.children.link(col)
        mesh_io.write_result(bpy.data.objects[target], solved[name]["frames"], solved[name]["vertices"],
                             f"DEMO:{name}:ours", name=f"{target} {pose} (ours)", collection=col)
        ch = solved[name]["report"].get("character", {})
        fit = ch.get("fit", {})
        log(f"demo: {name}: {ch.get('vertices')} vertices of its own; fit: {fit.get('text')} "
            f"({fit.get('seconds', 0):.0f} s); on its own mesh: deepest "
            f"{ch.get('max_depth_nonadjacent_mm', float('nan')):.1f} mm inside a non-adjacent part, ground "
            f"{ch.get('ground_depth_mm', float('nan')):.1f} mm, volume error max "
            f"{ch.get('volume_error_max_percent', float('nan')):.2f} %")


def add_cmu_source(topology, source_body, walk_range):
    """The source body on the ``cmu_mb`` rig, to the left, with the CMU clip loaded (Load
    Motion, as the add-on does); the scene keeps the walk's frame range. Returns the
    mesh's name and the clip's (first, last) frame."""
    from importlib import import_module as _imp

    motion = _imp(PKG.__name__ + ".operators.motion")
    scene = bpy.context.scene
    rig_data = body_data.load_rig("cmu_mb")
    rig, names = demo_characters._rig(f"{CMU_SOURCE}_rig", topology, source_body, scene.collection,
                                      bpy.context, rig_data)
    obj = demo_characters.body_mesh(CMU_SOURCE, topology, source_body.rest, scene.collection)
    demo_characters._skin(obj, topology, names, rig_data.weights).object = rig
    obj.parent = rig
    rig.location.x = -1.5 * SPACING
    first, last = motion.load_motion(bpy.context, obj, demo_characters.CMU_CLIP,
                                     first_frame=walk_range[0])["frames"]
    scene.frame_start, scene.frame_end = walk_range   # Load Motion set the clip's range
    scene.frame_set(walk_range[0])
    return obj.name, (first, last)


def cmu_frames(body_name, offset):
    """The CMU clip on ``body_name``'s own cmu_mb rig as Load Motion puts it (the skeletal
    copy of the clip; for the source, what its bake reads), (f, n, 3) metres, moved by
    ``offset`` (the demo rig's location)."""
    from importlib import import_module as _imp

    mocap = _imp(PKG.__name__ + ".core.mocap")
    bone_maps = _imp(PKG.__name__ + ".core.bone_maps")
    clip = _imp(PKG.__name__ + ".operators.motion").read_clip(demo_characters.CMU_CLIP)
    body = body_data.load_body(body_name)
    data = body_data.load_rig("cmu_mb")
    rig = mocap.Rig(data.bone_names, data.bone_parents, data.heads[body.name], data.tails[body.name])
    render = bpy.context.scene.render
    m = mocap.retarget(clip, rig, bone_maps.map_bones(clip.joints, rig.names), render.fps / render.fps_base)
    soles = np.flatnonzero(body.rest[:, 2] < body.rest[:, 2].min() + 0.02)
    mocap.ground(rig, m, body.rest[soles], data.weights[soles].toarray())
    return mocap.pose_points(rig, m, body.rest, data.weights) + np.asarray(offset, dtype=np.float64)


def save(path: pathlib.Path):
    """Save atomically: a temporary file next to the target, renamed at the end."""
    path = pathlib.Path(path).resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp), check_existing=False, copy=True)
    os.replace(tmp, path)


# --- the main job ------------------------------------------------------------------------

def jobs_for(made):
    """(name, pose, batch arguments) of each retargeting job in the demo."""
    start, end = made["frames"]
    jobs = []
    for target in made["targets"]:  # the long jobs first: two run at a time
        jobs.append((f"walk_to_{target}", "walk", target,
                     ["--source", made["source"], "--target", target, "--frames", f"{start}:{end}"]))
    if made.get("cmu_source") and CMU_TARGET in made["targets"]:   # the CMU clip: one target
        a, b = made["cmu_frames"]
        jobs.insert(0, (f"{CMU_POSE}_to_{CMU_TARGET}", CMU_POSE, CMU_TARGET,
                        ["--source", made["cmu_source"], "--target", CMU_TARGET, "--frames", f"{a}:{b}"]))
    for target in made["targets"]:
        if made["contact_pose"]:
            jobs.append((f"{CONTACT_POSE}_to_{target}", CONTACT_POSE, target,
                         ["--source", made["source"], "--posed-source", made["contact_pose"],
                          "--target", target, "--frame", str(start)]))
    return jobs


def run_jobs(scene_path, jobs, work, parallel=2, log=print):
    """Run batch.py once per job (two at a time: the machine has 2 cores); return reports."""
    env = dict(os.environ)
    running, done = [], {}
    queue = list(jobs)
    t0 = time.perf_counter()
    shown = {}
    try:
        _poll(queue, running, done, shown, scene_path, work, env, parallel, t0, log)
    finally:
        for _name, proc, err in running:  # a failed job stops the others it started with
            proc.kill()
            proc.wait()
            err.close()
    return done


def _relay(name, work, shown, log):
    """Print the batch's new per-frame progress lines of one job."""
    lines = [ln for ln in (work / f"{name}.log").read_text().splitlines() if ln.startswith("batch: frame")]
    for ln in lines[shown.get(name, 0):]:
        log(f"demo: {name:<26} {ln[len('batch: '):]}")
    shown[name] = len(lines)


def _poll(queue, running, done, shown, scene_path, work, env, parallel, t0, log):
    while queue or running:
        for name, _proc, _err in running:
            _relay(name, work, shown, log)
        while queue and len(running) < parallel:
            name, _pose, _target, args = queue.pop(0)
            cmd = [sys.executable, str(ROOT / "batch.py"), str(scene_path), *args,
                   "--output", str(work / f"{name}.blend"), "--chunk", str(work / f"{name}.npz")]
            err = open(work / f"{name}.log", "w")
            running.append((name, subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env), err))
            log(f"demo: started {name}")
        time.sleep(0.5)
        for item in list(running):
            name, proc, err = item
            if proc.poll() is None:
                continue
            err.close()
            running.remove(item)
            _relay(name, work, shown, log)
            text = (work / f"{name}.log").read_text()
            if proc.returncode != 0:
                raise RuntimeError(f"batch job {name} failed: " + (text.strip().splitlines() or ["?"])[-1])
            last = [ln for ln in text.splitlines() if ln.startswith("batch: frame")]
            log(f"demo: finished {name} ({len(last)} frames, {time.perf_counter() - t0:.0f} s since start)")
            with np.load(work / f"{name}.npz") as z:
                done[name] = {"frames": z["frames"].tolist(), "vertices": z["vertices"].astype(np.float64),
                              "report": json.loads(str(z["report"]))}


def baseline_metrics(topology, pose, target, frames, results, log=print, posed=None, copy=None):
    """Skeletal copy vs ours on the same metrics, same contact pairs, same thresholds.
    posed, copy: (f, n, 3) source frames and skeletal copy when not a shipped pose (CMU)."""
    core = import_module(PKG.__name__ + ".core")
    metrics = import_module(PKG.__name__ + ".core.metrics")
    source = body_data.load_body(SOURCE)
    rest = body_data.load_body(target).rest
    t = time.perf_counter()
    if copy is None:
        copy = body_data.skeletal_copy(topology, SOURCE, target, pose)
    copy_seconds = (time.perf_counter() - t) / max(1, len(frames))
    copy = copy.reshape(-1, len(rest), 3)
    if posed is None:
        posed = body_data.skin(topology, source, body_data.load_pose(SOURCE, pose))
    posed = posed.reshape(-1, len(rest), 3)
    ev = metrics.Evaluator(rest, topology.polygons, topology.parts, topology.root)
    rows = {"skeletal copy": [], "ours": []}
    threshold = core.Settings().threshold(float(np.ptp(rest[:, 2])))
    for k, frame in enumerate(frames):
        index = min(k, len(copy) - 1)
        groups = core.detect_contacts(source.rest, posed[index], topology.polygons, topology.parts,
                                      topology.root)
        kept = [g for g in groups if g.keep and not g.is_ground]
        pairs = np.concatenate([g.pairs for g in kept]) if kept else np.zeros((0, 2), np.int64)
        for method, verts in (("skeletal copy", copy[index]), ("ours", results[k])):
            rows[method].append(ev(verts, contact_pairs=pairs, threshold=threshold))
    return rows, copy, copy_seconds


def summarise(name, rows, seconds):
    out = {}
    for method, ms in rows.items():
        def worst(key, fn=max):
            vals = [m[key] for m in ms if m.get(key) is not None]
            return fn(vals) if vals else None
        out[method] = {"seconds_per_frame": seconds[method],
                       "penetration_percent_max": worst("penetration_percent"),
                       "max_depth_nonadjacent_mm": worst("max_depth_nonadjacent_mm"),
                       "ground_depth_mm": worst("ground_depth_mm"),
                       "contacts_kept_percent_min": worst("contacts_kept_percent", min),
                       "volume_error_max_percent": worst("volume_error_max_percent"),
                       "frames": len(ms)}
    return out


def print_table(summary):
    def f(v, fmt):
        return "—".rjust(int(fmt.split(".")[0])) if v is None else format(v, fmt)
    head = f"{'job':<26} {'method':<14} {'s/frame':>8} {'pen %':>6} {'depth mm':>9} {'ground mm':>9} " \
           f"{'contacts %':>10} {'vol err %':>9} {'skate mm/f':>10}"
    print(head)
    print("-" * len(head))
    for job, methods in summary.items():
        for method, m in methods.items():
            print(f"{job:<26} {method:<14} {f(m['seconds_per_frame'], '8.3f')} "
                  f"{f(m['penetration_percent_max'], '6.2f')} {f(m['max_depth_nonadjacent_mm'], '9.1f')} "
                  f"{f(m['ground_depth_mm'], '9.1f')} {f(m['contacts_kept_percent_min'], '10.1f')} "
                  f"{f(m['volume_error_max_percent'], '9.2f')} "
                  f"{f(m.get('foot_skating_mm_per_frame'), '10.2f')}")
    print("pen %: vertices inside another part (worst frame); depth: deepest vertex inside a "
          "non-adjacent part; contacts: the source's pose contacts kept (worst frame; — = none); "
          "skate: horizontal motion of ground-contact vertices per frame")


def add_results(made, jobs, solved, copies, log=print):
    """The batch results and the skeletal copies as shape-keyed objects, one collection per job."""
    mesh_io = import_module(PKG.__name__ + ".operators.mesh_io")
    placed = {}
    for name, pose, target, _args in jobs:
        col = bpy.data.collections.new(name)
        bpy.context.scene.collection.children.link(col)
        target_obj = bpy.data.objects[target]
        frames = solved[name]["frames"]
        ours = mesh_io.write_result(target_obj, frames, solved[name]["vertices"], f"DEMO:{name}:ours",
                                    name=f"{target} {pose} (ours)", collection=col)
        copy = mesh_io.write_result(target_obj, frames, copies[name][:len(frames)], f"DEMO:{name}:copy",
                                    name=f"{target} {pose} (skeletal copy)", collection=col)
        placed[name] = (ours, copy)
    return placed


def penetrating(layout, vertices):
    """(n,) bool: vertices inside a non-adjacent part's closed surface (what the table's
    depth column measures, by ray parity against each closed part) and, around those
    deeper than ``DEEP`` (the project's 2 mm bound), the surface within 15 mm."""
    parts_mod = import_module(PKG.__name__ + ".core.parts")
    inside = import_module(PKG.__name__ + ".core.inside")
    metrics = import_module(PKG.__name__ + ".core.metrics")
    hit = np.zeros(len(vertices), dtype=bool)
    deep = np.zeros(len(vertices), dtype=bool)
    label = layout.label
    for p in range(layout.n_parts):
        sv, st = parts_mod.closed_surface(layout, vertices, p)
        lo, hi = sv.min(axis=0), sv.max(axis=0)
        cand = np.flatnonzero(np.all((vertices >= lo) & (vertices <= hi), axis=1) & (label != p)
                              & ~layout.adjacent[p, label])
        if not cand.size:
            continue
        tree = inside.build_tree(sv, st)
        cand = cand[inside.inside_vote_tree(tree, vertices[cand], float(np.linalg.norm(hi - lo)))]
        # deeper than the metrics' on-surface tolerance only, as the table counts them
        depth = np.array([tree.find_nearest(vertices[i].tolist())[3] for i in cand])
        hit[cand[depth > metrics.MIN_DEPTH]] = True
        deep[cand[depth > DEEP]] = True
    if deep.any():  # deeply sunk vertices are hidden: also mark the surface where they enter
        from scipy.spatial import cKDTree
        d, _ = cKDTree(vertices[deep]).query(vertices, distance_upper_bound=0.015)
        hit |= np.isfinite(d)
    return hit


def _paint(obj, base, mask):
    """A point colour attribute: ``base`` everywhere, red where ``mask``."""
    mesh = obj.data
    attr = mesh.color_attributes.get("cst_sheet") or mesh.color_attributes.new("cst_sheet", 'FLOAT_COLOR', 'POINT')
    colours = np.tile(np.asarray(base, dtype=np.float32), (len(mesh.vertices), 1))
    colours[mask] = (0.9, 0.05, 0.05, 1.0)
    attr.data.foreach_set("color", colours.ravel())
    mesh.color_attributes.active_color = attr


def contact_sheet(path, made, jobs, placed, rows_frames, log=print):
    """Render rows (frames) x columns (source, per target: skeletal copy, ours) with Workbench."""
    t0 = time.perf_counter()
    mesh_io = import_module(PKG.__name__ + ".operators.mesh_io")
    scene = bpy.context.scene
    scene.render.engine = 'BLENDER_WORKBENCH'
    scene.display.shading.light = 'STUDIO'
    scene.display.shading.color_type = 'VERTEX'
    topology = body_data.load_topology()
    layout = import_module(PKG.__name__ + ".core.parts").part_layout(topology.polygons, topology.parts,
                                                                    topology.root)
    red = 0
    scene.render.resolution_x, scene.render.resolution_y = 1500, 520
    scene.render.film_transparent = False
    world = scene.world or bpy.data.worlds.new("demo")
    scene.world = world
    world.color = (1.0, 1.0, 1.0)
    cam = bpy.data.objects.new("contact sheet camera", bpy.data.cameras.new("contact sheet camera"))
    scene.collection.objects.link(cam)
    cam.data.type = 'ORTHO'
    scene.camera = cam
    colours = {"source": (0.6, 0.6, 0.6, 1), "copy": (0.85, 0.45, 0.25, 1), "ours": (0.3, 0.55, 0.85, 1)}
    everything = [o for o in scene.objects if o.type in ('MESH', 'FONT')]
    rows = []
    for row_name, pose, frame in rows_frames:
        row_jobs = [j for j in jobs if j[1] == pose]
        source = bpy.data.objects[{"walk": made["source"], CMU_POSE: made.get("cmu_source")}.get(
            pose, made["contact_pose"])]
        cells = [(source, "source", "average male (source)" if pose != CMU_POSE else "average male, CMU clip")]
        for name, _pose, target, _a in row_jobs:
            ours, copy = placed[name]
            cells += [(copy, "copy", f"{target}: skeletal copy"), (ours, "ours", f"{target}: ours")]
        scene.frame_set(frame)
        saved = {o: (o.hide_render, o.location.copy()) for o in everything}
        labels = []
        for o in everything:
            o.hide_render = True
        # Side by side along X, spaced by each body's width; the source's rig moves it.
        x = 0.0
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        for obj, kind, label in cells:
            obj.hide_render = False
            mover = obj.parent if obj.parent is not None else obj
            co = mesh_io.posed_vertices(obj, scene=scene)
            mask = penetrating(layout, co)
            red += int(mask.sum())
            _paint(obj, colours[kind], mask)
            width = np.ptp(co[:, 0])
            shift = x - co[:, 0].min()
            mover.location.x += shift
            co[:, 0] += shift
            lo, hi = np.minimum(lo, co.min(0)), np.maximum(hi, co.max(0))
            text = bpy.data.curves.new(f"label {label}", 'FONT')
            text.body = label
            text.size = 0.07
            text.align_x = 'CENTER'
            t_obj = bpy.data.objects.new(f"label {label}", text)
            scene.collection.objects.link(t_obj)
            t_obj.location = (x + width / 2, float(co[:, 1].min()) - 0.3, -0.12)
            t_obj.rotation_euler = (1.5708, 0, 0)
            t_obj.color = (0.1, 0.1, 0.1, 1)
            labels.append(t_obj)
            x += width + 0.25
        bpy.context.view_layer.update()
        centre = (lo + hi) / 2
        cam.location = (centre[0], lo[1] - 5.0, centre[2] - 0.05)
        cam.rotation_euler = (1.5708, 0, 0)
        cam.data.ortho_scale = max(hi[0] - lo[0] + 0.4, (hi[2] - lo[2] + 0.35) * 1500 / 520)
        title = bpy.data.curves.new("row title", 'FONT')
        title.body = row_name
        title.size = 0.09
        title_obj = bpy.data.objects.new("row title", title)
        scene.collection.objects.link(title_obj)
        half_w = cam.data.ortho_scale / 2
        title_obj.location = (centre[0] - half_w + 0.05, lo[1] - 0.3, centre[2] + half_w * 520 / 1500 - 0.12)
        title_obj.rotation_euler = (1.5708, 0, 0)
        title_obj.color = (0.1, 0.1, 0.1, 1)
        labels.append(title_obj)
        png = pathlib.Path(path).with_name(f".row{len(rows)}.png")
        scene.render.filepath = str(png)
        bpy.ops.render.render(write_still=True)
        img = bpy.data.images.load(str(png))
        px = np.empty(img.size[0] * img.size[1] * 4, dtype=np.float32)
        img.pixels.foreach_get(px)
        rows.append(px.reshape(img.size[1], img.size[0], 4))
        bpy.data.images.remove(img)
        png.unlink()
        for t_obj in labels:
            bpy.data.objects.remove(t_obj)
        for o, (hidden, loc) in saved.items():
            o.hide_render = hidden
            o.location = loc
    sheet = np.concatenate(rows[::-1], axis=0)  # Blender images are stored bottom row first
    img = bpy.data.images.new("contact sheet", sheet.shape[1], sheet.shape[0], alpha=True)
    img.pixels.foreach_set(sheet.ravel())
    img.filepath_raw = str(pathlib.Path(path).resolve())
    img.file_format = 'PNG'
    img.save()
    bpy.data.images.remove(img)
    bpy.data.objects.remove(cam)
    for o in everything:  # the sheet's colours are not part of the scene
        if o.type == 'MESH' and o.data.color_attributes.get("cst_sheet") is not None:
            o.data.color_attributes.remove(o.data.color_attributes["cst_sheet"])
    log(f"demo: contact sheet {path} ({len(rows)} rows, rendered with Workbench in "
        f"{time.perf_counter() - t0:.1f} s; red: {red} vertices inside a non-adjacent part, or near one > 2 mm deep)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Build the demo scene and run the demo main job.")
    ap.add_argument("--output", type=pathlib.Path, default=ROOT / "out" / "demo.blend")
    ap.add_argument("--scene-only", action="store_true", help="only build and save the scene")
    ap.add_argument("--frames", type=int, default=None,
                    help="use only the first N frames of the walk and of the CMU clip")
    ap.add_argument("--no-sheet", action="store_true", help="skip the PNG contact sheet")
    ap.add_argument("--no-remeshed", action="store_true",
                    help="skip the character of another topology (its template fit takes about a minute)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    made = build_scene(frames=args.frames)
    output = args.output.resolve()
    if args.scene_only:
        save(output)
        print(f"demo: saved the scene only to {output}")
        return 0
    out_dir = output.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    work = pathlib.Path(tempfile.mkdtemp(prefix="cst-demo-jobs-"))
    try:
        return _main_job(args, made, output, out_dir, work, t0)
    except RuntimeError as exc:
        print(f"demo: error: {exc}", file=sys.stderr)
        return 1
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _main_job(args, made, output, out_dir, work, t0):
    scene_path = work / "scene.blend"
    save(scene_path)
    jobs = jobs_for(made)
    extra = remeshed_jobs(made) if not args.no_remeshed else []
    print(f"demo: {len(jobs) + len(extra)} batch jobs: " + ", ".join(j[0] for j in jobs + extra))
    solved = run_jobs(scene_path, extra + jobs, work)
    topology = body_data.load_topology()
    summary, copies, reports = {}, {}, {}
    for name, pose, target, _args in jobs:
        frames = solved[name]["frames"]
        given = {}
        if pose == CMU_POSE:   # the clip on the source's and the target's own cmu_mb rigs
            offset = bpy.data.objects[made["cmu_source"]].parent.location
            given = {"posed": cmu_frames(SOURCE, offset), "copy": cmu_frames(target, offset)}
        rows, copy, copy_seconds = baseline_metrics(topology, pose, target, frames, solved[name]["vertices"],
                                                    **given)
        copies[name] = copy
        report = solved[name]["report"]
        reports[name] = report
        summary[name] = summarise(name, rows, {"skeletal copy": copy_seconds,
                                               "ours": report["summary"]["seconds_per_frame_mean"]})
        if len(frames) > 2:  # foot skating over the motion (mm per frame), same definition
            metrics = import_module(PKG.__name__ + ".core.metrics")
            for method, verts in (("skeletal copy", copy[:len(frames)]), ("ours", solved[name]["vertices"])):
                summary[name][method]["foot_skating_mm_per_frame"] = \
                    metrics.sequence_metrics(verts)["foot_skating_mm_per_frame"]
    # Back in the scene: add the results, render the sheet, save.
    bpy.ops.wm.open_mainfile(filepath=str(scene_path), load_ui=False)
    placed = add_results(made, jobs, solved, copies)
    add_remeshed_results(extra, solved)
    start, end = made["frames"]
    rows_frames = [(f"walk, frame {f}", "walk", f)
                   for f in sorted({start, start + (end - start) // 3, start + 2 * (end - start) // 3})]
    if made["contact_pose"]:
        rows_frames.append((CONTACT_POSE.replace("_", " "), CONTACT_POSE, start))
    if any(j[1] == CMU_POSE for j in jobs):   # the CMU clip mid-stride
        a, b = made["cmu_frames"]
        rows_frames.append((f"CMU walk (motion capture), frame {(a + b) // 2}", CMU_POSE, (a + b) // 2))
    sheet = out_dir / (output.stem + "_contact_sheet.png")
    if not args.no_sheet:
        contact_sheet(sheet, made, jobs, placed, rows_frames)
    bpy.context.scene.frame_set(start)
    save(output)
    (out_dir / (output.stem + "_report.json")).write_text(json.dumps(
        {"summary": summary, "jobs": reports,
         "other_topology": {name: solved[name]["report"] for name, *_rest in extra}}, indent=1, default=str))
    print()
    print_table(summary)
    print()
    print(f"demo: saved {output} ({len(jobs)} results + skeletal copies, one collection per job), "
          f"{output.stem}_report.json" + ("" if args.no_sheet else f", {sheet.name}")
          + f" in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
