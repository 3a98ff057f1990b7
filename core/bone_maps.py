# SPDX-License-Identifier: GPL-3.0-or-later
"""Bone-name presets that map a motion clip's skeleton onto a rig (no bpy).

Every preset names the joints of one skeleton convention in terms of the CANONICAL
joints: the 31 joints of the CMU "cgspeed" BVH conversion (2010 release). A preset maps
a canonical joint to one bone name or to several (a rig that splits one joint, such as
MakeHuman's five toes, gets the same rotation on each). Names are compared without a
namespace prefix ('mixamorig:LeftArm' -> 'LeftArm') and without case.

Mapping a clip onto a rig: detect the clip's preset and the rig's preset (the one whose
names each skeleton has most of), then clip joint -> canonical -> rig bone(s). Joints of
the clip with no rig bone are listed, never guessed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

CANONICAL = (
    "Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RHipJoint", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
    "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandIndex1", "LThumb",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightFingerBase", "RightHandIndex1",
    "RThumb",
)

# Joints a retarget needs: the root and both legs (grounding and root scaling use them).
REQUIRED = ("Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot")

# Joints whose rest needs no matching: both skeletons stand upright on flat feet in their
# rest, but where mocap bones point there is a convention of the capture (CMU's ankle-to-toe
# bone is horizontal in its T-pose, its neck vertical; aligned onto them, MakeHuman's feet
# pointed up; CMU's hip-joint bones turned MakeHuman's pelvis bones by 44 degrees and its
# clavicles by 20, and the neck lost 21-24 % of its volume). Only the limbs are aligned
# (the arms: T-pose against A-pose; the legs are placed by IK).
SAME_REST = ("Hips", "LHipJoint", "RHipJoint", "LowerBack", "Spine", "Spine1", "Neck", "Neck1",
             "Head", "LeftShoulder", "RightShoulder",
             "LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase")

_CMU = {name: (name,) for name in CANONICAL}


def _replace(table, **changes):
    out = dict(table)
    for key, value in changes.items():
        if value is None:
            out.pop(key, None)
        else:
            out[key] = value if isinstance(value, tuple) else (value,)
    return out


def _sides(pattern_table, words=False):
    """Expand '{S}'/'{s}' in canonical names ('Left'/'L', 'Right'/'R') and '{side}' in bone
    names ('L'/'R', or 'Left'/'Right' with ``words``) for both sides."""
    out = {}
    for canonical, names in pattern_table.items():
        if "{S}" not in canonical and "{s}" not in canonical:
            out[canonical] = names
            continue
        for side_long, side_short, suffix in (("Left", "L", "L"), ("Right", "R", "R")):
            key = canonical.replace("{S}", side_long).replace("{s}", side_short)
            out[key] = tuple(n.format(side=side_long if words else suffix) for n in names)
    return out


PRESETS = {
    # CMU cgspeed BVH conversion, 2010 release (the canonical names).
    "CMU": _CMU,
    # The 2008 release of the same conversion: one finger bone per hand named LFingers/RFingers.
    "CMU_2008": _replace(_CMU, LeftHandIndex1="LFingers", RightHandIndex1="RFingers"),
    # MPFB2's "cmu_mb" rig (MakeHuman; the same names, fingers renamed).
    "MPFB_CMU_MB": _replace(_CMU, LeftHandIndex1="LeftHandFinger1", RightHandIndex1="RightHandFinger1"),
    # MPFB2's / MakeHuman's default rig (163 bones): spine05 is the lowest spine bone. The
    # add-on's demo renames the bones named like a part ('foot_bone.L', 'head_bone').
    "MPFB_DEFAULT": {
        "Hips": ("root",),
        "LowerBack": ("spine05",), "Spine": ("spine04", ), "Spine1": ("spine03",),
        "Neck": ("neck01",), "Neck1": ("neck02",), "Head": ("head", "head_bone"),
        **_sides({
            "{s}HipJoint": ("pelvis.{side}",),
            "{S}UpLeg": ("upperleg01.{side}",), "{S}Leg": ("lowerleg01.{side}",),
            "{S}Foot": ("foot.{side}", "foot_bone.{side}"),
            "{S}ToeBase": tuple(f"toe{i}-1.{{side}}" for i in range(1, 6)),
            "{S}Shoulder": ("clavicle.{side}",), "{S}Arm": ("upperarm01.{side}",),
            "{S}ForeArm": ("lowerarm01.{side}",), "{S}Hand": ("wrist.{side}",),
            "{s}Thumb": ("finger1-1.{side}",),
        }),
    },
    # Mixamo ("mixamorig:" prefix stripped): three spine bones, no hip joints.
    "MIXAMO": {
        "Hips": ("Hips",), "LowerBack": ("Spine",), "Spine": ("Spine1",), "Spine1": ("Spine2",),
        "Neck": ("Neck",), "Head": ("Head",),
        **_sides({
            "{S}UpLeg": ("{side}UpLeg",), "{S}Leg": ("{side}Leg",), "{S}Foot": ("{side}Foot",),
            "{S}ToeBase": ("{side}ToeBase",), "{S}Shoulder": ("{side}Shoulder",),
            "{S}Arm": ("{side}Arm",), "{S}ForeArm": ("{side}ForeArm",), "{S}Hand": ("{side}Hand",),
            "{S}HandIndex1": ("{side}HandIndex1",), "{s}Thumb": ("{side}HandThumb1",),
        }, words=True),
    },
    # Rigify's deform bones (the DEF- layer of a generated human metarig, what the mesh is
    # skinned to): DEF-spine is the lowest spine bone (its head at the hips), .004-.006 neck
    # and head; limbs are split into twist segments (DEF-upper_arm.L, DEF-upper_arm.L.001):
    # only the first segment of each is the joint (its head is the joint; a segment chain
    # given one rotation each would turn the limb twice).
    "RIGIFY": {
        "Hips": ("DEF-spine",),
        "LowerBack": ("DEF-spine.001",), "Spine": ("DEF-spine.002",), "Spine1": ("DEF-spine.003",),
        "Neck": ("DEF-spine.004",), "Neck1": ("DEF-spine.005",), "Head": ("DEF-spine.006",),
        **_sides({
            "{s}HipJoint": ("DEF-pelvis.{side}",),
            "{S}UpLeg": ("DEF-thigh.{side}",), "{S}Leg": ("DEF-shin.{side}",), "{S}Foot": ("DEF-foot.{side}",),
            "{S}ToeBase": ("DEF-toe.{side}",), "{S}Shoulder": ("DEF-shoulder.{side}",),
            "{S}Arm": ("DEF-upper_arm.{side}",), "{S}ForeArm": ("DEF-forearm.{side}",),
            "{S}Hand": ("DEF-hand.{side}",), "{S}HandIndex1": ("DEF-f_index.01.{side}",),
            "{s}Thumb": ("DEF-thumb.01.{side}",),
        }),
    },
}
PRESET_LABELS = {
    "CMU": "CMU (cgspeed 2010)", "CMU_2008": "CMU (cgspeed 2008)", "MPFB_CMU_MB": "MPFB2 cmu_mb",
    "MPFB_DEFAULT": "MPFB2/MakeHuman default", "MIXAMO": "Mixamo", "RIGIFY": "Rigify (DEF- bones)",
}


def normalise(name: str) -> str:
    """Compare names without a namespace prefix and without case: 'mixamorig:LeftArm' -> 'leftarm'."""
    return name.rsplit(":", 1)[-1].strip().lower()


def _lookup(names):
    out = {}
    for name in names:
        out.setdefault(normalise(name), name)
    return out


def preset_matches(preset: str, names) -> int:
    """How many of the preset's bone names the skeleton has."""
    have = _lookup(names)
    return sum(any(normalise(n) in have for n in group) for group in PRESETS[preset].values())


