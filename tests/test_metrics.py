# SPDX-License-Identifier: GPL-3.0-or-later
"""Metrics on hand-made meshes with known answers."""

import importlib

import numpy as np
import pytest

from conftest import PACKAGE

metrics = importlib.import_module(PACKAGE + ".core.metrics")
errors = importlib.import_module(PACKAGE + ".core.errors")
parts_mod = importlib.import_module(PACKAGE + ".core.parts")


def grid_bar(length=4, k=4):
    """A closed box [0, length] x [-0.5, 0.5]^2 (metres) made of outward quads,
    k cells per metre; parts "p0".."p{length-1}" are the unit slabs along x
    (a vertex at an integer x > 0 belongs to the slab on its right)."""
    nx, ny = length * k, k
    index = {}
    verts = []

    def vid(i, j, l):
        key = (i, j, l)
        if key not in index:
            index[key] = len(verts)
            verts.append((i / k, j / k - 0.5, l / k - 0.5))
        return index[key]

    quads = []
    dims = (nx, ny, ny)
    for axis in range(3):
        u, w = [a for a in range(3) if a != axis]
        for side in (0, dims[axis]):
            for a in range(dims[u]):
                for b in range(dims[w]):
                    corners = []
                    for da, db in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        c = [0, 0, 0]
                        c[axis], c[u], c[w] = side, a + da, b + db
                        corners.append(vid(*c))
                    p = np.array([verts[c] for c in corners])
                    normal = np.cross(p[2] - p[0], p[3] - p[1])
                    outward = 1.0 if side else -1.0
                    if normal[axis] * outward < 0:
                        corners = corners[::-1]
                    quads.append(corners)
    v = np.array(verts, dtype=np.float64)
    slab = np.minimum(np.floor(v[:, 0] + 1e-9), length - 1).astype(int)
    parts = {f"p{s}": np.flatnonzero(slab == s) for s in range(length)}
    return v, np.array(quads), parts


@pytest.fixture
def bar():
    v, quads, parts = grid_bar()
    return v, quads, parts, parts_mod.part_layout(quads, parts, "p1")


# --- PVE, contacts, ground, sequences ------------------------------------------------------

def test_pve_removes_the_mean_translation():
    gt = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    result = gt + [5.0, -2.0, 1.0]
    assert metrics.pve(result, gt) == pytest.approx(0.0, abs=1e-9)
    result[:2, 0] += 0.003
    result[2:, 0] -= 0.003  # mean translation unchanged: every vertex 3 mm off
    assert metrics.pve(result, gt) == pytest.approx(3.0)


def test_pve_rejects_mismatched_counts():
    with pytest.raises(errors.TransferError, match="3 vertices, expected 4"):
        metrics.pve(np.zeros((4, 3)), np.zeros((3, 3)))


def test_contacts_known_gaps():
    v = np.array([[0, 0, 0], [0.004, 0, 0], [1, 0, 0], [1, 0.02, 0], [2, 0, 0], [2, 0, 0.009]])
    pairs = [(0, 1), (2, 3), (4, 5)]
    c = metrics.contacts(v, pairs, threshold=0.01)
    assert c["kept_percent"] == pytest.approx(200.0 / 3.0)
    assert c["min_gap_mm"] == pytest.approx(4.0)
    assert c["worst_group_gap_mm"] == pytest.approx(4.0)
    by_group = metrics.contacts(v, pairs, threshold=0.01, groups=[0, 1, 1])
    # group 1's closest pair is 9 mm apart: the worst contact
    assert by_group["worst_group_gap_mm"] == pytest.approx(9.0)
    assert metrics.contacts(v, [], 0.01)["kept_percent"] is None
    with pytest.raises(errors.TransferError, match="6 vertices"):
        metrics.contacts(v, [(0, 6)], 0.01)


def test_ground_depth():
    v = np.array([[0, 0, 0.5], [0, 0, -0.02], [0, 0, 0.0]])
    assert metrics.ground_depth(v) == pytest.approx(20.0)
    assert metrics.ground_depth(v, ground=-0.5) == 0.0


def test_jitter_is_zero_for_uniform_motion_and_known_for_acceleration():
    t = np.arange(6, dtype=float)
    base = np.random.default_rng(1).normal(size=(5, 3))
    uniform = base[None] + t[:, None, None] * [0.01, 0.0, 0.0]
    assert metrics.jitter(uniform) == pytest.approx(0.0, abs=1e-9)
    accel = base[None] + (t ** 2)[:, None, None] * [0.0, 0.001, 0.0]
    assert metrics.jitter(accel) == pytest.approx(2.0)  # second difference 2 * 1 mm


