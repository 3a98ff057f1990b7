# SPDX-License-Identifier: GPL-3.0-or-later
"""The benchmark: every method on every case, one table, one JSON file.

Run from the Blender-5.0.1 virtual environment (``make bench`` / ``make bench-quick``):

    .venv/blender-5.0.1/bin/python bench/run.py [--quick] [--methods a,b] [--frames N]

Cases: source = average_male and fat_male; each other body as target; every
stored pose of the source except the rest pose, and the walk/run cycles
(``--frames`` consecutive frames from frame 0). Methods are measured side by
side in one process: ``copy``, ``skeletal-copy``, ``deformation-transfer``,
``surface-deform`` (Blender's modifier through bpy), ``cst-fast`` and
``cst-paper`` (this project's solver, once ``core.transfer_pose`` exists), plus
``ground-truth`` as a reference row (its own penetration and contacts).

Seconds: per pose (per frame for cycles), median of repeated runs for methods
that are cheap; one-off set-up per target (deformation-transfer
factorization, Surface Deform bind) is reported separately as ``setup_s``.
Contacts kept: pose-driven contacts detected on the source
(``core.detect_contacts``), judged with the contact threshold of the target.
Results go to ``bench/results/<timestamp>.json`` and ``bench/results/latest.json``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import platform
import statistics
import sys
import tempfile
import time
import tracemalloc

# Blender must not write into the home folder: isolate before bpy is imported.
_BLENDER_HOME = tempfile.mkdtemp(prefix="cst-bench-blender-")
os.environ.setdefault("BLENDER_USER_RESOURCES", os.path.join(_BLENDER_HOME, "resources"))
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_BLENDER_HOME, "cache"))

import bpy  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402

import contact_shape_transfer.core as core  # noqa: E402
from contact_shape_transfer.core import body_data, metrics  # noqa: E402
from contact_shape_transfer.bench import baselines  # noqa: E402
from contact_shape_transfer.bench.surface_deform import SurfaceDeform, SurfaceDeformRefused  # noqa: E402

RESULTS = pathlib.Path(__file__).resolve().parent / "results"
SOURCES = ("average_male", "fat_male")
CYCLES = ("walk", "run")
QUICK_CASES = (
    ("average_male", "fat_male", "hand_on_belly"),
    ("average_male", "child", "hand_on_shoulder"),
    ("fat_male", "thin_tall_male", "arms_down"),
    ("average_male", "fat_male", "walk"),
)
QUICK_FRAMES = 5
# cst-paper (the reference alternation) takes minutes a pose: in full mode it runs on
# the quick cases only (the quality cases of issue 4), on cycles on the first
# PAPER_FRAMES frames; quick mode leaves it out unless --paper is given.
PAPER_CASES = QUICK_CASES
PAPER_FRAMES = 3
# The tuning half: the bodies and poses every setting was chosen on (sessions 1-3). A case
# is in the checking half if its source, target or pose is outside them (issue 15).
TUNING_BODIES = body_data.BODY_NAMES
TUNING_POSES = body_data.POSE_NAMES


def half(case) -> str:
    """'tuning' or 'checking' for a (source, target, pose) case."""
    source, target, pose = case[:3]
    tuned = source in TUNING_BODIES and target in TUNING_BODIES and pose in TUNING_POSES
    return "tuning" if tuned else "checking"
FULL_FRAMES = 8
BASE_METHODS = ("copy", "skeletal-copy", "deformation-transfer", "surface-deform")
CST_METHODS = ("cst-fast", "cst-paper")
REFERENCE = "ground-truth"
MEMORY_DONE: set = set()  # cst methods whose peak memory was measured (once, first call)
# Repeat a method's run for the timing median while one run is cheaper than this (s).
CHEAP = 0.5
REPEATS = 3

# Table columns: (header, key, format)
COLUMNS = (
    ("s", "seconds", "{:.3f}"),
    ("PVE", "pve_mm", "{:.1f}"),
    ("pen%", "penetration_percent", "{:.2f}"),
    ("depth", "max_depth_mm", "{:.1f}"),
    ("d-far", "max_depth_nonadjacent_mm", "{:.1f}"),
    ("ground", "ground_depth_mm", "{:.1f}"),
    ("kept%", "contacts_kept_percent", "{:.0f}"),
    ("gap", "contact_worst_group_gap_mm", "{:.1f}"),
    ("skept%", "contacts_surface_kept_percent", "{:.0f}"),
    ("sgap", "contact_surface_worst_group_gap_mm", "{:.1f}"),
    ("vol%", "volume_error_max_percent", "{:.2f}"),
    ("shape", "shape_error_mm", "{:.2f}"),
    ("skate", "foot_skating_mm_per_frame", "{:.2f}"),
    ("jitter", "jitter_mm_per_frame2", "{:.2f}"),
)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --- Contacts on the source -----------------------------------------------------------------

def contact_threshold(height: float) -> float:
    """Contact threshold in metres for a body of this height: the solver's rule."""
    return float(core.Settings().threshold(height))


