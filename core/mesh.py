# SPDX-License-Identifier: GPL-3.0-or-later
"""Mesh primitives: triangulation, edges, uniform Laplacian, normals, local frames.

Coordinates are metres. Polygons are either an (m, k) int array or a list of int
sequences (n-gons). Triangles are fan-triangulated from each polygon's first corner.
"""

import numpy as np
import scipy.sparse as sp

from . import errors


def _polygon_arrays(polygons, role="polygons"):
    """Flatten polygons into (corners (c,) int64, starts (m,) int64, sizes (m,) int64).

    Raises InputTypeError (naming ``role``) unless polygons is an (m, k) integer array
    or a list/tuple (or 1-D object array) of integer index sequences."""
    if isinstance(polygons, np.ndarray) and polygons.dtype.kind != "O":
        if polygons.ndim != 2:
            raise errors.InputTypeError(
                f"{role}: an array of polygons must be (m, k) vertex indices, got shape {polygons.shape}")
        if polygons.dtype.kind not in "iu":
            raise errors.InputTypeError(f"{role}: vertex indices must be integers, got dtype {polygons.dtype}")
        arr = np.asarray(polygons, dtype=np.int64)
        m, k = arr.shape
        return arr.reshape(-1), np.arange(m, dtype=np.int64) * k, np.full(m, k, dtype=np.int64)
    if not isinstance(polygons, (list, tuple, np.ndarray)):
        raise errors.InputTypeError(
            f"{role}: expected an (m, k) integer array or a list of vertex index sequences, "
            f"got {type(polygons).__name__ if polygons is not None else 'None'}")
    polys = []
    for i, p in enumerate(polygons):
        if p is None or isinstance(p, (str, bytes, set, frozenset, dict)):
            raise errors.InputTypeError(
                f"{role}[{i}]: expected a sequence of vertex indices, got {type(p).__name__}")
        try:
            a = np.asarray(p)
        except (TypeError, ValueError) as exc:
            raise errors.InputTypeError(f"{role}[{i}]: not a sequence of vertex indices ({exc})") from None
        if a.ndim != 1 or (a.size and a.dtype.kind not in "iu"):
            raise errors.InputTypeError(
                f"{role}[{i}]: expected a flat sequence of integer vertex indices, got {a.tolist()!r:.60}")
        polys.append(a.astype(np.int64, copy=False))
    sizes = np.array([len(p) for p in polys], dtype=np.int64)
    corners = np.concatenate(polys) if polys else np.zeros(0, dtype=np.int64)
    starts = np.zeros(len(polys), dtype=np.int64)
    if len(polys):
        starts[1:] = np.cumsum(sizes)[:-1]
    return corners, starts, sizes


def cross(a, b):
    """Row-wise cross product of (k, 3) arrays (np.cross is slow on small rows)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def triangulate(polygons, return_index=False):
    """Fan-triangulate polygons: (t, 3) int64; with return_index also (t,) polygon index."""
    corners, starts, sizes = _polygon_arrays(polygons)
    ntri = np.maximum(sizes - 2, 0)
    poly = np.repeat(np.arange(len(sizes), dtype=np.int64), ntri)
    # position of the triangle within its polygon: 0 .. size-3
    first = np.zeros(len(sizes), dtype=np.int64)
    if len(sizes):
        first[1:] = np.cumsum(ntri)[:-1]
    local = np.arange(len(poly), dtype=np.int64) - first[poly]
    base = starts[poly]
    tris = np.stack([corners[base], corners[base + local + 1], corners[base + local + 2]], axis=1)
    if return_index:
        return tris, poly
    return tris


def polygon_half_edges(polygons):
    """Directed polygon edges (a -> b) in corner order, (c, 2) int64 (no triangulation diagonals)."""
    corners, starts, sizes = _polygon_arrays(polygons)
    poly = np.repeat(np.arange(len(sizes), dtype=np.int64), sizes)
    pos = np.arange(len(corners), dtype=np.int64) - starts[poly]
    nxt = starts[poly] + (pos + 1) % sizes[poly]
    return np.stack([corners, corners[nxt]], axis=1)


def unique_edges(polygons):
    """Undirected polygon edges, (e, 2) int64 with e[:, 0] < e[:, 1], sorted, unique."""
    he = polygon_half_edges(polygons)
    e = np.sort(he, axis=1)
    e = e[e[:, 0] != e[:, 1]]
    return np.unique(e, axis=0)


def uniform_laplacian(n, polygons):
    """Uniform Laplacian over polygon edges: (L @ V)[i] = mean(neighbours of i) - V[i].

    Returns an (n, n) scipy.sparse.csr_matrix. Isolated vertices get a zero row.
    """
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 0:
        raise errors.InputTypeError(f"n: expected a vertex count (an integer >= 0), got {n!r}")
    e = unique_edges(polygons)
    if e.size and e.max() >= n:
        raise errors.PolygonMismatch(f"polygons index vertex {int(e.max())}, but n is {n}")
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    deg = np.bincount(rows, minlength=n).astype(np.float64)
    inv = np.zeros(n)
    inv[deg > 0] = 1.0 / deg[deg > 0]
    A = sp.csr_matrix((inv[rows], (rows, cols)), shape=(n, n))
    diag = -(deg > 0).astype(np.float64)
    return (A + sp.diags(diag)).tocsr()


def face_normals(vertices, triangles, normalize=True):
    """Per-triangle normals; unnormalized they are 2 * area * unit normal."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    fn = _face_normals(v, np.ascontiguousarray(t.T))
    if normalize:
        ln = np.linalg.norm(fn, axis=1, keepdims=True)
        fn = fn / np.where(ln > 0, ln, 1.0)
    return fn


