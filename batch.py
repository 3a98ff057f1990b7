# SPDX-License-Identifier: GPL-3.0-or-later
"""Headless batch: retarget a pose or a frame range of a source character onto a target.

Runs both ways (arguments after ``--`` if there is one, else all arguments):

    blender --background scene.blend --python <extension folder>/batch.py -- [options]
    python batch.py scene.blend [options]          (with the PyPI ``bpy`` module)

Writes the scene with the result object (one shape key per frame) as ``--output``,
a JSON report (metrics, timings, energies, settings, versions) next to it, and on
request an Alembic file. Every output is written to a temporary name and renamed
only when everything succeeded: a failed run leaves no half-written file.

Frame ranges are farmable: run ``--frames A:B --overlap W --chunk part.npz`` per
machine, then ``--merge part1.npz part2.npz ...`` once (see docs/batch.md), or let a farm
manager do it: ``--write-job openjd DIR`` writes an Open Job Description job bundle
(docs/farm.md).
Exit codes: 0 done, 1 bad input or failed run, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import importlib
import importlib.util
import json
import os
import pathlib
import platform
import sys
import time
import traceback
import types

import bpy
import numpy as np

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
IMPORTERS = {  # file suffix -> Blender's own importer
    ".obj": ("wm", "obj_import"),
    ".fbx": ("import_scene", "fbx"),
    ".glb": ("import_scene", "gltf"),
    ".gltf": ("import_scene", "gltf"),
}


class BatchError(Exception):
    """Bad input or arguments: reported as one line, no traceback."""

    def __init__(self, message, code=EXIT_FAILED):
        super().__init__(message)
        self.code = code


class _HelpShown(Exception):
    pass


@dataclasses.dataclass
class _FramePairs:
    """One contact group's pairs at one frame (what the metrics need)."""
    pairs: np.ndarray
    keep: bool
    is_ground: bool
    parts: tuple = ()

    def __len__(self):
        return len(self.pairs)


# --- the package this file belongs to --------------------------------------------------

def _package_dir() -> pathlib.Path:
    return pathlib.Path(os.path.abspath(__file__)).parent


