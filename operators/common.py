# SPDX-License-Identifier: GPL-3.0-or-later
"""What the operators share: gathering and checking the inputs, polls that say why,
and turning domain errors into reports (never a traceback for bad input)."""

from __future__ import annotations

import functools
import traceback
from dataclasses import dataclass

import numpy as np

from . import mesh_io
from .mesh_io import _article, plural  # noqa: F401 (plural: shared by the operators and panels)

ROLES = ("Source", "Posed Source", "Target")


def settings_of(context):
    return getattr(context.scene, "shape_transfer", None)


def picked(settings):
    return {"Source": settings.source, "Posed Source": settings.posed_source, "Target": settings.target}


def target_has_other_topology(settings) -> bool:
    """Cheap (for drawing): the Target is a mesh with another vertex count than the Source's
    (a character of another topology, driven through a template fit, docs/topology.md).
    Equal counts with other faces are found by ``topology_problems`` (it reads the faces)."""
    source, target = settings.source, settings.target
    return (source is not None and target is not None and source.type == 'MESH' and target.type == 'MESH'
            and len(source.data.vertices) != len(target.data.vertices))


def fit_object_of(settings, scene=None):
    """The add-on's stored template fit of the Target (``fit_store``), or None. Cheap."""
    import bpy

    from .fit_store import find_fit_object

    return find_fit_object(scene or bpy.context.scene, settings.target)


def input_problems(settings, for_fit=False):
    """Human-readable problems with the picked objects (empty when usable), cheap enough to draw.

    A Target of another vertex count is usable once it has a template fit (or, with
    ``for_fit``, to make one): otherwise the problem says to press Fit Template."""
    objects = picked(settings)
    problems = [f"{role} is not set" for role, obj in objects.items() if obj is None]
    present = {role: obj for role, obj in objects.items() if obj is not None}
    for role, obj in present.items():
        if obj.type != 'MESH':
            problems.append(f"{role} '{obj.name}' is {_article(obj.type.lower())}, not a mesh")
    meshes = {role: obj for role, obj in present.items() if obj.type == 'MESH'}
    counts = {role: len(obj.data.vertices) for role, obj in meshes.items()}
    sources = {counts[r] for r in ("Source", "Posed Source") if r in counts}
    other_target = "Target" in counts and "Source" in counts and counts["Target"] != counts["Source"]
    if other_target and not for_fit and len(sources) == 1:
        from .source_topology import count_problems

        own = count_problems(settings, counts)   # None: the Source has no template fit
        if own is not None:
            problems += own
            other_target = False
    if len(sources) > 1 or (other_target and not for_fit and fit_object_of(settings) is None):
        listing = ", ".join(f"{role} '{meshes[role].name}' has {n}" for role, n in counts.items())
        tail = ("" if len(sources) > 1 else
                ": the Target has another topology, press Fit Template to drive it through a fitted template"
                " (a Source of another topology: Fit Template › Source)")
        problems.append(f"vertex counts differ: {listing}{tail}")
    for role, obj in meshes.items():
        if mesh_io.has_negative_scale(obj):
            problems.append(f"{role} '{obj.name}' has a negative scale: apply it (Ctrl+A › Scale) first")
    return problems


def chosen_parts(settings):
    return [item.name for item in settings.parts if item.use]


@dataclass
class Inputs:
    """Everything a transfer reads, checked. Arrays are world space, metres."""

    source: object
    posed_source: object
    target: object
    source_rest: np.ndarray
    target_rest: np.ndarray
    polygons: object
    parts: dict
    root: str
    #: a Target of another topology: its stored template fit (``fit_store.StoredFit``; then
    #: ``target_rest`` is the fitted template in world space) and its own mesh
    fit: object = None
    character_rest: np.ndarray = None
    character_polygons: object = None
    target_axes: np.ndarray = None   # the Target object's world rotation: its axes are candidate ups
    #: a Source of another topology: its stored template fit (``source_topology.StoredSourceFit``;
    #: then ``source_rest``, ``polygons`` and ``parts`` are the fitted template's)
    source_fit: object = None

    @property
    def vertex_count(self):
        return len(self.source_rest)

    def drive_posed(self, vertices):
        """The solver's posed source for the Posed Source's evaluated vertices (world): the
        vertices themselves, or with a Source fit the template they drive."""
        return vertices if self.source_fit is None else self.source_fit.drive(vertices)


