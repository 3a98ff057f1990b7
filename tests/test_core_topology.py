# SPDX-License-Identifier: GPL-3.0-or-later
"""Characters of another topology (issue #13): template fit, binding, transfer onto the
character's own mesh. Fixtures: MakeHuman bodies remeshed by Blender's modifiers
(``tests/data/remesh_*.npz``, ``tools/make_topology_fixtures.py``)."""

import importlib

import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import PACKAGE

core = importlib.import_module(PACKAGE + ".core")
bd = importlib.import_module(PACKAGE + ".core.body_data")
tf = importlib.import_module(PACKAGE + ".core.template_fit")
bn = importlib.import_module(PACKAGE + ".core.binding")
metrics = importlib.import_module(PACKAGE + ".core.metrics")
parts_mod = importlib.import_module(PACKAGE + ".core.parts")
mesh = importlib.import_module(PACKAGE + ".core.mesh")
settle = importlib.import_module(PACKAGE + ".core.settle")
source_fit = importlib.import_module(PACKAGE + ".core.source_fit")

MM = 1000.0


@pytest.fixture(scope="module")
def topo():
    return bd.load_topology()


@pytest.fixture(scope="module")
def source():
    return bd.load_body("average_male")


def finger_vertices(topo):
    """(n,) bool: template vertices whose strongest skin weight is a finger bone."""
    finger = np.array(["finger" in b for b in topo.bone_names])
    return finger[np.asarray(topo.weights.argmax(axis=1)).ravel()]


@pytest.fixture(scope="module")
def subdiv_fit(topo, source):
    """The average male fitted onto the fat male's Catmull-Clark subdivision (53,514 vertices)."""
    ch = bd.load_remeshed("fat_male_subdiv")
    fit = tf.fit_template(source.rest, topo.polygons, topo.labels(), ch.vertices, ch.polygons)
    return ch, fit


def test_remeshed_fixtures_are_other_topologies(topo):
    names = bd.list_remeshed()
    assert {"fat_male_subdiv", "child_subdiv_decimate", "fat_female_decimate"} <= set(names)
    for name in names:
        ch = bd.load_remeshed(name)
        body = bd.load_body(ch.body)
        assert len(ch.vertices) != len(body.rest)
        assert abs(np.ptp(ch.vertices[:, 2]) - body.height) < 0.01
        assert max(max(p) for p in ch.polygons) == len(ch.vertices) - 1


def test_fit_meets_the_bounds_on_the_subdivided_body(topo, subdiv_fit):
    ch, fit = subdiv_fit
    tris = mesh.triangulate(topo.polygons)
    d = tf.fit_distance(fit.vertices, tris, ch.vertices, mesh.triangulate(ch.polygons))
    # the true correspondence: vertex i < 13,380 of the subdivision is hm08 vertex i (smoothed)
    n = len(fit.vertices)
    err = np.linalg.norm(fit.vertices - ch.vertices[:n], axis=1)
    fingers = finger_vertices(topo)
    print(f"fit {fit.seconds:.1f} s, surface {d}, correspondence body {err[~fingers].mean() * MM:.2f} mm "
          f"(p95 {np.percentile(err[~fingers], 95) * MM:.1f}), fingers {err[fingers].mean() * MM:.2f} mm")
    assert d["mean_mm"] <= 1.5
    assert d["character_to_template_mm"] <= 1.5 and d["template_to_character_mm"] <= 1.5
    assert err[~fingers].mean() * MM <= 10.0
    assert err[fingers].mean() * MM <= 10.0
    # the per-part labels of the character follow the fit
    orig_labels = topo.labels()
    assert np.mean(fit.character_labels[:n] == orig_labels) > 0.97


def test_fit_on_a_decimated_topology(topo, source):
    ch = bd.load_remeshed("child_subdiv_decimate")
    fit = tf.fit_template(source.rest, topo.polygons, topo.labels(), ch.vertices, ch.polygons)
    d = tf.fit_distance(fit.vertices, mesh.triangulate(topo.polygons), ch.vertices,
                        mesh.triangulate(ch.polygons))
    err = tf.correspondence_error(fit.vertices, topo.polygons, bd.load_body(ch.body).rest, ch.vertices)
    print(f"child decimated: surface {d}, correspondence {err.mean() * MM:.2f} mm")
    assert d["mean_mm"] <= 1.5
    assert err.mean() * MM <= 10.0


def test_alignment_recovers_scale_and_facing(source):
    R = tf._rot_z(np.radians(180.0))
    ch = 1.1 * source.rest @ R.T + np.array([0.3, -0.2, 0.5])
    scale, Rf, t = tf.align(source.rest, ch)
    moved = scale * source.rest @ Rf.T + t
    assert scale == pytest.approx(1.1, rel=1e-6)
    assert np.linalg.norm(moved - ch, axis=1).max() < 0.02


