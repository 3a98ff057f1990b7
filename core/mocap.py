# SPDX-License-Identifier: GPL-3.0-or-later
"""Motion capture onto a rig: BVH forward kinematics and rotation retargeting (no bpy).

Units and axes: a clip is in its own length unit (BVH has none; CMU's conversion is not
metres) with Y up, as in the file; ``forward_kinematics`` turns it to Z up (x, y, z) ->
(x, -z, y), so a clip facing +Z faces -Y like Blender characters. A rig is in its
armature space, metres, Z up.

The retarget (``retarget``), per bone, in world space:
  D_j(t) = W_j(t) W_j(rest)^T      the clip joint's rotation away from the clip's rest
  A_j                              the smallest rotation taking the rig bone's rest segment
                                   onto the clip's rest segment (so an A-pose rig follows a
                                   T-pose clip: "match the rests")
  R_bone(t) = D_j(t) A_j           the rig bone's world rotation away from its rest
Rig bones with no clip joint keep their rest orientation relative to their parent. The
result is in ``body_data``'s pose convention (rotation vectors in rest world axes about
each bone's rest head, plus a root translation), so ``body_data.bone_transforms`` and
``skin_vertices`` pose a body with it. The clip's root travel is scaled by the ratio of
leg lengths (rig / clip, hip to knee to ankle), its height above the clip's floor (y = 0)
likewise; ``ground`` then levels the clip's floor, puts it on the ground and keeps the
stance foot from sliding.

The clip's rest is its first frame when that frame is a calibration pose (CMU's T-pose:
it differs from the second frame by far more than any later frame from the next, and is
then dropped from the motion), else the skeleton's zero-rotation pose. Frames are
resampled from the clip's rate to ``fps`` (rotations by normalised quaternion
interpolation, positions linearly).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from . import body_data
from .bone_maps import SAME_REST, BoneMap
from .errors import TransferError


class MotionError(TransferError):
    """A motion clip that cannot be used (not a BVH, no known joints, a rig without the bones)."""


# Y up (BVH) -> Z up (Blender): (x, y, z) -> (x, -z, y)
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass
class Clip:
    """A BVH clip as read from the file (clip units, Y up, radians)."""
    name: str
    joints: tuple                      # joint names, parents precede children
    parents: np.ndarray                # (b,) int, -1 = root
    offsets: np.ndarray                # (b, 3) rest offset from the parent (the root: its rest position)
    end_sites: np.ndarray              # (b, 3) end-site offset, NaN where the joint has none
    rot_orders: tuple                  # channel order per joint, e.g. 'ZYX': M = Rz Ry Rx
    has_location: np.ndarray           # (b,) bool: the joint has position channels
    locations: np.ndarray              # (f, b, 3) position channels (clip units)
    angles: np.ndarray                 # (f, b, 3) rotation channels about x, y, z (radians)
    frame_time: float                  # seconds per frame

    @property
    def frame_count(self) -> int:
        return self.angles.shape[0]

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time


@dataclass
class Rig:
    """A target skeleton: armature space, metres, Z up; parents precede children."""
    names: tuple
    parents: np.ndarray                # (b,) int, -1 = root
    heads: np.ndarray                  # (b, 3)
    tails: np.ndarray                  # (b, 3)


@dataclass
class Motion:
    """A clip retargeted onto a rig (``body_data`` pose convention, armature space)."""
    rotations: np.ndarray              # (f, b, 3) rotation vectors, rest world axes, radians
    root_translation: np.ndarray       # (f, 3) metres
    fps: float                         # frames per second of the result
    scale: float                       # metres per clip unit (ratio of leg lengths)
    rest: str                          # 'FIRST_FRAME' or 'SKELETON'
    clip_frames: np.ndarray            # (f,) fractional clip frame index of each result frame
    floor_gap: float = 0.0             # lowest joint of the clip over its frames, in clip leg lengths
    ground_shift: float = 0.0          # metres the clip was moved up by ``ground``
    info: dict = field(default_factory=dict)

    @property
    def frame_count(self) -> int:
        return self.rotations.shape[0]


# --- Rotations --------------------------------------------------------------------------

def _axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    i = "XYZ".index(axis)
    j, k = (i + 1) % 3, (i + 2) % 3
    R[..., i, i] = 1.0
    R[..., j, j], R[..., j, k] = c, -s
    R[..., k, j], R[..., k, k] = s, c
    return R


def euler_matrices(angles: np.ndarray, order: str) -> np.ndarray:
    """(..., 3) angles about x, y, z (radians) -> (..., 3, 3): the product of the axis
    rotations in channel ``order`` (BVH 'ZYX': Rz @ Ry @ Rx)."""
    angles = np.asarray(angles, dtype=np.float64)
    out = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for axis in order:
        out = out @ _axis_rotation(axis, angles[..., "XYZ".index(axis)])
    return out


def forward_kinematics(clip: Clip, angles=None, locations=None):
    """World rotations (f, b, 3, 3) and joint positions (f, b, 3) of the clip's frames
    (or of the given channels), Z up, clip units."""
    angles = clip.angles if angles is None else angles
    locations = clip.locations if locations is None else locations
    f, b = angles.shape[:2]
    C = Y_UP_TO_Z_UP
    W = np.empty((f, b, 3, 3))
    P = np.empty((f, b, 3))
    for j, p in enumerate(clip.parents):
        local = euler_matrices(angles[:, j], clip.rot_orders[j] or "XYZ")
        if p < 0:
            W[:, j] = local
            P[:, j] = locations[:, j] if clip.has_location[j] else clip.offsets[j]
        else:
            W[:, j] = W[:, p] @ local
            # Position channels of a non-root joint replace its offset (as Blender's importer).
            offset = locations[:, j] if clip.has_location[j] else np.broadcast_to(clip.offsets[j], (f, 3))
            P[:, j] = P[:, p] + np.einsum("fik,fk->fi", W[:, p], offset)
    return C @ W @ C.T, P @ C.T


def _quats(R: np.ndarray) -> np.ndarray:
    """(f, b, 3, 3) -> (f, b, 4) quaternions, sign-continuous along f."""
    f, b = R.shape[:2]
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(f, b, 4)
    for i in range(1, f):
        flip = np.sum(q[i] * q[i - 1], axis=-1) < 0
        q[i, flip] *= -1
    return q


def calibration_first_frame(clip: Clip, window: int = 240) -> bool:
    """True when the first frame is a calibration pose (CMU's T-pose): its largest joint
    rotation change to the second frame is > 5 degrees and > 4x the 99th percentile of the
    largest change between later consecutive frames."""
    f = min(clip.frame_count, window)
    if f < 4:
        return False
    W, _ = forward_kinematics(clip, clip.angles[:f], clip.locations[:f])
    q = _quats(W)
    dots = np.clip(np.abs(np.sum(q[1:] * q[:-1], axis=-1)), 0.0, 1.0)
    step = 2.0 * np.arccos(dots).max(axis=1)                 # (f-1,) radians
    later = np.percentile(step[1:], 99)
    return bool(step[0] > np.radians(5.0) and step[0] > 4.0 * later)


def _smallest_rotation(u: np.ndarray, c: np.ndarray) -> np.ndarray:
    u = u / np.linalg.norm(u)
    c = c / np.linalg.norm(c)
    axis = np.cross(u, c)
    s, cos = np.linalg.norm(axis), float(np.dot(u, c))
    if s < 1e-9:
        if cos > 0:
            return np.eye(3)
        perp = np.cross(u, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(u, [0.0, 1.0, 0.0])
        return Rotation.from_rotvec(perp / np.linalg.norm(perp) * np.pi).as_matrix()
    return Rotation.from_rotvec(axis / s * np.arctan2(s, cos)).as_matrix()


def _leg_length(points_of, names) -> float:
    lengths = []
    for side in ("Left", "Right"):
        p = [points_of(f"{side}{j}") for j in ("UpLeg", "Leg", "Foot")]
        if any(x is None for x in p):
            continue
        lengths.append(np.linalg.norm(p[1] - p[0]) + np.linalg.norm(p[2] - p[1]))
    if not lengths:
        raise MotionError(f"no leg to scale by: {', '.join(names)} need UpLeg, Leg and Foot joints")
    return float(np.mean(lengths))


# --- Retarget ---------------------------------------------------------------------------

def retarget(clip: Clip, rig: Rig, bone_map: BoneMap, fps: float, rest: str = "AUTO",
             leg_ik: bool = True) -> Motion:
    """The clip on the rig at ``fps`` frames per second (see the module docstring).

    ``rest``: 'AUTO' (first frame if it is a calibration pose), 'FIRST_FRAME' or 'SKELETON'.
    ``leg_ik``: place the ankles where the clip's are relative to its hips, scaled (thigh
    and shin turned by a two-bone IK; see ``_leg_ik``), instead of copying their angles.
    Raises MotionError when the rig lacks the bones of the root and the legs.
    """
    if bone_map.missing:
        raise MotionError(f"the rig has no bone for the clip's {', '.join(bone_map.missing)} "
                          f"(mapped {len(bone_map)} of {len(clip.joints)} joints)")
    if clip.frame_count < 1:
        raise MotionError(f"clip '{clip.name}' has no frames")
    if rest == "AUTO":
        rest = "FIRST_FRAME" if calibration_first_frame(clip) else "SKELETON"
    first = 1 if rest == "FIRST_FRAME" and clip.frame_count > 1 else 0
    W_all, P_all = forward_kinematics(clip)
    if rest == "FIRST_FRAME":
        W0, P0 = W_all[0], P_all[0]
    else:
        W0, P0 = forward_kinematics(clip, np.zeros((1,) + clip.angles.shape[1:]),
                                    np.zeros((1,) + clip.locations.shape[1:]))
        W0, P0 = W0[0], P0[0]
        P0 = P0 + (P_all[0, 0] - P0[0])                     # the rest where the clip starts

    # Resample: result frame i at time i / fps from the clip's first motion frame.
    n_clip = clip.frame_count - first
    duration = (n_clip - 1) * clip.frame_time
    count = int(np.floor(duration * fps + 1e-6)) + 1
    x = first + np.arange(count) / fps / clip.frame_time
    k0 = np.clip(np.floor(x).astype(int), first, clip.frame_count - 1)
    k1 = np.minimum(k0 + 1, clip.frame_count - 1)
    a = (x - k0)[:, None]
    q = _quats(W_all)
    qi = q[k0] * (1 - a[..., None]) + q[k1] * a[..., None]
    qi /= np.linalg.norm(qi, axis=-1, keepdims=True)
    W = Rotation.from_quat(qi.reshape(-1, 4)).as_matrix().reshape(count, -1, 3, 3)
    P = P_all[k0] * (1 - a[..., None]) + P_all[k1] * a[..., None]

    joint_index = {n: i for i, n in enumerate(clip.joints)}
    bone_index = {n: i for i, n in enumerate(rig.names)}
    canon = {c: j for j, c in bone_map.canonical.items()}   # canonical -> clip joint name

    def clip_point(c):
        return P0[joint_index[canon[c]]] if c in canon else None

    def rig_point(c):
        return rig.heads[bone_index[bone_map.pairs[canon[c]][0]]] if c in canon else None

    scale = _leg_length(rig_point, rig.names) / _leg_length(clip_point, clip.joints)

    # Rest alignment per clip joint (parents first): its longest mapped child segment.
    children = [[] for _ in clip.joints]
    for j, p in enumerate(clip.parents):
        if p >= 0:
            children[p].append(j)
    A = np.tile(np.eye(3), (len(clip.joints), 1, 1))
    for j, name in enumerate(clip.joints):
        p = clip.parents[j]
        A[j] = A[p] if p >= 0 else np.eye(3)
        if bone_map.canonical.get(name) in SAME_REST and p >= 0:
            A[j] = np.eye(3)                                 # upright on flat feet in both rests
            continue
        if name not in bone_map.pairs:
            continue
        head = rig.heads[bone_index[bone_map.pairs[name][0]]]
        best = None
        for c in children[j]:
            if clip.joints[c] not in bone_map.pairs:
                continue
            seg = P0[c] - P0[j]
            if best is None or np.linalg.norm(seg) > np.linalg.norm(best[0]):
                best = (seg, rig.heads[bone_index[bone_map.pairs[clip.joints[c]][0]]] - head)
        if best is not None and np.linalg.norm(best[0]) > 1e-6 and np.linalg.norm(best[1]) > 1e-6:
            A[j] = _smallest_rotation(best[1], best[0])
        elif p < 0:
            # The root: its segments are often zero (CMU's hip joints start at the hips);
            # align the heading with the left-to-right hip vector about Z instead.
            cl, cr, rl, rr = (clip_point("LeftUpLeg"), clip_point("RightUpLeg"),
                              rig_point("LeftUpLeg"), rig_point("RightUpLeg"))
            if all(v is not None for v in (cl, cr, rl, rr)):
                u, c = (rr - rl) * [1, 1, 0], (cr - cl) * [1, 1, 0]
                if np.linalg.norm(u) > 1e-6 and np.linalg.norm(c) > 1e-6:
                    A[j] = _smallest_rotation(u, c)

    D = W @ np.swapaxes(W0, -1, -2)[None]                    # (f, b, 3, 3)
    b = len(rig.names)
    R_world = np.empty((count, b, 3, 3))
    source = {}
    for name, bones in bone_map.pairs.items():
        for bone in bones:
            source.setdefault(bone_index[bone], joint_index[name])
    for m in source:
        R_world[:, m] = D[:, source[m]] @ A[source[m]]
    _inherit(R_world, rig.parents, source)

    # Root: the hips travel as the clip's, scaled; heights above the clip's floor scaled.
    hips_clip = joint_index[canon["Hips"]]
    hips_rig = bone_index[bone_map.pairs[canon["Hips"]][0]]
    rotations = _local_rotvecs(R_world, rig.parents)
    G = body_data.bone_transforms(rig.parents, rig.heads, rotations, np.zeros((count, 3)))
    posed = np.einsum("fij,j->fi", G[:, hips_rig, :, :3], rig.heads[hips_rig]) + G[:, hips_rig, :, 3]
    desired = np.empty((count, 3))
    desired[:, :2] = scale * (P[:, hips_clip, :2] - P[0, hips_clip, :2]) + rig.heads[hips_rig, :2]
    desired[:, 2] = scale * P[:, hips_clip, 2]
    translation = desired - posed
    if leg_ik:
        G = body_data.bone_transforms(rig.parents, rig.heads, rotations, translation)
        for side in ("Left", "Right"):
            joints = [canon[f"{side}{n}"] for n in ("UpLeg", "Leg", "Foot")]
            bones = [bone_index[bone_map.pairs[n][0]] for n in joints]
            clip_pos = [P[:, joint_index[n]] for n in joints]
            _leg_ik(R_world, G, rig, bones, clip_pos, P[:, hips_clip], W[:, hips_clip],
                    G[:, hips_rig], hips_rig, scale)
        _inherit(R_world, rig.parents, source)
        rotations = _local_rotvecs(R_world, rig.parents)
    clip_leg = _leg_length(clip_point, clip.joints)
    floor_gap = float(P_all[first:, :, 2].min() / clip_leg)
    return Motion(rotations=rotations, root_translation=translation, fps=float(fps),
                  scale=float(scale), rest=rest, clip_frames=x, floor_gap=floor_gap,
                  info={"mapped": len(bone_map), "clip_joints": len(clip.joints),
                        "unknown": list(bone_map.unknown)})


def _inherit(R_world, parents, driven):
    """Bones not in ``driven`` keep their rest orientation relative to their parent."""
    for m, p in enumerate(parents):
        if m not in driven:
            R_world[:, m] = R_world[:, p] if p >= 0 else np.eye(3)


def _local_rotvecs(R_world, parents):
    f, b = R_world.shape[:2]
    local = R_world.copy()
    child = parents >= 0
    local[:, child] = np.swapaxes(R_world[:, parents[child]], -1, -2) @ R_world[:, child]
    return Rotation.from_matrix(local.reshape(-1, 3, 3)).as_rotvec().reshape(f, b, 3)


def _align(R, have, want):
    """R (f, 3, 3) turned by the smallest rotations taking the vectors ``have`` onto ``want``."""
    u = have / np.linalg.norm(have, axis=1, keepdims=True)
    c = want / np.linalg.norm(want, axis=1, keepdims=True)
    axis = np.cross(u, c)
    s = np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.arctan2(s[:, 0], np.sum(u * c, axis=1))
    rotvec = np.where(s > 1e-12, axis / np.maximum(s, 1e-12), 0.0) * angle[:, None]
    return Rotation.from_rotvec(rotvec).as_matrix() @ R


def _leg_ik(R_world, G, rig, bones, clip_pos, clip_hips, clip_pelvis, rig_pelvis_G, hips_rig, scale):
    """Two-bone IK of one leg (in place on R_world): the ankle goes where the clip's ankle is
    relative to the clip's hips, scaled (in the pelvis frame), the knee bends towards the
    clip's knee; the foot keeps its world orientation. Copied hip and knee angles would
    put the feet where the clip's hip joints (CMU's: 24 cm apart on the average male's
    scale, its femoral heads 15.5 cm) place them: the thighs crossed by up to 6 cm."""
    hip_b, knee_b, ankle_b = bones
    heads = rig.heads
    L1 = np.linalg.norm(heads[knee_b] - heads[hip_b])
    L2 = np.linalg.norm(heads[ankle_b] - heads[knee_b])

    def world(j):
        return np.einsum("fij,j->fi", G[:, j, :, :3], heads[j]) + G[:, j, :, 3]

    H = world(hip_b)
    pelvis = world(hips_rig)
    R_rig = rig_pelvis_G[:, :, :3]
    # the clip's ankle and knee relative to its hips, in its pelvis frame, onto the rig's
    to_rig = R_rig @ np.swapaxes(clip_pelvis, -1, -2)
    # Height and stride relative to the hip joint (the rig's hip joints sit elsewhere under
    # its hips than the clip's); sideways relative to the hips (not to hip joints that are
    # 24 cm apart in the clip and 15.5 cm in the rig).
    T = H + scale * np.einsum("fij,fj->fi", to_rig, clip_pos[2] - clip_pos[0])
    side = pelvis + scale * np.einsum("fij,fj->fi", to_rig, clip_pos[2] - clip_hips)
    lateral = R_rig[:, :, 0]
    T = T + np.sum((side - T) * lateral, axis=1, keepdims=True) * lateral
    knee_clip = np.einsum("fij,fj->fi", to_rig, clip_pos[1] - clip_pos[0])
    leg_clip = np.einsum("fij,fj->fi", to_rig, clip_pos[2] - clip_pos[0])
    v = T - H
    d = np.clip(np.linalg.norm(v, axis=1), abs(L1 - L2) + 1e-6, (L1 + L2) * 0.9999)
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    pole = knee_clip - np.sum(knee_clip * u, axis=1, keepdims=True) * u
    # a straight clip leg: bend towards where the copied knee points
    copied = np.einsum("fij,j->fi", R_world[:, hip_b], heads[knee_b] - heads[hip_b])
    fallback = copied - np.sum(copied * u, axis=1, keepdims=True) * u
    weak = np.linalg.norm(pole, axis=1) < 1e-3 * np.linalg.norm(leg_clip, axis=1)
    pole[weak] = fallback[weak]
    # no knock-knee: the clip's knees point inwards from its wide hip joints; on narrower
    # hips that turned into thighs crossing. Only an outward sideways part is kept.
    out = lateral * np.sign(np.sum((heads[hip_b] - heads[hips_rig]) * [1.0, 0.0, 0.0]) or 1.0)
    inward = np.minimum(np.sum(pole * out, axis=1, keepdims=True), 0.0)
    pole = pole - inward * out
    pole = pole - np.sum(pole * u, axis=1, keepdims=True) * u
    pole /= np.maximum(np.linalg.norm(pole, axis=1, keepdims=True), 1e-12)
    a = (L1 ** 2 - L2 ** 2 + d ** 2) / (2 * d)
    h = np.sqrt(np.maximum(L1 ** 2 - a ** 2, 0.0))
    K = H + u * a[:, None] + pole * h[:, None]
    T = H + u * d[:, None]
    thigh = np.einsum("fij,j->fi", R_world[:, hip_b], heads[knee_b] - heads[hip_b])
    R_world[:, hip_b] = _align(R_world[:, hip_b], thigh, K - H)
    shin = np.einsum("fij,j->fi", R_world[:, knee_b], heads[ankle_b] - heads[knee_b])
    R_world[:, knee_b] = _align(R_world[:, knee_b], shin, T - K)


def _subtree(parents, root: int) -> np.ndarray:
    """(b,) bool: ``root`` and its descendants (parents precede children)."""
    inside = np.zeros(len(parents), dtype=bool)
    inside[root] = True
    for j, p in enumerate(parents):
        if p >= 0 and inside[p]:
            inside[j] = True
    return inside


def clear_arms(rig: Rig, motion: Motion, bone_map: BoneMap, points: np.ndarray, weights,
               normals: np.ndarray, margin: float = 0.005, reach: float = 0.08,
               max_angle: float = np.radians(30.0)) -> Motion:
    """Keep the forearms and hands out of the trunk and thighs (in place, and return it).

    Rotations copied onto other proportions swing the arms where the actor's were, but
    from other shoulders: CMU 12_01's shoulders are 1.9x its hip joints' width apart, the
    MPFB2 average male's 1.7x, and its trunk is longer (the wrists hang at the hips, not
    below them), so its hands went 42-46 mm into its thighs at every swing — a real actor's
    hand never does. Per frame, each upper arm is turned away from the body (about the
    shoulder, in the plane of the shoulder-to-forearm vector and the pelvis's outward
    axis) by the smallest angle (up to ``max_angle``) that leaves every forearm and hand
    point at least ``margin`` metres outside the trunk and thighs; the angles are then
    widened and smoothed over 0.2 s (never below a frame's own), so the arm does not pop.
    Forearm and hand keep their rotations relative to the upper arm.

    ``points`` (n, 3) rest vertices in armature space, ``weights`` (n, b) their skin weights
    (dense or scipy sparse, rows summing to 1), ``normals`` (n, 3) their rest vertex
    normals. The trunk and thighs are the points whose largest weight is on a bone under
    the hips but not under the shins or the chest (``Spine1``); the arm points, under the
    forearm. Inside is judged against the nearest trunk/thigh point and its normal (a
    signed distance; points farther than ``reach`` from every body point are outside).
    Rigs without those bones are left as they are."""
    from scipy.spatial import cKDTree

    canon = {bone_map.canonical[j]: bone_map.pairs[j][0] for j in bone_map.pairs if j in bone_map.canonical}
    need = ("Hips", "Spine1", "LeftLeg", "RightLeg", "LeftArm", "LeftForeArm", "RightArm", "RightForeArm")
    if any(n not in canon for n in need):
        motion.info["arm_clearance_deg"] = None
        return motion
    index = {n: i for i, n in enumerate(rig.names)}
    b = {n: index[canon[n]] for n in need}
    W = weights.toarray() if hasattr(weights, "toarray") else np.asarray(weights, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    dominant = W.argmax(axis=1)
    def under(n):
        return _subtree(rig.parents, b[n])

    body_bones = under("Hips") & ~under("LeftLeg") & ~under("RightLeg") & ~under("Spine1")
    body = np.flatnonzero(body_bones[dominant])
    G = body_data.bone_transforms(rig.parents, rig.heads, motion.rotations, motion.root_translation)
    f = len(G)
    G0 = G.copy()
    G0[..., 3] = 0.0
    B = body_data.skin_vertices(W[body], points[body], G)             # (f, k, 3)
    N = body_data.skin_vertices(W[body], normals[body], G0)
    N /= np.maximum(np.linalg.norm(N, axis=2, keepdims=True), 1e-12)
    trees = [cKDTree(B[t]) for t in range(f)]
    lows, highs = B.min(axis=1), B.max(axis=1)
    hips = b["Hips"]
    side_sign = {"Left": np.sign(rig.heads[b["LeftArm"], 0] - rig.heads[hips, 0]) or 1.0}
    side_sign["Right"] = -side_sign["Left"]
    R_world = G[..., :3]
    applied = {}
    for side in ("Left", "Right"):
        arm = b[f"{side}Arm"]
        sel = np.flatnonzero(under(f"{side}ForeArm")[dominant])
        if not len(sel) or not len(body):
            continue
        A = body_data.skin_vertices(W[sel], points[sel], G)            # (f, k, 3)
        S = np.einsum("fij,j->fi", G[:, arm, :, :3], rig.heads[arm]) + G[:, arm, :, 3]
        out = R_world[:, hips] @ np.array([side_sign[side], 0.0, 0.0])
        v = A.mean(axis=1) - S
        axis = np.cross(v, out)
        axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
        need_angle = np.zeros(f)
        for t in range(f):
            box = np.all((A[t] >= lows[t] - reach) & (A[t] <= highs[t] + reach), axis=1)
            d = np.full(len(A[t]), np.inf)
            i = np.zeros(len(A[t]), dtype=np.int64)
            if box.any():
                d[box], i[box] = trees[t].query(A[t][box], distance_upper_bound=reach)
            ok = np.flatnonzero(np.isfinite(d))
            if not len(ok):
                continue
            sd = np.sum((A[t][ok] - B[t][i[ok]]) * N[t][i[ok]], axis=1)
            if sd.min() >= margin:
                continue
            # the points that can decide it (the others are well outside), about the shoulder
            X0 = A[t][ok[sd < margin + 0.03]] - S[t]
            lever = max(float(np.linalg.norm(np.cross(axis[t], X0), axis=1).max()), 1e-3)

            def gap(angle):
                X = Rotation.from_rotvec(axis[t] * angle).apply(X0) + S[t]
                dd, ii = trees[t].query(X, distance_upper_bound=reach)
                good = np.isfinite(dd)
                if not good.any():
                    return np.inf
                return float(np.min(np.sum((X[good] - B[t][ii[good]]) * N[t][ii[good]], axis=1))) - margin

            # secant-like steps outwards (the gap grows with the angle), then bisection
            lo, g = 0.0, float(sd.min()) - margin
            hi = None
            angle = min(max_angle, 1.2 * -g / lever)
            for _ in range(8):
                g = gap(angle)
                if g >= 0:
                    hi = angle
                    break
                lo = angle
                if angle >= max_angle:
                    break
                angle = min(max_angle, angle + max(1.5 * -g / lever, np.radians(1.0)))
            if hi is None:
                need_angle[t] = max_angle
                continue
            for _ in range(3):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if gap(mid) < 0 else (lo, mid)
            need_angle[t] = hi
        if not need_angle.any():
            applied[side] = 0.0
            continue
        w = max(1, int(round(0.2 * motion.fps)))
        padded = np.pad(need_angle, w, mode="edge")
        widened = np.lib.stride_tricks.sliding_window_view(padded, 2 * w + 1).max(axis=1)
        k = np.exp(-0.5 * (np.arange(-w, w + 1) / (w / 2.0)) ** 2)
        angle = np.convolve(np.pad(widened, w, mode="edge"), k / k.sum(), mode="valid")
        angle = np.maximum(angle, need_angle)
        turn = Rotation.from_rotvec(axis * angle[:, None]).as_matrix()
        parent = rig.parents[arm]
        new_world = turn @ R_world[:, arm]
        local = new_world if parent < 0 else np.swapaxes(R_world[:, parent], -1, -2) @ new_world
        motion.rotations[:, arm] = Rotation.from_matrix(local).as_rotvec()
        applied[side] = float(np.degrees(angle.max()))
    motion.info["arm_clearance_deg"] = applied
    return motion


def pose_points(rig: Rig, motion: Motion, points: np.ndarray, weights) -> np.ndarray:
    """Points (k, 3, armature space) skinned by ``weights`` (k, b; rows sum to 1) on every
    frame of the motion: (f, k, 3) metres."""
    G = body_data.bone_transforms(rig.parents, rig.heads, motion.rotations, motion.root_translation)
    P = np.asarray(points, dtype=np.float64)
    # in blocks of frames: the blended matrices are 12 values per point and frame, 126 MB for
    # the 1,312 sole points of 1,000 frames (``ground`` skins them three times), 4x the result
    block = max(1, int(_SKIN_BLOCK_VALUES // max(12 * len(P), 1)))
    if len(G) <= block:
        return body_data.skin_vertices(weights, P, G)
    out = np.empty((len(G), len(P), 3))
    for a in range(0, len(G), block):
        out[a:a + block] = body_data.skin_vertices(weights, P, G[a:a + block])
    return out


#: ``pose_points`` skins at most this many blended-matrix values at once (16 MB of float64)
_SKIN_BLOCK_VALUES = 2 * 2**20


def _floor_plane(low: np.ndarray, xy: np.ndarray, min_travel: float = 0.3) -> np.ndarray:
    """Height (f,) of a plane fitted under the per-frame lowest points ``low`` (f,) at the
    horizontal positions ``xy`` (f, 2): least squares on the lower half of the residuals,
    repeated (the lower envelope: planted feet, not swing or flight). Directions travelled
    less than ``min_travel`` metres get no slope."""
    cols = [np.ones_like(low)] + [xy[:, k] - xy[:, k].mean() for k in range(2)
                                  if np.ptp(xy[:, k]) >= min_travel]
    A = np.stack(cols, axis=1)
    mask = np.ones(len(low), dtype=bool)
    for _ in range(4):
        coef = np.linalg.lstsq(A[mask], low[mask], rcond=None)[0]
        residual = low - A @ coef
        mask = residual <= np.median(residual)
    return A[:, 1:] @ coef[1:]


def _feet(points: np.ndarray) -> list:
    """The sole points split into the two feet: by the sign of x about their median in the
    rest (left and right feet of a standing rest, whichever way the rig faces)."""
    x = points[:, 0] - np.median(points[:, 0])
    return [np.flatnonzero(x >= 0), np.flatnonzero(x < 0)]


def ground(rig: Rig, motion: Motion, points: np.ndarray, weights,
           matrix_world=None, height: float = 0.0, level: bool = True,
           band: float = 0.03, lock_feet: bool = True) -> Motion:
    """Put the motion on the ground (in place, and return it). ``points`` are the soles
    (armature space, at rest; ``weights`` (k, b) their skin weights).

    1. ``level``: remove the tilt of the clip's floor (mocap floors are rarely level with the
       capture axes: CMU 12_01's toes sink 0.45 units over its 4.5 m): a plane fitted under
       the per-frame lowest sole points, as a function of where the feet are, is subtracted.
    2. The lowest sole point of the lowest frame goes to z = ``height``.
    3. Frames whose lowest sole point is within ``band`` metres of the ground are moved
       down (or up) to touch it (faded out between ``band`` and 2 ``band``): a stance foot
       stands on the floor, flight phases keep their height. (Rotations copied onto other
       proportions leave one foot 2-3 cm up in stance: CMU 12_01's left ankle stands
       6-10 mm higher than its right.)
    4. ``lock_feet``: the root's horizontal travel is corrected so the stance foot (the one
       whose lowest patch moves least, while within 2 ``band`` of the ground; not the lower
       one: a swing toe passes lower than a stance foot left 2 cm up) does not slide: its contact patch (within 1 cm of
       its lowest point) moves by the negated slide, accumulated (the rule of
       ``body_data.ground_root_translation``; copied rotations on other leg proportions
       otherwise skate the planted foot). In the air the clip's own travel goes on.
    ``matrix_world``: the armature object's 4x4 world matrix (default identity)."""
    M = np.eye(4) if matrix_world is None else np.asarray(matrix_world, dtype=np.float64)
    Minv = np.linalg.inv(M[:3, :3])

    def posed_world():
        p = pose_points(rig, motion, points, weights)
        if np.array_equal(M, np.eye(4)):
            return p
        p = p @ M[:3, :3].T
        p += M[:3, 3]
        return p

    def move(world_delta):
        motion.root_translation = motion.root_translation + world_delta @ Minv.T

    world = posed_world()
    low = world[..., 2].min(axis=1)
    shift = np.zeros(len(low))
    if level and len(low) >= 8:
        shift = -_floor_plane(low, world[..., :2].mean(axis=1))
    shift += height - float((low + shift).min())
    low = low + shift
    over = low - height
    fade = np.clip(2.0 - over / band, 0.0, 1.0) if band > 0 else np.zeros_like(over)
    snap = -over * fade
    move(np.stack([np.zeros_like(shift), np.zeros_like(shift), shift + snap], axis=1))
    motion.ground_shift = float(shift.mean())
    motion.info["floor_tilt_mm"] = float(np.ptp(shift) * 1000.0)
    motion.info["snap_max_mm"] = float(np.abs(snap).max() * 1000.0)
    if lock_feet and len(low) > 1:
        world = None   # free the last (f, k, 3) before posing again
        world = posed_world()
        feet = _feet(points)
        correction = np.zeros((len(low), 3))
        for i in range(1, len(low)):
            slides, patches = [], []
            for f in feet:
                z = world[i, f, 2]
                patch = f[z < z.min() + 0.01]
                patches.append(patch)
                slides.append((world[i, patch, :2] - world[i - 1, patch, :2]).mean(axis=0))
            k = int(np.argmin([np.linalg.norm(v) for v in slides]))
            if world[i, patches[k], 2].min() - height <= 2.0 * band:
                correction[i, :2] = correction[i - 1, :2] - slides[k]
            else:
                correction[i, :2] = correction[i - 1, :2]
        move(correction)
        motion.info["foot_lock_travel_change_mm"] = float(np.linalg.norm(correction[-1, :2]) * 1000.0)
    world = None
    world = posed_world()
    motion.info["lowest_per_frame"] = world[..., 2].min(axis=1)
    return motion