def compare_topology(source, role, obj, source_polygons=None):
    """Compare ``obj``'s faces with the Source's as meshes (``core.face_sets``): the same
    faces in another order, or with loops starting at another corner, are the same
    mesh; a flipped or missing face is not. Returns the FaceComparison (its message
    names both objects and the first differing face)."""
    from ..core.face_sets import compare_polygons

    polygons = mesh_io.polygons(source) if source_polygons is None else source_polygons
    return compare_polygons(polygons, mesh_io.polygons(obj), f"Source '{source.name}'", f"{role} '{obj.name}'")


def topology_problems(settings, source_polygons=None, targets=True):
    """Problems with the picked meshes' faces (empty when Posed Source and Target have the
    Source's faces); reads every polygon, so for operators, not for drawing. A Target of
    another vertex count is not compared (it is driven through a template fit);
    ``targets=False`` compares the Posed Source only."""
    problems = []
    source = settings.source
    for role, obj in (("Posed Source", settings.posed_source), ("Target", settings.target)):
        if obj is None or obj == source or obj.type != 'MESH' or (role == "Target" and not targets):
            continue
        if len(obj.data.vertices) != len(source.data.vertices):
            continue
        result = compare_topology(source, role, obj, source_polygons)
        if not result.same:
            problems.append(
                f"{role} '{obj.name}' and Source '{source.name}' have the same {len(source.data.vertices)} "
                f"vertices but different faces ({result.message}): they must share one topology")
    return problems


def source_parts(settings, source):
    """(parts, root) from the chosen vertex groups of the Source, checked."""
    names = chosen_parts(settings)
    root = settings.root_part
    if not names:
        raise mesh_io.MeshInputError(
            f"no parts chosen: pick the vertex groups of Source '{source.name}' that are body parts "
            "(Segmentation › Detect Parts or Segment from Armature Weights)")
    parts = mesh_io.parts_from_vertex_groups(source, names)
    report = mesh_io.partition_report(len(source.data.vertices), parts)
    if not report.ok:
        raise mesh_io.MeshInputError(
            f"segmentation of Source '{source.name}': " + "; ".join(report.problems())
            + " (Segmentation › Select Offending Vertices)")
    if root not in parts:
        raise mesh_io.MeshInputError(
            f"the root part {root!r} is not one of the {len(parts)} chosen parts" if root
            else "no root part chosen (usually 'hips')")
    return parts, root


def part_labels(parts):
    """(part names in order, (n,) int64 label per vertex) of a checked segmentation."""
    names = list(parts)
    n = sum(len(v) for v in parts.values())
    labels = np.full(n, -1, dtype=np.int64)
    for k, name in enumerate(names):
        labels[np.asarray(parts[name], dtype=np.int64)] = k
    return names, labels


def gather_inputs(settings, need_parts=True, for_fit=False) -> Inputs:
    """Read and check the picked objects and the segmentation.

    A Target of another vertex count needs its stored template fit, current for this
    Target's mesh and this Source and parts (``fit_store``): then ``Inputs.fit`` holds it
    and ``target_rest`` is the fitted template. ``for_fit``: the Target is read as it is
    (to make the fit). Raises ``mesh_io.MeshInputError`` naming the objects and counts.
    Reads only.
    """
    if not for_fit:
        from . import source_topology

        if source_topology.applies(settings):   # a Source of another topology, through its fit
            return source_topology.gather(settings)
    problems = input_problems(settings, for_fit=for_fit)
    if problems:
        raise mesh_io.MeshInputError("; ".join(problems))
    source, posed, target = settings.source, settings.posed_source, settings.target
    polygons = mesh_io.polygons(source)
    problems = topology_problems(settings, polygons, targets=not for_fit)
    if problems:
        raise mesh_io.MeshInputError("; ".join(problems))
    parts, root = {}, settings.root_part
    other = len(target.data.vertices) != len(source.data.vertices)
    if need_parts or (other and not for_fit):
        parts, root = source_parts(settings, source)
    inputs = Inputs(source=source, posed_source=posed, target=target,
                    source_rest=mesh_io.rest_vertices(source), target_rest=None,
                    polygons=polygons, parts=parts, root=root, target_axes=mesh_io.object_rotation(target))
    if for_fit or other:
        inputs.character_rest = mesh_io.rest_vertices(target)
        inputs.character_polygons = mesh_io.polygons(target)
    if other and not for_fit:
        from . import fit_store

        obj = fit_object_of(settings)
        names, labels = part_labels(parts)
        reason = fit_store.stale_reason(obj, target, fit_store.template_fingerprint(source, labels, names), source)
        if reason is not None:
            raise mesh_io.MeshInputError(f"Target '{target.name}': {reason}: press Fit Template again")
        inputs.fit = fit_store.load_fit(obj, polygons)
        # a pre-posed fit is solved in the template's pose (the binding drives the character)
        inputs.target_rest = mesh_io.check_coordinates(target, inputs.fit.solve_world(target),
                                                       "its template fit")
    else:
        inputs.target_rest = inputs.character_rest if for_fit else mesh_io.rest_vertices(target)
    return inputs