def test_fit_rejects_bad_input(topo, source):
    with pytest.raises(tf.FitError, match="13380 vertices but 5 part labels"):
        tf.fit_template(source.rest, topo.polygons, np.zeros(5, dtype=int), source.rest, topo.polygons)
    bad = source.rest.copy()
    bad[3] = np.nan
    with pytest.raises(tf.FitError, match="character has non-finite"):
        tf.fit_template(source.rest, topo.polygons, topo.labels(), bad, topo.polygons)


# --- binding ---------------------------------------------------------------------------

def _rigid(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.array([0.1, 0.2, 0.0])


def test_binding_reproduces_the_rest_and_follows_rigid_motion(topo, source):
    ch = bd.load_remeshed("fat_female_decimate")
    # bind the decimated fat female to her own hm08 mesh (a perfect 'fit')
    template = bd.load_body("fat_female").rest
    b = bn.bind(ch.vertices, template, topo.polygons, topo.labels())
    assert b.far_count == 0
    assert np.abs(bn.evaluate(b, template) - ch.vertices).max() < 1e-9
    R, t = _rigid(0.7)
    moved = bn.evaluate(b, template @ R.T + t)
    assert np.abs(moved - (ch.vertices @ R.T + t)).max() < 1e-9
    flips = bn.flipped_faces(ch.polygons, ch.vertices, moved, b, template @ R.T + t)
    assert flips == {"count": 0, "introduced": 0, "template_flips": 0, "introduced_max_area_mm2": 0.0,
                     "introduced_area_mm2": 0.0}


def test_far_vertices_follow_their_part_rigidly(topo, source):
    lab = topo.labels()
    head = topo.part_names.index("head")
    top = source.rest[np.argmax(source.rest[:, 2])]
    hat = np.array([top + [0.0, 0.0, 0.1], top + [0.05, 0.0, 0.12]])   # 10-12 cm above the head
    pts = np.vstack([source.rest[:50], hat])
    b = bn.bind(pts, source.rest, topo.polygons, lab, max_distance=0.03)
    assert b.far_count == 2 and b.far[-2:].all() and not b.far[:-2].any()
    assert (b.labels[-2:] == head).all()
    # move the head alone, rigidly
    R, t = _rigid(0.3)
    posed = source.rest.copy()
    hv = lab == head
    posed[hv] = source.rest[hv] @ R.T + t
    out = bn.evaluate(b, posed)
    assert np.abs(out[-2:] - (hat @ R.T + t)).max() < 1e-9


def test_binding_rejects_another_template(topo, source):
    b = bn.bind(source.rest[:10], source.rest, topo.polygons, topo.labels())
    with pytest.raises(bn.BindingError, match="template of 13380 vertices, got 12"):
        bn.evaluate(b, source.rest[:12])


# --- end to end ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def subdiv_binding(topo, subdiv_fit):
    """The fat male's own vertices bound to the fitted template, its part layout (labels
    carried through the binding) and its settler."""
    ch, fit = subdiv_fit
    b = bn.bind(ch.vertices, fit.vertices, topo.polygons, topo.labels(), character_polygons=ch.polygons)
    layout = parts_mod.part_layout(ch.polygons, bn.parts_of(b, topo.part_names), topo.root)
    return b, layout, settle.Settler(layout, ch.vertices, ch.polygons)


@pytest.mark.parametrize("pose", ["hand_on_belly", "hand_on_shoulder", "sitting"])
def test_transfer_onto_the_characters_own_mesh(topo, source, subdiv_fit, subdiv_binding, pose):
    """Fit on the remeshed fat male, solve on the template, drive and settle the character's
    vertices; judge penetration, ground, contacts, volumes and flips on the character's own
    mesh (docs/topology.md: the targets of issue #13)."""
    ch, fit = subdiv_fit
    b, layout, settler = subdiv_binding
    posed = bd.skin(topo, source, bd.load_pose("average_male", pose))
    groups = core.detect_contacts(source.rest, posed, topo.polygons, topo.parts, topo.root)
    pose_groups = [g for g in groups if g.pose_driven and not g.is_ground]
    pairs = np.concatenate([np.asarray(g.pairs).reshape(-1, 2) for g in pose_groups])
    result = core.transfer_pose(source.rest, posed, fit.vertices, topo.polygons, topo.parts, topo.root,
                                contacts=groups)
    raw = bn.evaluate(b, result.vertices)
    out, rep = settle.drive(b, result.vertices, settler, ch.vertices, ch.polygons, topo.polygons)
    pen = metrics.penetration(layout, out)
    vol = metrics.volume_error(layout, out, ch.vertices)
    # the source's contact pairs on the character: the point of the character's surface where
    # each template vertex sits (mapped), and the nearest character vertex (strict)
    from scipy.spatial import cKDTree
    points = bn.surface_points(fit.vertices, ch.vertices, ch.polygons)
    mapped = metrics.contacts(points.evaluate(out), pairs, result.threshold)["kept_percent"]
    near = cKDTree(ch.vertices).query(fit.vertices)[1]
    strict = metrics.contacts(out, near[pairs], result.threshold)["kept_percent"]
    flips = bn.flipped_faces(ch.polygons, ch.vertices, out, b, result.vertices, topo.polygons)
    print(pose, b.far_count, metrics.penetration(layout, raw)["max_depth_nonadjacent_mm"], "->",
          pen["max_depth_nonadjacent_mm"], pen["ground_depth_mm"], "kept mapped", mapped, "strict", strict,
          vol["max_abs_percent"], flips, rep)
    assert b.far_count == 0
    assert pen["max_depth_nonadjacent_mm"] <= 2.0
    assert pen["ground_depth_mm"] <= 2.0
    assert mapped >= 95.0
    assert vol["max_abs_percent"] <= 3.0
    # issue #13: no flip introduced by the binding. The binding alone folds 6-29 faces here
    # (faces bridging a crease the solver crushed: groin, armpit, palm, back of the knee,
    # docs/topology.md); the settle step untangles every one of them
    assert rep.folds > 0 and rep.folds_left == 0
    assert flips["introduced"] == 0 and flips["introduced_max_area_mm2"] == 0.0
    # the settle step moves a small share of the character (the creases), never the rest --
    # but a part it brought back to its volume (step 3: a fraction of a mm along its normals)
    A = settle._adjacency(len(ch.vertices), ch.polygons)
    kept = np.isin(layout.label, [layout.names.index(name) for name in rep.volume_parts])
    moved = np.linalg.norm(out - raw, axis=1) > 1e-9
    assert (moved & ~settle._grow(A, kept, 8)).sum() < 0.05 * len(ch.vertices)
    assert vol["max_abs_percent"] <= 1.0 or not rep.volume_parts


def test_settle_drive_in_the_characters_local_space(topo, source, subdiv_fit, subdiv_binding):
    """The add-on's way (``StoredFit.drive``): the binding and the fold repair in the
    character's local space, the pushes in world space through ``matrix`` -- the same result
    as driving in world space, for a turned, scaled and moved character."""
    ch, fit = subdiv_fit
    b, layout, settler = subdiv_binding
    posed = bd.skin(topo, source, bd.load_pose("average_male", "sitting"))
    result = core.transfer_pose(source.rest, posed, fit.vertices, topo.polygons, topo.parts, topo.root)
    world, rep = settle.drive(b, result.vertices, settler, ch.vertices, ch.polygons, topo.polygons)
    c, s_ = np.cos(0.5), np.sin(0.5)
    M = np.array([[2 * c, -2 * s_, 0, 1.0], [2 * s_, 2 * c, 0, -2.0], [0, 0, 2, 0.5], [0, 0, 0, 1]])
    Mi = np.linalg.inv(M)

    def local(X):
        return X @ Mi[:3, :3].T + Mi[:3, 3]

    b_local = bn.bind(local(ch.vertices), local(fit.vertices), topo.polygons, topo.labels(), max_distance=0.015,
                      character_polygons=ch.polygons)
    out, rep_local = settle.drive(b_local, local(result.vertices), settler, local(ch.vertices), ch.polygons,
                                  topo.polygons, matrix=M)
    print(rep, rep_local, np.abs(out - world).max())
    assert rep.folds > 0 and rep_local.folds == rep.folds and rep_local.folds_left == rep.folds_left == 0
    # the same up to the iterative repair's rounding (0.14 mm measured, inside the repaired
    # regions only); every vertex the settle step did not move is the same to 1e-6 m
    gap = np.linalg.norm(out - world, axis=1)
    assert gap.max() < 5e-4 and (gap > 1e-6).sum() <= rep.moved


def test_fit_report_names_the_part_and_how_far(topo, source, subdiv_fit):
    ch, fit = subdiv_fit
    good = tf.fit_report(fit.vertices, topo.polygons, topo.labels(), ch.vertices, ch.polygons,
                         fit.character_labels, topo.part_names)
    assert good["bad"] == [] and good["text"].startswith("fit within 1.5 mm on every part")
    # a fit stopped after its stiffest stage is off, and the report says where
    early = tf.fit_template(source.rest, topo.polygons, topo.labels(), ch.vertices, ch.polygons,
                            settings=tf.FitSettings(stiffness=(50.0,), iterations=1))
    bad = tf.fit_report(early.vertices, topo.polygons, topo.labels(), ch.vertices, ch.polygons,
                        early.character_labels, topo.part_names)
    assert bad["bad"] and bad["worst"][0] == bad["bad"][0] and bad["worst"][1] > 1.5
    assert repr(bad["worst"][0]) in bad["text"] and "mm mean" in bad["text"]


# --- settling the character's own surface ----------------------------------------------------



def test_settle_pushes_vertices_out_of_non_adjacent_parts_and_moves_nothing_else(topo, source):
    """Skinning alone puts the sitting body's belly into its thighs (no solver): the settle
    step, on that mesh's own layout, pushes them out, keeps every vertex away from the
    pushed regions where it was and folds no face."""
    posed = bd.skin(topo, source, bd.load_pose("average_male", "sitting"))
    layout = parts_mod.part_layout(topo.polygons, topo.parts, topo.root)
    before = metrics.penetration(layout, posed)
    s = settle.Settler(layout, source.rest, topo.polygons)
    out, rep = s(posed)
    after = metrics.penetration(layout, out)
    print(before["max_depth_nonadjacent_mm"], before["worst_pair"], "->", after["max_depth_nonadjacent_mm"],
          after["worst_pair"], rep)
    assert before["max_depth_nonadjacent_mm"] > 5.0          # the case is a real one
    assert after["max_depth_nonadjacent_mm"] <= 0.5
    assert after["ground_depth_mm"] <= 0.5
    moved = np.any(out != posed, axis=1)
    assert rep.moved == moved.sum() and 0 < rep.moved < 0.2 * len(posed)
    # only the pushed vertices and their few rings moved
    A = settle._adjacency(len(posed), topo.polygons)
    pushed = before["vertex_depth_m"] > 0
    assert not (moved & ~settle._grow(A, pushed | (posed[:, 2] < 0), s.rings * s.rounds + 1)).any()
    tris = mesh.triangulate(topo.polygons)
    n0, n1 = mesh.face_normals(posed, tris), mesh.face_normals(out, tris)
    assert int((np.einsum("ij,ij->i", n0, n1) <= 0).sum()) == 0


def _slid_past_neighbours(topo, source, tris):
    """The source's rest with one vertex on the back slid 2.5 edge lengths along the surface,
    past its neighbours (its faces fold over); (vertices, that vertex's index)."""
    vn = mesh.vertex_normals(source.rest, tris)
    V = source.rest.copy()
    k = int(np.argmax(source.rest[:, 1] * (np.abs(source.rest[:, 2] - 1.1) < 0.05)))   # on the back
    e = mesh.unique_edges(topo.polygons)
    spacing = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)[(e == k).any(axis=1)].mean()
    tangent = np.cross(vn[k], [0.0, 0.0, 1.0])
    V[k] += 2.5 * spacing * tangent / np.linalg.norm(tangent)
    return V, k


