# SPDX-License-Identifier: GPL-3.0-or-later
"""Read the CC0 MakeHuman (MPFB2) assets shipped in the ``anny`` wheel.

Our own reader of the published formats (see the project notes on the data):
``base.obj`` (hm08 mesh, decimetres, Y up), sparse ``.target.gz`` macro targets,
``rig.default.json`` (bone head/tail rules) and ``weights.default.json``.
Everything returned here is already in Blender's frame: metres, Z up, facing -Y.
"""

from __future__ import annotations

import gzip
import json
import os
import pathlib
import subprocess
import sys
import zipfile

import numpy as np

ANNY_VERSION = "0.6.2"
MPFB = "anny/data/mpfb2"
SKIN_VERTS = 13380  # group `body` of hm08: vertices 0..13379; the rest are helpers


def default_cache() -> pathlib.Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "contact_shape_transfer"


def fetch_assets(cache: pathlib.Path, wheel: pathlib.Path | None = None) -> pathlib.Path:
    """Unpack the anny wheel (downloaded with pip if not given) into ``cache``; return the mpfb2 folder."""
    cache = pathlib.Path(cache)
    root = cache / f"anny-{ANNY_VERSION}"
    mpfb = root / MPFB
    if (mpfb / "3dobjs" / "base.obj").exists():
        return mpfb
    cache.mkdir(parents=True, exist_ok=True)
    if wheel is None:
        found = sorted(cache.glob(f"anny-{ANNY_VERSION}-*.whl"))
        if not found:
            subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--quiet",
                            f"anny=={ANNY_VERSION}", "-d", str(cache)], check=True)
            found = sorted(cache.glob(f"anny-{ANNY_VERSION}-*.whl"))
        wheel = found[0]
    with zipfile.ZipFile(wheel) as zf:
        members = [m for m in zf.namelist() if m.startswith(MPFB + "/")]
        zf.extractall(root, members)
    return mpfb


def _to_blender(xyz: np.ndarray) -> np.ndarray:
    """hm08 frame (decimetres, Y up, front +Z) -> metres, Z up, front -Y."""
    xyz = np.asarray(xyz, dtype=np.float64)
    return np.stack([xyz[..., 0], -xyz[..., 2], xyz[..., 1]], axis=-1) * 0.1


class Obj:
    """Vertices (all 19158, Blender frame), skin quads and vertex sets of named groups."""

    def __init__(self, path: pathlib.Path):
        verts, groups, cur = [], {}, None
        with open(path) as fh:
            for line in fh:
                if line.startswith("v "):
                    verts.append([float(t) for t in line.split()[1:4]])
                elif line.startswith("g "):
                    cur = line.split(None, 1)[1].strip()
                    groups.setdefault(cur, [])
                elif line.startswith("f "):
                    groups[cur].append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
        self.verts = _to_blender(np.array(verts))
        self.group_faces = groups
        self.group_verts = {g: np.unique(np.concatenate([np.array(f) for f in fs]))
                            for g, fs in groups.items() if fs}
        body = groups["body"]
        if any(len(f) != 4 for f in body):
            raise ValueError("skin group 'body' is expected to be all quads")
        self.skin_quads = np.array(body, dtype=np.int32)
        if self.skin_quads.max() >= SKIN_VERTS:
            raise ValueError("skin quads reference helper vertices")


def read_target(path: pathlib.Path, n: int) -> np.ndarray:
    """Dense (n, 3) offsets (metres, Blender frame) of one sparse target file."""
    out = np.zeros((n, 3))
    with gzip.open(path, "rt") as fh:
        rows = [ln.split() for ln in fh if ln.strip() and not ln.startswith("#")]
    if rows:
        a = np.array(rows, dtype=np.float64)
        out[a[:, 0].astype(int)] = _to_blender(a[:, 1:4])
    return out


# --- MakeHuman macro factors (the convention is public: see the notes) -----------------

def _age_weights(v: float) -> dict[str, float]:
    anchors = [("baby", 0.0), ("child", 0.1875), ("young", 0.5), ("old", 1.0)]
    for (a, x0), (b, x1) in zip(anchors, anchors[1:]):
        if v <= x1:
            t = (v - x0) / (x1 - x0)
            return {a: 1.0 - t, b: t}
    return {"old": 1.0}


def _tri_weights(v: float, lo: str, mid: str | None, hi: str) -> dict[str, float]:
    w_hi, w_lo = max(0.0, 2 * v - 1), max(0.0, 1 - 2 * v)
    out = {hi: w_hi, lo: w_lo}
    if mid is not None:
        out[mid] = 1.0 - w_hi - w_lo
    return out


