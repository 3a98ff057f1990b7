# SPDX-License-Identifier: GPL-3.0-or-later
"""The settle step's part volumes (``core.settle``, docs/topology.md "Settling the
character's own surface", step 3): a part the binding (or the pushes) left off its volume is
brought back by a smooth offset along its normals, the pushed vertices held."""

import importlib

import numpy as np

from conftest import PACKAGE

bd = importlib.import_module(PACKAGE + ".core.body_data")
bn = importlib.import_module(PACKAGE + ".core.binding")
mesh = importlib.import_module(PACKAGE + ".core.mesh")
parts_mod = importlib.import_module(PACKAGE + ".core.parts")
settle = importlib.import_module(PACKAGE + ".core.settle")
volume = importlib.import_module(PACKAGE + ".core.volume")


def _shrunk_hand(topo, rest, depth=1.5e-3):
    """A rest (n, 3) of the shared topology with hand.R moved inward by ``depth`` metres
    along its normals."""
    V = np.array(rest, dtype=np.float64)
    hand = topo.labels() == topo.part_names.index("hand.R")
    normals = mesh.vertex_normals(V, mesh.triangulate(topo.polygons))
    V[hand] -= depth * normals[hand]
    return V, hand


def test_a_part_off_its_volume_is_brought_back_and_the_rest_stays():
    topo, body = bd.load_topology(), bd.load_body("average_male")
    layout = parts_mod.part_layout(topo.polygons, topo.parts, topo.root)
    s = settle.Settler(layout, body.rest, topo.polygons)
    V, hand = _shrunk_hand(topo, body.rest)
    rest = volume.part_volumes(layout, body.rest)
    q = layout.names.index("hand.R")
    before = (volume.part_volumes(layout, V) - rest) / rest * 100.0
    assert before[q] < -5.0                                         # the case is a real one
    out, rep = s(V, volumes=rest)
    after = (volume.part_volumes(layout, out) - rest) / rest * 100.0
    print(f"hand.R {before[q]:.2f} % -> {after[q]:.2f} %", rep.volume_parts, rep.moved)
    assert rep.volume_parts == ["hand.R"]
    assert abs(after[q]) < 0.5
    # the other parts keep theirs (the forearm's closure shares the hand's seam)
    assert np.abs(np.delete(after, q)).max() < 0.2
    moved = np.linalg.norm(out - V, axis=1) > 0.0
    # the hand and the blend's few rings of the forearm move, nothing else
    A = settle._adjacency(len(V), topo.polygons)
    assert moved[hand].mean() > 0.9 and not (moved & ~settle._grow(A, hand, 8)).any()
    # smooth: no vertex moves much more than the shrink was
    assert np.linalg.norm(out - V, axis=1).max() < 3 * 1.5e-3
    # without targets (or within the tolerance) the settle step leaves the volumes alone
    same, rep = s(V)
    assert np.array_equal(same, V) and rep.volume_parts == []
    same, rep = s(body.rest, volumes=rest)
    assert np.array_equal(same, body.rest) and rep.volume_parts == []


def test_volume_targets_follow_the_templates_parts():
    """``volume_targets``: the character's rest volumes scaled by the template's part volume
    change: the template at its bound shape gives the rest volumes, a template whose hand
    shrank gives a smaller target for the character's hand alone."""
    topo = bd.load_topology()
    ch = bd.load_remeshed("fat_female_decimate")
    template = bd.load_body("fat_female").rest          # her own hm08 mesh: a perfect fit
    b = bn.bind(ch.vertices, template, topo.polygons, topo.labels(), character_polygons=ch.polygons)
    layout = parts_mod.part_layout(ch.polygons, bn.parts_of(b, list(topo.part_names)), topo.root)
    s = settle.Settler(layout, ch.vertices, ch.polygons)
    same = settle.volume_targets(s, b, template, topo.polygons)
    assert np.allclose(same, s.rest_volumes, rtol=1e-9)
    shrunk, _ = _shrunk_hand(topo, template)
    t_layout = parts_mod.part_layout(topo.polygons, topo.parts, topo.root)
    ratio = volume.part_volumes(t_layout, shrunk) / volume.part_volumes(t_layout, template)
    target = settle.volume_targets(s, b, shrunk, topo.polygons) / s.rest_volumes
    q, k = layout.names.index("hand.R"), t_layout.names.index("hand.R")
    assert ratio[k] < 0.95
    # each of her parts scaled by the template's same part (the forearm's closure shares the
    # hand's seam: it changes a little too)
    assert np.allclose(target, [ratio[t_layout.names.index(name)] for name in layout.names], rtol=1e-9)
    assert np.abs(np.delete(target, q) - 1.0).max() < 0.01
    assert np.allclose(settle.volume_targets(s, b, shrunk), s.rest_volumes)


