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

Each character vertex also gets a part label: given the character's polygons, that of
its nearest template vertex, then one majority vote over its neighbours
(``smooth_labels``) and every part made one piece (``clean_labels``); without them, that of
the bound triangle's corner of largest weight (the earlier rule): the part
labels carried through the binding (for measuring penetration, contacts and volumes on
the character's own mesh, and for ``core.settle``).

Units: metres. No bpy; numpy, scipy and mathutils' BVHTree.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .errors import TransferError
from .inside import bvh_class
from .mesh import cross, triangulate, unique_edges, vertex_normals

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


def _bound_normals(normals, tris, weights):
    """(m, 3) unit interpolated template normals at the bound points (``_frames``' nrm);
    tris, weights: (m, 3) arrays or lists of their three columns (contiguous: faster)."""
    if isinstance(tris, np.ndarray):
        tris, weights = [tris[:, j] for j in range(3)], [weights[:, j:j + 1] for j in range(3)]
    nrm = (weights[0] * normals[tris[0]] + weights[1] * normals[tris[1]]
           + weights[2] * normals[tris[2]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return nrm


def _frames(vertices, normals, tris, weights):
    """(m, 3) nearest points and (m, 3, 3) local frames (rows t, s, nrm)."""
    a, b, c = vertices[tris[:, 0]], vertices[tris[:, 1]], vertices[tris[:, 2]]
    q = weights[:, 0:1] * a + weights[:, 1:2] * b + weights[:, 2:3] * c
    nrm = _bound_normals(normals, tris, weights)
    e = b - a
    tan = e - np.einsum("ij,ij->i", e, nrm)[:, None] * nrm
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
    return q, np.stack([tan, cross(nrm, tan), nrm], axis=1)


def smooth_labels(labels, polygons, passes: int = 1):
    """Part labels (m,) after ``passes`` majority votes: each vertex takes the label most
    common among itself and its neighbours (ties to the lower part id). Straightens the
    zigzag seams a label transfer leaves on another triangulation."""
    lab = np.asarray(labels, dtype=np.int64).copy()
    n = len(lab)
    e = unique_edges(polygons)
    A = sp.csr_matrix((np.ones(2 * len(e)), (np.concatenate([e[:, 0], e[:, 1]]),
                                            np.concatenate([e[:, 1], e[:, 0]]))), shape=(n, n))
    A = A + sp.identity(n, format="csr")
    p = int(lab.max()) + 1
    for _ in range(passes):
        votes = A @ sp.csr_matrix((np.ones(n), (np.arange(n), lab)), shape=(n, p))
        lab = np.asarray(votes.argmax(axis=1)).ravel().astype(np.int64)
    return lab


def clean_labels(labels, polygons, passes: int = 5):
    """Part labels (m,) with every part one connected piece: each smaller piece of a part
    (``core.parts.part_islands``: carried labels leave a few, e.g. 23 vertices of the hips
    inside the belly of the decimated child) takes the label most of its neighbours outside
    it have. Returns a new array."""
    from .parts import part_islands
    lab = np.asarray(labels, dtype=np.int64).copy()
    n = len(lab)
    e = unique_edges(polygons)
    A = sp.csr_matrix((np.ones(2 * len(e)), (np.concatenate([e[:, 0], e[:, 1]]),
                                            np.concatenate([e[:, 1], e[:, 0]]))), shape=(n, n))
    p = int(lab.max()) + 1
    for _ in range(passes):
        islands = part_islands(polygons, lab, p)
        if not islands:
            break
        for q, pieces in islands.items():
            for piece in pieces[1:]:
                inside = np.zeros(n, dtype=bool)
                inside[piece] = True
                nb = np.unique(A[piece].indices)
                nb = nb[~inside[nb] & (lab[nb] != q)]
                if len(nb):
                    lab[piece] = np.bincount(lab[nb], minlength=p).argmax()
    return lab


def bind(character_rest, template_fitted, template_polygons, template_labels,
         max_distance: float = 0.03, character_polygons=None) -> Binding:
    """Bind character vertices (m, 3) to the fitted template (n, 3) and its polygons.
    ``template_labels`` (n,) part ids; ``max_distance`` metres: farther vertices
    follow their nearest part rigidly. With ``character_polygons`` the carried labels
    are cleaned so each part is one piece (``clean_labels``; a part layout of the
    character needs that)."""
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
    # the label of the nearest template vertex (the fit's rule), then with the character's
    # polygons one majority vote and one piece per part: the corner of largest weight gave
    # zigzag seams whose part closure changed the decimated child's hips by 6.9 % when
    # sitting, the nearest vertex alone the fat male's neck by 3.4 % (0.5-1.0 % with both)
    # (without the character's polygons: the corner of largest weight, as before)
    if character_polygons is not None:
        from scipy.spatial import cKDTree
        labels = lab[cKDTree(V).query(P)[1]]
        labels = clean_labels(smooth_labels(labels, character_polygons), character_polygons)
    else:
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


def on_template(binding: Binding, template_posed) -> np.ndarray:
    """(m, 3) the bound points themselves on a deformed template (n, 3): each character
    vertex at its barycentric point of its template triangle, without its offset."""
    V = np.asarray(template_posed, dtype=np.float64)
    if V.shape != binding.template_rest.shape:
        raise BindingError(f"the binding was made on a template of {len(binding.template_rest)} "
                           f"vertices, got {len(V)}")
    return _operators(binding)["W"] @ V


def parts_of(binding: Binding, part_names):
    """Mapping part name -> character vertex indices (the labels carried through)."""
    return {name: np.flatnonzero(binding.labels == k) for k, name in enumerate(part_names)}


def _size_groups(corners, starts, sizes):
    """Polygons grouped by corner count: [(polygon ids, [k contiguous (g,) arrays of their
    corner vertices, in corner order])]."""
    out = []
    for k in np.unique(sizes):
        f = np.flatnonzero(sizes == k)
        slots = corners[starts[f][:, None] + np.arange(k)]
        out.append((f, [np.ascontiguousarray(slots[:, j]) for j in range(k)]))
    return out


def _group_sums(groups, count, per_vertex=None, P=None):
    """(count, 3) per polygon: the sum of ``per_vertex`` (n, 3) values at its corners or (``P``
    (n, 3) positions) of its Newell terms P_i x P_i+1. Each polygon's terms are added one
    after the other in corner order, as a bincount over its corners adds them (``FlipCheck._sum``):
    the same sums bit for bit, several times faster. (Computed on contiguous coordinate
    columns, each product and difference of ``mesh.cross`` in its order: strided (k, 3)
    columns made the Newell sums 3x slower at 53k polygons.)"""
    out = np.empty((count, 3))
    src = np.asarray(P if P is not None else per_vertex, dtype=np.float64)
    xyz = [np.ascontiguousarray(src[:, k]) for k in range(3)]
    for f, cols in groups:
        X = [[np.take(xyz[k], c) for k in range(3)] for c in cols]
        if P is not None:
            terms = []
            for j in range(len(X)):
                (a0, a1, a2), (b0, b1, b2) = X[j], X[(j + 1) % len(X)]
                terms.append((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0))
        else:
            terms = X
        s = terms[0]
        for t in terms[1:]:
            s = [s[k] + t[k] for k in range(3)]
        for k in range(3):
            out[f, k] = s[k]
    return out


class FlipCheck:
    """Flipped faces of one character bound to a template, with everything that does not
    depend on the pose computed once (the polygon arrays, the rest orientations).

    ``check(character_posed, template_posed)`` returns, per character polygon, (f,) bool
    arrays ``flipped`` (the face's Newell normal, as Blender shades it, agreed with the
    interpolated template normals at its corners at rest and disagrees after the
    deformation) and ``carried`` (a corner is bound to a template triangle sharing a
    vertex with one of the template's own flipped polygons, ``template_polygons`` else
    its triangles: the solver's fold, carried through), and the (t,) bool mask of the
    template's flipped polygons."""

    def __init__(self, binding: Binding, character_polygons, character_rest, template_polygons=None):
        from .mesh import _polygon_arrays
        self.binding = binding
        self.corners, self.starts, self.sizes = _polygon_arrays(character_polygons)
        self.poly = np.repeat(np.arange(len(self.sizes), dtype=np.int64), self.sizes)
        local = np.arange(len(self.corners)) - self.starts[self.poly]
        self.next = self.corners[self.starts[self.poly] + (local + 1) % self.sizes[self.poly]]
        self.prev = self.corners[self.starts[self.poly] + (local - 1) % self.sizes[self.poly]]
        ttri = binding.template_triangles
        tpolys = ttri if template_polygons is None else template_polygons
        self.tc, tstarts, self.tsizes = _polygon_arrays(tpolys)
        self.tpoly = np.repeat(np.arange(len(self.tsizes), dtype=np.int64), self.tsizes)
        tn = tstarts[self.tpoly] + (np.arange(len(self.tc)) - tstarts[self.tpoly] + 1) % self.tsizes[self.tpoly]
        self.tnext = self.tc[tn]
        self.rest = np.asarray(character_rest, dtype=np.float64)
        self.rest_side = self._side(self.rest, binding.template_rest) > 0
        #: (f,) twice each polygon's rest area (the Newell vector's norm), square metres
        self.rest_area2 = np.linalg.norm(self.newell(character_rest), axis=1)
        self.rest_tside = self._template_side(binding.template_rest) > 0

    def _sum(self, values, poly, count):
        return np.stack([np.bincount(poly, weights=values[:, k], minlength=count) for k in range(3)], axis=1)

    def _groups(self):
        """The character's polygons grouped by corner count: [(polygon ids, k contiguous
        (g,) arrays of their corner vertices)], built on first use (for the sums below)."""
        groups = getattr(self, "_by_size", None)
        if groups is None:
            groups = self._by_size = _size_groups(self.corners, self.starts, self.sizes)
        return groups

    def _polygon_sums(self, per_vertex=None, P=None):
        """(f, 3) per polygon: the sum of ``per_vertex`` (n, 3) values at its corners or (``P``
        (n, 3) positions) of its Newell terms P_i x P_i+1 (``_group_sums``)."""
        return _group_sums(self._groups(), len(self.sizes), per_vertex, P)

    def newell(self, P, faces=None):
        """(f, 3) Newell vectors of the character's polygons (twice the area times the normal);
        ``faces``: only those polygons' ((k,) ids, in that order), the same values as the
        whole mesh's."""
        P = np.asarray(P, dtype=np.float64)
        if faces is None:
            return self._polygon_sums(P=P)
        faces = np.asarray(faces, dtype=np.int64)
        sizes = self.sizes[faces]
        first = np.cumsum(sizes) - sizes
        k = self.starts[faces].repeat(sizes) + np.arange(int(sizes.sum())) - first.repeat(sizes)
        local = np.repeat(np.arange(len(faces)), sizes)
        return self._sum(cross(P[self.corners[k]], P[self.next[k]]), local, len(faces))

    def reference(self, template_posed):
        """(f, 3) each character polygon's reference normal on a (deformed) template: the sum
        of the interpolated template normals at its corners' bound points (not unit)."""
        V = np.asarray(template_posed, dtype=np.float64)
        b = self.binding
        cols = getattr(self, "_bound_cols", None)
        if cols is None:
            cols = self._bound_cols = ([np.ascontiguousarray(b.triangles[:, j]) for j in range(3)],
                                       [np.ascontiguousarray(b.weights[:, j:j + 1]) for j in range(3)])
        return self._polygon_sums(per_vertex=_bound_normals(vertex_normals(V, b.template_triangles), *cols))

    def _side(self, P, V):
        return np.einsum("ij,ij->i", self.newell(P), self.reference(V))

    def _template_side(self, V):
        V = np.asarray(V, dtype=np.float64)
        groups = getattr(self, "_tgroups", None)
        if groups is None:
            tstarts = np.concatenate([[0], np.cumsum(self.tsizes)[:-1]]).astype(np.int64)
            groups = self._tgroups = _size_groups(self.tc, tstarts, self.tsizes)
        tn = _group_sums(groups, len(self.tsizes), per_vertex=vertex_normals(V, self.binding.template_triangles))
        fn = _group_sums(groups, len(self.tsizes), P=V)
        return np.einsum("ij,ij->i", fn, tn)

    def areas(self, P):
        """(f,) polygon areas, square metres (half the Newell vector's norm)."""
        P = np.asarray(P, dtype=np.float64)
        return 0.5 * np.linalg.norm(self._sum(cross(P[self.corners], P[self.next]), self.poly,
                                              len(self.sizes)), axis=1)

    def pose(self, template_posed):
        """The pose-dependent part that does not depend on the character's vertices, for a
        (deformed) template (n, 3): (reference (f, 3) normals, ``reference``; carried (f,)
        bool; template flipped (t,) bool), see the class docstring. Compute once per pose
        when checking several candidate character positions (``core.settle``)."""
        t_flip = self.rest_tside & (self._template_side(template_posed) <= 0)
        # a character vertex bound to a template triangle touching a flipped one moves with the fold
        fold = np.zeros(len(self.binding.template_rest), dtype=bool)
        fold[self.tc[t_flip[self.tpoly]]] = True
        bad_vertex = fold[self.binding.triangles].any(axis=1)
        carried = np.zeros(len(self.sizes), dtype=bool)
        for f, cols in self._groups():
            carried[f] = np.logical_or.reduce([bad_vertex[c] for c in cols])
        return self.reference(template_posed), carried, t_flip

    def __call__(self, character_posed, template_posed, pose=None):
        """(flipped, carried, template flipped); ``pose``: ``self.pose(template_posed)`` if
        already computed."""
        ref, carried, t_flip = self.pose(template_posed) if pose is None else pose
        flipped = self.rest_side & (np.einsum("ij,ij->i", self.newell(character_posed), ref) <= 0)
        return flipped, carried, t_flip

    def faces_of(self, vertex_mask):
        """(k,) ids of the polygons with a corner in ``vertex_mask`` ((n,) bool), ascending."""
        inc = getattr(self, "_vertex_faces", None)
        if inc is None:       # (n, f) vertex-polygon incidence, built on first use
            inc = self._vertex_faces = sp.csr_matrix(
                (np.ones(len(self.corners), dtype=bool), (self.corners, self.poly)),
                shape=(len(self.rest), len(self.sizes)))
        rows = np.flatnonzero(vertex_mask)
        return np.unique(inc[rows].indices) if len(rows) else np.zeros(0, dtype=np.int64)

    def update(self, character_posed, previous, flipped, pose):
        """``self(character_posed, ...)[0]`` for a character that differs from ``previous``
        ((n, 3), whose flipped mask is ``flipped``) in a few vertices: only the polygons
        around the vertices that changed are measured again (the same answer: a polygon's
        Newell vector depends on its corners only). ``pose``: ``self.pose(...)``."""
        P = np.asarray(character_posed, dtype=np.float64)
        faces = self.faces_of(np.any(P != previous, axis=1))
        out = np.array(flipped, dtype=bool)
        if len(faces):
            out[faces] = self.rest_side[faces] & (
                np.einsum("ij,ij->i", self.newell(P, faces), pose[0][faces]) <= 0)
        return out


def flip_mask(character_polygons, character_rest, character_posed, binding: Binding,
              template_posed, template_polygons=None):
    """``FlipCheck`` for one pose: (flipped, carried, template flipped), see there."""
    return FlipCheck(binding, character_polygons, character_rest, template_polygons)(character_posed,
                                                                                    template_posed)


def flipped_faces(character_polygons, character_rest, character_posed, binding: Binding,
                  template_posed, template_polygons=None) -> dict:
    """Character polygons whose normal (Newell's, as Blender shades the face) turned
    against the bound template normal (``flip_mask``). ``count``: all of them;
    ``template_flips``: the template's own polygons (``template_polygons``, else its
    triangles) that turned against their interpolated vertex normals (the solver's folds);
    ``introduced``: the character's flips none of whose corners is bound to a template
    triangle sharing a vertex with a template flip, i.e. the flips the binding introduced
    rather than carried through."""
    check = FlipCheck(binding, character_polygons, character_rest, template_polygons)
    flipped, carried, t_flip = check(character_posed, template_posed)
    intro = flipped & ~carried
    area = check.areas(character_posed)[intro]
    return {"count": int(flipped.sum()), "introduced": int(intro.sum()),
            "template_flips": int(t_flip.sum()),
            "introduced_max_area_mm2": float(area.max() * 1e6) if len(area) else 0.0,
            "introduced_area_mm2": float(area.sum() * 1e6)}


# --- the template's points on the character ------------------------------------------------

@dataclass
class SurfacePoints:
    """Points of a mesh's surface: (k, 3) vertex ids of a triangle and (k, 3) barycentric
    weights each; ``distance`` (k,) metres from the point they were found for."""

    triangles: np.ndarray
    weights: np.ndarray
    distance: np.ndarray

    def evaluate(self, vertices) -> np.ndarray:
        """(k, 3) positions of the points on the mesh's (deformed) vertices."""
        V = np.asarray(vertices, dtype=np.float64)
        return np.einsum("kc,kcj->kj", self.weights, V[self.triangles])


def surface_points(points, vertices, polygons) -> SurfacePoints:
    """The nearest point of the mesh (vertices, polygons) to each of ``points`` (k, 3):
    where a template vertex sits on the character's surface (with ``points`` the fitted
    template and the mesh the character's rest). On the posed character, ``evaluate``
    gives where that point went: the source's contact points on the character's own
    surface, independent of how far the character's nearest vertex is."""
    from .template_fit import _nearest, _tree, barycentric
    V = np.asarray(vertices, dtype=np.float64)
    tris = triangulate(polygons)
    _, loc, _, tri, dist = _nearest(_tree(V, tris), np.asarray(points, dtype=np.float64), 1e9)
    tv = tris[tri]
    w = np.clip(barycentric(loc, V[tv[:, 0]], V[tv[:, 1]], V[tv[:, 2]]), 0.0, None)
    w /= np.maximum(w.sum(1, keepdims=True), 1e-12)
    return SurfacePoints(triangles=tv, weights=w, distance=dist)