def test_settle_unfolds_marked_faces(topo, source):
    """Faces folded over (one vertex slid past its neighbours along the surface) are relaxed
    by the harmonic fill of their ring; nothing beyond their corners moves."""
    layout = parts_mod.part_layout(topo.polygons, topo.parts, topo.root)
    s = settle.Settler(layout, source.rest, topo.polygons, rounds=0)
    tris = mesh.triangulate(topo.polygons)
    V, k = _slid_past_neighbours(topo, source, tris)
    n0, n1 = mesh.face_normals(source.rest, tris), mesh.face_normals(V, tris)
    from_tri = mesh.triangulate(topo.polygons, return_index=True)[1]
    flipped_tri = np.einsum("ij,ij->i", n0, n1) <= 0
    assert flipped_tri.any()
    flipped = np.zeros(len(topo.polygons), dtype=bool)
    flipped[from_tri[flipped_tri]] = True
    out, rep = s(V, flipped)
    n2 = mesh.face_normals(out, tris)
    assert int((np.einsum("ij,ij->i", n0, n2) <= 0).sum()) == 0
    assert rep.unfolded > 0 and np.linalg.norm(out[k] - source.rest[k]) < 0.005
    corner = np.zeros(len(V), dtype=bool)
    corner[np.unique(np.asarray(topo.polygons)[flipped])] = True
    assert not np.any(out[~corner] != V[~corner])


