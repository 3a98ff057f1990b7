# SPDX-License-Identifier: GPL-3.0-or-later
"""Rigify's deform-bone names in the bone-name presets (``core.bone_maps``, preset
'RIGIFY'): a generated Rigify human's DEF- bones are recognised among its ORG-/MCH-/control
bones, a CMU clip maps onto them, and a Rigify character's rig gives the template fit's
pre-pose landmarks (``core.rig_landmarks``) against the MPFB Source. No Blender data."""

import importlib

import numpy as np
import pytest

from conftest import PACKAGE

bd = importlib.import_module(PACKAGE + ".core.body_data")
bm = importlib.import_module(PACKAGE + ".core.bone_maps")
rl = importlib.import_module(PACKAGE + ".core.rig_landmarks")

#: The deform bones of Rigify's generated human metarig (Blender 4.x), without the face.
RIGIFY_DEF = (
    ["DEF-spine", "DEF-spine.001", "DEF-spine.002", "DEF-spine.003", "DEF-spine.004", "DEF-spine.005",
     "DEF-spine.006", "DEF-breast.L", "DEF-breast.R"]
    + [f"{b}.{s}" for s in "LR" for b in (
        "DEF-pelvis", "DEF-thigh", "DEF-thigh", "DEF-shin", "DEF-shin", "DEF-foot", "DEF-toe", "DEF-shoulder",
        "DEF-upper_arm", "DEF-forearm", "DEF-hand", "DEF-thumb.01", "DEF-thumb.02", "DEF-f_index.01",
        "DEF-f_index.02", "DEF-palm.01")]
    + [f"{b}.{s}.001" for s in "LR" for b in ("DEF-thigh", "DEF-shin", "DEF-upper_arm", "DEF-forearm")])
#: What a generated rig holds besides (controls, mechanism and original bones).
RIGIFY_OTHER = ["root", "torso", "hips", "chest", "ORG-spine", "ORG-thigh.L", "MCH-thigh_parent.L",
                "upper_arm_fk.L", "hand_ik.L", "thigh_ik.R", "VIS_upper_arm_ik_pole.L"]


def test_rigify_deform_bones_are_recognised_among_the_rigs_other_bones():
    names = sorted(set(RIGIFY_DEF)) + RIGIFY_OTHER
    preset, count = bm.detect_preset(names)
    assert preset == "RIGIFY" and count == len(bm.PRESETS["RIGIFY"]) == len(bm.CANONICAL) - 2   # no finger base
    assert bm.PRESET_LABELS["RIGIFY"] == "Rigify (DEF- bones)"
    # names compared without case; no other preset claims them
    assert bm.detect_preset([n.lower() for n in names])[0] == "RIGIFY"
    assert all(bm.preset_matches(p, names) < 3 for p in bm.PRESETS if p != "RIGIFY")


def test_a_cmu_clip_maps_onto_the_first_segment_of_each_rigify_limb():
    names = sorted(set(RIGIFY_DEF)) + RIGIFY_OTHER
    mapping = bm.map_bones(bm.CANONICAL, names)
    assert (mapping.clip_preset, mapping.rig_preset) == ("CMU", "RIGIFY")
    assert not mapping.missing and len(mapping) == len(bm.CANONICAL) - 2
    assert mapping.unknown == ["LeftFingerBase", "RightFingerBase"]   # listed, not guessed
    assert mapping.pairs["LeftArm"] == ("DEF-upper_arm.L",) and mapping.pairs["RightForeArm"] == ("DEF-forearm.R",)
    assert mapping.pairs["LeftUpLeg"] == ("DEF-thigh.L",) and mapping.pairs["Hips"] == ("DEF-spine",)
    assert mapping.pairs["Head"] == ("DEF-spine.006",)
    # a twist segment is never a joint (one rotation each would turn the limb twice)
    assert not any(b.endswith(".001") for bones in mapping.pairs.values() for b in bones
                   if b.startswith(("DEF-thigh", "DEF-shin", "DEF-upper_arm", "DEF-forearm")))


@pytest.fixture(scope="module")
def rig():
    return bd.load_topology(), bd.load_body("fat_male")


def test_a_rigify_character_gives_the_mpfb_source_its_pre_pose_landmarks(rig):
    """A Rigify rig at the fat male's joints (each DEF- joint at the MPFB bones' heads of the
    same canonical joint; twist segments halfway down their limb): the landmarks are its
    joints, at its heads, with the MPFB Source's."""
    topo, body = rig
    source = bd.load_body("average_male")
    index = {n: i for i, n in enumerate(topo.bone_names)}
    names, heads = [], []
    for joint, group in bm.PRESETS["RIGIFY"].items():
        found = [body.bone_heads[index[n]] for n in bm.PRESETS["MPFB_DEFAULT"].get(joint, ()) if n in index]
        if found:
            names.append(group[0])
            heads.append(np.mean(found, axis=0))
    # the twist segments and control bones are in the rig too (not landmarks)
    for segment, (a, b) in {"DEF-upper_arm.L.001": ("LeftArm", "LeftForeArm"),
                            "DEF-thigh.R.001": ("RightUpLeg", "RightLeg")}.items():
        names.append(segment)
        heads.append((heads[names.index(bm.PRESETS["RIGIFY"][a][0])]
                      + heads[names.index(bm.PRESETS["RIGIFY"][b][0])]) / 2)
    names += ["root", "torso", "MCH-thigh_parent.L"]
    heads += [np.zeros(3), heads[0], heads[0]]
    heads = np.array(heads)
    W = topo.weights.toarray()
    marks, why = rl.rig_landmarks(topo.bone_names, topo.bone_parents, source.bone_heads, names, heads,
                                  list(topo.bone_names), W, source.rest)
    assert why == "" and marks is not None
    assert (marks.source_preset, marks.character_preset) == ("MPFB_DEFAULT", "RIGIFY")
    assert len(marks) == marks.total == 27   # every joint MPFB's default rig has (no Spine-finger base)
    assert set(rl.NEEDED) <= set(marks.canonical)
    k = marks.canonical
    assert marks.character_bones[k.index("LeftArm")] == "DEF-upper_arm.L"
    assert np.allclose(marks.character_heads[k.index("LeftForeArm")],
                       body.bone_heads[index["lowerarm01.L"]])
    assert np.allclose(marks.template_heads[k.index("LeftForeArm")], source.bone_heads[index["lowerarm01.L"]])
