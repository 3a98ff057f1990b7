# SPDX-License-Identifier: GPL-3.0-or-later
"""Load the shipped/test bodies, poses and ground truth (MakeHuman hm08 topology, CC0).

Files (written by ``tools/make_fixtures.py``, found in any of ``DATA_DIRS``):
  ``topology.npz``            quads, 17-part labels, bones, top-8 skin weights
  ``body_<name>.npz``         rest vertices and bone heads/tails (metres, Z up, feet on z = 0)
  ``pose_<body>_<pose>.npz``  pose PARAMETERS: per-frame bone rotations and root translation
  ``rig_<name>.npz``          another MPFB2 rig (``cmu_mb``: the CMU BVH joint names): bones,
                              skin weights, heads/tails per body (``load_rig``)

Pose convention: ``rotations[f, j]`` is a rotation vector (axis * angle, radians) expressed
in the REST world axes, applied about bone j's rest head h_j; world transforms compose
down the hierarchy, G_j = G_parent(j) . [R_j | h_j - R_j h_j], and the root's transform is
preceded by the translation ``root_translation[f]`` (metres). Vertices are posed by linear
blend skinning v' = sum_j w_ij G_j v. Because rotations are in world axes, the same
parameters mean the same joint angles on every body (what a skeletal retargeter copies).

Root translation rule (``ground_root_translation``), used for every stored pose and for
ground truth/skeletal copy: per frame, z lifts the lowest sole vertex of either foot to
z = 0; x, y are integrated so that the stance foot (the lower one in that frame) does not
slide between consecutive frames (zero on the first frame and for static poses).
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

try:  # the project's typed errors; the module also loads stand-alone (tools/)
    from .errors import TransferError as _Base
except ImportError:  # pragma: no cover
    _Base = ValueError


class BodyDataError(_Base):
    """Missing or inconsistent fixture data."""


_PKG = pathlib.Path(__file__).resolve().parent.parent
DATA_DIRS: tuple[pathlib.Path, ...] = tuple(
    d for d in (_PKG / "data", _PKG / "tests" / "data") if d.is_dir())

PART_NAMES = ("hips", "belly", "chest", "neck", "head",
              "upperarm.L", "forearm.L", "hand.L", "thigh.L", "shin.L", "foot.L",
              "upperarm.R", "forearm.R", "hand.R", "thigh.R", "shin.R", "foot.R")
BODY_NAMES = ("thin_tall_male", "average_male", "average_female", "fat_male",
              "fat_female", "child", "muscular_male")
POSE_NAMES = ("a_pose", "arms_down", "hand_on_belly", "hand_on_shoulder",
              "arms_crossed", "sitting", "walk", "run")


@dataclass
class Topology:
    polygons: np.ndarray                 # (m, 4) int32 quads
    part_names: tuple
    parts: dict                          # part name -> vertex indices (int)
    root: str
    bone_names: tuple
    bone_parents: np.ndarray             # (b,) int, -1 = root; parents precede children
    weights: sp.csr_matrix               # (n, b), rows sum to 1, at most 8 non-zeros
    bone_parts: tuple = ()               # part each bone drives (for IK/retargeting)

    @property
    def vertex_count(self) -> int:
        return self.weights.shape[0]

    def labels(self) -> np.ndarray:
        """(n,) index into part_names for every vertex."""
        out = np.full(self.vertex_count, -1, dtype=np.int32)
        for i, name in enumerate(self.part_names):
            out[self.parts[name]] = i
        return out


@dataclass
class Body:
    name: str
    rest: np.ndarray                     # (n, 3) float64, metres, Z up, feet on z = 0
    bone_heads: np.ndarray               # (b, 3) metres
    bone_tails: np.ndarray               # (b, 3) metres
    height: float                        # metres
    params: dict = field(default_factory=dict)  # MakeHuman macro factors used


@dataclass
class Pose:
    name: str
    body: str
    rotations: np.ndarray                # (f, b, 3) rotation vectors, rest world axes, radians
    root_translation: np.ndarray         # (f, 3) metres
    contact: bool                        # a contact pose (solved per body)
    info: dict = field(default_factory=dict)  # generator's measurements (mm), for the record

    @property
    def frame_count(self) -> int:
        return self.rotations.shape[0]


def _find(fname: str) -> pathlib.Path:
    for d in DATA_DIRS:
        p = d / fname
        if p.exists():
            return p
    raise BodyDataError(f"fixture file {fname!r} not found in {len(DATA_DIRS)} data folder(s): "
                        f"{[str(d) for d in DATA_DIRS]}; run tools/make_fixtures.py")


def _str(a) -> str:
    return str(np.asarray(a).item())


_TOPOLOGY_CACHE: dict = {}


def load_topology() -> Topology:
    path = _find("topology.npz")
    key = (str(path), path.stat().st_mtime)
    if key in _TOPOLOGY_CACHE:
        return _TOPOLOGY_CACHE[key]
    z = np.load(path)
    names = tuple(str(s) for s in z["part_names"])
    labels = z["part_labels"].astype(np.int64)
    parts = {nm: np.flatnonzero(labels == i) for i, nm in enumerate(names)}
    n = labels.size
    idx = z["weight_bones"].astype(np.int64)
    val = z["weight_values"].astype(np.float64)
    keep = val > 0
    rows = np.repeat(np.arange(n), idx.shape[1])[keep.ravel()]
    W = sp.csr_matrix((val[keep], (rows, idx[keep])), shape=(n, len(z["bone_names"])))
    W = sp.diags(1.0 / np.asarray(W.sum(axis=1)).ravel()) @ W  # exact renormalisation in float64
    topo = Topology(polygons=z["polygons"].astype(np.int32), part_names=names, parts=parts,
                    root=_str(z["root"]), bone_names=tuple(str(s) for s in z["bone_names"]),
                    bone_parents=z["bone_parents"].astype(np.int64), weights=W.tocsr(),
                    bone_parts=tuple(str(s) for s in z["bone_parts"]))
    _TOPOLOGY_CACHE.clear()
    _TOPOLOGY_CACHE[key] = topo
    return topo


def list_bodies() -> list[str]:
    found = {p.stem[len("body_"):] for d in DATA_DIRS for p in d.glob("body_*.npz")}
    return [b for b in BODY_NAMES if b in found] + sorted(found - set(BODY_NAMES))


def load_body(name: str) -> Body:
    z = np.load(_find(f"body_{name}.npz"))
    params = {k[len("param_"):]: float(z[k]) for k in z.files if k.startswith("param_")}
    return Body(name=name, rest=z["rest"].astype(np.float64),
                bone_heads=z["bone_heads"].astype(np.float64),
                bone_tails=z["bone_tails"].astype(np.float64),
                height=float(z["height"]), params=params)


def list_poses(body_name: str) -> list[str]:
    pre = f"pose_{body_name}_"
    found = {p.stem[len(pre):] for d in DATA_DIRS for p in d.glob(pre + "*.npz")}
    return [p for p in POSE_NAMES if p in found] + sorted(found - set(POSE_NAMES))


def load_pose(body_name: str, pose_name: str) -> Pose:
    z = np.load(_find(f"pose_{body_name}_{pose_name}.npz"))
    info = {k[len("info_"):]: float(z[k]) for k in z.files if k.startswith("info_")}
    return Pose(name=pose_name, body=body_name, rotations=z["rotations"].astype(np.float64),
                root_translation=z["root_translation"].astype(np.float64),
                contact=bool(z["contact"]), info=info)


@dataclass
class RigData:
    """A second rig of the shared topology (e.g. MPFB2's ``cmu_mb``), metres, Z up."""
    name: str
    bone_names: tuple
    bone_parents: np.ndarray             # (b,) int, -1 = root; parents precede children
    weights: sp.csr_matrix               # (n, b), rows sum to 1
    heads: dict                          # body name -> (b, 3)
    tails: dict                          # body name -> (b, 3)


def load_rig(name: str = "cmu_mb") -> RigData:
    z = np.load(_find(f"rig_{name}.npz"))
    idx = z["weight_bones"].astype(np.int64)
    val = z["weight_values"].astype(np.float64)
    n, b = idx.shape[0], len(z["bone_names"])
    keep = val > 0
    rows = np.repeat(np.arange(n), idx.shape[1])[keep.ravel()]
    W = sp.csr_matrix((val[keep], (rows, idx[keep])), shape=(n, b))
    W = sp.diags(1.0 / np.asarray(W.sum(axis=1)).ravel()) @ W
    bodies = [k[len("heads_"):] for k in z.files if k.startswith("heads_")]
    return RigData(name=name, bone_names=tuple(str(s) for s in z["bone_names"]),
                   bone_parents=z["bone_parents"].astype(np.int64), weights=W.tocsr(),
                   heads={k: z[f"heads_{k}"].astype(np.float64) for k in bodies},
                   tails={k: z[f"tails_{k}"].astype(np.float64) for k in bodies})


# --- Kinematics ----------------------------------------------------------------------

def rotation_matrices(rotvecs: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors (radians) -> (..., 3, 3) matrices (Rodrigues)."""
    r = np.asarray(rotvecs, dtype=np.float64)
    theta = np.linalg.norm(r, axis=-1, keepdims=True)
    small = theta < 1e-12
    k = r / np.where(small, 1.0, theta)
    K = np.zeros(r.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    s, c = np.sin(theta)[..., None], np.cos(theta)[..., None]
    R = np.eye(3) + s * K + (1 - c) * (K @ K)
    return np.where(small[..., None], np.eye(3), R)


def bone_transforms(bone_parents, bone_heads, rotations, root_translation) -> np.ndarray:
    """World transforms (f, b, 3, 4) of every bone for (f, b, 3) rotations."""
    rot = np.asarray(rotations, dtype=np.float64)
    if rot.ndim == 2:
        rot = rot[None]
    f, b = rot.shape[:2]
    R = rotation_matrices(rot)                                   # (f, b, 3, 3)
    h = np.asarray(bone_heads, dtype=np.float64)
    t = h[None] - np.einsum("fbij,bj->fbi", R, h)                # (f, b, 3)
    T = np.asarray(root_translation, dtype=np.float64).reshape(-1, 3)
    GR = np.empty_like(R)
    Gt = np.empty((f, b, 3))
    for j, p in enumerate(bone_parents):                         # parents precede children
        if p < 0:
            GR[:, j], Gt[:, j] = R[:, j], t[:, j] + T
        else:
            GR[:, j] = GR[:, p] @ R[:, j]
            Gt[:, j] = np.einsum("fij,fj->fi", GR[:, p], t[:, j]) + Gt[:, p]
    return np.concatenate([GR, Gt[..., None]], axis=-1)


def skin_vertices(weights, rest, G) -> np.ndarray:
    """Linear blend skinning of ``rest`` (n, 3) with (f, b, 3, 4) transforms -> (f, n, 3)."""
    f, b = G.shape[:2]
    M = weights @ G.transpose(1, 0, 2, 3).reshape(b, f * 12)     # blended matrices (n, f*12)
    M = M.reshape(-1, f, 3, 4)
    out = np.einsum("nfij,nj->fni", M[..., :3], rest) + M[..., 3].transpose(1, 0, 2)
    return out


def _sole_sets(topology: Topology, body: Body, band: float = 0.02):
    """Vertices of each foot within ``band`` metres of its lowest rest vertex."""
    sets = []
    for side in ("L", "R"):
        idx = topology.parts[f"foot.{side}"]
        z = body.rest[idx, 2]
        sets.append(idx[z < z.min() + band])
    return sets


def ground_root_translation(topology: Topology, body: Body, rotations,
                            ground: float = 0.0) -> np.ndarray:
    """The documented root rule (module docstring): (f, 3) metres."""
    rot = np.asarray(rotations, dtype=np.float64)
    if rot.ndim == 2:
        rot = rot[None]
    f = rot.shape[0]
    soles = _sole_sets(topology, body)
    allv = np.concatenate(soles)
    G = bone_transforms(topology.bone_parents, body.bone_heads, rot, np.zeros((f, 3)))
    P = skin_vertices(topology.weights[allv], body.rest[allv], G)  # (f, k, 3)
    nL = len(soles[0])
    PL, PR = P[:, :nL], P[:, nL:]
    T = np.zeros((f, 3))
    T[:, 2] = ground - np.minimum(PL[..., 2].min(1), PR[..., 2].min(1))
    for i in range(1, f):
        S = PL if PL[i, :, 2].min() <= PR[i, :, 2].min() else PR
        low = S[i, :, 2] < S[i, :, 2].min() + 0.01               # the contact patch now
        T[i, :2] = T[i - 1, :2] + (S[i - 1, low, :2] - S[i, low, :2]).mean(0)
    return T


def rig_joints(topology: Topology, body: Body) -> dict:
    """{part name: (3,) metres}: the joints of the body's own rig as the limbs' pivots
    (``core.pivots.rig_pivots`` on its bone heads and the topology's skin weights), as the
    add-on finds them when the body has its armature."""
    from .parts import part_layout
    from .pivots import rig_pivots

    layout = part_layout(topology.polygons, topology.parts, topology.root)
    return rig_pivots(layout, body.rest, body.bone_heads, topology.bone_parents, topology.weights,
                      topology.bone_names).by_name(layout.names)


def skin(topology: Topology, body: Body, pose: Pose, frames=None) -> np.ndarray:
    """Posed vertices: (n, 3) for a one-frame pose, else (f, n, 3) (metres)."""
    rot, tr = pose.rotations, pose.root_translation
    if rot.shape[1] != len(topology.bone_names):
        raise BodyDataError(f"pose {pose.name!r} has {rot.shape[1]} bones, "
                            f"topology has {len(topology.bone_names)}")
    if frames is not None:
        frames = np.atleast_1d(np.asarray(frames, dtype=np.int64))
        rot, tr = rot[frames], tr[frames]
    G = bone_transforms(topology.bone_parents, body.bone_heads, rot, tr)
    out = skin_vertices(topology.weights, body.rest, G)
    return out[0] if out.shape[0] == 1 and (frames is None or len(frames) == 1) else out


def _leg_length(topology: Topology, body: Body) -> float:
    return float(body.bone_heads[list(topology.bone_names).index("upperleg01.L"), 2])


def ground_truth(topology: Topology, source_name: str, target_name: str,
                 pose_name: str) -> np.ndarray:
    """Contact poses: the target's own per-body solution. Contact-free poses: the target
    skinned with the source's rotations, root by ``ground_root_translation`` on the target."""
    src = load_pose(source_name, pose_name)
    target = load_body(target_name)
    if src.contact:
        return skin(topology, target, load_pose(target_name, pose_name))
    T = ground_root_translation(topology, target, src.rotations)
    return skin(topology, target, Pose(pose_name, target_name, src.rotations, T, False))


def skeletal_copy(topology: Topology, source_name: str, target_name: str,
                  pose_name: str) -> np.ndarray:
    """Source's rotations on the target's bones (what bone retargeting gives). Root: x, y
    are the source's scaled by the ratio of hip heights; z puts the target's lowest sole
    vertex on z = 0 in every frame."""
    return skeletal_pose(topology, load_body(source_name), load_body(target_name),
                         load_pose(source_name, pose_name))


def skeletal_pose(topology: Topology, source: Body, target: Body, pose: Pose) -> np.ndarray:
    """``skeletal_copy`` of a source ``pose`` for bodies given as data (also bodies with no
    files, ``bench/unseen_bodies.py``)."""
    T = ground_root_translation(topology, target, pose.rotations)
    T[:, :2] = pose.root_translation[:, :2] * (_leg_length(topology, target)
                                               / _leg_length(topology, source))
    return skin(topology, target, Pose(pose.name, target.name, pose.rotations, T, pose.contact))


# --- Remeshed bodies (other topologies, issue #13) -------------------------------------

@dataclass
class Remeshed:
    name: str
    body: str                            # the body it was remeshed from (same rest shape)
    vertices: np.ndarray                 # (m, 3) float64, metres
    polygons: list                       # n-gons: list of (k,) int arrays
    modifiers: str                       # the Blender modifier stack that made it


def list_remeshed() -> list[str]:
    return sorted({p.stem[len("remesh_"):] for d in DATA_DIRS for p in d.glob("remesh_*.npz")})


def load_remeshed(name: str) -> Remeshed:
    """A body remeshed by ``tools/make_topology_fixtures.py``."""
    z = np.load(_find(f"remesh_{name}.npz"))
    sizes = z["polygon_sizes"].astype(np.int64)
    corners = z["polygons"].astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    polys = [corners[a:a + k] for a, k in zip(starts, sizes)]
    return Remeshed(name=name, body=_str(z["body"]), vertices=z["vertices"].astype(np.float64),
                    polygons=polys, modifiers=_str(z["modifiers"]))


def remeshed_weights(topology: Topology, remeshed: Remeshed) -> sp.csr_matrix:
    """(m, b) skin weights of a remeshed body's vertices: the hm08 weights interpolated
    at each vertex's nearest point on its body's hm08 rest surface (what Blender's Data
    Transfer of vertex groups gives a remeshed character): the remesh's own rig."""
    from .binding import surface_points
    sp_pts = surface_points(remeshed.vertices, load_body(remeshed.body).rest, topology.polygons)
    m = len(remeshed.vertices)
    W = sp.csr_matrix((sp_pts.weights.ravel(), (np.repeat(np.arange(m), 3), sp_pts.triangles.ravel())),
                      shape=(m, topology.vertex_count))
    return (W @ topology.weights).tocsr()


def skin_remeshed(topology: Topology, remeshed: Remeshed, pose: Pose, weights=None) -> np.ndarray:
    """A remeshed body posed by its own skin weights (``remeshed_weights``) and its body's
    bones: (m, 3) for a one-frame pose, else (f, m, 3), metres."""
    body = load_body(remeshed.body)
    W = remeshed_weights(topology, remeshed) if weights is None else weights
    G = bone_transforms(topology.bone_parents, body.bone_heads, pose.rotations, pose.root_translation)
    out = skin_vertices(W, remeshed.vertices, G)
    return out[0] if out.shape[0] == 1 else out