def test_untangle_repairs_folded_faces_and_moves_only_their_region(topo, source):
    """A vertex slid past its neighbours folds its faces against the bound template normals
    (the mesh bound to itself): ``untangle`` moves the folded faces' corners (one ring) until
    every face agrees again, keeps every other vertex where it was, and leaves the faces that
    were not folded unfolded."""
    tris = mesh.triangulate(topo.polygons)
    b = bn.bind(source.rest, source.rest, topo.polygons, topo.labels())
    check = bn.FlipCheck(b, topo.polygons, source.rest, topo.polygons)
    layout = parts_mod.part_layout(topo.polygons, topo.parts, topo.root)
    s = settle.Settler(layout, source.rest, topo.polygons, rounds=0)
    V, k = _slid_past_neighbours(topo, source, tris)
    bad = settle.introduced_flips(check, V, source.rest)
    assert bad.sum() >= 2
    out, moved = s.untangle(V, bad, check, source.rest)
    assert moved > 0
    assert not settle.introduced_flips(check, out, source.rest).any()
    region = np.zeros(len(V), dtype=bool)
    region[np.concatenate([np.asarray(topo.polygons[f]) for f in np.flatnonzero(bad)])] = True
    assert np.array_equal(out[~region], V[~region])
    # the repaired vertex went back toward where it belongs (not pushed further away)
    assert np.linalg.norm(out[k] - source.rest[k]) < np.linalg.norm(V[k] - source.rest[k])


