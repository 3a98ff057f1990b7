# SPDX-License-Identifier: GPL-3.0-or-later
"""A Source of another topology (issue #13, item 5; docs/topology.md, "A Source of another
topology in Blender").

The solver needs Source, Posed Source and Target in one topology. When the Source (and its
Posed Source: the same mesh animated by its armature, or a posed copy of it) has a mesh of
its own, the **Target's mesh is the template** (or, when the Target has a topology of its
own too, the scene's **Template**, a third mesh of the solver's topology, e.g. the shipped
average body: "Both of other topologies" below): *Fit Template* with ``role='SOURCE'`` fits
the Target's rest mesh, with the chosen parts as its vertex groups, onto the Source's rest
mesh (``core.source_fit``) and binds the fitted template's vertices to the Source's surface.
The fit is stored like a Target's (``fit_store``: an add-on-owned object parented to the
Source, role 'SOURCE', in the Source's local space, fingerprinted) and reused until the
Source's mesh, the template's faces or the parts change.

A transfer then reads the Posed Source's evaluated mesh per frame and drives the fitted
template with it (``StoredSourceFit.drive``: the binding evaluated in the Source's local
space); the driven template is the solver's Posed Source, the fitted template its Source,
the Target (the template's topology) its Target. Contacts are detected on the driven
template. The Source, the Posed Source and the Target are never written to.

**Both of other topologies** (docs/topology.md, "A Source and a Target both of other
topologies"): ``settings.template`` (a mesh with the parts as vertex groups, of neither the
Source's nor the Target's vertex count) is the template of two fits: *Fit Template ›
Source* fits it onto the Source (as above), *Fit Template › Target* (``TemplateTargetFitJob``)
fits it onto the Target and binds the Target's vertices to it (``fit.compute_fit``, as for a
Target of another topology). The solver then runs template -> template (Source: the
Source's fit, Posed Source: the fit driven by each frame, Target: the Target's fit) and the
Target's binding drives the Target's own mesh.

**Pre-pose** (as a Target's fit, ``fit.rig_landmarks_of``): the Source's fit is pre-posed
from the template's and the Source's armatures (or the Source's shape) when the template
has an armature; the fit in the template's pose (``cst_fit_template_pose``, part volumes
restored) is then the solver's Source rest, the binding made in the Source's own pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import bpy
import numpy as np

from . import fit_store, mesh_io
from .common import Inputs, SceneObjectModePoll, part_labels, plural, settings_of
from .fit import FitJob, rig_landmarks_of, shape_landmarks
from .jobs import FitStepJob

ROLE = 'SOURCE'
#: On a fit object made with the scene's Template (both of other topologies): that object
#: (an ID property, readable without the add-on's settings: the batch finds its template so).
TEMPLATE_PROPERTY = "cst_fit_template_object"
#: A part whose mean fit distance exceeds this (mm) makes the fit's report a warning (as a Target's).
FIT_LIMIT_MM = 1.5


def fit_object(settings, scene=None):
    """The add-on's stored template fit of the Source (role 'SOURCE'), or None. Cheap."""
    if settings is None or settings.source is None:
        return None
    return fit_store.find_fit_object(scene or bpy.context.scene, settings.source, ROLE)


def template_of(settings):
    """The scene's Template when it is used (cheap, for drawing): a mesh object of another
    vertex count than both the Source's and the Target's (a Source and a Target both of
    other topologies, each fitted with it); else None (the Target is the Source's template,
    or the Source the Target's)."""
    template = getattr(settings, "template", None)
    source, target = settings.source, settings.target
    if (template is None or source is None or target is None
            or any(o.type != 'MESH' for o in (template, source, target))):
        return None
    n = len(template.data.vertices)
    if n in (len(source.data.vertices), len(target.data.vertices)):
        return None
    return template


def source_template(settings):
    """The mesh the Source's fit is made with: the Template when both have other topologies,
    else the Target."""
    return template_of(settings) or settings.target


def applies(settings, scene=None) -> bool:
    """Cheap (for drawing): the Source has a template fit and the Target another vertex
    count than the Source: the transfer goes through the Source's fit (and, with a Template,
    through the Target's fit too)."""
    source, target = settings.source, settings.target
    if not (source is not None and target is not None and source.type == 'MESH' and target.type == 'MESH'
            and len(source.data.vertices) != len(target.data.vertices)
            and fit_object(settings, scene) is not None):
        return False
    return template_of(settings) is None or fit_store.find_fit_object(scene or bpy.context.scene,
                                                                       target) is not None


