# SPDX-License-Identifier: GPL-3.0-or-later
"""Checking the arguments of core's public functions: types, shapes, dtypes, numbers.

Every public entry point turns what a script passes (arrays, lists, dicts of part
indices, contact groups, callbacks) into the arrays the solver works on, or raises
a typed error whose message names the argument: InputTypeError (wrong type,
shape or dtype), NonFiniteError / CoordinateRangeError (a NaN, an infinity, or a
coordinate farther than ``MAX_COORDINATE`` from the origin: Blender stores an
infinite coordinate as 3.4e38), ContactError, SettingsError. See docs/inputs.md.
"""

from collections.abc import Mapping

import numpy as np

from . import errors
from .settings import MAX_LENGTH

#: Largest accepted |coordinate| in metres (10 km). A clamped infinity (3.4e38) or a
#: unit mix-up (1e30) is named with its vertex instead of failing inside a solve.
MAX_COORDINATE = MAX_LENGTH

_SETLIKE = (set, frozenset)


def kind_of(value):
    """'a list', 'None', 'an ndarray of shape (3, 2) and dtype float64' (for messages)."""
    if value is None:
        return "None"
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape} and dtype {value.dtype}"
    name = type(value).__name__
    return ("an " if name[:1].lower() in "aeiou" else "a ") + name


def _xyz(row):
    return "(" + ", ".join(f"{float(x):.6g}" for x in row) + ")"


def _as_array(role, a, expected, noun=None):
    """np.asarray(a), or InputTypeError for what is never an array of numbers: None,
    strings, mappings, sets (unordered: the hint says to sort), ragged nesting.
    ``expected`` completes "expected ...", ``noun`` completes "not ..." (default: expected)."""
    if a is None or isinstance(a, (str, bytes, Mapping) + _SETLIKE):
        hint = " (sort it: sorted(...))" if isinstance(a, _SETLIKE) else ""
        raise errors.InputTypeError(f"{role}: expected {expected}, got {kind_of(a)}{hint}")
    try:
        return np.asarray(a)
    except (TypeError, ValueError) as exc:
        raise errors.InputTypeError(f"{role}: not {noun or expected} ({exc})") from None


def numeric_array(role, a, what="numbers"):
    """``a`` as a float64 array; InputTypeError for None, strings, objects, bools, complex."""
    arr = _as_array(role, a, f"an array of {what}")
    if arr.dtype.kind not in "iuf":
        hint = " (a None or a non-number inside, or rows of different lengths?)" if arr.dtype.kind == "O" else ""
        raise errors.InputTypeError(
            f"{role}: expected an array of {what}, got {kind_of(arr)}{hint}")
    return arr.astype(np.float64, copy=False)