# --- sources of another topology ------------------------------------------------------------------

def test_a_source_of_another_topology_drives_the_template(topo, source):
    """The decimated fat female (her own skin weights) as the source: the template fitted
    onto her rest and driven by her posed mesh solves onto an hm08 target as well as her
    own hm08 mesh does."""
    src = bd.load_remeshed("fat_female_decimate")
    body = bd.load_body(src.body)
    target = bd.load_body("muscular_male")
    fitted = source_fit.fit_source(source.rest, topo.polygons, topo.labels(), src.vertices, src.polygons)
    assert fitted.binding.far_count == 0
    assert np.abs(source_fit.drive(fitted, src.vertices) - fitted.template_rest).max() < 1e-9
    pose = bd.load_pose(src.body, "hand_on_belly")
    posed_src = bd.skin_remeshed(topo, src, pose)
    tposed = source_fit.drive(fitted, posed_src)
    truth = bd.skin(topo, body, pose)
    rest_err = np.linalg.norm(fitted.template_rest - body.rest, axis=1).mean() * MM
    posed_err = np.linalg.norm(tposed - truth, axis=1).mean() * MM
    gt = bd.ground_truth(topo, src.body, "muscular_male", "hand_on_belly")
    ev = metrics.Evaluator(target.rest, topo.polygons, topo.parts, topo.root)
    out = {}
    for how, (rest, posed) in {"cross": (fitted.template_rest, tposed), "same": (body.rest, truth)}.items():
        groups = core.detect_contacts(rest, posed, topo.polygons, topo.parts, topo.root)
        pairs = np.concatenate([np.asarray(g.pairs).reshape(-1, 2) for g in groups
                                if g.pose_driven and not g.is_ground])
        r = core.transfer_pose(rest, posed, target.rest, topo.polygons, topo.parts, topo.root, contacts=groups)
        out[how] = ev(r.vertices, gt, pairs, r.threshold)
    c, s = out["cross"], out["same"]
    print(f"rest {rest_err:.1f} mm, posed {posed_err:.1f} mm; PVE {c['pve_mm']:.1f} ({s['pve_mm']:.1f}), "
          f"depth {c['max_depth_nonadjacent_mm']:.2f} ({s['max_depth_nonadjacent_mm']:.2f}), "
          f"kept {c['contacts_kept_percent']:.1f} ({s['contacts_kept_percent']:.1f})")
    # the posed template is the posed body up to the fit's correspondence error
    assert posed_err <= rest_err + 3.0
    assert c["pve_mm"] <= s["pve_mm"] + 5.0
    assert c["max_depth_nonadjacent_mm"] <= 2.0 and c["ground_depth_mm"] <= 2.0
    assert c["contacts_kept_percent"] >= 95.0
    assert c["volume_error_max_percent"] <= 3.0


def test_drive_rejects_another_mesh(topo, source):
    src = bd.load_remeshed("fat_female_decimate")
    b = bn.bind(source.rest[:20], src.vertices, src.polygons, np.zeros(len(src.vertices), dtype=int))
    fitted = source_fit.FittedSource(template_rest=source.rest[:20], binding=b,
                                     source_labels=np.zeros(len(src.vertices), dtype=int), fit=None)
    with pytest.raises(bn.BindingError, match=f"the source has {len(src.vertices)} vertices"):
        source_fit.drive(fitted, source.rest)
    assert source_fit.drive(fitted, np.stack([src.vertices] * 2)).shape == (2, 20, 3)


# --- a character in another pose than the template's ------------------------------------------

