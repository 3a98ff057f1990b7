# SPDX-License-Identifier: GPL-3.0-or-later
"""Peak memory of a long bake: ``transfer_animation`` of N frames in a fresh process.

    python -m bench.memory 100 1000              (one child process per N; prints a table)
    python -m bench.memory --input array 100     (the frames as one array, as before streaming)
    python -m bench.memory --fast 100 1000       (a cheap solve: 1 iteration, no local rounds;
                                                  the memory per frame does not depend on it)
    python -m bench.memory --postpass N          (only the post-pass on N frames; JSON line)

The motion is the shipped CMU walk (``data/mocap/cmu_12_01_walk.bvh``) as Load Motion puts
it on the average male's cmu_mb rig, resampled to N frames (131 at 30 fps; 1,000 frames
are the same 4.4 s at 229 fps), onto the fat male (13,380 vertices). ``--input stream``
(default) hands the frames over as a ``core.frame_store.LazyFrames`` (each frame skinned
when the solve reads it, as the add-on and the batch read theirs from a ``FrameFile``)
with ``keep_unfiltered=False`` (as they run it); ``--input array`` skins all frames into
one (f, n, 3) array first and keeps the unfiltered frames (the defaults). Reported: peak
RSS (``ru_maxrss``) after loading the inputs and after the run, the size of the result
frames (f, n, 3) float64, and seconds per frame; also the RSS at the start of the run and
the peak RSS when its last frame is solved (before the post-pass), to tell which phase
holds the peak.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import resource
import subprocess
import sys
import time

CLIP = pathlib.Path(__file__).resolve().parent.parent / "data" / "mocap" / "cmu_12_01_walk.bvh"


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _status_mb(field: str) -> float | None:
    """A field of /proc/self/status in MB (VmRSS: the RSS now; VmHWM: its peak), or None
    where there is no /proc."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def cmu_motion(n: int):
    """(rig, motion, weights) of the CMU walk on the average male's cmu_mb rig, resampled
    to exactly n frames (the clip's 4.4 s at the rate that gives n frames)."""
    import numpy as np
    from contact_shape_transfer.core import body_data, bone_maps, mocap
    from contact_shape_transfer.operators.motion import read_clip

    clip = read_clip(CLIP)
    body = body_data.load_body("average_male")
    data = body_data.load_rig("cmu_mb")
    rig = mocap.Rig(data.bone_names, data.bone_parents, data.heads[body.name], data.tails[body.name])
    fps = 30.0 * n / 131.0
    while True:
        m = mocap.retarget(clip, rig, bone_maps.map_bones(clip.joints, rig.names), fps)
        if len(m.rotations) >= n:
            break
        fps *= 1.002
    m = dataclasses.replace(m, rotations=m.rotations[:n], root_translation=m.root_translation[:n],
                            clip_frames=m.clip_frames[:n])
    soles = np.flatnonzero(body.rest[:, 2] < body.rest[:, 2].min() + 0.02)
    mocap.ground(rig, m, body.rest[soles], data.weights[soles].toarray())
    return rig, m, data.weights, body


def child(n: int, mode: str = "stream", fast: bool = False) -> dict:
    import numpy as np
    import bpy  # noqa: F401  (mathutils.bvhtree)
    from contact_shape_transfer import core
    from contact_shape_transfer.core import body_data, frame_store, mocap

    topo = body_data.load_topology()
    tgt = body_data.load_body("fat_male")
    rig, m, weights, src = cmu_motion(n)

    def frame(i):
        one = dataclasses.replace(m, rotations=m.rotations[i:i + 1], root_translation=m.root_translation[i:i + 1])
        return mocap.pose_points(rig, one, src.rest, weights)[0]

    if mode == "stream":
        frames = frame_store.LazyFrames(n, len(src.rest), frame)
        options = {"keep_unfiltered": False}
    else:
        frames = np.stack([frame(i) for i in range(n)])
        options = {}
    settings = None
    if fast:   # a cheap solve (the memory per frame does not depend on it): 1 outer iteration,
        # no local contact rounds, no extra iterations for deep frames
        settings = core.Settings(max_iterations=1, local_contact_rounds=0, local_repair_rounds=0)
        options["resolve_depth"] = 0.0
    before = _rss_mb()
    now = _status_mb("VmRSS")
    solve = {}

    def progress(i, count):   # the peak RSS when the last frame is solved (before the post-pass)
        if i == count - 1:
            solve["peak"] = _rss_mb()
            solve["now"] = _status_mb("VmRSS")
        return False
    t = time.perf_counter()
    cpu = time.process_time()
    res = core.transfer_animation(src.rest, frames, tgt.rest, topo.polygons, topo.parts, topo.root, settings,
                                  progress=progress, **options)
    seconds = time.perf_counter() - t
    import os
    return {"frames": n, "input": mode, "fast": fast, "rss_inputs_mb": before, "rss_start_mb": now,
            "rss_solved_peak_mb": solve.get("peak"), "rss_solved_mb": solve.get("now"), "rss_peak_mb": _rss_mb(),
            "result_mb": res.frames.nbytes / 2**20, "input_frames_mb": n * len(src.rest) * 24 / 2**20,
            "s_per_frame": seconds / n, "cpu_s_per_frame": (time.process_time() - cpu) / n,
            "median_solve_s_per_frame": float(np.median(res.seconds)), "load": os.getloadavg()[0]}


