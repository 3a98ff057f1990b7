# SPDX-License-Identifier: GPL-3.0-or-later
"""Fit Template and Show Fit Error: a Target of another topology (docs/topology.md).

*Fit Template* fits the Source's rest mesh (with its parts) onto the Target's rest mesh
(``core.template_fit``), binds the Target's own vertices to the fitted template
(``core.binding``) and stores both in the .blend (``fit_store``: an add-on-owned fit
object parented to the Target; the Target itself is not changed). It is a
``jobs.FitStepJob``, driven like the transfer: modal with progress and Esc in the UI,
synchronous headless. A fit that is still current (the same Target mesh, the same Source
and parts) is reused without fitting again. A fit off by more than 1.5 mm on a part
is stored and reported as a warning naming the part and how far.
"""

from __future__ import annotations

import bpy
import numpy as np

from . import fit_store, mesh_io
from .common import free_to_run, gather_inputs, part_labels, settings_of
from .fit_store import far_line
from .jobs import FitStepJob
from .transfer import TransferDriver

#: A part whose mean fit distance exceeds this (mm) makes the fit's report a warning.
FIT_LIMIT_MM = 1.5


def rig_landmarks_of(source, target, template_rest):
    """The pre-pose's landmarks from the Source's and the Target's armatures
    (``core.rig_landmarks``): (RigLandmarks or None, a line for the report saying which
    were used or why none). A Target without a usable armature gets the Source's rig mapped
    onto itself with ``from_shape`` set: ``compute_fit`` estimates its joints from its
    shape (``core.shape_prepose``)."""
    from ..core import rig_landmarks

    source_rig = mesh_io.armature_of(source)
    source_rig = source_rig if source_rig is not None and source_rig.type == 'ARMATURE' else None
    character_rig = mesh_io.armature_of(target)
    if character_rig is None or character_rig.type != 'ARMATURE':
        if source_rig is None:
            return None, (f"'{target.name}' has no armature (and the Source '{source.name}' none for a pre-pose "
                          "from its shape): fitted without pre-pose")
        why = f"'{target.name}' has no armature"
    elif source_rig is None:
        return None, f"the Source '{source.name}' has no armature: fitted without pre-pose"
    names, weights = mesh_io.vertex_group_weights(source)
    s_names, s_parents, s_heads = mesh_io.rig_rest(source_rig)
    if character_rig is not None and character_rig.type == 'ARMATURE':
        c_names, _, c_heads = mesh_io.rig_rest(character_rig)
        marks, why = rig_landmarks.rig_landmarks(s_names, s_parents, s_heads, c_names, c_heads, names, weights,
                                                 template_rest)
        if marks is not None:
            return marks, f"pre-posed from {len(marks)} bones of armature '{character_rig.name}'"
        why = f"armature '{character_rig.name}': {why}"
    marks, _ = rig_landmarks.rig_landmarks(s_names, s_parents, s_heads, s_names, s_heads, names, weights,
                                           template_rest)
    if marks is None:
        return None, f"{why}: fitted without pre-pose"
    marks.from_shape, marks.note = True, why
    return marks, f"{why}: pre-pose from its shape"


def shape_landmarks(landmarks, template_rest, character_rest):
    """``landmarks`` (``from_shape``) with the character's joints estimated from its shape
    (``core.shape_prepose``), or None when its limbs stand as the template's; and the
    report's line ("'hero' has no armature: pre-posed from its shape (arms 44° / 45°, ...)")."""
    import dataclasses

    from ..core import shape_prepose

    limbs = {name: k for k, name in enumerate(landmarks.canonical) if name in shape_prepose.LIMBS}
    shape = shape_prepose.estimate(template_rest, landmarks.template_heads, landmarks.parents, landmarks.weights,
                                   limbs, character_rest)
    if shape.still:
        return None, (f"{landmarks.note}: its limbs stand as the Source's ({shape.text()}): fitted without "
                      "pre-pose"), shape
    return (dataclasses.replace(landmarks, character_heads=shape.character_heads),
            f"{landmarks.note}: pre-posed from its shape ({shape.text()})", shape)


