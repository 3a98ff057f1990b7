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