def postpass(n: int) -> dict:
    """Only the animation's post-pass (temporal filter with held feet, volume restoration)
    on n frames, as ``transfer_animation`` runs it in the checkout on sys.path: its peak
    RSS above the frames themselves (the full run of 1,000 frames takes ~25 min here)."""
    import inspect

    import numpy as np
    import bpy  # noqa: F401
    from contact_shape_transfer.core import animation, body_data, mesh, temporal_filter, volume

    topo = body_data.load_topology()
    src, tgt = body_data.load_body("average_male"), body_data.load_body("fat_male")
    pose = body_data.load_pose("average_male", "walk")
    rot = pose.rotations[np.arange(n) % pose.frame_count]
    G = body_data.bone_transforms(topo.bone_parents, tgt.bone_heads, rot, pose.root_translation[np.arange(n) % pose.frame_count])
    R = np.empty((n, len(tgt.rest), 3))
    for i in range(0, n, 50):                                # skinned in pieces: small temporaries
        R[i:i + 50] = body_data.skin_vertices(topo.weights, tgt.rest, G[i:i + 50])
    from contact_shape_transfer.core.parts import part_layout
    layout = part_layout(topo.polygons, topo.parts, topo.root)
    hold = np.zeros((n, len(tgt.rest)), dtype=bool)
    hold[:, topo.parts["foot.L"][:50]] = True
    weights = animation._hold_weights(mesh.uniform_laplacian(len(tgt.rest), topo.polygons))
    before = _rss_mb()
    t = time.perf_counter()
    new = "copy" in inspect.signature(animation._restore_volumes).parameters
    base = None if new else np.zeros_like(R)
    in_place = "in_place" in inspect.signature(temporal_filter.smooth_corrections).parameters
    if in_place:   # as the add-on and the batch run it (keep_unfiltered=False)
        out = temporal_filter.smooth_corrections(base, R, 0.5, hold, weights, in_place=True)
    else:
        out = temporal_filter.smooth_corrections(base, R, 0.5, hold, weights)
    tv = volume.part_volumes(layout, tgt.rest)
    out = animation._restore_volumes(layout, out, tv, hold, **({"copy": False} if new else {}))
    return {"frames": n, "in_place": in_place, "rss_frames_mb": before, "rss_peak_mb": _rss_mb(),
            "result_mb": R.nbytes / 2**20, "seconds": time.perf_counter() - t}


def main(argv) -> int:
    if argv and argv[0] == "--child":
        print(json.dumps(child(int(argv[1]), argv[2] if len(argv) > 2 else "stream", "--fast" in argv)))
        return 0
    if argv and argv[0] == "--postpass":
        print(json.dumps(postpass(int(argv[1]))))
        return 0
    mode = "stream"
    fast = "--fast" in argv
    argv = [a for a in argv if a != "--fast"]
    if argv and argv[0] == "--input":
        mode, argv = argv[1], argv[2:]
    rows = []
    for n in (int(a) for a in (argv or ["100", "1000"])):
        out = subprocess.run([sys.executable, "-m", "bench.memory", "--child", str(n), mode]
                             + (["--fast"] if fast else []),
                             capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), file=sys.stderr)
    print("| frames | input | input frames MB | result MB | peak RSS before run MB | RSS at the start MB | "
          "peak RSS when solved MB | peak RSS MB | s/frame (wall, CPU) | load |")
    print("|---|---|---|---|---|---|---|---|---|---|")

    def mb(value):
        return "?" if value is None else f"{value:.0f}"
    for r in rows:
        print(f"| {r['frames']} | {r['input']} | {r['input_frames_mb']:.0f} | {r['result_mb']:.0f} | "
              f"{r['rss_inputs_mb']:.0f} | {mb(r.get('rss_start_mb'))} | {mb(r.get('rss_solved_peak_mb'))} | "
              f"{r['rss_peak_mb']:.0f} | {r['s_per_frame']:.3f}, {r['cpu_s_per_frame']:.3f} | {r['load']:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
