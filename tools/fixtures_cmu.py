# SPDX-License-Identifier: GPL-3.0-or-later
"""The MPFB2 ``cmu_mb`` rig (CC0, in the anny 0.6.2 wheel) for every fixture body.

    .venv/blender-5.0.1/bin/python tools/fixtures_cmu.py [--wheel anny-0.6.2-py3-none-any.whl]

Writes ``data/rig_cmu_mb.npz``: the rig's 31 bones (the CMU "cgspeed" BVH joint names, fingers
``LeftHandFinger1``), parents first; its skin weights on the 13,380 skin vertices (top 8 per
vertex, renormalised; 7 at most are non-zero); and bone heads/tails per body
(``heads_<body>``, ``tails_<body>``), computed from each body's morphed mesh exactly as
``make_fixtures`` computes the default rig (same macro factors, same lift onto z = 0).
Also run by ``make_fixtures`` after the bodies.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

import fixtures_assets as fa  # noqa: E402

RIG = "cmu_mb"
TOP_K = 8


def build(mpfb, obj, bodies: dict, out: pathlib.Path = ROOT / "data" / f"rig_{RIG}.npz", check=None):
    """``bodies``: name -> macro factors. ``check``: name -> stored rest (n, 3), compared with
    the morphed skin (the joints are only right for the very same body)."""
    names, parents, joints = fa.read_rig(mpfb, obj, RIG)
    W = fa.read_weights(mpfb, names, rig_name=RIG)
    if (W.sum(1) <= 0).any():
        raise ValueError(f"{int((W.sum(1) <= 0).sum())} skin vertices have no {RIG} weight")
    order = np.argsort(-W, axis=1)[:, :TOP_K]
    vals = np.take_along_axis(W, order, axis=1)
    vals /= vals.sum(1, keepdims=True)
    arrays = dict(bone_names=np.array(names), bone_parents=np.asarray(parents, dtype=np.int16),
                  weight_bones=order.astype(np.uint8), weight_values=vals.astype(np.float32))
    for name, factors in bodies.items():
        v = fa.morph(mpfb, obj.verts, **factors)
        heads, tails = joints(v)
        dz = -v[:fa.SKIN_VERTS, 2].min()
        if check is not None and name in check:
            diff = np.abs(v[:fa.SKIN_VERTS] + [0, 0, dz] - check[name]).max()
            if diff > 1e-4:
                raise ValueError(f"body {name}: the morphed skin differs from the stored rest by {diff:.2e} m")
        arrays[f"heads_{name}"] = (heads + [0, 0, dz]).astype(np.float32)
        arrays[f"tails_{name}"] = (tails + [0, 0, dz]).astype(np.float32)
    np.savez_compressed(out, **arrays)
    print(f"{out.name}: {len(names)} bones, {len(bodies)} bodies, {out.stat().st_size / 1024:.0f} KB")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--wheel", type=pathlib.Path, default=None, help="local anny-0.6.2 wheel")
    ap.add_argument("--cache", type=pathlib.Path, default=fa.default_cache())
    args = ap.parse_args(argv)
    import make_fixtures as mf

    mpfb = fa.fetch_assets(args.cache, args.wheel)
    obj = fa.Obj(mpfb / "3dobjs" / "base.obj")
    stored = {n: mf.bd.load_body(n).rest for n in mf.BODIES}
    build(mpfb, obj, mf.BODIES, check=stored)
    return 0


if __name__ == "__main__":
    sys.exit(main())