def check_coordinates(role, v):
    """Raise NonFiniteError / CoordinateRangeError naming the first bad vertex of (n, 3) ``v``."""
    finite = np.isfinite(v).all(axis=-1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        i = int(bad[0])
        raise errors.NonFiniteError(
            f"{role}: {bad.size} of {len(v)} vertices have NaN or infinite coordinates "
            f"(first: vertex {i} at {_xyz(v[i])})")
    big = (np.abs(v) > MAX_COORDINATE).any(axis=-1)
    if big.any():
        bad = np.flatnonzero(big)
        i = int(bad[0])
        raise errors.CoordinateRangeError(
            f"{role}: {bad.size} of {len(v)} vertices lie farther than {MAX_COORDINATE / 1000:g} km "
            f"from the origin (first: vertex {i} at {_xyz(v[i])} m); Blender stores an infinite "
            "coordinate as 3.4e38 - fix or delete that vertex, or check the object's scale")


def points(role, a, n=None, check_numbers=True):
    """(n, 3) float64 coordinates in metres: shape, dtype, and (by default) every value
    finite and within MAX_COORDINATE. ``n``: required vertex count (VertexCountMismatch)."""
    v = numeric_array(role, a, "coordinates")
    if v.ndim != 2 or v.shape[1] != 3:
        raise errors.InputTypeError(f"{role}: expected an (n, 3) array of coordinates, got shape {v.shape}")
    if n is not None and len(v) != n:
        raise errors.VertexCountMismatch(f"{role} has {len(v)} vertices, expected {n}")
    if check_numbers:
        check_coordinates(role, v)
    return v


def shaped(role, a, cols, kinds="iuf", what="an array"):
    """A cheap check for the geometry primitives (no copy, no value scan): ``a`` is an
    (k, cols) array whose dtype kind is in ``kinds``; returns np.asarray(a)."""
    arr = _as_array(role, a, f"{what} of shape (k, {cols})", noun=what)
    if arr.ndim != 2 or arr.shape[1] != cols or (arr.size and arr.dtype.kind not in kinds):
        raise errors.InputTypeError(f"{role}: expected {what} of shape (k, {cols}), got {kind_of(arr)}")
    return arr


def frames(role, a, n=None):
    """(f, n, 3) float64 frames in metres, f >= 1, every value finite and within MAX_COORDINATE."""
    F = numeric_array(role, a, "frames")
    if F.ndim != 3 or F.shape[2] != 3 or len(F) == 0:
        raise errors.InputTypeError(f"{role}: expected an (f, n, 3) array with f >= 1, got shape {F.shape}")
    if n is not None and F.shape[1] != n:
        raise errors.VertexCountMismatch(f"{role} have {F.shape[1]} vertices per frame, the rest shapes {n}")
    ok = (np.abs(F) <= MAX_COORDINATE).all(axis=(1, 2))   # False for NaN and inf too
    if not ok.all():
        bad = np.flatnonzero(~ok)
        try:
            check_coordinates(f"{role}, frame {int(bad[0])}", F[bad[0]])
        except errors.NonFiniteError as exc:
            raise type(exc)(f"{exc}; {bad.size} of {len(F)} frames have such values") from None
    return F


def integer_array(role, a, what="vertex indices"):
    """``a`` as an int64 array; InputTypeError unless it holds integers (an empty list is fine)."""
    arr = _as_array(role, a, f"a sequence or array of {what}", noun=f"an array of {what}")
    if arr.size == 0:
        return arr.astype(np.int64)
    if arr.dtype.kind not in "iu":
        raise errors.InputTypeError(f"{role}: expected integer {what}, got {kind_of(arr)}")
    return arr.astype(np.int64, copy=False)


def parts(a):
    """The ``parts`` mapping checked: {str name: (k,) int64 indices}, in the given order.

    Refuses a list, sets of indices, non-integer or multi-dimensional index arrays and
    non-string names (InputTypeError); an empty mapping (EmptyPartError)."""
    if not isinstance(a, Mapping):
        raise errors.InputTypeError(
            f"parts: expected a dict mapping part name -> vertex indices, got {kind_of(a)}")
    if len(a) == 0:
        raise errors.EmptyPartError("parts: the mapping is empty (at least one part is needed)")
    out = {}
    for name, idx in a.items():
        if not isinstance(name, str):
            raise errors.InputTypeError(f"parts: part names must be strings, got {name!r} ({kind_of(name)})")
        arr = integer_array(f"part {name!r}", idx)
        if arr.ndim != 1:
            raise errors.InputTypeError(
                f"part {name!r}: expected a flat (k,) list of vertex indices, got shape {arr.shape}")
        out[name] = arr
    return out


def root(r, part_names):
    """The root part name; InputTypeError for a non-string, PartTreeError if it is not a part."""
    if not isinstance(r, str):
        raise errors.InputTypeError(f"root: expected a part name (str), got {kind_of(r)}")
    if r not in part_names:
        names = list(part_names)
        raise errors.PartTreeError(
            f"root part {r!r} is not one of the {len(names)} parts: {', '.join(names)}")
    return r


def mask(role, a, n):
    """An (n,) bool mask (None stays None); integer 0/1 is accepted, vertex indices are not."""
    if a is None:
        return None
    if isinstance(a, (str, bytes, Mapping) + _SETLIKE):
        raise errors.InputTypeError(f"{role}: expected an (n,) bool mask, got {kind_of(a)}")
    try:
        arr = np.asarray(a)
    except (TypeError, ValueError) as exc:
        raise errors.InputTypeError(f"{role}: not a bool mask ({exc})") from None
    if arr.dtype.kind == "b":
        m = arr
    elif arr.dtype.kind in "iu" and arr.size and np.isin(arr, (0, 1)).all():
        m = arr.astype(bool)
    else:
        raise errors.InputTypeError(
            f"{role}: expected an (n,) bool mask, got {kind_of(arr)} (vertex indices? build a mask: "
            "m = np.zeros(n, bool); m[indices] = True)")
    if m.shape != (n,):
        raise errors.ContactError(f"{role} has {m.size} entries (shape {m.shape}), the mesh has {n} vertices: "
                                  f"expected shape ({n},)")
    return m


def pivots(a, part_names, role="target_pivots"):
    """{part name: (3,) point} (None stays None) -> (p, 3) float64, NaN rows for parts without
    one, in ``part_names``' order; the root's pivot is ignored (it has no parent)."""
    if a is None:
        return None
    if not isinstance(a, Mapping):
        raise errors.InputTypeError(f"{role}: expected a mapping part name -> (x, y, z) in metres, "
                                    f"got {kind_of(a)}")
    names = list(part_names)
    out = np.full((len(names), 3), np.nan)
    for name, point in a.items():
        if name not in names:
            raise errors.InputTypeError(f"{role}: {name!r} is not one of the {len(names)} parts: "
                                        f"{', '.join(names)}")
        where = f"{role}[{name!r}]"
        v = numeric_array(where, point, "coordinates")
        if v.size != 3:
            raise errors.InputTypeError(f"{where}: expected one point (x, y, z) in metres, got shape {v.shape}")
        out[names.index(name)] = points(where, v.reshape(1, 3), 1)[0]
    return out


def rotation(role, a):
    """A (3, 3) proper rotation (None stays None), e.g. an object's world rotation."""
    if a is None:
        return None
    if isinstance(a, (str, bytes, Mapping) + _SETLIKE):
        raise errors.InputTypeError(f"{role}: expected a (3, 3) rotation matrix, got {kind_of(a)}")
    try:
        R = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise errors.InputTypeError(f"{role}: not a (3, 3) rotation matrix ({exc})") from None
    if R.shape != (3, 3) or not np.isfinite(R).all():
        raise errors.InputTypeError(f"{role}: expected a finite (3, 3) rotation matrix, got {kind_of(R)}")
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise errors.InputTypeError(f"{role}: not a rotation (orthonormal, determinant 1): {np.round(R, 3).tolist()}; "
                                    "pass the object's world matrix without scale (matrix_world.to_quaternion())")
    return R


def callback(role, f):
    """None or a callable."""
    if f is not None and not callable(f):
        raise errors.InputTypeError(f"{role}: expected a function or None, got {kind_of(f)}")
    return f


def layout(lay, n=None):
    """None or a PartLayout of ``n`` vertices."""
    if lay is None:
        return None
    from .parts import PartLayout
    if not isinstance(lay, PartLayout):
        raise errors.InputTypeError(f"layout: expected a core.PartLayout or None, got {kind_of(lay)}")
    if n is not None and lay.n_vertices != n:
        raise errors.PolygonMismatch(f"layout: the topology has {lay.n_vertices} vertices, the meshes {n}")
    return lay


def contacts(groups, n, part_names=None):
    """The contact groups as a list, checked: each a core.ContactGroup whose ``parts``
    are two part names (the second may be "ground"), whose ``pairs`` are (k, 2)
    integers in range (-1 for the ground), and whose ``keep`` is a bool."""
    from .contacts import GROUND, ContactGroup

    if groups is None:
        return None
    if isinstance(groups, (ContactGroup, str, bytes, Mapping, np.ndarray) + _SETLIKE):
        raise errors.InputTypeError(
            f"contacts: expected a list of core.ContactGroup (from detect_contacts), got {kind_of(groups)}")
    try:
        groups = list(groups)
    except TypeError:
        raise errors.InputTypeError(
            f"contacts: expected a list of core.ContactGroup, got {kind_of(groups)}") from None
    names = None if part_names is None else set(part_names)
    for k, g in enumerate(groups):
        if not isinstance(g, ContactGroup):
            raise errors.InputTypeError(
                f"contacts[{k}]: expected a core.ContactGroup(parts, pairs, pose_driven, keep), got {kind_of(g)}")
        if not (isinstance(g.parts, (tuple, list)) and len(g.parts) == 2
                and all(isinstance(p, str) for p in g.parts)):
            raise errors.InputTypeError(f"contacts[{k}].parts: expected two part names, got {g.parts!r}")
        if names is not None:
            unknown = [p for i, p in enumerate(g.parts) if p not in names and not (i == 1 and p == GROUND)]
            if unknown:
                raise errors.ContactError(
                    f"contact group {tuple(g.parts)} names unknown part(s) {', '.join(map(repr, unknown))}; "
                    f"the parts are {', '.join(sorted(names))} (and {GROUND!r} as the second)")
        if not isinstance(g.keep, (bool, np.bool_)):
            raise errors.InputTypeError(f"contacts[{k}].keep: expected True or False, got {g.keep!r}")
        _pairs(f"contact group {tuple(g.parts)}", g.pairs, n, g.parts[1] == GROUND)
        fp = getattr(g, "frame_pairs", None)
        if isinstance(fp, Mapping):
            for frame, pr in fp.items():
                _pairs(f"contact group {tuple(g.parts)} at frame {frame}", pr, n, g.parts[1] == GROUND)
    return groups


def _pairs(role, pr, n, ground):
    arr = integer_array(f"{role} pairs", pr, "vertex pairs")
    if arr.size == 0:
        return
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise errors.InputTypeError(f"{role}: pairs must be a (k, 2) array of vertex pairs, got shape {arr.shape}")
    low = -1 if ground else 0
    if arr[:, 0].min() < 0 or arr.max() >= n or arr[:, 1].min() < low:
        raise errors.ContactError(
            f"{role} has vertex indices outside 0..{n - 1} (min {int(arr.min())}, max {int(arr.max())})")
