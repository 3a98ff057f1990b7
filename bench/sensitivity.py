# SPDX-License-Identifier: GPL-3.0-or-later
"""How far the fast solver's result moves for perturbations that should not move it (issue 12).

    python bench/sensitivity.py [--cases SRC>TGT:POSE,...] [--seeds 1,2] [--noise 1e-9]
                                [--angle 134] [--iterations N] [--trace SRC>TGT:POSE]

For each case: the aligned solve (the reference), the same with the Target's rest moved
by Gaussian noise of ``--noise`` metres (one solve per seed), and the same scene turned
rigidly by ``--angle`` degrees about Z and moved (Source rest, posed Source and Target
alike; the result turned back). The solver is meant to be equivariant under that motion
and continuous under that noise: printed are the mean and max vertex distance (mm) of
each to the reference. Contacts are detected once from the aligned Source (they depend on
the Source only) and passed to every solve.

``--trace`` runs one case twice (aligned, and with the first seed's noise) recording
every penetration query, contact residual, shape/volume step and local round of the fast
minimizer, and prints the first call whose answer differs discretely (another number of
penetrating vertices, residual rows, or a vertex distance above 1e-6 m in its output):
where the two runs part.
"""

from __future__ import annotations

import argparse
import time

import bpy  # noqa: F401  (mathutils)
import numpy as np

from contact_shape_transfer import core
from contact_shape_transfer.core import body_data, collision, energy, minimize_fast

DEFAULT_CASES = (
    "average_male>obese_female:hand_on_belly",
    "average_male>fat_male:hand_on_belly",
    "average_male>child:hand_on_shoulder",
    "average_male>child:hand_on_belly",
    "fat_male>fat_female:sitting",
    "average_male>muscular_male:sitting",
    "fat_male>thin_tall_male:arms_down",
    "average_male>fat_female:run",
    "fat_male>old_heavy_male:seated_hands_on_knees",
)


def rot_z(degrees):
    t = np.radians(degrees)
    return np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]])


def parse(case):
    pair, pose = case.split(":")
    src, tgt = pair.split(">")
    return src, tgt, pose


class Case:
    def __init__(self, text, settings):
        self.text = text
        self.topo = body_data.load_topology()
        src, tgt, pose_name = parse(text)
        self.source = body_data.load_body(src)
        self.target = body_data.load_body(tgt).rest
        pose = body_data.load_pose(src, pose_name)
        frames = [0] if pose.frame_count > 1 else None
        self.posed = np.asarray(body_data.skin(self.topo, self.source, pose, frames=frames)).reshape(-1, 3)
        self.settings = settings
        t = self.topo
        self.contacts = core.detect_contacts(self.source.rest, self.posed, t.polygons, t.parts, t.root, settings)

    def solve(self, source=None, posed=None, target=None):
        t = self.topo
        res = core.transfer_pose(self.source.rest if source is None else source,
                                 self.posed if posed is None else posed,
                                 self.target if target is None else target,
                                 t.polygons, t.parts, t.root, self.settings, contacts=self.contacts)
        return res

    def noisy(self, seed, scale):
        return self.target + np.random.default_rng(seed).normal(0.0, scale, self.target.shape)


def dist_mm(a, b):
    d = np.linalg.norm(np.asarray(a) - np.asarray(b), axis=1) * 1000.0
    return float(d.mean()), float(d.max())


def measure(args, settings):
    rows = []
    print(f"{'case':52} {'perturbation':>16} {'mean mm':>9} {'max mm':>9} {'s':>6}")
    for text in args.cases.split(","):
        c = Case(text, settings)
        t0 = time.perf_counter()
        ref = c.solve()
        secs = time.perf_counter() - t0
        print(f"{text:52} {'(reference)':>16} {'':>9} {'':>9} {secs:6.2f}", flush=True)
        out = []
        for seed in args.seeds:
            v = c.solve(target=c.noisy(seed, args.noise)).vertices
            m, x = dist_mm(v, ref.vertices)
            out.append((f"noise seed {seed}", m, x))
            print(f"{'':52} {out[-1][0]:>16} {m:9.3f} {x:9.3f}", flush=True)
        if args.angle:
            R = rot_z(args.angle)
            shift = np.array([1.3, -2.1, 0.0])
            move = lambda X: X @ R.T + shift  # noqa: E731
            v = c.solve(move(c.source.rest), move(c.posed), move(c.target)).vertices
            back = (v - shift) @ R
            m, x = dist_mm(back, ref.vertices)
            out.append((f"turned {args.angle:g}°", m, x))
            print(f"{'':52} {out[-1][0]:>16} {m:9.3f} {x:9.3f}", flush=True)
        rows.append((text, out))
    worst_mean = max(m for _, o in rows for _, m, _ in o)
    worst_max = max(x for _, o in rows for _, _, x in o)
    print(f"worst: mean {worst_mean:.3f} mm, max {worst_max:.3f} mm over {len(rows)} cases")
    return rows


# --- tracing ---------------------------------------------------------------------------------

