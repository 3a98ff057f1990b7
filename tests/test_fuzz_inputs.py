# SPDX-License-Identifier: GPL-3.0-or-later
"""Fuzz-style table of bad inputs to core's public API: every case raises the project's
typed error (a TransferError subclass, never a raw numpy/scipy exception) with a message
that names the argument. See docs/inputs.md."""

import math

import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import errors, settings as settings_module, tube
from bl_ext.user_default.contact_shape_transfer.core.animation import ANIMATION_CHECKS


@pytest.fixture(scope="module")
def case():
    v, polys, parts = tube.tube([0.2, 0.2, 0.2], radius=0.04, ring_vertices=12, rings_per_part=4)
    v = v + [0, 0, 1.0]
    return {"source_rest": v, "source_posed": v.copy(), "target_rest": v * [1, 1.2, 1.2],
            "polygons": polys, "parts": parts, "root": "p0"}


def _group(case, pairs, parts=("p0", "p2"), keep=True):
    return core.ContactGroup(parts, pairs, pose_driven=True, keep=keep)


def _pose_args(case, **changes):
    args = {k: case[k] for k in ("source_rest", "source_posed", "target_rest", "polygons", "parts", "root")}
    args["settings"] = core.Settings(max_iterations=1)
    args.update(changes)
    return args


def _transfer(case, **changes):
    return core.transfer_pose(**_pose_args(case, **changes))


def _validate(case, **changes):
    args = _pose_args(case, **changes)
    return core.validate(**args)


def _detect(case, **changes):
    args = _pose_args(case, **changes)
    args.pop("target_rest")
    return core.detect_contacts(**args)


def _animation_args(case, **changes):
    args = {"source_rest": case["source_rest"], "source_frames": np.stack([case["source_posed"]] * 2),
            "target_rest": case["target_rest"], "polygons": case["polygons"], "parts": case["parts"],
            "root": "p0", "settings": core.Settings(max_iterations=1)}
    args.update(changes)
    return args


def _animate(case, **changes):
    return core.transfer_animation(**_animation_args(case, **changes))


def _detect_animation(case, **changes):
    args = _animation_args(case, **changes)
    args.pop("target_rest")
    return core.detect_animation_contacts(**args)


def _with(case, role, index, value):
    v = np.array(case[role], dtype=np.float64)
    v[index] = value
    return v


def _reversed_first_face(case):
    polys = [list(p) for p in case["polygons"]]
    polys[0] = polys[0][::-1]
    return polys


