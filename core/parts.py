# SPDX-License-Identifier: GPL-3.0-or-later
"""Body parts: face assignment, seams, closing fans, the part tree and joints.

Segmentation is per vertex, so faces on a seam have corners in two (or more)
parts. Each polygon is given to exactly one part: the part that owns most of its
corners; a tie goes to the part listed first in the ``parts`` mapping. Every
triangle of the (closed) mesh then belongs to exactly one part's patch, so the
boundary of a part's patch consists of half-edges whose twin lies in another
part's patch: the seams. They are chained into closed cycles (at a vertex where
the seam passes twice, the chain prefers to continue along the same neighbour).

Closure (docs/solver.md, "Per-part volume"): each part is closed by one fan per
seam loop with a neighbour, to the centroid of the loop's vertices (the paper's
definition). A cycle that borders one neighbour, up to runs of ``SHORT_RUN``
edges along third parts, is a loop; a cycle along several neighbours is closed by
those neighbours' loops, reversed. A fan triangle (b, a, c) for the boundary
half-edge a -> b pairs that edge with the opposite orientation, and consecutive
fan triangles share their spokes, so each closed part surface is watertight and
consistently oriented whenever the mesh is. Both sides of a seam use the same
fans, so they cancel and the part volumes sum to the whole body's volume. Seam
layouts without that structure (three parts along long seams) get one fan per
seam run plus chords, the chord polygons coned to shared apices
(``_run_closure``); ``PartLayout.extra["closure"]`` says which.

Mesh-boundary edges (no twin) and non-manifold edges are not closed: they are
counted per part in ``PartLayout.open_edges`` and rejected by validation.
"""

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from . import errors
from .mesh import triangulate