def test_foot_skating_counts_only_vertices_in_ground_contact():
    f = 5
    frames = np.zeros((f, 3, 3))
    frames[:, 0, 0] = np.arange(f) * 0.002     # on the ground, slides 2 mm a frame
    frames[:, 1, 2] = 1.0                      # in the air, moving fast
    frames[:, 1, 0] = np.arange(f) * 0.1
    frames[:, 2, 2] = [0, 0, 0.2, 0.2, 0.2]   # lifts off after frame 1; stands still before
    assert metrics.foot_skating(frames) == pytest.approx((4 * 2.0 + 0.0) / 5)
    frames[:, :, 2] += 1.0
    assert metrics.foot_skating(frames) is None


# --- Part-based metrics on the bar --------------------------------------------------------

def test_bar_fixture_has_unit_part_volumes(bar):
    v, quads, parts, layout = bar
    vol = importlib.import_module(PACKAGE + ".core.volume").part_volumes(layout, v)
    assert np.allclose(vol, 1.0)


def test_volume_error_known_scale(bar):
    v, quads, parts, layout = bar
    r = metrics.volume_error(layout, v * 1.1 + [3.0, 0.0, 0.0], v)
    for name in parts:
        assert r["per_part"][name] == pytest.approx(33.1)
    assert r["max_abs_percent"] == pytest.approx(33.1)


def test_no_penetration_on_the_rest_bar(bar):
    v, quads, parts, layout = bar
    p = metrics.penetration(layout, v)
    assert p["count"] == 0 and p["max_depth_mm"] == 0.0 and p["ground_depth_mm"] == 500.0


def _push_cap(v, parts, x):
    """Move the interior vertices of the bar's far cap (x = 4) to x (metres)."""
    moved = v.copy()
    cap = np.flatnonzero((v[:, 0] == 4.0) & (np.abs(v[:, 1]) < 0.5) & (np.abs(v[:, 2]) < 0.5))
    moved[cap, 0] = x
    return moved, cap


def test_penetration_of_a_non_adjacent_part_known_count_and_depth(bar):
    v, quads, parts, layout = bar
    moved, cap = _push_cap(v, parts, 0.3)   # p3's cap pushed into p0 = box [0, 1]
    p = metrics.penetration(layout, moved)
    assert len(cap) == 9
    assert p["count"] == 9
    assert p["percent"] == pytest.approx(900.0 / len(v))
    # depth = distance to p0's closed surface: min(0.3 to x = 0, 0.5 - max(|y|, |z|))
    y, z = moved[cap, 1], moved[cap, 2]
    expected = np.minimum(0.3, 0.5 - np.maximum(np.abs(y), np.abs(z))).max()
    assert p["max_depth_mm"] == pytest.approx(expected * 1000.0, abs=1e-3)
    assert p["max_depth_mm"] == pytest.approx(300.0, abs=1e-3)
    assert p["by_pair"] == {"p3>p0": 9}
    assert p["count_nonadjacent"] == 9 and p["max_depth_nonadjacent_mm"] == p["max_depth_mm"]


def test_penetration_between_adjacent_parts_only_away_from_the_joint(bar):
    v, quads, parts, layout = bar
    moved, cap = _push_cap(v, parts, 2.1)   # p3's cap into p2, 0.9-0.97 m from their joint
    # the seam radius is sqrt(0.5) m: 1.5 radii (1.06 m) exclude the cap ...
    assert metrics.penetration(layout, moved)["count"] == 0
    # ... 1.2 radii (0.85 m) still exclude the seam ring (on both parts' surfaces) but not the cap
    p = metrics.penetration(layout, moved, joint_radius_factor=1.2)
    assert p["by_pair"] == {"p3>p2": 9}
    assert p["count"] == 9 and p["count_nonadjacent"] == 0 and p["max_depth_nonadjacent_mm"] == 0.0
    assert p["max_depth_mm"] > 0.0
    # the same vertices 1.8 m from the joint (in p1, not adjacent to p3) count
    moved, cap = _push_cap(v, parts, 1.2)
    assert metrics.penetration(layout, moved)["count"] == 9


def test_a_point_outside_every_part_is_not_counted(bar):
    v, quads, parts, layout = bar
    moved, cap = _push_cap(v, parts, 4.5)   # the cap bulges out: outside every other part
    assert metrics.penetration(layout, moved)["count"] == 0
    moved[cap, 1] -= 2.0                      # and far to the side of the bar
    assert metrics.penetration(layout, moved)["count"] == 0