def source_contacts(source_rest, source_posed, topo, layout, notes):
    """Contacts detected on the posed source (``core.detect_contacts``, default settings).

    Returns (pairs (k, 2), group labels (k,)) of the pose-driven body contacts (no
    ground groups) for the kept-contacts metric, and all groups (for the solver,
    which keeps its defaults: pose-driven and ground kept, shape-driven dropped).
    """
    empty = np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
    groups = core.detect_contacts(source_rest, source_posed, topo.polygons, topo.parts, topo.root, layout=layout)
    pose = [g for g in groups if g.pose_driven and not g.is_ground]
    if not pose:
        return (*empty, groups)
    pairs = np.concatenate([np.asarray(g.pairs, dtype=np.int64).reshape(-1, 2) for g in pose])
    labels = np.concatenate([np.full(len(g.pairs), k) for k, g in enumerate(pose)])
    return pairs, labels, groups


# --- Methods ----------------------------------------------------------------------------------

def _status_kb(field: str) -> int | None:
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def peak_memory_mb(fn) -> tuple[float, str]:
    """(peak memory increase during one call in MB, how it was measured); not timed.

    Linux: reset the resident-set high-water mark (/proc/self/clear_refs = 5) and
    compare VmHWM after the call with VmRSS before: every allocation counts,
    Blender's and SuperLU's too. Elsewhere: tracemalloc (Python/numpy only).
    """
    try:
        with open("/proc/self/clear_refs", "w", encoding="ascii") as fh:
            fh.write("5")
        before = _status_kb("VmRSS")
        fn()
        after = _status_kb("VmHWM")
        if before is not None and after is not None:
            return (after - before) / 1024.0, "rss-high-water"
    except OSError:
        pass
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] / 2 ** 20, "tracemalloc"
    finally:
        tracemalloc.stop()


def _timed(fn, repeat: bool):
    """(result, median seconds); repeated while cheap so the median means something."""
    t0 = time.perf_counter()
    out = fn()
    times = [time.perf_counter() - t0]
    if repeat and times[0] < CHEAP:
        for _ in range(REPEATS - 1):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


#: the cst methods turn the limbs about the rigs' joints (``core.pivots``), as the add-on
#: does when the Source and the Target have armatures; ``--rigs without`` measures rig-free
USE_RIGS = True
#: ``--set name=value,...``: Settings fields the cst methods run with (experiments; the JSON
#: records them); empty: the defaults, what the add-on runs
SETTINGS_OVERRIDES: dict = {}


def cst_settings(method):
    return core.Settings(minimizer=method.split("-", 1)[1], **SETTINGS_OVERRIDES)


def rig_pivots_of(topo, body):
    """{part: pivot} from the fixture body's own rig (its bone heads and the topology's
    skin weights), or None with ``--rigs without``."""
    return body_data.rig_joints(topo, body) if USE_RIGS else None


class TargetRig:
    """Everything set up once per (source, target): evaluator, DT factorization, SD bind."""

    def __init__(self, topo, source, target, methods, notes):
        self.topo, self.source, self.target = topo, source, target
        self.evaluator = metrics.Evaluator(target.rest, topo.polygons, topo.parts, topo.root)
        self.setup = {}
        self.dt = self.sd = None
        if "deformation-transfer" in methods:
            t0 = time.perf_counter()
            self.dt = baselines.DeformationTransfer(target.rest, core.triangulate(topo.polygons))
            self.setup["deformation-transfer"] = time.perf_counter() - t0
        if "surface-deform" in methods:
            t0 = time.perf_counter()
            try:
                self.sd = SurfaceDeform(source.rest, target.rest, topo.polygons)
                self.setup["surface-deform"] = time.perf_counter() - t0
            except SurfaceDeformRefused as exc:
                notes[f"sd-{source.name}-{target.name}"] = f"Surface Deform refused: {exc}"
        self.anchor = topo.parts[topo.root]
        self.pivots = {"source_pivots": rig_pivots_of(topo, source), "target_pivots": rig_pivots_of(topo, target)}
        self.memory = {}  # method -> (peak MB, how) of a first call measured here

    def close(self):
        if self.sd is not None:
            self.sd.close()

    def run(self, method, source_posed, skeletal, frame, repeat, contacts, settings_cache):
        """(vertices (n, 3), seconds) of one method on one pose/frame (solver details in last_extra)."""
        rest = self.source.rest
        self.last_extra = None
        if method == "copy":
            return _timed(lambda: baselines.copy_pose(source_posed), repeat)
        if method == "skeletal-copy":
            return skeletal[frame], skeletal.seconds_per_frame
        if method == "deformation-transfer":
            return _timed(lambda: self.dt.transfer(rest, source_posed, anchor=self.anchor), repeat)
        if method == "surface-deform":
            if self.sd is None:
                return None, None
            return _timed(lambda: self.sd.transfer(source_posed), repeat)
        if method in CST_METHODS:
            settings = settings_cache.setdefault(method, cst_settings(method))
            if method not in MEMORY_DONE:
                # the first call of the run (cold caches), measured apart from the timing
                MEMORY_DONE.add(method)
                self.memory[method] = peak_memory_mb(lambda: core.transfer_pose(
                    rest, source_posed, self.target.rest, self.topo.polygons, self.topo.parts,
                    self.topo.root, settings=settings, contacts=contacts, **self.pivots))
            result, seconds = _timed(
                lambda: core.transfer_pose(rest, source_posed, self.target.rest, self.topo.polygons,
                                           self.topo.parts, self.topo.root, settings=settings,
                                           contacts=contacts, **self.pivots), repeat)
            energies = {k: float(np.asarray(v)[-1]) for k, v in result.energies.items() if len(v)}
            self.last_extra = {"iterations": int(result.iterations), "final_energy": energies.get("total"),
                               "final_energies": energies,
                               "unmet_contacts": getattr(result, "unmet_contacts", None)}
            return np.asarray(result.vertices, dtype=np.float64), seconds
        raise ValueError(f"unknown method {method!r}")


