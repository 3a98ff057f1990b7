# SPDX-License-Identifier: GPL-3.0-or-later
"""Fit a template mesh (the source's topology) onto a character mesh of any topology.

The template is a body of the source's topology with its part labels (the source's own
rest mesh); the character is any humanoid rest mesh (metres, Z up, standing on its
feet, in a pose close to the template's). Three steps:

1. Similarity alignment (``align``): scale by height, yaw by the principal horizontal
   axis (two candidates 180 deg apart, the one with the smaller mean nearest distance),
   feet on the character's lowest point, horizontal centres matched.
2. Optional landmarks: joint positions of the template and the character (e.g. bone
   heads of both armatures) enter the first stages as soft point constraints on the
   template vertices nearest to each template joint (barycentric weights of the
   ``landmark_rows``); they also set the yaw. With ``prepose`` (the template's skin
   weights and bone parents, the landmarks the heads of all its bones) the template is
   first skinned onto the character's joints (``prepose_transforms``): a character in
   another pose than the template's (measured in docs/topology.md: it does not reach the
   fit's bounds for a T-pose character and an A-pose template). With ``hands`` each hand
   is registered onto the character's as a whole (``register_hand``), so that her fingers
   are matched finger by finger.
3. Non-rigid ICP with a stiffness schedule (Amberg, Romdhani, Vetter 2007, "Optimal
   step nonrigid ICP"): one affine transform X_i (4 x 3) per template vertex; the
   energy is  alpha^2 ||(M (x) G) X||^2  (neighbouring transforms alike; M the edge
   incidence, G = diag(1, 1, 1, gamma))  +  ||W (D X - U)||^2  (template vertex i at
   its correspondence u_i)  +  ||W_b (B X - C)||^2  (the back term: each character
   vertex at its nearest template point, a barycentric row)  +  landmarks.  For each
   alpha (from stiff to soft) the correspondences are recomputed and the sparse
   normal equations solved (scipy splu, one factorisation for the three columns)
   until the transforms settle.

Matching within parts: after the alignment, and again after every stage, each
character vertex takes the part label of its nearest template vertex; a template
vertex then looks for its correspondence only on the character triangles of its own
part (one BVHTree per part), and a character vertex only on its own part of the
template. Correspondences are rejected when the normals differ by more than
``max_normal_angle`` or the distance exceeds the stage's limit. This keeps an arm from
matching the flank it hangs next to and limits sliding between parts.

Units: metres in, metres out; reported distances in millimetres. No bpy: mathutils'
BVHTree (``core.inside.bvh_class``) for nearest-point queries, scipy for the rest.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from .errors import Cancelled, TransferError
from .inside import bvh_class
from .mesh import triangulate, unique_edges, vertex_normals

MM = 1000.0


class FitError(TransferError):
    """The template cannot be fitted onto the character (bad input or a failed fit)."""


@dataclass
class FitSettings:
    """Stiffness schedule and rejection rules (metres, radians).

    stiffness: alpha per stage, stiff to soft; iterations: ICP iterations per stage
    (a stage also stops when the largest vertex motion is below ``tolerance``);
    gamma: weight of the translation column in the stiffness term (template scale
    ~1 m); back_weight: weight of the character-to-template term; max_back_points:
    character vertices used by the back term (a regular subsample beyond it);
    max_distance: per stage distance limit as a fraction of the template height at
    the first stage, shrinking geometrically to ``min_distance`` metres at the last;
    max_normal_angle: largest angle between matched normals; landmark_weight:
    weight of landmark constraints (only in the stages where alpha >= landmark_until);
    polish_stiffness: the soft stages run in the character's pose after a fit in the
    template's pose (``fit_template(..., prepose_space="template")``); free_until: the
    stages with alpha >= it match in any part, nearest in (position, normal_scale x height x
    unit normal) space (``_free_matches``), the later ones within parts; not with landmarks
    that pull (``landmark_weight`` > 0) nor with ``guides``: those place the parts then;
    guide_until: the
    stages where alpha >= it take the ``guides``' registered positions as their template
    vertices' correspondences.
    """

    stiffness: tuple = (50.0, 20.0, 10.0, 5.0, 2.0, 1.0, 0.5, 0.25)
    iterations: int = 2
    tolerance: float = 2e-4
    gamma: float = 1.0
    back_weight: float = 1.0
    max_back_points: int = 20000
    max_distance: float = 0.08
    min_distance: float = 0.02
    max_normal_angle: float = np.radians(60.0)
    landmark_weight: float = 5.0
    landmark_until: float = 5.0
    polish_stiffness: tuple = (1.0, 0.5, 0.25)
    free_until: float = 10.0
    normal_scale: float = 0.2 / 1.75
    guide_until: float = 5.0


@dataclass
class FitResult:
    """vertices: (n, 3) fitted template, metres. character_labels: (m,) part id per
    character vertex (nearest fitted template vertex). alignment: (scale, R (3, 3),
    t (3,)) mapping template rest to the aligned start, x -> scale R x + t. prepose:
    (n, 3, 4) per-vertex blended bone transforms of the skinned pre-pose applied after
    the alignment (None without one; ``unpose`` undoes it).
    stages: per stage dict alpha, iterations, matched (share of template vertices
    with a correspondence), mean_mm (mean template-to-character distance of the
    matches). seconds: wall time; cpu_seconds: this process's CPU time (the wall
    time on an unloaded machine, since the solves are single-threaded)."""

    vertices: np.ndarray
    character_labels: np.ndarray
    alignment: tuple
    stages: list = field(default_factory=list)
    prepose: np.ndarray = None
    seconds: float = 0.0
    cpu_seconds: float = 0.0


# --- geometry helpers -----------------------------------------------------------------

def _tree(vertices, tris):
    """BVHTree over the triangles ``tris`` (indices into ``vertices``), built from the
    vertices they use only; its polygon indices are rows of ``tris``."""
    BVHTree = bvh_class()
    tris = np.asarray(tris, dtype=np.int64)
    used, local = np.unique(tris, return_inverse=True)
    return BVHTree.FromPolygons(np.asarray(vertices, dtype=np.float64)[used].tolist(),
                                local.reshape(-1, 3).tolist(), all_triangles=True)


def _nearest(tree, points, limit):
    """(k,) hit mask, (k, 3) location, (k, 3) face normal, (k,) triangle index, (k,) distance."""
    k = len(points)
    loc = np.zeros((k, 3))
    nor = np.zeros((k, 3))
    idx = np.full(k, -1, dtype=np.int64)
    dist = np.full(k, np.inf)
    fn = tree.find_nearest
    lim = float(limit)
    for i, p in enumerate(np.asarray(points, dtype=np.float64).tolist()):
        r = fn(p, lim)
        if r[0] is not None:
            loc[i], nor[i], idx[i], dist[i] = r[0], r[1], r[2], r[3]
    return idx >= 0, loc, nor, idx, dist


def barycentric(points, a, b, c):
    """Barycentric coordinates (k, 3) of points (k, 3) in triangles (a, b, c) (k, 3 each),
    of the points' projection on the triangles' planes."""
    v0, v1, v2 = b - a, c - a, points - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 1e-30, den, 1e-30)
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    return np.stack([1.0 - w1 - w2, w1, w2], axis=1)


def triangle_labels(tris, labels):
    """Part per triangle: the majority of its corners' labels (the first corner on a tie)."""
    corner = labels[tris]
    out = corner[:, 0].copy()
    two = (corner[:, 1] == corner[:, 2]) & (corner[:, 1] != corner[:, 0])   # outvoted first corner
    out[two] = corner[two, 1]
    return out