def test_surface_contacts_count_contact_with_the_part_anywhere(bar):
    v, quads, parts, layout = bar
    # pair a p3 vertex with a p0 vertex; move the p3 vertex 5 mm above p0's top face
    p3 = parts["p3"]
    i = p3[np.argmax(v[p3, 0])]
    moved = v.copy()
    moved[i] = [0.5, 0.1, 0.505]
    pairs = np.array([[i, 0]])                # vertex 0 is a p0 corner, ~0.7 m away
    strict = metrics.contacts(moved, pairs, threshold=0.01)
    surface = metrics.surface_contacts(layout, moved, pairs, threshold=0.01)
    assert strict["kept_percent"] == 0.0
    assert surface["kept_percent"] == 100.0
    assert surface["worst_group_gap_mm"] == pytest.approx(5.0, abs=1e-3)  # BVHTree is float32
    assert metrics.surface_contacts(layout, moved, pairs, threshold=0.004)["kept_percent"] == 0.0
    # either side of a pair may be the one that touches
    assert metrics.surface_contacts(layout, moved, pairs[:, ::-1], threshold=0.01)["kept_percent"] == 100.0


# --- Shape error ---------------------------------------------------------------------------

def _octahedron():
    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)
    tris = [(0, 2, 4), (2, 1, 4), (1, 3, 4), (3, 0, 4), (2, 0, 5), (1, 2, 5), (3, 1, 5), (0, 3, 5)]
    return v, np.array(tris)


def test_shape_error_known_answers():
    v, tris = _octahedron()
    # every Laplacian offset of the unit octahedron has length 1 m (neighbour mean = origin)
    assert metrics.shape_error(v, v, tris) == pytest.approx(0.0, abs=1e-9)
    assert metrics.shape_error(2.0 * v, v, tris) == pytest.approx(1000.0)
    c, s = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    assert metrics.shape_error(v @ rot.T + 4.0, v, tris) == pytest.approx(0.0, abs=1e-6)


# --- The summary -----------------------------------------------------------------------------

def test_evaluate_summary(bar):
    v, quads, parts, layout = bar
    moved, cap = _push_cap(v, parts, 0.3)
    moved[:, 2] += 0.5 - 0.01                 # 1 cm below the ground
    pairs = np.array([[cap[0], 0], [cap[1], cap[2]]])
    r = metrics.evaluate(moved, v, quads, parts, "p1", ground_truth=moved,
                         contact_pairs=pairs, threshold=0.3)
    assert r["pve_mm"] == pytest.approx(0.0, abs=1e-9)
    assert r["penetration_count"] == 9
    assert r["ground_depth_mm"] == pytest.approx(10.0)
    assert r["lowest_point_mm"] == pytest.approx(-10.0)
    assert r["contacts_kept_percent"] == pytest.approx(50.0)
    # surface variant: cap[0] is <= 0.3 m deep in p0, cap[1] lies on p3's own surface
    assert r["contacts_surface_kept_percent"] == pytest.approx(100.0)
    assert r["volume_worst_part"] == "p3" and r["volume_error_per_part"]["p0"] == pytest.approx(0.0)
    assert r["shape_error_mm"] > 0.0
    assert set(r) >= {"max_depth_mm", "penetration_percent", "volume_error_max_percent",
                      "contact_min_gap_mm", "contact_threshold_mm"}
    quiet = metrics.evaluate(v, v, quads, parts, "p1")
    assert quiet["pve_mm"] is None and quiet["contacts_kept_percent"] is None
    assert quiet["penetration_count"] == 0 and quiet["volume_error_max_percent"] == pytest.approx(0.0)


def test_the_worst_part_pair_and_per_vertex_depth_and_contact_state(bar):
    v, quads, parts, layout = bar
    moved, cap = _push_cap(v, parts, 0.3)   # p3's cap 0.3 m into p0
    p = metrics.penetration(layout, moved)
    assert p["worst_pair"] == "p3>p0" and p["depth_by_pair_mm"]["p3>p0"] == pytest.approx(300.0, abs=1e-3)
    depth = p["vertex_depth_m"]
    assert depth.shape == (len(v),) and set(np.flatnonzero(depth > 0)) == set(cap)
    assert depth.max() * 1000.0 == pytest.approx(p["max_depth_mm"])
    assert metrics.penetration(layout, v)["worst_pair"] is None

    pairs = np.array([[cap[0], 0], [cap[1], cap[2]]])   # cap[0]-0 far apart (lost), cap[1]-cap[2] close
    r = metrics.Evaluator(v, quads, parts, "p1")(moved, contact_pairs=pairs, threshold=0.3, per_vertex=True)
    assert r["penetration_worst_pair"] == "p3>p0"
    assert r["penetration_worst_pair_depth_mm"] == pytest.approx(300.0, abs=1e-3)
    per = r["per_vertex"]
    assert np.allclose(per["inside_depth_mm"], depth * 1000.0, atol=1e-3)
    expected = np.zeros(len(v), dtype=np.int8)
    expected[[cap[0], 0]] = -1
    expected[[cap[1], cap[2]]] = 1
    assert np.array_equal(per["contact"], expected)
    assert "per_vertex" not in metrics.Evaluator(v, quads, parts, "p1")(moved)  # only when asked