class _Frames(np.ndarray):
    """A (f, n, 3) array that remembers how long it took per frame."""
    seconds_per_frame = 0.0


def _sequence(fn):
    t0 = time.perf_counter()
    out = np.asarray(fn(), dtype=np.float64)
    if out.ndim == 2:
        out = out[None]
    frames = out.view(_Frames)
    frames.seconds_per_frame = (time.perf_counter() - t0) / len(out)
    return frames


# --- Cases ------------------------------------------------------------------------------------

def build_cases(quick: bool, sources, targets_filter, poses_filter):
    if quick:
        return [c for c in QUICK_CASES
                if (not poses_filter or c[2] in poses_filter) and (not targets_filter or c[1] in targets_filter)]
    cases = []
    bodies = body_data.list_bodies()
    for source in sources:
        poses = [p for p in body_data.list_poses(source) if p != "a_pose"]
        for target in bodies:
            if target == source or (targets_filter and target not in targets_filter):
                continue
            for pose in poses:
                if not poses_filter or pose in poses_filter:
                    cases.append((source, target, pose))
    return cases


def _aggregate(per_frame: list, frames_out: np.ndarray | None, seconds: list) -> dict:
    """One row from per-frame metrics: means of shares/errors, max of depths and volume errors."""
    row = {"seconds": float(np.mean(seconds)) if seconds and seconds[0] is not None else None,
           "frames": len(per_frame)}
    mean_keys = ("pve_mm", "penetration_percent", "contacts_kept_percent",
                 "contacts_surface_kept_percent", "shape_error_mm")
    row["lowest_point_mm"] = float(min(m["lowest_point_mm"] for m in per_frame))
    max_keys = ("max_depth_mm", "max_depth_nonadjacent_mm", "ground_depth_mm",
                "volume_error_max_percent", "contact_worst_group_gap_mm",
                "contact_surface_worst_group_gap_mm")
    for k in mean_keys:
        vals = [m[k] for m in per_frame if m.get(k) is not None]
        row[k] = float(np.mean(vals)) if vals else None
    for k in max_keys:
        vals = [m[k] for m in per_frame if m.get(k) is not None]
        row[k] = float(np.max(vals)) if vals else None
    row["contact_pairs"] = int(sum(m["contact_pairs"] for m in per_frame))
    row["penetration_by_pair"] = per_frame[-1]["penetration_by_pair"] if len(per_frame) == 1 else None
    row["volume_worst_part"] = per_frame[int(np.argmax([m["volume_error_max_percent"] for m in per_frame]))][
        "volume_worst_part"]
    if frames_out is not None and len(frames_out) > 1:
        row.update(metrics.sequence_metrics(frames_out))
    return row


def _animate(rig, method, posed, settings_cache):
    """cst on a whole sequence with ``core.transfer_animation`` (warm starts, temporal terms):
    (frames (f, n, 3), seconds per frame, per-frame extras)."""
    settings = settings_cache.setdefault(method, cst_settings(method))
    t0 = time.perf_counter()
    result = core.transfer_animation(rig.source.rest, posed, rig.target.rest, rig.topo.polygons,
                                   rig.topo.parts, rig.topo.root, settings=settings,
                                   **rig.pivots)
    seconds = (time.perf_counter() - t0) / len(posed)
    extras = []
    for f in range(len(result.frames)):
        e = result.energies[f] if f < len(result.energies) else {}
        last = {k: float(np.asarray(v)[-1]) for k, v in e.items() if len(np.atleast_1d(v))}
        extras.append({"iterations": int(np.asarray(result.iterations)[f]),
                       "final_energy": last.get("total"), "final_energies": last})
    return np.asarray(result.frames, dtype=np.float64), seconds, extras


