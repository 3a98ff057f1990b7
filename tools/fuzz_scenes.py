# SPDX-License-Identifier: GPL-3.0-or-later
"""Fuzz the scene classes of issue 12 through core, the add-on's operators and the batch.

Draws random cases per class (placement: rotations, translations, scales and lying of
each object; units; segmentation islands; re-run ownership; merges; settings and batch
arguments; wrong types to core), with seeds of its own (not the tests'), runs each
through its path and classifies it:

- ``correct``: a result within 1 mm mean of the aligned scene's (moved with the Source
  rig when the rig moved), or, where no result is expected, the check passes;
- ``refusal``: a typed error (core's TransferError, the add-on's report, the batch's one
  ``batch: error:`` line with exit 1/2) whose message names an object, argument or count;
- ``unexpected refusal``: a clear refusal of a case that has a right answer (counted
  apart: not silently wrong, but a limit worth knowing);
- ``solver noise``: off by more than 1 mm, but no more than the aligned scene's own result
  moves when its Target is perturbed by 1e-9 m noise (core cases: the placement is exact,
  the solver is not continuous at that scale; since session 6 the solver is continuous on
  the runner's cases, so this names a case it is still chaotic on, see docs/solver.md);
- ``silently wrong``: a result off the aligned one, or accepted where the input is wrong;
- ``user data changed``: the user's objects (mesh, groups, shape keys, transform,
  custom properties) differ before/after;
- ``traceback``: any other exception (or a traceback on the batch's stderr);
- ``crash``: the worker process died (segfault, abort).

Usage (from the repository root, with a venv whose Python has ``bpy``)::

    python tools/fuzz_scenes.py --cases 20 --seed 9100 [--sections core,addon,batch]

Each section runs in its own worker process (``--worker``) so that a crash is counted
instead of ending the run; the worker prints one JSON line per case. Counts per
section and class are printed at the end (``--json FILE`` writes every case).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time
import traceback

ROOT = pathlib.Path(__file__).resolve().parent.parent
EXTENSION_ID = "contact_shape_transfer"
PACKAGE = f"bl_ext.user_default.{EXTENSION_ID}"
SECTIONS = ("core", "addon", "batch")
BOUND_MM = 1.0            # "the same result": within 1 mm mean vertex distance
ITERATIONS = 2            # invariance holds whatever the iteration count (tests/test_core_placement.py)
OUTCOMES = ("correct", "refusal", "unexpected refusal", "solver noise", "silently wrong", "user data changed",
            "traceback", "crash")


# --- worker set-up ------------------------------------------------------------------------

def _enable_extension(user_dir):
    """Blender with this checkout enabled as the extension (as tests/conftest.py does)."""
    os.environ["BLENDER_USER_RESOURCES"] = str(user_dir / "resources")
    os.environ["XDG_CACHE_HOME"] = str(user_dir / "cache")
    repo = user_dir / "resources" / "extensions" / "user_default"
    repo.mkdir(parents=True, exist_ok=True)
    link = repo / EXTENSION_ID
    if not link.exists():
        link.symlink_to(ROOT, target_is_directory=True)
    import bpy  # noqa: F401
    import addon_utils

    if addon_utils.enable(PACKAGE, default_set=True) is None:
        raise RuntimeError(f"Blender could not enable {PACKAGE}")
    return sys.modules[PACKAGE]


def _mean_mm(a, b):
    import numpy as np

    return float(np.linalg.norm(np.asarray(a) - np.asarray(b), axis=1).mean() * 1000.0)


def _random_rotation(rng):
    """A uniformly random rotation (3, 3)."""
    import numpy as np

    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _axis_rotation(axis, degrees):
    import numpy as np

    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    t = np.radians(degrees)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def _clear(message, names=()):
    """A refusal is clear when it names an object/argument (quoted, or one of ``names``) or
    gives a number."""
    text = str(message)
    return bool(text) and ("Traceback" not in text) and (
        any(n in text for n in names) or "'" in text or any(c.isdigit() for c in text))


class Case:
    """One drawn case: its class, a description, and the outcome once run."""

    def __init__(self, section, klass, what):
        self.section, self.klass, self.what = section, klass, what
        self.outcome, self.detail = None, ""

    def set(self, outcome, detail=""):
        self.outcome, self.detail = outcome, str(detail)[:400]
        return self

    def as_dict(self):
        return {"section": self.section, "class": self.klass, "case": self.what,
                "outcome": self.outcome, "detail": self.detail}


def _expect_refusal(case, call, errors, names=()):
    """Run call(); a typed error with a clear message is a refusal, a result is wrong."""
    try:
        call()
    except errors as exc:
        return case.set("refusal" if _clear(exc, names) else "silently wrong", f"{type(exc).__name__}: {exc}")
    except Exception as exc:  # noqa: BLE001
        return case.set("traceback", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()[-600:]}")
    return case.set("silently wrong", "accepted")


def _expect_floating(case, call, posed, errors):
    """A rig lifted off (or sunk into) the ground: the motion floats as the scene shows, so
    the result must float with it (its lowest point within 2 cm of the posed source's)."""
    import numpy as np

    try:
        vertices = call()
    except errors as exc:
        return case.set("unexpected refusal", f"{type(exc).__name__}: {exc}")
    except Exception as exc:  # noqa: BLE001
        return case.set("traceback", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()[-600:]}")
    gap = abs(float(np.min(vertices[:, 2]) - np.min(np.asarray(posed)[:, 2])))
    return case.set("correct" if gap < 0.02 else "silently wrong", f"lowest point {gap * 1000:.1f} mm from the posed source's")


def _expect_result(case, call, reference, errors, control=None):
    """Run call() -> vertices; within BOUND_MM of reference is correct. Beyond it, with
    ``control`` (a callable: the aligned scene's result with its Target moved by 1e-9 m
    noise, for two seeds), the case is "solver noise" when that perturbation, which no
    placement can avoid, moves the result at least as far."""
    try:
        vertices = call()
    except errors as exc:
        return case.set("unexpected refusal", f"{type(exc).__name__}: {exc}")
    except Exception as exc:  # noqa: BLE001
        return case.set("traceback", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()[-600:]}")
    off = _mean_mm(vertices, reference)
    if off < BOUND_MM:
        return case.set("correct", f"{off:.3f} mm mean off")
    if control is not None:
        noise = max(_mean_mm(control(seed), reference) for seed in (1, 2))
        return case.set("solver noise" if noise >= off else "silently wrong",
                        f"{off:.3f} mm mean off; 1e-9 m noise on the aligned Target: {noise:.3f} mm")
    return case.set("silently wrong", f"{off:.3f} mm mean off")


# --- core ------------------------------------------------------------------------------------

class CoreCases:
    """Cases through ``core`` on the fixture bodies (the documented sequence of a script:
    ``core.placement.place`` for the scene checks, then ``core.transfer_pose``)."""

    def __init__(self, pkg, rng):
        import numpy as np

        self.np, self.pkg, self.rng = np, pkg, rng
        core = self.core = pkg.core
        bd = core.body_data
        self.topo = bd.load_topology()
        source = bd.load_body("average_male")
        self.source = source.rest
        self.posed = np.asarray(bd.skin(self.topo, source, bd.load_pose("average_male", "hand_on_belly"),
                                        frames=[0])).reshape(-1, 3)
        self.bodies = [n for n in bd.list_bodies() if n != "average_male"]
        self.targets = {}
        self.references = {}
        self.settings = core.Settings(max_iterations=ITERATIONS)

    def target(self, name):
        if name not in self.targets:
            self.targets[name] = self.core.body_data.load_body(name).rest
        return self.targets[name]

    def run(self, source, posed, target, parts=None, settings=None, names=None, axes=None):
        core, topo = self.core, self.topo
        s = settings or self.settings
        core.placement.place(source, posed, target, topo.polygons, s, names, target_axes=axes)
        core.validate(source, posed, target, topo.polygons, parts or topo.parts, topo.root, s, names=names,
                      target_axes=axes)
        return core.transfer_pose(source, posed, target, topo.polygons, parts or topo.parts, topo.root, s,
                                  target_axes=axes).vertices

    def control(self, name, scale=1.0):
        """The aligned scene with the Target moved by 1e-9 m Gaussian noise (seed): how far
        the solver's result moves for a perturbation no placement can avoid."""
        def run(seed):
            noise = self.np.random.default_rng(seed).normal(0.0, 1e-9, self.target(name).shape)
            return self.run(self.source, self.posed, self.target(name) * scale + noise)
        return run

    def reference(self, name, scale=1.0):
        key = (name, scale)
        if key not in self.references:
            self.references[key] = self.run(self.source, self.posed, self.target(name) * scale)
        return self.references[key]

    # classes -------------------------------------------------------------------------
    def placement_target(self, case_for):
        np, rng = self.np, self.rng
        name = str(rng.choice(self.bodies))
        # "object": any rotation, passed as the Target object's axes (what the add-on and the
        # batch pass); "mesh": the rotation in the coordinates themselves (no axes)
        kind = str(rng.choice(["object: any", "object: any", "object: tilt", "mesh: lying or quarter",
                               "mesh: tilt"]))
        if kind == "object: any":
            R = _random_rotation(rng)
        elif kind == "object: tilt":
            R = _axis_rotation(rng.normal(size=3), rng.uniform(5, 175))
        elif kind == "mesh: tilt":
            # a tilt of the coordinates, at least 5° off every axis (a lean under the 3° snap is
            # used as placed: the mesh's own lean, see docs/placement.md)
            while True:
                R = _axis_rotation(rng.normal(size=3), rng.uniform(5, 175))
                if np.degrees(np.arccos(np.clip(np.abs(R[:, 2]).max(), -1, 1))) > 5.0:
                    break
        else:
            R = _axis_rotation(np.eye(3)[int(rng.integers(3))], float(rng.choice([90, -90, 180]))) \
                @ _axis_rotation([0, 0, 1], float(rng.choice([0, 90, 180, 270])))
        shift = rng.uniform(-5, 5, 3)
        case = case_for(f"placement: Target turned and moved ({kind})",
                        f"{name}, rotation {np.round(R, 3).tolist()}, moved {np.round(shift, 2).tolist()}")
        moved = self.target(name) @ R.T + shift
        axes = R if kind.startswith("object") else None
        call = lambda: self.run(self.source, self.posed, moved, axes=axes)  # noqa: E731
        if kind == "mesh: tilt":
            # read from the shape alone, a tilt is a guess (two bodies fit within ~1°): refused
            return _expect_refusal(case, call, self.core.errors.PlacementError, ("tilted",))
        return _expect_result(case, call, self.reference(name), self.core.TransferError, self.control(name))

    def placement_source(self, case_for):
        np, rng = self.np, self.rng
        name = str(rng.choice(self.bodies))
        kind = rng.choice(["about Z", "about Z", "tilt", "lying", "lifted"])
        shift = np.append(rng.uniform(-5, 5, 2), 0.0)
        if kind == "about Z":
            R = _axis_rotation([0, 0, 1], rng.uniform(-180, 180))
        elif kind == "tilt":
            axis = np.append(rng.normal(size=2), rng.normal() * 0.3)
            # data-level: a standing body's long axis is 1-2° off Z (its posture), so a lean
            # up to UPRIGHT_DEGREES (5°) cannot be told from it; the add-on and the batch
            # refuse an object tilted more than 1° (its transform is known there)
            R = _axis_rotation(axis, rng.uniform(6, 60))
        elif kind == "lying":
            R = _axis_rotation(np.append(rng.normal(size=2), 0.0), rng.choice([90, -90, 180]))
        else:
            R = np.eye(3)
            shift[2] = rng.choice([-1, 1]) * rng.uniform(0.15, 1.0)
        case = case_for(f"placement: Source rig {kind}",
                        f"target {name}, rotation {np.round(R, 3).tolist()}, moved {np.round(shift, 2).tolist()}")
        src, posed = self.source @ R.T + shift, self.posed @ R.T + shift
        call = (lambda: self.run(src, posed, self.target(name)))
        if kind == "lifted" and shift[2] > 0:
            return _expect_floating(case, call, posed, self.core.TransferError)
        if kind == "lifted":   # sunk into the ground: the per-frame check the add-on and batch run
            def call():
                self.core.placement.check_posed_frames(src, [posed], self.topo.polygons, ground=0.0)
                return self.run(src, posed, self.target(name))
        if kind == "about Z":
            ref = self.reference(name) @ R.T + shift
            return _expect_result(case, call, ref, self.core.TransferError,
                                  lambda seed: self.control(name)(seed) @ R.T + shift)
        return _expect_refusal(case, call, (self.core.errors.PlacementError, self.core.errors.UnitsError))

    def units(self, case_for):
        np, rng = self.np, self.rng
        name = str(rng.choice(self.bodies))
        who = rng.choice(["target", "target", "source", "posed"])
        factors = [0.001, 0.01, 0.0254, 0.1, 10.0, 39.37, 100.0] + ([0.3048] if who == "target" else [])
        factor = float(rng.choice(factors) * rng.uniform(0.9, 1.1))
        case = case_for(f"units: {who} scaled", f"target {name}, {who} x {factor:.4g}")
        src, posed, tgt = self.source, self.posed, self.target(name)
        if who == "target":
            tgt = tgt * factor
        elif who == "source":
            src, posed = src * factor, posed * factor
        else:
            posed = posed * factor + [0.5, 0.0, 0.0]
        return _expect_refusal(case, lambda: self.run(src, posed, tgt), self.core.errors.UnitsError,
                               ("m tall", "times the size"))

    def units_in_range(self, case_for):
        """A Target of another size (within the ratio), turned: the aligned result of that size."""
        np, rng = self.np, self.rng
        name = str(rng.choice(self.bodies))
        factor = float(rng.choice([0.8, 1.25]))
        R = _random_rotation(rng)
        case = case_for("units: Target of another size, turned", f"{name} x {factor}, rotation {np.round(R, 3).tolist()}")
        moved = (self.target(name) * factor) @ R.T
        return _expect_result(case, lambda: self.run(self.source, self.posed, moved, axes=R),
                              self.reference(name, factor), self.core.TransferError, self.control(name, factor))

    def islands(self, case_for):
        np, rng = self.np, self.rng
        parts = {k: np.asarray(v) for k, v in self.topo.parts.items()}
        names = list(parts)
        kind = rng.choice(["two parts in one", "a blob moved"])
        if kind == "two parts in one":
            pairs = [("hand.L", "hand.R"), ("foot.L", "foot.R"), ("hand.L", "foot.R"), ("upperarm.L", "thigh.R"),
                     ("forearm.R", "shin.L")]
            a, b = pairs[int(rng.integers(len(pairs)))]
            if a not in parts or b not in parts:
                a, b = names[1], names[-1]
            merged = np.sort(np.concatenate([parts.pop(a), parts.pop(b)]))
            parts[f"{a}+{b}"] = merged
            what = f"one group for {a} and {b}"
            expect = "error"
        else:
            # k vertices of a part's interior handed to another, non-adjacent part
            a, b = str(rng.choice(names)), str(rng.choice(names))
            while b == a:
                b = str(rng.choice(names))
            polygons = np.asarray(self.topo.polygons)
            label = self.topo.labels()
            ia = names.index(a)
            inner = np.setdiff1d(parts[a], np.unique(polygons[(label[polygons] != ia).any(axis=1)]))
            seed = int(rng.choice(inner))
            k = int(rng.choice([1, 3, 8, 9, 30, 200]))
            # grow a blob of k vertices from seed over the polygons, within the interior
            blob, frontier = {seed}, [seed]
            inner_set = set(inner.tolist())
            adj = {}
            for poly in polygons:
                for v in poly:
                    adj.setdefault(int(v), set()).update(int(x) for x in poly)
            while frontier and len(blob) < k:
                v = frontier.pop(0)
                for w in sorted(adj[v]):
                    if w in inner_set and w not in blob and len(blob) < k:
                        blob.add(w)
                        frontier.append(w)
            blob = np.array(sorted(blob))
            parts[a] = np.setdiff1d(parts[a], blob)
            parts[b] = np.sort(np.concatenate([parts[b], blob]))
            what = f"{len(blob)} inner vertices of {a} given to {b}"
            expect = "error" if len(blob) > self.core.parts.STRAY_VERTICES else "stray"
        case = case_for(f"islands: {kind}", what)
        core, topo = self.core, self.topo
        call = lambda: core.validate(self.source, self.posed, self.source, topo.polygons, parts, topo.root)  # noqa: E731
        if expect == "error":
            return _expect_refusal(case, call, core.errors.PartIslandError, ("separate pieces",))
        try:
            call()
        except core.errors.PartIslandError as exc:
            return case.set("silently wrong", f"a stray refused: {exc}")
        except core.TransferError as exc:
            return case.set("unexpected refusal", f"{type(exc).__name__}: {exc}")
        except Exception as exc:  # noqa: BLE001
            return case.set("traceback", f"{type(exc).__name__}: {exc}")
        return case.set("correct", "a stray of at most STRAY_VERTICES is accepted")

    def settings_values(self, case_for):
        import math

        np, rng = self.np, self.rng
        core = self.core
        rows = [(name, kind, rng_) for _g, group in core.settings.CHECKS for name, kind, rng_ in group]
        name, kind, allowed = rows[int(rng.integers(len(rows)))]
        bad = []
        if kind in ("float", "int"):
            lo, hi, lo_open, hi_open = allowed
            if math.isfinite(lo):
                bad.append(lo - (1 if kind == "int" else abs(lo) * 0.5 + 0.1))
                if lo_open:
                    bad.append(lo)
            if math.isfinite(hi):
                bad.append(hi * 2 + 1 if kind == "int" else hi * 2 + 1.0)
            bad += [math.nan, "3", [1.0]]
            if kind == "int":
                bad.append(2.5)
            if kind == "float" and math.isfinite(hi):
                bad.append(math.inf)
        elif kind == "bool":
            bad += [1, "yes", None]
        else:
            bad += ["Fast", 3, None] if name != "start" else ["part", 3]
        value = bad[int(rng.integers(len(bad)))]
        case = case_for("settings: bad value", f"{name} = {value!r}")
        try:
            settings = core.Settings(**{name: value})
        except TypeError as exc:
            return case.set("traceback", f"TypeError building Settings: {exc}")
        return _expect_refusal(case, lambda: core.transfer_pose(
            self.source, self.posed, self.source, self.topo.polygons, self.topo.parts, self.topo.root, settings),
            core.errors.SettingsError, (name,))

    def wrong_types(self, case_for):
        np, rng = self.np, self.rng
        core, topo = self.core, self.topo
        args = {"source_rest": self.source, "source_posed": self.posed, "target_rest": self.source,
                "polygons": topo.polygons, "parts": topo.parts, "root": topo.root, "settings": self.settings}
        arg = str(rng.choice(list(args)))
        values = {
            "source_rest": [None, "verts", self.source[:-1], self.source[:, :2], self.source.astype(object),
                            _nan_at(self.source, rng), _huge_at(self.source, rng), self.source.tolist()[:5]],
            "polygons": [None, "faces", np.asarray(topo.polygons, dtype=float), np.arange(12), [[0, 1]],
                         np.asarray(topo.polygons) + len(self.source)],
            "parts": [None, list(topo.parts.values()), {k: set(v.tolist()) for k, v in topo.parts.items()},
                      {k: np.asarray(v, dtype=float) for k, v in topo.parts.items()}, {}],
            "root": [None, 3, "nope", ["hips"]],
            "settings": [[("max_iterations", 2)], {"max_iteration": 2}, "fast", 3],
        }
        values["source_posed"] = values["source_rest"]
        values["target_rest"] = values["source_rest"]
        pick = values[arg][int(rng.integers(len(values[arg])))]
        shown = pick if isinstance(pick, (str, int, type(None))) else type(pick).__name__ + (
            f" {np.asarray(pick, dtype=object).shape}" if hasattr(pick, "__len__") else "")
        case = case_for(f"wrong types: {arg}", f"{arg} = {shown}")
        bad = dict(args, **{arg: pick})
        fn = rng.choice(["transfer_pose", "validate", "detect_contacts"])
        if fn == "detect_contacts":
            bad.pop("target_rest")
            if arg == "target_rest":
                return case.set("correct", "(target not an argument of detect_contacts)")
        return _expect_refusal(case, lambda: getattr(core, fn)(**bad), core.TransferError,
                               (arg, arg.replace("_", " ")))

    CLASSES = ("placement_target", "placement_source", "units", "units_in_range", "islands",
               "settings_values", "wrong_types")


def _nan_at(v, rng):
    import numpy as np

    w = np.array(v)
    w[int(rng.integers(len(w))), int(rng.integers(3))] = rng.choice([np.nan, np.inf, -np.inf])
    return w


def _huge_at(v, rng):
    import numpy as np

    w = np.array(v)
    w[int(rng.integers(len(w))), int(rng.integers(3))] = float(rng.choice([3.4e38, 1e30, -2e4]))
    return w


# --- the add-on -----------------------------------------------------------------------------

FRAME = 12


def _object_state(obj):
    """A digest of what the user owns in an object: transform, parent, custom properties,
    mesh coordinates and faces, vertex groups with weights, shape keys, pose."""
    import numpy as np

    h = hashlib.blake2b(digest_size=16)
    h.update(repr((obj.type, obj.parent.name if obj.parent else None, obj.data.name if obj.data else None)).encode())
    h.update(np.array(obj.matrix_world, dtype=np.float64).tobytes())
    h.update(repr(sorted((k, repr(obj[k])) for k in obj.keys() if not k.startswith("_"))).encode())
    if obj.type == 'MESH':
        mesh = obj.data
        co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
        h.update(co.tobytes())
        loops = np.empty(len(mesh.loops), dtype=np.int32)
        mesh.loops.foreach_get("vertex_index", loops)
        h.update(loops.tobytes())
        h.update(repr([g.name for g in obj.vertex_groups]).encode())
        weights = [(v.index, g.group, round(g.weight, 6)) for v in mesh.vertices for g in v.groups]
        h.update(repr(weights).encode())
        if mesh.shape_keys:
            for block in mesh.shape_keys.key_blocks:
                kc = np.empty(len(block.data) * 3, dtype=np.float32)
                block.data.foreach_get("co", kc)
                h.update(block.name.encode() + kc.tobytes() + repr(block.value).encode())
        h.update(repr(sorted((k, repr(mesh[k])) for k in mesh.keys())).encode())
    elif obj.type == 'ARMATURE':
        action = obj.animation_data.action if obj.animation_data else None
        h.update(repr(action.name if action else None).encode())
        if action is None:   # with an action the pose is evaluated from it (the playhead), not stored
            for bone in obj.pose.bones:
                h.update(bone.name.encode() + np.array(bone.matrix_basis, dtype=np.float64).tobytes())
        else:
            h.update(repr((len(action.frame_range), tuple(action.frame_range))).encode())
    return h.hexdigest()


class AddonCases:
    """Cases through the panel's operators on the demo scene (Add Demo Characters)."""

    def __init__(self, pkg, rng, work):
        import bpy
        import numpy as np

        self.np, self.bpy, self.pkg, self.rng = np, bpy, pkg, rng
        self.mesh_io = pkg.operators.mesh_io
        bpy.ops.wm.read_homefile(use_empty=True)
        assert bpy.ops.shape_transfer.add_demo_characters() == {'FINISHED'}
        self.blend = str(work / "demo.blend")
        bpy.ops.wm.save_as_mainfile(filepath=self.blend)
        settings = self.open()
        self.aligned = self.transfer(settings)
        self.bad = None

    def open(self):
        bpy = self.bpy
        bpy.ops.wm.open_mainfile(filepath=self.blend, load_ui=False)
        settings = bpy.context.scene.shape_transfer
        settings.iterations = ITERATIONS
        return settings

    def transfer(self, settings):
        bpy = self.bpy
        bpy.context.scene.frame_set(FRAME)
        assert bpy.ops.shape_transfer.transfer_pose() == {'FINISHED'}
        return self.mesh_io.posed_vertices(settings.report_result, frame=FRAME)

    def owned(self):
        """The objects the scene's result records own (the add-on's; replaced by a re-run)."""
        records = self.bpy.context.scene.get(self.mesh_io.RESULTS_PROPERTY) or {}
        out = set()
        for key in records.keys():
            obj = records[key].get("object")
            if obj is not None:
                out.add(obj.name)
        return out

    def census(self):
        bpy = self.bpy
        return {o.name: _object_state(o) for o in bpy.data.objects if o.name not in self.owned()}

    def changed(self, before):
        after = self.census()
        return sorted(name for name, digest in before.items() if after.get(name) != digest)

    def run_case(self, case, body, expect_result=None, reference=None, names=()):
        """body(settings) sets the scene up and returns a callable that runs the operator(s)."""
        bpy = self.bpy
        settings = self.open()
        call = body(settings)
        bpy.context.scene.frame_set(FRAME)
        bpy.context.view_layer.update()
        before = self.census()
        frame = bpy.context.scene.frame_current
        try:
            out = call()
        except RuntimeError as exc:
            text = str(exc)
            if "failed unexpectedly" in text or "Traceback" in text:
                return case.set("traceback", text)
            changed = self.changed(before)
            if changed:
                return case.set("user data changed", f"refused ({text}) but changed {changed}")
            if expect_result:
                return case.set("unexpected refusal", text)
            return case.set("refusal" if _clear(text, names) else "silently wrong", text)
        except Exception as exc:  # noqa: BLE001
            return case.set("traceback", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()[-600:]}")
        changed = self.changed(before)
        if changed:
            return case.set("user data changed", f"changed {changed}")
        if bpy.context.scene.frame_current != frame:
            return case.set("user data changed", f"playhead moved {frame} -> {bpy.context.scene.frame_current}")
        if expect_result is None:
            return case.set("correct" if out is None else "silently wrong", out or "")
        if not expect_result:
            return case.set("silently wrong", "accepted")
        if expect_result == "floating":
            import numpy as np

            gap = abs(float(np.min(out[:, 2]) - np.min(reference[:, 2])))
            return case.set("correct" if gap < 0.02 else "silently wrong", f"lowest point {gap * 1000:.1f} mm off")
        off = _mean_mm(out, reference)
        return case.set("correct" if off < BOUND_MM else "silently wrong", f"{off:.3f} mm mean off")

    def _matrix(self, R, shift):
        from mathutils import Matrix

        m = Matrix.Identity(4)
        for i in range(3):
            for j in range(3):
                m[i][j] = float(R[i, j])
            m[i][3] = float(shift[i])
        return m

    # classes -------------------------------------------------------------------------
    def placement_target(self, case_for):
        np, rng = self.np, self.rng
        R = _random_rotation(rng) if rng.random() < 0.6 else _axis_rotation(rng.normal(size=3), rng.uniform(5, 90))
        shift = rng.uniform(-4, 4, 3)
        applied = bool(rng.random() < 0.3)
        quarter = applied and bool(rng.random() < 0.5)
        if quarter:   # quarter turns in the mesh are read exactly; other tilts there are refused
            R = _axis_rotation(np.eye(3)[int(rng.integers(3))], float(rng.choice([90, -90, 180])))
        elif applied and np.degrees(np.arccos(np.clip(np.abs(R[:, 2]).max(), -1, 1))) < 5.0:
            R = _axis_rotation([1.0, 0.3, 0.0], 37.0)
        case = case_for("placement: Target object turned and moved" + (" (applied to its mesh)" if applied else ""),
                        f"rotation {np.round(R, 3).tolist()}, moved {np.round(shift, 2).tolist()}")
        m = self._matrix(R, shift)

        def body(settings):
            target = settings.target
            if applied:
                target.data.transform(m @ target.matrix_world)
                target.matrix_world = self._matrix(np.eye(3), [0, 0, 0])
            else:
                target.matrix_world = m @ target.matrix_world
            return lambda: self.transfer(settings)
        if applied and not quarter:
            return self.run_case(case, body, False, names=("tilted",))
        return self.run_case(case, body, True, self.aligned)

    def placement_source(self, case_for):
        np, rng = self.np, self.rng
        kind = str(rng.choice(["about Z", "about Z", "tilt", "lying", "lifted"]))
        shift = np.append(rng.uniform(-4, 4, 2), 0.0)
        if kind == "about Z":
            R = _axis_rotation([0, 0, 1], rng.uniform(-180, 180))
        elif kind == "tilt":
            R = _axis_rotation(np.append(rng.normal(size=2), 0.3 * rng.normal()), rng.uniform(3, 60))
        elif kind == "lying":
            R = _axis_rotation(np.append(rng.normal(size=2), 0.0), float(rng.choice([90, -90, 180])))
        else:
            R = np.eye(3)
            shift[2] = rng.choice([-1, 1]) * rng.uniform(0.15, 1.0)
        case = case_for(f"placement: Source rig {kind}", f"rotation {np.round(R, 3).tolist()}, moved "
                                                         f"{np.round(shift, 2).tolist()}")
        m = self._matrix(R, shift)

        def body(settings):
            rig = self.mesh_io.armature_of(settings.source)
            rig.matrix_world = m @ rig.matrix_world
            return lambda: self.transfer(settings)
        if kind == "about Z":
            return self.run_case(case, body, True, self.aligned @ R.T + shift)
        if kind == "lifted" and shift[2] > 0:   # the motion floats as the scene shows: so does the result
            return self.run_case(case, body, "floating", self.aligned + shift)
        return self.run_case(case, body, False, names=("average_male",))

    def units(self, case_for):
        rng = self.rng
        who = str(rng.choice(["Target object", "Source rig"]))
        factor = float(rng.choice([0.001, 0.01, 0.0254, 0.1, 10.0, 39.37, 100.0]) * rng.uniform(0.9, 1.1))
        case = case_for(f"units: {who} scaled", f"x {factor:.4g}")

        def body(settings):
            obj = settings.target if who == "Target object" else self.mesh_io.armature_of(settings.source)
            obj.scale = [s * factor for s in obj.scale]
            return lambda: self.transfer(settings)
        return self.run_case(case, body, False, names=("m tall", "times the size"))

    def islands(self, case_for):
        rng = self.rng
        pairs = [("hand.L", "hand.R"), ("foot.L", "foot.R"), ("hand.L", "foot.R"), ("upperarm.L", "thigh.R")]
        a, b = pairs[int(rng.integers(len(pairs)))]
        case = case_for("islands: one vertex group for two parts", f"{a} + {b}")

        def body(settings):
            from importlib import import_module

            seg = import_module(self.pkg.__name__ + ".operators.segmentation")
            source = settings.source
            groups = self.mesh_io.parts_from_vertex_groups(source, [a, b])
            import numpy as np

            source.vertex_groups.new(name="both").add(np.concatenate([groups[a], groups[b]]).tolist(), 1.0,
                                                      'REPLACE')
            names = [n for n in seg.PART_NAMES if n not in (a, b)] + ["both"]
            seg.fill_part_list(settings, source, names=names, root="hips")

            def run():
                bpy = self.bpy
                bpy.ops.shape_transfer.validate_segmentation()
                if settings.validation_ok or "2 separate pieces" not in settings.validation:
                    return f"Validate Segmentation passed: {settings.validation[:200]}"
                self.transfer(settings)
            return run
        # validation must say it (then the transfer must refuse)
        return self.run_case(case, body, False, names=("separate pieces",))

    def ownership(self, case_for):
        rng = self.rng
        action = str(rng.choice(["re-run", "delete the original, re-run", "rename the original, re-run",
                                 "rename the copy, re-run", "move and edit the copy, delete the original, re-run"]))
        linked = bool(rng.random() < 0.3)
        case = case_for("ownership: a kept duplicate and a re-run", f"{'Alt' if linked else 'Shift'}+D, {action}")
        bpy = self.bpy
        settings = self.open()
        try:
            self.transfer(settings)
            original = settings.report_result
            for o in bpy.context.view_layer.objects:
                o.select_set(o == original)
            bpy.context.view_layer.objects.active = original
            before_objects = set(bpy.data.objects)
            with bpy.context.temp_override(active_object=original, object=original, selected_objects=[original],
                                           selected_editable_objects=[original]):
                bpy.ops.object.duplicate(linked=linked)
            (copy,) = set(bpy.data.objects) - before_objects
            if "move" in action:
                copy.location = (3.0, 0.0, 0.0)
            if "rename the copy" in action:
                copy.name = "my kept version"
            if "rename the original" in action:
                original.name = "my renamed result"
            bpy.context.view_layer.update()   # matrix_world follows the moved location only now
            kept = {copy.name: _object_state(copy)}
            if "rename the original" in action:
                kept[original.name] = _object_state(original)
            if "delete" in action:
                with bpy.context.temp_override(active_object=original, object=original, selected_objects=[original],
                                               selected_editable_objects=[original]):
                    bpy.ops.object.delete()
            users = {o.name: _object_state(o) for o in bpy.data.objects if o.name not in self.owned()}
            settings.weight_shape = 1.5  # the re-run gives another result
            self.transfer(settings)
        except RuntimeError as exc:
            return case.set("unexpected refusal", str(exc))
        except Exception as exc:  # noqa: BLE001
            return case.set("traceback", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()[-600:]}")
        changed = [n for n, d in {**users, **kept}.items()
                   if bpy.data.objects.get(n) is None or _object_state(bpy.data.objects[n]) != d]
        if changed:
            return case.set("user data changed", f"changed {changed}")
        return case.set("correct", f"kept {sorted(kept)}; result '{settings.report_result.name}'")

    CLASSES = ("placement_target", "placement_source", "units", "islands", "ownership")


# --- the batch ------------------------------------------------------------------------------

class BatchCases:
    """Cases through batch.py in a subprocess, on scenes saved with the objects moved."""

    FAST = ["--max-iterations", str(ITERATIONS), "--quiet", "--frame", "5"]

    def __init__(self, pkg, rng, work):
        import bpy
        import numpy as np

        self.np, self.bpy, self.pkg, self.rng, self.work = np, bpy, pkg, rng, work
        self.mesh_io = pkg.operators.mesh_io
        bpy.ops.wm.read_homefile(use_empty=True)
        assert bpy.ops.shape_transfer.add_demo_characters() == {'FINISHED'}
        self.blend = work / "demo.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(self.blend))
        self.count = 0
        run, out = self.batch(self.blend, ["--source", "average_male", "--target", "child", *self.FAST])
        if run.returncode != 0:
            raise RuntimeError(f"the aligned batch run failed: {run.stderr[-1000:]}")
        self.aligned = self.result(out)
        self.chunks = None

    def batch(self, scene, args, output=True):
        self.count += 1
        out = self.work / f"out{self.count}.blend"
        env = dict(os.environ, BLENDER_USER_RESOURCES=str(self.work / f"u{self.count}"),
                   XDG_CACHE_HOME=str(self.work / f"c{self.count}"))
        argv = [sys.executable, str(ROOT / "batch.py")] + ([str(scene)] if scene else []) + [str(a) for a in args]
        if output and "--output" not in argv:
            argv += ["--output", str(out)]
        run = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=str(self.work), timeout=600)
        for d in (f"u{self.count}", f"c{self.count}"):
            shutil.rmtree(self.work / d, ignore_errors=True)
        return run, out

    def result(self, out, frame=5):
        bpy = self.bpy
        bpy.ops.wm.open_mainfile(filepath=str(out), load_ui=False)
        obj = next(o for o in bpy.data.objects if o.get(self.mesh_io.SETUP_PROPERTY))
        return self.mesh_io.posed_vertices(obj, frame=frame)

    def scene(self, name, matrix=None, scale=None):
        bpy = self.bpy
        bpy.ops.wm.open_mainfile(filepath=str(self.blend), load_ui=False)
        obj = bpy.data.objects[name]
        if matrix is not None:
            obj.matrix_world = matrix @ obj.matrix_world
        if scale is not None:
            obj.scale = [s * scale for s in obj.scale]
        path = self.work / f"scene{self.count + 1}.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(path))
        return path

    def classify(self, case, run, out, expect_result, reference=None, codes=(1, 2)):
        err = run.stderr
        if run.returncode < 0:
            return case.set("crash", f"signal {-run.returncode}: {err[-300:]}")
        if "Traceback" in err or "batch: failed:" in err:
            return case.set("traceback", err[-600:])
        lines = [ln for ln in err.splitlines() if ln.strip()]
        if run.returncode != 0:
            if expect_result:
                return case.set("unexpected refusal", err[-300:])
            clear = (run.returncode in codes and len(lines) == 1 and lines[0].startswith("batch: error:")
                     and _clear(lines[0]) and not out.exists())
            return case.set("refusal" if clear else "silently wrong", f"exit {run.returncode}: {err[-300:]}")
        if not expect_result:
            return case.set("silently wrong", f"exit 0: {err[-200:]}")
        off = _mean_mm(self.result(out), reference)
        return case.set("correct" if off < BOUND_MM else "silently wrong", f"{off:.3f} mm mean off")

    def _matrix(self, R, shift):
        return AddonCases._matrix(None, R, shift)

    # classes -------------------------------------------------------------------------
    def placement(self, case_for):
        np, rng = self.np, self.rng
        who = str(rng.choice(["Target", "Target", "Source rig"]))
        if who == "Target":
            kind = "any"
            R = _random_rotation(rng)
            shift = rng.uniform(-4, 4, 3)
        else:
            kind = str(rng.choice(["about Z", "tilt", "lying"]))
            shift = np.append(rng.uniform(-4, 4, 2), 0.0)
            R = (_axis_rotation([0, 0, 1], rng.uniform(-180, 180)) if kind == "about Z" else
                 _axis_rotation(np.append(rng.normal(size=2), 0.0),
                                rng.uniform(3, 60) if kind == "tilt" else float(rng.choice([90, -90]))))
        case = case_for(f"placement: {who} {kind}", f"rotation {np.round(R, 3).tolist()}, moved "
                                                    f"{np.round(shift, 2).tolist()}")
        scene = self.scene("child" if who == "Target" else "average_male_rig", self._matrix(R, shift))
        run, out = self.batch(scene, ["--source", "average_male", "--target", "child", *self.FAST])
        if who == "Target":
            return self.classify(case, run, out, True, self.aligned)
        if kind == "about Z":
            return self.classify(case, run, out, True, self.aligned @ R.T + shift)
        return self.classify(case, run, out, False)

    def units(self, case_for):
        rng = self.rng
        who = str(rng.choice(["child", "average_male_rig"]))
        factor = float(rng.choice([0.01, 0.0254, 0.1, 10.0, 100.0]) * rng.uniform(0.9, 1.1))
        case = case_for("units: object scaled", f"{who} x {factor:.4g}")
        scene = self.scene(who, scale=factor)
        run, out = self.batch(scene, ["--source", "average_male", "--target", "child", *self.FAST, "--no-metrics"])
        return self.classify(case, run, out, False)

    def arguments(self, case_for):
        import math

        rng = self.rng
        base = ["--source", "average_male", "--target", "child", "--max-iterations", "1", "--quiet"]
        fields = [("--max-iterations", [-1, 0, 10 ** 7]), ("--contact-threshold", [-1.0, 0.0, 1e9]),
                  ("--ground-height", [math.nan, math.inf, 1e7]), ("--tolerance", [math.inf, -0.5, 2.0]),
                  ("--warm-iterations", [0, -3]), ("--filter-strength", [2.0, -1.0, math.nan]),
                  ("--threshold-ratio", [0.0, 0.9]), ("--epsilon", [-0.3, math.inf]),
                  ("--max-height-ratio", [0.5, -2.0]), ("--gamma-shape", [-1.0, 1e30])]
        kind = str(rng.choice(["setting", "setting", "rule", "output", "frames", "object"]))
        extra, scene, output = [], self.blend, True
        if kind == "setting":
            flag, values = fields[int(rng.integers(len(fields)))]
            value = values[int(rng.integers(len(values)))]
            extra = [flag, str(value)]
            if flag.startswith("--filter") or flag.startswith("--warm"):
                extra += ["--frames", "1:2"]
            else:
                extra += ["--frame", "5"]
        elif kind == "rule":
            typo = str(rng.choice(["belly:hand.r", "hand.X:belly", "bely:*", "foot.L:grund", "nose:hand.L"]))
            extra = [str(rng.choice(["--keep", "--drop"])), typo, "--frame", "5"]
        elif kind == "output":
            which = str(rng.choice(["the scene", "a folder", "a missing folder"]))
            target = {"the scene": self.blend, "a folder": self.work,
                      "a missing folder": self.work / "nope" / "out.blend"}[which]
            extra, output = ["--frame", "5", "--output", str(target)], False
            kind = f"output is {which}"
        elif kind == "frames":
            extra = [str(rng.choice(["--frames", "--frame"])), str(rng.choice(["10:5", "abc", "1:x", "", "5:"]))]
        else:
            base = ["--source", str(rng.choice(["average_mal", "Average_Male", "child_rig"])), "--target", "child",
                    "--quiet", "--frame", "5"]
        case = case_for(f"arguments: {kind}", " ".join(extra or base[:2]))
        before = self.blend.stat().st_mtime_ns
        run, out = self.batch(scene, base + extra, output=output)
        if self.blend.stat().st_mtime_ns != before:
            return case.set("user data changed", "the input scene was rewritten")
        return self.classify(case, run, out, False)

    def merges(self, case_for):
        rng = self.rng
        if self.chunks is None:
            self.chunks = {}
            specs = {"child 1-2": ("child", "1:2", []), "child 3-4": ("child", "3:4", []),
                     "fat 3-4": ("fat_male", "3:4", []), "child 3-4 other settings": ("child", "3:4",
                                                                                     ["--gamma-shape", "2"]),
                     "child 4-5": ("child", "4:5", [])}
            for key, (target, frames, extra) in specs.items():
                chunk = self.work / f"chunk_{key.replace(' ', '_')}.npz"
                run, _ = self.batch(self.blend, ["--source", "average_male", "--target", target, "--frames", frames,
                                                 "--max-iterations", "1", "--quiet", "--no-metrics",
                                                 "--chunk", chunk, *extra])
                if run.returncode != 0:
                    raise RuntimeError(f"chunk {key} failed: {run.stderr[-500:]}")
                self.chunks[key] = chunk
        combos = [(["child 1-2", "fat 3-4"], "child", False, "chunks of two targets"),
                  (["child 1-2", "child 3-4"], "fat_male", False, "chunks solved for another target"),
                  (["child 1-2", "child 3-4 other settings"], "child", False, "chunks of other settings"),
                  (["child 1-2", "child 4-5"], "child", False, "a gap (frame 3)"),
                  (["child 3-4", "child 4-5"], "child", False, "overlapping chunks"),
                  (["child 1-2", "child 3-4"], "child", True, "matching chunks")]
        keys, target, ok, what = combos[int(rng.integers(len(combos)))]
        case = case_for("merges", what)
        run, out = self.batch(self.blend, ["--merge", *[self.chunks[k] for k in keys], "--target", target])
        if ok:
            if run.returncode != 0:
                return case.set("unexpected refusal", run.stderr[-300:])
            return case.set("correct", "merged")
        return self.classify(case, run, out, False, codes=(2,))

    CLASSES = ("placement", "units", "arguments", "merges")