def hand_bones(landmarks):
    """The pre-pose's bones of the hands (indices into ``landmarks``): each hand is registered
    onto the character's in the fit (``core.template_fit.register_hand``)."""
    return [k for k, name in enumerate(landmarks.canonical) if name in ("LeftHand", "RightHand")]


def compute_fit(template_rest, template_polygons, labels, part_names, character_rest, character_polygons,
                matrix, progress=None, landmarks=None, root=None):
    """Fit, bind and measure (no Blender data: runs in a worker thread, used by the batch too).

    World-space inputs (metres, Z up): the template (the Source's rest, its polygons, (n,)
    part labels, part names) and the character (rest, polygons, its 4x4 ``matrix``
    world). Returns (template in the character's local space (n, 3), the binding in that
    space, a JSON-able summary, (n,) per template vertex distance to the character's
    surface in mm, the fit in the template's pose in local space (n, 3) when pre-posed,
    else None: what the solver takes as the Target). ``progress(done, total)``: see ``core.template_fit.fit_template``
    (returning True raises ``core.errors.Cancelled``). ``landmarks``: a
    ``core.rig_landmarks.RigLandmarks`` (``rig_landmarks_of``) for the pre-pose, or None;
    ``root``: the root part (of the template's part layout; default the first part)."""
    import dataclasses
    import inspect

    from ..core import binding, template_fit
    from ..core.mesh import triangulate

    extra, line = {}, None
    if landmarks is not None and landmarks.from_shape:
        landmarks, line, _shape = shape_landmarks(landmarks, template_rest, character_rest)
        if landmarks is not None:
            # estimated joints carry the template's proportions: they set the pre-pose's
            # rotations only, not positions the fit is pulled to
            extra["settings"] = dataclasses.replace(template_fit.FitSettings(), landmark_weight=0.0)
    if landmarks is not None:
        extra.update(template_landmarks=landmarks.template_heads, character_landmarks=landmarks.character_heads,
                     prepose=(landmarks.weights, landmarks.parents), hands=hand_bones(landmarks))
    fit = template_fit.fit_template(template_rest, template_polygons, labels, character_rest,
                                    character_polygons, progress=progress, **extra)
    # stored in the character's local space (moving or scaling it keeps the fit)
    matrix = np.asarray(matrix, dtype=np.float64)
    inverse = np.linalg.inv(matrix)

    def local(points):
        return points @ inverse[:3, :3].T + inverse[:3, 3]

    # the core's far distance (world metres) in the character's local units
    far = inspect.signature(binding.bind).parameters["max_distance"].default
    scale = max(float(np.cbrt(abs(np.linalg.det(matrix[:3, :3])))), 1e-9)
    bound = binding.bind(local(character_rest), local(fit.vertices), template_polygons, labels,
                         max_distance=far / scale, character_polygons=character_polygons)
    report = template_fit.fit_report(fit.vertices, template_polygons, labels, character_rest,
                                     character_polygons, bound.labels, part_names, limit_mm=FIT_LIMIT_MM)
    error_mm = template_fit.surface_distances(fit.vertices, character_rest,
                                              triangulate(character_polygons)) * 1000.0
    summary = {"text": report["text"], "bad": report["bad"], "worst": list(report["worst"]),
               "parts": report["parts"], "far_vertices": bound.far_count,
               "mean_template_mm": float(error_mm.mean()), "max_template_mm": float(error_mm.max()),
               "seconds": fit.seconds, "cpu_seconds": fit.cpu_seconds,
               "character_vertices": len(character_rest), "template_vertices": len(template_rest),
               "prepose_bones": 0 if landmarks is None else len(landmarks),
               "prepose_from": "none" if landmarks is None else "shape" if landmarks.from_shape else "armature",
               "surface_mm": template_fit.fit_distance(fit.vertices, triangulate(template_polygons),
                                                       character_rest, triangulate(character_polygons))["mean_mm"]}
    if line is not None:
        summary["prepose"] = line
    pose = None
    if fit.prepose is not None:   # the solver's Target: the fit in the template's pose, volumes kept
        from ..core.parts import part_layout

        layout = part_layout(template_polygons, {name: np.flatnonzero(np.asarray(labels) == k) for k, name in
                                                 enumerate(part_names)}, root or part_names[0])
        pose = local(template_fit.template_pose(fit.vertices, fit.prepose, layout, template_polygons))
    return local(fit.vertices), bound, summary, error_mm, pose