@dataclass
class PartLayout:
    """Part structure of one topology (independent of vertex positions).

    names: part names, in the order of the ``parts`` mapping; index = part id.
    root: index of the root part. label: (n,) part id per vertex.
    parent: (p,) parent part id, -1 for the root. order: part ids, root first,
    parents before children. depth: (p,) tree depth. children: per part, tuple of ids.
    members: per part, sorted vertex indices labelled with it.
    triangles: (t, 3) fan triangulation of the polygons; tri_part: (t,) owner part.
    loop_part, loop_neighbor: (l,) part closed by each seam loop and the part on
    the other side (-1: an apex of junction polygons). loops: per loop its (k,)
    vertices (a cycle; a shared apex: the vertex set it averages). fan: (f, 3) int, rows (b, a, loop) for each seam
    half-edge a -> b; the closing triangle is (b, a, centroid of loop).
    centroid_matrix: (l, n) sparse; rows average each loop's vertices.
    caps: (0, 4) int (kept for compatibility: junction polygons are fans to an apex loop now).
    joint_matrix: (p, n) sparse; rows give each part's joint (centroid of the seam
    with its parent; the root: centroid of its own vertices).
    adjacent: (p, p) bool, parts sharing a seam. subtree: (p, p) bool,
    subtree[q, r] = r is q or a descendant of q.
    open_edges: (p,) count of a part's boundary edges that no seam closes.
    n_vertices: vertex count.
    """

    names: tuple
    root: int
    label: np.ndarray
    parent: np.ndarray
    order: np.ndarray
    depth: np.ndarray
    children: tuple
    members: tuple
    triangles: np.ndarray
    tri_part: np.ndarray
    loop_part: np.ndarray
    loop_neighbor: np.ndarray
    loops: tuple
    fan: np.ndarray
    centroid_matrix: object
    joint_matrix: object
    adjacent: np.ndarray
    subtree: np.ndarray
    open_edges: np.ndarray
    n_vertices: int
    caps: np.ndarray = None
    extra: dict = field(default_factory=dict)

    @property
    def n_parts(self):
        return len(self.names)

    def index(self, name):
        """Part id of a part name (PartTreeError if unknown)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise errors.PartTreeError(
                f"unknown part {name!r}; the {len(self.names)} parts are {', '.join(self.names)}") from None


def labels_from_parts(n, parts):
    """(names tuple, (n,) label) from a mapping part name -> vertex indices.

    Raises PartAssignmentError for a vertex in no part or in two, or an index out
    of range; EmptyPartError for a part without vertices.
    """
    names = tuple(parts.keys())
    label = np.full(n, -1, dtype=np.int64)
    count = np.zeros(n, dtype=np.int64)
    for k, name in enumerate(names):
        idx = np.asarray(parts[name], dtype=np.int64).reshape(-1)
        if idx.size == 0:
            raise errors.EmptyPartError(f"part {name!r} has no vertices")
        if idx.min() < 0 or idx.max() >= n:
            raise errors.PartAssignmentError(
                f"part {name!r} has vertex indices outside 0..{n - 1} (min {idx.min()}, max {idx.max()})")
        idx = np.unique(idx)
        count[idx] += 1
        label[idx] = k
    none = np.flatnonzero(count == 0)
    if none.size:
        raise errors.PartAssignmentError(
            f"{none.size} of {n} vertices are in no part (first: {none[:5].tolist()})")
    many = np.flatnonzero(count > 1)
    if many.size:
        raise errors.PartAssignmentError(
            f"{many.size} of {n} vertices are in more than one part (first: {many[:5].tolist()})")
    return names, label


def part_islands(polygons, label, n_parts=None):
    """The connected pieces of each part: {part id: [vertex index arrays, largest first]}
    for the parts made of more than one piece (an empty dict when every part is one piece).

    Two vertices of a part are connected when they share a polygon (any two corners:
    a part touching itself only across a quad's diagonal is still one piece) and
    pieces are the transitive closure of that, restricted to the part's vertices.
    label: (n,) part id per vertex (-1: none, ignored).
    """
    from scipy.sparse.csgraph import connected_components
    from .mesh import _polygon_arrays

    label = np.asarray(label, dtype=np.int64)
    n = len(label)
    p = int(label.max()) + 1 if n_parts is None else int(n_parts)
    corners, _starts, sizes = _polygon_arrays(polygons)
    poly = np.repeat(np.arange(len(sizes), dtype=np.int64), sizes)
    lab = label[corners]
    ok = lab >= 0
    # a bipartite graph: vertex -- (polygon, part) node; its vertex components are the pieces
    node, inverse = np.unique(poly[ok] * max(p, 1) + lab[ok], return_inverse=True)
    g = sp.csr_matrix((np.ones(int(ok.sum())), (corners[ok], n + inverse.reshape(-1))),
                      shape=(n + len(node), n + len(node)))
    _count, comp = connected_components(g, directed=False)
    out = {}
    for q in range(p):
        mem = np.flatnonzero(label == q)
        if not len(mem):
            continue
        ids, first, counts = np.unique(comp[mem], return_index=True, return_counts=True)
        if len(ids) < 2:
            continue
        order = np.argsort(-counts, kind="stable")
        out[q] = [mem[comp[mem] == ids[k]] for k in order]
    return out


#: A separate piece of at most this many vertices (not the part's largest) is a stray, not an
#: island: template-fitted segmentations of remeshed bodies leave single vertices (1 in each
#: thigh of the remeshed fixtures); they move with their part as before. Larger pieces (a
#: second hand: 1596 vertices) are errors.
STRAY_VERTICES = 8


def significant_islands(islands):
    """``part_islands`` without the strays: {part id: pieces} of parts with a second piece of
    more than STRAY_VERTICES vertices (all their pieces larger than that, largest first)."""
    out = {}
    for q, pieces in islands.items():
        big = [x for x in pieces if len(x) > STRAY_VERTICES]
        if len(big) > 1:
            out[q] = big
    return out


def island_message(names, islands):
    """'part 'hands' is 2 separate pieces (1186 + 1186 vertices); ...' for ``part_islands``."""
    return "; ".join(
        f"part {names[q]!r} is {len(pieces)} separate pieces of surface "
        f"({' + '.join(str(len(x)) for x in pieces)} vertices)" for q, pieces in islands.items())


def _assign_faces(polygons, label, n_parts):
    """Owner part per triangle: majority of the polygon's corners, ties to the lower part id."""
    tris, poly = triangulate(polygons, return_index=True)
    from .mesh import _polygon_arrays
    corners, starts, sizes = _polygon_arrays(polygons)
    pidx = np.repeat(np.arange(len(sizes), dtype=np.int64), sizes)
    votes = sp.csr_matrix((np.ones(len(corners)), (pidx, label[corners])),
                          shape=(len(sizes), n_parts)).toarray()
    owner = np.argmax(votes, axis=1)  # argmax takes the first maximum: lower id wins ties
    return tris, owner[poly]


def _seam_loops(tris, tri_part, n, n_parts):
    """Chain seam half-edges into closed loops per part; count unclosed edges."""
    he = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    he_part = np.tile(tri_part, 3)
    key = he[:, 0] * n + he[:, 1]
    twin = he[:, 1] * n + he[:, 0]
    order = np.argsort(key, kind="stable")
    skey = key[order]
    dup = np.zeros(len(key), dtype=bool)
    same = skey[1:] == skey[:-1]
    dup[order[1:][same]] = True
    dup[order[:-1][same]] = True
    pos = np.searchsorted(skey, twin)
    pos = np.minimum(pos, len(skey) - 1)
    has_twin = skey[pos] == twin
    twin_idx = np.where(has_twin, order[pos], -1)
    # twin also must be unique (manifold)
    twin_dup = np.zeros(len(key), dtype=bool)
    twin_dup[has_twin] = dup[twin_idx[has_twin]]
    good = has_twin & ~dup & ~twin_dup
    open_edges = np.bincount(he_part[~good], minlength=n_parts)
    nb = np.where(good, he_part[np.maximum(twin_idx, 0)], -1)
    seam = good & (nb != he_part)
    seam_count = np.zeros((n_parts, n_parts))
    np.add.at(seam_count, (he_part[seam], nb[seam]), 1.0)

    cycles = []   # (part, closed vertex list v0..v0, neighbour per edge)
    for p in range(n_parts):
        sel = np.flatnonzero(seam & (he_part == p))
        if sel.size == 0:
            continue
        out = defaultdict(list)
        for h in sel:
            out[int(he[h, 0])].append((int(he[h, 1]), int(nb[h])))
        remaining = len(sel)
        while remaining:
            start = next(v for v, lst in out.items() if lst)
            cycle, nbs = [start], []
            cur, cur_nb = start, None
            while True:
                lst = out[cur]
                if not lst:
                    break
                pick = 0
                if cur_nb is not None:
                    for k, (_, q) in enumerate(lst):
                        if q == cur_nb:
                            pick = k
                            break
                b, q = lst.pop(pick)
                remaining -= 1
                nbs.append(q)
                cur, cur_nb = b, q
                if cur == start:
                    break
                cycle.append(cur)
            if cur != start:
                # the chain did not close (non-manifold or inconsistently oriented):
                # its edges stay open
                open_edges[p] += len(nbs)
                continue
            cycles.append((p, cycle + [start], nbs))
    # the paper's loops where they close every part; else one cap per seam run; else (never
    # seen on a real mesh) one apex for all seams, which is exact but not local
    for kind, build in (("loops", _loop_closure), ("runs", _run_closure), ("global", _global_closure)):
        closure = build(cycles)
        if closure is not None:
            closure = _shared_apices(*closure)
            if _closure_is_exact(*closure[:2], closure[3], cycles):
                break
    loops, loop_part, loop_nb, fan = closure
    caps = []
    return (tuple(loops), np.asarray(loop_part, dtype=np.int64), np.asarray(loop_nb, dtype=np.int64),
            np.asarray(fan, dtype=np.int64).reshape(-1, 3), np.asarray(caps, dtype=np.int64).reshape(-1, 4),
            open_edges, seam_count, kind)


# A seam run of at most this many edges inside a boundary cycle that otherwise borders a
# single neighbour does not split the cycle: on MakeHuman the neck's ring meets each upper
# arm along one edge (three parts meet there), and the ring stays one loop with the chest.
SHORT_RUN = 2


def _runs(nbs):
    """[(neighbour, edge count)] of the cyclic sequence of per-edge neighbours."""
    m = len(nbs)
    if len(set(nbs)) == 1:
        return [(nbs[0], m)]
    s0 = next(k for k in range(m) if nbs[k] != nbs[k - 1])
    runs = []
    for k in range(m):
        q = nbs[(s0 + k) % m]
        if runs and runs[-1][0] == q:
            runs[-1][1] += 1
        else:
            runs.append([q, 1])
    return [tuple(r) for r in runs]


def _loop_closure(cycles):
    """The paper's closure: every part closed by one fan per seam loop with a neighbour.

    A boundary cycle of part P that borders one neighbour Q (up to runs of ``SHORT_RUN``
    edges along third parts) is a *loop* of P with Q: a fan from each of its edges to the
    centroid of its vertices. A cycle that runs along several neighbours over long
    stretches (the chest around the neck and both shoulders, which touch the neck) is
    closed by the reversed loops of those neighbours that face P; their edges along
    third parts (the neck's edge with an upper arm) appear twice with opposite
    orientations and cancel. Both sides of a seam then use the same fans, so the caps
    cancel in the sum over parts. Returns (loops, loop_part, loop_nb, fan) or None when
    this does not close every part exactly (the caller then falls back to per-run caps).
    """
    loops, loop_part, loop_nb, fan = [], [], [], []
    composite = []
    owner = {}   # seam half-edge (a, b) of part q -> (loop id, q)
    for p, verts, nbs in cycles:
        runs = _runs(nbs)
        counts = defaultdict(int)
        for q, c in runs:
            counts[q] += c
        q = max(counts, key=lambda k: (counts[k], -k))
        if q < 0 or any(r != q and c > SHORT_RUN for r, c in runs):
            composite.append((p, verts, nbs))
            continue
        li = len(loops)
        loops.append(np.asarray(verts[:-1], dtype=np.int64))
        loop_part.append(p)
        loop_nb.append(q)
        for k in range(len(nbs)):
            a, b = verts[k], verts[k + 1]
            fan.append((b, a, li))
            owner[(a, b)] = (li, p)
    for p, verts, nbs in composite:
        used = {}
        for k in range(len(nbs)):
            a, b = verts[k], verts[k + 1]
            hit = owner.get((b, a))
            if hit is None or loop_nb[hit[0]] != p:
                return None
            used[hit[0]] = hit[1]
        for lj, q in used.items():
            li = len(loops)
            lv = loops[lj]
            loops.append(lv)
            loop_part.append(p)
            loop_nb.append(q)
            for k in range(len(lv)):
                a, b = int(lv[k]), int(lv[(k + 1) % len(lv)])
                fan.append((a, b, li))   # the neighbour's fan triangle (b, a, c), reversed
    return loops, loop_part, loop_nb, fan


def _shared_apices(loops, loop_part, loop_nb, fan):
    """Seam loops of the same two parts that share a vertex get one apex: the centroid of
    all their vertices. Where a part's seam passes a vertex twice (its faces touch there),
    the two sides may chain the same edges into different cycles; with a common apex their
    fans still cancel."""
    groups = defaultdict(list)
    for k in range(len(loops)):
        if loop_nb[k] >= 0:
            groups[(min(loop_part[k], loop_nb[k]), max(loop_part[k], loop_nb[k]))].append(k)
    loops = list(loops)
    for ks in groups.values():
        if len(ks) < 2:
            continue
        pairs = [(("v", int(x)), ("l", k)) for k in ks for x in loops[k]]
        comp = _components(pairs)
        members = defaultdict(set)
        for k in ks:
            members[comp[("l", k)]].update(int(x) for x in loops[k])
        for k in ks:
            union = members[comp[("l", k)]]
            if len(union) > len(np.unique(loops[k])):
                loops[k] = np.asarray(sorted(union), dtype=np.int64)
    return loops, loop_part, loop_nb, fan


def _global_closure(cycles):
    """Last resort: every seam half-edge a -> b of every part fanned to one apex, the
    centroid of all seam vertices (caps cancel exactly; volumes are not local)."""
    fan, verts = [], set()
    for p, vs, nbs in cycles:
        verts.update(vs)
    loops = [np.asarray(sorted(verts), dtype=np.int64)]
    parts_seen, loop_part, loop_nb = {}, [], []
    for p, vs, nbs in cycles:
        if p not in parts_seen:
            parts_seen[p] = len(loop_part)
            loop_part.append(p)
            loop_nb.append(-1)
        for k in range(len(nbs)):
            fan.append((vs[k + 1], vs[k], parts_seen[p]))
    loops = loops * len(loop_part)
    return loops, loop_part, loop_nb, fan


def _closure_is_exact(loops, loop_part, fan, cycles):
    """Each part's caps close exactly its seam cycles (directed-edge chains cancel), and
    the caps of all parts cancel pairwise (same centroid vertex set, opposite orientation)."""
    key = [frozenset(int(x) for x in lv) for lv in loops]
    net = defaultdict(int)         # per part: boundary of (patch + caps) on the mesh edges
    tri = defaultdict(int)         # oriented cap triangles (a, b, centroid set), all parts

    def add(table, a, b, rest, c):
        if a < b:
            table[(a, b) + rest] += c
        else:
            table[(b, a) + rest] -= c

    for a, b, li in fan:           # fan spokes cancel within each loop's closed cycle
        add(net, a, b, (loop_part[li],), 1)
        add(tri, a, b, (key[li],), 1)
    for p, verts, nbs in cycles:
        for k in range(len(nbs)):
            add(net, verts[k], verts[k + 1], (p,), 1)
    return all(v == 0 for v in net.values()) and all(v == 0 for v in tri.values())


def _run_closure(cycles):
    """Closure for seam layouts the loops of ``_loop_closure`` do not close (three parts
    meeting along long seams at junction vertices).

    Each boundary cycle is split into runs, one per neighbour stretch. A run of two or
    more edges is closed by a fan to its own centroid plus a chord triangle from its end
    back to its start; a one-edge run is its own chord. A cycle of three or more runs
    leaves a polygon of chords through its junction vertices: it is coned to one apex,
    the centroid of all junction vertices connected to it by chords (every chord lies in
    the polygons of exactly the two parts of its run, in opposite directions, so these
    cones cancel between parts like the fans do). Returns (loops, loop_part, loop_nb, fan);
    an apex is a loop with neighbour -1.
    """
    loops, loop_part, loop_nb, fan = [], [], [], []
    polygons, chords = [], []
    for p, verts, nbs in cycles:
        m = len(nbs)
        if len(set(nbs)) == 1:
            li = len(loops)
            loops.append(np.asarray(verts[:-1], dtype=np.int64))
            loop_part.append(p)
            loop_nb.append(nbs[0])
            for k in range(m):
                fan.append((verts[k + 1], verts[k], li))
            continue
        s0 = next(k for k in range(m) if nbs[k] != nbs[k - 1])   # edge 0 starts a run
        edges = [(verts[(s0 + k) % m], verts[(s0 + k) % m + 1], nbs[(s0 + k) % m]) for k in range(m)]
        runs, cur = [], [edges[0]]
        for e in edges[1:]:
            if e[2] == cur[-1][2]:
                cur.append(e)
            else:
                runs.append(cur)
                cur = [e]
        runs.append(cur)
        for r in runs:
            chords.append((r[0][0], r[-1][1]))
            if len(r) < 2:
                continue  # the edge itself is a chord of the junction polygon
            li = len(loops)
            loops.append(np.asarray([e[0] for e in r] + [r[-1][1]], dtype=np.int64))
            loop_part.append(p)
            loop_nb.append(r[0][2])
            for a, b, _ in r:
                fan.append((b, a, li))
            fan.append((r[0][0], r[-1][1], li))  # chord: the virtual edge end -> start
        if len(runs) >= 3:
            polygons.append((p, [r[0][0] for r in runs][::-1]))
    if polygons:
        comp = _components(chords)
        members = defaultdict(set)
        for a, b in chords:
            members[comp[a]].update((a, b))
        apex = {}
        for p, poly in polygons:
            c = comp[poly[0]]
            if (p, c) not in apex:
                apex[(p, c)] = len(loops)
                loops.append(np.asarray(sorted(members[c]), dtype=np.int64))
                loop_part.append(p)
                loop_nb.append(-1)
            li = apex[(p, c)]
            for k in range(len(poly)):
                fan.append((poly[k], poly[(k + 1) % len(poly)], li))
    return loops, loop_part, loop_nb, fan


def _components(pairs):
    """Union-find over vertex pairs: {vertex: component root}."""
    root = {}

    def find(x):
        root.setdefault(x, x)
        while root[x] != x:
            root[x] = root[root[x]]
            x = root[x]
        return x

    for a, b in pairs:
        ra, rb = find(a), find(b)
        if ra != rb:
            root[ra] = rb
    return {x: find(x) for x in root}


def _average_matrix(groups, n):
    rows, cols, vals = [], [], []
    for r, g in enumerate(groups):
        g = np.unique(np.asarray(g, dtype=np.int64))
        rows.append(np.full(len(g), r))
        cols.append(g)
        vals.append(np.full(len(g), 1.0 / max(len(g), 1)))
    if not groups:
        return sp.csr_matrix((0, n))
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(len(groups), n))