# (id, call(case), error class, message fragments)
CASES = [
    # --- settings ---------------------------------------------------------------------
    ("max_iterations -1", lambda c: _transfer(c, settings=core.Settings(max_iterations=-1)),
     errors.SettingsError, ["max_iterations", "-1", "[1, 100000]"]),
    ("contact_threshold -1", lambda c: _transfer(c, settings=core.Settings(contact_threshold=-1.0)),
     errors.SettingsError, ["contact_threshold", "-1", "(0, 10]"]),
    ("ground_height nan", lambda c: _detect(c, settings=core.Settings(ground_height=math.nan)),
     errors.SettingsError, ["ground_height", "nan", "not finite"]),
    ("tolerance inf", lambda c: _validate(c, settings=core.Settings(tolerance=math.inf)),
     errors.SettingsError, ["tolerance", "inf", "[0, 1]"]),
    ("minimizer typo", lambda c: _transfer(c, settings=core.Settings(minimizer="Fast")),
     errors.SettingsError, ["minimizer", "'Fast'", "'fast' or 'paper'"]),
    ("use_ground as 1", lambda c: _transfer(c, settings=core.Settings(use_ground=1)),
     errors.SettingsError, ["use_ground", "True or False"]),
    ("gamma as text", lambda c: _transfer(c, settings=core.Settings(gamma_shape="1")),
     errors.SettingsError, ["gamma_shape", "'1'", "not a number"]),
    ("iterations as float", lambda c: _transfer(c, settings=core.Settings(max_iterations=2.5)),
     errors.SettingsError, ["max_iterations", "2.5", "not an integer"]),
    ("settings as a list", lambda c: _transfer(c, settings=[("max_iterations", 3)]),
     errors.SettingsError, ["settings must be a core.Settings", "list"]),
    ("settings dict typo", lambda c: _transfer(c, settings={"max_iteration": 3}),
     errors.SettingsError, ["unknown field", "'max_iteration'", "did you mean 'max_iterations'"]),
    ("settings dict bad value", lambda c: _animate(c, settings={"threshold_ratio": 0.0}),
     errors.SettingsError, ["threshold_ratio", "(0, 0.25]"]),
    ("warm_iterations 0", lambda c: _animate(c, warm_iterations=0),
     errors.SettingsError, ["warm_iterations", "= 0", "[1, 100000]"]),
    ("filter_strength 2", lambda c: _animate(c, filter_strength=2.0),
     errors.SettingsError, ["filter_strength", "[0, 1]"]),
    ("filter_target typo", lambda c: _animate(c, filter_target="results"),
     errors.SettingsError, ["filter_target", "'result' or 'correction'"]),
    ("relax nan", lambda c: _animate(c, relax=math.nan), errors.SettingsError, ["relax", "not finite"]),
    ("detect_every 0", lambda c: _detect_animation(c, detect_every=0),
     errors.SettingsError, ["detect_every", "[1, 100000]"]),
    ("root_origin 2 numbers", lambda c: _animate(c, root_origin=(0.0, 0.0)),
     errors.SettingsError, ["root_origin", "3 finite numbers"]),
    # --- arrays and types -----------------------------------------------------------------
    ("polygons None", lambda c: _transfer(c, polygons=None), errors.InputTypeError, ["polygons", "None"]),
    ("polygons text", lambda c: _validate(c, polygons="0 1 2"), errors.InputTypeError, ["polygons", "str"]),
    ("polygons float array", lambda c: _transfer(c, polygons=np.array([[0.0, 1.0, 2.0]])),
     errors.InputTypeError, ["polygons", "integers", "float64"]),
    ("polygons flat array", lambda c: _detect(c, polygons=np.arange(12)),
     errors.InputTypeError, ["polygons", "(m, k)"]),
    ("polygon with None", lambda c: _transfer(c, polygons=[None] + [list(p) for p in c["polygons"]]),
     errors.InputTypeError, ["polygons[0]", "NoneType"]),
    ("polygon of floats", lambda c: _transfer(c, polygons=[[0.0, 1.5, 2.0]] + [list(p) for p in c["polygons"]]),
     errors.InputTypeError, ["polygons[0]", "integer"]),
    ("parts as a list", lambda c: _transfer(c, parts=list(c["parts"].values())),
     errors.InputTypeError, ["parts", "dict", "list"]),
    ("parts as sets", lambda c: _transfer(c, parts={k: set(v.tolist()) for k, v in c["parts"].items()}),
     errors.InputTypeError, ["part 'p0'", "set", "sorted"]),
    ("part of floats", lambda c: _detect(c, parts={**c["parts"], "p1": c["parts"]["p1"].astype(float)}),
     errors.InputTypeError, ["part 'p1'", "integer", "float64"]),
    ("part 2-D", lambda c: _validate(c, parts={**c["parts"], "p1": c["parts"]["p1"].reshape(-1, 2)}),
     errors.InputTypeError, ["part 'p1'", "flat"]),
    ("parts empty", lambda c: _transfer(c, parts={}), errors.EmptyPartError, ["parts", "empty"]),
    ("part name int", lambda c: _transfer(c, parts={0: v for v in c["parts"].values()}),
     errors.InputTypeError, ["part names must be strings"]),
    ("root None", lambda c: _transfer(c, root=None), errors.InputTypeError, ["root", "None"]),
    ("contacts as tuples", lambda c: _transfer(c, contacts=[(("p0", "p2"), [[0, 140]], True, True)]),
     errors.InputTypeError, ["contacts[0]", "ContactGroup", "tuple"]),
    ("contacts one group", lambda c: _transfer(c, contacts=_group(c, [[0, 140]])),
     errors.InputTypeError, ["contacts", "list of core.ContactGroup"]),
    ("contact pairs (k, 3)", lambda c: _transfer(c, contacts=[_group(c, [[0, 140, 2], [1, 141, 3]])]),
     errors.InputTypeError, ["('p0', 'p2')", "(k, 2)", "(2, 3)"]),
    ("contact pairs float", lambda c: _validate(c, contacts=[_group(c, [[0.0, 140.0]])]),
     errors.InputTypeError, ["('p0', 'p2')", "integer"]),
    ("contact unknown part", lambda c: _transfer(c, contacts=[_group(c, [[0, 140]], ("p0", "p9"))]),
     errors.ContactError, ["'p9'", "p0, p1, p2"]),
    ("contact keep text", lambda c: _transfer(c, contacts=[_group(c, [[0, 140]], keep="yes")]),
     errors.InputTypeError, ["keep", "'yes'"]),
    ("frame pairs (k, 3)", lambda c: _animate(c, contacts=[core.AnimationContactGroup(
        ("p0", "p2"), np.array([[0, 140]]), True, True, frames=np.array([0]),
        frame_pairs={0: np.array([[0, 140, 1]])})]),
     errors.InputTypeError, ["('p0', 'p2') at frame 0", "(k, 2)", "(1, 3)"]),
    ("detect (n, 2) array", lambda c: _detect(c, source_posed=c["source_posed"][:, :2]),
     errors.InputTypeError, ["source posed", "(n, 3)", "(146, 2)"]),
    ("object array", lambda c: _transfer(c, target_rest=np.array([[None, 0, 0]] + c["target_rest"][1:].tolist(),
                                                                   dtype=object)),
     errors.InputTypeError, ["target rest", "object"]),
    ("complex coordinates", lambda c: _validate(c, source_rest=c["source_rest"] + 0j),
     errors.InputTypeError, ["source rest", "complex"]),
    ("coordinates as text", lambda c: _detect(c, source_rest="vertices"),
     errors.InputTypeError, ["source rest", "str"]),
    ("ragged coordinates", lambda c: _transfer(c, source_rest=[[0, 0, 0], [1, 2]]),
     errors.InputTypeError, ["source rest"]),
    ("never_attract indices", lambda c: _transfer(c, never_attract=[3, 5, 7]),
     errors.InputTypeError, ["never_attract", "bool mask", "indices"]),
    ("never_attract 2-D", lambda c: _detect(c, never_attract=np.zeros((2, 73), bool)),
     errors.ContactError, ["never_attract", "shape (2, 73)", "expected shape (146,)"]),
    ("on_iteration not callable", lambda c: _transfer(c, on_iteration=5),
     errors.InputTypeError, ["on_iteration", "function"]),
    ("progress not callable", lambda c: _animate(c, progress="print"), errors.InputTypeError, ["progress"]),
    ("frames (n, 3)", lambda c: _animate(c, source_frames=c["source_posed"]),
     errors.InputTypeError, ["source frames", "(f, n, 3)", "(146, 3)"]),
    ("layout wrong type", lambda c: _detect(c, layout={"names": ("p0",)}),
     errors.InputTypeError, ["layout", "PartLayout", "dict"]),
    ("triangulate None", lambda c: core.triangulate(None), errors.InputTypeError, ["polygons", "None"]),
    ("unique_edges float", lambda c: core.unique_edges(np.zeros((2, 3))), errors.InputTypeError, ["integers"]),
    ("laplacian n text", lambda c: core.uniform_laplacian("146", c["polygons"]), errors.InputTypeError, ["n:"]),
    ("part_layout list", lambda c: core.part_layout(c["polygons"], [c["parts"]["p0"]], "p0"),
     errors.InputTypeError, ["parts", "dict"]),
    ("vertex_normals (n, 2)", lambda c: core.vertex_normals(c["source_rest"][:, :2], core.triangulate(c["polygons"])),
     errors.InputTypeError, ["vertices", "(k, 3)"]),
    ("local_frames anchors", lambda c: core.local_frames(c["source_rest"], core.triangulate(c["polygons"]), [0, 1]),
     errors.InputTypeError, ["anchors", "(146,)"]),
    ("part_volumes vertices", lambda c: core.part_volumes(core.part_layout(c["polygons"], c["parts"], "p0"),
                                                          c["source_rest"][:10]),
     errors.VertexCountMismatch, ["10 rows", "146"]),
    ("joints layout None", lambda c: core.joints(None, c["source_rest"]), errors.InputTypeError, ["layout"]),
    ("closed_surface part", lambda c: core.closed_surface(core.part_layout(c["polygons"], c["parts"], "p0"),
                                                          c["source_rest"], 7),
     errors.InputTypeError, ["part", "0..2", "7"]),
    ("inside_mask tris float", lambda c: core.inside_mask(c["source_rest"], c["source_rest"], np.zeros((2, 3))),
     errors.InputTypeError, ["surf_tris"]),
    ("metrics pve None", lambda c: core.metrics.pve(None, c["source_rest"]), errors.InputTypeError, ["result"]),
    ("metrics evaluate parts list", lambda c: core.metrics.evaluate(c["source_rest"], c["target_rest"],
                                                                    c["polygons"], [1, 2], "p0"),
     errors.InputTypeError, ["parts", "dict"]),
    # --- numbers ------------------------------------------------------------------------
    ("infinite coordinate", lambda c: _transfer(c, target_rest=_with(c, "target_rest", (5, 0), math.inf)),
     errors.NonFiniteError, ["target rest", "vertex 5", "inf"]),
    ("Blender's clamped inf", lambda c: _transfer(c, source_posed=_with(c, "source_posed", (7, 2), 3.4e38)),
     errors.CoordinateRangeError, ["source posed", "vertex 7", "3.4e+38", "10 km"]),
    ("1e30 coordinate", lambda c: _detect(c, source_rest=_with(c, "source_rest", (9, 1), 1e30)),
     errors.CoordinateRangeError, ["source rest", "vertex 9", "1e+30"]),
    ("nan in a frame", lambda c: _animate(c, source_frames=np.stack(
        [c["source_posed"], _with(c, "source_posed", (3, 0), math.nan)])),
     errors.NonFiniteError, ["source frames, frame 1", "vertex 3", "nan"]),
    # --- topology -------------------------------------------------------------------------
    ("flipped target face", lambda c: _validate(c, target_polygons=_reversed_first_face(c)),
     errors.PolygonMismatch, ["target's polygon list differs", "face 0", "flipped"]),
]