def _rig_joints(role, obj, rest, layout, fitted):
    """(core.pivots.RigPivots, the armature's name) of ``obj``'s armature, or (None, why not)."""
    from ..core.pivots import rig_pivots

    rig = mesh_io.armature_of(obj)
    who = f"{role} '{obj.name}'"
    if rig is None or rig.type != 'ARMATURE':
        return None, f"{who} has no armature"
    if fitted or len(obj.data.vertices) != len(rest):
        return None, f"{who} is solved through its template fit (its armature '{rig.name}' is not used)"
    names, parents, heads = mesh_io.rig_rest(rig)
    weights = mesh_io.bone_weights(obj, names)
    if not weights.any():
        return None, (f"armature '{rig.name}' weights none of {who}'s vertices (no vertex group named after "
                      f"its {plural(len(names), 'bone')})")
    found = rig_pivots(layout, rest, heads, parents, weights, names)
    if not found.count:
        shown = "; ".join(found.refused[:2]) + (f"; {len(found.refused) - 2} more" if len(found.refused) > 2 else "")
        return None, (f"none of the joints of {who}'s armature '{rig.name}' lies near its parts' seams ({shown}; "
                      "is the armature where the mesh is?)")
    return found, rig.name


def rig_pivots(inputs, layout, use=True):
    """(source {part: (3,)}, target {part: (3,)}, report line), world metres: the joints of the
    Source's and the Target's armatures as the limbs' pivots (``core.pivots``; docs/solver.md
    "The rigs' joints as the limbs' pivots"). (None, None, why) when ``use`` is off (the rigs'
    joints setting, batch --no-rigs), either has no armature or none that weights its mesh,
    or either is solved through a template fit. Reads only."""
    if not use:
        return None, None, "limbs turn about their parts' seams (the rigs' joints are turned off)"
    found, rigs = [], []
    for role, obj, rest, fitted in (("Source", inputs.source, inputs.source_rest, inputs.source_fit is not None),
                                    ("Target", inputs.target, inputs.target_rest, inputs.fit is not None)):
        joints, said = _rig_joints(role, obj, rest, layout, fitted)
        if joints is None:
            return None, None, f"{said}: limbs turn about their parts' seams"
        found.append(joints)
        rigs.append(said)
    both = np.isfinite(found[0].points[:, 0]) & np.isfinite(found[1].points[:, 0])
    if not both.any():
        return None, None, "no part has a joint in both armatures: limbs turn about their parts' seams"
    names = [n for n, ok in zip(layout.names, both) if ok]
    without = [n for n, ok, parent in zip(layout.names, both, layout.parent) if not ok and parent >= 0]
    line = (f"limbs turn about {len(names)} joints of armatures '{rigs[0]}' (Source '{inputs.source.name}') "
            f"and '{rigs[1]}' (Target '{inputs.target.name}')")
    if without:
        why = [r for f in found for r in f.refused if r.split(":", 1)[0] in without][:2]
        line += (f"; {', '.join(without)} about {'its seam' if len(without) == 1 else 'their seams'}"
                 + (f" ({'; '.join(why)})" if why else ""))
    return ({n: found[0].points[layout.names.index(n)] for n in names},
            {n: found[1].points[layout.names.index(n)] for n in names}, line)