def run_case(rig, source_name, target_name, pose_name, frames, methods, notes, settings_cache,
             paper_frames=None):
    """Every method on one case; cst-paper sees only the first ``paper_frames`` cycle frames."""
    topo = rig.topo
    if pose_name not in body_data.list_poses(source_name):
        notes[f"pose-{source_name}-{pose_name}"] = f"no {pose_name} pose for {source_name} yet: case skipped"
        return None
    pose = body_data.load_pose(source_name, pose_name)
    is_cycle = pose.frame_count > 1
    frame_ids = np.arange(min(frames, pose.frame_count)) if is_cycle else None
    posed = body_data.skin(topo, rig.source, pose, frames=frame_ids)
    posed = posed[None] if posed.ndim == 2 else posed
    if pose_name not in body_data.list_poses(target_name):   # dropped: ground truth not clean
        notes[f"gt-{target_name}-{pose_name}"] = f"no {pose_name} ground truth for {target_name}: case skipped"
        return None
    gt = np.asarray(body_data.ground_truth(topo, source_name, target_name, pose_name))
    gt = gt[None] if gt.ndim == 2 else gt
    gt = gt[: len(posed)]
    skeletal = _sequence(lambda: body_data.skeletal_copy(topo, source_name, target_name, pose_name))
    skeletal = skeletal[: len(posed)]
    threshold = contact_threshold(rig.evaluator.height)
    rows = {}
    outputs = {m: [] for m in methods}
    per_frame = {m: [] for m in methods}
    seconds = {m: [] for m in methods}
    per_frame[REFERENCE] = []
    contact_counts = []
    extras: dict = {}
    limit = {m: len(posed) for m in methods}
    if is_cycle and "cst-paper" in limit and paper_frames is not None:
        limit["cst-paper"] = min(paper_frames, len(posed))
    animated = {}
    if is_cycle:
        for method in (m for m in methods if m in CST_METHODS and limit[m] > 0):
            try:
                animated[method] = _animate(rig, method, posed[: limit[method]], settings_cache)
            except Exception as exc:
                notes[f"{method}-{source_name}-{target_name}-{pose_name}"] = f"{type(exc).__name__}: {exc}"
                limit[method] = 0
    for f in range(len(posed)):
        pairs, labels, groups = source_contacts(rig.source.rest, posed[f], topo, rig.evaluator.layout, notes)
        contact_counts.append(len(pairs))
        for method in methods:
            if f >= limit[method]:
                continue
            try:
                if method in animated:
                    rig.last_extra = animated[method][2][f]
                    out, sec = animated[method][0][f], animated[method][1]
                else:
                    out, sec = rig.run(method, posed[f], skeletal, f, repeat=not is_cycle,
                                       contacts=groups, settings_cache=settings_cache)
            except Exception as exc:  # a peer failing is a result, not a crash of the run
                notes[f"{method}-{source_name}-{target_name}-{pose_name}"] = f"{type(exc).__name__}: {exc}"
                out, sec = None, None
            if out is None:
                continue
            outputs[method].append(out)
            seconds[method].append(sec)
            if rig.last_extra is not None:
                extras.setdefault(method, []).append(rig.last_extra)
            per_frame[method].append(rig.evaluator(out, gt[f], pairs, threshold, labels))
        per_frame[REFERENCE].append(rig.evaluator(gt[f], gt[f], pairs, threshold, labels))
    memory = {m: rig.memory.pop(m) for m in list(rig.memory)}
    for method in list(methods) + [REFERENCE]:
        if not per_frame[method]:
            continue
        frames_out = np.stack(outputs[method]) if method != REFERENCE else gt
        row = _aggregate(per_frame[method], frames_out if is_cycle else None,
                         seconds.get(method, [None]) if method != REFERENCE else [None])
        if method in rig.setup:
            row["setup_s"] = rig.setup[method]
        if method in memory:
            row["peak_memory_mb"], row["peak_memory_how"] = memory[method]
        if method in extras:
            row["iterations"] = float(np.mean([e["iterations"] for e in extras[method]]))
            row["final_energy"] = float(np.mean([e["final_energy"] for e in extras[method]]))
            row["final_energy_frames"] = [e["final_energy"] for e in extras[method]]
            row["final_energies"] = extras[method][-1]["final_energies"]
            unmet = [u for e in extras[method] for u in (e.get("unmet_contacts") or [])]
            if any("unmet_contacts" in e for e in extras[method]):
                row["unmet_contacts"] = unmet   # kept groups the solver gave up (static poses)
        rows[method] = row
    return {"source": source_name, "target": target_name, "pose": pose_name,
            "half": half((source_name, target_name, pose_name)), "frames": int(len(posed)), "animated": sorted(animated),
            "contact_pairs_on_source": int(np.sum(contact_counts)),
            "contact_threshold_mm": float(threshold * 1000.0), "methods": rows}


# --- Output -----------------------------------------------------------------------------------

def _fmt(value, fmt):
    return "-" if value is None else fmt.format(value)


def format_table(cases, methods) -> str:
    head = f"{'case':<40} {'method':<21}" + "".join(f"{h:>7}" for h, _, _ in COLUMNS)
    lines = [head, "-" * len(head)]
    for case in cases:
        name = f"{case['source']}>{case['target']} {case['pose']}"
        if case["frames"] > 1:
            name += f" [{case['frames']}f]"
        for method in list(methods) + [REFERENCE]:
            row = case["methods"].get(method)
            if row is None:
                continue
            label = method if row["frames"] == case["frames"] else f"{method} [{row['frames']}f]"
            lines.append(f"{name:<40} {label:<21}" + "".join(f"{_fmt(row.get(k), f):>7}" for _, k, f in COLUMNS))
    return "\n".join(lines)