def test_the_speed_ups_find_what_a_full_query_finds():
    """The settle step's shortcuts (issue #13: a later round queries only the moved vertices,
    keeps the boxes of the parts that did not move; flip checks measure only the faces around
    moved vertices; the volume step computes at its free vertices only) give the answers of
    the full computations, and a vertex deep inside a part nothing else touched (far from any
    contact) is still found in a later round and pushed out."""
    topo, body = bd.load_topology(), bd.load_body("average_male")
    layout = parts_mod.part_layout(topo.polygons, topo.parts, topo.root)
    s = settle.Settler(layout, body.rest, topo.polygons)
    model = s.model
    V0 = np.array(body.rest, dtype=np.float64)
    belly, hand = layout.names.index("belly"), layout.names.index("hand.L")
    inside = np.flatnonzero(layout.label == belly)
    centre = V0[inside].mean(axis=0)
    v = int(np.flatnonzero(layout.label == hand)[0])
    V1 = V0.copy()
    V1[v] = centre                                   # one hand vertex deep in the belly, nothing else moved
    model.penetrations(V0)                           # the snapshot the next query keeps boxes from
    cand = np.zeros(len(V0), dtype=bool)
    cand[v] = True
    fast = model.penetrations(V1, candidates=cand)
    full = model.fresh()
    full.ignore = model.ignore
    ref = full.penetrations(V1)
    sel = ref.vertex == v
    assert v in fast.vertex and belly in fast.part[fast.vertex == v]
    assert np.array_equal(fast.part, ref.part[sel]) and np.array_equal(fast.depth, ref.depth[sel])
    assert ref.depth[sel].max() > 0.02
    # a later push round (candidates) pushes it out: settle's rounds after the first
    pushed, was = s._push_rounds(V1, settle.SettleReport(), s.rounds, candidates=cand)
    assert was[v] and not (full.penetrations(pushed).depth > 2 * s.tolerance).any()
    # the flip check's update equals a full check
    check = bn.FlipCheck(bn.bind(V0, V0, topo.polygons, topo.labels()), topo.polygons, V0)
    pose = check.pose(V0)
    rng = np.random.default_rng(1)
    V2 = V0.copy()
    few = rng.random(len(V0)) < 0.02
    V2[few] += rng.normal(0.0, 5e-3, (few.sum(), 3))
    flipped = check(V0, V0, pose)[0]
    assert np.array_equal(check.update(V2, V0, flipped, pose), check(V2, V0, pose)[0])
    assert check(V2, V0, pose)[0].any()              # the perturbation flips faces: a real case
    # the volume step's partial normals and volumes equal the whole mesh's
    at = np.flatnonzero(few)
    normals, area = mesh.vertex_normals(V2, layout.triangles, return_area=True)
    n_at, a_at = settle._vertex_normals_at(V2, layout.triangles, at)
    assert np.array_equal(n_at, normals[at]) and np.array_equal(a_at, area[at])
    some = settle._some_part_volumes(layout, V2, [belly, hand])
    assert np.array_equal(some[[belly, hand]], volume.part_volumes(layout, V2)[[belly, hand]])