def detect_preset(names) -> tuple[str | None, int]:
    """(preset, matched joints) of the preset the names fit best; (None, 0) when none has 3."""
    best, count = None, 0
    for preset in PRESETS:
        c = preset_matches(preset, names)
        if c > count:
            best, count = preset, c
    return (best, count) if count >= 3 else (None, 0)


@dataclass
class BoneMap:
    """Clip joint -> rig bones, through the canonical joints."""
    clip_preset: str | None
    rig_preset: str | None
    pairs: dict = field(default_factory=dict)        # clip joint name -> tuple of rig bone names
    canonical: dict = field(default_factory=dict)    # clip joint name -> canonical joint
    unknown: list = field(default_factory=list)      # clip joints with no rig bone (not used)
    missing: list = field(default_factory=list)      # REQUIRED canonical joints without a pair

    def __len__(self):
        return len(self.pairs)


def map_bones(clip_names, rig_names, clip_preset=None, rig_preset=None) -> BoneMap:
    """Map the clip's joints onto the rig's bones (see the module docstring).

    ``clip_preset``/``rig_preset``: a key of PRESETS, or None to detect it. When neither
    skeleton fits a preset, equal names (compared as ``normalise``) are paired.
    """
    clip_names, rig_names = list(clip_names), list(rig_names)
    if clip_preset is None:
        clip_preset, _ = detect_preset(clip_names)
    if rig_preset is None:
        rig_preset, _ = detect_preset(rig_names)
    rig = _lookup(rig_names)
    out = BoneMap(clip_preset, rig_preset)
    if clip_preset is None or rig_preset is None:
        for name in clip_names:
            if normalise(name) in rig:
                out.pairs[name] = (rig[normalise(name)],)
                out.canonical[name] = name
            else:
                out.unknown.append(name)
        return out
    clip_table = PRESETS[clip_preset]
    rig_table = PRESETS[rig_preset]
    to_canonical = {}
    for canonical, names in clip_table.items():
        for n in names:
            to_canonical.setdefault(normalise(n), canonical)
    for name in clip_names:
        canonical = to_canonical.get(normalise(name))
        bones = tuple(rig[normalise(n)] for n in rig_table.get(canonical, ()) if normalise(n) in rig)
        if canonical is not None and bones:
            out.pairs[name] = bones
            out.canonical[name] = canonical
        else:
            out.unknown.append(name)
    have = set(out.canonical.values())
    out.missing = [c for c in REQUIRED if c not in have]
    return out