def summarize(cases, methods) -> dict:
    out = {}
    for method in list(methods) + [REFERENCE]:
        rows = [c["methods"][method] for c in cases if method in c["methods"]]
        if not rows:
            continue
        summary = {"cases": len(rows)}
        for _, key, _ in COLUMNS:
            vals = [r[key] for r in rows if r.get(key) is not None]
            summary[key] = float(np.median(vals)) if vals else None
        vals = [r["max_depth_nonadjacent_mm"] for r in rows if r.get("max_depth_nonadjacent_mm") is not None]
        summary["worst_depth_nonadjacent_mm"] = float(np.max(vals)) if vals else None
        vals = [r["contacts_kept_percent"] for r in rows if r.get("contacts_kept_percent") is not None]
        summary["worst_contacts_kept_percent"] = float(np.min(vals)) if vals else None
        out[method] = summary
    return out


def format_summary(summary) -> str:
    head = f"{'median over cases':<40} {'method':<21}" + "".join(f"{h:>7}" for h, _, _ in COLUMNS)
    lines = [head, "-" * len(head)]
    for method, s in summary.items():
        lines.append(f"{'(' + str(s['cases']) + ' cases)':<40} {method:<21}"
                     + "".join(f"{_fmt(s.get(k), f):>7}" for _, k, f in COLUMNS))
    return "\n".join(lines)


def format_paper_vs_fast(cases) -> str | None:
    """Time and final total energy of the two minimizers on the cases where both ran
    (cycles: energies over the frames cst-paper ran; seconds are each one's mean per frame)."""
    lines = []
    for case in cases:
        fast, paper = case["methods"].get("cst-fast"), case["methods"].get("cst-paper")
        if not fast or not paper or fast.get("final_energy") is None or paper.get("final_energy") is None:
            continue
        name = f"{case['source']}>{case['target']} {case['pose']}"
        fast_e = fast["final_energy"]
        if case["frames"] > 1:  # compare energies over the frames both ran
            k = paper["frames"]
            fast_e = float(np.mean(fast["final_energy_frames"][:k]))
            name += f" [{k}f]"
        lines.append(f"{name:<44} {fast['seconds']:>9.3f} {paper['seconds']:>9.3f} "
                     f"{fast_e:>12.5g} {paper['final_energy']:>12.5g} "
                     f"{fast.get('iterations', 0):>6.0f} {paper.get('iterations', 0):>6.0f}")
    if not lines:
        return None
    head = (f"{'paper vs fast (s per pose or cycle frame)':<44} {'fast s':>9} {'paper s':>9} "
            f"{'fast E':>12} {'paper E':>12} {'it f':>6} {'it p':>6}")
    return "\n".join([head, "-" * len(head)] + lines)


