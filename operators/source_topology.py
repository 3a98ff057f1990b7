# SPDX-License-Identifier: GPL-3.0-or-later
"""A Source of another topology (issue #13, item 5; docs/topology.md, "A Source of another
topology in Blender").

The solver needs Source, Posed Source and Target in one topology. When the Source (and its
Posed Source: the same mesh animated by its armature, or a posed copy of it) has a mesh of
its own, the **Target's mesh is the template**: *Fit Template* with ``role='SOURCE'`` fits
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
"""

from __future__ import annotations

from dataclasses import dataclass

import bpy
import numpy as np

from . import fit_store, mesh_io
from .common import part_labels, plural, settings_of
from .jobs import FitStepJob

ROLE = 'SOURCE'
#: A part whose mean fit distance exceeds this (mm) makes the fit's report a warning (as a Target's).
FIT_LIMIT_MM = 1.5


def fit_object(settings, scene=None):
    """The add-on's stored template fit of the Source (role 'SOURCE'), or None. Cheap."""
    if settings is None or settings.source is None:
        return None
    return fit_store.find_fit_object(scene or bpy.context.scene, settings.source, ROLE)


def applies(settings, scene=None) -> bool:
    """Cheap (for drawing): the Source has a template fit and the Target another vertex
    count than the Source: the transfer goes through the Source's fit."""
    source, target = settings.source, settings.target
    return (source is not None and target is not None and source.type == 'MESH' and target.type == 'MESH'
            and len(source.data.vertices) != len(target.data.vertices)
            and fit_object(settings, scene) is not None)


def count_problems(settings, counts):
    """Vertex-count problems when the Source has a template fit (None when it has none):
    the Posed Source must have the Source's count, the Target the template's. Cheap."""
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


def stale_reason(obj, source, key) -> str | None:
    """Why the stored fit cannot be used for ``source`` with this template, or None."""
    if obj.get("cst_fit_character") != fit_store.mesh_fingerprint(source):
        return f"the mesh of Source '{source.name}' changed since its template fit"
    if obj.get("cst_fit_template_key") != key:
        return "the Target's faces or the parts changed since the Source's template fit"
    return None


def template_parts(settings, template):
    """(parts, root) of the template (the Target): its vertex groups named as the chosen
    parts, checked (every vertex in one part, connected to the root, one piece each)."""
    from .common import chosen_parts

    names = chosen_parts(settings)
    root = settings.root_part
    if not names:
        raise mesh_io.MeshInputError(
            "no parts chosen: pick the body parts (Segmentation); for a Source of another topology they are "
            f"read from the vertex groups of the Target '{template.name}' (the template)")
    missing = [name for name in names if template.vertex_groups.get(name) is None]
    if missing:
        raise mesh_io.MeshInputError(
            f"Target '{template.name}' is the template of the Source's fit but has no vertex group "
            f"{', '.join(repr(m) for m in missing[:5])}{' …' if len(missing) > 5 else ''} "
            f"({len(missing)} of the {len(names)} chosen parts): the template needs the parts as vertex groups")
    parts = mesh_io.parts_from_vertex_groups(template, names)
    report = mesh_io.partition_report(len(template.data.vertices), parts, mesh_io.edges(template),
                                      root if root in parts else None)
    if not report.ok:
        raise mesh_io.MeshInputError(f"the parts on Target '{template.name}' (the template): "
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

    def template_world(self):
        return mesh_io._to_world(self.template_local, self.matrix)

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
    return StoredSourceFit(object_name=obj.name, source_name=source.name, template_local=template,
                           binding=binding, matrix=np.array(source.matrix_world, dtype=np.float64),
                           part_names=[p for p in obj.get("cst_fit_parts", "").split("\n") if p],
                           report=fit_store.fit_summary(obj))


def gather(settings):
    """``common.Inputs`` for a Source with a template fit: ``source_rest`` the fitted template
    (world), ``polygons`` and ``parts`` the template's (the Target's), ``source_fit`` the
    stored fit (``Inputs.drive_posed`` drives it with each posed frame). Reads only; raises
    ``MeshInputError`` naming the objects and counts."""
    from .common import Inputs, input_problems, topology_problems

    problems = input_problems(settings)
    if problems:
        raise mesh_io.MeshInputError("; ".join(problems))
    source, posed, target = settings.source, settings.posed_source, settings.target
    problems = topology_problems(settings, mesh_io.polygons(source), targets=False)
    if problems:
        raise mesh_io.MeshInputError("; ".join(problems))
    parts, root = template_parts(settings, target)
    names, labels = part_labels(parts)
    obj = fit_object(settings)
    reason = stale_reason(obj, source, template_key(target, labels, names))
    if reason is not None:
        raise mesh_io.MeshInputError(f"{reason}: press Fit Template › Source again")
    fit = load(obj, source)
    return Inputs(source=source, posed_source=posed, target=target,
                  source_rest=mesh_io.check_coordinates(source, fit.template_world(), "its template fit"),
                  target_rest=mesh_io.rest_vertices(target), polygons=mesh_io.polygons(target), parts=parts,
                  root=root, target_axes=mesh_io.object_rotation(target), source_fit=fit)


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
    return [f"Source: {plural(len(fit.binding.template_rest), 'vertex', 'vertices')} of '{fit.source_name}' "
            f"carried through its template fit ({plural(len(fit.template_local), 'template vertex', 'template vertices')}"
            f", {plural(int(rep.get('far_vertices', 0)), 'far vertex', 'far vertices')} following their part)",
            f"Source fit: {rep.get('text', 'no fit report')}; template to Source mean "
            f"{rep.get('mean_template_mm', float('nan')):.2f} mm, largest {rep.get('max_template_mm', float('nan')):.1f} mm"]


# --- the fit --------------------------------------------------------------------------------

def compute_source_fit(template_rest, template_polygons, labels, part_names, source_rest, source_polygons,
                       matrix, progress=None):
    """Fit the template onto the Source, bind it to the Source's surface and measure (no
    Blender data: a worker thread, the batch). World inputs (metres, Z up): the template
    (the Target's rest, polygons, (n,) labels, part names), the Source (rest, polygons, its
    4x4 world ``matrix``). Returns (template in the Source's local space (n, 3), the binding
    in that space, a JSON-able summary, (n,) each template vertex's distance to the Source's
    surface, mm)."""
    from ..core import source_fit, template_fit
    from ..core.mesh import triangulate

    fitted = source_fit.fit_source(template_rest, template_polygons, labels, source_rest, source_polygons,
                                   matrix=matrix, progress=progress)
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
               "role": ROLE, "prepose": "fitted without pre-pose (a Source's fit takes no landmarks yet)",
               "surface_mm": template_fit.fit_distance(fit.vertices, triangulate(template_polygons),
                                                       source_rest, triangulate(source_polygons))["mean_mm"]}
    return fitted.template_rest, fitted.binding, summary, error_mm