class FitJob(FitStepJob):
    """Fit, bind and measure in a worker thread; store on the main thread. No frames are
    read (the rest meshes are read in the constructor). ``cancel()`` stops between two
    iterations of the fit: nothing is stored."""

    def __init__(self, context, force=False):
        super().__init__(context, ())
        settings = settings_of(context)
        inp = gather_inputs(settings, for_fit=True)
        if len(inp.character_rest) == len(inp.source_rest):
            raise mesh_io.MeshInputError(
                f"Target '{inp.target.name}' has the Source's {len(inp.source_rest)} vertices: it needs no "
                "template fit (the transfer uses it directly)")
        self.inputs = inp
        self.source_name, self.character_name = inp.source.name, inp.target.name
        self.part_names, self.labels = part_labels(inp.parts)
        self.template_key = fit_store.template_fingerprint(inp.source, self.labels, self.part_names)
        self.character_key = fit_store.mesh_fingerprint(inp.target)
        self.rig_key = fit_store.rig_fingerprint(inp.source, inp.target)
        self.matrix = np.array(inp.target.matrix_world, dtype=np.float64)
        self.landmarks, self.prepose_line = rig_landmarks_of(inp.source, inp.target, inp.source_rest)
        existing = fit_store.find_fit_object(context.scene, inp.target)
        self.reused = (not force and existing is not None
                       and fit_store.stale_reason(existing, inp.target, self.template_key, inp.source) is None)
        self.fitting = f"the template onto '{self.character_name}'"
        self.start_progress(self.reused)

    def work(self):
        inp = self.inputs
        self.output = compute_fit(inp.source_rest, inp.polygons, self.labels, self.part_names,
                                  inp.character_rest, inp.character_polygons, self.matrix, self.progress,
                                  landmarks=self.landmarks, root=inp.root)
        self.prepose_line = self.output[2].setdefault("prepose", self.prepose_line)

    def write(self, scene):
        objects = bpy.data.objects
        source, character = objects.get(self.source_name), objects.get(self.character_name)
        if source is None or character is None:
            raise mesh_io.MeshInputError(f"'{self.source_name}' or '{self.character_name}' disappeared during the fit")
        template_local, bound, summary, error_mm, pose = self.output
        obj = fit_store.store_fit(scene, character, source, template_local, bound, self.part_names, summary,
                                  error_mm, self.template_key, self.character_key, template_pose=pose,
                                  rig_key=self.rig_key)
        self.bad = bool(summary["bad"])
        self.message = (f"'{obj.name}': {summary['text']}; {far_line(summary['far_vertices'])}; "
                        f"{self.prepose_line}; {summary['seconds']:.0f} s")