@pytest.mark.parametrize("name, call, error, fragments", CASES, ids=[c[0] for c in CASES])
def test_bad_input_raises_its_typed_error_naming_the_argument(case, name, call, error, fragments):
    with pytest.raises(error) as raised:
        call(case)
    assert isinstance(raised.value, core.TransferError)
    for fragment in fragments:
        assert fragment in str(raised.value), (name, str(raised.value))


def test_every_settings_field_has_a_check_and_each_bound_is_enforced():
    table = {name: (kind, rng) for _group, rows in settings_module.CHECKS for name, kind, rng in rows}
    assert set(table) == set(settings_module.field_names())
    core.Settings().check()
    for name, (kind, rng) in table.items():
        bad = [None] if name not in settings_module.OPTIONAL else []
        if kind in ("float", "int"):
            lo, hi, lo_open, hi_open = rng
            bad += [lo - 1, hi + 1, "1", True] + ([lo] if lo_open else []) + ([hi] if hi_open else [])
            bad += [math.nan] if kind == "float" else [1.5]
        elif kind == "float_or_inf":   # inf is allowed (no limit); NaN and below the range are not
            bad += [rng[0] - 1, "1", True, math.nan, -math.inf]
        elif kind == "bool":
            bad += [1, "yes"]
        else:
            bad += ["?"]
        for value in bad:
            with pytest.raises(errors.SettingsError) as raised:
                core.Settings(**{name: value}).check()
            assert raised.value.field == name and name in str(raised.value), (name, value)