@pytest.fixture(scope="module")
def t_pose_character(topo):
    """The decimated fat female skinned into a T-pose (her own skin weights), her bone heads
    in that pose, and her hm08 mesh in the same pose (the true correspondence)."""
    ch = bd.load_remeshed("fat_female_decimate")
    body = bd.load_body(ch.body)
    pose = bd.load_pose(ch.body, "t_pose")
    G = bd.bone_transforms(topo.bone_parents, body.bone_heads, pose.rotations, pose.root_translation)[0]
    heads = np.einsum("bij,bj->bi", G[:, :, :3], body.bone_heads) + G[:, :, 3]
    return ch, bd.skin_remeshed(topo, ch, pose), heads, bd.skin(topo, body, pose), body


def test_prepose_fits_a_t_pose_character_with_an_a_pose_template(topo, source, t_pose_character):
    """The T-pose character unposed into the template's A-pose through the pre-pose's bone
    rotations (``prepose``, yaw from the joints; ``prepose_space="template"``), the template
    fitted there, brought back and polished in the T-pose. Measured 0.25 mm mean surface
    distance and 15.6 mm mean correspondence error (the same character in the A-pose:
    0.28 mm, 14.6 mm; fitting in the T-pose, the earlier way: 1.76 mm, 21.9 mm): the surface
    bound (1.5 mm) is met; the correspondence bound (10 mm) is the subdivided fixtures' (the
    subdivided fat male in a T-pose: 5.9 mm) and this decimated fat female misses it in the
    A-pose too (docs/topology.md)."""
    ch, verts, heads, truth, body = t_pose_character
    fit = tf.fit_template(source.rest, topo.polygons, topo.labels(), verts, ch.polygons,
                          template_landmarks=source.bone_heads, character_landmarks=heads,
                          prepose=(topo.weights, topo.bone_parents))
    d = tf.fit_distance(fit.vertices, mesh.triangulate(topo.polygons), verts, mesh.triangulate(ch.polygons))
    err = tf.correspondence_error(fit.vertices, topo.polygons, truth, verts)
    # unposed, the fit is in the template's pose (the character's bone lengths, the
    # template's directions): far nearer the character's own A-pose rest than in the T-pose
    tt, ct = mesh.triangulate(topo.polygons), mesh.triangulate(ch.polygons)
    back = tf.fit_distance(tf.unpose(fit.vertices, fit.prepose), tt, ch.vertices, ct)
    posed = tf.fit_distance(fit.vertices, tt, ch.vertices, ct)
    print(f"T-pose with pre-pose: surface {d}, correspondence {err.mean() * MM:.2f} mm "
          f"(p95 {np.percentile(err, 95) * MM:.1f}); vs the A-pose rest: unposed {back['mean_mm']:.2f} mm, "
          f"posed {posed['mean_mm']:.2f} mm")
    assert fit.prepose is not None and fit.prepose.shape == (len(source.rest), 3, 4)
    assert d["mean_mm"] <= 1.5
    assert err.mean() * MM <= 18.0
    assert back["mean_mm"] <= 0.5 * posed["mean_mm"]


def wrong_fingers(topo, fitted, character, polygons, character_weights, side):
    """(her vertices of one hand ("L", "R"), those bound to a template finger or the palm other
    than their own): the group (palm = wrist and metacarpals, finger1..finger5) of largest
    summed skin weight, hers by her own hm08 weights, the template's at the bound
    triangle's corner of largest weight (bench/finger_registration.py)."""
    names = list(topo.bone_names)
    groups = np.zeros((len(names), 6))
    for j, b in enumerate(names):
        if b.endswith(f".{side}") and (b.startswith("wrist") or b.startswith("metacarpal")):
            groups[j, 0] = 1.0
        elif b.endswith(f".{side}") and b.startswith("finger"):
            groups[j, int(b[6])] = 1.0
    own = np.asarray(character_weights @ groups)
    hand = own.sum(1) > 0.5
    b = bn.bind(character, fitted, topo.polygons, topo.labels(), character_polygons=polygons)
    corner = b.triangles[np.arange(len(character)), np.argmax(b.weights, axis=1)]
    theirs = np.asarray(topo.weights @ groups)[corner]
    return int(hand.sum()), int((own[hand].argmax(1) != theirs[hand].argmax(1)).sum())