def test_a_kept_tree_serves_only_the_surface_it_was_built_from():
    """A part's last tree is reused by a later query of the same frame whenever the part's
    surface is exactly the one it was built from, even with a query between that did not need
    it (issue #13: settle's rounds after the pushes and the volume step); a part that moved
    gets a new tree, so a vertex its old surface held but its new one does not is no longer
    reported. The garbage collector is back on after every query."""
    import gc

    collision = importlib.import_module(PACKAGE + ".core.collision")
    topo, body = bd.load_topology(), bd.load_body("average_male")
    layout = parts_mod.part_layout(topo.polygons, topo.parts, topo.root)
    model = settle.Settler(layout, body.rest, topo.polygons).model
    V0 = np.array(body.rest, dtype=np.float64)
    belly, hand = layout.names.index("belly"), layout.names.index("hand.L")
    v = int(np.flatnonzero(layout.label == hand)[0])
    foot = int(np.flatnonzero(layout.label == layout.names.index("foot.R"))[0])
    V1 = V0.copy()
    V1[v] = V0[layout.label == belly].mean(axis=0)   # one hand vertex deep in the belly
    built = []
    real = collision.bvh_class

    class Counting:
        @staticmethod
        def FromPolygons(*args, **kwargs):
            built.append(1)
            return real().FromPolygons(*args, **kwargs)

    def fresh_answer(V, only):
        full = model.fresh()
        full.ignore = model.ignore
        ref = full.penetrations(V)
        return ref.part[ref.vertex == only], ref.depth[ref.vertex == only]

    collision.bvh_class = lambda: Counting
    try:
        assert belly in model.penetrations(V1).part   # the belly's tree is built here
        one = np.zeros(len(V0), dtype=bool)
        V2 = V1.copy()
        V2[foot, 2] += 1e-3                          # a query between that needs no belly tree
        one[foot] = True
        model.penetrations(V2, candidates=one)
        V3 = V2.copy()
        V3[v] += 1e-3                                # the hand vertex moves, the belly does not
        one[:] = False
        one[v] = True
        before = len(built)
        fast = model.penetrations(V3, candidates=one)
        assert len(built) == before                  # the belly's kept tree served
        part, depth = fresh_answer(V3, v)
        assert belly in fast.part and np.array_equal(fast.part, part) and np.array_equal(fast.depth, depth)
        # the belly moves away from the hand vertex: a new tree, and the vertex is out of it
        V4 = V3.copy()
        V4[layout.label == belly] += (0.0, 0.5, 0.0)
        before = len(built)
        moved = model.penetrations(V4, candidates=one)
        assert len(built) > before
        part, depth = fresh_answer(V4, v)
        assert belly not in moved.part and np.array_equal(moved.part, part) and np.array_equal(moved.depth, depth)
    finally:
        collision.bvh_class = real
    assert gc.isenabled()
    gc.disable()
    try:
        model.penetrations(V1)
        assert not gc.isenabled()                    # left as the caller had it
    finally:
        gc.enable()


def test_snapshot_boxes_equal_the_outer_product_formulation():
    """The oriented boxes (issue #13: six column reduceats and per-vertex axis entries) are
    bit for bit those of the (t, 3, 3) outer products and the batched einsum over the
    gathered axes (the solver's rigid step derives its ray step from them)."""
    topo, body = bd.load_topology(), bd.load_body("average_male")
    layout = parts_mod.part_layout(topo.polygons, topo.parts, topo.root)
    model = settle.Settler(layout, body.rest, topo.polygons).model
    rng = np.random.default_rng(3)
    V = np.array(body.rest, dtype=np.float64) * 1.3 + rng.normal(0.0, 2e-3, body.rest.shape) + (0.4, -1.1, 0.2)
    snap = model.snapshot(V)
    SV, starts, sizes = snap["SV"], model._surf_starts, model._surf_sizes
    part = np.repeat(np.arange(len(sizes)), sizes)
    c = np.add.reduceat(SV, starts, axis=0) / sizes[:, None]
    d = SV - np.take(c, part, axis=0)
    scatter = np.add.reduceat(np.einsum("ti,tj->tij", d, d), starts, axis=0)
    axes = np.linalg.eigh(scatter)[1].transpose(0, 2, 1)
    loc = np.einsum("tij,tj->ti", axes[part], d)
    c2, axes2, lo, hi, _ = snap["obb"]
    assert np.array_equal(c2, c) and np.array_equal(axes2, axes)
    assert np.array_equal(lo, np.minimum.reduceat(loc, starts, axis=0))
    assert np.array_equal(hi, np.maximum.reduceat(loc, starts, axis=0))


