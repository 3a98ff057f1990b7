# SPDX-License-Identifier: GPL-3.0-or-later
"""Landmarks for the fit's pre-pose from two rigs mapped by bone-name presets (no Blender
data: ``core.rig_landmarks``)."""

import importlib

import numpy as np
import pytest

from conftest import PACKAGE

bd = importlib.import_module(PACKAGE + ".core.body_data")
bm = importlib.import_module(PACKAGE + ".core.bone_maps")
rl = importlib.import_module(PACKAGE + ".core.rig_landmarks")
tf = importlib.import_module(PACKAGE + ".core.template_fit")


@pytest.fixture(scope="module")
def rig():
    topo = bd.load_topology()
    body = bd.load_body("average_male")
    return topo, body


def mixamo(topo, heads):
    """Mixamo names at the means of the MPFB bones' heads of each joint."""
    index = {n: i for i, n in enumerate(topo.bone_names)}
    names, out = [], []
    for joint, group in bm.PRESETS["MIXAMO"].items():
        found = [heads[index[n]] for n in bm.PRESETS["MPFB_DEFAULT"].get(joint, ()) if n in index]
        if found:
            names.append("mixamorig:" + group[0])
            out.append(np.mean(found, axis=0))
    return names, np.array(out)


def test_mpfb_source_onto_a_mixamo_rig(rig):
    topo, body = rig
    names, heads = mixamo(topo, body.bone_heads + (0.3, 0.0, 0.0))
    W = topo.weights.toarray()
    marks, why = rl.rig_landmarks(topo.bone_names, topo.bone_parents, body.bone_heads, names[::-1], heads[::-1],
                                  list(topo.bone_names), W, body.rest)
    assert why == "" and len(marks) == 24 and marks.total == 27
    assert (marks.source_preset, marks.character_preset) == ("MPFB_DEFAULT", "MIXAMO")
    assert "Neck1" not in marks.canonical and "LHipJoint" not in marks.canonical
    # parents first, the root first; the same joints at the same places (shifted 30 cm)
    assert marks.canonical[0] == "Hips" and marks.parents[0] == -1
    assert all(0 <= p < k for k, p in enumerate(marks.parents) if k)
    assert np.allclose(marks.character_heads - marks.template_heads, (0.3, 0.0, 0.0))
    k = marks.canonical
    assert k[marks.parents[k.index("LeftForeArm")]] == "LeftArm"
    assert k[marks.parents[k.index("LeftUpLeg")]] == "Hips"        # through the missing hip joint
    toes = [list(topo.bone_names).index(f"toe{i}-1.L") for i in range(1, 6)]
    assert np.allclose(marks.template_heads[k.index("LeftToeBase")], body.bone_heads[toes].mean(0))
    # every bone's weight lands on its nearest landmark ancestor: rows sum to 1, the fingers on the hand
    assert np.allclose(marks.weights.sum(1), 1.0)
    finger = list(topo.bone_names).index("finger3-2.L")
    hand = k.index("LeftHand")
    rows = W[:, finger] > 0.5
    assert rows.any() and np.all(marks.weights[rows].argmax(1) == hand)
    # the transforms put the template's landmark bones on the character's
    P = tf.prepose_transforms(marks.parents, marks.template_heads, marks.character_heads)
    moved = np.einsum("bij,bj->bi", P[:, :, :3], marks.template_heads) + P[:, :, 3]
    assert np.abs(moved - marks.character_heads).max() < 1e-9


def test_too_few_or_unknown_bones_are_refused_with_counts(rig):
    topo, body = rig
    W = topo.weights.toarray()
    args = (topo.bone_names, topo.bone_parents, body.bone_heads)
    few = ["mixamorig:Hips", "mixamorig:Spine", "mixamorig:LeftArm", "mixamorig:LeftForeArm"]
    marks, why = rl.rig_landmarks(*args, few, np.zeros((4, 3)), list(topo.bone_names), W, body.rest)
    assert marks is None and why == "4 of 27 bones matched (no LeftUpLeg, LeftLeg, RightUpLeg)"
    marks, why = rl.rig_landmarks(*args, ["a", "b", "c"], np.zeros((3, 3)), list(topo.bone_names), W, body.rest)
    assert marks is None and why == "its bone names match no known rig"
    # a vertex with no bone weight goes to the landmark bone nearest it
    names, heads = mixamo(topo, body.bone_heads)
    W0 = W.copy()
    W0[0] = 0.0
    marks, _ = rl.rig_landmarks(*args, names, heads, list(topo.bone_names), W0, body.rest)
    near = np.argmin(np.linalg.norm(marks.template_heads - body.rest[0], axis=1))
    assert marks.weights[0, near] == 1.0


def test_the_same_rig_convention_adds_every_equal_named_bone(rig):
    """An MPFB-named character rig: the 27 joints and every other bone of the same name
    (spine, fingers ...) are landmarks; the weights are then the Source's own groups."""
    topo, body = rig
    W = topo.weights.toarray()
    upper = [n.upper() for n in topo.bone_names]                 # names compare without case
    marks, why = rl.rig_landmarks(topo.bone_names, topo.bone_parents, body.bone_heads, upper, body.bone_heads,
                                  list(topo.bone_names), W, body.rest)
    assert why == "" and marks.total == 27
    used = 5 + 5 - 2                                             # five toe bones per foot in one joint
    assert len(marks) == len(topo.bone_names) - used
    assert "finger3-2.L" in marks.canonical and marks.character_bones[marks.canonical.index("finger3-2.L")] == "FINGER3-2.L"
    assert np.allclose(marks.weights.sum(1), 1.0)
    assert all(0 <= p < k for k, p in enumerate(marks.parents) if k)