def both_problems(settings, scene=None):
    """What a Source and a Target both of other topologies still need (cheap): one template
    fit each, made with the Template. Empty when both fits exist (their being current is
    checked by ``gather``)."""
    template = template_of(settings)
    scene = scene or bpy.context.scene
    source, target = settings.source, settings.target
    missing = [f"Fit Template › {role}" for role, obj in (("Source", fit_object(settings, scene)),
                                                          ("Target", fit_store.find_fit_object(scene, target)))
               if obj is None]
    if not missing:
        return []
    return [f"Source '{source.name}' ({len(source.data.vertices)} vertices) and Target '{target.name}' "
            f"({len(target.data.vertices)}) both have other topologies than the Template '{template.name}' "
            f"({len(template.data.vertices)}): press {' and '.join(missing)} to fit the Template onto "
            f"{'each' if len(missing) == 2 else 'it'}"]


def count_problems(settings, counts):
    """Vertex-count problems when the Source has a template fit (None when it has none and
    no Template is used): the Posed Source must have the Source's count, the Target the
    template's (or, with a Template, a fit of its own). Cheap."""
    if template_of(settings) is not None:
        return both_problems(settings)
    obj = fit_object(settings)
    if obj is None:
        return None
    source, target = settings.source, settings.target
    problems = []
    template = len(obj.data.vertices)
    if "Target" in counts and counts["Target"] != template:
        problems.append(f"Target '{target.name}' has {counts['Target']} vertices but the template fit of "
                        f"Source '{source.name}' has {template} (the topology it was fitted with): pick a Target "
                        "of that topology, or press Fit Template › Source again with this Target")
    return problems


