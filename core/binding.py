# SPDX-License-Identifier: GPL-3.0-or-later
"""Bind a character's own vertices to a fitted template and drive them with it.

What Blender's Surface Deform stores, vectorised: every character vertex p is bound to
its nearest template triangle (a, b, c) with the barycentric coordinates w of the
nearest point q = w . (a, b, c), and the offset d = p - q expressed in a local frame
at q: (t, s, nrm), nrm the barycentric interpolation of the template's vertex
normals (normalised), t the triangle's first edge made orthogonal to nrm, s = nrm x t.
On a deformed template the same coordinates give p' = q' + F'^T (F d).

A character vertex farther than ``max_distance`` from the template (hair, loose
clothing, accessories) is not bound to a triangle: it follows the rigid motion of
its nearest part (least-squares rotation and translation of that part's template
vertices, Kabsch). ``Binding.far`` marks them; ``evaluate`` reports nothing, the
caller says how many (``Binding.far_count``).

Each character vertex also gets the part label of the template vertex with the
largest barycentric weight: the part labels carried through the binding (for
measuring penetration, contacts and volumes on the character's own mesh).

Units: metres. No bpy; numpy, scipy and mathutils' BVHTree.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .errors import TransferError
from .inside import bvh_class
from .mesh import cross, triangulate, vertex_normals

MM = 1000.0


class BindingError(TransferError):
    """The binding does not fit the meshes it is evaluated on."""


@dataclass
class Binding:
    """triangles (m, 3) template vertex ids per character vertex; weights (m, 3)
    barycentric; offsets (m, 3) local-frame offsets (t, s, nrm), metres; labels (m,)
    part id; far (m,) bool, vertices following their part rigidly; far_points (k, 3)
    their rest positions; template_triangles (t, 3) of the template; template_rest
    (n, 3) the fitted template the binding was made on; template_labels (n,)."""

    triangles: np.ndarray
    weights: np.ndarray
    offsets: np.ndarray
    labels: np.ndarray
    far: np.ndarray
    far_points: np.ndarray
    template_triangles: np.ndarray
    template_rest: np.ndarray
    template_labels: np.ndarray
    _operators: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_vertices(self):
        return len(self.labels)

    @property
    def far_count(self):
        return int(self.far.sum())


def _frames(vertices, normals, tris, weights):
    """(m, 3) nearest points and (m, 3, 3) local frames (rows t, s, nrm)."""
    a, b, c = vertices[tris[:, 0]], vertices[tris[:, 1]], vertices[tris[:, 2]]
    q = weights[:, 0:1] * a + weights[:, 1:2] * b + weights[:, 2:3] * c
    nrm = (weights[:, 0:1] * normals[tris[:, 0]] + weights[:, 1:2] * normals[tris[:, 1]]
           + weights[:, 2:3] * normals[tris[:, 2]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    e = b - a
    tan = e - np.einsum("ij,ij->i", e, nrm)[:, None] * nrm
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
    return q, np.stack([tan, cross(nrm, tan), nrm], axis=1)


def bind(character_rest, template_fitted, template_polygons, template_labels,
         max_distance: float = 0.03) -> Binding:
    """Bind character vertices (m, 3) to the fitted template (n, 3) and its polygons.
    ``template_labels`` (n,) part ids; ``max_distance`` metres: farther vertices
    follow their nearest part rigidly."""
    P = np.asarray(character_rest, dtype=np.float64)
    V = np.asarray(template_fitted, dtype=np.float64)
    lab = np.asarray(template_labels, dtype=np.int64)
    tris = triangulate(template_polygons)
    if lab.shape != (len(V),):
        raise BindingError(f"template has {len(V)} vertices but {lab.size} labels")
    tree = bvh_class().FromPolygons(V.tolist(), tris.tolist(), all_triangles=True)
    m = len(P)
    idx = np.empty(m, dtype=np.int64)
    loc = np.empty((m, 3))
    dist = np.empty(m)
    fn = tree.find_nearest
    for i, p in enumerate(P.tolist()):
        r = fn(p)
        loc[i], idx[i], dist[i] = r[0], r[2], r[3]
    from .template_fit import barycentric
    tv = tris[idx]
    w = barycentric(loc, V[tv[:, 0]], V[tv[:, 1]], V[tv[:, 2]])
    w = np.clip(w, 0.0, None)
    w /= np.maximum(w.sum(1, keepdims=True), 1e-12)
    q, F = _frames(V, vertex_normals(V, tris), tv, w)
    offsets = np.einsum("mij,mj->mi", F, P - q)
    labels = lab[tv[np.arange(m), np.argmax(w, axis=1)]]
    far = dist > max_distance
    return Binding(triangles=tv, weights=w, offsets=offsets, labels=labels, far=far,
                   far_points=P[far].copy(), template_triangles=tris, template_rest=V.copy(),
                   template_labels=lab)


def _part_motions(rest, posed, labels, parts):
    """Least-squares rigid motion (R (3, 3), t (3,)) of each listed part's vertices."""
    out = {}
    for p in parts:
        sel = labels == p
        A, B = rest[sel], posed[sel]
        ca, cb = A.mean(0), B.mean(0)
        U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
        d = np.sign(np.linalg.det(Vt.T @ U.T))
        R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
        out[int(p)] = (R, cb - R @ ca)
    return out


