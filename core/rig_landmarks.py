# SPDX-License-Identifier: GPL-3.0-or-later
"""Landmarks for the template fit's pre-pose from two armatures (no bpy; docs/topology.md).

The Source's rig and the character's rig are mapped joint by joint through the bone-name
presets (``core.bone_maps``: MPFB2/MakeHuman default, cmu_mb, CMU, Mixamo): each canonical
joint both rigs have becomes one landmark bone, its head the mean of the heads of the
preset's bones the rig has (MakeHuman's five toe bones -> one ball of the foot), in world
space, metres. When both rigs fit the same preset, every other bone of the same name (without
namespace and case) is a landmark bone too. The landmark bones' parents are their nearest landmark ancestors in the
Source's rig, and the template's skin weights over them are the Source's vertex groups,
each bone's weight added to its nearest landmark ancestor (itself when it is one): the
``prepose=(weights, parents)`` of ``template_fit.fit_template``.

Skipped (``None`` and the reason) when a rig fits no preset, or fewer than
``MIN_LANDMARKS`` joints or not all of ``NEEDED`` (the root and the limbs, what turns
between a T-pose and an A-pose) are matched.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import bone_maps

#: Joints both rigs must have for a pre-pose (the root, arms and legs).
NEEDED = ("Hips", "LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg",
          "LeftArm", "LeftForeArm", "RightArm", "RightForeArm")
#: Fewest matched joints for a pre-pose.
MIN_LANDMARKS = 12


@dataclass
class RigLandmarks:
    """b landmark bones, parents first. Heads (b, 3) world metres; weights (n, b) over the
    template's n vertices, rows summing to 1."""
    canonical: tuple          # the canonical joint, or the bone's name for an equal-named bone
    source_bones: tuple        # the first Source bone of each joint
    character_bones: tuple     # the first character bone of each joint
    parents: np.ndarray        # (b,) int, -1 = root
    template_heads: np.ndarray
    character_heads: np.ndarray
    weights: np.ndarray
    source_preset: str
    character_preset: str
    total: int                 # joints of the Source's rig known to its preset (no extras)
    #: the character's heads are to be estimated from its shape (``core.shape_prepose``): the
    #: Source's rig mapped onto itself, for a character without a usable armature; ``note``
    #: says why it has none
    from_shape: bool = False
    note: str = ""

    def __len__(self):
        return len(self.canonical)


def _present(preset, names):
    """canonical joint -> the names of the preset's bones the rig has (rig spelling)."""
    have = {}
    for n in names:
        have.setdefault(bone_maps.normalise(n), n)
    out = {}
    for joint, group in bone_maps.PRESETS[preset].items():
        found = [have[bone_maps.normalise(g)] for g in group if bone_maps.normalise(g) in have]
        if found:
            out[joint] = found
    return out


def rig_landmarks(source_names, source_parents, source_heads, character_names, character_heads,
                  group_names, group_weights, template_rest):
    """(RigLandmarks, "") or (None, reason) for the Source's rig (names, (b,) parent
    indices, -1 = root, (b, 3) rest heads in world metres), the character's rig (names,
    heads) and the Source mesh's vertex groups (names, (n, g) weights; groups that are no
    bone are ignored; a vertex without bone weight goes to the landmark bone whose head is
    nearest its rest position in ``template_rest`` (n, 3))."""
    source_names, character_names = list(source_names), list(character_names)
    sp, _ = bone_maps.detect_preset(source_names)
    cp, _ = bone_maps.detect_preset(character_names)
    if sp is None:
        return None, "the Source's armature has no known bone names"
    if cp is None:
        return None, "its bone names match no known rig"
    src, chr_ = _present(sp, source_names), _present(cp, character_names)
    joints = [j for j in bone_maps.CANONICAL if j in src and j in chr_]
    missing = [j for j in NEEDED if j not in joints]
    if len(joints) < MIN_LANDMARKS or missing:
        why = f"no {', '.join(missing[:3])}" if missing else f"fewer than {MIN_LANDMARKS}"
        return None, f"{len(joints)} of {len(src)} bones matched ({why})"
    known = len(src)
    if sp == cp:
        # the same rig convention: every other bone of the same name is a landmark too (an
        # MPFB character onto the MPFB Source gets its spine, neck and fingers)
        used_s = {bone_maps.normalise(n) for j in joints for n in src[j]}
        used_c = {bone_maps.normalise(n) for j in joints for n in chr_[j]}
        have = {}
        for n in character_names:
            have.setdefault(bone_maps.normalise(n), n)
        for n in source_names:
            key = bone_maps.normalise(n)
            if key in have and key not in used_s and key not in used_c:
                joints.append(n)
                src[n], chr_[n] = [n], [have[key]]
                used_s.add(key)
    s_index = {n: i for i, n in enumerate(source_names)}
    c_index = {n: i for i, n in enumerate(character_names)}
    s_parents = np.asarray(source_parents, dtype=np.int64)
    s_heads = np.asarray(source_heads, dtype=np.float64)
    c_heads = np.asarray(character_heads, dtype=np.float64)

    def depth(i):
        d = 0
        while s_parents[i] >= 0:
            i, d = s_parents[i], d + 1
        return d

    # parents first: by depth of the joint's first Source bone
    joints.sort(key=lambda j: depth(s_index[src[j][0]]))
    owner = {}                                                  # Source bone index -> landmark
    for k, j in enumerate(joints):
        for n in src[j]:
            owner.setdefault(s_index[n], k)

    def landmark_of(i):
        """Nearest landmark at or above Source bone i (None above every landmark)."""
        while i >= 0:
            if i in owner:
                return owner[i]
            i = s_parents[i]
        return None

    parents = np.full(len(joints), -1, dtype=np.int64)
    for k, j in enumerate(joints):
        first = s_index[src[j][0]]
        p = landmark_of(s_parents[first]) if s_parents[first] >= 0 else None
        parents[k] = -1 if p is None or p == k else p
    t_heads = np.array([s_heads[[s_index[n] for n in src[j]]].mean(0) for j in joints])
    ch_heads = np.array([c_heads[[c_index[n] for n in chr_[j]]].mean(0) for j in joints])
    G = np.asarray(group_weights, dtype=np.float64)
    T = np.asarray(template_rest, dtype=np.float64)
    W = np.zeros((len(T), len(joints)))
    for g, name in enumerate(group_names):
        i = s_index.get(name)
        if i is None:
            continue
        k = landmark_of(i)
        W[:, 0 if k is None else k] += G[:, g]
    total = W.sum(1)
    empty = total <= 1e-9
    if empty.any():
        nearest = np.argmin(((T[empty, None, :] - t_heads[None]) ** 2).sum(-1), axis=1)
        W[np.flatnonzero(empty), nearest] = 1.0
        total[empty] = 1.0
    W /= total[:, None]
    return RigLandmarks(canonical=tuple(joints), source_bones=tuple(src[j][0] for j in joints),
                        character_bones=tuple(chr_[j][0] for j in joints), parents=parents,
                        template_heads=t_heads, character_heads=ch_heads, weights=W,
                        source_preset=sp, character_preset=cp, total=known), ""
