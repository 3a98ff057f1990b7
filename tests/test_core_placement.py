# SPDX-License-Identifier: GPL-3.0-or-later
"""Placement, units and islands through ``core`` on the fixture bodies: the result does not
depend on how the Target stands (turned, lying, moved), moves with the Source rig, and sizes
or segmentations that cannot be right are refused with a message naming them."""

import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import body_data, errors, placement

# Invariance holds whatever the iteration count; two keep the test quick.
FAST = core.Settings(max_iterations=2)
OFFSET = np.array([2.0, -1.5, 0.3])


def rot_z(degrees):
    t = np.radians(degrees)
    return np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1.0]])


def rot_x(degrees):
    t = np.radians(degrees)
    return np.array([[1.0, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])


@pytest.fixture(scope="module")
def case():
    topo = body_data.load_topology()
    source = body_data.load_body("average_male")
    pose = body_data.load_pose("average_male", "hand_on_belly")
    posed = np.asarray(body_data.skin(topo, source, pose, frames=[0])).reshape(-1, 3)
    target = body_data.load_body("child").rest
    aligned = core.transfer_pose(source.rest, posed, target, topo.polygons, topo.parts, topo.root, FAST)
    return topo, source.rest, posed, target, aligned


def mean_mm(a, b):
    return float(np.linalg.norm(a - b, axis=1).mean() * 1000)


@pytest.mark.parametrize("name, rotation, words", [
    ("turned 90", rot_z(90), ["Target turned 90° about Z"]),
    ("turned 180", rot_z(180), ["Target turned 180° about Z"]),
    ("lying on its back", rot_x(90), ["Target was lying", "-Y"]),
])
def test_the_target_placement_does_not_change_the_result(case, name, rotation, words):
    topo, source, posed, target, aligned = case
    moved = target @ rotation.T + OFFSET
    res = core.transfer_pose(source, posed, moved, topo.polygons, topo.parts, topo.root, FAST)
    # before: 242 mm (turned 90°), 335 mm (180°), 768 mm (lying) mean off the aligned scene's result
    assert mean_mm(res.vertices, aligned.vertices) < 1.0, name
    assert np.ptp(res.vertices[:, 2]) == pytest.approx(np.ptp(aligned.vertices[:, 2]), abs=1e-3)
    assert aligned.placement == []
    text = " ".join(res.placement)
    assert all(w in text for w in words), res.placement


@pytest.mark.parametrize("rotation", [rot_z(90), rot_z(180)])
def test_the_result_moves_with_a_turned_and_moved_source_rig(case, rotation):
    topo, source, posed, target, aligned = case
    shift = OFFSET * [1, 1, 0]   # along the ground: the ground stays the scene's (z = ground_height)
    res = core.transfer_pose(source @ rotation.T + shift, posed @ rotation.T + shift, target,
                             topo.polygons, topo.parts, topo.root, FAST)
    # before: 256 mm (90°) and 335 mm (180°) mean off
    assert mean_mm(res.vertices, aligned.vertices @ rotation.T + shift) < 1.0


def test_an_animation_does_not_depend_on_the_target_placement():
    topo = body_data.load_topology()
    source = body_data.load_body("average_male")
    walk = np.asarray(body_data.skin(topo, source, body_data.load_pose("average_male", "walk"), frames=[0, 1]))
    target = body_data.load_body("child").rest
    s = core.Settings(max_iterations=2)

    def run(t):
        return core.transfer_animation(source.rest, walk, t, topo.polygons, topo.parts, topo.root, s,
                                       filter_strength=0.0)

    ref, turned = run(target), run(target @ rot_z(90).T + OFFSET)
    assert ref.placement == [] and "turned 90° about Z" in turned.placement[0]
    for k in range(2):
        assert mean_mm(turned.frames[k], ref.frames[k]) < 1.0, k


def test_a_lying_or_upside_down_source_is_refused_naming_its_axis(case):
    topo, source, posed, target, _ = case
    names = {"source": "Source 'Walker'"}
    with pytest.raises(errors.PlacementError, match=r"Source 'Walker' does not stand upright.*along -Y, 88° from Z"):
        placement.place(source @ rot_x(90).T, posed @ rot_x(90).T, target, topo.polygons, names=names)
    with pytest.raises(errors.PlacementError, match="upside down"):
        placement.place(source @ rot_x(180).T, posed @ rot_x(180).T, target, topo.polygons)
    # standing, turned any way about Z: accepted
    placement.place(source @ rot_z(137).T, posed, target, topo.polygons)


def test_every_fixture_body_stands_and_fits_within_a_degree_of_the_others():
    bodies = [body_data.load_body(name).rest for name in body_data.list_bodies()]
    assert len(bodies) >= 3
    for a in bodies:
        axis, degrees, fraction = placement.long_axis(a)
        assert degrees < 5 and fraction > 0.55
        for b in bodies:
            pl = placement.target_alignment(a, b)
            assert pl.lines == [] and np.array_equal(pl.rotation, np.eye(3)) and np.array_equal(pl.target, b)


def test_a_target_at_another_scale_is_refused_with_both_heights_and_the_cause(case):
    topo, source, posed, target, _ = case
    small = target * 0.01
    with pytest.raises(errors.UnitsError, match=r"Target 'Kid' is 0.0131 m tall: object scale 0.01\?") as info:
        core.validate(source, posed, small, topo.polygons, topo.parts, topo.root, names={"target": "Target 'Kid'"})
    assert "Source 1.73 m" in str(info.value) and "outside 1/3-3" in str(info.value)
    with pytest.raises(errors.UnitsError, match="Source is 0.0173 m tall: object scale 0.01"):
        core.transfer_pose(source * 0.01, posed * 0.01, target, topo.polygons, topo.parts, topo.root, FAST)
    with pytest.raises(errors.UnitsError, match="object scale 100"):
        core.validate(source, posed, target * 100, topo.polygons, topo.parts, topo.root)
    # a true extreme is allowed by the setting; the lying Target's height is read along its own up
    core.validate(source, posed, small, topo.polygons, topo.parts, topo.root,
                  core.Settings(max_height_ratio=float("inf")))
    core.validate(source, posed, target @ rot_x(90).T, topo.polygons, topo.parts, topo.root)
    with pytest.raises(errors.TransferError, match=r"max_height_ratio .* out of range; allowed: \[1, inf\]"):
        core.Settings(max_height_ratio=0.5).check()


def test_a_posed_source_at_another_scale_is_refused(case):
    topo, source, posed, target, _ = case
    rig = posed * 0.01 + [0.98, 0, 0]   # an armature object scaled 0.01 (the mesh not)
    with pytest.raises(errors.UnitsError, match=r"posed source is 0\.0099? times the size.*scale 0.01\?"):
        core.transfer_pose(source, rig, target, topo.polygons, topo.parts, topo.root, FAST)
    # a pose changes the edge lengths by about 1 %: every fixture frame of the walk is accepted
    walk = body_data.skin(topo, body_data.load_body("average_male"), body_data.load_pose("average_male", "walk"))
    ratios = [placement.check_posed_scale(source, frame, topo.polygons) for frame in walk]
    assert 0.99 < min(ratios) and max(ratios) < 1.01
    # a torn pose (bones turned about the wrong pivots) keeps the size but not the edges
    torn = posed + np.random.default_rng(1).normal(0.0, 0.0008, posed.shape)   # edges ~6 mm long
    with pytest.raises(errors.UnitsError, match="is distorted: its edges differ in length by"):
        placement.check_posed_scale(source, torn, topo.polygons)


def test_a_part_of_two_islands_is_refused_naming_both_sizes():
    topo = body_data.load_topology()
    parts = dict(topo.parts)
    left, right = parts.pop("hand.L"), parts.pop("hand.R")
    parts["hands"] = np.concatenate([left, right])
    rest = body_data.load_body("average_male").rest
    message = f"part 'hands' is 2 separate pieces of surface \\({len(left)} \\+ {len(right)} vertices\\)"
    with pytest.raises(errors.PartIslandError, match=message):
        core.validate(rest, rest, rest, topo.polygons, parts, topo.root)
    with pytest.raises(errors.PartIslandError):
        core.part_layout(topo.polygons, parts, topo.root)
    assert issubclass(errors.PartIslandError, errors.PartAssignmentError)
    # a stray vertex of the hips inside the belly is an island too
    parts = {k: np.asarray(v) for k, v in topo.parts.items()}
    polygons = np.asarray(topo.polygons)
    label = topo.labels()
    outside = np.unique(polygons[(label[polygons] != label[parts["belly"][0]]).any(axis=1)])
    stray = np.setdiff1d(parts["belly"], outside)[0]   # a belly vertex that touches only the belly
    parts["belly"] = parts["belly"][parts["belly"] != stray]
    parts["hips"] = np.append(parts["hips"], stray)
    label = np.zeros(len(rest), dtype=np.int64)
    for k, name in enumerate(parts):
        label[parts[name]] = k
    islands = core.parts.part_islands(topo.polygons, label)
    assert {parts_name: [len(x) for x in pieces] for parts_name, pieces in
            ((list(parts)[q], p) for q, p in islands.items())} == {"hips": [len(parts["hips"]) - 1, 1]}
    assert islands[list(parts).index("hips")][1].tolist() == [stray]
    # ... a stray (at most STRAY_VERTICES), not an error: it moves with its part
    assert core.parts.significant_islands(islands) == {}
    core.part_layout(topo.polygons, parts, topo.root)


def test_the_fixture_segmentation_has_one_piece_per_part():
    topo = body_data.load_topology()
    assert core.parts.part_islands(topo.polygons, topo.labels()) == {}


def rot(axis, degrees):
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    t = np.radians(degrees)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def random_rotation(rng):
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@pytest.mark.parametrize("body", ["child", "fat_female"])
def test_any_rotation_of_the_target_object_gives_the_aligned_result(case, body):
    """Tilts that are not quarter turns: the fit's residual tilt (up to 0.94° between the fixture
    bodies) used to stay in the Target, 1.8-4.3 mm mean off; read along the object's axes it is exact."""
    topo, source, posed, _target, _ = case
    target = body_data.load_body(body).rest
    aligned = core.transfer_pose(source, posed, target, topo.polygons, topo.parts, topo.root, FAST)
    rng = np.random.default_rng(4242)
    for R in [rot([1, 0, 0], 30), rot([0.3, -0.8, 0.5], 37), random_rotation(rng)]:
        moved = target @ R.T + rng.uniform(-3, 3, 3)
        res = core.transfer_pose(source, posed, moved, topo.polygons, topo.parts, topo.root, FAST, target_axes=R)
        assert mean_mm(res.vertices, aligned.vertices) < 1.0, np.round(R, 3)
    # the same tilt in the coordinates themselves: up read from the shape alone would be a guess
    with pytest.raises(errors.PlacementError, match=r"Target 'T' is tilted 3[678]° from Z .* not along a world axis"):
        placement.place(source, posed, target @ rot([1, 0, 0], 37).T, topo.polygons, names={"target": "Target 'T'"})
    with pytest.raises(errors.PlacementError, match=r"is tilted 3[678]° from Z"):
        core.transfer_pose(source, posed, target @ rot([1, 0, 0], 37).T, topo.polygons, topo.parts, topo.root, FAST)
    with pytest.raises(errors.InputTypeError, match="target_axes: not a rotation"):
        core.validate(source, posed, target, topo.polygons, topo.parts, topo.root, target_axes=np.eye(3) * 2)


def test_a_source_rig_turned_about_z_moves_the_result_and_a_tilted_one_is_refused(case):
    topo, source, posed, target, aligned = case
    R, shift = rot([0, 0, 1], 37), np.array([1.5, -2.0, 0.0])
    res = core.transfer_pose(source @ R.T + shift, posed @ R.T + shift, target, topo.polygons, topo.parts,
                             topo.root, FAST)
    assert mean_mm(res.vertices, aligned.vertices @ R.T + shift) < 1.0
    tilted = rot([1, 1, 0], 10)
    with pytest.raises(errors.PlacementError, match=r"does not stand upright.*\d+° from Z \(a standing body's is "
                                                    r"within 5°\)"):
        placement.place(source @ tilted.T, posed @ tilted.T, target, topo.polygons, core.Settings())
    # lifted off the ground: the motion floats, as the scene shows (no refusal, no ground contacts);
    # sunk into it: refused, naming the frame
    placement.place(source + [0, 0, 0.3], posed + [0, 0, 0.3], target, topo.polygons, core.Settings())
    placement.check_posed_frames(source, [posed + [0, 0, 0.3]], topo.polygons, ground=0.0)
    with pytest.raises(errors.PlacementError, match=r"posed source at frame 4 is 0.3\d m below the ground"):
        placement.check_posed_frames(source, [posed, posed - [0, 0, 0.3]], topo.polygons, frame_numbers=[3, 4],
                                     ground=0.0)


def test_every_frame_of_a_motion_is_checked_and_the_bad_frame_named(case):
    topo, source, posed, target, _ = case
    frames = np.stack([posed, posed, posed * 0.01])
    with pytest.raises(errors.UnitsError, match=r"posed source at frame 7 is 0\.0099? times the size"):
        placement.check_posed_frames(source, frames, topo.polygons, frame_numbers=[5, 6, 7])
    # a fall is the motion: a frame lying on the ground passes
    lying = posed @ rot([1, 0, 0], 90).T
    ratios = placement.check_posed_frames(source, np.stack([posed, lying]), topo.polygons)
    assert max(abs(r - 1.0) for r in ratios) < 0.01