# --- driver ---------------------------------------------------------------------------------

def worker(section, seed, cases, start):
    """Run cases start.. of a section, one JSON line each (a 'start' line before each case)."""
    import numpy as np

    work = pathlib.Path(tempfile.mkdtemp(prefix=f"cst-fuzz-{section}-"))
    try:
        pkg = _enable_extension(work / "user")
        rng = np.random.default_rng([seed, SECTIONS.index(section)])
        runner = {"core": lambda: CoreCases(pkg, rng), "addon": lambda: AddonCases(pkg, rng, work),
                  "batch": lambda: BatchCases(pkg, rng, work)}[section]()
        classes = runner.CLASSES
        for index in range(cases * len(classes)):
            klass = classes[index % len(classes)]
            # every case draws from its own stream, so a restart after a crash replays the rest
            runner.rng = rng = np.random.default_rng([seed, SECTIONS.index(section), index])
            if index < start:
                continue
            print(json.dumps({"start": index, "class": klass}), flush=True)
            t0 = time.perf_counter()
            case = getattr(runner, klass)(lambda k, what: Case(section, k, what))
            row = case.as_dict()
            row.update(index=index, seconds=round(time.perf_counter() - t0, 2))
            print(json.dumps(row), flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def run_section(section, seed, cases, python):
    rows, start = [], 0
    while True:
        proc = subprocess.Popen([python, __file__, "--worker", section, "--seed", str(seed), "--cases", str(cases),
                                 "--start", str(start)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        pending = None
        for line in proc.stdout:
            if not line.startswith("{"):
                continue
            data = json.loads(line)
            if "start" in data:
                pending = data
                continue
            pending = None
            rows.append(data)
            print(f"  [{section}] {data['outcome']:>18}  {data['class']}: {data['case'][:90]}"
                  + (f"  ({data['detail'][:120]})" if data['outcome'] not in ('correct', 'refusal') else ""),
                  flush=True)
        err = proc.stderr.read()
        code = proc.wait()
        if pending is None:
            if code != 0:
                rows.append({"section": section, "class": "worker set-up", "case": "", "outcome": "traceback",
                             "detail": err[-800:]})
            return rows
        rows.append({"section": section, "class": pending["class"], "case": f"case {pending['start']}",
                     "outcome": "crash", "detail": f"exit {code}: {err[-400:]}", "index": pending["start"]})
        start = pending["start"] + 1


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=10, help="cases per class (default 10)")
    ap.add_argument("--seed", type=int, default=9100, help="seed (the tests use others; default 9100)")
    ap.add_argument("--sections", default=",".join(SECTIONS), help="core,addon,batch")
    ap.add_argument("--json", help="write every case to this file")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--start", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(args.worker, args.seed, args.cases, args.start)
        return 0
    rows = []
    t0 = time.perf_counter()
    for section in args.sections.split(","):
        print(f"{section}: {args.cases} cases per class, seed {args.seed}", flush=True)
        rows += run_section(section, args.seed, args.cases, sys.executable)
    counts = {}
    for r in rows:
        counts.setdefault((r["section"], r["class"]), {}).setdefault(r["outcome"], 0)
        counts[(r["section"], r["class"])][r["outcome"]] += 1
    print(f"\n{'section':8} {'class':48} " + " ".join(f"{o[:10]:>10}" for o in OUTCOMES))
    for (section, klass), c in sorted(counts.items()):
        print(f"{section:8} {klass[:48]:48} " + " ".join(f"{c.get(o, 0):>10}" for o in OUTCOMES))
    total = {o: sum(1 for r in rows if r["outcome"] == o) for o in OUTCOMES}
    print(f"{'total':8} {len(rows):<48} " + " ".join(f"{total[o]:>10}" for o in OUTCOMES))
    print(f"{time.perf_counter() - t0:.0f} s")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(rows, indent=1), encoding="utf-8")
    bad = sum(total[o] for o in ("silently wrong", "user data changed", "traceback", "crash"))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