def test_the_slab_filter_drops_only_points_outside_the_part():
    """The planes around a part's closed surface (issue #13: candidates outside them are not
    cast) keep every point the ray-parity test finds inside, drop most of the box's other
    points, and a posed query gives the same answer with them as without."""
    collision = importlib.import_module(PACKAGE + ".core.collision")
    inside = importlib.import_module(PACKAGE + ".core.inside")
    topo, body = bd.load_topology(), bd.load_body("average_male")
    layout = parts_mod.part_layout(topo.polygons, topo.parts, topo.root)
    model = settle.Settler(layout, body.rest, topo.polygons).model
    posed = bd.skin(topo, body, bd.load_pose(body.name, "sitting"))
    snap = model.snapshot(posed)
    rng = np.random.default_rng(5)
    for name in ("belly", "thigh.L", "hand.R", "head"):
        q = layout.names.index(name)
        lo, hi = snap["aabb"][q]
        P = lo + rng.random((4000, 3)) * (hi - lo)
        tree = model._tree(snap, q)
        ins = inside.inside_vote_tree(tree, P, float(np.linalg.norm(hi - lo)), model.ray_rotation, symmetric=True)
        keep = model._in_slabs(snap, q, P)
        assert ins.any() and keep[ins].all()             # nothing inside is dropped
        assert (~keep[~ins]).mean() > 0.2                # and it does drop points of the box
        assert model._in_slabs(snap, q, snap["sv"][q]).all()
    plain = model.fresh()
    plain.ignore, plain.slabs = model.ignore, False
    tested = {True: 0, False: 0}
    real = collision.inside_vote_tree

    def counting(tree, P, *args, **kwargs):
        tested[current[0]] += len(P)
        return real(tree, P, *args, **kwargs)

    current = [True]
    collision.inside_vote_tree = counting
    try:
        a = model.penetrations(posed)
        current[0] = False
        b = plain.penetrations(posed)
    finally:
        collision.inside_vote_tree = real
    assert len(a.vertex) > 0 and tested[True] < 0.8 * tested[False]
    for x, y in ((a.vertex, b.vertex), (a.part, b.part), (a.nearest, b.nearest), (a.depth, b.depth)):
        assert np.array_equal(x, y)


def test_a_moved_face_that_sweeps_over_a_far_vertex_gets_it_tested():
    """``_near_moved``: the vertices the re-pushes test after a repair moved some. Moving one
    corner of a big face (a coarse mesh) sweeps the face over a vertex of another part that is
    no ring of the moved one: it is tested (a thigh vertex 8 mm inside the other, unseen by the
    ring alone, on a 4,015-vertex character walking; docs/topology.md); a vertex far from every
    moved face is not."""
    from types import SimpleNamespace

    # a big triangle (10 cm) of one part, a small one 5 mm above its middle, one far away
    V = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0],
                  [0.03, 0.03, 0.005], [0.035, 0.03, 0.005], [0.03, 0.035, 0.005],
                  [0.5, 0.5, 0.0], [0.51, 0.5, 0.0], [0.5, 0.51, 0.0]])
    polygons = [[0, 1, 2], [3, 4, 5], [6, 7, 8]]
    corners, _, sizes = mesh._polygon_arrays(polygons)
    fake = SimpleNamespace(A=settle._adjacency(len(V), polygons), _corners=corners,
                           _poly=np.repeat(np.arange(len(sizes)), sizes), margin=2e-4)
    after = V.copy()
    after[0, 2] = 0.02                   # the corner lifted 2 cm: the face passes through 3..5
    moved = np.zeros(len(V), dtype=bool)
    moved[0] = True
    ring = settle._grow(fake.A, moved, 1)
    near = settle._near_moved(fake, V, after, moved)
    assert not ring[3:].any()            # the small triangle is no ring of the moved corner
    assert near[:6].all() and not near[6:].any()