@pytest.mark.parametrize("joints", ["all_bones", "from_shape"])
def test_prepose_fit_registers_the_fingers_finger_by_finger(topo, source, t_pose_character, joints):
    """The T-pose character's hands, each registered onto the template's by a similarity tried
    from 12 twists (``hands``: in her pose before the unposing, then as the inner fit's guides):
    her fingers are bound to the template's own fingers. Measured (docs/topology.md, "Fingers
    registered finger by finger"): of her ~600 vertices per hand, 12-15 (all bones, exact
    joints) and 22-37 (joints from her shape) on another finger or the palm; 183-187 and
    323-329 without (the fingers one finger off); 24-34 in her A-pose fit."""
    spp = importlib.import_module(PACKAGE + ".core.shape_prepose")
    rl = importlib.import_module(PACKAGE + ".core.rig_landmarks")
    import dataclasses

    ch, verts, heads, truth, body = t_pose_character
    names = list(topo.bone_names)
    # the MPFB rig onto hers (her T-pose heads), or onto itself for the estimate from her shape
    marks, _ = rl.rig_landmarks(names, topo.bone_parents, source.bone_heads, names,
                                heads if joints == "all_bones" else source.bone_heads, names,
                                topo.weights.toarray(), source.rest)
    settings = tf.FitSettings()
    character_heads = marks.character_heads
    if joints == "from_shape":   # as Fit Template without an armature (operators.fit.compute_fit)
        limbs = {n: k for k, n in enumerate(marks.canonical) if n in spp.LIMBS}
        character_heads = spp.estimate(source.rest, marks.template_heads, marks.parents, marks.weights, limbs,
                                       verts).character_heads
        settings = dataclasses.replace(settings, landmark_weight=0.0)
    hands = [k for k, n in enumerate(marks.canonical) if n in ("LeftHand", "RightHand")]
    assert len(hands) == 2
    fit = tf.fit_template(source.rest, topo.polygons, topo.labels(), verts, ch.polygons, settings,
                          template_landmarks=marks.template_heads, character_landmarks=character_heads,
                          prepose=(marks.weights, marks.parents), hands=hands)
    weights = bd.remeshed_weights(topo, ch)
    counts = {side: wrong_fingers(topo, fit.vertices, verts, ch.polygons, weights, side) for side in "RL"}
    d = tf.fit_distance(fit.vertices, mesh.triangulate(topo.polygons), verts, mesh.triangulate(ch.polygons))
    print(f"{joints}: wrong finger {counts}, surface {d['mean_mm']:.2f} mm, fit {fit.cpu_seconds:.1f} s CPU")
    for side, (count, wrong) in counts.items():
        assert count > 500
        assert wrong <= 0.1 * count, (side, wrong, count)
    assert d["mean_mm"] <= 1.5


def test_register_hand_finds_the_twist(topo, source):
    """A template hand turned by 100 degrees about its long axis and moved 3 cm: the
    registration from 12 twists turns it back (the fingers on their own fingers)."""
    sh = importlib.import_module(PACKAGE + ".core.shape_prepose")
    hand = np.flatnonzero(np.asarray(topo.labels()) == list(topo.part_names).index("hand.R"))
    tris = mesh.triangulate(topo.polygons)
    normals = mesh.vertex_normals(source.rest, tris)
    P = source.rest[hand]
    _, vec = np.linalg.eigh(np.cov((P - P.mean(0)).T))
    Q0 = sh._about(vec[:, -1], 100.0)
    Q = (P - P.mean(0)) @ Q0.T + P.mean(0) + [0.0, 0.03, 0.0]
    s, R, t, score = tf.register_hand(P, normals[hand], Q, normals[hand] @ Q0.T, Q.mean(0), vec[:, -1],
                                      start=(1.0, np.eye(3), Q.mean(0) - P.mean(0)))
    moved = s * P @ R.T + t
    print(f"scale {s:.3f}, score {score * MM:.2f} mm, vertex error {np.abs(moved - Q).max() * MM:.2f} mm")
    assert np.linalg.norm(moved - Q, axis=1).max() < 1e-3


def test_prepose_transforms_put_the_bones_on_the_characters_and_unpose_inverts(topo, source):
    """Heads of a posed body: every bone's transform takes its template head to the
    character's; the skinned pre-pose of the body's own rest lands near its posed mesh, and
    ``unpose`` undoes the pre-pose exactly."""
    body = bd.load_body("fat_female")
    pose = bd.load_pose("fat_female", "t_pose")
    G = bd.bone_transforms(topo.bone_parents, body.bone_heads, pose.rotations, pose.root_translation)[0]
    heads = np.einsum("bij,bj->bi", G[:, :, :3], body.bone_heads) + G[:, :, 3]
    P = tf.prepose_transforms(topo.bone_parents, body.bone_heads, heads)
    moved = np.einsum("bij,bj->bi", P[:, :, :3], body.bone_heads) + P[:, :, 3]
    assert np.abs(moved - heads).max() < 1e-9
    blended = tf._blend(topo.weights, P)
    pre = np.einsum("nij,nj->ni", blended[:, :, :3], body.rest) + blended[:, :, 3]
    posed = bd.skin(topo, body, pose)
    before = np.linalg.norm(body.rest - posed, axis=1).mean()
    after = np.linalg.norm(pre - posed, axis=1).mean()
    print(f"rest vs T-pose {before * MM:.1f} mm, pre-posed vs T-pose {after * MM:.1f} mm")
    assert after < 0.25 * before
    assert np.abs(tf.unpose(pre, blended) - body.rest).max() < 1e-6


