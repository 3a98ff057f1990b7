# SPDX-License-Identifier: GPL-3.0-or-later
"""Characters no fixture has, of another topology: issue #13's bounds beyond the bench.

    python bench/unseen_topologies.py [--characters a,b] [--poses p,q] [--json out.json]

``bench/topology.py`` measures the fit, the binding and the transfer on the three remeshed
fixtures the work was tuned on. This builds characters nobody tuned on: MakeHuman bodies from
macro factors no fixture uses (``bench/unseen_bodies.BODIES``), each remeshed here by another
Blender modifier stack (``CHARACTERS``: Subdivision, which keeps every hm08 vertex and so gives
a true correspondence error; a voxel Remesh, whose vertices lie on no hm08 vertex at all;
Subdivision + Decimate; Triangulate + a heavy Decimate). For each: the template (the average
male's rest mesh) fitted onto it as ``bench/topology.py`` fits it (time, surface distance
both ways, correspondence error of the body and of the fingers, against the body's own hm08
surface), the binding (far vertices, evaluation ms per frame), then every single-frame contact
pose of the average male transferred on the fit and driven onto the character's own mesh
(``core.settle.drive``), judged there: the deepest vertex inside a non-adjacent part and below
the ground (<= 2 mm), the source's pose-driven pairs kept (mapped, >= 95 %), the worst part
volume against the character's rest (<= 3 %), faces the binding flipped and left flipped (0),
and the per-frame cost of the character (binding + settle) beside the template's solve.
Prints a line per case and the cases and fits that miss a bound; ``--json`` keeps every row.

``--t-pose``: each body is first skinned into the T-pose (the average male's T-pose rotations
on its own bones), then remeshed: a character modelled or scanned in a T-pose, with no
armature. It is fitted as *Fit Template* fits a Target without an armature
(``operators.fit.compute_fit`` with the pre-pose from its shape: ``bench/prepose_transfer.py``'s
path), solved on the fit in the template's pose and driven onto its mesh; judged on the same
bounds (depth, mapped kept, part volume, folds left).

``--mocap`` also bakes the CMU walk (as ``bench/run.py --mocap`` makes it on the average male)
onto each fitted template (``core.transfer_animation``) and drives every frame onto the
character's own mesh, with the contact step of the settle (``keep_contacts``) and without:
median CPU s/frame of the template's bake and of the character's drive, the worst depth and
part volume on the character over every frame, and the jitter (mean second difference) of
the character's frames against the template's.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import sys
import time

import bpy  # noqa: F401  (modifiers to remesh; mathutils)
import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE.parent / "tools"))

from bench import unseen_bodies as ub  # noqa: E402  (before bench.topology: it moves XDG_CACHE_HOME)

# the anny assets are in make fixtures' cache; bench.topology would point the cache elsewhere
os.environ.setdefault("XDG_CACHE_HOME", str(ub.mf.fa.default_cache().parent))

import make_topology_fixtures as mtf  # noqa: E402

from bench import topology as bt  # noqa: E402
from contact_shape_transfer.core import body_data as bd  # noqa: E402
from contact_shape_transfer.core import binding as bn  # noqa: E402

# name -> (unseen body, Blender modifier stack); none of these stacks makes a fixture
CHARACTERS = {
    "old_thin_male_subdiv": ("old_thin_male", [("SUBSURF", dict(levels=1, render_levels=1))]),
    "short_obese_female_voxel": ("short_obese_female",
                                 [("REMESH", dict(mode="VOXEL", voxel_size=0.007, adaptivity=0.0))]),
    "tall_heavy_male_subdiv_decimate": ("tall_heavy_male",
                                        [("SUBSURF", dict(levels=1, render_levels=1)),
                                         ("DECIMATE", dict(decimate_type="COLLAPSE", ratio=0.5))]),
    "androgynous_coarse": ("androgynous", [("TRIANGULATE", dict()),
                                           ("DECIMATE", dict(decimate_type="COLLAPSE", ratio=0.3))]),
}
BOUNDS = dict(surface_mm=1.5, correspondence_mm=10.0, fit_s=60.0, depth_mm=2.0, kept_percent=95.0,
              volume_percent=3.0, bind_ms=20.0)


def build_characters(names, pose=None):
    """{name: (bd.Remeshed, original hm08 rest)} remeshed here from the unseen bodies; with
    ``pose`` (a pose name of the average male) each body skinned into it first (the original
    then in that pose too)."""
    topo = bd.load_topology()
    bodies = ub.build_bodies(sorted({CHARACTERS[n][0] for n in names}))
    out = {}
    for name in names:
        body_name, stack = CHARACTERS[name]
        body = bodies[body_name]
        if pose is not None:
            body = bd.Body(body.name, bd.skin(topo, body, bd.load_pose(bt.TEMPLATE, pose)), body.bone_heads,
                           body.bone_tails, body.height, body.params)
        v, corners, sizes = mtf.remesh(body.rest, topo.polygons, stack)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        polys = [corners[a:a + k].astype(np.int64) for a, k in zip(starts, sizes)]
        ch = bd.Remeshed(name=name, body=body_name, vertices=v.astype(np.float32).astype(np.float64),
                         polygons=polys, modifiers=repr(stack))
        out[name] = (ch, body.rest)
    return out


def fit_misses(row, exact):
    out = []
    if row["mean_mm"] > BOUNDS["surface_mm"]:
        out.append("surface")
    if exact and row["correspondence_body_mm"] > BOUNDS["correspondence_mm"]:
        out.append("correspondence")
    if row["fit_s"] > BOUNDS["fit_s"]:
        out.append("fit time")
    return out


def pose_misses(p):
    s = p["settled"]
    out = []
    if s["depth_nonadjacent_mm"] > BOUNDS["depth_mm"] or s["ground_depth_mm"] > BOUNDS["depth_mm"]:
        out.append("depth")
    if s["mapped_kept_percent"] is not None and s["mapped_kept_percent"] < BOUNDS["kept_percent"]:
        out.append("kept")
    if s["volume_max_percent"] > BOUNDS["volume_percent"]:
        out.append("volume")
    if s["flips"]["introduced"] > 0:
        out.append("flips")
    if p["eval_cpu_ms"] > BOUNDS["bind_ms"]:
        out.append("binding time")
    return out


def fitted(topo, source, ch):
    """(fit, binding, the character's PartLayout, its rest part volumes): the template fitted
    and bound as ``bench/topology.py`` does it."""
    fit = bt.tf.fit_template(source.rest, topo.polygons, topo.labels(), ch.vertices, ch.polygons)
    b = bn.bind(ch.vertices, fit.vertices, topo.polygons, topo.labels(), character_polygons=ch.polygons)
    layout = bt.part_layout(ch.polygons, bn.parts_of(b, topo.part_names), topo.root)
    return fit, b, layout, bt.core.part_volumes(layout, ch.vertices)


def run(characters, poses, log=print):
    """characters: {name: (Remeshed, original rest)}; one row per character with its poses."""
    topo = bd.load_topology()
    source = bd.load_body(bt.TEMPLATE)
    rows = []
    for name, (ch, original) in characters.items():
        fit, b, layout, rest_volumes = fitted(topo, source, ch)
        dist = bt.tf.fit_distance(fit.vertices, bt.triangulate(topo.polygons), ch.vertices,
                                  bt.triangulate(ch.polygons))
        err = bt.tf.correspondence_error(fit.vertices, topo.polygons, original, ch.vertices)
        finger = np.array(["finger" in bone for bone in topo.bone_names])[np.asarray(topo.weights.argmax(axis=1)).ravel()]
        ch_finger = finger[bt.cKDTree(original).query(ch.vertices)[1]]
        row = {"character": name, "body": ch.body, "modifiers": ch.modifiers, "vertices": len(ch.vertices),
               "fit_s": fit.seconds, "fit_cpu_s": fit.cpu_seconds, **dist,
               "correspondence_body_mm": float(err[~ch_finger].mean() * bt.MM),
               "correspondence_fingers_mm": float(err[ch_finger].mean() * bt.MM)}
        exact = "SUBSURF" in ch.modifiers and "DECIMATE" not in ch.modifiers
        row["misses"] = fit_misses(row, exact)
        near = bt.cKDTree(ch.vertices).query(fit.vertices)[1]
        points = bn.surface_points(fit.vertices, ch.vertices, ch.polygons)
        evaluator = bt.metrics.Evaluator(fit.vertices, topo.polygons, topo.parts, topo.root)
        settler = bt.st.Settler(layout, ch.vertices, ch.polygons)
        row["far_vertices"] = b.far_count
        log(f"{name} ({len(ch.vertices)} v): fit {fit.seconds:.1f} s, surface {dist['mean_mm']:.2f} mm, "
            f"correspondence {row['correspondence_body_mm']:.1f} mm (fingers {row['correspondence_fingers_mm']:.1f})"
            f"{'' if exact else ' [not exact: no hm08 vertex kept]'}, far {b.far_count}"
            + (f"  MISSES {', '.join(row['misses'])}" if row["misses"] else ""))
        row["poses"] = []
        for pose in poses:
            p = bt.pose_case(topo, source, ch, fit, b, layout, rest_volumes, near, points, evaluator, settler, pose)
            p["misses"] = pose_misses(p)
            s = p["settled"]
            log(f"  {pose}: solve {p['solve_cpu_s']:.2f} s, bind {p['eval_cpu_ms']:.1f} ms, settle "
                f"{p['settle_cpu_ms']:.0f} ms, d-far {p['binding']['depth_nonadjacent_mm']:.2f} -> "
                f"{s['depth_nonadjacent_mm']:.2f} mm, ground {s['ground_depth_mm']:.2f}, mapped kept "
                f"{bt._f(s['mapped_kept_percent'])} % (template {bt._f(p['template']['kept_percent'])}), vol "
                f"{s['volume_max_percent']:.2f} %, flips {p['binding']['flips']['introduced']} -> "
                f"{s['flips']['introduced']}" + (f"  MISSES {', '.join(p['misses'])}" if p["misses"] else ""))
            row["poses"].append(p)
        rows.append(row)
    return rows


def run_mocap(characters, log=print, t_pose=False):
    """The CMU walk baked onto each fitted template and driven onto the character's mesh.
    ``t_pose``: the characters stand in a T-pose without an armature (``--t-pose``): fitted as
    *Fit Template* fits them (the pre-pose from the shape), the walk solved on the fit in the
    template's pose and driven through the binding made in her own pose."""
    import tempfile

    from bench import prepose_transfer as pt
    from bench import run as bench_run
    from contact_shape_transfer.operators.motion import read_clip

    topo = bd.load_topology()
    source = bd.load_body(bench_run.MOCAP_SOURCE)
    posed, _ = bench_run.mocap_frames(read_clip(bench_run.MOCAP_CLIP), source, bench_run.MOCAP_FPS)
    folder = tempfile.mkdtemp(prefix="cst-unseen-mocap-")
    rows = []
    for name, (ch, _original) in characters.items():
        if t_pose:
            rest, polygons, bound, solve_on, _summary = pt.fitted(topo, source, name, "shape", folder,
                                                                  character=(ch.vertices, ch.polygons, {}))
            if solve_on is None:        # its limbs stood as the template's: fitted without pre-pose
                solve_on = bound
            b = bn.bind(rest, bound, topo.polygons, topo.labels(), character_polygons=polygons)
            layout = bt.part_layout(polygons, bn.parts_of(b, topo.part_names), topo.root)
            rest_volumes = bt.core.part_volumes(layout, rest)
        else:
            fit, b, layout, rest_volumes = fitted(topo, source, ch)
            bound = solve_on = fit.vertices
        res = bt.core.transfer_animation(source.rest, posed, solve_on, topo.polygons, topo.parts, topo.root)
        row = {"character": name, "vertices": len(ch.vertices), "frames": len(res.frames),
               "template_s_per_frame": float(np.median(res.seconds)),
               "template_jitter": bt.metrics.jitter(res.frames)}
        for keep in (True, False):
            settler = bt.st.Settler(layout, ch.vertices, ch.polygons)
            bt.st.drive(b, bound, settler, ch.vertices, ch.polygons, topo.polygons)   # its one-time set-up
            out = np.empty((len(res.frames), len(ch.vertices), 3))
            cpu, depth, ground, volume, left = [], 0.0, 0.0, 0.0, 0
            for i, frame in enumerate(res.frames):
                c0 = time.process_time()
                out[i], rep = bt.st.drive(b, frame, settler, ch.vertices, ch.polygons, topo.polygons,
                                          keep_contacts=keep)
                cpu.append(time.process_time() - c0)
                pen = bt.metrics.penetration(layout, out[i])
                depth = max(depth, pen["max_depth_nonadjacent_mm"])
                ground = max(ground, pen["ground_depth_mm"])
                volume = max(volume, bt.metrics.volume_error(layout, out[i], ch.vertices, rest_volumes)["max_abs_percent"])
                left = max(left, rep.folds_left)
            key = "contacts" if keep else "no_contacts"
            row[key] = {"s_per_frame": float(np.median(cpu)), "depth_nonadjacent_mm": depth, "ground_mm": ground,
                        "volume_percent": volume, "folds_left_max": int(left),
                        "jitter_ratio": bt.metrics.jitter(out) / row["template_jitter"]}
            del out
        rows.append(row)
        c, n = row["contacts"], row["no_contacts"]
        log(f"  mocap > {name}{' (T-pose)' if t_pose else ''} ({len(ch.vertices)} v): {row['frames']} frames, "
            f"template {row['template_s_per_frame']:.3f}"
            f" s/frame, character drive {c['s_per_frame']:.3f} (without the contact step {n['s_per_frame']:.3f}); "
            f"depth {c['depth_nonadjacent_mm']:.2f} mm, ground {c['ground_mm']:.2f}, vol {c['volume_percent']:.2f} %, "
            f"folds left {c['folds_left_max']}, jitter vs template {c['jitter_ratio']:.2f} "
            f"({n['jitter_ratio']:.2f} without)")
    return rows


def run_t_pose(characters, poses, log=print):
    """Characters in a T-pose without an armature (``--t-pose``): one row per case."""
    import tempfile

    from bench import prepose_transfer as pt

    topo = bd.load_topology()
    source = bd.load_body(bt.TEMPLATE)
    folder = tempfile.mkdtemp(prefix="cst-unseen-t-")
    rows = []
    for name, (ch, _posed_original) in characters.items():
        for pose in poses:
            r = pt.run_case(topo, source, name, "shape", pose, folder,
                            character=(ch.vertices, ch.polygons, {}))
            r["misses"] = [k for k, bad in (
                ("depth", r["depth_mm"] > BOUNDS["depth_mm"] or r["ground_mm"] > BOUNDS["depth_mm"]),
                ("kept", r["kept_mapped"] < BOUNDS["kept_percent"]),
                ("volume", r["volume"][0] > BOUNDS["volume_percent"]),
                ("folds", r["folds_left"] > 0),
                ("surface", r["fit"]["surface_mm"] > BOUNDS["surface_mm"])) if bad]
            r.pop("lost", None)
            rows.append(r)
            log(f"  T-pose {name} {pose}: {r['fit'].get('prepose', '')[:60]}..., surface {r['fit']['surface_mm']:.2f} "
                f"mm, depth {r['depth_mm']:.2f} mm, ground {r['ground_mm']:.2f}, mapped kept {r['kept_mapped']:.1f} % "
                f"(template {r['kept_template']:.1f}) of {r['pairs']}, vol {r['volume'][0]:.2f} % {r['volume'][1]}, "
                f"folds left {r['folds_left']}" + (f"  MISSES {', '.join(r['misses'])}" if r["misses"] else ""))
    return rows


def summary(rows):
    cases = [p for r in rows for p in r["poses"]]
    lines = [f"{len(rows)} unseen characters, {len(cases)} contact cases: "
             f"{sum(bool(r['misses']) for r in rows)} fits and {sum(bool(p['misses']) for p in cases)} cases "
             "miss a bound"]
    if cases:
        s = [p["settled"] for p in cases]
        kept = [x["mapped_kept_percent"] for x in s if x["mapped_kept_percent"] is not None]
        lines.append(f"  d-far max {max(x['depth_nonadjacent_mm'] for x in s):.2f} mm, ground max "
                     f"{max(x['ground_depth_mm'] for x in s):.2f} mm, mapped kept min {min(kept):.1f} %, "
                     f"volume max {max(x['volume_max_percent'] for x in s):.2f} %, flips left "
                     f"{sum(x['flips']['introduced'] for x in s)}")
        for r in rows:
            if r["poses"]:
                solve = statistics.median(p["solve_cpu_s"] for p in r["poses"])
                char = statistics.median((p["eval_cpu_ms"] + p["settle_cpu_ms"]) / 1000 for p in r["poses"])
                lines.append(f"  {r['character']} ({r['vertices']} v): median CPU s a pose, template solve "
                             f"{solve:.3f}, character (binding + settle) {char:.3f}, ratio {char / solve:.2f}")
    for r in rows:
        if r["misses"]:
            lines.append(f"  MISSES fit {r['character']}: {', '.join(r['misses'])}")
        for p in r["poses"]:
            if p["misses"]:
                lines.append(f"  MISSES {r['character']} {p['pose']}: {', '.join(p['misses'])}")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--characters", default=",".join(CHARACTERS))
    ap.add_argument("--poses", default="", help="contact poses of the average male (default: every one; "
                    "'none' for none)")
    ap.add_argument("--mocap", action="store_true", help="also the CMU walk onto each character")
    ap.add_argument("--t-pose", action="store_true",
                    help="the characters in a T-pose without an armature (fitted with the shape pre-pose)")
    ap.add_argument("--json", type=pathlib.Path, default=None)
    args = ap.parse_args(argv)
    poses = [p for p in args.poses.split(",") if p] or [
        p for p in bd.list_poses(bt.TEMPLATE)
        if bd.load_pose(bt.TEMPLATE, p).contact and bd.load_pose(bt.TEMPLATE, p).frame_count == 1]
    if args.t_pose:
        characters = build_characters(args.characters.split(","), pose="t_pose")
        rows = run_t_pose(characters, poses, log=lambda s: print(s, flush=True)) if poses != ["none"] else []
        missed = [r for r in rows if r["misses"]]
        print(f"{len(rows)} T-pose cases: {len(missed)} miss a bound")
        for r in missed:
            print(f"  MISSES {r['character']} {r['pose']}: {', '.join(r['misses'])}")
        mocap = run_mocap(characters, log=lambda s: print(s, flush=True), t_pose=True) if args.mocap else None
        if args.json:
            args.json.write_text(json.dumps({"load_average": list(os.getloadavg()), "t_pose": rows, "mocap": mocap},
                                            indent=1))
        return
    characters = build_characters(args.characters.split(","))
    rows = run(characters, poses, log=lambda s: print(s, flush=True)) if poses != ["none"] else []
    print(summary(rows))
    mocap = run_mocap(characters, log=lambda s: print(s, flush=True)) if args.mocap else None
    if args.json:
        for r in rows:      # the settle rounds' detail is long and not needed to compare runs
            for p in r["poses"]:
                p["settle"].pop("detail", None)
        args.json.write_text(json.dumps({"load_average": list(os.getloadavg()), "rows": rows, "mocap": mocap},
                                        indent=1))


if __name__ == "__main__":
    main()