def machine_info() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in open("/proc/cpuinfo", encoding="utf-8"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"platform": platform.platform(), "cpu": cpu, "cpu_count": os.cpu_count(),
            "python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
            "blender": bpy.app.version_string,
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


# --- Motion capture: the shipped CMU walk (Load Motion's retarget) onto bodies -------------

MOCAP_CLIP = pathlib.Path(__file__).resolve().parent.parent / "data" / "mocap" / "cmu_12_01_walk.bvh"
MOCAP_SOURCE = "average_male"
MOCAP_TARGETS = ("fat_male", "child", "fat_female")
MOCAP_FPS = 30


def mocap_frames(clip, body, fps):
    """The clip on ``body``'s MPFB2 cmu_mb rig, as Load Motion puts it (leg IK, hands kept
    out of the body, levelled, grounded, stance foot locked): (f, n, 3) vertices and seconds."""
    from contact_shape_transfer.core import bone_maps, mocap

    from contact_shape_transfer.core.mesh import triangulate, vertex_normals

    t0 = time.perf_counter()
    data = body_data.load_rig("cmu_mb")
    rig = mocap.Rig(data.bone_names, data.bone_parents, data.heads[body.name], data.tails[body.name])
    bone_map = bone_maps.map_bones(clip.joints, rig.names)
    m = mocap.retarget(clip, rig, bone_map, fps)
    normals = vertex_normals(body.rest, triangulate(body_data.load_topology().polygons))
    mocap.clear_arms(rig, m, bone_map, body.rest, data.weights, normals)
    soles = np.flatnonzero(body.rest[:, 2] < body.rest[:, 2].min() + 0.02)
    mocap.ground(rig, m, body.rest[soles], data.weights[soles].toarray())
    frames = mocap.pose_points(rig, m, body.rest, data.weights)
    return frames, time.perf_counter() - t0


def _mocap_row(evaluator, frames, source_jitter, seconds):
    worst = {"max_depth_mm": 0.0, "max_depth_nonadjacent_mm": 0.0, "ground_depth_mm": 0.0,
             "volume_error_max_percent": 0.0}
    part = None
    over = 0
    for frame in frames:                                     # every frame, not a sample
        e = evaluator(frame)
        for k in worst:
            worst[k] = max(worst[k], e[k])
        if e["volume_error_max_percent"] >= worst["volume_error_max_percent"]:
            part = e["volume_worst_part"]
        over += e["volume_error_max_percent"] > 2.0 or e["max_depth_mm"] > 2.0
    seq = metrics.sequence_metrics(frames)
    return {"s_per_frame": seconds, **worst, "volume_worst_part": part,
            "frames_over_bounds": int(over), "frames": len(frames), **seq,
            "jitter_ratio": seq["jitter_mm_per_frame2"] / source_jitter if source_jitter else None}


def run_mocap(fps=MOCAP_FPS, frame_limit=None, targets=MOCAP_TARGETS):
    """cst-fast (core.transfer_animation) and skeletal copy (the clip retargeted onto the
    target's own cmu_mb rig) of the CMU walk, every frame measured."""
    from contact_shape_transfer.operators.motion import read_clip

    clip = read_clip(MOCAP_CLIP)
    topo = body_data.load_topology()
    source = body_data.load_body(MOCAP_SOURCE)
    posed, _ = mocap_frames(clip, source, fps)
    posed = posed[:frame_limit] if frame_limit else posed
    source_jitter = metrics.jitter(posed)
    rows = []
    for name in targets:
        target = body_data.load_body(name)
        evaluator = metrics.Evaluator(target.rest, topo.polygons, topo.parts, topo.root)
        skeletal, seconds = mocap_frames(clip, target, fps)
        per_frame = seconds / len(skeletal)                  # the whole clip is retargeted
        skeletal = skeletal[:len(posed)]
        rows.append({"target": name, "method": "skeletal-copy",
                     **_mocap_row(evaluator, skeletal, source_jitter, per_frame)})
        res = core.transfer_animation(source.rest, posed, target.rest, topo.polygons, topo.parts, topo.root,
                                      source_pivots=rig_pivots_of(topo, source),
                                      target_pivots=rig_pivots_of(topo, target))
        rows.append({"target": name, "method": "cst-fast",
                     **_mocap_row(evaluator, res.frames, source_jitter, float(np.median(res.seconds)))})
        log(f"  mocap > {name}: {len(posed)} frames, cst {np.median(res.seconds):.3f} s/frame (median)")
    return {"clip": clip.name, "fps": fps, "frames": len(posed), "source": MOCAP_SOURCE,
            "source_jitter_mm_per_frame2": source_jitter,
            "source_skating_mm_per_frame": metrics.foot_skating(posed), "rows": rows}


def format_mocap(section) -> str:
    head = ("| target | method | s/frame | skate | jitter | jitter ratio | depth | d-far | ground "
            "| vol% (part) | frames over 2 mm / 2 % |")
    lines = [f"mocap: {section['clip']} on {section['source']} ({section['frames']} frames at "
             f"{section['fps']} fps; source skating {section['source_skating_mm_per_frame']:.2f} mm/frame, "
             f"jitter {section['source_jitter_mm_per_frame2']:.2f} mm/frame^2), every frame measured",
             head, "|---" * 11 + "|"]
    for r in section["rows"]:
        skate = r["foot_skating_mm_per_frame"]
        lines.append(f"| {r['target']} | {r['method']} | {r['s_per_frame']:.3f} | "
                     f"{'-' if skate is None else f'{skate:.2f}'} | {r['jitter_mm_per_frame2']:.2f} | "
                     f"{r['jitter_ratio']:.2f} | {r['max_depth_mm']:.1f} | {r['max_depth_nonadjacent_mm']:.1f} | "
                     f"{r['ground_depth_mm']:.1f} | {r['volume_error_max_percent']:.2f} ({r['volume_worst_part']}) | "
                     f"{r['frames_over_bounds']} of {r['frames']} |")
    return "\n".join(lines)


def skip_reason(case) -> str | None:
    """Why ``run_case`` would skip a case (the same tests), or None."""
    source, target, pose = case[:3]
    if pose not in body_data.list_poses(source):
        return f"no {pose} pose for {source}"
    if pose not in body_data.list_poses(target):
        return f"no {pose} ground truth for {target}"
    return None


def format_case_list(cases, sources=()) -> str:
    """Cases per half, run and skipped (with the reason, counted per pose); then the poses
    some body has that a source lacks (no case at all: its own ground truth is missing)."""
    lines = []
    for name in ("tuning", "checking"):
        part = [c for c in cases if half(c) == name]
        skipped = [(c, skip_reason(c)) for c in part]
        skipped = [(c, r) for c, r in skipped if r]
        lines.append(f"{name} half: {len(part) - len(skipped)} cases run, {len(skipped)} skipped")
        per_pose: dict = {}
        for c, r in skipped:
            per_pose.setdefault(c[2], []).append(c[1])
        for pose, targets in sorted(per_pose.items()):
            lines.append(f"  skipped {pose}: {len(targets)} (no ground truth on "
                         f"{', '.join(sorted(set(targets)))})")
        poses: dict = {}
        for c in part:
            if not skip_reason(c):
                poses[c[2]] = poses.get(c[2], 0) + 1
        lines.append("  run per pose: " + ", ".join(f"{p} {n}" for p, n in sorted(poses.items())))
    every = {p for b in body_data.list_bodies() for p in body_data.list_poses(b)}
    for source in sources:
        lacking = sorted(every - set(body_data.list_poses(source)))
        if lacking:
            lines.append(f"source {source} lacks (no cases): {', '.join(lacking)}")
    return "\n".join(lines)


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a few cases (development)")
    ap.add_argument("--methods", help="comma-separated subset of methods")
    ap.add_argument("--frames", type=int, help="consecutive frames of each cycle "
                    f"(default {QUICK_FRAMES} quick, {FULL_FRAMES} full)")
    ap.add_argument("--sources", help="comma-separated source bodies (full mode)")
    ap.add_argument("--targets", help="comma-separated target bodies")
    ap.add_argument("--poses", help="comma-separated poses")
    ap.add_argument("--paper", choices=("subset", "all", "none"),
                    help="cases for cst-paper: subset = the quick cases (default in full mode), "
                         "all, none (default in quick mode)")
    ap.add_argument("--paper-frames", type=int,
                    help=f"cycle frames for cst-paper (default 0 quick, {PAPER_FRAMES} full)")
    ap.add_argument("--half", choices=("all", "tuning", "checking"), default="all",
                    help="tuning: bodies and poses the settings were chosen on; checking: the rest")
    ap.add_argument("--rigs", choices=("with", "without"), default="with",
                    help="cst turns the limbs about the source's and the target's rig joints (default, "
                         "as the add-on does when both have an armature) or about the parts' seams "
                         "(rigging-free)")
    ap.add_argument("--set", default="", metavar="NAME=VALUE,...",
                    help="Settings fields for the cst methods (experiments: e.g. tolerance=0.01); "
                         "recorded in the JSON")
    ap.add_argument("--output", help="JSON path (default bench/results/<timestamp>.json and latest.json)")
    ap.add_argument("--list", action="store_true",
                    help="print the cases per half and the skipped ones (why), run nothing")
    ap.add_argument("--mocap", choices=("with", "only", "none"), default=None,
                    help="the motion-capture section (CMU walk onto fat male, child, fat female): "
                         "after the cases (default in full mode), alone, or not (default --quick)")
    ap.add_argument("--mocap-frames", type=int, help="first N frames of the clip (default: all)")
    ap.add_argument("--topology", choices=("with", "only", "none"), default=None,
                    help="the cross-topology section (bench/topology.py: remeshed targets x contact poses, "
                         "a remeshed source): after the cases (default in full mode), alone, or not "
                         "(default --quick)")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    global USE_RIGS
    USE_RIGS = args.rigs == "with"
    for item in filter(None, args.set.split(",")):
        name, _, value = item.partition("=")
        SETTINGS_OVERRIDES[name.strip()] = json.loads(value)
    core.Settings(**SETTINGS_OVERRIDES)   # an unknown name or a bad value stops here
    notes: dict = {}
    methods = list(BASE_METHODS)
    methods += list(CST_METHODS)
    if args.methods:
        wanted = args.methods.split(",")
        unknown = set(wanted) - set(BASE_METHODS) - set(CST_METHODS)
        if unknown:
            print(f"unknown methods: {', '.join(sorted(unknown))}", file=sys.stderr)
            return 2
        methods = [m for m in methods if m in wanted]
    frames = args.frames or (QUICK_FRAMES if args.quick else FULL_FRAMES)
    if args.paper is None:
        args.paper = "none" if args.quick else "subset"
    if args.paper_frames is None:
        args.paper_frames = 0 if args.quick else PAPER_FRAMES
    if "cst-paper" in methods:
        notes["paper"] = {
            "none": "cst-paper left out (minutes a pose; --paper subset|all to include it)",
            "subset": f"cst-paper only on {len(PAPER_CASES)} cases (the quick set), "
                      f"{args.paper_frames} frames of cycles",
            "all": f"cst-paper on every case, {args.paper_frames} frames of cycles"}[args.paper]
    split = lambda s: s.split(",") if s else None  # noqa: E731
    cases = build_cases(args.quick, split(args.sources) or SOURCES, split(args.targets), split(args.poses))
    if args.mocap is None:
        args.mocap = "none" if args.quick else "with"
    if args.topology is None:
        args.topology = "none" if args.quick else "with"
    if args.topology == "only":
        cases = []
        if args.mocap != "only":
            args.mocap = "none"
    if args.mocap == "only":
        cases = []
        if args.topology != "only":
            args.topology = "none"
    if args.half != "all":
        cases = [c for c in cases if half(c) == args.half]
    if args.list:
        print(format_case_list(cases, split(args.sources) or SOURCES))
        return 0
    for note in notes.values():
        print(f"note: {note}")
    log(f"{len(cases)} cases x {len(methods)} methods, cycles: {frames} frames")

    bpy.ops.wm.read_factory_settings(use_empty=True)
    topo = body_data.load_topology()
    bodies = {}
    results = []
    settings_cache: dict = {}
    t_start = time.perf_counter()
    load_start = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    by_pair: dict = {}
    for case in cases:
        by_pair.setdefault(case[:2], []).append(case[2])
    for (source_name, target_name), poses in by_pair.items():
        source = bodies.setdefault(source_name, body_data.load_body(source_name))
        target = bodies.setdefault(target_name, body_data.load_body(target_name))
        rig = TargetRig(topo, source, target, methods, notes)
        try:
            for pose_name in poses:
                t0 = time.perf_counter()
                here = [m for m in methods if m != "cst-paper" or args.paper == "all" or (
                    args.paper == "subset" and (source_name, target_name, pose_name) in PAPER_CASES)]
                case = run_case(rig, source_name, target_name, pose_name, frames, here, notes, settings_cache,
                                paper_frames=args.paper_frames)
                if case is not None:
                    results.append(case)
                log(f"  {source_name} > {target_name} {pose_name}: {time.perf_counter() - t0:.1f} s")
        finally:
            rig.close()
    mocap_section = run_mocap(frame_limit=args.mocap_frames) if args.mocap != "none" else None
    topology_section = None
    if args.topology != "none":
        from contact_shape_transfer.bench import topology as topology_bench
        topology_section = topology_bench.run_section(log=lambda s: log(f"  topology: {s[:160]}"))
    total = time.perf_counter() - t_start

    summary = summarize(results, methods)
    printed: list = []

    def say(text=""):
        print(text)
        printed.append(text)

    say()
    say(format_table(results, methods))
    say()
    say(format_summary(summary))
    say()
    halves = {}
    for name in ("tuning", "checking"):
        part = [c for c in results if c.get("half") == name]
        if part and len(part) < len(results):
            halves[name] = summarize(part, methods)
            say(f"{name} half ({len(part)} cases):")
            say(format_summary(halves[name]))
            say()
    unmet = [(c, u) for c in results for m, r in c["methods"].items() if m in CST_METHODS
             for u in r.get("unmet_contacts") or []]
    for c, u in unmet:
        say(f"unmet contact: {c['source']}>{c['target']} {c['pose']}: {u['parts']} {u['kept_percent']:.1f} % "
            f"of {u['pairs']} pairs kept, up to {u['farthest_mm']:.0f} mm apart")
    if unmet:
        say()
    for case in results:
        for method, row in case["methods"].items():
            if "peak_memory_mb" in row:
                say(f"memory: {method} peak increase {row['peak_memory_mb']:.0f} MB during its first "
                      f"transfer ({row['peak_memory_how']}; {case['source']}>{case['target']} {case['pose']})")
    if mocap_section is not None:
        say(format_mocap(mocap_section))
        say()
    if topology_section is not None:
        say(topology_bench.format_section(topology_section))
        say()
    versus = format_paper_vs_fast(results)
    if versus:
        say(versus)
        say()
    say("units: s per pose (per frame for cycles); PVE, depth (any part away from joints), d-far "
          "(non-adjacent parts), ground, gap (worst contact group's closest pair), shape in mm; "
          "pen% of vertices; kept% of pose contact pairs within threshold (skept%: of their vertices "
          "within threshold of the other part's surface; sgap: worst group's); vol% worst part; "
          "skate mm/frame; jitter mm/frame^2")
    new_notes = [n for k, n in notes.items() if k not in ("cst", "paper")]
    for note in new_notes:
        say(f"note: {note}")
    load = f", load average {load_start[0]:.1f} at start, {os.getloadavg()[0]:.1f} at end" if load_start else ""
    say(f"total {total:.1f} s ({os.cpu_count()} cores{load})")

    report = {
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "mode": "quick" if args.quick else "full", "cycle_frames": frames, "methods": methods,
        "rigs": args.rigs,
        "settings": dict(SETTINGS_OVERRIDES),
        "paper": {"cases": args.paper, "cycle_frames": args.paper_frames,
                  "subset": [list(p) for p in PAPER_CASES] if args.paper == "subset" else None},
        "machine": machine_info(), "load_average_at_start": load_start, "total_seconds": total, "notes": list(notes.values()),
        "summary": summary, "summary_by_half": halves, "half": args.half, "cases": results,
        "mocap": mocap_section,
        "topology": topology_section,
    }
    if args.output:
        paths = [pathlib.Path(args.output)]
    else:
        RESULTS.mkdir(parents=True, exist_ok=True)
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        paths = [RESULTS / f"{stamp}{'-quick' if args.quick else ''}.json", RESULTS / "latest.json"]
    for path in paths:
        path.write_text(json.dumps(report, indent=1))
        path.with_suffix(".txt").write_text("\n".join(printed) + "\n")
    print(f"wrote {', '.join(str(p) for p in paths)} (+ .txt tables)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
