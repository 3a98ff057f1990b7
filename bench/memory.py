# SPDX-License-Identifier: GPL-3.0-or-later
"""Peak memory of a long bake: ``transfer_animation`` of N frames in a fresh process.

    python -m bench.memory 100 1000      (one child process per N; prints a table)
    python -m bench.memory --postpass N  (only the post-pass on N frames; JSON line)

The motion is the demo walk looped (average male -> fat male, 13,380 vertices). Reported:
peak RSS (``ru_maxrss``) after loading the inputs and after the run, the size of the
result frames (f, n, 3) float64, and seconds per frame.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def child(n: int) -> dict:
    import numpy as np
    import bpy  # noqa: F401  (mathutils.bvhtree)
    from contact_shape_transfer import core
    from contact_shape_transfer.core import body_data

    topo = body_data.load_topology()
    src, tgt = body_data.load_body("average_male"), body_data.load_body("fat_male")
    pose = body_data.load_pose("average_male", "walk")
    index = np.arange(n) % pose.frame_count
    laps = np.arange(n) // pose.frame_count
    lap = pose.root_translation[-1] - pose.root_translation[0] + (pose.root_translation[-1] - pose.root_translation[-2])
    lap[2] = 0.0
    looped = body_data.Pose("walk", "average_male", pose.rotations[index],
                            pose.root_translation[index] + laps[:, None] * lap, False)
    frames = body_data.skin(topo, src, looped)
    before = _rss_mb()
    t = time.perf_counter()
    res = core.transfer_animation(src.rest, frames, tgt.rest, topo.polygons, topo.parts, topo.root)
    seconds = time.perf_counter() - t
    return {"frames": n, "rss_inputs_mb": before, "rss_peak_mb": _rss_mb(),
            "result_mb": res.frames.nbytes / 2**20, "input_frames_mb": frames.nbytes / 2**20,
            "s_per_frame": seconds / n}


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
    out = temporal_filter.smooth_corrections(base, R, 0.5, hold, weights)
    tv = volume.part_volumes(layout, tgt.rest)
    out = animation._restore_volumes(layout, out, tv, hold, **({"copy": False} if new else {}))
    return {"frames": n, "rss_frames_mb": before, "rss_peak_mb": _rss_mb(),
            "result_mb": R.nbytes / 2**20, "seconds": time.perf_counter() - t}


def main(argv) -> int:
    if argv and argv[0] == "--child":
        print(json.dumps(child(int(argv[1]))))
        return 0
    if argv and argv[0] == "--postpass":
        print(json.dumps(postpass(int(argv[1]))))
        return 0
    rows = []
    for n in (int(a) for a in (argv or ["100", "1000"])):
        out = subprocess.run([sys.executable, "-m", "bench.memory", "--child", str(n)],
                             capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print("| frames | input frames MB | result MB | peak RSS before run MB | peak RSS MB | s/frame |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['frames']} | {r['input_frames_mb']:.0f} | {r['result_mb']:.0f} | "
              f"{r['rss_inputs_mb']:.0f} | {r['rss_peak_mb']:.0f} | {r['s_per_frame']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