class Tracer:
    """Records a summary of every call of a few solver functions (patched at class/module level)."""

    def __init__(self):
        self.log = None
        self._orig = []

    def _patch(self, owner, name, summarise):
        orig = getattr(owner, name)
        tracer = self

        def wrapper(*a, **k):
            out = orig(*a, **k)
            if tracer.log is not None:
                tracer.log.append((name, summarise(a, k, out)))
            return out

        setattr(owner, name, wrapper)
        self._orig.append((owner, name, orig))

    def install(self):
        def pen_summary(a, k, out):
            trial = k.get("transforms") is not None
            key = out.vertex * 100 + out.part
            o = np.argsort(key)
            return {"trial": trial, "n": len(out.vertex), "v": key[o],
                    "depth": out.depth[o].copy(), "V": np.asarray(a[1]).copy()}

        def res_summary(a, k, out):
            return {"rows": len(out[0]), "r": out[0].copy()}

        def vout(a, k, out):
            V = out[0] if isinstance(out, tuple) else out
            return {"V": np.asarray(V).copy()}

        self._patch(collision.CollisionModel, "penetrations", pen_summary)
        self._patch(energy.EnergyModel, "contact_residuals", res_summary)
        self._patch(minimize_fast, "rigid_penetrations",
                    lambda a, k, out: {"n": len(out.vertex), "v": np.sort(out.vertex * 100 + out.part)})
        for name in ("contact_solve", "_shape_step", "_set_volumes", "local_contact_solve", "heal_seams"):
            self._patch(minimize_fast, name, vout)


def _differs(x, y, tol=1e-6):
    if set(x) != set(y):
        return "keys"
    for key in x:
        a, b = x[key], y[key]
        if isinstance(a, np.ndarray):
            if a.shape != b.shape:
                return f"{key}: shape {a.shape} vs {b.shape}"
            if key == "v" and not np.array_equal(a, b):
                return f"{key}: other members"
            if a.size and a.dtype.kind == "f":
                d = float(np.max(np.abs(a - b)))
                if d > tol:
                    return f"{key}: max diff {d:.3g}"
        elif a != b:
            return f"{key}: {a} vs {b}"
    return None


def trace(args, settings):
    c = Case(args.trace, settings)
    tr = Tracer()
    tr.install()
    c.solve()   # warm the caches (the target caches would differ between runs)
    logs = []
    R, shift = rot_z(args.angle), np.array([1.3, -2.1, 0.0])
    move = lambda X: X @ R.T + shift  # noqa: E731
    for run in ("aligned", "turned" if args.turn else "noisy"):
        energy._TARGET_CACHE.clear()   # both runs build the target's model (rest overlaps too)
        tr.log = []
        if run == "turned":
            res = c.solve(move(c.source.rest), move(c.posed), move(c.target))
            for _, x in tr.log:   # back into the aligned frame
                if "V" in x:
                    x["V"] = (x["V"] - shift) @ R
            V = (res.vertices - shift) @ R
        else:
            res = c.solve(target=c.target if run == "aligned" else c.noisy(args.seeds[0], args.noise))
            V = res.vertices
        logs.append((tr.log, V))
        tr.log = None
    (la, va), (lb, vb) = logs
    print(f"{args.trace}: {len(la)} vs {len(lb)} calls; result {dist_mm(va, vb)[0]:.3f} mm mean apart")
    first = None
    for i, ((na, xa), (nb, xb)) in enumerate(zip(la, lb)):
        why = "another function" if na != nb else _differs(xa, xb)
        gap = max((float(np.max(np.abs(xa[k] - xb[k]))) for k in ("V",) if k in xa and k in xb
                   and xa[k].shape == xb[k].shape), default=0.0)
        if na == nb == "penetrations" and xa["n"] != xb["n"]:
            for key in np.setxor1d(xa["v"], xb["v"]):
                x = xa if key in xa["v"] else xb
                print(f"     vertex {key // 100} in part {key % 100} only in the "
                      f"{'first' if x is xa else 'second'} run, depth {x['depth'][x['v'] == key][0]:.3g} m")
        print(f"{i:4d} {na:22} {nb if nb != na else '':12} "
              + " ".join(f"{k}={xa[k]}" for k in ("trial", "n", "rows") if k in xa)
              + f"  |dV| {gap:.2e}" + (f"  DIFFERS: {why}" if why else ""))
        if why and first is None:
            first = i
            if not args.all:
                # show a little context after the first difference, then stop
                for j in range(i + 1, min(i + 6, len(la), len(lb))):
                    print(f"     then {la[j][0]} / {lb[j][0]}: {_differs(la[j][1], lb[j][1]) if la[j][0] == lb[j][0] else '-'}")
                break
    if first is not None and la[first][0] == lb[first][0] and "v" in la[first][1]:
        a, b = la[first][1]["v"], lb[first][1]["v"]
        print("only in aligned:", np.setdiff1d(a, b)[:20], " only in noisy:", np.setdiff1d(b, a)[:20],
              "(vertex*100+part)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default=",".join(DEFAULT_CASES))
    ap.add_argument("--seeds", default="1,2", type=lambda s: [int(x) for x in s.split(",")])
    ap.add_argument("--noise", type=float, default=1e-9, help="metres (default 1e-9)")
    ap.add_argument("--angle", type=float, default=134.0, help="degrees about Z (0: skip)")
    ap.add_argument("--iterations", type=int, help="max_iterations (default: the Settings default)")
    ap.add_argument("--trace", help="one case: where the aligned and the noisy run part")
    ap.add_argument("--turn", action="store_true", help="with --trace: the turned scene instead of noise")
    ap.add_argument("--all", action="store_true", help="with --trace: print every call")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a Settings field (repeatable), e.g. --set motion_weight=1e-3")
    args = ap.parse_args(argv)
    fields = {k: float(v) if "." in v or "e" in v else int(v) for k, v in (x.split("=", 1) for x in args.set)}
    if args.iterations is not None:
        fields["max_iterations"] = args.iterations
    settings = core.Settings(**fields)
    if args.trace:
        trace(args, settings)
    else:
        measure(args, settings)


if __name__ == "__main__":
    main()