def _face_normals(v, corners):
    """(t, 3) unnormalized face normals of v (n, 3) float64, corners (3, t): the corner
    coordinates gathered one coordinate at a time from contiguous columns (about twice as
    fast as gathering (t, 3, 3) rows); the same operations as ``cross(b - a, c - a)``."""
    c = np.ascontiguousarray(v.T)
    (ax, bx, cx), (ay, by, cy), (az, bz, cz) = ([col[k] for k in corners] for col in c)
    ex, ey, ez = bx - ax, by - ay, bz - az
    gx, gy, gz = cx - ax, cy - ay, cz - az
    fn = np.empty((corners.shape[1], 3))
    fn[:, 0] = ey * gz - ez * gy
    fn[:, 1] = ez * gx - ex * gz
    fn[:, 2] = ex * gy - ey * gx
    return fn


class _Incidence:
    """The topology-only part of the vertex normals of one triangle array (n vertices):
    the corners as (3, t) rows, and the (3n, t) 0/1 matrix whose block j sums the
    triangles at corner j of each vertex. Its rows list the triangles in increasing order,
    so a product adds them in the order ``np.bincount`` does: the same sums bit for bit."""

    def __init__(self, t, n):
        self.t = t.copy()
        self.n = n
        self.corners = np.ascontiguousarray(t.T)
        # out-of-range triangles take the plain path (and its errors)
        self.valid = not t.size or (t.min() >= 0 and t.max() < n)
        if self.valid:
            nt = len(t)
            rows = (self.corners + (np.arange(3, dtype=np.int64) * n)[:, None]).reshape(-1)
            self.blocks = sp.csr_matrix((np.ones(3 * nt), (rows, np.tile(np.arange(nt), 3))),
                                        shape=(3 * n, nt))
            self.blocks.sort_indices()

    def corner_sums(self, w):
        """(n, ...) the per-vertex sums of per-triangle values w (t, ...): corner 0's sum,
        plus corner 1's, plus corner 2's (the order ``sum(np.bincount(...))`` adds them)."""
        n = self.n
        s = self.blocks @ w
        return (s[:n] + s[n:2 * n]) + s[2 * n:]


# the last few triangle arrays' incidences (a solve uses one or two topologies): checking
# the triangles against a kept copy costs ~0.05 ms, building an incidence ~5 ms
_INCIDENCES = []


def _incidence(t, n):
    for inc in _INCIDENCES:
        if inc.n == n and inc.t.shape == t.shape and np.array_equal(inc.t, t):
            return inc
    inc = _Incidence(t, n)
    _INCIDENCES.insert(0, inc)
    del _INCIDENCES[4:]
    return inc


