# SPDX-License-Identifier: GPL-3.0-or-later
"""Fingers registered finger by finger? The pre-posed fits of ``bench/prepose_transfer.py``
judged on the hands (issue #13, docs/topology.md).

    .venv/blender-5.0.1/bin/python bench/finger_registration.py [--characters fat_female_decimate]
        [--rigs shape,mixamo,mpfb,apose] [--fits DIR] [--output file.json]

For each remeshed body skinned into her T-pose and its fit (the same fits and cache as
``bench/prepose_transfer.py``: use a fresh ``--fits`` folder for each code version): her
vertices of each hand (her own hm08 skin weights: the hand's subtree weighs over 0.5)
bound to a template finger or the palm other than their own. A vertex's finger is the
group of largest summed weight among the palm (wrist, metacarpals) and finger1..finger5
(thumb .. little finger), for her by her own weights (``body_data.remeshed_weights``),
for the template by the template's weights at the bound triangle's corner of largest
weight. Also the fit's surface distance (mean both ways, mm), the correspondence error
against her hm08 mesh in the same pose (mean, and on her hand vertices, mm) and the fit's
CPU seconds. ``apose``: the character in her own A-pose rest fitted without pre-pose (the
reference).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import tempfile

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import prepose_transfer as pt  # noqa: E402  (bpy first, the cached fits)

from contact_shape_transfer.core import binding as bn  # noqa: E402
from contact_shape_transfer.core import body_data as bd  # noqa: E402
from contact_shape_transfer.core import template_fit as tf  # noqa: E402

MM = 1000.0
GROUPS = ("palm", "finger1", "finger2", "finger3", "finger4", "finger5")


def finger_groups(topo, side):
    """(b, 7) bone -> group indicator for one hand ("L" or "R"): the six GROUPS, and a last
    column for every bone outside the hand."""
    out = np.zeros((len(topo.bone_names), len(GROUPS) + 1))
    for j, name in enumerate(topo.bone_names):
        if name in (f"wrist.{side}",) or name.startswith("metacarpal") and name.endswith(f".{side}"):
            out[j, 0] = 1.0
        elif name.startswith("finger") and name.endswith(f".{side}"):
            out[j, int(name[6])] = 1.0
        else:
            out[j, -1] = 1.0
    return out


def wrong_fingers(topo, rest, polygons, template, weights_c, side):
    """(hand vertices, bound to another finger or the palm) for one hand of the character."""
    groups = finger_groups(topo, side)
    own = np.asarray(weights_c @ groups)
    hand = own[:, :-1].sum(1) > 0.5
    b = bn.bind(rest, template, topo.polygons, topo.labels(), character_polygons=polygons)
    corner = b.triangles[np.arange(len(rest)), np.argmax(b.weights, axis=1)]
    tpl = np.asarray(topo.weights @ groups)[corner]
    wrong = np.argmax(own[hand, :-1], axis=1) != np.argmax(tpl[hand, :-1], axis=1)
    return int(hand.sum()), int(wrong.sum())


def apose_fit(topo, source, name, folder):
    """(rest, polygons, fitted template, summary) of the character in her own A-pose rest,
    fitted without pre-pose (the reference), cached as ``pt.fitted``."""
    ch = bd.load_remeshed(name)
    path = pathlib.Path(folder) / f"cst-prepose-fit-{name}-apose.npz"
    if path.exists():
        z = np.load(path, allow_pickle=False)
        return ch.vertices, ch.polygons, z["template"], json.loads(str(z["summary"]))
    template, _b, summary, _e, _p = pt.fit_op.compute_fit(
        source.rest, topo.polygons, topo.labels(), list(topo.part_names), ch.vertices, ch.polygons, np.eye(4),
        root=topo.root)
    summary = {k: summary[k] for k in ("surface_mm", "cpu_seconds")}
    np.savez(path, template=template, summary=json.dumps(summary))
    return ch.vertices, ch.polygons, template, summary


def measure(topo, source, name, rig, folder):
    ch = bd.load_remeshed(name)
    weights_c = bd.remeshed_weights(topo, ch)
    body = bd.load_body(ch.body)
    if rig == "apose":
        rest, polygons, template, summary = apose_fit(topo, source, name, folder)
        original = body.rest
    else:
        rest, polygons, template, _pose, summary = pt.fitted(topo, source, name, rig, folder)
        original = bd.skin(topo, body, bd.load_pose(ch.body, "t_pose"))   # her hm08 mesh in the same pose
    err = tf.correspondence_error(template, topo.polygons, original, rest)
    row = {"character": name, "rig": rig, "surface_mm": summary["surface_mm"],
           "cpu_seconds": summary.get("cpu_seconds"), "correspondence_mm": float(err.mean() * MM)}
    for side in ("R", "L"):
        count, wrong = wrong_fingers(topo, rest, polygons, template, weights_c, side)
        hand = np.asarray(weights_c @ finger_groups(topo, side))[:, :-1].sum(1) > 0.5
        row[f"hand.{side}"] = {"vertices": count, "wrong_finger": wrong,
                               "correspondence_mm": float(err[hand].mean() * MM)}
    return row


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--characters", default="fat_female_decimate")
    p.add_argument("--rigs", default="shape,mixamo,mpfb")
    p.add_argument("--fits", default=tempfile.gettempdir())
    p.add_argument("--output", default=None)
    a = p.parse_args(argv)
    topo = bd.load_topology()
    source = bd.load_body(pt.TEMPLATE)
    rows = []
    for name in a.characters.split(","):
        for rig in a.rigs.split(","):
            row = measure(topo, source, name, rig, a.fits)
            rows.append(row)
            print(f"{name} {rig}: wrong finger hand.R {row['hand.R']['wrong_finger']} of "
                  f"{row['hand.R']['vertices']}, hand.L {row['hand.L']['wrong_finger']} of "
                  f"{row['hand.L']['vertices']}; surface {row['surface_mm']:.2f} mm, correspondence "
                  f"{row['correspondence_mm']:.1f} mm (hands {row['hand.R']['correspondence_mm']:.1f} / "
                  f"{row['hand.L']['correspondence_mm']:.1f}), fit {row['cpu_seconds']:.1f} s CPU", flush=True)
    if a.output:
        pathlib.Path(a.output).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
