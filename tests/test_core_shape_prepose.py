# SPDX-License-Identifier: GPL-3.0-or-later
"""The pre-pose from the character's geometry (``core.shape_prepose``, docs/topology.md "A
pre-pose from the character's shape"): the limbs of the template turned onto a character
without an armature, its joints estimated from its mesh."""

import importlib

import numpy as np
import pytest

from conftest import PACKAGE

bd = importlib.import_module(PACKAGE + ".core.body_data")
rl = importlib.import_module(PACKAGE + ".core.rig_landmarks")
spp = importlib.import_module(PACKAGE + ".core.shape_prepose")

MM = 1000.0


@pytest.fixture(scope="module")
def template():
    """The average male (A-pose) with its rig mapped onto itself: (body, RigLandmarks, limbs)."""
    topo = bd.load_topology()
    body = bd.load_body("average_male")
    names = list(topo.bone_names)
    marks, why = rl.rig_landmarks(names, topo.bone_parents, body.bone_heads, names, body.bone_heads, names,
                                  topo.weights.toarray(), body.rest)
    assert why == ""
    limbs = {n: k for k, n in enumerate(marks.canonical) if n in spp.LIMBS}
    assert set(limbs) == set(spp.LIMBS)
    return topo, body, marks, limbs


def posed(topo, name, pose_name, remeshed=None):
    """(vertices, bone heads) of a body (or its remeshed fixture) skinned into a pose."""
    body = bd.load_body(name)
    pose = bd.load_pose(name, pose_name)
    G = bd.bone_transforms(topo.bone_parents, body.bone_heads, pose.rotations, pose.root_translation)[0]
    heads = np.einsum("bij,bj->bi", G[:, :, :3], body.bone_heads) + G[:, :, 3]
    if remeshed is None:
        return bd.skin(topo, body, pose), heads
    return bd.skin_remeshed(topo, bd.load_remeshed(remeshed), pose), heads


def joint_errors(topo, marks, estimated, heads, joints):
    index = {n: i for i, n in enumerate(topo.bone_names)}
    return {j: float(np.linalg.norm(estimated[marks.canonical.index(j)]
                                    - heads[index[marks.source_bones[marks.canonical.index(j)]]]) * MM)
            for j in joints}


@pytest.mark.parametrize("name, remeshed", [("average_male", None), ("fat_female", "fat_female_decimate")],
                         ids=["same_body", "fat_female_decimated"])
def test_t_pose_arms_are_found_from_the_mesh(template, name, remeshed):
    """A T-pose body without a rig: the arms are raised by about the pose's angle and the
    wrists, elbows and knees land near the true joints (the template's proportions, scaled
    to her height), the legs barely turn."""
    topo, body, marks, limbs = template
    vertices, heads = posed(topo, name, "t_pose", remeshed)
    shape = spp.estimate(body.rest, marks.template_heads, marks.parents, marks.weights, limbs, vertices)
    err = joint_errors(topo, marks, shape.character_heads, heads,
                       ("LeftForeArm", "RightForeArm", "LeftHand", "RightHand", "LeftLeg", "RightLeg"))
    print(shape.text(), {k: round(v) for k, v in err.items()}, f"{shape.seconds:.1f} s CPU")
    assert not shape.still
    for side in ("Left", "Right"):
        raised, _forward = shape.angles[f"{side}Arm"]
        assert 40.0 <= raised <= 70.0             # the upper arm from the A-pose's slope to level
        assert shape.turned_degrees[f"{side}UpLeg"] < 10.0
    # measured: elbows 6 / 23 mm, wrists 3 / 11 mm, knees 0 / 18 mm (same body / fat female);
    # before the arms' centrelines (session 15) elbows 62 / 68 mm: the upper arm raised ~10
    # degrees too far and the forearm lowered onto the hand
    assert max(err[k] for k in ("LeftForeArm", "RightForeArm")) <= 40.0
    assert max(err[k] for k in ("LeftHand", "RightHand")) <= 30.0
    assert max(err[k] for k in ("LeftLeg", "RightLeg")) <= 30.0
    for side in ("Left", "Right"):
        assert shape.turned_degrees[f"{side}ForeArm"] >= 15.0   # the T-pose straightens the elbow (30)


@pytest.mark.parametrize("name", ["tall_thin_female", "obese_female", "short_stocky_male", "old_thin_female"])
def test_t_pose_elbows_of_other_proportions_are_found(template, name):
    """Bodies of other proportions than the template's in their T-pose (the pose straightens
    the A-pose's bent elbow by 30 degrees): the elbows and wrists land near the true joints.
    Measured (session 15): elbows 32 / 15 / 16 / 9 mm, wrists 19 / 10 / 12 / 11 mm; before
    the arms' centrelines 107 / 80 / 51 / 75 and 4 / 15 / 36 / 23 mm (the search alone bends
    the template's elbow until its hand meets hers)."""
    topo, body, marks, limbs = template
    vertices, heads = posed(topo, name, "t_pose")
    shape = spp.estimate(body.rest, marks.template_heads, marks.parents, marks.weights, limbs, vertices)
    err = joint_errors(topo, marks, shape.character_heads, heads,
                       ("LeftForeArm", "RightForeArm", "LeftHand", "RightHand"))
    print(name, shape.text(), {k: round(v) for k, v in err.items()})
    assert max(err[k] for k in ("LeftForeArm", "RightForeArm")) <= 40.0
    assert max(err[k] for k in ("LeftHand", "RightHand")) <= 30.0


def test_a_character_in_the_templates_pose_is_still(template):
    """The decimated fat female in her own A-pose rest: no limb turns beyond STILL_DEGREES
    (then no pre-pose is applied)."""
    topo, body, marks, limbs = template
    ch = bd.load_remeshed("fat_female_decimate")
    shape = spp.estimate(body.rest, marks.template_heads, marks.parents, marks.weights, limbs, ch.vertices)
    print(shape.text())
    assert shape.still


def test_facing_is_read_from_the_legs(template):
    """The character turned 180 degrees about Z: the alignment turns the template with it
    (the feet point forward), and the joints turn with the character."""
    topo, body, marks, limbs = template
    vertices, heads = posed(topo, "average_male", "t_pose")
    turn = np.diag([-1.0, -1.0, 1.0])
    a = spp.estimate(body.rest, marks.template_heads, marks.parents, marks.weights, limbs, vertices)
    b = spp.estimate(body.rest, marks.template_heads, marks.parents, marks.weights, limbs, vertices @ turn.T)
    assert np.allclose(b.alignment[1], turn @ a.alignment[1], atol=1e-6)
    assert np.abs(b.character_heads - a.character_heads @ turn.T).max() < 1e-6
    assert all(np.allclose(b.angles[k], a.angles[k]) for k in a.angles)