def part_layout(polygons, parts, root):
    """Build the PartLayout of a topology.

    polygons: (m, k) int array or list of int sequences; parts: mapping part name
    -> vertex indices (each vertex in exactly one part); root: root part name.
    The tree is a breadth-first spanning tree of the part adjacency graph from the
    root (a part's parent is, among the adjacent parts one level up, the one with
    the longest shared seam). Raises PartAssignmentError, EmptyPartError,
    PartTreeError (unknown root, parts not connected), PartIslandError (a part of
    several separate pieces, naming their sizes).
    """
    from . import inputs

    parts = inputs.parts(parts)
    tris = triangulate(polygons)
    if tris.size and tris.min() < 0:
        raise errors.PolygonMismatch(f"polygons index negative vertices (min {int(tris.min())})")
    n = int(tris.max()) + 1 if tris.size else 0
    for name in parts:
        idx = np.asarray(parts[name]).reshape(-1)
        if idx.size:
            n = max(n, int(idx.max()) + 1)
    names, label = labels_from_parts(n, parts)
    if root not in names:
        raise errors.PartTreeError(f"root part {root!r} is not one of the {len(names)} parts: {', '.join(names)}")
    p = len(names)
    r = names.index(root)
    islands = significant_islands(part_islands(polygons, label, p))
    if islands:
        raise errors.PartIslandError(
            island_message(names, islands) + ": a part must be one connected piece (one vertex group "
            "per hand, not one for both)")
    tris, tri_part = _assign_faces(polygons, label, p)
    loops, loop_part, loop_nb, fan, caps, open_edges, seam_len, closure = _seam_loops(tris, tri_part, n, p)

    # seam length (edge count) between parts; adjacent = sharing at least one seam edge
    seam_len = seam_len + seam_len.T
    adjacent = seam_len > 0

    parent = np.full(p, -2, dtype=np.int64)
    depth = np.zeros(p, dtype=np.int64)
    parent[r] = -1
    order = [r]
    frontier = [r]
    while frontier:
        nxt = []
        for q in range(p):
            if parent[q] != -2:
                continue
            cand = [f for f in frontier if adjacent[f, q]]
            if cand:
                best = max(cand, key=lambda f: (seam_len[f, q], -f))
                parent[q] = best
                depth[q] = depth[best] + 1
                nxt.append(q)
        order.extend(nxt)
        frontier = nxt
    missing = [names[q] for q in range(p) if parent[q] == -2]
    if missing:
        raise errors.PartTreeError(
            f"{len(missing)} of {p} parts are not connected to the root {root!r} through seams: "
            f"{', '.join(missing)}")
    children = tuple(tuple(int(c) for c in order if parent[c] == q) for q in range(p))
    subtree = np.eye(p, dtype=bool)
    for q in reversed(order):
        if parent[q] >= 0:
            subtree[parent[q]] |= subtree[q]
    members = tuple(np.flatnonzero(label == q) for q in range(p))

    centroid_matrix = _average_matrix(list(loops), n)
    joint_groups = []
    for q in range(p):
        if q == r:
            joint_groups.append(members[q])
            continue
        sel = [loops[k] for k in range(len(loops))
               if (loop_part[k] == q and loop_nb[k] == parent[q]) or (loop_part[k] == parent[q] and loop_nb[k] == q)]
        joint_groups.append(np.concatenate(sel) if sel else members[q])
    joint_matrix = _average_matrix(joint_groups, n)
    return PartLayout(names=names, root=r, label=label, parent=parent, order=np.asarray(order, dtype=np.int64),
                      depth=depth, children=children, members=members, triangles=tris, tri_part=tri_part,
                      loop_part=loop_part, loop_neighbor=loop_nb, loops=loops, fan=fan,
                      centroid_matrix=centroid_matrix, joint_matrix=joint_matrix, adjacent=adjacent,
                      subtree=subtree, open_edges=open_edges, n_vertices=n, caps=caps,
                      extra={"closure": closure})