# the last vertex normals computed, with a copy of their vertices: a solve asks twice for
# the normals of the same vertices (the shape term's frames and the volume term's areas)
_LAST_NORMALS = [None]


def vertex_normals(vertices, triangles, return_area=False):
    """Area-weighted unit vertex normals (n, 3); outward for a consistently
    oriented (counter-clockwise seen from outside) closed mesh.

    With return_area also the (n,) vertex area in m^2 (a third of the adjacent
    triangle areas), used to turn a volume change into a normal displacement.
    The last call's answer is kept with a copy of its input and returned (copied) when the
    same vertices and triangles come again.
    """
    from .inputs import shaped

    v = np.asarray(shaped("vertices", vertices, 3, "iuf", "coordinates"), dtype=np.float64)
    t = np.asarray(shaped("triangles", triangles, 3, "iu", "vertex index triples"), dtype=np.int64)
    inc = _incidence(t, len(v))
    if not inc.valid:
        return _plain_vertex_normals(v, t, return_area)
    last = _LAST_NORMALS[0]
    if last is not None and last[0] is inc and np.array_equal(last[1], v):
        normals, fn = last[2], last[3]
    else:
        normals, fn = _vertex_normals(v, inc)
        _LAST_NORMALS[0] = (inc, v.copy(), normals, fn)
    if return_area:
        w = 0.5 * np.sqrt(np.einsum("ij,ij->i", fn, fn))
        return normals.copy(), inc.corner_sums(w) / 3.0
    return normals.copy()


def _vertex_normals(v, inc):
    """(unit vertex normals (n, 3), unnormalized face normals (t, 3)) of v (n, 3) float64."""
    fn = _face_normals(v, inc.corners)
    acc = inc.corner_sums(fn)
    x, y, z = acc[:, 0], acc[:, 1], acc[:, 2]
    ln = np.sqrt((x * x + y * y) + z * z)[:, None]   # as np.linalg.norm(acc, axis=1), bit for bit
    return acc / np.where(ln > 0, ln, 1.0), fn


def _plain_vertex_normals(v, t, return_area):
    """``vertex_normals`` by np.bincount (the reference the fast path equals bit for bit;
    also the path of triangles indexing outside the vertices, for its errors)."""
    n = len(v)
    fn = face_normals(v, t, normalize=False)
    acc = np.empty((n, 3))
    corners = [np.ascontiguousarray(t[:, j]) for j in range(3)]
    for c in range(3):
        w = np.ascontiguousarray(fn[:, c])
        acc[:, c] = sum(np.bincount(k, weights=w, minlength=n) for k in corners)
    ln = np.linalg.norm(acc, axis=1, keepdims=True)
    normals = acc / np.where(ln > 0, ln, 1.0)
    if return_area:
        w = 0.5 * np.sqrt(np.einsum("ij,ij->i", fn, fn))
        area = sum(np.bincount(k, weights=w, minlength=n) for k in corners) / 3.0
        return normals, area
    return normals


def frame_anchors(n, polygons):
    """For each vertex, a fixed neighbour (the smallest-index polygon neighbour); -1 if isolated."""
    e = unique_edges(polygons)
    anchors = np.full(n, -1, dtype=np.int64)
    # the edges are sorted by (a, b): for each a, its first b is its smallest neighbour > a;
    # use the smallest neighbour overall, taken from both directions
    both = np.concatenate([e, e[:, ::-1]])
    order = np.lexsort((both[:, 1], both[:, 0]))
    both = both[order]
    first = np.ones(len(both), dtype=bool)
    first[1:] = both[1:, 0] != both[:-1, 0]
    anchors[both[first, 0]] = both[first, 1]
    return anchors