def test_a_body_of_other_proportions_gets_its_parts_where_they_are(topo, source):
    """A character whose legs are shorter than the template's (the decimated child with
    everything below 47 % of the height squeezed to 85 %, the rest lowered with it: the
    crotch 3 cm lower than the scaled template's). The similarity alignment leaves the
    template's thighs too high; matched within parts from that start the fit kept them
    there (thighs 53 mm, body 15.7 mm mean off). The stiff stages now match in any part,
    by position and normal (``template_fit._free_matches``): measured 24 mm and 5.6 mm."""
    ch = bd.load_remeshed("child_subdiv_decimate")
    original = bd.load_body(ch.body).rest

    def shorter_legs(v):
        v = np.array(v, dtype=np.float64)
        z0 = original[:, 2].min()
        crotch = z0 + 0.47 * np.ptp(original[:, 2])
        v[:, 2] = np.where(v[:, 2] < crotch, z0 + (v[:, 2] - z0) * 0.85, v[:, 2] - 0.15 * (crotch - z0))
        return v

    character, truth = shorter_legs(ch.vertices), shorter_legs(original)
    fit = tf.fit_template(source.rest, topo.polygons, topo.labels(), character, ch.polygons)
    err = tf.correspondence_error(fit.vertices, topo.polygons, truth, character) * MM
    part = topo.labels()[cKDTree(truth).query(character)[1]]
    thighs = np.isin(part, [topo.part_names.index("thigh.L"), topo.part_names.index("thigh.R")])
    print(f"shorter legs: correspondence {err.mean():.1f} mm, thighs {err[thighs].mean():.1f} mm")
    assert err.mean() <= 10.0
    assert err[thighs].mean() <= 35.0


def test_a_mitten_hand_keeps_its_contacts_on_its_own_mesh(topo, source):
    """A voxel remesh (7 mm, decimated: the fingers fused into a mitten) sitting with the
    hands clasped on the lap. The binding ties the mitten's palm between two fingers to one
    of them, so when the solve moves the fingers apart the character's palm points stay
    with the other finger: 86.4 % of the pairs kept on her mesh while the template kept
    99.9 %. The settle step now moves the character's surface onto the template where it
    touches a non-adjacent part (``Settler.contact_snap``): 97.5 % measured; the bounds of
    issue 13 on her own mesh."""
    ch = bd.load_remeshed("fat_female_voxel")
    fit = tf.fit_template(source.rest, topo.polygons, topo.labels(), ch.vertices, ch.polygons)
    b = bn.bind(ch.vertices, fit.vertices, topo.polygons, topo.labels(), character_polygons=ch.polygons)
    layout = parts_mod.part_layout(ch.polygons, bn.parts_of(b, topo.part_names), topo.root)
    settler = settle.Settler(layout, ch.vertices, ch.polygons)
    posed = bd.skin(topo, source, bd.load_pose("average_male", "sitting"))
    groups = core.detect_contacts(source.rest, posed, topo.polygons, topo.parts, topo.root)
    pairs = np.concatenate([np.asarray(g.pairs).reshape(-1, 2) for g in groups if g.pose_driven and not g.is_ground])
    result = core.transfer_pose(source.rest, posed, fit.vertices, topo.polygons, topo.parts, topo.root,
                                contacts=groups)
    points = bn.surface_points(fit.vertices, ch.vertices, ch.polygons)
    kept = {}
    for keep in (False, True):
        out, rep = settle.drive(b, result.vertices, settler, ch.vertices, ch.polygons, topo.polygons,
                                keep_contacts=keep)
        kept[keep] = metrics.mapped_contacts(points, out, pairs, result.threshold)["kept_percent"]
    print(f"mitten hands, sitting: kept {kept[False]:.1f} -> {kept[True]:.1f} % ({rep.snapped} points snapped)")
    assert rep.snapped > 0
    assert kept[True] >= 95.0
    pen = metrics.penetration(layout, out)
    assert pen["max_depth_nonadjacent_mm"] <= 2.0 and pen["ground_depth_mm"] <= 2.0
    assert metrics.volume_error(layout, out, ch.vertices)["max_abs_percent"] <= 3.0
    assert rep.folds_left == 0
    assert bn.flipped_faces(ch.polygons, ch.vertices, out, b, result.vertices, topo.polygons)["introduced"] == 0