def _operators(binding: Binding):
    """Sparse (m, n) barycentric and first-edge matrices (built once per binding)."""
    ops = binding._operators
    if not ops:
        m, n = binding.n_vertices, len(binding.template_rest)
        rows = np.repeat(np.arange(m), 3)
        ops["W"] = sp.csr_matrix((binding.weights.ravel(), (rows, binding.triangles.ravel())), shape=(m, n))
        rows2 = np.repeat(np.arange(m), 2)
        ops["E"] = sp.csr_matrix((np.tile([-1.0, 1.0], m), (rows2, binding.triangles[:, :2].ravel())),
                                 shape=(m, n))
    return ops


def evaluate(binding: Binding, template_posed) -> np.ndarray:
    """Character vertices (m, 3) for a deformed template (n, 3), metres."""
    V = np.asarray(template_posed, dtype=np.float64)
    if V.shape != binding.template_rest.shape:
        raise BindingError(f"the binding was made on a template of {len(binding.template_rest)} "
                           f"vertices, got {len(V)}")
    ops = _operators(binding)
    N = vertex_normals(V, binding.template_triangles)
    q = ops["W"] @ V
    nrm = ops["W"] @ N
    nrm /= np.maximum(np.sqrt(np.einsum("ij,ij->i", nrm, nrm)), 1e-12)[:, None]
    tan = ops["E"] @ V
    tan -= np.einsum("ij,ij->i", tan, nrm)[:, None] * nrm
    tan /= np.maximum(np.sqrt(np.einsum("ij,ij->i", tan, tan)), 1e-12)[:, None]
    o = binding.offsets
    out = q + o[:, 0:1] * tan + o[:, 1:2] * cross(nrm, tan) + o[:, 2:3] * nrm
    if binding.far.any():
        far_labels = binding.labels[binding.far]
        motions = _part_motions(binding.template_rest, V, binding.template_labels, np.unique(far_labels))
        pts = binding.far_points
        moved = np.empty_like(pts)
        for p, (R, t) in motions.items():
            sel = far_labels == p
            moved[sel] = pts[sel] @ R.T + t
        out[binding.far] = moved
    return out


def parts_of(binding: Binding, part_names):
    """Mapping part name -> character vertex indices (the labels carried through)."""
    return {name: np.flatnonzero(binding.labels == k) for k, name in enumerate(part_names)}


def _polygon_normals(P, polygons):
    """(m, 3) Newell normals (unnormalised, twice the area vector) of the polygons."""
    from .mesh import _polygon_arrays
    corners, starts, sizes = _polygon_arrays(polygons)
    poly = np.repeat(np.arange(len(sizes), dtype=np.int64), sizes)
    nxt = starts[poly] + (np.arange(len(corners)) - starts[poly] + 1) % sizes[poly]
    a, b = P[corners], P[corners[nxt]]
    c = cross(a, b)
    return np.stack([np.bincount(poly, weights=c[:, k], minlength=len(sizes)) for k in range(3)], axis=1)


def flipped_faces(character_polygons, character_rest, character_posed, binding: Binding,
                  template_posed, template_polygons=None) -> dict:
    """Character polygons whose normal (Newell's, as Blender shades the face) turned
    against the bound template normal: the face agreed with the interpolated template
    normals at its corners at rest and disagrees after the deformation. ``count``: all
    of them; ``template_flips``: the template's own polygons (``template_polygons``,
    else its triangles) that turned against their interpolated vertex normals (the
    solver's folds); ``introduced``: the character's
    flips none of whose corners is bound to a template triangle sharing a vertex with a
    template flip, i.e. the flips the binding introduced rather than carried through."""
    from .mesh import _polygon_arrays
    corners, starts, sizes = _polygon_arrays(character_polygons)
    poly = np.repeat(np.arange(len(sizes), dtype=np.int64), sizes)
    ttri = binding.template_triangles

    def side(P, V):
        P = np.asarray(P, dtype=np.float64)
        V = np.asarray(V, dtype=np.float64)
        fn = _polygon_normals(P, character_polygons)
        _, F = _frames(V, vertex_normals(V, ttri), binding.triangles, binding.weights)
        nrm = F[:, 2][corners]
        tn = np.stack([np.bincount(poly, weights=nrm[:, k], minlength=len(sizes)) for k in range(3)], axis=1)
        return np.einsum("ij,ij->i", fn, tn)

    tpolys = ttri if template_polygons is None else template_polygons
    tc, _, tsizes = _polygon_arrays(tpolys)
    tpoly = np.repeat(np.arange(len(tsizes), dtype=np.int64), tsizes)

    def template_side(V):
        V = np.asarray(V, dtype=np.float64)
        vn = vertex_normals(V, ttri)[tc]
        tn = np.stack([np.bincount(tpoly, weights=vn[:, k], minlength=len(tsizes)) for k in range(3)], axis=1)
        return np.einsum("ij,ij->i", _polygon_normals(V, tpolys), tn)

    flipped = (side(character_rest, binding.template_rest) > 0) & (side(character_posed, template_posed) <= 0)
    t_flip = (template_side(binding.template_rest) > 0) & (template_side(template_posed) <= 0)
    # a character vertex bound to a template triangle touching a flipped one moves with the fold
    fold = np.zeros(len(binding.template_rest), dtype=bool)
    fold[tc[t_flip[tpoly]]] = True
    bad_vertex = fold[binding.triangles].any(axis=1)
    carried = np.bincount(poly, weights=bad_vertex[corners].astype(float), minlength=len(sizes)) > 0
    return {"count": int(flipped.sum()), "introduced": int((flipped & ~carried).sum()),
            "template_flips": int(t_flip.sum())}