def store(scene, source, template, output, part_names, key):
    """Store ``compute_source_fit``'s output as the Source's fit object (its mesh a copy of
    the template's, parented to the Source, role 'SOURCE'); returns it."""
    template_local, bound, summary, error_mm = output
    return fit_store.store_fit(scene, source, template, template_local, bound, part_names, summary,
                               error_mm, key, fit_store.mesh_fingerprint(source), role=ROLE)


class SourceFitJob(FitStepJob):
    """*Fit Template › Source*: fit the Target's mesh (the template) onto the Source in a
    worker thread, store on the main thread (``fit.FitJob``'s machinery: progress, Esc
    stores nothing). A current fit is reused without fitting."""

    def __init__(self, context, force=False):
        super().__init__(context, ())
        settings = settings_of(context)
        missing = [role for role, obj in (("Source", settings.source), ("Target", settings.target)) if obj is None]
        if missing:
            raise mesh_io.MeshInputError(f"{' and '.join(missing)} not set")
        source, template = settings.source, settings.target
        for role, obj in (("Source", source), ("Target", template)):
            if obj.type != 'MESH':
                raise mesh_io.MeshInputError(f"{role} '{obj.name}' is not a mesh")
            if mesh_io.has_negative_scale(obj):
                raise mesh_io.MeshInputError(f"{role} '{obj.name}' has a negative scale: apply it first")
        if len(source.data.vertices) == len(template.data.vertices):
            raise mesh_io.MeshInputError(
                f"Source '{source.name}' has the Target's {len(template.data.vertices)} vertices: it needs no "
                "template fit (the transfer uses it directly)")
        self.parts, self.root = template_parts(settings, template)
        self.part_names, self.labels = part_labels(self.parts)
        self.template_key = template_key(template, self.labels, self.part_names)
        self.source_name, self.character_name, self.template_name = source.name, source.name, template.name
        existing = fit_store.find_fit_object(context.scene, source, ROLE)
        self.reused = (not force and existing is not None
                       and stale_reason(existing, source, self.template_key) is None)
        if not self.reused:
            self.template_rest = mesh_io.rest_vertices(template)
            self.template_polygons = mesh_io.polygons(template)
            self.source_rest = mesh_io.rest_vertices(source)
            self.source_polygons = mesh_io.polygons(source)
            self.matrix = np.array(source.matrix_world, dtype=np.float64)
        self.fitting = f"the template '{self.template_name}' onto Source '{self.source_name}'"
        self.start_progress(self.reused)

    def work(self):
        self.output = compute_source_fit(self.template_rest, self.template_polygons, self.labels, self.part_names,
                                         self.source_rest, self.source_polygons, self.matrix, self.progress)

    def write(self, scene):
        objects = bpy.data.objects
        source, template = objects.get(self.source_name), objects.get(self.template_name)
        if source is None or template is None:
            raise mesh_io.MeshInputError(f"'{self.source_name}' or '{self.template_name}' disappeared during the fit")
        obj = store(scene, source, template, self.output, self.part_names, self.template_key)
        summary = self.output[2]
        self.bad = bool(summary["bad"])
        self.message = (f"'{obj.name}': {summary['text']}; "
                        f"{plural(int(summary['far_vertices']), 'template vertex', 'template vertices')} far from "
                        f"the Source follow their part; template '{self.template_name}'; {summary['seconds']:.0f} s")
