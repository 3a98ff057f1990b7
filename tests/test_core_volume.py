# SPDX-License-Identifier: GPL-3.0-or-later
"""Per-part volume: the seam closure (docs/solver.md, "Per-part volume") on random part
layouts with every kind of seam, and on the real body at rest and posed, checked
against generalized winding numbers (bench/volume_check.py) and rigid motions."""

import importlib.util
import pathlib

import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import body_data as bd, parts

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _volume_check():
    spec = importlib.util.spec_from_file_location("_volume_check", ROOT / "bench" / "volume_check.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def cube_grid(k):
    """Closed quad grid on the surface of the cube [-1, 1]^3 (k x k quads a face, outward)."""
    verts, index, quads = [], {}, []

    def vid(p):
        key = tuple(np.round(p, 9))
        if key not in index:
            index[key] = len(verts)
            verts.append(p)
        return index[key]

    for n in np.vstack([np.eye(3), -np.eye(3)]):
        u = np.roll(n, 1) if n.sum() > 0 else -np.roll(n, 1)
        v = np.cross(n, u)
        g = [[vid(n + (-1 + 2 * i / k) * u + (-1 + 2 * j / k) * v) for j in range(k + 1)] for i in range(k + 1)]
        quads += [[g[i][j], g[i + 1][j], g[i + 1][j + 1], g[i][j + 1]] for i in range(k) for j in range(k)]
    return np.array(verts, dtype=np.float64), np.array(quads, dtype=np.int64)


def random_parts(quads, n, m, rng):
    """m connected parts grown from random seeds (breadth-first, random order)."""
    nbrs = [set() for _ in range(n)]
    for q in quads:
        for a, b in zip(q, np.roll(q, -1)):
            nbrs[a].add(int(b))
            nbrs[b].add(int(a))
    label = np.full(n, -1)
    front = list(rng.choice(n, m, replace=False))
    for p, s in enumerate(front):
        label[s] = p
    while front:
        i = front.pop(int(rng.integers(len(front))))
        for j in nbrs[i]:
            if label[j] < 0:
                label[j] = label[i]
                front.append(j)
    return {f"p{p}": np.flatnonzero(label == p) for p in range(m)}


def chain_closes(st):
    """The triangles form a closed, consistently oriented surface (as a chain): every
    edge is crossed as often in one direction as in the other."""
    directed = np.concatenate([st[:, [0, 1]], st[:, [1, 2]], st[:, [2, 0]]])
    sign = np.where(directed[:, 0] < directed[:, 1], 1, -1)
    und = np.sort(directed, axis=1)
    keys, inv = np.unique(und, axis=0, return_inverse=True)
    return bool(np.all(np.bincount(inv.ravel(), weights=sign, minlength=len(keys)) == 0))


def pinch_vertices(lay):
    """Vertices where a part's seam boundary passes twice (its faces touch at a vertex)."""
    t, tp = lay.triangles, lay.tri_part
    he = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    part = np.tile(tp, 3)
    own = {(int(a), int(b), int(p)) for (a, b), p in zip(he, part)}
    starts = [(a, p) for a, b, p in own if (b, a, p) not in own]
    _, cnt = np.unique(np.array(starts).reshape(-1, 2), axis=0, return_counts=True)
    return int((cnt > 1).sum())


def test_random_layouts_close_every_part_and_add_up_exactly():
    # parts grown from random seeds meet three at a time at junction vertices, along seams
    # of every length (these get the per-run closure)
    v, quads = cube_grid(8)
    rng = np.random.default_rng(11)
    vc = _volume_check()
    from scipy.spatial.transform import Rotation
    # a smooth deformation (the closure is topological), turned off the grid's axes so that
    # the winding-number grid does not line up with the cube's faces
    w = Rotation.from_rotvec([0.3, 0.5, 0.2]).apply(v * (1.0 + 0.2 * np.sin(3 * v[:, [1]])))
    whole = core.part_volumes(core.part_layout(quads, {"all": np.arange(len(v))}, "all"), w)[0]
    for trial in range(12):
        pts = random_parts(quads, len(v), int(rng.integers(3, 9)), rng)
        lay = core.part_layout(quads, pts, "p0")
        assert lay.extra["closure"] in ("loops", "runs")
        vols = core.part_volumes(lay, w)
        assert np.isclose(vols.sum(), whole, rtol=1e-12), trial
        for p in range(lay.n_parts):
            sv, st = core.closed_surface(lay, w, p)
            assert chain_closes(st), (trial, lay.names[p])
        q = int(np.argmax(vols))
        wn = vc.winding_volume(*core.closed_surface(lay, w, q), points_target=4000)
        assert abs(wn - vols[q]) < 0.015 * vols[q], (trial, wn, vols[q])


def test_a_part_touching_itself_at_one_vertex_closes_exactly():
    # part a: two patches on the cube's top face that share one vertex (quads around it
    # alternate a, b, a, b: ties go to b, listed first), so both seams pass it twice
    v, quads = cube_grid(6)
    top = np.isclose(v[:, 2], 1.0)
    i, j = np.round((v[:, 0] + 1) * 3).astype(int), np.round((v[:, 1] + 1) * 3).astype(int)
    a = top & (((i >= 1) & (i <= 3) & (j >= 1) & (j <= 2)) | ((i == 3) & (j == 3))
               | ((i >= 3) & (i <= 5) & (j >= 4) & (j <= 5)))
    lay = core.part_layout(quads, {"b": np.flatnonzero(~a), "a": np.flatnonzero(a)}, "b")
    assert pinch_vertices(lay) == 2          # the shared vertex, once for each part
    assert lay.extra["closure"] == "loops"
    w = v + 0.1 * np.sin(2 * v[:, [0, 1, 2]][:, ::-1])
    vols = core.part_volumes(lay, w)
    assert np.isclose(vols.sum(), core.part_volumes(
        core.part_layout(quads, {"all": np.arange(len(v))}, "all"), w)[0], rtol=1e-12)
    for p in range(2):
        assert chain_closes(core.closed_surface(lay, w, p)[1])


def test_real_body_uses_one_loop_per_seam_and_adds_up_posed():
    topo = bd.load_topology()
    lay = core.part_layout(topo.polygons, topo.parts, topo.root)
    assert lay.extra["closure"] == "loops" and len(lay.caps) == 0
    neck, chest = lay.index("neck"), lay.index("chest")
    # the neck's ring with the chest is one loop, though it meets each upper arm along one edge
    own = [k for k in range(len(lay.loops)) if lay.loop_part[k] == neck and lay.loop_neighbor[k] == chest]
    assert len(own) == 1
    ring = lay.loops[own[0]]
    assert {lay.names[q] for q in np.unique(lay.label[ring])} >= {"neck", "chest", "upperarm.L", "upperarm.R"}
    body = bd.load_body("average_male")
    whole_lay = core.part_layout(topo.polygons, {"all": np.arange(len(body.rest))}, "all")
    for pose in ("hand_on_shoulder", "sitting"):
        V = bd.skin(topo, body, bd.load_pose("average_male", pose))
        assert np.isclose(core.part_volumes(lay, V).sum(), core.part_volumes(whole_lay, V)[0], rtol=1e-12), pose


def test_a_rigidly_moved_subtree_keeps_its_volumes_exactly():
    from scipy.spatial.transform import Rotation
    topo = bd.load_topology()
    lay = core.part_layout(topo.polygons, topo.parts, topo.root)
    rest = bd.load_body("fat_male").rest
    fore, hand, upper = lay.index("forearm.L"), lay.index("hand.L"), lay.index("upperarm.L")
    seam = parts.seam_vertices(lay)[(min(upper, fore), max(upper, fore))]
    moved = np.union1d(np.flatnonzero(np.isin(lay.label, [fore, hand])), seam)
    pivot = rest[seam].mean(axis=0)
    V = rest.copy()
    V[moved] = Rotation.from_rotvec([0.3, -0.9, 0.4]).apply(rest[moved] - pivot) + pivot + [0.01, 0, 0.02]
    before, after = core.part_volumes(lay, rest), core.part_volumes(lay, V)
    assert np.allclose(after[[fore, hand]], before[[fore, hand]], rtol=1e-10)
    untouched = [q for q in range(lay.n_parts) if q not in (fore, hand, upper)]
    assert np.allclose(after[untouched], before[untouched], rtol=1e-12)
    assert not np.isclose(after[upper], before[upper], rtol=1e-3)   # its seam faces stretched


@pytest.mark.parametrize("pose", ["a_pose", "hand_on_shoulder"])
def test_divergence_volumes_match_winding_numbers_on_the_body(pose):
    vc = _volume_check()
    topo = bd.load_topology()
    lay = core.part_layout(topo.polygons, topo.parts, topo.root)
    body = bd.load_body("average_male")
    V = body.rest if pose == "a_pose" else bd.skin(topo, body, bd.load_pose("average_male", pose))
    div = core.part_volumes(lay, V)
    for name in ("neck", "upperarm.R"):
        q = lay.index(name)
        wn = vc.winding_volume(*core.closed_surface(lay, V, q), points_target=6_000)
        assert abs(wn - div[q]) < 0.02 * div[q], (name, wn, div[q])


# --- Seam shapes of the paper's loop closure (issue 15, item 4) -------------------------------
# Layouts built on the cube grid so that each shape occurs exactly: a part with several seams,
# a loop with a short run along a third part (the MakeHuman neck meets each upper arm along
# one edge), a cycle along two neighbours closed by their loops, a tiny four-edge loop, and
# two seams that touch at one vertex. Every part must close exactly, the parts must add up to
# the whole, and each part's divergence volume must agree with its winding-number volume.

def _top_index(v, k):
    """(top-face mask, i, j) grid indices 0..k of the cube grid's vertices."""
    top = np.isclose(v[:, 2], 1.0)
    return top, np.round((v[:, 0] + 1) * k / 2).astype(int), np.round((v[:, 1] + 1) * k / 2).astype(int)


def _deformed(v):
    # smooth, off the grid's axes (see test_random_layouts_close_every_part_and_add_up_exactly)
    from scipy.spatial.transform import Rotation
    return Rotation.from_rotvec([0.3, 0.5, 0.2]).apply(v * (1.0 + 0.2 * np.sin(3 * v[:, [1]])))


def _loop_edge_neighbours(lay, k):
    """Per edge of loop k (a loop of its own part, not a neighbour's copy), the part on the
    other side of it."""
    t, tp = lay.triangles, lay.tri_part
    owner = {}
    for tri, p in zip(t.tolist(), tp.tolist()):
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            owner[(a, b)] = p
    rows = lay.fan[lay.fan[:, 2] == k]   # (b, a, k) for the part's half-edge a -> b
    return [owner[(int(b), int(a))] for b, a, _ in rows]   # the twin b -> a's part


def _check_closure(quads, parts_map, root, v, min_volume=0.05):
    """The closure checks every seam-shape test makes; returns the layout."""
    lay = core.part_layout(quads, parts_map, root)
    assert lay.extra["closure"] == "loops"
    whole = core.part_volumes(core.part_layout(quads, {"all": np.arange(len(v))}, "all"), v)[0]
    vols = core.part_volumes(lay, v)
    assert np.isclose(vols.sum(), whole, rtol=1e-12)
    vc = _volume_check()
    for p in range(lay.n_parts):
        sv, st = core.closed_surface(lay, v, p)
        assert chain_closes(st), lay.names[p]
        # a closed, consistently oriented surface has an integer winding number off it: 0
        # outside, and the sign of its volume inside (a missing, doubled or flipped cap
        # leaves fractions or the wrong sign wherever that cap is seen from)
        lo, hi = sv.min(axis=0), sv.max(axis=0)
        h = float(np.prod(hi - lo) / 4000) ** (1.0 / 3.0)
        pts = vc._grid(lo - h, hi + h, h) + 1e-4 * h   # off the grid-aligned faces
        wn = vc.winding_numbers(sv, st, pts)
        assert np.abs(wn - np.round(wn)).max() < 1e-6, lay.names[p]
        assert set(np.round(wn).astype(int).tolist()) <= {0, int(np.sign(vols[p]))}, lay.names[p]
        if abs(vols[p]) >= min_volume * abs(whole):
            # and its integral is the divergence volume, up to the grid's error
            est = vc.winding_volume(sv, st, points_target=5000)
            assert abs(est - vols[p]) < 0.03 * abs(vols[p]), (lay.names[p], est, vols[p])
    return lay


def test_a_part_with_several_seams_is_closed_by_one_loop_per_seam():
    # a band around the cube between a top cap and a bottom cap, with a patch on one side:
    # the band has three seams (top, bottom, patch), each its own loop and fan
    v, quads = cube_grid(8)
    top, bottom = v[:, 2] > 0.6, v[:, 2] < -0.6
    patch = np.isclose(v[:, 0], 1.0) & (np.abs(v[:, 1]) < 0.5) & (np.abs(v[:, 2]) < 0.4)
    band = ~(top | bottom | patch)
    pts = {"band": np.flatnonzero(band), "top": np.flatnonzero(top), "bottom": np.flatnonzero(bottom),
           "patch": np.flatnonzero(patch)}
    w = _deformed(v)
    lay = _check_closure(quads, pts, "band", w)
    b = lay.index("band")
    own = [k for k in range(len(lay.loops)) if lay.loop_part[k] == b]
    assert sorted(lay.names[lay.loop_neighbor[k]] for k in own) == ["bottom", "patch", "top"]
    for k in own:   # each loop borders its one neighbour only
        assert set(_loop_edge_neighbours(lay, k)) == {lay.loop_neighbor[k]}


def test_a_short_run_along_a_third_part_stays_in_its_loop():
    # on the top face, "neck" and "arm" patches meet along two edges (as the MakeHuman neck
    # meets each upper arm along one); both are otherwise surrounded by "chest". The neck's
    # boundary is one loop with the chest, its run along the arm included; the chest's
    # boundary around both runs along two neighbours and is closed by their loops
    v, quads = cube_grid(8)
    top, i, j = _top_index(v, 8)
    neck = top & (i >= 2) & (i <= 4) & (j >= 2) & (j <= 4)
    arm = top & (i >= 5) & (i <= 6) & (j >= 2) & (j <= 4)
    # ties (two corners each) go to the part listed first: the neck takes the quads it
    # shares with the arm, the chest those it shares with either
    pts = {"chest": np.flatnonzero(~(neck | arm)), "neck": np.flatnonzero(neck), "arm": np.flatnonzero(arm)}
    w = _deformed(v)
    lay = _check_closure(quads, pts, "chest", w, min_volume=0.0)
    c, n, a = lay.index("chest"), lay.index("neck"), lay.index("arm")
    own = [k for k in range(len(lay.loops)) if lay.loop_part[k] == n]
    assert len(own) == 1 and lay.loop_neighbor[own[0]] == c
    edges = _loop_edge_neighbours(lay, own[0])
    assert 1 <= edges.count(a) <= parts.SHORT_RUN and edges.count(c) > parts.SHORT_RUN
    # the chest's caps are the neck's and the arm's loops (same vertices), reversed
    chest_loops = {frozenset(lay.loops[k].tolist()) for k in range(len(lay.loops)) if lay.loop_part[k] == c}
    theirs = {frozenset(lay.loops[k].tolist()) for k in range(len(lay.loops)) if lay.loop_part[k] in (n, a)}
    assert chest_loops == theirs and len(theirs) == 2


def test_a_four_edge_seam_loop_closes():
    # the shortest seam: a part owning one quad (four edges, four vertices)
    v, quads = cube_grid(6)
    top, i, j = _top_index(v, 6)
    tiny = top & (i >= 2) & (i <= 3) & (j >= 2) & (j <= 3)
    pts = {"body": np.flatnonzero(~tiny), "tiny": np.flatnonzero(tiny)}
    w = _deformed(v)
    lay = _check_closure(quads, pts, "body", w, min_volume=1.0)   # too small for a grid
    t = lay.index("tiny")
    own = [k for k in range(len(lay.loops)) if lay.loop_part[k] == t]
    assert len(own) == 1 and len(lay.loops[own[0]]) == 4
    # its volume is the tetrahedra of the quad with the centroid: exact, not a grid's
    sv, st = core.closed_surface(lay, w, t)
    assert np.isclose(core.part_volumes(lay, w)[t], np.einsum(
        "ij,ij->i", sv[st[:, 0]], np.cross(sv[st[:, 1]], sv[st[:, 2]])).sum() / 6.0, rtol=1e-9)


def test_two_seams_that_touch_at_one_vertex_close_separately():
    # "b" and "c" are diagonal blocks on the top face whose corners meet at vertex (4, 4),
    # which belongs to "a": the quads around it go b, a, c, a, so a's seams with b and with c
    # touch only there and a's boundary passes that vertex twice
    v, quads = cube_grid(8)
    top, i, j = _top_index(v, 8)
    centre = top & (i == 4) & (j == 4)
    b = top & (i >= 4) & (i <= 7) & (j >= 4) & (j <= 7) & ~centre
    c = top & (i >= 1) & (i <= 4) & (j >= 1) & (j <= 4) & ~centre
    pts = {"a": np.flatnonzero(~(b | c)), "b": np.flatnonzero(b), "c": np.flatnonzero(c)}
    w = _deformed(v)
    lay = _check_closure(quads, pts, "a", w, min_volume=0.0)
    ia, ib, ic = lay.index("a"), lay.index("b"), lay.index("c")
    assert not lay.adjacent[ib, ic]
    assert pinch_vertices(lay) == 1              # a's boundary passes the centre twice
    own = {lay.names[lay.loop_neighbor[k]]: set(lay.loops[k].tolist())
           for k in range(len(lay.loops)) if lay.loop_part[k] == ia}
    assert sorted(own) == ["b", "c"]
    assert own["b"] & own["c"] == {int(np.flatnonzero(centre)[0])}