def surface_distances(points, vertices, tris):
    """(k,) distance in metres from each point to the triangle surface (vertices, tris)."""
    tree = _tree(vertices, tris)
    return _nearest(tree, points, 1e9)[4]


def fit_distance(fitted, template_tris, character, character_tris):
    """Mean surface distance (mm) both ways: character vertices to the fitted template's
    surface, and fitted template vertices to the character's surface; and their
    95th percentiles. Returns a dict."""
    a = surface_distances(character, fitted, template_tris)
    b = surface_distances(fitted, character, character_tris)
    return {"character_to_template_mm": float(a.mean() * MM),
            "template_to_character_mm": float(b.mean() * MM),
            "mean_mm": float(0.5 * (a.mean() + b.mean()) * MM),
            "p95_character_mm": float(np.percentile(a, 95) * MM),
            "p95_template_mm": float(np.percentile(b, 95) * MM)}


def fit_report(fitted, template_polygons, template_labels, character, character_polygons,
               character_labels, part_names, limit_mm: float = 1.5) -> dict:
    """Per-part surface distances of a fit, mm: for each part the mean and largest
    distance of its character vertices to the fitted template and of its template
    vertices to the character. ``bad``: the parts whose mean either way exceeds
    ``limit_mm`` (worst first); ``worst``: (part, mean mm) of the worst part; ``text``:
    a one-line summary naming the worst part and how far (for a report)."""
    t_tris = triangulate(template_polygons)
    c_tris = triangulate(character_polygons)
    a = surface_distances(character, fitted, t_tris) * MM
    b = surface_distances(fitted, character, c_tris) * MM
    tl = np.asarray(template_labels)
    cl = np.asarray(character_labels)
    parts = {}
    for k, name in enumerate(part_names):
        ca, tb = a[cl == k], b[tl == k]
        parts[name] = {"character_mean_mm": float(ca.mean()) if ca.size else None,
                       "character_max_mm": float(ca.max()) if ca.size else None,
                       "template_mean_mm": float(tb.mean()) if tb.size else None,
                       "template_max_mm": float(tb.max()) if tb.size else None}
    score = {n: max(v for v in (d["character_mean_mm"], d["template_mean_mm"]) if v is not None)
             for n, d in parts.items() if d["character_mean_mm"] is not None or d["template_mean_mm"] is not None}
    worst = max(score, key=score.get)
    bad = sorted((n for n in score if score[n] > limit_mm), key=lambda n: -score[n])
    if bad:
        d = parts[worst]
        text = (f"fit off on {len(bad)} part(s), worst {worst!r}: {score[worst]:.1f} mm mean "
                f"(character to template max {d['character_max_mm'] or 0:.1f} mm, template to character "
                f"max {d['template_max_mm'] or 0:.1f} mm)")
    else:
        text = (f"fit within {limit_mm:g} mm on every part (mean {a.mean():.2f} / {b.mean():.2f} mm; "
                f"worst {worst!r} {score[worst]:.2f} mm)")
    return {"parts": parts, "bad": bad, "worst": (worst, score[worst]), "text": text}


# --- alignment ------------------------------------------------------------------------

def _yaw(points):
    xy = points[:, :2] - points[:, :2].mean(0)
    w, v = np.linalg.eigh(xy.T @ xy)
    major = v[:, np.argmax(w)]
    return np.arctan2(major[1], major[0])


