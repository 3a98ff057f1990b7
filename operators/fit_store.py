# SPDX-License-Identifier: GPL-3.0-or-later
"""A character's template fit and binding, stored in the .blend and owned by the add-on.

Storage (see docs/topology.md, "Storage"): one **fit object** per character, a mesh of the
Source's topology holding the fitted template, parented to the character (so it follows
it), shown in front of it and hidden until *Show Fit Error*, linked into the collection
"Shape Transfer Fits". Everything is in the character's **local** space: the fit is made
in world space (Z up), then stored as local coordinates, so moving, turning or scaling
the character keeps the fit valid; only a change of its mesh asks for a new fit. The
object carries, as ID properties:

- ``cst_fit`` (also on its mesh): the owner token of the scene's record;
- the template in float64 (``cst_fit_template``; the mesh's own coordinates are its
  float32 copy, for display) and the binding arrays (``core.binding.Binding``: triangles,
  weights, offsets, labels, far, far points); for a pre-posed fit (a character in another
  pose than the Source's) also ``cst_fit_template_pose``, the fit in the template's pose
  (what the solver takes as the Target; the binding stays in the character's pose);
- ``cst_fit_character``, ``cst_fit_template_key``: fingerprints (BLAKE2b) of the
  character's mesh (local coordinates and faces) and of the template (the Source's rest
  mesh, faces and part labels): a fit is reused only while both match; and
  ``cst_fit_rigs`` of the armatures the pre-pose came from (bone names and rest heads);
- ``cst_fit_parts`` (part names, one a line), ``cst_fit_report`` (JSON: ``fit_report``,
  stages, times, far vertices) and the per-vertex fit error as the float attribute
  ``cst_fit_error_mm`` with the colour attribute "Shape Transfer Fit Error".

The scene's ``cst_fits`` record (token -> {"object", "character"}) says which fit
objects are the add-on's: a duplicated fit object is not reused. The character itself
is never written to.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import bpy
import numpy as np

from . import mesh_io

OWNER_PROPERTY = "cst_fit"
#: 'SOURCE' on a Source's fit object (``source_topology``); absent on a Target's.
ROLE_PROPERTY = "cst_fit_role"
FITS_PROPERTY = "cst_fits"
COLLECTION = "Shape Transfer Fits"
ERROR_ATTRIBUTE = "cst_fit_error_mm"
ERROR_COLOURS = "Shape Transfer Fit Error"
#: Fit error (mm, template vertex to the character's surface): green up to GOOD, red from BAD.
GOOD_MM, BAD_MM = 0.5, 5.0
#: Binding fields not stored as arrays: the template is ``cst_fit_template``.
_BINDING_DERIVED = {"template_rest"}


def _digest(*arrays) -> str:
    h = hashlib.blake2b(digest_size=12)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def mesh_fingerprint(obj) -> str:
    """The character's mesh as it is: local coordinates (float32) and faces. Its placement
    (the object's transform) is left out: the fit is stored in local space."""
    mesh = obj.data
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    sizes = np.empty(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("loop_total", sizes)
    corners = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", corners)
    return _digest(co, sizes, corners)


def rig_fingerprint(source, character) -> str:
    """What a pre-pose comes from: the bone names and rest heads of the Source's and the
    character's armatures (``mesh_io.armature_of``), each in its mesh object's local space
    (so moving a character with its rig keeps the fit; a changed rig asks for a new one).
    A mesh without an armature contributes its absence."""
    parts = []
    for obj in (source, character):
        rig = mesh_io.armature_of(obj)
        if rig is None or rig.type != 'ARMATURE':
            parts.append(np.zeros(0, dtype=np.uint8))
            continue
        bones = list(rig.data.bones)
        heads = np.array([tuple(b.head_local) for b in bones], dtype=np.float64).reshape(-1, 3)
        M = np.linalg.inv(np.array(obj.matrix_world, dtype=np.float64)) @ np.array(rig.matrix_world,
                                                                                    dtype=np.float64)
        parts += [np.frombuffer("\n".join(b.name for b in bones).encode(), dtype=np.uint8),
                  np.round(heads @ M[:3, :3].T + M[:3, 3], 5).astype(np.float32)]
    return _digest(*parts)


def template_fingerprint(source, labels, part_names) -> str:
    """The template: the Source's rest mesh (as ``mesh_fingerprint``) and the part of each
    vertex (by name: the order the parts are listed in does not matter)."""
    order = sorted(part_names)
    rank = np.array([order.index(name) for name in part_names], dtype=np.int64)
    return _digest(np.frombuffer(mesh_fingerprint(source).encode(), dtype=np.uint8),
                   rank[np.asarray(labels, dtype=np.int64)],
                   np.frombuffer("\n".join(order).encode(), dtype=np.uint8))


def error_colours(error_mm) -> np.ndarray:
    """(n, 4) RGBA: green up to ``GOOD_MM``, through yellow, red from ``BAD_MM``."""
    e = np.asarray(error_mm, dtype=np.float64)
    t = np.clip((e - GOOD_MM) / (BAD_MM - GOOD_MM), 0.0, 1.0)[:, None]
    green, yellow, red = np.array([0.15, 0.75, 0.25]), np.array([1.0, 0.85, 0.1]), np.array([0.9, 0.05, 0.05])
    rgb = np.where(t < 0.5, (1 - 2 * t) * green + 2 * t * yellow, (2 - 2 * t) * yellow + (2 * t - 1) * red)
    return np.concatenate([rgb, np.ones((len(e), 1))], axis=1).astype(np.float32)


# --- ID property arrays ---------------------------------------------------------------

def _put(idblock, key, array):
    array = np.asarray(array)
    idblock[key] = array.ravel().tolist() if array.size else []


def _get(idblock, key, dtype, width):
    value = idblock.get(key)
    flat = np.asarray(value.to_list() if hasattr(value, "to_list") else list(value or ()), dtype=dtype)
    return flat.reshape(-1, width) if width else flat


# --- records --------------------------------------------------------------------------

def _records(scene, create=False):
    records = scene.get(FITS_PROPERTY)
    if records is None and create:
        scene[FITS_PROPERTY] = {}
        records = scene[FITS_PROPERTY]
    return records


def find_fit_object(scene, character, role='TARGET'):
    """The fit object this scene made for ``character`` and still owns (the record points
    at it, it and its mesh carry the token, it is still the character's child), or None.
    ``role``: 'TARGET' (a Target's fit, the Source's mesh fitted onto it) or 'SOURCE' (a
    Source's fit, ``source_topology``); a fit object without a role is a Target's.
    Cheap: for drawing."""
    if character is None:
        return None
    records = _records(scene)
    if not records:
        return None
    for token, record in records.items():
        obj = record.get("object")
        if (record.get("character") == character and isinstance(obj, bpy.types.Object)
                and obj.get(OWNER_PROPERTY) == token and obj.type == 'MESH'
                and obj.data.get(OWNER_PROPERTY) == token and obj.parent == character
                and obj.get(ROLE_PROPERTY, 'TARGET') == role):
            return obj
    return None


def fit_summary(obj) -> dict:
    """The stored report of a fit object (JSON, see ``store_fit``)."""
    try:
        return json.loads(obj.get("cst_fit_report", "{}"))
    except ValueError:
        return {}


@dataclass
class StoredFit:
    """A fit read back: ``template_local`` (n, 3) the fitted template in the character's
    local space (metres, float64); ``binding`` in the same space; ``part_names``;
    ``report`` (dict); ``object_name``."""

    object_name: str
    template_local: np.ndarray
    binding: object
    part_names: list
    report: dict
    #: (n, 3) the fit in the template's own pose, local space (a pre-posed fit: the character
    #: stands in another pose than the Source's; ``core.template_fit.unpose``), or None
    solve_local: np.ndarray = None

    def template_world(self, character):
        """The fitted template as bound to the character (in the character's pose), world."""
        return mesh_io._to_world(self.template_local, character.matrix_world)

    def solve_world(self, character):
        """The template the solver takes as the Target (world): the fit in the template's
        (the Source's) pose when it was pre-posed, else the fit itself. The binding stays
        the one made in the character's own pose: it is evaluated on the solved template
        (docs/topology.md, "A transfer onto a pre-posed fit")."""
        if self.solve_local is None:
            return self.template_world(character)
        return mesh_io._to_world(self.solve_local, character.matrix_world)

    def character_world(self, character, local_vertices):
        return mesh_io._to_world(local_vertices, character.matrix_world)

    def to_local(self, character, world_vertices):
        m = np.linalg.inv(np.array(character.matrix_world, dtype=np.float64))
        return world_vertices @ m[:3, :3].T + m[:3, 3]

    def drive(self, character, solved_world, character_rest_world, character_polygons, root, ground=0.0,
              template_polygons=None):
        """The character's own vertices (f, m, 3), world metres, for solved templates
        (f, n, 3, world; ``root`` the root part's name): ``core.settle.drive`` -- the binding
        evaluated in the character's local space, the faces it folded repaired there
        (``template_polygons``: the Source's, for telling the template's own folds), then
        settled on the character's own surface in world space (vertices pushed out of other
        parts and above ``ground``) -- the solver keeps apart only the template's vertices.
        Returns (vertices, deepest_mm: the deepest penetration found before settling, over
        the frames; folds: the most faces a frame had folded by the binding, before repair;
        folds_left: the most after). All frames in memory: a long bake drives them one at a
        time with ``driver`` instead."""
        one = self.driver(character, character_rest_world, character_polygons, root, ground, template_polygons)
        out = np.empty((len(solved_world), len(character_rest_world), 3), dtype=np.float64)
        for i, vertices in enumerate(solved_world):
            out[i] = one(vertices)
        return out, one.deepest_mm, one.folds, one.folds_left

    def driver(self, character, character_rest_world, character_polygons, root, ground=0.0,
               template_polygons=None):
        """``drive`` one frame at a time: a ``CharacterDriver`` whose call maps one solved
        template (n, 3, world) to the character's vertices (m, 3, world), the same numbers
        as ``drive``; it keeps the worst of the frames it drove (deepest_mm, folds,
        folds_left)."""
        from ..core import binding, settle
        from ..core.parts import part_layout
        settler = settle.Settler(
            part_layout(character_polygons, binding.parts_of(self.binding, self.part_names), root),
            character_rest_world, character_polygons, ground=ground)
        return CharacterDriver(self, character, settler, self.to_local(character, np.asarray(
            character_rest_world, dtype=np.float64)), character_polygons, template_polygons)


class CharacterDriver:
    """One frame of ``StoredFit.drive`` per call (see there); a bake holds no driven frame."""

    def __init__(self, fit, character, settler, rest_local, character_polygons, template_polygons):
        self.fit, self.character, self.settler = fit, character, settler
        self.rest_local, self.character_polygons, self.template_polygons = \
            rest_local, character_polygons, template_polygons
        self.matrix = np.array(character.matrix_world, dtype=np.float64)
        self.deepest_mm, self.folds, self.folds_left = 0.0, 0, 0

    def __call__(self, vertices):
        from ..core import settle
        out, rep = settle.drive(self.fit.binding, self.fit.to_local(self.character, vertices), self.settler,
                                self.rest_local, self.character_polygons, self.template_polygons,
                                matrix=self.matrix)
        self.deepest_mm = max(self.deepest_mm, rep.deepest_mm)
        self.folds, self.folds_left = max(self.folds, rep.folds), max(self.folds_left, rep.folds_left)
        return out


def stale_reason(obj, character, template_key, source=None) -> str | None:
    """Why the stored fit cannot be used for ``character`` with this template, or None.
    With ``source``: also when the armatures the pre-pose came from changed
    (``rig_fingerprint``; a fit stored before it was recorded is not asked about it)."""
    if obj.get("cst_fit_character") != mesh_fingerprint(character):
        return f"the mesh of '{character.name}' changed since its template fit"
    if obj.get("cst_fit_template_key") != template_key:
        return "the Source's rest mesh or its parts changed since the template fit"
    if source is not None and "cst_fit_rigs" in obj and obj["cst_fit_rigs"] != rig_fingerprint(source, character):
        return f"the armature of '{character.name}' or of the Source changed since its template fit"
    return None


def _binding_arrays(binding):
    """The binding's array fields (every public dataclass field but the template itself)."""
    import dataclasses

    return {f.name: np.asarray(getattr(binding, f.name)) for f in dataclasses.fields(binding)
            if not f.name.startswith("_") and f.name not in _BINDING_DERIVED}


def load_fit(obj, template_polygons) -> StoredFit:
    """Read a fit object back into a StoredFit (the binding ready to evaluate).
    ``template_polygons``: the Source's (checked against the stored triangles)."""
    from ..core import binding as bn
    from ..core.mesh import triangulate

    meta = json.loads(obj.get("cst_binding_meta", "{}"))
    arrays = {}
    for name, (dtype, shape) in meta.items():
        flat = _get(obj, f"cst_binding_{name}", np.float64 if dtype.startswith("float") else np.int64, 0)
        arrays[name] = flat.astype(dtype).reshape(shape)
    template = _get(obj, "cst_fit_template", np.float64, 3)
    if not np.array_equal(arrays.get("template_triangles"), triangulate(template_polygons)):
        raise mesh_io.MeshInputError(f"the template fit '{obj.name}' was made on other Source faces: "
                                     "press Fit Template again")
    part_names = [p for p in obj.get("cst_fit_parts", "").split("\n") if p]
    binding = bn.Binding(template_rest=template, **arrays)
    solve = _get(obj, "cst_fit_template_pose", np.float64, 3) if "cst_fit_template_pose" in obj else None
    if solve is not None and solve.shape != template.shape:
        raise mesh_io.MeshInputError(f"the template fit '{obj.name}' is damaged (its template-pose copy has "
                                     f"{len(solve)} vertices, the fit {len(template)}): press Fit Template again")
    return StoredFit(object_name=obj.name, template_local=template, binding=binding, part_names=part_names,
                     report=fit_summary(obj), solve_local=solve)


def _collection(scene):
    coll = bpy.data.collections.get(COLLECTION)
    if coll is None:
        coll = bpy.data.collections.new(COLLECTION)
    if scene.collection.children.get(coll.name) is None and coll not in scene.collection.children_recursive:
        scene.collection.children.link(coll)
    return coll


def store_fit(scene, character, source, template_local, binding, part_names, report, error_mm,
              template_key, character_key, template_pose=None, rig_key=None, role='TARGET'):
    """Create or replace the fit object of ``character`` (see the module docstring); returns it.
    ``template_local`` (n, 3) and ``binding``: in the character's local space; ``error_mm``
    (n,) per template vertex; ``report``: JSON-able dict. ``source``: the object whose mesh
    is the template's topology (the Source; for ``role`` 'SOURCE' the Target).
    ``template_pose``: (n, 3) local, the fit in the template's pose for a pre-posed fit
    (``cst_fit_template_pose``; the solver's Target), None without one; ``rig_key``:
    ``rig_fingerprint`` (``cst_fit_rigs``)."""
    import uuid

    mesh = bpy.data.meshes.new_from_object(source, preserve_all_data_layers=False)
    if len(mesh.vertices) != len(template_local):
        bpy.data.meshes.remove(mesh)
        raise mesh_io.MeshInputError(f"Source '{source.name}' changed during the fit")
    for key in list(mesh.keys()):
        del mesh[key]
    mesh.vertices.foreach_set("co", np.asarray(template_local, dtype=np.float32).ravel())
    obj = find_fit_object(scene, character, role)
    if obj is None:
        token = uuid.uuid4().hex
        obj = bpy.data.objects.new(f"{character.name} {'source ' if role == 'SOURCE' else ''}template fit", mesh)
        _collection(scene).objects.link(obj)
        obj[OWNER_PROPERTY] = token
        if role != 'TARGET':
            obj[ROLE_PROPERTY] = role
        _records(scene, create=True)[token] = {"object": obj, "character": character}
    else:
        token = obj[OWNER_PROPERTY]
        old = obj.data
        obj.data = mesh
        if old.users == 0 and old.get(OWNER_PROPERTY) == token:
            bpy.data.meshes.remove(old)
    mesh[OWNER_PROPERTY] = token
    mesh.name = obj.name
    obj.parent = character
    obj.matrix_parent_inverse.identity()
    obj.matrix_basis.identity()
    obj.show_in_front = True
    obj.hide_viewport = True
    obj.hide_render = True
    obj.hide_select = True
    _put(obj, "cst_fit_template", template_local)
    if template_pose is not None:
        _put(obj, "cst_fit_template_pose", template_pose)
    elif "cst_fit_template_pose" in obj:
        del obj["cst_fit_template_pose"]
    if rig_key is not None:
        obj["cst_fit_rigs"] = rig_key
    meta = {}
    for name, array in _binding_arrays(binding).items():
        meta[name] = [str(array.dtype), list(array.shape)]
        _put(obj, f"cst_binding_{name}", array.astype(np.float64 if array.dtype.kind == "f" else np.int64))
    obj["cst_binding_meta"] = json.dumps(meta)
    obj["cst_fit_parts"] = "\n".join(part_names)
    obj["cst_fit_character"] = character_key
    obj["cst_fit_template_key"] = template_key
    obj["cst_fit_report"] = json.dumps(report)
    error = np.asarray(error_mm, dtype=np.float32)
    mesh.attributes.new(ERROR_ATTRIBUTE, 'FLOAT', 'POINT').data.foreach_set("value", error)
    colours = mesh.color_attributes.new(ERROR_COLOURS, 'FLOAT_COLOR', 'POINT')
    colours.data.foreach_set("color", error_colours(error).ravel())
    mesh.color_attributes.active_color = colours
    mesh.update()
    return obj


#: Modifiers of the character not copied onto its result: they deform by its rig or its
#: own shape, which the result's shape keys already hold.
SKIPPED_MODIFIERS = {'ARMATURE', 'SHRINKWRAP', 'SURFACE_DEFORM', 'MESH_DEFORM', 'LATTICE', 'HOOK',
                     'CORRECTIVE_SMOOTH', 'LAPLACIANDEFORM'}


def copy_modifiers(character, result):
    """Give the result the character's modifiers (Subdivision, Solidify, ...: their settings
    copied property by property) except the deforming ones (``SKIPPED_MODIFIERS``); the
    result's earlier modifiers are replaced. Returns the names copied."""
    result.modifiers.clear()
    copied = []
    for source in character.modifiers:
        if source.type in SKIPPED_MODIFIERS:
            continue
        new = result.modifiers.new(source.name, source.type)
        for prop in source.bl_rna.properties:
            if prop.is_readonly or prop.identifier in {"name", "type", "rna_type", "persistent_uid", "is_active"}:
                continue
            try:
                setattr(new, prop.identifier, getattr(source, prop.identifier))
            except (AttributeError, TypeError, ValueError):
                pass  # a property this modifier type does not take as given
        copied.append(new.name)
    return copied


def far_line(count) -> str:
    """'12 far vertices follow their part rigidly' (character vertices beyond the binding's reach)."""
    return f"{mesh_io.plural(int(count), 'far vertex', 'far vertices')} {'follows' if count == 1 else 'follow'} " \
           "their part rigidly"