class CST_OT_fit_template(TransferDriver, bpy.types.Operator):
    """Fit the Source's mesh onto a Target of another topology and bind the Target's vertices to it (stored in the .blend; the Target is not changed). Shows progress; Esc cancels"""

    bl_idname = "shape_transfer.fit_template"
    bl_label = "Fit Template"
    bl_options = {'REGISTER', 'UNDO'}

    force: bpy.props.BoolProperty(
        name="Fit Again", default=False,
        description="Fit again even when the stored fit is current (same Target mesh, Source and parts)")
    role: bpy.props.EnumProperty(
        name="Fit For", default='TARGET',
        items=(('TARGET', "Target", "The Target has another topology: fit the Source's mesh onto it"),
               ('SOURCE', "Source", "The Source (and its Posed Source) has another topology: fit the Target's "
                                    "mesh, with the parts as its vertex groups, onto the Source")),
        description="Which character has another topology and gets the template fit")

    @classmethod
    def poll(cls, context):
        settings = settings_of(context)
        if settings is None or settings.source is None or settings.target is None:
            cls.poll_message_set("Pick the Source and the Target first")
            return False
        return free_to_run(cls, context, settings)

    def make_job(self, context):
        if self.role == 'SOURCE':
            from .source_topology import SourceFitJob

            return SourceFitJob(context, force=self.force)
        from .source_topology import TemplateTargetFitJob, template_of

        if template_of(settings_of(context)) is not None:   # both of other topologies: the Template's fit
            return TemplateTargetFitJob(context, force=self.force)
        return FitJob(context, force=self.force)

    def finish(self, _context, job):
        if job.reused:
            self.report({'INFO'}, f"The template fit of '{job.character_name}' is current: reused, not fitted again")
            return {'FINISHED'}
        if job.cancelled or job.phase != 'DONE' or not job.message:
            self.report({'WARNING'}, "Fit cancelled: nothing was stored")
            return {'CANCELLED'}
        self.report({'WARNING'} if job.bad else {'INFO'}, job.message)
        return {'FINISHED'}


class CST_OT_show_fit_error(bpy.types.Operator):
    """Show the Target's template fit coloured by its distance to the Target's surface (green up to 0.5 mm, red from 5 mm), in front of the Target"""

    bl_idname = "shape_transfer.show_fit_error"
    bl_label = "Show Fit Error"
    bl_options = {'REGISTER', 'UNDO'}

    show: bpy.props.BoolProperty(name="Show", default=True,
                                 description="On: show the fit in its error colours; off: hide it again")
    role: bpy.props.EnumProperty(
        name="Fit Of", default='TARGET',
        items=(('TARGET', "Target", "The Target's template fit"),
               ('SOURCE', "Source", "The Source's template fit (a Source of another topology)")),
        description="Whose template fit to show")

    @classmethod
    def poll(cls, context):
        settings = settings_of(context)
        if settings is None or (fit_store.find_fit_object(context.scene, settings.target) is None
                                and fit_store.find_fit_object(context.scene, settings.source, 'SOURCE') is None):
            cls.poll_message_set("Neither the Target nor the Source has a template fit: Fit Template first")
            return False
        return True

    def execute(self, context):
        settings = settings_of(context)
        owner = settings.source if self.role == 'SOURCE' else settings.target
        obj = fit_store.find_fit_object(context.scene, owner, self.role)
        if obj is None:
            self.report({'ERROR'}, f"The {self.role.title()} has no template fit: Fit Template first")
            return {'CANCELLED'}
        obj.hide_viewport = not self.show
        views = [area.spaces.active for window in context.window_manager.windows
                 for area in window.screen.areas if area.type == 'VIEW_3D']
        if not self.show:
            self.report({'INFO'}, f"'{obj.name}' hidden")
            return {'FINISHED'}
        colours = obj.data.color_attributes.get(fit_store.ERROR_COLOURS)
        if colours is not None:
            obj.data.color_attributes.active_color = colours
        for space in views:
            space.shading.type = 'SOLID'
            space.shading.color_type = 'VERTEX'
        summary = fit_store.fit_summary(obj)
        self.report({'INFO'}, f"'{obj.name}': {summary.get('text', 'no report')}")
        return {'FINISHED'}


classes = (CST_OT_fit_template, CST_OT_show_fit_error)