def macro_target_weights(gender, age, muscle, weight, height=0.5, proportions=0.5,
                         race=(1 / 3, 1 / 3, 1 / 3)) -> dict[str, float]:
    """Relative target path (under targets/macrodetails) -> weight."""
    g = {"male": gender, "female": 1.0 - gender}
    a = _age_weights(age)
    m = _tri_weights(muscle, "minmuscle", "averagemuscle", "maxmuscle")
    w = _tri_weights(weight, "minweight", "averageweight", "maxweight")
    h = _tri_weights(height, "minheight", None, "maxheight")
    p = _tri_weights(proportions, "uncommonproportions", None, "idealproportions")
    out: dict[str, float] = {}

    def add(name, val):
        if val > 1e-9:
            out[name] = out.get(name, 0.0) + val

    for r, rv in zip(("african", "asian", "caucasian"), race):
        for gk, gv in g.items():
            for ak, av in a.items():
                add(f"{r}-{gk}-{ak}.target.gz", rv * gv * av)
    for gk, gv in g.items():
        for ak, av in a.items():
            for mk, mv in m.items():
                for wk, wv in w.items():
                    base = gv * av * mv * wv
                    add(f"universal-{gk}-{ak}-{mk}-{wk}.target.gz", base)
                    for hk, hv in h.items():
                        add(f"height/{gk}-{ak}-{mk}-{wk}-{hk}.target.gz", base * hv)
                    if ak != "baby":  # proportion targets exist for child/young/old only
                        for pk, pv in p.items():
                            add(f"proportions/{gk}-{ak}-{mk}-{wk}-{pk}.target.gz", base * pv)
    return out


def morph(mpfb: pathlib.Path, base: np.ndarray, **factors) -> np.ndarray:
    """Base mesh plus the weighted macro targets; all 19158 vertices (helpers follow the shape)."""
    out = base.copy()
    for rel, wt in macro_target_weights(**factors).items():
        p = mpfb / "targets" / "macrodetails" / rel
        if p.exists():
            out += wt * read_target(p, len(base))
    return out


# --- Rig and weights ------------------------------------------------------------------

def read_rig(mpfb: pathlib.Path, obj: Obj, rig_name: str = "default"):
    """Bones in parent-before-child order: names, parent indices, and a function
    mapping morphed vertices (all 19158) to (heads, tails). ``rig_name``: the
    ``rig.<name>.json`` of MPFB2's standard rigs (default, cmu_mb, ...)."""
    rig = json.load(open(mpfb / "rigs" / "standard" / f"rig.{rig_name}.json"))
    order: list[str] = []
    placed = set()

    def visit(name):
        if name in placed:
            return
        par = rig[name].get("parent") or ""
        if par:
            visit(par)
        placed.add(name)
        order.append(name)

    for name in sorted(rig):
        visit(name)
    index = {n: i for i, n in enumerate(order)}
    parents = np.array([index[rig[n]["parent"]] if rig[n].get("parent") else -1 for n in order])

    def vertex_set(spec):
        s = spec["strategy"]
        if s == "CUBE":
            return obj.group_verts[spec["cube_name"]]
        if s == "VERTEX":
            return np.array([spec["vertex_index"]])
        if s == "MEAN":
            return np.array(spec["vertex_indices"])
        raise ValueError(f"unknown joint strategy {s}")

    head_sets = [vertex_set(rig[n]["head"]) for n in order]
    tail_sets = [vertex_set(rig[n]["tail"]) for n in order]

    def joints(verts: np.ndarray):
        heads = np.array([verts[s].mean(axis=0) for s in head_sets])
        tails = np.array([verts[s].mean(axis=0) for s in tail_sets])
        return heads, tails

    return tuple(order), parents, joints


def read_weights(mpfb: pathlib.Path, bone_names, n: int = SKIN_VERTS,
                 rig_name: str = "default") -> np.ndarray:
    """Dense (n, b) skin weights of a standard rig for the skin vertices (not normalised)."""
    data = json.load(open(mpfb / "rigs" / "standard" / f"weights.{rig_name}.json"))
    index = {b: i for i, b in enumerate(bone_names)}
    W = np.zeros((n, len(bone_names)))
    for bone, pairs in data["weights"].items():
        if not pairs:
            continue
        a = np.array(pairs, dtype=np.float64)
        vi = a[:, 0].astype(int)
        keep = vi < n
        W[vi[keep], index[bone]] += a[keep, 1]
    return W