def closing_triangles(layout, vertices):
    """All closed-part triangles at once over an augmented vertex array.

    Returns (aug (n + l, 3) vertices followed by the loop centroids, tris (t + f, 3)
    indices into aug, part (t + f,) owner part per triangle).
    """
    v = np.asarray(vertices, dtype=np.float64)
    cent = layout.centroid_matrix @ v
    aug = np.vstack([v, cent]) if len(cent) else v
    closed = layout.extra.get("closed")
    if closed is None:
        # the triangles depend on the topology only: built once per layout
        fan = layout.fan
        fan_tris = np.stack([fan[:, 0], fan[:, 1], layout.n_vertices + fan[:, 2]], axis=1)
        tris = np.vstack([layout.triangles, fan_tris, layout.caps[:, :3]])
        part = np.concatenate([layout.tri_part, layout.loop_part[fan[:, 2]], layout.caps[:, 3]])
        tris.flags.writeable = part.flags.writeable = False
        closed = layout.extra["closed"] = (tris, part)
    return (aug,) + closed


def closed_surface(layout, vertices, part):
    """The part's closed surface: (verts (k, 3) float, tris (t, 3) int64) with local indices.

    part: id or name. The part's own triangles plus a fan from each seam loop to
    the loop's centroid (the centroids are the last vertices).
    """
    v = _layout_vertices(layout, vertices)
    if isinstance(part, str):
        part = layout.index(part)
    elif isinstance(part, (bool, np.bool_)) or not isinstance(part, (int, np.integer)) \
            or not 0 <= part < layout.n_parts:
        raise errors.InputTypeError(
            f"part: expected a part name or an id in 0..{layout.n_parts - 1}, got {part!r}")
    n = len(v)
    own = layout.triangles[layout.tri_part == part]
    lsel = np.flatnonzero(layout.loop_part == part)
    fsel = np.isin(layout.fan[:, 2], lsel)
    fan = layout.fan[fsel]
    cent = layout.centroid_matrix[lsel] @ v if lsel.size else np.zeros((0, 3))
    cap = layout.caps[layout.caps[:, 3] == part, :3]
    used = np.unique(np.concatenate([own.reshape(-1), fan[:, :2].reshape(-1), cap.reshape(-1)]))
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    lremap = np.full(len(layout.loops), -1, dtype=np.int64)
    lremap[lsel] = len(used) + np.arange(len(lsel))
    tris = np.vstack([remap[own], np.stack([remap[fan[:, 0]], remap[fan[:, 1]], lremap[fan[:, 2]]], axis=1),
                      remap[cap]])
    verts = np.vstack([v[used], cent])
    return verts, tris.astype(np.int64)