def check_source_placement(inputs):
    """A Source-side object (the Source, the Posed Source, their rigs) turned off Z by its
    own static transform is refused (``mesh_io.check_standing_objects``)."""
    mesh_io.check_standing_objects([
        ("Source", inputs.source), ("Source rig", mesh_io.armature_of(inputs.source)),
        ("Posed Source", inputs.posed_source), ("Posed Source rig", mesh_io.armature_of(inputs.posed_source))])


def _report_error(operator, error):
    if isinstance(error, ValueError):
        operator.report({'ERROR'}, str(error))
    else:  # unexpected: the user gets a report, the console the trace
        traceback.print_exc()
        operator.report({'ERROR'}, f"{operator.bl_label} failed unexpectedly: {type(error).__name__}: {error}")
    return {'CANCELLED'}


def reports_errors(method):
    """Turn bad input (ValueError: MeshInputError, core's TransferError) into an ERROR report
    and CANCELLED; an unexpected exception into a report with its type plus a console traceback.
    The wrapped method must not have changed anything before it raises.
    Blender checks the argument count of execute/invoke, so the wrappers spell them out."""
    if method.__code__.co_argcount == 3:
        @functools.wraps(method)
        def invoke(self, context, event):
            try:
                return method(self, context, event)
            except Exception as error:  # noqa: BLE001
                return _report_error(self, error)
        return invoke

    @functools.wraps(method)
    def execute(self, context):
        try:
            return method(self, context)
        except Exception as error:  # noqa: BLE001
            return _report_error(self, error)
    return execute


def select_vertices_in_edit_mode(context, obj, indices):
    """Make ``obj`` the only selected, active object and show exactly ``indices`` selected
    in Edit Mode (vertex select mode). Uses bmesh: writing selection arrays with
    foreach_set crashes Blender 5.0 when the selection attribute does not exist yet."""
    import bmesh
    import bpy

    if context.mode != 'OBJECT':
        bpy.ops.object.mode_set(mode='OBJECT')
    for other in context.view_layer.objects:
        other.select_set(other == obj)
    context.view_layer.objects.active = obj
    context.tool_settings.mesh_select_mode = (True, False, False)
    with context.temp_override(active_object=obj, object=obj, selected_objects=[obj]):
        bpy.ops.object.mode_set(mode='EDIT')
    bm = bmesh.from_edit_mesh(obj.data)
    for face in bm.faces:
        face.select = False
    for edge in bm.edges:
        edge.select = False
    bm.verts.ensure_lookup_table()
    wanted = set(int(i) for i in indices)
    for vertex in bm.verts:
        vertex.select = vertex.index in wanted
    bm.select_mode = {'VERT'}
    bm.select_flush_mode()
    bmesh.update_edit_mesh(obj.data, loop_triangles=False, destructive=False)


def free_to_run(cls, context, settings, need_object_mode=True):
    """The polls' common tail: no transfer, detection or fit running (one at a time) and,
    for operators that read or write meshes, Object Mode. Sets the poll message."""
    if settings.running:
        cls.poll_message_set("A transfer, detection or fit is running (Esc cancels it)")
        return False
    if need_object_mode and context.mode != 'OBJECT':
        cls.poll_message_set("Switch to Object Mode first")
        return False
    return True


class SceneObjectModePoll:
    """Mix-in: enabled in Object Mode once the add-on's scene settings exist (the
    operators that add new objects to the scene)."""

    @classmethod
    def poll(cls, context):
        if settings_of(context) is None:
            cls.poll_message_set("The add-on's scene settings are missing")
            return False
        if context.mode != 'OBJECT':
            cls.poll_message_set("Switch to Object Mode first")
            return False
        return True


class ObjectsPoll:
    """Mix-in: enabled once Source, Posed Source and Target are picked."""

    @classmethod
    def poll(cls, context):
        settings = settings_of(context)
        if settings is None:
            cls.poll_message_set("The add-on's scene settings are missing")
            return False
        missing = [role for role, obj in picked(settings).items() if obj is None]
        if missing:
            cls.poll_message_set(f"Pick {', '.join(missing)} first")
            return False
        return free_to_run(cls, context, settings)


class SourcePoll:
    """Mix-in: enabled once a Source mesh is picked."""

    @classmethod
    def poll(cls, context):
        settings = settings_of(context)
        if settings is None or settings.source is None:
            cls.poll_message_set("Pick the Source first")
            return False
        return free_to_run(cls, context, settings, need_object_mode=False)