def local_frames(vertices, triangles, anchors, normals=None):
    """Per-vertex orthonormal frames (n, 3, 3); rows are f1 = unit normal, f2 = the
    projection of the fixed neighbour anchors[i] on the tangent plane (normalized),
    f3 = f1 x f2. Where the projection vanishes, f2 falls back to a fixed tangent.

    Computed one coordinate at a time over contiguous columns: the same operations, in the
    same order, as the row-wise form (d - (d . f1) f1, np.linalg.norm, np.cross), bit for
    bit, in about half the time.
    """
    from .inputs import integer_array, shaped

    v = np.asarray(shaped("vertices", vertices, 3, "iuf", "coordinates"), dtype=np.float64)
    f1 = vertex_normals(v, triangles) if normals is None else normals
    anchors = integer_array("anchors", anchors)
    if anchors.shape != (len(v),):
        raise errors.InputTypeError(f"anchors: expected ({len(v)},) vertex indices, got shape {anchors.shape}")
    n = len(v)
    idx = np.where(anchors >= 0, anchors, np.arange(n))
    c = np.ascontiguousarray(v.T)
    N = np.ascontiguousarray(np.asarray(f1, dtype=np.float64).T)
    nx, ny, nz = N
    dx, dy, dz = (col[idx] - col for col in c)
    # np.sum(d * f1, axis=1) adds the three products left to right
    s = (dx * nx + dy * ny) + dz * nz
    tx, ty, tz = dx - s * nx, dy - s * ny, dz - s * nz
    ln = np.sqrt((tx * tx + ty * ty) + tz * tz)
    bad = ln < 1e-12
    if np.any(bad):
        # fixed fallback tangent: the world axis least aligned with the normal
        fb = np.asarray(f1, dtype=np.float64)[bad]
        axis = np.eye(3)[np.argmin(np.abs(fb), axis=1)]
        alt = axis - np.sum(axis * fb, axis=1, keepdims=True) * fb
        tx[bad], ty[bad], tz[bad] = alt[:, 0], alt[:, 1], alt[:, 2]
        ln[bad] = np.linalg.norm(alt, axis=1)
    ln = np.where(ln > 0, ln, 1.0)
    tx, ty, tz = tx / ln, ty / ln, tz / ln
    F = np.empty((n, 3, 3))
    F[:, 0] = f1
    F[:, 1, 0], F[:, 1, 1], F[:, 1, 2] = tx, ty, tz
    # f3 = cross(f1, f2)
    F[:, 2, 0] = ny * tz - nz * ty
    F[:, 2, 1] = nz * tx - nx * tz
    F[:, 2, 2] = nx * ty - ny * tx
    return F


def closest_points_on_triangles(points, a, b, c):
    """(k, 3) closest point of each point on its triangle (a, b, c) (all (k, 3), metres),
    in float64 (Ericson's Voronoi regions: a vertex, an edge or the interior).

    mathutils' BVHTree stores float32 coordinates, so its ``find_nearest`` locations are
    off by ~1e-7 m on a body 1-2 m from the origin, differently for every tiny change of
    the input: the solver re-projects onto the face it returns (``core.collision``).
    """
    P = np.asarray(points, dtype=np.float64)
    A, B, C = (np.asarray(x, dtype=np.float64) for x in (a, b, c))
    ab, ac = B - A, C - A
    ap, bp, cp = P - A, P - B, P - C

    def dot(u, v):
        return np.einsum("ij,ij->i", u, v)

    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    def ratio(num, den):
        return np.clip(num / np.where(den != 0, den, 1.0), 0.0, 1.0)[:, None]

    den = va + vb + vc
    Q = A + ab * ratio(vb, den) + ac * ratio(vc, den)          # interior
    # regions in reverse order of precedence: a later assignment wins; each region's
    # point is computed on its own rows only (elementwise: the same values)
    m = np.flatnonzero((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0))   # edge bc
    if m.size:
        e, f = d4[m] - d3[m], d5[m] - d6[m]
        Q[m] = B[m] + (C[m] - B[m]) * ratio(e, e + f)
    m = np.flatnonzero((vb <= 0) & (d2 >= 0) & (d6 <= 0))              # edge ac
    if m.size:
        Q[m] = A[m] + ac[m] * ratio(d2[m], d2[m] - d6[m])
    m = (d6 >= 0) & (d5 <= d6)                                   # vertex c
    Q[m] = C[m]
    m = np.flatnonzero((vc <= 0) & (d1 >= 0) & (d3 <= 0))              # edge ab
    if m.size:
        Q[m] = A[m] + ab[m] * ratio(d1[m], d1[m] - d3[m])
    m = (d3 >= 0) & (d4 <= d3)                                   # vertex b
    Q[m] = B[m]
    m = (d1 <= 0) & (d2 <= 0)                                    # vertex a
    Q[m] = A[m]
    return Q