def test_every_animation_option_is_checked_by_name():
    for name, kind, rng in ANIMATION_CHECKS:
        bad = 2.5 if kind == "int" else ("x" if kind != "choice" else "?")
        with pytest.raises(errors.SettingsError, match=name):
            core.check_animation_options(**{name: bad})
    with pytest.raises(errors.SettingsError, match="unknown animation option 'warm_iteration'"):
        core.check_animation_options(warm_iteration=1)


def test_good_variants_are_accepted(case):
    # settings as a dict of field names; integer 0/1 masks; parts as tuples; numpy scalars
    res = _transfer(case, settings={"max_iterations": 1}, never_attract=np.zeros(146, dtype=np.int8),
                    parts={k: tuple(v.tolist()) for k, v in case["parts"].items()})
    assert res.iterations == 1
    core.Settings(max_iterations=np.int64(2), gamma_shape=np.float32(0.5), use_ground=np.bool_(True)).check()
    # the same faces in another order, and loops that start at another corner: one mesh
    polys = [list(p) for p in case["polygons"]]
    _validate(case, target_polygons=[p[1:] + p[:1] for p in polys[::-1]], source_polygons=polys[::-1])
    # an importer's triangulation of the same faces (glTF in Blender 4.2): the same surface
    assert core.compare_polygons(polys, core.triangulate(polys)).order == "triangulated"
    _validate(case, target_polygons=core.triangulate(polys)[::-1])
    flipped = core.triangulate(polys)
    flipped[4] = flipped[4][::-1]
    assert not core.compare_polygons(polys, flipped).same