def load_package():
    """The extension package this file sits in: the already imported one when Blender has
    the extension enabled, else imported from this folder under the folder's name."""
    here = _package_dir()
    init = here / "__init__.py"
    for module in list(sys.modules.values()):
        f = getattr(module, "__file__", None)
        if f and os.path.basename(f) == "__init__.py" and os.path.exists(f) and os.path.samefile(f, init):
            return module
    name = here.name if here.name.isidentifier() else "shape_transfer_package"
    if name in sys.modules:
        name = f"_batch_{name}"
    spec = importlib.util.spec_from_file_location(name, here / "__init__.py",
                                                  submodule_search_locations=[str(here)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


# --- arguments -----------------------------------------------------------------------------

class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise BatchError(f"{message} (see --help)", EXIT_USAGE)

    def exit(self, status=0, message=None):
        if message:
            print(message, file=sys.stderr, end="")
        raise _HelpShown()


def _settings_fields(core):
    hints = {}
    for f in dataclasses.fields(core.Settings):
        kind = f.type if isinstance(f.type, type) else {"float": float, "int": int, "str": str,
                                                         "bool": bool}.get(str(f.type), str)
        if kind is not bool and f.default is not None and not isinstance(f.default, kind):
            kind = type(f.default)
        hints[f.name] = (kind, f.default)
    return hints


ANIMATION_SKIP = {"source_rest", "source_frames", "target_rest", "polygons", "parts", "root",
                  "settings", "contacts", "progress", "never_attract", "keep_unfiltered"}


def _animation_options(core):
    """transfer_animation's own keyword options (filter, warm start, pins, ...) with defaults."""
    import inspect
    out = {}
    for name, prm in inspect.signature(core.transfer_animation).parameters.items():
        if name in ANIMATION_SKIP or prm.default is inspect.Parameter.empty:
            continue
        if isinstance(prm.default, (bool, int, float, str)):
            out[name] = (type(prm.default), prm.default)
    return out


def build_parser(core) -> argparse.ArgumentParser:
    ap = _Parser(prog="batch.py", description=__doc__.split("\n\n")[0],
                 formatter_class=argparse.RawDescriptionHelpFormatter,
                 epilog="Part pairs are written A:B (e.g. hand.L:belly, foot.L:ground); * and ? "
                        "match like file names. Later --keep/--drop rules win.")
    ap.add_argument("scene", nargs="?", help=".blend file to open (with a Blender binary, the "
                    "file given before --python is used when omitted)")
    g = ap.add_argument_group("objects")
    g.add_argument("--source", help="source object in the standard pose")
    g.add_argument("--posed-source", help="posed source object (default: the source itself, "
                   "evaluated through its armature/modifiers)")
    g.add_argument("--target", help="target object in the standard pose")
    for role in ("source", "posed-source", "target"):
        g.add_argument(f"--import-{role}", metavar="FILE",
                       help=f"import the {role.replace('-', ' ')} from an OBJ, FBX or glTF file")
    g.add_argument("--fit", action="store_true",
                   help="the target has another topology (its own vertex count): fit the source's mesh "
                        "onto it, or reuse the fit stored in the scene, and write the result on the "
                        "target's own mesh; the fit is saved in the output .blend (docs/topology.md)")
    g.add_argument("--fit-source", action="store_true",
                   help="the source (and posed source) has another topology: fit the target's mesh, with "
                        "the parts as its vertex groups, onto the source, or reuse the fit stored in the "
                        "scene; each posed frame drives the fitted template (docs/topology.md)")
    g.add_argument("--template", metavar="NAME",
                   help="with --fit and --fit-source (the source and the target both have other "
                        "topologies): the mesh object, of a third topology with the parts as vertex groups, "
                        "fitted onto each (default: the scene's Template, else the shipped average body, "
                        "added to the scene)")
    g.add_argument("--motion", metavar="CLIP.bvh",
                   help="first load this BVH clip onto the posed source's armature (Load Motion: "
                        "bone names mapped by preset, scaled, resampled to the scene's rate, "
                        "grounded; the scene's frame range becomes the clip's)")
    g = ap.add_argument_group("parts")
    g.add_argument("--parts", help="comma-separated vertex groups that are the parts "
                   "(default: the 17 standard part names found on the parts object)")
    g.add_argument("--parts-from", metavar="OBJECT",
                   help="object whose vertex groups hold the parts (default: the source)")
    g.add_argument("--segmentation", metavar="PRESET",
                   help="parts from the source's armature weights: AUTO, MPFB, MIXAMO, SMPL or GENERIC")
    g.add_argument("--root", help="root part (default: hips, or the preset's root)")
    g = ap.add_argument_group("frames")
    g.add_argument("--frame", type=int, help="one frame (default: the scene's current frame)")
    g.add_argument("--frames", metavar="A:B", help="inclusive frame range, written as shape keys "
                   "(A-B works too, as a farm manager hands chunks over; with --merge: the range "
                   "the chunks must cover)")
    g.add_argument("--overlap", type=int, default=0, metavar="W",
                   help="also solve W frames before A and after B (not written): warm start and "
                        "temporal filter of a chunk then match a single run (docs/batch.md)")
    g = ap.add_argument_group("contacts")
    g.add_argument("--keep", action="append", default=[], metavar="A:B", help="keep contact groups of this part pair")
    g.add_argument("--drop", action="append", default=[], metavar="A:B", help="drop contact groups of this part pair")
    g.add_argument("--keep-shape-driven", action="store_true",
                   help="keep contacts that already exist in the standard pose (dropped by default)")
    g = ap.add_argument_group("solver settings (core.Settings; defaults from the paper)")
    for name, (kind, default) in _settings_fields(core).items():
        opt = "--" + name.replace("_", "-")
        if kind is bool:
            g.add_argument(opt, dest=f"setting_{name}", action=argparse.BooleanOptionalAction,
                           default=None, help=f"default {default}")
        else:
            g.add_argument(opt, dest=f"setting_{name}", type=kind, default=None, metavar=kind.__name__.upper(),
                           help=f"default {default}")
    options = _animation_options(core)
    if options:
        g = ap.add_argument_group("animation (core.transfer_animation, used for --frames ranges)")
        for name, (kind, default) in options.items():
            opt = "--" + name.replace("_", "-")
            if kind is bool:
                g.add_argument(opt, dest=f"anim_{name}", action=argparse.BooleanOptionalAction,
                               default=None, help=f"default {default}")
            else:
                g.add_argument(opt, dest=f"anim_{name}", type=kind, default=None,
                               metavar=kind.__name__.upper(), help=f"default {default}")
    g.add_argument("--rigs", action=argparse.BooleanOptionalAction, default=None,
                   help="turn the limbs about the joints of the source's and the target's armatures when "
                        "both have one (default; --no-rigs: about the parts' seams, rigging-free)")
    g.add_argument("--per-frame", action="store_true",
                   help="solve every frame on its own with transfer_pose (no warm start, no filter)")
    g = ap.add_argument_group("output")
    g.add_argument("--output", help="result .blend (the scene plus the result object)")
    g.add_argument("--report", help="JSON report (default: the output with .json)")
    g.add_argument("--alembic", metavar="FILE.abc", help="also export the result as Alembic")
    g.add_argument("--chunk", metavar="FILE.npz", help="also save this chunk's frames for --merge")
    g.add_argument("--merge", nargs="+", metavar="FILE.npz",
                   help="merge chunks (from --chunk) into one result; needs the scene and --target")
    g.add_argument("--merge-manifest", metavar="FILE",
                   help="merge the chunks listed in this file (one path a line, relative to the file)")
    g = ap.add_argument_group("farm (docs/farm.md)")
    g.add_argument("--write-job", nargs=2, metavar=("FORMAT", "DIR"),
                   help="write a farm job for these arguments instead of running: FORMAT openjd "
                        "(job bundle: template.yaml + parameter_values.yaml)")
    g.add_argument("--chunk-size", type=int, default=10, metavar="N",
                   help="most frames a farm task solves (balanced down to equal chunks; default 10)")
    g.add_argument("--runner", choices=("blender", "python"), default="blender",
                   help="how the job runs the batch by default: a Blender binary or the bpy "
                        "module's Python (a job parameter; default blender)")
    g.add_argument("--result-name", help="name of the result object")
    g.add_argument("--no-metrics", action="store_true", help="skip the per-frame quality metrics")
    g.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    g.add_argument("--debug", action="store_true", help="show tracebacks of unexpected errors")
    return ap


def script_arguments(argv=None):
    """Arguments after ``--`` (a Blender binary's own arguments come before it), else argv[1:]."""
    argv = list(sys.argv if argv is None else argv)
    if "--" in argv:
        return argv[argv.index("--") + 1:]
    return argv[1:]


def parse_frames(text):
    """An inclusive frame range 'A:B' or 'A-B' (how OpenJD hands a chunk over; 'A' alone is
    one frame; frames may be negative: '-5:-1', '-5--1') -> (A, B)."""
    import re
    m = re.fullmatch(r"\s*(-?\d+)\s*(?:[:-]\s*(-?\d+)\s*)?", text or "")
    if not m:
        raise BatchError(f"--frames must look like A:B or A-B (inclusive), got '{text}'", EXIT_USAGE)
    lo = int(m.group(1))
    hi = lo if m.group(2) is None else int(m.group(2))
    if hi < lo:
        raise BatchError(f"--frames {text} is an empty range", EXIT_USAGE)
    return lo, hi


def _as_module(bpy):
    """True when running as the PyPI bpy module, not inside a Blender binary
    (``bpy.app.module`` exists from Blender 4.4 on; the module has no binary path)."""
    return getattr(bpy.app, "module", not bpy.app.binary_path)


# --- the run -----------------------------------------------------------------------------------

class Batch:
    def __init__(self, args, pkg):
        self.args = args
        self.pkg = pkg
        self.core = importlib.import_module(pkg.__name__ + ".core")
        self.mesh_io = importlib.import_module(pkg.__name__ + ".operators.mesh_io")
        self.solver_ui = importlib.import_module(pkg.__name__ + ".operators.solver")   # the time-left wording
        self.metrics = importlib.import_module(pkg.__name__ + ".core.metrics")
        self.body_data = importlib.import_module(pkg.__name__ + ".core.body_data")
        self.farm_chunks = importlib.import_module(pkg.__name__ + ".farm.chunks")
        self.t0 = time.perf_counter()
        self.timings = {}
        self.template = None   # --fit with --fit-source: the template of both fits (``both_objects``)

    def log(self, msg):
        if not self.args.quiet:
            print(f"batch: {msg}", file=sys.stderr, flush=True)

    # inputs
    def open_scene(self):
        a = self.args
        if a.scene:
            path = pathlib.Path(a.scene)
            if not path.is_file():
                raise BatchError(f"scene file '{a.scene}' does not exist")
            current = bpy.data.filepath
            if not current or not os.path.samefile(current, path):
                try:
                    bpy.ops.wm.open_mainfile(filepath=str(path.resolve()), load_ui=False)
                except RuntimeError as exc:
                    raise BatchError(f"cannot open '{a.scene}': {str(exc).strip().splitlines()[-1]}")
        elif _as_module(bpy) and not any((a.import_source, a.import_target)):
            raise BatchError("give a scene .blend or --import-source/--import-target files", EXIT_USAGE)

    def import_mesh(self, path, role):
        path = pathlib.Path(path)
        if not path.is_file():
            raise BatchError(f"{role} file '{path}' does not exist")
        op = IMPORTERS.get(path.suffix.lower())
        if op is None:
            raise BatchError(f"{role} file '{path.name}': unsupported format "
                             f"(use {', '.join(sorted(IMPORTERS))})")
        before = set(bpy.data.objects)
        try:
            getattr(getattr(bpy.ops, op[0]), op[1])(filepath=str(path.resolve()))
        except (RuntimeError, AttributeError) as exc:
            raise BatchError(f"importing {role} '{path.name}' failed: {str(exc).strip().splitlines()[-1]}")
        meshes = [o for o in bpy.data.objects if o not in before and o.type == 'MESH']
        if len(meshes) != 1:
            raise BatchError(f"{role} file '{path.name}' holds {len(meshes)} mesh objects"
                             + (f" ({', '.join(o.name for o in meshes)})" if meshes else "")
                             + "; it must hold exactly one")
        return meshes[0]

    def load_motion(self, posed):
        """--motion: the clip onto the posed source's armature (operators.motion.load_motion)."""
        motion = importlib.import_module(self.pkg.__name__ + ".operators.motion")
        if not pathlib.Path(self.args.motion).is_file():
            raise BatchError(f"--motion: no file '{self.args.motion}'")
        try:
            out = motion.load_motion(bpy.context, posed, self.args.motion)
        except motion.MotionError as error:
            raise BatchError(f"--motion: {error}")
        start, end = out["frames"]
        self.log(f"motion '{out['clip'].name}' on '{out['armature'].name}': frames {start}..{end}, "
                 f"{len(out['map'])} of {len(out['clip'].joints)} joints mapped"
                 + (f", not used: {', '.join(out['map'].unknown)}" if out["map"].unknown else ""))
        for warning in out["warnings"]:
            self.log(f"warning: {warning}")

    def objects(self):
        a = self.args
        found = {}
        for role, name, file in (("source", a.source, a.import_source),
                                 ("posed source", a.posed_source, a.import_posed_source),
                                 ("target", a.target, a.import_target)):
            if name and file:
                raise BatchError(f"give either --{role.replace(' ', '-')} or --import-"
                                 f"{role.replace(' ', '-')}, not both", EXIT_USAGE)
            if file:
                found[role] = self.import_mesh(file, role)
            elif name:
                obj = bpy.data.objects.get(name)
                if obj is None:
                    meshes = sorted(o.name for o in bpy.data.objects if o.type == 'MESH')
                    raise BatchError(f"no object named '{name}' (the {role}) in the scene; meshes: "
                                     + (", ".join(meshes[:12]) or "none"))
                if obj.type != 'MESH':
                    raise BatchError(f"{role} '{name}' is a {obj.type.lower()}, not a mesh")
                found[role] = obj
        for role in ("source", "target"):
            if role not in found:
                raise BatchError(f"no {role}: give --{role} NAME or --import-{role} FILE", EXIT_USAGE)
        found.setdefault("posed source", found["source"])
        counts = {role: len(o.data.vertices) for role, o in found.items()}
        self.template = None
        if a.fit and a.fit_source:   # both of other topologies: a third mesh is the template of both fits
            return self.both_objects(found, counts)
        self.other_topology = counts["target"] != counts["source"] and counts["posed source"] == counts["source"]
        if a.fit_source and counts["target"] == counts["source"]:
            raise BatchError(f"--fit-source: source '{found['source'].name}' has the target's {counts['source']} "
                             "vertices: it needs no template fit (leave out --fit-source)")
        self.other_source = bool(a.fit_source and self.other_topology)
        if self.other_source:
            self.other_topology = False   # the target is the template: not fitted
        if len(set(counts.values())) > 1 and not (self.other_topology and a.fit) and not self.other_source:
            raise BatchError("vertex counts differ: " + ", ".join(
                f"{role} '{found[role].name}' has {n}" for role, n in counts.items())
                + (": the target has another topology, give --fit to drive it through a fitted template "
                   "(or --fit-source when the source has another topology)" if self.other_topology else ""))
        for role, obj in found.items():
            if self.mesh_io.has_negative_scale(obj):
                raise BatchError(f"{role} '{obj.name}' has a negative scale: apply it first")
        # the same faces (in any order), not only the same counts (docs/inputs.md, "Topology check")
        polygons = self.mesh_io.polygons(found["source"])
        for role in ("posed source", "target"):
            obj = found[role]
            if obj != found["source"] and not (role == "target" and (self.other_topology or self.other_source)):
                diff = self.core.face_sets.polygon_difference(
                    polygons, self.mesh_io.polygons(obj), f"source '{found['source'].name}'", f"{role} '{obj.name}'")
                if diff is not None:
                    raise BatchError(f"{role} '{obj.name}' and source '{found['source'].name}' have different "
                                     f"faces ({diff}): they must share one topology")
        return found["source"], found["posed source"], found["target"]

    def both_objects(self, found, counts):
        """--fit with --fit-source: the template (``--template``, the scene's Template, else the
        shipped average body added to the scene) of another vertex count than the source's and
        the target's; the posed source of the source's."""
        a, mio = self.args, self.mesh_io
        scene = bpy.context.scene
        if a.template:
            template = bpy.data.objects.get(a.template)
            if template is None or template.type != 'MESH':
                raise BatchError(f"--template: no mesh object named '{a.template}' in the scene")
        else:
            # the Template the scene's stored fits were made with (the add-on's settings are
            # not registered here), else the shipped body
            st = importlib.import_module(self.pkg.__name__ + ".operators.source_topology")
            template = st.recorded_template(scene, found["source"], found["target"])
            if template is None:
                template = st.add_template_body(bpy.context)
                self.log(f"template: the shipped average body added as '{template.name}'")
        n = len(template.data.vertices)
        if counts["posed source"] != counts["source"]:
            raise BatchError(f"vertex counts differ: source '{found['source'].name}' has {counts['source']}, "
                             f"posed source '{found['posed source'].name}' has {counts['posed source']}: the posed "
                             "source must be the source's mesh posed")
        same = [role for role in ("source", "target") if counts[role] == n]
        if same:
            raise BatchError(f"--fit with --fit-source: {same[0]} '{found[same[0]].name}' has the template "
                             f"'{template.name}''s {n} vertices: it needs no template fit (leave out "
                             f"{'--fit-source' if same[0] == 'source' else '--fit'})")
        for role, obj in (*found.items(), ("template", template)):
            if mio.has_negative_scale(obj):
                raise BatchError(f"{role} '{obj.name}' has a negative scale: apply it first")
        source, posed = found["source"], found["posed source"]
        if posed != source:
            diff = self.core.face_sets.polygon_difference(mio.polygons(source), mio.polygons(posed),
                                                          f"source '{source.name}'", f"posed source '{posed.name}'")
            if diff is not None:
                raise BatchError(f"posed source '{posed.name}' and source '{source.name}' have different "
                                 f"faces ({diff}): they must share one topology")
        self.template, self.other_topology, self.other_source = template, True, True
        self.log(f"source ({counts['source']} vertices) and target ({counts['target']}) both of other "
                 f"topologies: template '{template.name}' ({n}) fitted onto each")
        return source, posed, found["target"]

    def parts(self, source):
        a, mio = self.args, self.mesh_io
        try:
            if a.segmentation:
                if a.parts or a.parts_from:
                    raise BatchError("give either --segmentation or --parts/--parts-from", EXIT_USAGE)
                parts, root, preset = mio.segment_from_armature(source, a.segmentation.upper())
                self.segmentation = preset
            else:
                holder = source
                if a.parts_from:
                    holder = bpy.data.objects.get(a.parts_from)
                    if holder is None or holder.type != 'MESH':
                        raise BatchError(f"--parts-from: no mesh object named '{a.parts_from}'")
                    if len(holder.data.vertices) != len(source.data.vertices):
                        raise BatchError(f"--parts-from '{holder.name}' has {len(holder.data.vertices)} "
                                         f"vertices, the source {len(source.data.vertices)}")
                if a.parts:
                    names = [n.strip() for n in a.parts.split(",") if n.strip()]
                else:
                    standard = self.body_data.PART_NAMES
                    names = [n for n in standard if n in holder.vertex_groups]
                    if not names:
                        raise BatchError(f"'{holder.name}' has none of the standard part vertex groups "
                                         f"({', '.join(standard[:5])}, ...): give --parts or --segmentation")
                parts = mio.parts_from_vertex_groups(holder, names)
                root = "hips" if "hips" in parts else names[0]
                self.segmentation = f"vertex groups of '{holder.name}'"
        except mio.MeshInputError as exc:
            raise BatchError(str(exc))
        if a.root:
            if a.root not in parts:
                raise BatchError(f"--root {a.root}: not one of the {len(parts)} parts ({', '.join(parts)})",
                                 EXIT_USAGE)
            root = a.root
        report = mio.partition_report(len(source.data.vertices), parts, mio.edges(source), root)
        if not report.ok:
            raise BatchError("parts: " + "; ".join(report.problems()))
        return parts, root

    def check_segmentation_argument(self):
        """--segmentation names a preset (exit 2)."""
        a = self.args
        if a.segmentation:
            presets = ["AUTO", *self.mesh_io.SEGMENTATION_PRESETS, "GENERIC"]
            if a.segmentation.upper() not in presets:
                raise BatchError(f"--segmentation {a.segmentation}: unknown preset; choose one of "
                                 f"{', '.join(presets)}", EXIT_USAGE)
            if a.parts or a.parts_from:
                raise BatchError("give either --segmentation or --parts/--parts-from", EXIT_USAGE)

    def check_frame_arguments(self):
        """--frame/--frames/--overlap (exit 2); returns (lo, hi) of --frames or None."""
        a = self.args
        if a.frames and a.frame is not None:
            raise BatchError("give --frame or --frames, not both", EXIT_USAGE)
        if a.overlap < 0:
            raise BatchError(f"--overlap must be >= 0, got {a.overlap}", EXIT_USAGE)
        if a.overlap and not a.frames:
            raise BatchError("--overlap needs a --frames range", EXIT_USAGE)
        if a.frames:
            return parse_frames(a.frames)
        return None

    def check_animation_arguments(self):
        """The animation options (--filter-*, --warm-iterations, ...) by core's table (exit 2)."""
        kwargs = {name: getattr(self.args, f"anim_{name}") for name in _animation_options(self.core)
                  if getattr(self.args, f"anim_{name}", None) is not None}
        check = getattr(self.core, "check_animation_options", None)
        if check is not None:
            try:
                check(**kwargs)
            except self.core.TransferError as exc:
                field = getattr(exc, "field", None)
                where = f"--{field.replace('_', '-')}" if field in kwargs else "animation options"
                raise BatchError(f"{where}: {exc}", EXIT_USAGE)
        return kwargs

    def check_rule_names(self, parts):
        """Each side of each --keep/--drop rule must match a part name or 'ground' (exit 2):
        a typo or a wildcard that matches nothing would silently change nothing."""
        names = list(parts) + ["ground"]
        for rule, value in self._rules:
            for side in rule.split(":"):
                if any(fnmatch.fnmatchcase(n, side) for n in names):
                    continue
                import difflib
                lower = {n.lower(): n for n in names}
                close = [lower[c] for c in difflib.get_close_matches(side.lower(), list(lower), n=2)]
                flag = "--keep" if value else "--drop"
                kind = "pattern" if any(c in side for c in "*?[") else "part"
                raise BatchError(
                    f"{flag} {rule}: no part matches {kind} '{side}'"
                    + (f" (did you mean {' or '.join(repr(c) for c in close)}?)" if close else "")
                    + f"; the parts are {', '.join(names)}", EXIT_USAGE)

    def frames(self, scene):
        a = self.args
        span = self.check_frame_arguments()
        if span:
            lo, hi = span
            written = list(range(lo, hi + 1))
            # Overlap frames come from the scene's own range only (no extrapolated motion).
            solved = list(range(max(lo - a.overlap, min(scene.frame_start, lo)),
                                min(hi + a.overlap, max(scene.frame_end, hi)) + 1))
            return written, solved
        frame = scene.frame_current if a.frame is None else a.frame
        return [frame], [frame]

    def settings(self):
        values = {}
        for name in _settings_fields(self.core):
            v = getattr(self.args, f"setting_{name}")
            if v is not None:
                values[name] = v
        try:
            return self.core.Settings(**values).check()
        except (self.core.TransferError, TypeError) as exc:
            field = getattr(exc, "field", None)
            where = f"--{field.replace('_', '-')}" if field in values else "settings"
            raise BatchError(f"{where}: {exc}", EXIT_USAGE)

    def contact_rule(self, group):
        """Keep or drop a contact group by the --keep/--drop rules (later rules win)."""
        keep = bool(group.keep)
        if not group.pose_driven and not group.is_ground:
            keep = bool(self.args.keep_shape_driven)
        a, b = group.parts
        for rule, value in self._rules:
            pa, _, pb = rule.partition(":")
            if (fnmatch.fnmatchcase(a, pa) and fnmatch.fnmatchcase(b, pb)) or \
                    (fnmatch.fnmatchcase(a, pb) and fnmatch.fnmatchcase(b, pa)):
                keep = value
        return keep

    def _parse_rules(self, argv):
        rules = []
        # order of appearance on the command line decides precedence
        for i, tok in enumerate(argv):
            for flag, value in (("--keep", True), ("--drop", False)):
                if tok == flag and i + 1 < len(argv):
                    rules.append((argv[i + 1], value))
                elif tok.startswith(flag + "="):
                    rules.append((tok[len(flag) + 1:], value))
        for rule, _ in rules:
            if rule.count(":") != 1 or not all(rule.split(":")):
                raise BatchError(f"contact rule '{rule}' must be a part pair A:B", EXIT_USAGE)
        self._rules = rules

    # solving
    def solve(self, source, posed, target, parts, root, settings, written, solved, scene):
        core, mio = self.core, self.mesh_io
        sfit = getattr(self, "source_fit", None)   # --fit-source: the fitted template is the solver's source
        template = getattr(self, "template", None) or target   # its topology (with --fit too: the template's)
        polygons = mio.polygons(source if sfit is None else template)
        t = time.perf_counter()
        src_rest = mio.rest_vertices(source) if sfit is None else sfit.solve_world()   # template's pose
        fit = getattr(self, "fit", None)
        tgt_rest = mio.rest_vertices(target) if fit is None else fit.solve_world(target)   # template's pose
        frames_v = self._read_frames(posed, solved, scene, len(src_rest))
        self.timings["read_seconds"] = time.perf_counter() - t
        names = {"source": f"source '{source.name}'" if sfit is None
                 else f"the template fit of source '{source.name}'", "posed": f"posed source '{posed.name}'",
                 "target": f"target '{target.name}'" if fit is None
                 else f"the template fit of target '{target.name}'"}
        # the target object's rotation: its axes are candidate ups (a target object turned any way)
        self.target_axes = mio.object_rotation(target)
        try:
            # a rig or object turned off Z by its static transform: refused (as in the add-on)
            mio.check_standing_objects([("source", source), ("source rig", mio.armature_of(source)),
                                        ("posed source", posed), ("posed source rig", mio.armature_of(posed))])
            layout = core.validate(src_rest, frames_v[0], tgt_rest, polygons, parts, root, settings,
                                   names=names, target_axes=self.target_axes)
            # the source must stand (PlacementError); how the target was turned onto the source
            # (core does the same inside transfer_pose)
            self.placement = core.placement.place(src_rest, frames_v[0], tgt_rest, polygons, settings, names,
                                                  target_axes=self.target_axes).lines
            # every solved frame, as the add-on: a rig scaled, torn or sunk at any frame (~2 ms a frame)
            core.placement.check_posed_frames(src_rest, frames_v, polygons, names, solved, settings.ground_height)
            common = importlib.import_module(self.pkg.__name__ + ".operators.common")
            who = types.SimpleNamespace(source=source, source_rest=src_rest, source_fit=sfit, target=target,
                                        target_rest=tgt_rest, fit=fit)
            self.source_pivots, self.target_pivots, self.pivot_line = common.rig_pivots(
                who, layout, self.args.rigs is not False)
        except (core.TransferError, mio.MeshInputError) as exc:
            raise BatchError(str(exc))
        for line in self.placement:
            self.log(line)
        self.log(self.pivot_line[0].upper() + self.pivot_line[1:])
        n = len(solved)
        per_frame = []
        contacts_used = {}
        spent = []

        def progress(i, count, seconds=None):
            if seconds is not None:
                spent.append(seconds)
            if not self.args.quiet:
                extra = f" {seconds:.2f} s" if seconds is not None else ""
                if spent and i + 1 < count:   # the time left at the mean so far
                    extra += f", about {self.solver_ui._duration(np.mean(spent) * (count - i - 1))} left"
                mark = "" if solved[i] in written else " (overlap, not written)"
                self.log(f"frame {solved[i]} ({i + 1}/{count}){extra}{mark}")
            return False

        t = time.perf_counter()
        if len(solved) > 1 and not self.args.per_frame:
            mode = "animation"
            # root travel is scaled from the scene's first frame, so farmed chunks agree
            first = frames_v[0] if solved[0] == scene.frame_start else \
                self._drive(mio.frames_vertices(posed, [scene.frame_start], scene=scene)[0])
            origin = first[np.asarray(parts[root], dtype=np.int64)].mean(axis=0)
            out, per_frame, contacts_used = self._transfer_animation(
                src_rest, frames_v, tgt_rest, polygons, parts, root, settings, progress, solved, origin)
        else:
            # One pose, or --per-frame: each frame on its own (no warm start, no filter).
            mode = "per-frame"
            out = np.empty((n, len(src_rest), 3))
            for i in range(n):
                tf = time.perf_counter()
                groups = core.detect_contacts(src_rest, frames_v[i], polygons, parts, root, settings)
                for gr in groups:
                    gr.keep = self.contact_rule(gr)
                    key = gr.parts + (gr.pose_driven,)
                    entry = contacts_used.setdefault(key, {"parts": list(gr.parts), "pose_driven": bool(gr.pose_driven),
                                                           "keep": bool(gr.keep), "frames": [], "max_pairs": 0})
                    entry["frames"].append(solved[i])
                    entry["max_pairs"] = max(entry["max_pairs"], len(gr))
                r = core.transfer_pose(src_rest, frames_v[i], tgt_rest, polygons, parts, root,
                                       settings, contacts=groups, target_axes=self.target_axes,
                                       source_pivots=getattr(self, "source_pivots", None),
                                       target_pivots=getattr(self, "target_pivots", None))
                out[i] = r.vertices
                per_frame.append({"frame": solved[i], "seconds": time.perf_counter() - tf,
                                  "iterations": int(r.iterations), "threshold_m": float(r.threshold),
                                  "energies_final": {k: float(v[-1]) for k, v in r.energies.items()},
                                  "energies": {k: [float(x) for x in v] for k, v in r.energies.items()},
                                  "_groups": groups})
                progress(i, n, per_frame[-1]["seconds"])
        self.timings["solve_seconds"] = time.perf_counter() - t
        self.mode = mode
        keep_idx = [solved.index(f) for f in written]
        frames_out = out[keep_idx[0]:keep_idx[-1] + 1]   # written is a run of solved: a view, no copy
        per_frame_out = [per_frame[i] for i in keep_idx]
        if not self.args.no_metrics:
            t = time.perf_counter()
            ev = self.metrics.Evaluator(tgt_rest, polygons, parts, root, settings.ground_height, layout)
            rows, checks = [], None
            # (pairs, threshold) per written frame, held only when --fit measures them on the target
            self.kept_pairs = []
            for entry, v in zip(per_frame_out, frames_out):
                kept = [g for g in entry.get("_groups", []) if g.keep and not g.is_ground and len(g)]
                pairs = np.concatenate([g.pairs for g in kept]) if kept else np.zeros((0, 2), np.int64)
                if self.fit is not None:
                    self.kept_pairs.append((pairs.astype(np.int32), entry.get("threshold_m")))
                labels = np.concatenate([[j] * len(g) for j, g in enumerate(kept)]) if kept else None
                m = ev(v, contact_pairs=pairs, threshold=entry.get("threshold_m"), contact_groups=labels,
                       per_vertex=True)
                # the per-vertex checks folded frame by frame (worst so far; the same as over all
                # rows at once): (n,) values a frame held for the whole range grew with it
                checks = self.metrics.worst_per_vertex(
                    [m.pop("per_vertex")] + ([] if checks is None else
                                             [{"inside_depth_mm": checks[0], "contact": checks[1]}]))
                rows.append(m)
                entry["metrics"] = {k: val for k, val in m.items()
                                    if k not in ("penetration_by_pair", "volume_error_per_part", "per_vertex")}
                # kept groups the result gives up (which, how far): never silently dropped
                entry["metrics"]["unmet_contacts"] = self.metrics.unmet_contacts(
                    v, entry.get("_groups", []), entry.get("threshold_m"), settings.ground_height)
            # what the add-on's results carry: per-vertex checks over every written frame, worst pair
            self.checks = checks
            self.worst_pair = self.metrics.worst_pair(rows, written)
            w = self.worst_pair
            self.log("worst pair: " + (f"{w['inner']} inside {w['outer']}, {w['depth_mm']:.1f} mm deep "
                                       f"({w['vertices']} vertices, frame {w['frame']})" if w
                                       else "no part inside another"))
            self.timings["metrics_seconds"] = time.perf_counter() - t
        for entry in per_frame:
            entry.pop("_groups", None)
        return frames_out, per_frame_out, list(contacts_used.values()), tgt_rest, polygons, out

    def _read_frames(self, posed, frames, scene, n):
        """The posed source at each frame, read one at a time into a temporary file
        (``core.frame_store.FrameFile``): a long range is not held in memory."""
        store = self.core.frame_store.FrameFile(n)
        original = scene.frame_current
        try:
            for frame in frames:
                store.append(self._drive(self.mesh_io.posed_vertices(posed, frame=frame, scene=scene)))
        finally:
            scene.frame_set(original)
        return store

    def _transfer_animation(self, src_rest, frames_v, tgt_rest, polygons, parts, root, settings,
                            progress, solved, root_origin):
        """The whole range through core.transfer_animation (warm starts, planted feet, filter)."""
        core = self.core
        kwargs = {name: getattr(self.args, f"anim_{name}") for name in _animation_options(core)
                  if getattr(self.args, f"anim_{name}", None) is not None}
        # Contacts over the whole range; the --keep/--drop rules decide per group.
        extra = {"detect_every": kwargs["detect_every"]} if "detect_every" in kwargs else {}
        groups = core.detect_animation_contacts(src_rest, frames_v, polygons, parts, root, settings, **extra)
        for gr in groups:
            gr.keep = self.contact_rule(gr)
        last = [time.perf_counter()]

        def step(i, count):
            now = time.perf_counter()
            progress(i, count, now - last[0])
            last[0] = now
            return False

        try:
            r = core.transfer_animation(src_rest, frames_v, tgt_rest, polygons, parts, root,
                                        settings=settings, contacts=groups, progress=step,
                                        root_origin=root_origin, keep_unfiltered=False,
                                        target_axes=self.target_axes, source_pivots=getattr(self, "source_pivots", None),
                                        target_pivots=getattr(self, "target_pivots", None),
                                        **kwargs)
        except core.TransferError as exc:
            raise BatchError(str(exc))
        self.animation_options = kwargs
        frames = np.asarray(r.frames)
        if len(frames) != len(solved):
            raise BatchError(f"the solver returned {len(frames)} of {len(solved)} frames")
        used = list(r.contacts or groups)
        per = []
        for i in range(len(frames)):
            e = r.energies[i]
            at = []
            for g in used:
                # the stored arrays themselves (int32; pairs_at would copy them to int64)
                pr = g.frame_pairs.get(i, ()) if getattr(g, "frames", None) is not None else g.pairs
                if len(pr):
                    at.append(_FramePairs(np.asarray(pr), bool(g.keep), bool(g.is_ground), tuple(g.parts)))
            per.append({"frame": solved[i], "seconds": float(r.seconds[i]), "iterations": int(r.iterations[i]),
                        "threshold_m": float(r.threshold),
                        "energies_final": {k: float(np.asarray(v)[-1]) for k, v in e.items()},
                        "energies": {k: [float(x) for x in np.asarray(v)] for k, v in e.items()},
                        "solver_metrics": r.metrics[i] if getattr(r, "metrics", None) else None,
                        "_groups": at})
        contacts = []
        for g in used:
            fr = getattr(g, "frames", None)
            contacts.append({"parts": list(g.parts), "pose_driven": bool(g.pose_driven), "keep": bool(g.keep),
                             "pairs": int(len(g)),
                             "frames": [solved[int(i)] for i in fr] if fr is not None else [solved[0], solved[-1]]})
        return frames, per, {i: c for i, c in enumerate(contacts)}

    # outputs
    def versions(self):
        manifest = _package_dir() / "blender_manifest.toml"
        ext_version = None
        if manifest.exists():
            import tomllib
            ext_version = tomllib.loads(manifest.read_text(encoding="utf-8")).get("version")
        import scipy
        return {"blender": bpy.app.version_string, "python": platform.python_version(),
                "numpy": np.__version__, "scipy": scipy.__version__, "extension": ext_version,
                "platform": platform.platform()}

    def run(self):
        a = self.args
        if a.write_job:
            return self.write_job()
        if a.template and not (a.fit and a.fit_source):
            raise BatchError("--template is for a source and a target both of other topologies: give it with "
                             "--fit and --fit-source", EXIT_USAGE)
        if a.merge or a.merge_manifest:
            return self.run_merge()
        if not a.output:
            raise BatchError("give --output RESULT.blend", EXIT_USAGE)

        # Every argument is checked before the scene is opened (exit 2), the rule
        # names once the parts are known, all before any frame is read.
        settings = self.settings()
        self.check_animation_arguments()
        self.check_frame_arguments()
        self.check_segmentation_argument()
        self.check_output_folders()
        self.open_scene()
        self.check_output_folders()  # again: a scene opened by the Blender binary is known now
        scene = bpy.context.scene
        source, posed, target = self.objects()
        # --fit-source: the parts are the template's (the target's vertex groups; with --fit the template's)
        parts, root = self.parts(self.template or (target if self.other_source else source))
        self.check_rule_names(parts)
        if a.motion:
            self.load_motion(posed)
        written, solved = self.frames(scene)
        self.log(f"{len(written)} frame(s) {written[0]}..{written[-1]}"
                 + (f", solving {solved[0]}..{solved[-1]}" if solved != written else "")
                 + f": '{posed.name}' -> '{target.name}', {len(parts)} parts, root {root}")
        self.fit = self.source_fit = None
        if self.other_source:
            self.prepare_source_fit(source, self.template or target, parts, root)
        if self.other_topology:   # the target's fit: of the source's mesh, or of the template
            self.prepare_fit(self.template or source, target, parts, root)
        frames_out, per_frame, contacts, tgt_rest, polygons, solved_out = self.solve(
            source, posed, target, parts, root, settings, written, solved, scene)
        report = self.report(source, posed, target, parts, root, settings, written, solved,
                             per_frame, contacts, frames_out)
        if self.source_fit is not None:
            report["source_fit"] = self.source_fit_info
        if self.template is not None:   # both of other topologies: the template both fits were made with
            report["template"] = {"object": self.template.name, "vertices": len(self.template.data.vertices)}
        if self.fit is not None:   # the target's own mesh, driven through the binding
            frames_out = self.drive_character(target, frames_out, root, settings, report, polygons)
        chunk = None
        if a.chunk:
            fingerprint = self.chunk_fingerprint(source, posed, target, parts, root, settings, written,
                                                 solved, polygons, tgt_rest, scene, report)
            # float32 as written, converted a block at a time when saved (frame_store.save_npz)
            as32 = self.core.frame_store.AsType
            chunk = {"format": self.farm_chunks.FORMAT, "frames": np.asarray(written),
                     "solved": np.asarray(solved), "vertices": as32(frames_out, np.float32),
                     "target": target.name, "solved_vertices": as32(solved_out, np.float32),
                     "fingerprint": json.dumps(fingerprint), "report": json.dumps(report)}
            if getattr(self, "checks", None) is not None:   # merged into the merge's result attributes
                chunk["check_inside_mm"], chunk["check_contact"] = self.checks
        self.write_outputs(target, written, frames_out, report, chunk,
                           setup=self.mesh_io.setup_key('ANIMATION' if a.frames else 'POSE', source, posed,
                                                        target, None if a.frames else written[0]))
        if isinstance(frames_out, self.core.frame_store.FrameFile):
            frames_out.close()   # the character's driven frames (--fit)
        return EXIT_OK

    def prepare_fit(self, source, target, parts, root=None):
        """--fit: the target's template fit, reused from the scene when it is current (same
        target mesh, source and parts), else made now and stored in the scene (so it is
        saved in the output .blend). Sets ``self.fit`` (``fit_store.StoredFit``)."""
        pkg, mio = self.pkg.__name__, self.mesh_io
        fit_store = importlib.import_module(pkg + ".operators.fit_store")
        fit_ops = importlib.import_module(pkg + ".operators.fit")
        common = importlib.import_module(pkg + ".operators.common")
        names, labels = common.part_labels(parts)
        key = fit_store.template_fingerprint(source, labels, names)
        scene = bpy.context.scene
        polygons = mio.polygons(source)
        obj = fit_store.find_fit_object(scene, target)
        reason = "no stored fit" if obj is None else fit_store.stale_reason(obj, target, key, source)
        t = time.perf_counter()
        if reason is None:
            self.log(f"template fit of '{target.name}': reused ('{obj.name}' in the scene)")
        else:
            self.log(f"fitting the template onto '{target.name}' ({reason}; about a minute)")
            progress = self._fit_progress("fit", t)
            try:
                template_rest = mio.rest_vertices(source)
                landmarks, line = fit_ops.rig_landmarks_of(source, target, template_rest)
                self.log(f"fit: {line}")
                out = fit_ops.compute_fit(template_rest, polygons, labels, names,
                                          mio.rest_vertices(target), mio.polygons(target),
                                          np.array(target.matrix_world, dtype=np.float64), progress,
                                          landmarks=landmarks, root=root)
                if out[2].setdefault("prepose", line) != line:
                    self.log(f"fit: {out[2]['prepose']}")
            except self.core.TransferError as exc:
                raise BatchError(f"template fit onto '{target.name}': {exc}")
            obj = fit_store.store_fit(scene, target, source, out[0], out[1], names, out[2], out[3], key,
                                      fit_store.mesh_fingerprint(target), template_pose=out[4],
                                      rig_key=fit_store.rig_fingerprint(source, target))
            if self.template is not None:   # made with the template (both of other topologies): recorded
                importlib.import_module(pkg + ".operators.source_topology").record_template(obj, source, True)
        self.timings["fit_seconds"] = time.perf_counter() - t
        self.fit = fit_store.load_fit(obj, polygons)
        self.fit_info = {"object": obj.name, "reused": reason is None, **self.fit.report}
        self.log(f"fit: {self.fit.report.get('text', '?')}; {fit_store.far_line(self.fit.binding.far_count)}")
        if self.fit.report.get("bad"):
            self.log(f"warning: {self.fit.report['text']}")

    def _fit_progress(self, label, started):
        """A fit's progress callback that logs about eight lines over the fit (never stops it)."""
        shown = [-1]

        def progress(done, total):
            stage = done * 8 // max(total, 1)
            if stage != shown[0]:
                shown[0] = stage
                self.log(f"{label}: step {done} of {total}, {time.perf_counter() - started:.0f} s")
            return False
        return progress

    def _drive(self, vertices):
        """--fit-source: the template the posed source's vertices drive; else the vertices."""
        fit = getattr(self, "source_fit", None)
        if fit is None:
            return vertices
        try:
            return fit.drive(vertices)
        except self.core.TransferError as exc:
            raise BatchError(str(exc))

    def prepare_source_fit(self, source, target, parts, root=None):
        """--fit-source: the source's template fit (``target``'s mesh -- the target, or with
        --fit the template -- fitted onto the source, pre-posed from both armatures or the
        source's shape when the template has an armature; ``operators/source_topology.py``),
        reused from the scene when current (same source mesh, template faces and parts, rigs),
        else made now and stored in the scene (saved in the output .blend). Sets
        ``self.source_fit``."""
        st = importlib.import_module(self.pkg.__name__ + ".operators.source_topology")
        fit_store = importlib.import_module(self.pkg.__name__ + ".operators.fit_store")
        common = importlib.import_module(self.pkg.__name__ + ".operators.common")
        mio = self.mesh_io
        names, labels = common.part_labels(parts)
        key = st.template_key(target, labels, names)
        scene = bpy.context.scene
        obj = fit_store.find_fit_object(scene, source, st.ROLE)
        reason = "no stored fit" if obj is None else st.stale_reason(obj, source, key, target)
        t = time.perf_counter()
        if reason is None:
            self.log(f"template fit of source '{source.name}': reused ('{obj.name}' in the scene)")
        else:
            self.log(f"fitting the template '{target.name}' onto source '{source.name}' ({reason}; about a minute)")
            progress = self._fit_progress("source fit", t)
            try:
                template_rest = mio.rest_vertices(target)
                landmarks, line = st.source_prepose(target, source, template_rest)
                self.log(f"source fit: {line}")
                out = st.compute_source_fit(template_rest, mio.polygons(target), labels, names,
                                            mio.rest_vertices(source), mio.polygons(source),
                                            np.array(source.matrix_world, dtype=np.float64), progress,
                                            landmarks=landmarks, root=root)
                if out[2].setdefault("prepose", line) != line:
                    self.log(f"source fit: {out[2]['prepose']}")
            except self.core.TransferError as exc:
                raise BatchError(f"template fit onto source '{source.name}': {exc}")
            obj = st.store(scene, source, target, out, names, key, scene_template=self.template is not None)
        self.timings["source_fit_seconds"] = time.perf_counter() - t
        try:
            self.source_fit = st.load(obj, source)
        except mio.MeshInputError as exc:
            raise BatchError(str(exc))
        self.source_fit_info = {"object": obj.name, "reused": reason is None,
                                "source_vertices": len(source.data.vertices), **self.source_fit.report}
        self.log(f"source fit: {self.source_fit.report.get('text', '?')}")
        if self.source_fit.report.get("bad"):
            self.log(f"warning: source fit: {self.source_fit.report['text']}")

    def drive_character(self, target, frames_out, root, settings, report, template_polygons=None):
        """The solved templates -> the target's own vertices (f, m, 3), and the report's
        ``character`` section measured on its own mesh (part labels carried through the
        binding): deepest vertex inside a non-adjacent part, ground depth, part volumes.
        Streamed: each frame is driven and measured on its own (``StoredFit.driver``) and
        kept as float32 in a temporary file (``core.frame_store.FrameFile``: what the shape
        keys and the chunk store), so no (f, m, 3) array is held."""
        binding = importlib.import_module(self.pkg.__name__ + ".core.binding")
        fit, mio = self.fit, self.mesh_io
        t = time.perf_counter()
        rest = mio.rest_vertices(target)
        drive = fit.driver(target, rest, mio.polygons(target), root, settings.ground_height,
                           template_polygons=template_polygons)
        ev = None if self.args.no_metrics else self.metrics.Evaluator(
            rest, mio.polygons(target), binding.parts_of(fit.binding, fit.part_names), root, settings.ground_height)
        # the kept pairs at the points of her surface where the template's vertices sit
        # (the mapped measure, issue #13's; docs/topology.md "Contacts on the character")
        points = None if ev is None else binding.surface_points(fit.template_world(target), rest,
                                                                mio.polygons(target))
        kept_pairs = getattr(self, "kept_pairs", None) or [None] * len(frames_out)
        out = self.core.frame_store.FrameFile(len(rest), dtype=np.float32)
        worst = {"max_depth_nonadjacent_mm": None, "ground_depth_mm": None, "volume_error_max_percent": None}
        kept = []
        measured = 0.0
        for vertices, pt in zip(frames_out, kept_pairs):
            v = drive(vertices)
            out.append(v)
            if ev is not None:
                tm = time.perf_counter()
                row = ev(v)
                for key in worst:
                    worst[key] = row[key] if worst[key] is None else max(worst[key], row[key])
                if pt is not None and len(pt[0]):
                    kept.append(self.metrics.mapped_contacts(points, v, pt[0], pt[1])["kept_percent"])
                measured += time.perf_counter() - tm
        self.timings["binding_seconds"] = time.perf_counter() - t - measured
        section = {"vertices": int(out.n_vertices), "far_vertices": fit.binding.far_count, "fit": self.fit_info,
                   "settled_from_mm": drive.deepest_mm, "folded_faces": drive.folds,
                   "folded_faces_left": drive.folds_left}
        if ev is not None:
            section.update(worst)
            section["contacts_kept_mapped_percent"] = min(kept) if kept else None
            self.log(f"on '{target.name}' itself: deepest {section['max_depth_nonadjacent_mm']:.1f} mm inside a "
                     f"non-adjacent part, ground {section['ground_depth_mm']:.1f} mm, volume error max "
                     f"{section['volume_error_max_percent']:.2f} %, contacts kept "
                     + (f"{section['contacts_kept_mapped_percent']:.1f} % (mapped)" if kept else "(none)"))
        report["character"] = section
        return out

    def report(self, source, posed, target, parts, root, settings, written, solved, per_frame,
               contacts, frames_out):
        core = self.core
        seq = self.metrics.sequence_metrics(frames_out, settings.ground_height) \
            if len(frames_out) > 1 and not self.args.no_metrics else None
        metrics = [e.get("metrics") for e in per_frame if e.get("metrics")]

        def worst(key, fn=max):
            vals = [m[key] for m in metrics if m.get(key) is not None]
            return fn(vals) if vals else None

        for e, f in zip(per_frame, written):
            e["frame"] = f
        return {
            "tool": "contact_shape_transfer batch", "versions": self.versions(),
            "mode": self.mode,
            "inputs": {"source": source.name, "posed_source": posed.name, "target": target.name,
                       "vertices": len(source.data.vertices), "parts": {k: int(len(v)) for k, v in parts.items()},
                       "root": root, "segmentation": self.segmentation,
                       "scene": bpy.data.filepath or None},
            "frames": {"written": [written[0], written[-1]], "solved": [solved[0], solved[-1]],
                       "overlap": self.args.overlap},
            "settings": dataclasses.asdict(settings),
            "animation_options": getattr(self, "animation_options", None),
            "contact_rules": [{"pair": r, "keep": v} for r, v in self._rules]
            + [{"shape_driven": "keep" if self.args.keep_shape_driven else "drop"}],
            "contacts": contacts,
            "placement": list(getattr(self, "placement", [])),
            "rig": getattr(self, "pivot_line", None),
            "summary": {
                "frames": len(written),
                "seconds_total": time.perf_counter() - self.t0,
                "seconds_per_frame_mean": float(np.mean([e["seconds"] for e in per_frame
                                                         if e.get("seconds") is not None] or [0.0])),
                "max_depth_nonadjacent_mm": worst("max_depth_nonadjacent_mm"),
                "penetration_percent_max": worst("penetration_percent"),
                "ground_depth_mm": worst("ground_depth_mm"),
                "contacts_kept_percent_min": worst("contacts_kept_percent", min),
                "volume_error_max_percent": worst("volume_error_max_percent"),
                "unmet_contacts": _worst_unmet(per_frame),
                "worst_pair": getattr(self, "worst_pair", None),
                **(seq or {}),
            },
            "timings": self.timings,
            "per_frame": per_frame,
        }

    def check_output_folders(self):
        """Before any work (exit 2): no output may be the input scene, an existing folder or
        another output, and every output's folder must exist and be writable."""
        a = self.args
        report = a.report or (str(pathlib.Path(a.output).with_suffix(".json")) if a.output else None)
        outputs = [("--output", a.output), ("--report" if a.report else "the report (--output with .json)", report),
                   ("--alembic", a.alembic), ("--chunk", a.chunk)]
        scenes = [pathlib.Path(p).resolve() for p in (a.scene, bpy.data.filepath) if p]
        merge = [pathlib.Path(p).resolve() for p in (a.merge or [])]
        seen = {}
        for flag, p in outputs:
            if not p:
                continue
            path = pathlib.Path(p).resolve()
            if path in scenes or (path.exists() and any(s.exists() and os.path.samefile(path, s) for s in scenes)):
                raise BatchError(f"{flag} '{p}' is the input scene: write the result to another file", EXIT_USAGE)
            if path in merge:
                raise BatchError(f"{flag} '{p}' is one of the --merge chunks", EXIT_USAGE)
            if path.is_dir():
                raise BatchError(f"{flag} '{p}' is an existing folder: give a file name "
                                 f"(e.g. '{pathlib.Path(p) / 'result.blend'}')", EXIT_USAGE)
            if path in seen:
                raise BatchError(f"{flag} and {seen[path]} are the same file '{p}'", EXIT_USAGE)
            seen[path] = flag
            if not path.parent.is_dir():
                raise BatchError(f"output folder '{path.parent}' does not exist", EXIT_USAGE)
            if not _writable_folder(path.parent):
                raise BatchError(f"output folder '{path.parent}' is not writable", EXIT_USAGE)
            if path.exists() and not os.access(path, os.W_OK):
                raise BatchError(f"{flag} '{p}' exists and is not writable", EXIT_USAGE)

    def write_outputs(self, target, frames, vertices, report, chunk, setup):
        a = self.args
        output = pathlib.Path(a.output).resolve()
        report_path = pathlib.Path(a.report).resolve() if a.report else output.with_suffix(".json")
        targets = [output, report_path] + ([pathlib.Path(a.alembic).resolve()] if a.alembic else []) \
            + ([pathlib.Path(a.chunk).resolve()] if chunk is not None else [])
        for p in targets:
            if not p.parent.is_dir():
                raise BatchError(f"output folder '{p.parent}' does not exist")
        tmp = {p: p.with_name(f".{p.stem}.partial{os.getpid()}{p.suffix}") for p in targets}
        try:
            t = time.perf_counter()
            obj = self.mesh_io.write_result(target, frames, vertices, setup, name=a.result_name)
            checks = getattr(self, "checks", None)
            if checks is not None and len(checks[0]) == len(obj.data.vertices):   # not --fit (template-sized)
                # Show Problems works on the batch's result too
                self.mesh_io.write_check_attributes(obj, *self.checks)
                report["check_attributes"] = [self.mesh_io.INSIDE_ATTRIBUTE, self.mesh_io.CONTACT_ATTRIBUTE]
            scene = bpy.context.scene
            if len(frames) > 1:
                scene.frame_start, scene.frame_end = frames[0], frames[-1]
            report["result_object"] = obj.name
            if a.alembic:
                self.export_alembic(obj, frames, tmp[pathlib.Path(a.alembic).resolve()])
            bpy.ops.wm.save_as_mainfile(filepath=str(tmp[output]), check_existing=False, copy=True)
            self.timings["write_seconds"] = time.perf_counter() - t
            report["summary"]["seconds_total"] = time.perf_counter() - self.t0
            tmp[report_path].write_text(json.dumps(report, indent=1, default=_json_default), encoding="utf-8")
            if chunk is not None:
                with open(tmp[pathlib.Path(a.chunk).resolve()], "wb") as fh:
                    self.core.frame_store.save_npz(fh, chunk)   # np.savez_compressed, streamed
            for p in targets:
                os.replace(tmp[p], p)
        finally:
            for p in tmp.values():
                if p.exists():
                    p.unlink()
        self.log(f"wrote {output.name} (result '{obj.name}', {len(frames)} frame(s)), {report_path.name}"
                 + (f", {pathlib.Path(a.alembic).name}" if a.alembic else "")
                 + f" in {time.perf_counter() - self.t0:.1f} s")

    def export_alembic(self, obj, frames, path):
        for o in bpy.context.view_layer.objects:
            o.select_set(o == obj)
        with bpy.context.temp_override(active_object=obj, object=obj, selected_objects=[obj]):
            bpy.ops.wm.alembic_export(filepath=str(path), start=frames[0], end=frames[-1], selected=True,
                                      as_background_job=False, check_existing=False)
        if not path.exists():
            raise BatchError("the Alembic export wrote no file")

    # farm jobs (docs/farm.md)
    JOB_OWN = {"scene", "frame", "frames", "overlap", "output", "report", "alembic", "chunk", "merge",
               "merge_manifest", "write_job", "chunk_size", "runner", "keep", "drop", "quiet", "debug",
               "help", "result_name"}

    def job_arguments(self):
        """The batch options every chunk of a job shares, as command-line words (objects,
        parts, settings, animation options, contact rules in their order)."""
        out = []
        for act in build_parser(self.core)._actions:
            if act.dest in self.JOB_OWN or not act.option_strings:
                continue
            v = getattr(self.args, act.dest, None)
            opt = next(o for o in act.option_strings if o.startswith("--"))
            if isinstance(act, argparse.BooleanOptionalAction):
                if v is not None:
                    out.append(opt if v else "--no-" + opt[2:])
            elif act.nargs == 0:
                if v:
                    out.append(opt)
            elif v is not None and v != act.default:
                is_path = act.dest.startswith("import_") or act.dest == "motion"
                out += [opt, os.path.abspath(v) if is_path else str(v)]
        for rule, keep in self._rules:
            out += ["--keep" if keep else "--drop", rule]
        if self.args.result_name:
            out += ["--result-name", self.args.result_name]
        return out

    def write_job(self):
        """--write-job openjd DIR: check the inputs here, then write the job bundle."""
        a = self.args
        kind, folder = a.write_job
        if kind.lower() != "openjd":
            raise BatchError(f"--write-job: unknown format '{kind}' (openjd; Flamenco: farm/"
                             "flamenco_contact_shape_transfer.js)", EXIT_USAGE)
        if a.merge or a.merge_manifest or a.chunk or a.frame is not None:
            raise BatchError("--write-job plans the chunks and the merge itself: drop --merge, "
                             "--merge-manifest, --chunk and --frame", EXIT_USAGE)
        if a.import_target:
            raise BatchError("--write-job needs the target in the scene (the merge reads it): "
                             "give --target", EXIT_USAGE)
        if not a.output:
            raise BatchError("give --output RESULT.blend: the merged result (chunks go to its "
                             "folder's chunks/)", EXIT_USAGE)
        if a.chunk_size < 1 or a.overlap < 0:
            raise BatchError(f"--chunk-size must be >= 1 and --overlap >= 0 (got {a.chunk_size}, "
                             f"{a.overlap})", EXIT_USAGE)
        self.open_scene()
        scene = bpy.context.scene
        scene_path = a.scene or bpy.data.filepath
        if not scene_path:
            raise BatchError("--write-job needs a saved scene .blend", EXIT_USAGE)
        self.settings()
        source, posed, target = self.objects()
        if a.fit:
            # every chunk reuses the scene's fit and the merge drives the target through it: a
            # scene without one would be fitted again on each worker (a minute each)
            fit_store = importlib.import_module(self.pkg.__name__ + ".operators.fit_store")
            if fit_store.find_fit_object(scene, target) is None:
                raise BatchError(f"--write-job --fit: the scene holds no template fit of '{target.name}': fit once "
                                 "(Fit Template, or batch.py --fit on one frame, whose output .blend holds the fit) "
                                 "and write the job from that scene", EXIT_USAGE)
        if a.motion:  # the clip sets the scene's frame range, as on every worker
            self.load_motion(posed)
        self.parts(source)  # bad parts fail here, not on every farm machine
        first, last = parse_frames(a.frames) if a.frames else (int(scene.frame_start), int(scene.frame_end))
        openjd = importlib.import_module(self.pkg.__name__ + ".farm.openjd")
        output = pathlib.Path(a.output).resolve()
        as_module = _as_module(bpy)
        python = sys.executable if as_module else "python3"
        template, values, pieces = openjd.job(
            name=f"Contact Shape Transfer {posed.name} to {target.name} {first}-{last}",
            scene=pathlib.Path(scene_path).resolve(), output_dir=output.parent,
            batch_script=pathlib.Path(os.path.abspath(__file__)), runner=a.runner,
            blender=bpy.app.binary_path or "blender", python=python, first=first, last=last,
            max_chunk=a.chunk_size, overlap=a.overlap, transfer_args=self.job_arguments(),
            merge_args=["--target", target.name] + (["--result-name", a.result_name] if a.result_name else [])
            + (["--alembic", f"{{{{Param.OutputDir}}}}/{pathlib.Path(a.alembic).name}"] if a.alembic else []),
            stem=output.stem)
        if a.overlap == 0 and not a.per_frame and \
                any(lo == hi for lo, hi in pieces) and any(lo < hi for lo, hi in pieces):
            # A one-frame chunk without overlap would be solved on its own (per-frame), the
            # others as animations: the merge would refuse them ('mode' differs).
            raise BatchError(f"frames {first}-{last} at --chunk-size {a.chunk_size} leave a chunk of one "
                             "frame: give --overlap 1 or more, or another --chunk-size", EXIT_USAGE)
        written = openjd.write_bundle(folder, template, values)
        self.log(f"wrote {', '.join(str(p) for p in written)}: frames {first}-{last} in {len(pieces)} "
                 f"chunk(s) of {pieces[0][1] - pieces[0][0] + 1}, overlap {a.overlap}, then Merge")
        return EXIT_OK

    def chunk_fingerprint(self, source, posed, target, parts, root, settings, written, solved,
                          polygons, tgt_rest, scene, report):
        """What --merge compares (farm/chunks.py): objects, topology, parts, settings, frames."""
        fc = self.farm_chunks
        return {"source": source.name, "posed_source": posed.name, "target": target.name,
                "vertices": len(target.data.vertices), "topology": fc.topology_hash(polygons),
                "target_rest": fc.coordinates_hash(tgt_rest), "parts": fc.parts_digest(parts),
                "root": root, "settings": report["settings"],
                "animation_options": report.get("animation_options"), "mode": report["mode"],
                "contact_rules": report["contact_rules"],
                "scene_frames": [int(scene.frame_start), int(scene.frame_end)],
                "frames": {"written": [written[0], written[-1]], "solved": [solved[0], solved[-1]]},
                "overlap": int(self.args.overlap), "extension": report["versions"]["extension"],
                # the template fits the chunk was solved through (--fit-source, --fit): all chunks
                # of one merge must share them (compared by run_merge)
                "fits": {"source": None if getattr(self, "source_fit", None) is None else
                         fc.coordinates_hash(self.source_fit.solve_world()),
                         "target": None if getattr(self, "fit", None) is None else
                         fc.coordinates_hash(self.fit.template_local),
                         # the mesh the target's fit is of (the source, or with --fit-source the template)
                         "template": None if getattr(self, "fit", None) is None else
                         (getattr(self, "template", None) or source).name}}

    def run_merge(self):
        a = self.args
        if a.merge and a.merge_manifest:
            raise BatchError("give either --merge FILES or --merge-manifest FILE", EXIT_USAGE)
        if not a.output or not a.target:
            raise BatchError("--merge needs --output RESULT.blend and --target NAME (and the scene)", EXIT_USAGE)
        want = parse_frames(a.frames) if a.frames else None
        paths = list(a.merge or [])
        fc = self.farm_chunks
        if a.merge_manifest:
            try:
                paths = fc.read_manifest(a.merge_manifest)
            except OSError as exc:
                raise BatchError(f"cannot read manifest '{a.merge_manifest}': {exc.strerror or exc}")
            if not paths:
                raise BatchError(f"manifest '{a.merge_manifest}' lists no chunks", EXIT_USAGE)
        self.check_output_folders()
        self.open_scene()
        target = bpy.data.objects.get(a.target)
        if target is None or target.type != 'MESH':
            raise BatchError(f"no mesh object named '{a.target}' (the target) in the scene")
        loaded, chunks = {}, []
        for path in paths:
            try:
                with np.load(path) as z:
                    data = {k: z[k] for k in z.files}
            except (OSError, ValueError) as exc:
                raise BatchError(f"cannot read chunk '{path}': {exc}")
            if "frames" not in data or "vertices" not in data:
                raise BatchError(f"'{path}' is not a batch chunk (no frames/vertices)", EXIT_USAGE)
            try:
                fingerprint = json.loads(str(data["fingerprint"])) if "fingerprint" in data else None
            except ValueError:
                fingerprint = None
            v = data["vertices"]
            chunks.append(fc.Chunk(path=path, fingerprint=fingerprint, frames=np.asarray(data["frames"]),
                                   solved=np.asarray(data.get("solved", data["frames"])),
                                   vertex_count=int(v.shape[1]) if v.ndim == 3 else -1,
                                   stored_frames=int(v.shape[0]) if v.ndim == 3 else -1,
                                   format=int(data.get("format", -1))))
            loaded[id(chunks[-1])] = data
        # Everything is checked before anything is written (exit 2 with the reason).
        fits = [(c.fingerprint or {}).get("fits") or {} for c in chunks]
        target_fits = {f.get("target") or None for f in fits}
        names = ", ".join(os.path.basename(str(c.path)) for c in chunks)
        if True in target_fits:
            raise BatchError("--merge: these chunks were solved through a template fit of the target by an older "
                             f"version ({names}), which did not record the fit: solve them again", EXIT_USAGE)
        if len(target_fits) > 1:
            raise BatchError("--merge: the chunks were solved through different template fits of the target, or "
                             f"some without --fit ({names}): fit once, save the scene, and run every chunk from it",
                             EXIT_USAGE)
        target_fit = target_fits.pop()
        if a.fit and target_fit is None:
            raise BatchError(f"--merge --fit: the chunks ({names}) were not solved through a template fit of the "
                             "target: drop --fit", EXIT_USAGE)
        if len({f.get("source") for f in fits}) > 1:
            raise BatchError("--merge: the chunks were solved through different template fits of the source "
                             f"(--fit-source; {names}): fit once, "
                             "save the scene, and run every chunk from it", EXIT_USAGE)
        mine = {"target": target.name, "vertices": len(target.data.vertices),
                "topology": fc.topology_hash(self.mesh_io.polygons(target)),
                "target_rest": fc.coordinates_hash(self.mesh_io.rest_vertices(target))}
        if target_fit is not None:
            # solved on the scene's fit: the solve's topology is the template's, its target the
            # fitted template (in the template's pose), as the chunks recorded them
            self.merge_fit(target, (chunks[0].fingerprint or {}), target_fit, names)
            mine.update(topology=fc.topology_hash(self.mesh_io.polygons(self.merge_template)),
                        target_rest=fc.coordinates_hash(self.fit.solve_world(target)))
        try:
            order = fc.check(chunks, target=mine, frames=want)
        except fc.ChunkMismatch as exc:
            raise BatchError(str(exc), EXIT_USAGE)
        paths = [c.path for c in order]
        fingerprint = order[0].fingerprint or {}
        chunks = [loaded[id(c)] for c in order]
        frames = np.concatenate([c["frames"] for c in chunks]).tolist()
        vertices, boundaries = stitch(chunks)
        reports = [json.loads(str(c["report"])) for c in chunks]
        self.mode = "merge"
        report = {"tool": "contact_shape_transfer batch", "versions": self.versions(), "mode": "merge",
                  "chunks": [{"file": os.path.basename(p), "frames": [int(c["frames"][0]), int(c["frames"][-1])],
                              "solved": [int(c["solved"][0]), int(c["solved"][-1])]}
                             for p, c in zip(paths, chunks)],
                  "boundaries": boundaries, "fingerprint": json.loads(str(chunks[0]["fingerprint"])),
                  "inputs": reports[0].get("inputs"), "settings": reports[0].get("settings"),
                  "frames": {"written": [frames[0], frames[-1]]},
                  "per_frame": [e for r in reports for e in r.get("per_frame", [])],
                  "summary": {"frames": len(frames), "seconds_total": sum(r["summary"]["seconds_total"] for r in reports)},
                  "timings": {}}
        if all("check_inside_mm" in c for c in chunks):   # the chunks' checks, worst over all of them
            self.checks = self.metrics.worst_per_vertex(
                [{"inside_depth_mm": c["check_inside_mm"], "contact": c["check_contact"]} for c in chunks])
        pairs = [r["summary"].get("worst_pair") for r in reports if r.get("summary", {}).get("worst_pair")]
        report["summary"]["worst_pair"] = max(pairs, key=lambda w: w["depth_mm"]) if pairs else None
        inputs = reports[0].get("inputs") or {}
        setup = "ANIMATION:" + "|".join(str(inputs.get(k, "")) for k in ("source", "posed_source", "target"))
        self._rules = []
        if target_fit is not None:
            # the stitched templates (the chunks' solved frames, in the template's topology)
            # driven onto the target's own mesh through the scene's fit, as each chunk drove its own
            known = self.core.settings.field_names()
            settings = self.core.settings.as_settings({k: v for k, v in (report["settings"] or {}).items()
                                                       if k in known})
            vertices = self.drive_character(target, vertices, fingerprint.get("root"), settings, report,
                                            self.mesh_io.polygons(self.merge_template))
        self.write_outputs(target, frames, vertices, report, None, setup)
        if isinstance(vertices, self.core.frame_store.FrameFile):
            vertices.close()
        return EXIT_OK

    def merge_fit(self, target, fingerprint, fit_hash, names):
        """--merge of --fit chunks: the target's template fit from the scene, which must be the
        one the chunks were solved through (its fitted template's hash, ``chunk_fingerprint``).
        Sets ``self.fit``, ``self.fit_info`` and ``self.merge_template`` (the mesh the fit is
        of: the chunks' source, or with --fit-source their template)."""
        fit_store = importlib.import_module(self.pkg.__name__ + ".operators.fit_store")
        template_name = (fingerprint.get("fits") or {}).get("template") or ""
        template = bpy.data.objects.get(template_name)
        if template is None or template.type != 'MESH':
            raise BatchError(f"--merge: '{template_name}', the mesh the chunks' template fit of '{target.name}' is "
                             "of, is not a mesh in the scene", EXIT_USAGE)
        obj = fit_store.find_fit_object(bpy.context.scene, target)
        if obj is None:
            raise BatchError(f"--merge: the chunks ({names}) were solved through a template fit of '{target.name}' "
                             "(--fit), and the scene holds none: fit once (Fit Template, or batch.py --fit on one "
                             "frame, whose output .blend holds the fit), then run every chunk and the merge from "
                             "that scene", EXIT_USAGE)
        stored = fit_store.load_fit(obj, self.mesh_io.polygons(template))
        if self.farm_chunks.coordinates_hash(stored.template_local) != fit_hash:
            raise BatchError(f"--merge: the scene's template fit of '{target.name}' ('{obj.name}') is not the one "
                             f"the chunks ({names}) were solved through: run every chunk and the merge from the "
                             "scene that holds the fit they used", EXIT_USAGE)
        self.fit, self.merge_template = stored, template
        self.fit_info = {"object": obj.name, "reused": True, **stored.report}
        self.log(f"fit: the chunks' template fit of '{target.name}' ('{obj.name}' in the scene)")


def stitch(chunks):
    """Join chunks (sorted, written frames tiling a range) into (f, n, 3) vertices.

    A warm-started sequence carries history: where a planted foot landed decides where the
    body is later. A chunk that started cold W frames early therefore agrees with its
    predecessor up to a horizontal drift plus small local differences. At each boundary the
    later chunk is shifted horizontally by the mean difference over its leading overlap
    (frames the predecessor wrote), and over the predecessor's trailing overlap (frames the
    later chunk writes) the two are cross-faded linearly. Without overlap frames nothing is
    changed. Returns the vertices and, per boundary, the shift (mm) and frames used.
    """
    merged, boundaries = {}, []
    prev_sol, prev_last = None, None
    for c in chunks:
        frames = [int(f) for f in c["frames"]]
        if "solved_vertices" in c:
            sol = {int(f): c["solved_vertices"][i].astype(np.float64) for i, f in enumerate(c["solved"])}
        else:
            sol = {f: c["vertices"][i].astype(np.float64) for i, f in enumerate(frames)}
        if prev_sol is not None:
            lead = [f for f in sorted(sol) if f < frames[0] and f in merged]
            shift = np.zeros(3)
            if lead:
                shift = np.mean([(merged[f] - sol[f]).mean(axis=0) for f in lead], axis=0)
                shift[2] = 0.0  # both stand on the same ground
            for f in sol:
                sol[f] = sol[f] + shift
            tail = [f for f in sorted(prev_sol) if f > prev_last and f in frames]
            for k, f in enumerate(tail):
                w = (k + 1) / (len(tail) + 1)
                sol[f] = (1.0 - w) * prev_sol[f] + w * sol[f]
            boundaries.append({"frame": frames[0], "shift_mm": [float(x) * 1000.0 for x in shift],
                               "aligned_on": len(lead), "cross_faded": len(tail)})
        for f in frames:
            merged[f] = sol[f]
        prev_sol, prev_last = sol, frames[-1]
    order = sorted(merged)
    return np.stack([merged[f] for f in order]), boundaries


def _writable_folder(folder):
    """True when a file can be created in ``folder`` (tried: permission bits do not tell
    for root, read-only mounts or special file systems)."""
    import tempfile
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".batch-probe-"):
            return True
    except OSError:
        return False


def _worst_unmet(per_frame):
    """Per unmet contact group, its worst frame (the farthest pairs), farthest first."""
    worst = {}
    for e in per_frame:
        for u in (e.get("metrics") or {}).get("unmet_contacts", []):
            if u["parts"] not in worst or u["farthest_mm"] > worst[u["parts"]]["farthest_mm"]:
                worst[u["parts"]] = dict(u, frame=e.get("frame"))
    return sorted(worst.values(), key=lambda u: -u["farthest_mm"])


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def main(argv=None) -> int:
    args_list = script_arguments(argv)
    debug = "--debug" in args_list
    pkg = None
    try:
        pkg = load_package()
        core = importlib.import_module(pkg.__name__ + ".core")
        parser = build_parser(core)
        try:
            args = parser.parse_args(args_list)
        except _HelpShown:
            return EXIT_OK
        batch = Batch(args, pkg)
        batch._parse_rules(args_list)
        return batch.run()
    except BatchError as exc:
        print(f"batch: error: {exc}", file=sys.stderr, flush=True)
        return exc.code
    except Exception as exc:  # an unexpected failure is still one line unless --debug
        if isinstance(exc, ValueError) and pkg is not None \
                and type(exc).__module__.startswith(pkg.__name__ + "."):
            # bad input found while reading or solving (mesh_io.MeshInputError, core.TransferError)
            print(f"batch: error: {exc}", file=sys.stderr, flush=True)
            return EXIT_FAILED
        if debug:
            traceback.print_exc()
        msg = str(exc).strip().splitlines()
        print(f"batch: failed: {type(exc).__name__}: {msg[-1] if msg else ''} (--debug shows where)",
              file=sys.stderr, flush=True)
        return EXIT_FAILED


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    sys.exit(code)