def _rot_z(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def align(template, character):
    """Similarity (scale, R, t) putting the template on the character: Z up assumed
    for both (the project's convention), scale by height, yaw by the principal
    horizontal axis (the better of two opposite facings), lowest points and the
    horizontal bounding-box centres matched."""
    T = np.asarray(template, dtype=np.float64)
    C = np.asarray(character, dtype=np.float64)
    h_t, h_c = np.ptp(T[:, 2]), np.ptp(C[:, 2])
    if h_t <= 0 or h_c <= 0:
        raise FitError(f"flat mesh: template height {h_t:.4f} m, character height {h_c:.4f} m")
    s = h_c / h_t
    base = _yaw(C) - _yaw(T)
    sub = C[:: max(1, len(C) // 5000)]
    kd = cKDTree(sub)
    best = None
    for theta in (base, base + np.pi):
        R = _rot_z(theta)
        X = s * T @ R.T
        t = np.zeros(3)
        t[:2] = 0.5 * (C[:, :2].min(0) + C[:, :2].max(0)) - 0.5 * (X[:, :2].min(0) + X[:, :2].max(0))
        t[2] = C[:, 2].min() - X[:, 2].min()
        d = kd.query(X[:: max(1, len(X) // 5000)] + t)[0].mean()
        if best is None or d < best[0]:
            best = (d, s, R, t)
    return best[1], best[2], best[3]


# --- the non-rigid ICP --------------------------------------------------------------

def _stiffness_matrix(n, edges, gamma):
    """(M (x) G)^T (M (x) G) for the edge incidence M and G = diag(1, 1, 1, gamma): (4n, 4n)."""
    e = len(edges)
    M = sp.csr_matrix((np.concatenate([-np.ones(e), np.ones(e)]),
                       (np.tile(np.arange(e), 2), np.concatenate([edges[:, 0], edges[:, 1]]))),
                      shape=(e, n))
    G = sp.diags([1.0, 1.0, 1.0, gamma])
    MG = sp.kron(M, G, format="csr")
    return (MG.T @ MG).tocsc()


def _point_rows(vertex_ids, weights, rest_h, n):
    """Sparse (k, 4n) rows: row r = sum_c weights[r, c] [x_v, 1] in block v = vertex_ids[r, c]."""
    k, c = vertex_ids.shape
    rows = np.repeat(np.arange(k), 4 * c)
    cols = (4 * vertex_ids[:, :, None] + np.arange(4)[None, None, :]).reshape(-1)
    vals = (weights[:, :, None] * rest_h[vertex_ids]).reshape(-1)
    return sp.csr_matrix((vals, (rows, cols)), shape=(k, 4 * n))


def _part_trees(C, c_tris, c_label, n_parts):
    """{part: BVHTree of the character's triangles of that part} (labels per vertex)."""
    c_tri_label = triangle_labels(c_tris, c_label)
    trees = {}
    for p in range(n_parts):
        sel = c_tris[c_tri_label == p]
        if len(sel):
            trees[p] = _tree(C, sel)
    return trees


def _part_matches(cur, t_normals, t_tris, labels, c_trees, C, c_normals, back_labels, back, limit, cos_max,
                  rest_h, n_parts):
    """Matches within parts: each template vertex to its nearest point of the character's
    surface of its own part, each back point (character vertex) to its nearest point of the
    template's surface of its part; a match farther than ``limit`` or whose normals differ
    by more than the largest angle is dropped. Returns (U (n, 3) targets, w (n,) 0/1
    weights, B back rows (k, 4n), their (k, 3) targets)."""
    n = len(cur)
    U = np.zeros((n, 3))
    w = np.zeros(n)
    for p, tree in c_trees.items():
        ids = np.flatnonzero(labels == p)
        hit, loc, nor, _, dist = _nearest(tree, cur[ids], limit)
        ok = hit & (np.einsum("ij,ij->i", nor, t_normals[ids]) >= cos_max)
        U[ids[ok]] = loc[ok]
        w[ids[ok]] = 1.0
    t_tri_label = triangle_labels(t_tris, labels)
    bv = np.zeros((len(back), 3), dtype=np.int64)
    bw = np.zeros((len(back), 3))
    bok = np.zeros(len(back), dtype=bool)
    for p in range(n_parts):
        sel_t = np.flatnonzero(t_tri_label == p)
        ids = np.flatnonzero(back_labels == p)
        if not len(sel_t) or not len(ids):
            continue
        tree = _tree(cur, t_tris[sel_t])
        hit, loc, nor, tri, dist = _nearest(tree, C[back[ids]], limit)
        ok = hit & (np.einsum("ij,ij->i", nor, c_normals[back[ids]]) >= cos_max)
        tri_g = t_tris[sel_t[np.maximum(tri, 0)]]
        bary = barycentric(loc, cur[tri_g[:, 0]], cur[tri_g[:, 1]], cur[tri_g[:, 2]])
        bv[ids] = tri_g
        bw[ids] = np.clip(bary, 0.0, 1.0) / np.maximum(np.clip(bary, 0.0, 1.0).sum(1, keepdims=True), 1e-12)
        bok[ids] = ok
    return U, w, _point_rows(bv[bok], bw[bok], rest_h, n), C[back[bok]]


def _free_matches(cur, t_normals, C, c_normals, c_tree, back, limit, cos_max, normal_scale, rest_h):
    """Matches of a free stage, in any part: each template vertex to the character vertex
    nearest in (position, ``normal_scale`` x unit normal) space, each back point to the
    template vertex nearest in that space; limits and normals as ``_part_matches``.
    ``c_tree``: the k-d tree of the character's (C, ``normal_scale`` x its normals) rows.

    Why: the stiff stages must be able to move the template's part boundaries. A body of
    other proportions (shorter legs, a lower crotch) had its template thighs 5-7 cm too high
    after the similarity alignment; matched within parts labelled from that start, every
    stage kept the error (the crotch's own vertices, whose normals point down, found no
    partner in their own part), and a nearest point alone ignores such a feature: the
    normal term lets the crotch find the character's crotch and the fingers their fingers."""
    n = len(cur)
    t_feat = np.hstack([cur, normal_scale * t_normals])
    j = c_tree.query(t_feat)[1]
    ok = (np.linalg.norm(C[j] - cur, axis=1) < limit) & (np.einsum("ij,ij->i", c_normals[j], t_normals) >= cos_max)
    U = np.zeros((n, 3))
    U[ok] = C[j[ok]]
    i = cKDTree(t_feat).query(c_tree.data[back])[1]
    bok = (np.linalg.norm(cur[i] - C[back], axis=1) < limit) & (
        np.einsum("ij,ij->i", c_normals[back], t_normals[i]) >= cos_max)
    B = _point_rows(i[bok][:, None], np.ones((int(bok.sum()), 1)), rest_h, n)
    return U, ok.astype(np.float64), B, C[back[bok]]


def _labels_from_template(template_pts, template_labels, character):
    """Part per character vertex: the label of its nearest template vertex."""
    return template_labels[cKDTree(template_pts).query(character)[1]]


def _rotation_between(A, B, weights=None):
    """Rotation (3, 3) taking the offsets A (k, 3) onto the directions of B (k, 3): the
    shortest arc for one offset, the least-squares rotation (Kabsch) of the unit directions
    for several, each weighted by ``weights`` (k,) (default 1)."""
    if len(A) == 1:
        a = A[0] / max(np.linalg.norm(A[0]), 1e-12)
        b = B[0] / max(np.linalg.norm(B[0]), 1e-12)
        v, c = np.cross(a, b), float(a @ b)
        if c < -1.0 + 1e-9:                                   # opposite: any perpendicular axis
            axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
            axis /= np.linalg.norm(axis)
            return 2.0 * np.outer(axis, axis) - np.eye(3)
        K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
        return np.eye(3) + K + K @ K / (1.0 + c)
    a = A / np.maximum(np.linalg.norm(A, axis=1, keepdims=True), 1e-12)
    b = B / np.maximum(np.linalg.norm(B, axis=1, keepdims=True), 1e-12)
    w = np.ones(len(A)) if weights is None else np.asarray(weights, dtype=np.float64)
    U, _, Vt = np.linalg.svd((w[:, None] * a).T @ b)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


TWIST = "kabsch"


def _subtree_sizes(parents):
    """(b,) bones in each bone's subtree, itself included (parents precede children)."""
    size = np.ones(len(parents))
    for j in range(len(parents) - 1, -1, -1):
        if parents[j] >= 0:
            size[parents[j]] += size[j]
    return size


def prepose_transforms(bone_parents, template_heads, character_heads):
    """Per bone (b, 3, 4) world transforms x -> R_j (x - h_j) + c_j putting the template's
    bones on the character's: each bone's rotation takes the offsets to its children's
    heads (template) onto the character's (the shortest arc for one child, Kabsch for
    several: no twist is recovered along a single-child bone); a bone without children
    turns as its parent. In the Kabsch fit each child weighs as many bones as its subtree
    holds: a body of other proportions puts a leaf child's head (a breast bone beside the
    spine) elsewhere, which alone turned the average male's spine02 by 71 degrees onto the
    fat male in the same pose. Heads: (b, 3) metres, the same bones in the same order."""
    parents = np.asarray(bone_parents, dtype=np.int64)
    h = np.asarray(template_heads, dtype=np.float64)
    c = np.asarray(character_heads, dtype=np.float64)
    b = len(parents)
    R = np.tile(np.eye(3), (b, 1, 1))
    done = np.zeros(b, dtype=bool)
    size = _subtree_sizes(parents)
    for j in range(b):                                        # parents precede children
        kids = np.flatnonzero(parents == j)
        A, B = h[kids] - h[j], c[kids] - c[j]
        ok = (np.linalg.norm(A, axis=1) > 1e-6) & (np.linalg.norm(B, axis=1) > 1e-6)
        if ok.any():
            # the children that carry the bone's rotation: those of a subtree at least half as
            # large as the largest (the metacarpals of a wrist, not the breasts beside a spine)
            ok &= size[kids] >= 0.5 * size[kids[ok]].max()
            R[j] = _rotation_between(A[ok], B[ok])
            done[j] = True
        elif parents[j] >= 0:
            R[j] = R[parents[j]]
    G = np.concatenate([R, (c - np.einsum("bij,bj->bi", R, h))[:, :, None]], axis=2)
    return G


def _blend(weights, G):
    """(n, 3, 4) per-vertex blended bone transforms (linear blend skinning)."""
    b = G.shape[0]
    return np.asarray(weights @ G.reshape(b, 12)).reshape(-1, 3, 4)


def unpose(vertices, blended):
    """Undo a linear-blend pre-pose: each vertex through the inverse of its blended
    transform ((n, 3, 4), ``FitResult.prepose``): the fitted template in the template's
    own rest pose (what the solver takes as the Target when the character stands in
    another pose than the Source's rest)."""
    V = np.asarray(vertices, dtype=np.float64)
    M, t = blended[:, :, :3], blended[:, :, 3]
    return np.linalg.solve(M, (V - t)[:, :, None])[:, :, 0]


def template_pose(vertices, blended, layout, polygons, steps: int = 3):
    """The fit in the template's pose for the solver (n, 3), metres: ``unpose`` of the fit,
    then each part's volume (``layout``: the template's ``PartLayout``) restored to the
    fit's own in the character's pose by a smooth offset along the normals
    (``volume.volume_correction`` with ``warm_start.blend_weights``, ``steps`` first-order
    steps). Linear blending does not keep volumes: unposing the T-pose fat female's fit
    shrank her upper arms by 11-12 % and her chest by 8 % (docs/topology.md); the solver
    keeps its Target's part volumes, so the character's own would be off by as much."""
    from .mesh import triangulate as _tri
    from .volume import part_volumes, volume_correction
    from .warm_start import blend_weights

    target = part_volumes(layout, vertices)
    X = unpose(vertices, blended)
    tris = _tri(polygons)
    W = blend_weights(layout, polygons)
    for _ in range(int(steps)):
        X = X + volume_correction(layout, X, target, tris, weights=W)
    return X


def fit_template(template_rest, template_polygons, template_labels, character_rest,
                 character_polygons, settings: FitSettings | None = None,
                 template_landmarks=None, character_landmarks=None, on_stage=None,
                 should_stop=None, progress=None, prepose=None, prepose_space: str = "template",
                 start=None, hands=(), guides=()) -> FitResult:
    """Fit the template (n vertices, its polygons and (n,) part labels) onto the
    character (m vertices, its polygons). Optional landmarks: (k, 3) template and
    character positions of the same joints (metres). prepose: optional (weights (n, b)
    skin weights of the template, bone_parents (b,)), with the landmarks the heads of
    those b bones: the template is first skinned onto the character's joints
    (``prepose_transforms``), for a character in another pose (a T-pose character, an
    A-pose template); the result is in the character's pose. prepose_space: "template"
    (the character is unposed into the template's pose through the pre-pose's bone
    rotations, keeping its own bone lengths, the template fitted there and brought back
    through the inverse of the unposing at each vertex: ``character_space``) or
    "character" (the skinned template fitted in the character's pose, the earlier way).
    start: optional (n, 3) template already in place on the character (no alignment,
    landmarks or pre-pose: the ICP starts there). hands: the pre-pose's bones of the hands
    (indices into its b bones; ``prepose_space="template"`` only): each hand of the skinned
    template registered onto the character's by a similarity tried from several twists
    (``register_hand``) before the character is unposed, so that her fingers meet the
    template's finger by finger; the registered hands are the inner fit's ``guides``.
    guides: optional pairs (template vertex ids, character vertex ids) of one region each (a
    hand): the template's region is registered onto the character's by a similarity
    (``register_hand``) after the alignment, and the stiff stages (alpha >= ``guide_until``)
    pull it to those positions instead of its nearest points. on_stage(index, count, info):
    progress hook; should_stop(): returns True to cancel (raises FitError).
    progress(done, total): called before each ICP iteration (``done`` of at most
    ``total`` = stages x iterations; a stage may stop early) and once at the end;
    returning True cancels: raises ``core.errors.Cancelled`` (nothing is returned).
    Returns a FitResult (see the module docstring for the method)."""
    t0, c0 = time.perf_counter(), time.process_time()
    s = settings or FitSettings()
    T0 = np.asarray(template_rest, dtype=np.float64)
    C = np.asarray(character_rest, dtype=np.float64)
    labels = np.asarray(template_labels, dtype=np.int64)
    n, m = len(T0), len(C)
    if labels.shape != (n,):
        raise FitError(f"template has {n} vertices but {labels.size} part labels")
    if n < 4 or m < 4:
        raise FitError(f"too few vertices: template {n}, character {m}")
    for name, a in (("template", T0), ("character", C)):
        if not np.all(np.isfinite(a)):
            raise FitError(f"{name} has non-finite coordinates")
    t_tris = triangulate(template_polygons)
    c_tris = triangulate(character_polygons)
    if t_tris.max() >= n or c_tris.max() >= m:
        raise FitError(f"polygons index vertices that do not exist (template {t_tris.max()} >= {n} "
                       f"or character {c_tris.max()} >= {m})")
    n_parts = int(labels.max()) + 1
    tl = cl = blended = None
    if start is not None:
        scale, R, t = 1.0, np.eye(3), np.zeros(3)
        rest = np.asarray(start, dtype=np.float64)
        if rest.shape != T0.shape:
            raise FitError(f"the start has {len(rest)} vertices, the template {n}")
        template_landmarks = prepose = None
    else:
        scale, R, t = align(T0, C)
        rest = scale * T0 @ R.T + t                            # aligned template, the ICP's rest
    if template_landmarks is not None and character_landmarks is not None:
        h = np.asarray(template_landmarks, dtype=np.float64)
        cl = np.asarray(character_landmarks, dtype=np.float64)
        if h.shape != cl.shape:
            raise FitError(f"{len(h)} template landmarks but {len(cl)} character landmarks")
        if len(h) >= 3:
            # the joints say which way the character faces better than its outline (a T-pose
            # character's principal axis and mean distance mislead the facing): yaw by a
            # least-squares 2-D rotation of the horizontal joint offsets, centroids matched
            a = scale * (h - h.mean(0))
            b = cl - cl.mean(0)
            theta = np.arctan2((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum(), (a[:, :2] * b[:, :2]).sum())
            R = _rot_z(theta)
            t = cl.mean(0) - scale * h.mean(0) @ R.T
            t[2] = C[:, 2].min() - (scale * T0 @ R.T)[:, 2].min()
            rest = scale * T0 @ R.T + t
        tl = scale * h @ R.T + t
    if prepose is not None:
        weights, parents = prepose
        if tl is None or len(tl) != len(parents) or weights.shape != (n, len(parents)):
            raise FitError(f"a pre-pose needs the heads of all {len(parents)} bones as landmarks of both "
                           f"and ({n}, {len(parents)}) skin weights (got "
                           f"{None if tl is None else len(tl)} landmarks, weights {weights.shape})")
        if prepose_space == "template":
            return _fit_in_template_pose(T0, template_polygons, labels, C, character_polygons, s,
                                         np.asarray(template_landmarks, dtype=np.float64), tl, cl, rest,
                                         weights, parents, on_stage, should_stop, progress, t0, c0,
                                         hands=hands)
        if prepose_space != "character":
            raise FitError(f"prepose_space must be 'template' or 'character', got {prepose_space!r}")
        # the aligned template's bones turned onto the character's: a skinned pre-pose
        blended = _blend(weights, prepose_transforms(parents, tl, cl))
        rest = np.einsum("nij,nj->ni", blended[:, :, :3], rest) + blended[:, :, 3]
        tl = cl                                                # the joints are the character's now
    rest_h = np.hstack([rest, np.ones((n, 1))])
    height = np.ptp(C[:, 2])
    c_normals = vertex_normals(C, c_tris)

    edges = unique_edges(template_polygons)
    K_stiff = _stiffness_matrix(n, edges, s.gamma)
    D = _point_rows(np.arange(n)[:, None], np.ones((n, 1)), rest_h, n)
    back = np.arange(m) if m <= s.max_back_points else np.linspace(0, m - 1, s.max_back_points).astype(np.int64)

    lm_rows = lm_targets = None
    if tl is not None:
        # each landmark: the 8 nearest template vertices, inverse-distance weights (the
        # joint is inside the body: the constraint moves that ring like the joint)
        d, nb = cKDTree(rest).query(tl, k=8)
        w = 1.0 / np.maximum(d, 1e-6)
        w /= w.sum(1, keepdims=True)
        lm_rows = _point_rows(nb, w, rest_h, n)
        lm_targets = cl - tl + (w[:, :, None] * rest[nb]).sum(1)   # the ring moves by the joint's offset

    guide = _guide_targets(rest, t_tris, C, c_tris, guides) if len(guides) else None

    X = np.zeros((4 * n, 3))
    X[0::4, 0] = X[1::4, 1] = X[2::4, 2] = 1.0                 # identity transforms
    cur = rest.copy()
    c_label = _labels_from_template(cur, labels, C)
    stages = []
    cos_max = np.cos(s.max_normal_angle)
    n_stage = len(s.stiffness)
    c_feature_tree = None
    for k, alpha in enumerate(s.stiffness):
        frac = k / max(n_stage - 1, 1)
        limit = (s.max_distance * height) ** (1 - frac) * s.min_distance ** frac
        # free matching moves the part boundaries where nothing else sets them: the joints of a
        # rig (landmarks pulling the template's joints onto the character's) set them better
        # (with them, free stages left folds on the T-pose fits), and so do the hands' guides
        # of a pre-posed fit (with both, an unseen T-pose character's hands clasped: the
        # template kept 88.4 % of the pairs, 98.6 % without; docs/topology.md)
        free = alpha >= s.free_until and (lm_rows is None or s.landmark_weight == 0) and guide is None
        # per-part character surfaces (labels from the current template)
        c_trees = {} if free else _part_trees(C, c_tris, c_label, n_parts)
        it_done = 0
        for it in range(s.iterations):
            if should_stop is not None and should_stop():
                raise FitError("fit cancelled")
            if progress is not None and progress(k * s.iterations + it, n_stage * s.iterations):
                raise Cancelled("template fit cancelled")
            t_normals = vertex_normals(cur, t_tris)
            if free:
                if c_feature_tree is None:     # the character does not move: one tree per fit
                    c_feature_tree = cKDTree(np.hstack([C, s.normal_scale * height * c_normals]))
                U, w, B, b_targets = _free_matches(cur, t_normals, C, c_normals, c_feature_tree, back, limit,
                                                   cos_max, s.normal_scale * height, rest_h)
            else:
                U, w, B, b_targets = _part_matches(cur, t_normals, t_tris, labels, c_trees, C, c_normals,
                                                   c_label[back], back, limit, cos_max, rest_h, n_parts)
            if guide is not None and alpha >= s.guide_until:
                # a hand far from the character's matched on its nearest points lands a finger
                # off; while stiff it goes where its registration as a whole puts it
                g = np.isfinite(guide[:, 0])
                U[g], w[g] = guide[g], 1.0
            Wd = sp.diags(w)
            # back weights scaled to the template's vertex count, so both terms weigh alike
            wb = s.back_weight * n / max(len(back), 1)
            A = alpha ** 2 * K_stiff + (D.T @ Wd @ D) + wb * (B.T @ B)
            rhs = D.T @ (w[:, None] * U) + wb * (B.T @ b_targets)
            if lm_rows is not None and alpha >= s.landmark_until:
                A = A + s.landmark_weight * (lm_rows.T @ lm_rows)
                rhs = rhs + s.landmark_weight * (lm_rows.T @ lm_targets)
            # a tiny pull toward the current transforms keeps unmatched regions defined
            A = A + 1e-8 * sp.identity(4 * n, format="csc")
            rhs = rhs + 1e-8 * X
            # symmetric positive definite: symmetric-mode LU keeps the fill-reducing order
            lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                           options={"SymmetricMode": True})
            X = lu.solve(np.asarray(rhs))
            new = np.einsum("nj,njk->nk", rest_h, X.reshape(n, 4, 3))
            step = np.linalg.norm(new - cur, axis=1).max()
            cur = new
            it_done = it + 1
            if step < s.tolerance:
                break
        c_label = _labels_from_template(cur, labels, C)
        matched = w > 0
        info = {"alpha": float(alpha), "iterations": it_done, "matched": float(matched.mean()),
                "limit_mm": float(limit * MM),
                "mean_mm": float(np.linalg.norm(cur[matched] - U[matched], axis=1).mean() * MM)
                if matched.any() else None,
                "seconds": time.perf_counter() - t0}
        stages.append(info)
        if on_stage is not None:
            on_stage(k, n_stage, info)
    if progress is not None and progress(n_stage * s.iterations, n_stage * s.iterations):
        raise Cancelled("template fit cancelled")
    return FitResult(vertices=cur, character_labels=c_label, alignment=(scale, R, t),
                     stages=stages, prepose=blended, seconds=time.perf_counter() - t0,
                     cpu_seconds=time.process_time() - c0)


def _apply(blended, points):
    """Points (k, 3) through per-point affine transforms (k, 3, 4)."""
    return np.einsum("kij,kj->ki", blended[:, :, :3], points) + blended[:, :, 3]


def _invert(blended):
    """Inverse of per-point affine transforms (k, 3, 4)."""
    Mi = np.linalg.inv(blended[:, :, :3])
    return np.concatenate([Mi, -np.einsum("kij,kj->ki", Mi, blended[:, :, 3])[:, :, None]], axis=2)


def _relative_transforms(blended, before, after):
    """The transforms (k, 3, 4) with their translations changed so that each takes
    ``before`` (k, 3) to ``after``: ``unpose`` of ``after`` still gives ``before``."""
    out = np.array(blended)
    out[:, :, 3] = after - np.einsum("kij,kj->ki", blended[:, :, :3], before)
    return out


def _surface_matrix(points, vertices, tris):
    """Sparse (k, len(vertices)) barycentric rows of each point's nearest point on the mesh."""
    _, loc, _, tri, _ = _nearest(_tree(vertices, tris), points, 1e9)
    tv = tris[tri]
    w = np.clip(barycentric(loc, vertices[tv[:, 0]], vertices[tv[:, 1]], vertices[tv[:, 2]]), 0.0, None)
    w /= np.maximum(w.sum(1, keepdims=True), 1e-12)
    k = len(points)
    return sp.csr_matrix((w.ravel(), (np.repeat(np.arange(k), 3), tv.ravel())), shape=(k, len(vertices)))


def character_joints_in_template_pose(bone_parents, rotations, character_heads):
    """(b, 3) the character's joints with its own bone lengths in the template's pose: each
    bone's offset to its parent turned back by the parent's pre-pose rotation (``rotations``
    (b, 3, 3): template -> character, ``prepose_transforms``); roots stay."""
    parents = np.asarray(bone_parents, dtype=np.int64)
    c = np.asarray(character_heads, dtype=np.float64)
    out = c.copy()
    for j, p in enumerate(parents):                            # parents precede children
        if p >= 0:
            out[j] = out[p] + rotations[p].T @ (c[j] - c[p])
    return out


def _umeyama(P, Q, w):
    """Weighted similarity (s, R (3, 3), t) taking points P (k, 3) onto Q (k, 3): s R p + t."""
    w = w / max(w.sum(), 1e-12)
    mp, mq = w @ P, w @ Q
    A, B = P - mp, Q - mq
    U, S, Vt = np.linalg.svd((w[:, None] * B).T @ A)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.diag([1.0, 1.0, d])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / max(w @ (A * A).sum(1), 1e-18))
    return s, R, mq - s * R @ mp


def register_hand(template_hand, template_normals, character_hand, character_normals, wrist, axis,
                  twists: int = 12, iterations: int = 20, cap: float = 0.02, scale_range=(0.8, 1.25),
                  start=None):
    """Similarity (s, R, t) putting a template hand (k, 3 points and unit normals) onto the
    character's hand region (l, 3 points and normals), metres: x -> s R x + t. From each of
    ``twists`` turns about ``axis`` through ``wrist`` (the forearm-to-hand direction; after
    the similarity ``start`` (s, R, t) when given), an ICP
    of the similarity on the pairs both ways (each point at its nearest of the other set,
    normals within 60 degrees, distances capped at ``cap`` metres), scale clamped to
    ``scale_range``; the start whose end has the smallest two-way mean distance (a pair with
    opposite normals counting as ``cap``) wins. A hand turned by a finger's width matches
    fingers to their neighbours; the thumb and the palm's side make the right turn the
    closest as a whole. Returns (s, R, t, score metres)."""
    from .shape_prepose import _about

    P, NP = np.asarray(template_hand, dtype=np.float64), np.asarray(template_normals, dtype=np.float64)
    Q, NQ = np.asarray(character_hand, dtype=np.float64), np.asarray(character_normals, dtype=np.float64)
    tree_q = cKDTree(Q)
    best = None
    for k in range(int(twists)):
        Rs = _about(axis, 360.0 * k / twists)
        s0, R0, t0 = (1.0, np.eye(3), np.zeros(3)) if start is None else start
        s, R, t = s0, Rs @ R0, Rs @ (t0 - wrist) + wrist
        for it in range(iterations + 1):
            X, NX = s * P @ R.T + t, NP @ R.T
            df, jf = tree_q.query(X)
            db, jb = cKDTree(X).query(Q)
            okf = np.einsum("ij,ij->i", NX, NQ[jf]) > 0.5
            okb = np.einsum("ij,ij->i", NQ, NX[jb]) > 0.5
            score = 0.5 * (np.where(okf, np.minimum(df, cap), cap).mean()
                           + np.where(okb, np.minimum(db, cap), cap).mean())
            if it == iterations:
                break
            src = np.vstack([P[okf], P[jb[okb]]])
            dst = np.vstack([Q[jf[okf]], Q[okb]])
            d = np.concatenate([df[okf], db[okb]])
            if len(src) < 10:
                break
            w = (d < cap).astype(np.float64) + 1e-3
            s, R, t = _umeyama(src, dst, w)
            s = float(np.clip(s, *scale_range))
            t = (w @ dst) / w.sum() - s * R @ ((w @ src) / w.sum())
        if best is None or score < best[3]:
            best = (s, R, t, score)
    return best


def _guide_targets(rest, t_tris, C, c_tris, guides):
    """(n, 3) positions of the ``guides``' template vertices registered onto their character
    regions (``register_hand``: from the centroids matched, twisted about the region's long
    axis), NaN elsewhere; metres."""
    out = np.full(rest.shape, np.nan)
    t_nor, c_nor = vertex_normals(rest, t_tris), vertex_normals(C, c_tris)
    for tids, cids in guides:
        tids, cids = np.asarray(tids, dtype=np.int64), np.asarray(cids, dtype=np.int64)
        if len(tids) < 20 or len(cids) < 20:
            continue
        ts, cs = tids[:: max(1, len(tids) // 2000)], cids[:: max(1, len(cids) // 3000)]
        P, Q = rest[ts], C[cs]
        _, vec = np.linalg.eigh(np.cov((P - P.mean(0)).T))
        sc, R, t, _ = register_hand(P, t_nor[ts], Q, c_nor[cs], Q.mean(0), vec[:, -1],
                                    start=(1.0, np.eye(3), Q.mean(0) - P.mean(0)))
        out[tids] = sc * rest[tids] @ R.T + t
    return out


def _register_hands(G, hands, weights, parents, rest, C, t_tris, c_tris, joints):
    """The pre-pose's bone transforms (b, 3, 4) with each hand's subtree (``hands``: bone
    indices) moved by ``register_hand`` of the skinned template's hand onto the character's
    (her vertices nearest the skinned template's hand), twisted about the line from the
    hand's joint (``joints`` (b, 3): the character's heads) to the hand's centre; and the
    similarities {bone: (s, R, t)}. A hand's twist along a one-child bone is not in the
    joints (a Mixamo rig: 46 degrees off on the T-pose fat female; 14 from her shape): the fit
    then registered her fingers one finger off (docs/topology.md)."""
    from .shape_prepose import _subtree

    G = np.array(G)
    skinned = _apply(_blend(weights, G), rest)
    nearest = cKDTree(skinned).query(C)[1]
    t_normals = vertex_normals(skinned, t_tris)
    c_normals = vertex_normals(C, c_tris)
    fixes = {}
    for j in hands:
        inside = _subtree(parents, j)
        hand = np.asarray(weights[:, inside].sum(1)).ravel() > 0.5
        region = hand[nearest]
        if hand.sum() < 20 or region.sum() < 20:
            continue
        ids, cids = np.flatnonzero(hand), np.flatnonzero(region)
        ids, cids = ids[:: max(1, len(ids) // 2000)], cids[:: max(1, len(cids) // 3000)]
        wrist = np.asarray(joints[j], dtype=np.float64)
        s, R, t, _ = register_hand(skinned[ids], t_normals[ids], C[cids], c_normals[cids], wrist,
                                   skinned[ids].mean(0) - wrist)
        fixes[int(j)] = (s, R, t)
        M = s * R
        G[inside, :, :3] = np.einsum("ij,bjk->bik", M, G[inside, :, :3])
        G[inside, :, 3] = G[inside, :, 3] @ M.T + t
    return G, fixes


def _fit_in_template_pose(T0, template_polygons, labels, C, character_polygons, settings, heads, tl, cl, rest,
                          weights, parents, on_stage, should_stop, progress, t0, c0, hands=()):
    """``fit_template`` with ``prepose_space="template"``: the character (in another pose)
    unposed by linear blending into the template's pose (its skin weights: the template's
    at the nearest point of the skinned pre-pose; each bone turned back by its pre-pose
    rotation about the character's own joint), the template fitted onto that as onto a
    character in its own pose (the joints as landmarks), then each fitted vertex taken back
    through the inverse of the unposing interpolated at its nearest point of the unposed
    character (``FitResult.prepose``: those inverses, so ``unpose`` gives the fit in the
    template's pose). hands: see ``fit_template``."""
    from .shape_prepose import _subtree

    n = len(T0)
    G = prepose_transforms(parents, tl, cl)                    # aligned template -> character
    Rb = G[:, :, :3]
    joints = character_joints_in_template_pose(parents, Rb, cl)
    # character pose -> template pose, per bone: x -> R^T (x - c) + c_A
    U = np.concatenate([np.transpose(Rb, (0, 2, 1)),
                        (joints - np.einsum("bji,bj->bi", Rb, cl))[:, :, None]], axis=2)
    c_tris = triangulate(character_polygons)
    t_tris = triangulate(template_polygons)
    if len(hands):
        # each hand registered on the character's: its bones' pre-pose moved by a similarity,
        # the unposing of those bones undoing it first, their joints where it puts hers
        G, fixes = _register_hands(G, hands, weights, parents, rest, C, t_tris, c_tris, cl)
        for j, (sc, Rc, tc) in fixes.items():
            inside = np.flatnonzero(_subtree(parents, j))
            Mi = Rc.T / sc                                     # the similarity's inverse: x -> Mi (x - tc)
            U[inside, :, 3] = U[inside, :, 3] - np.einsum("bij,j->bi", U[inside, :, :3] @ Mi, tc)
            U[inside, :, :3] = U[inside, :, :3] @ Mi
            joints[inside] = _apply(U[inside], cl[inside])
    skinned = _apply(_blend(weights, G), rest)                 # the template skinned onto the character
    Wc = _surface_matrix(C, skinned, t_tris) @ weights        # character skin weights (m, b)
    Uc = _blend(Wc, U)
    unposed = _apply(Uc, C)
    # each hand of the template registered onto her unposed hand guides the stiff stages
    # (from 65 mm away, matched on nearest points, the fingers landed one finger off)
    guides = []
    for j in hands:
        inside = _subtree(parents, j)
        guides.append((np.flatnonzero(np.asarray(weights[:, inside].sum(1)).ravel() > 0.5),
                       np.flatnonzero(np.asarray(Wc[:, inside].sum(1)).ravel() > 0.5)))
    inner = fit_template(T0, template_polygons, labels, unposed, character_polygons, settings,
                         template_landmarks=heads, character_landmarks=joints, on_stage=on_stage,
                         should_stop=should_stop, progress=progress, guides=guides)
    # back into the character's pose: the inverse of the unposing where each vertex sits
    back = _invert(np.asarray(_surface_matrix(inner.vertices, unposed, c_tris) @ Uc.reshape(len(C), 12))
                   .reshape(n, 3, 4))
    # where the unposing folded the character (linear blending near the shoulders is not
    # inverted by linear blending) the way back misses the surface: a short soft ICP in the
    # character's pose from there
    polish = fit_template(T0, template_polygons, labels, C, character_polygons,
                          dataclasses.replace(settings, stiffness=settings.polish_stiffness,
                                              max_distance=settings.min_distance / np.ptp(C[:, 2])),
                          should_stop=should_stop, start=_apply(back, inner.vertices))
    vertices = polish.vertices
    back = _relative_transforms(back, inner.vertices, vertices)
    return FitResult(vertices=vertices, character_labels=polish.character_labels,
                     alignment=inner.alignment, stages=inner.stages + polish.stages, prepose=back,
                     seconds=time.perf_counter() - t0, cpu_seconds=time.process_time() - c0)


def correspondence_error(fitted, template_polygons, original, character):
    """Per character vertex (metres): distance between the vertex and the point of the
    fitted template with the barycentric coordinates of the vertex's projection on
    ``original`` (the character's own mesh in the template's topology, when known:
    the remeshed fixtures). Measures sliding as well as surface distance."""
    tris = triangulate(template_polygons)
    O = np.asarray(original, dtype=np.float64)
    hit, loc, _, tri, _ = _nearest(_tree(O, tris), np.asarray(character, dtype=np.float64), 1e9)
    tv = tris[tri]
    bary = barycentric(loc, O[tv[:, 0]], O[tv[:, 1]], O[tv[:, 2]])
    F = np.asarray(fitted, dtype=np.float64)
    point = np.einsum("kc,kcj->kj", bary, F[tv])
    return np.linalg.norm(point - np.asarray(character, dtype=np.float64), axis=1)