def joints(layout, vertices):
    """(p, 3) joint per part in metres: centroid of the seam with its parent; root: its vertices' centroid."""
    v = _layout_vertices(layout, vertices)
    return layout.joint_matrix @ v


def _layout_vertices(layout, vertices):
    """(n, 3) float64 vertices of ``layout``'s topology; InputTypeError otherwise."""
    from . import inputs

    inputs.layout(layout)
    if layout is None:
        raise errors.InputTypeError("layout: expected a core.PartLayout, got None")
    v = np.asarray(inputs.shaped("vertices", vertices, 3, "iuf", "coordinates"), dtype=np.float64)
    if len(v) != layout.n_vertices:
        raise errors.VertexCountMismatch(f"vertices: {len(v)} rows, the layout has {layout.n_vertices} vertices")
    return v


def seam_vertices(layout):
    """{(a, b): vertex ids (both sides' loops)} for parts sharing a seam, a < b."""
    groups = {}
    for k, loop in enumerate(layout.loops):
        a, b = int(layout.loop_part[k]), int(layout.loop_neighbor[k])
        if b >= 0 and layout.adjacent[a, b]:
            groups.setdefault((min(a, b), max(a, b)), []).append(loop)
    return {key: np.unique(np.concatenate(groups[key])) for key in sorted(groups)}


def seam_joints(vertices, seams):
    """{(a, b) and (b, a): (joint (3,), radius)} in metres for the seams of
    ``seam_vertices``: the centroid of the seam loops (for a parent and child,
    the child's joint) and the largest distance of a seam vertex from it."""
    out = {}
    for (a, b), idx in seams.items():
        c = vertices[idx].mean(axis=0)
        out[(a, b)] = out[(b, a)] = (c, float(np.linalg.norm(vertices[idx] - c, axis=1).max()))
    return out