def template_key(template, labels, part_names) -> str:
    """The template's topology: its faces and the part of each vertex (by name), not its
    coordinates (another body of the same topology as Target keeps the Source's fit)."""
    mesh = template.data
    sizes = np.empty(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("loop_total", sizes)
    corners = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", corners)
    order = sorted(part_names)
    rank = np.array([order.index(name) for name in part_names], dtype=np.int64)
    return fit_store._digest(sizes, corners, rank[np.asarray(labels, dtype=np.int64)],
                             np.frombuffer("\n".join(order).encode(), dtype=np.uint8))


def stale_reason(obj, source, key, template=None) -> str | None:
    """Why the stored fit cannot be used for ``source`` with this template, or None. With
    ``template`` (the template object): also when the armatures a pre-pose came from changed
    (``fit_store.rig_fingerprint``; a fit stored without it is not asked about it)."""
    if obj.get("cst_fit_character") != fit_store.mesh_fingerprint(source):
        return f"the mesh of Source '{source.name}' changed since its template fit"
    if obj.get("cst_fit_template_key") != key:
        return "the template's faces or the parts changed since the Source's template fit"
    if (template is not None and "cst_fit_rigs" in obj
            and obj["cst_fit_rigs"] != fit_store.rig_fingerprint(template, source)):
        return f"the armature of Source '{source.name}' or of the template changed since its template fit"
    return None


def template_parts(settings, template):
    """(parts, root) of the template (the Target, or the Template): its vertex groups named
    as the chosen parts, checked (every vertex in one part, connected to the root, one piece
    each)."""
    from .common import chosen_parts

    names = chosen_parts(settings)
    root = settings.root_part
    role = "Template" if template != settings.target else "Target"
    whose = "fits" if role == "Template" else "Source's fit"
    if not names:
        raise mesh_io.MeshInputError(
            "no parts chosen: pick the body parts (Segmentation); for a Source of another topology they are "
            f"read from the vertex groups of the {role} '{template.name}' (the template)")
    missing = [name for name in names if template.vertex_groups.get(name) is None]
    if missing:
        raise mesh_io.MeshInputError(
            f"{role} '{template.name}' is the template of the {whose} but has no vertex group "
            f"{', '.join(repr(m) for m in missing[:5])}{' …' if len(missing) > 5 else ''} "
            f"({len(missing)} of the {len(names)} chosen parts): the template needs the parts as vertex groups")
    parts = mesh_io.parts_from_vertex_groups(template, names)
    report = mesh_io.partition_report(len(template.data.vertices), parts, mesh_io.edges(template),
                                      root if root in parts else None)
    if not report.ok:
        raise mesh_io.MeshInputError(f"the parts on {role} '{template.name}' (the template): "
                                     + "; ".join(report.problems()))
    if root not in parts:
        raise mesh_io.MeshInputError(f"the root part {root!r} is not one of the {len(parts)} chosen parts" if root
                                     else "no root part chosen (usually 'hips')")
    return parts, root


@dataclass
class StoredSourceFit:
    """A Source's fit read back: ``template_local`` (n, 3) the fitted template in the
    Source's local space; ``binding`` (``core.binding.Binding``: each template vertex bound
    to the Source's rest surface, local space); ``matrix`` (4, 4) the Source's world matrix
    when read; ``part_names``; ``report``; ``source_name``, ``object_name``."""

    object_name: str
    source_name: str
    template_local: np.ndarray
    binding: object
    matrix: np.ndarray
    part_names: list
    report: dict
    #: (n, 3) the fit in the template's pose, Source's local space (a pre-posed fit: the
    #: Source stands in another pose than the template's), or None
    solve_local: np.ndarray = None

    def template_world(self):
        """The fitted template as bound to the Source (in the Source's pose), world."""
        return mesh_io._to_world(self.template_local, self.matrix)

    def solve_world(self):
        """The solver's Source rest (world): the fit in the template's pose when it was
        pre-posed (the Target's fit is in that pose too), else the fit itself. Each posed
        frame is driven through the binding made in the Source's own pose."""
        return self.template_world() if self.solve_local is None else mesh_io._to_world(self.solve_local,
                                                                                        self.matrix)

    def drive(self, posed_world) -> np.ndarray:
        """The posed template (n, 3), world metres, for the Posed Source's vertices (m, 3,
        world): the binding evaluated in the Source's local space."""
        from ..core import binding as bn
        from ..core import source_fit

        P = np.asarray(posed_world, dtype=np.float64)
        m = len(self.binding.template_rest)
        if P.shape != (m, 3):
            raise bn.BindingError(f"the Posed Source has {len(P)} vertices but Source '{self.source_name}' "
                                  f"has {m}: the Posed Source must be the Source's mesh posed")
        inverse = np.linalg.inv(self.matrix)
        local = P @ inverse[:3, :3].T + inverse[:3, 3]
        fitted = source_fit.FittedSource(template_rest=self.template_local, binding=self.binding,
                                         source_labels=self.binding.template_labels, fit=None)
        return mesh_io._to_world(source_fit.drive(fitted, local), self.matrix)


def load(obj, source) -> StoredSourceFit:
    """Read a Source's fit object back (the binding ready to evaluate on ``source``'s mesh)."""
    import json

    from ..core import binding as bn
    from ..core.mesh import triangulate

    meta = json.loads(obj.get("cst_binding_meta", "{}"))
    arrays = {}
    for name, (dtype, shape) in meta.items():
        flat = fit_store._get(obj, f"cst_binding_{name}", np.float64 if dtype.startswith("float") else np.int64, 0)
        arrays[name] = flat.astype(dtype).reshape(shape)
    co = np.empty(len(source.data.vertices) * 3, dtype=np.float32)
    source.data.vertices.foreach_get("co", co)
    if not np.array_equal(arrays.get("template_triangles"), triangulate(mesh_io.polygons(source))):
        raise mesh_io.MeshInputError(f"the template fit '{obj.name}' was made on other faces of Source "
                                     f"'{source.name}': press Fit Template › Source again")
    # the binding's surface is the Source's rest mesh (unchanged: the fingerprint matched)
    binding = bn.Binding(template_rest=co.reshape(-1, 3).astype(np.float64), **arrays)
    template = fit_store._get(obj, "cst_fit_template", np.float64, 3)
    solve = fit_store._get(obj, "cst_fit_template_pose", np.float64, 3) if "cst_fit_template_pose" in obj else None
    if solve is not None and solve.shape != template.shape:
        raise mesh_io.MeshInputError(f"the template fit '{obj.name}' is damaged (its template-pose copy has "
                                     f"{len(solve)} vertices, the fit {len(template)}): press Fit Template › "
                                     "Source again")
    return StoredSourceFit(object_name=obj.name, source_name=source.name, template_local=template,
                           binding=binding, matrix=np.array(source.matrix_world, dtype=np.float64),
                           part_names=[p for p in obj.get("cst_fit_parts", "").split("\n") if p],
                           report=fit_store.fit_summary(obj), solve_local=solve)


def gather(settings):
    """``common.Inputs`` for a Source with a template fit: ``source_rest`` the fitted template
    (world), ``polygons`` and ``parts`` the template's (the Target's), ``source_fit`` the
    stored fit (``Inputs.drive_posed`` drives it with each posed frame). Reads only; raises
    ``MeshInputError`` naming the objects and counts."""
    from .common import input_problems, topology_problems

    problems = input_problems(settings)
    if problems:
        raise mesh_io.MeshInputError("; ".join(problems))
    source, posed, target = settings.source, settings.posed_source, settings.target
    problems = topology_problems(settings, mesh_io.polygons(source), targets=False)
    if problems:
        raise mesh_io.MeshInputError("; ".join(problems))
    template = source_template(settings)
    parts, root = template_parts(settings, template)
    names, labels = part_labels(parts)
    obj = fit_object(settings)
    reason = stale_reason(obj, source, template_key(template, labels, names), template)
    if reason is not None:
        raise mesh_io.MeshInputError(f"{reason}: press Fit Template › Source again")
    fit = load(obj, source)
    polygons = mesh_io.polygons(template)
    inputs = Inputs(source=source, posed_source=posed, target=target,
                    source_rest=mesh_io.check_coordinates(source, fit.solve_world(), "its template fit"),
                    target_rest=None, polygons=polygons, parts=parts, root=root,
                    target_axes=mesh_io.object_rotation(target), source_fit=fit)
    if template == target:
        inputs.target_rest = mesh_io.rest_vertices(target)
        return inputs
    # both of other topologies: the Target through its own fit of the Template
    tobj = fit_store.find_fit_object(bpy.context.scene, target)
    reason = "it has no template fit" if tobj is None else fit_store.stale_reason(
        tobj, target, fit_store.template_fingerprint(template, labels, names), template)
    if reason is not None:
        raise mesh_io.MeshInputError(f"Target '{target.name}' (the Template '{template.name}' fitted onto it): "
                                     f"{reason}: press Fit Template › Target again")
    inputs.fit = fit_store.load_fit(tobj, polygons)
    inputs.character_rest = mesh_io.rest_vertices(target)
    inputs.character_polygons = mesh_io.polygons(target)
    inputs.target_rest = mesh_io.check_coordinates(target, inputs.fit.solve_world(target), "its template fit")
    return inputs


def template_vertices_on_source(fit: StoredSourceFit, vertices):
    """Template vertex ids -> the Source's vertex each is bound to most (Show Contacts)."""
    b = fit.binding
    corner = b.triangles[np.arange(len(b.triangles)), np.argmax(b.weights, axis=1)]
    return np.unique(corner[np.asarray(vertices, dtype=np.int64)])


def report_lines(inputs):
    """The transfer report's lines for a Source carried through its template fit."""
    fit = inputs.source_fit
    if fit is None:
        return []
    rep = fit.report
    prepose = rep.get("prepose")
    return [f"Source: {plural(len(fit.binding.template_rest), 'vertex', 'vertices')} of '{fit.source_name}' "
            f"carried through its template fit ({plural(len(fit.template_local), 'template vertex', 'template vertices')}"
            f", {plural(int(rep.get('far_vertices', 0)), 'far vertex', 'far vertices')} following their part)",
            f"Source fit: {rep.get('text', 'no fit report')}; template to Source mean "
            f"{rep.get('mean_template_mm', float('nan')):.2f} mm, largest {rep.get('max_template_mm', float('nan')):.1f} mm"
            + (f"; {prepose}" if prepose else "")
            + ("" if fit.solve_local is None else ", solved in the template's pose")]


# --- the fit --------------------------------------------------------------------------------

def source_prepose(template, source, template_rest):
    """The Source fit's pre-pose (``fit.rig_landmarks_of`` with the template in the Source's
    place and the Source as the character): (RigLandmarks or None, the report's line). The
    template needs an armature (its vertex groups' bone weights skin it); the Source's own
    armature gives its joints, else they are estimated from its shape."""
    rig = mesh_io.armature_of(template)
    if rig is None or rig.type != 'ARMATURE':
        return None, f"the template '{template.name}' has no armature: fitted without pre-pose"
    return rig_landmarks_of(template, source, template_rest)


def compute_source_fit(template_rest, template_polygons, labels, part_names, source_rest, source_polygons,
                       matrix, progress=None, landmarks=None, root=None):
    """Fit the template onto the Source, bind it to the Source's surface and measure (no
    Blender data: a worker thread, the batch). World inputs (metres, Z up): the template
    (rest, polygons, (n,) labels, part names), the Source (rest, polygons, its 4x4 world
    ``matrix``). ``landmarks`` (``source_prepose``): the pre-pose, or None; ``root``: the
    template's root part. Returns (template in the Source's local space (n, 3), the binding
    in that space, a JSON-able summary, (n,) each template vertex's distance to the Source's
    surface, mm, the fit in the template's pose in local space (n, 3) when pre-posed, else
    None: the solver's Source rest)."""
    import dataclasses

    from ..core import source_fit, template_fit
    from ..core.mesh import triangulate

    extra, line = {}, None
    if landmarks is not None and landmarks.from_shape:
        landmarks, line, _shape = shape_landmarks(landmarks, template_rest, source_rest)
        if landmarks is not None:   # estimated joints: the pre-pose's rotations only (as a Target's fit)
            extra["settings"] = dataclasses.replace(template_fit.FitSettings(), landmark_weight=0.0)
    if landmarks is not None:
        extra.update(template_landmarks=landmarks.template_heads, character_landmarks=landmarks.character_heads,
                     prepose=(landmarks.weights, landmarks.parents))
    fitted = source_fit.fit_source(template_rest, template_polygons, labels, source_rest, source_polygons,
                                   matrix=matrix, progress=progress, **extra)
    fit = fitted.fit
    report = template_fit.fit_report(fit.vertices, template_polygons, labels, source_rest, source_polygons,
                                     fit.character_labels, part_names, limit_mm=FIT_LIMIT_MM)
    error_mm = template_fit.surface_distances(fit.vertices, source_rest, triangulate(source_polygons)) * 1000.0
    # the binding at rest gives the fit back (what the transfer's first frame starts from)
    rest_local = fitted.binding.template_rest
    drift = float(np.abs(source_fit.drive(fitted, rest_local) - fitted.template_rest).max()) * 1000.0
    summary = {"text": report["text"], "bad": report["bad"], "worst": list(report["worst"]),
               "parts": report["parts"], "far_vertices": fitted.binding.far_count,
               "mean_template_mm": float(error_mm.mean()), "max_template_mm": float(error_mm.max()),
               "rest_drive_mm": drift, "seconds": fit.seconds, "cpu_seconds": fit.cpu_seconds,
               "character_vertices": len(source_rest), "template_vertices": len(template_rest),
               "role": ROLE, "prepose_bones": 0 if landmarks is None else len(landmarks),
               "prepose_from": "none" if landmarks is None else "shape" if landmarks.from_shape else "armature",
               "surface_mm": template_fit.fit_distance(fit.vertices, triangulate(template_polygons),
                                                       source_rest, triangulate(source_polygons))["mean_mm"]}
    if line is not None:
        summary["prepose"] = line
    pose = None
    if fit.prepose is not None:   # the solver's Source rest: the fit in the template's pose, volumes kept
        from ..core.parts import part_layout

        layout = part_layout(template_polygons, {name: np.flatnonzero(np.asarray(labels) == k) for k, name in
                                                 enumerate(part_names)}, root or part_names[0])
        world = template_fit.template_pose(fit.vertices, fit.prepose, layout, template_polygons)
        inverse = np.linalg.inv(np.asarray(matrix, dtype=np.float64))
        pose = world @ inverse[:3, :3].T + inverse[:3, 3]
    return fitted.template_rest, fitted.binding, summary, error_mm, pose


def record_template(obj, template, used):
    """Record on the fit object ``obj`` the Template it was made with (``used``: both of other
    topologies), or that it was made with none."""
    if used:
        obj[TEMPLATE_PROPERTY] = template
    elif TEMPLATE_PROPERTY in obj:
        del obj[TEMPLATE_PROPERTY]


def recorded_template(scene, source, target):
    """The Template the stored fits of ``source`` or ``target`` were made with, or None."""
    for owner, role in ((source, ROLE), (target, 'TARGET')):
        obj = fit_store.find_fit_object(scene, owner, role)
        template = obj.get(TEMPLATE_PROPERTY) if obj is not None else None
        if isinstance(template, bpy.types.Object) and template.type == 'MESH':
            return template
    return None


def store(scene, source, template, output, part_names, key, scene_template=False):
    """Store ``compute_source_fit``'s output as the Source's fit object (its mesh a copy of
    the template's, parented to the Source, role 'SOURCE'); returns it. ``scene_template``:
    the template is the scene's Template (not the Target): recorded on the fit object."""
    template_local, bound, summary, error_mm, pose = output
    obj = fit_store.store_fit(scene, source, template, template_local, bound, part_names, summary,
                              error_mm, key, fit_store.mesh_fingerprint(source), role=ROLE, template_pose=pose,
                              rig_key=fit_store.rig_fingerprint(template, source))
    record_template(obj, template, scene_template)
    return obj


class SourceFitJob(FitStepJob):
    """*Fit Template › Source*: fit the template (the Target's mesh, or the Template when the
    Target has another topology too) onto the Source in a worker thread, store on the main
    thread (``fit.FitJob``'s machinery: progress, Esc stores nothing). A current fit is
    reused without fitting."""

    def __init__(self, context, force=False):
        super().__init__(context, ())
        settings = settings_of(context)
        missing = [role for role, obj in (("Source", settings.source), ("Target", settings.target)) if obj is None]
        if missing:
            raise mesh_io.MeshInputError(f"{' and '.join(missing)} not set")
        source, template = settings.source, source_template(settings)
        role = "Target" if template == settings.target else "Template"
        for who, obj in (("Source", source), (role, template)):
            if obj.type != 'MESH':
                raise mesh_io.MeshInputError(f"{who} '{obj.name}' is not a mesh")
            if mesh_io.has_negative_scale(obj):
                raise mesh_io.MeshInputError(f"{who} '{obj.name}' has a negative scale: apply it first")
        if len(source.data.vertices) == len(template.data.vertices):
            raise mesh_io.MeshInputError(
                f"Source '{source.name}' has the {role}'s {len(template.data.vertices)} vertices: it needs no "
                "template fit (the transfer uses it directly)")
        self.parts, self.root = template_parts(settings, template)
        self.part_names, self.labels = part_labels(self.parts)
        self.template_key = template_key(template, self.labels, self.part_names)
        self.source_name, self.character_name, self.template_name = source.name, source.name, template.name
        self.scene_template = role == "Template"
        existing = fit_store.find_fit_object(context.scene, source, ROLE)
        self.reused = (not force and existing is not None
                       and stale_reason(existing, source, self.template_key, template) is None)
        self.prepose_line = ""
        if not self.reused:
            self.template_rest = mesh_io.rest_vertices(template)
            self.template_polygons = mesh_io.polygons(template)
            self.source_rest = mesh_io.rest_vertices(source)
            self.source_polygons = mesh_io.polygons(source)
            self.matrix = np.array(source.matrix_world, dtype=np.float64)
            self.landmarks, self.prepose_line = source_prepose(template, source, self.template_rest)
        self.fitting = f"the template '{self.template_name}' onto Source '{self.source_name}'"
        self.start_progress(self.reused)

    def work(self):
        self.output = compute_source_fit(self.template_rest, self.template_polygons, self.labels, self.part_names,
                                         self.source_rest, self.source_polygons, self.matrix, self.progress,
                                         landmarks=self.landmarks, root=self.root)
        self.prepose_line = self.output[2].setdefault("prepose", self.prepose_line)

    def write(self, scene):
        objects = bpy.data.objects
        source, template = objects.get(self.source_name), objects.get(self.template_name)
        if source is None or template is None:
            raise mesh_io.MeshInputError(f"'{self.source_name}' or '{self.template_name}' disappeared during the fit")
        obj = store(scene, source, template, self.output, self.part_names, self.template_key,
                    scene_template=self.scene_template)
        summary = self.output[2]
        self.bad = bool(summary["bad"])
        self.message = (f"'{obj.name}': {summary['text']}; "
                        f"{plural(int(summary['far_vertices']), 'template vertex', 'template vertices')} far from "
                        f"the Source follow their part; template '{self.template_name}'; {self.prepose_line}; "
                        f"{summary['seconds']:.0f} s")


class TemplateTargetFitJob(FitJob):
    """*Fit Template › Target* when both have other topologies: ``fit.FitJob`` with the
    Template in the Source's place (its rest mesh, with the parts as its vertex groups,
    fitted onto the Target, pre-posed from the Template's and the Target's armatures or the
    Target's shape; the Target's vertices bound to it; stored as the Target's fit)."""

    def __init__(self, context, force=False):
        FitStepJob.__init__(self, context, ())
        settings = settings_of(context)
        template, target = template_of(settings), settings.target
        if template is None:
            raise mesh_io.MeshInputError("no Template of another topology than the Source's and the Target's")
        for role, obj in (("Template", template), ("Target", target)):
            if mesh_io.has_negative_scale(obj):
                raise mesh_io.MeshInputError(f"{role} '{obj.name}' has a negative scale: apply it first")
        parts, root = template_parts(settings, template)
        template_rest = mesh_io.rest_vertices(template)
        self.inputs = Inputs(source=template, posed_source=None, target=target, source_rest=template_rest,
                             target_rest=None, polygons=mesh_io.polygons(template), parts=parts, root=root,
                             character_rest=mesh_io.rest_vertices(target),
                             character_polygons=mesh_io.polygons(target))
        self.source_name, self.character_name = template.name, target.name
        self.part_names, self.labels = part_labels(parts)
        self.template_key = fit_store.template_fingerprint(template, self.labels, self.part_names)
        self.character_key = fit_store.mesh_fingerprint(target)
        self.rig_key = fit_store.rig_fingerprint(template, target)
        self.matrix = np.array(target.matrix_world, dtype=np.float64)
        rig = mesh_io.armature_of(template)
        if rig is None or rig.type != 'ARMATURE':
            self.landmarks, self.prepose_line = None, (f"the Template '{template.name}' has no armature: "
                                                       "fitted without pre-pose")
        else:
            self.landmarks, self.prepose_line = rig_landmarks_of(template, target, template_rest)
        existing = fit_store.find_fit_object(context.scene, target)
        self.reused = (not force and existing is not None and fit_store.stale_reason(
            existing, target, self.template_key, template) is None)
        self.fitting = f"the Template '{template.name}' onto Target '{target.name}'"
        self.start_progress(self.reused)

    def write(self, scene):
        super().write(scene)
        record_template(fit_store.find_fit_object(scene, bpy.data.objects[self.character_name]),
                        bpy.data.objects[self.source_name], True)


# --- the Template -----------------------------------------------------------------------------

TEMPLATE_NAME = "Shape Transfer Template"
TEMPLATE_BODY = "average_male"


def add_template_body(context):
    """The shipped average body (``data/``: the MakeHuman base mesh, 13,380 vertices, the 17
    parts as vertex groups, skinned to the default rig so that the fits can be pre-posed)
    as a new object in its own collection, picked as the scene's Template (when the add-on's
    settings are registered: not in the batch); the part list is filled from it when it has
    none of its parts. Returns the object."""
    from ..core import body_data
    from .demo_characters import _rig, _skin, body_mesh
    from .segmentation import fill_part_list

    topology = body_data.load_topology()
    body = body_data.load_body(TEMPLATE_BODY)
    collection = bpy.data.collections.new(TEMPLATE_NAME)
    context.scene.collection.children.link(collection)
    rig, names = _rig(f"{TEMPLATE_NAME} rig", topology, body, collection, context)
    obj = body_mesh(TEMPLATE_NAME, topology, body.rest, collection)
    _skin(obj, topology, names).object = rig
    obj.parent = rig
    rig.location.x = -1.5
    settings = settings_of(context)
    if settings is None:
        return obj
    settings.template = obj
    if not any(item.use and obj.vertex_groups.get(item.name) is not None for item in settings.parts):
        fill_part_list(settings, obj, names=set(topology.part_names), root=topology.root)
    return obj


class CST_OT_add_template_body(SceneObjectModePoll, bpy.types.Operator):
    """Add the shipped average body (rigged, the parts as vertex groups) and pick it as the Template: for a Source and a Target that both have topologies of their own"""

    bl_idname = "shape_transfer.add_template_body"
    bl_label = "Add Template Body"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        from ..core import body_data

        try:
            obj = add_template_body(context)
        except body_data.BodyDataError as error:
            self.report({'ERROR'}, f"The shipped body is missing from this installation: {error}")
            return {'CANCELLED'}
        self.report({'INFO'}, f"Added '{obj.name}' ({plural(len(obj.data.vertices), 'vertex', 'vertices')}, "
                              f"the parts as vertex groups) as the Template")
        return {'FINISHED'}


classes = (CST_OT_add_template_body,)
