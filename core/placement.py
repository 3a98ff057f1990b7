# SPDX-License-Identifier: GPL-3.0-or-later
"""Placement and units: the solve frame, and the checks that it can be read.

The solver works in one frame: the scene's, metres, Z up, the ground at
``Settings.ground_height``. The Source's standard pose defines the body's up
and facing there, and the posed source is used as it stands (it is the motion).
The Target's placement carries no information (only its shape does), so it is
moved onto the Source before the solve:

- ``target_alignment`` fits the Target's rest onto the Source's rest (same
  topology: a rigid Kabsch fit over all vertices, no scale) and keeps of that
  fit what can be read exactly: the Target's *up* (the direction the fit turns
  into Z, which is the nearest world axis or axis of the Target's object within
  ``AXIS_SNAP_DEGREES``: upright, Y-up data, quarter turns, an object turned any
  way; near none, PlacementError) and its *facing* (a rotation about Z, the
  horizontal Kabsch fit of the tilted Target). Two different bodies in the
  same stance fit within 1° of tilt (a belly shifts the fit; measured on the 14
  fixture bodies: 0.0-0.94°, yaw 0.000°), so that residual is never applied: it
  would stay in the result (1.8-4.3 mm mean). The Target is turned about its own
  centroid; its position does not matter to the solver.
- ``check_upright`` refuses a Source whose standard pose does not stand along Z
  (lying, leaning, upside down): the ground and "up" come from the scene, and such
  a standard pose cannot be read unambiguously.
- ``check_heights`` refuses a Target/Source height ratio outside
  [1 / max_height_ratio, max_height_ratio] (an unapplied object scale, a
  centimetre file), naming both heights and the likely cause.
- ``check_posed_scale`` refuses a posed source whose size differs from its
  rest's (an armature object scaled 0.01): the median edge length ratio, which
  a pose barely changes; and one whose edges changed length far more than a pose
  changes them (a scaled armature deforming an unscaled mesh).

The result is where the posed source is (see docs/inputs.md, "Placement and units").
"""

from dataclasses import dataclass, field

import numpy as np

from . import errors
from .mesh import polygon_half_edges

#: A measured direction within this many degrees of a world axis is that axis.
AXIS_SNAP_DEGREES = 3.0
#: The Source's standard pose stands if its long axis is within this of Z (1.0-2.1° on the
#: 14 fixture bodies: their posture; a rig tilted more is refused, not solved tilted).
UPRIGHT_DEGREES = 5.0
#: ... and the vertex centroid is above this fraction of its height (0.585-0.600 on the
#: 7 MakeHuman fixture bodies standing, 0.40-0.415 upside down).
UPRIGHT_CENTROID_FRACTION = 0.45
#: A rotation smaller than this (degrees) is not reported.
REPORT_DEGREES = 0.5
#: The posed source's median edge length may differ from its rest's by this factor.
MAX_POSED_SCALE = 1.5
#: ... and its edges' lengths by this much on average (fraction): a pose changes them by
#: 0.7-2.5 % (51 fixture poses of 7 bodies, worst frame each), an armature object scaled
#: 0.01 that deforms an unscaled mesh by 13-15 % (the demo walk).
MAX_POSED_EDGE_CHANGE = 0.08

_AXES = {"+X": (1, 0, 0), "-X": (-1, 0, 0), "+Y": (0, 1, 0), "-Y": (0, -1, 0),
         "+Z": (0, 0, 1), "-Z": (0, 0, -1)}


@dataclass
class Placement:
    """How the Target was put into the solve frame.

    rotation (3, 3), center (3,): target -> solve frame is x -> rotation (x - center) + center
    (metres); target: the Target's rest in the solve frame (n, 3); tilt_degrees: the
    tilt that made it upright (0: it stood); up_axis: the Target's measured up before
    (e.g. "-Y"), or a vector; yaw_degrees: the turn about Z after the tilt;
    source_height, target_height: metres along Z in the solve frame; lines: report
    lines (empty when nothing was changed)."""

    rotation: np.ndarray
    center: np.ndarray
    target: np.ndarray
    tilt_degrees: float = 0.0
    yaw_degrees: float = 0.0
    up_axis: str = "+Z"
    source_height: float = 0.0
    target_height: float = 0.0
    lines: list = field(default_factory=list)

    @property
    def changed(self):
        return bool(self.lines)

    def apply(self, points):
        """Points (k, 3) of the Target's frame (its rig's joints) put where its rest went."""
        P = np.asarray(points, dtype=np.float64)
        return (P - self.center) @ self.rotation.T + self.center


def _label(names, role, default):
    return (names or {}).get(role) or default


def kabsch(moving, fixed):
    """The proper rotation R (3, 3) minimising sum |R (m - mean m) - (f - mean f)|^2."""
    X = moving - moving.mean(axis=0)
    Y = fixed - fixed.mean(axis=0)
    U, _s, Vt = np.linalg.svd(X.T @ Y)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


def _rotation_between(a, b):
    """The smallest rotation taking unit vector a to unit vector b (180°: about X, or Y if a is along X)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1.0 + 1e-12:
        axis = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        axis = axis - a * np.dot(axis, a)
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


def _rot_z(degrees):
    t = np.radians(degrees)
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_name(direction):
    """'+X', '-Y', ... for a direction within AXIS_SNAP_DEGREES of a world axis, else 'x, y, z'."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    for name, a in _AXES.items():
        if np.degrees(np.arccos(np.clip(np.dot(d, a), -1.0, 1.0))) <= AXIS_SNAP_DEGREES:
            return name
    return "({:.2f}, {:.2f}, {:.2f})".format(*d)


def long_axis(vertices):
    """The body's measured up: (unit axis (3,), degrees from +Z, centroid fraction).

    The axis is the principal direction of largest spread (head to feet for a
    standing body in any rest pose: its variance is about twice the arm span's
    in an A- or T-pose), signed so that the vertex centroid is on its upper side
    (a body's centroid lies above mid-height: 0.59 of the height on the fixtures).
    centroid fraction: where the centroid lies between the lowest and highest
    vertex along Z (0..1).
    """
    V = np.asarray(vertices, dtype=np.float64)
    c = V.mean(axis=0)
    _w, E = np.linalg.eigh(np.cov((V - c).T))
    axis = E[:, -1]
    t = (V - c) @ axis
    if c @ axis - (V @ axis).min() < 0.5 * np.ptp(t):   # centroid below the middle: flip
        axis = -axis
    h = np.ptp(V[:, 2])
    frac = float((c[2] - V[:, 2].min()) / h) if h > 0 else 0.0
    deg = float(np.degrees(np.arccos(np.clip(axis[2], -1.0, 1.0))))
    return axis, deg, frac


def check_upright(vertices, names=None):
    """Raise PlacementError unless the Source's standard pose stands along +Z.

    Standing: its long axis within UPRIGHT_DEGREES of Z and its centroid above
    UPRIGHT_CENTROID_FRACTION of its height. The message names the measured up axis.
    Where it stands is not checked: a rig lifted off the ground whose motion floats is
    what the scene shows (its result floats with it, without ground contacts), and one
    lifted while its clip is put on the ground (Load Motion) is fine.
    """
    who = _label(names, "source", "the Source")
    axis, deg, frac = long_axis(vertices)
    if min(deg, 180.0 - deg) > UPRIGHT_DEGREES:
        lying = min(deg, 180.0 - deg) > 30.0
        raise errors.PlacementError(
            f"{who} does not stand upright in its standard pose: its long (feet-to-head) axis points "
            f"along {axis_name(axis)}, {min(deg, 180.0 - deg):.0f}° from Z"
            + ("" if lying else f" (a standing body's is within {UPRIGHT_DEGREES:g}°)")
            + ". The ground and up come from the scene (Z up): stand the Source's standard pose upright "
            "(rotate its object or rig back), or apply the rotation of data exported Y-up")
    if frac < UPRIGHT_CENTROID_FRACTION:
        raise errors.PlacementError(
            f"{who} stands upside down in its standard pose (its centroid is at {frac:.2f} of its height; "
            "a standing body's is above the middle): turn it 180° so that it stands on the ground, Z up")
    return axis


def _candidate_axes(axes=None):
    """World axes, then the six axes of ``axes`` (a rotation: the Target object's), unit rows."""
    out = [np.asarray(a, dtype=np.float64) for a in _AXES.values()]
    if axes is not None:
        A = np.asarray(axes, dtype=np.float64)
        out += [sign * A[:, k] for k in range(3) for sign in (1.0, -1.0)]
    return np.array(out)


def read_up(estimate, axes=None):
    """The exact up of a measured one: the nearest world axis or axis of ``axes`` within
    AXIS_SNAP_DEGREES, or None when none is that near."""
    d = np.asarray(estimate, dtype=np.float64)
    d = d / np.linalg.norm(d)
    candidates = _candidate_axes(axes)
    cos = candidates @ d
    k = int(np.argmax(cos))
    if np.degrees(np.arccos(np.clip(cos[k], -1.0, 1.0))) <= AXIS_SNAP_DEGREES:
        return candidates[k] / np.linalg.norm(candidates[k])
    return None


def target_alignment(source_rest, target_rest, names=None, axes=None):
    """The Target's rest turned into the Source's frame (a Placement; see the module docstring).

    axes: optional (3, 3) rotation of the Target's object (its world matrix without scale):
    its axes are candidate ups besides the world's. Raises PlacementError when the measured
    up is near none of them (a tilt read from the shape alone would be a guess)."""
    S = np.asarray(source_rest, dtype=np.float64)
    T = np.asarray(target_rest, dtype=np.float64)
    who = _label(names, "target", "the Target")
    src = _label(names, "source", "the Source")
    R = kabsch(T, S)
    measured = R.T @ np.array([0.0, 0.0, 1.0])          # the Target's up, in its own coordinates
    up = read_up(measured, axes)
    if up is None:
        off = float(np.degrees(np.arccos(np.clip(measured[2] / np.linalg.norm(measured), -1.0, 1.0))))
        raise errors.PlacementError(
            f"{who} is tilted {off:.0f}° from Z (its up, measured by fitting it onto {src}, points along "
            f"{axis_name(measured)}), not along a world axis" + (" or one of its object's axes" if axes is not None
                                                                 else "")
            + f": its up can be read exactly only within {AXIS_SNAP_DEGREES:g}° of one (two bodies fit "
            "within about 1°, so a tilt read from the shape alone would be a guess). Turn the Target's object, "
            "not its mesh (any rotation of the object is fine), or apply only quarter turns to the mesh")
    tilt = _rotation_between(up, np.array([0.0, 0.0, 1.0]))
    center = T.mean(axis=0)
    tilted = (T - center) @ tilt.T
    # facing: the horizontal fit of the tilted Target onto the Source
    X, Y = tilted[:, :2], S[:, :2] - S[:, :2].mean(axis=0)
    H = X.T @ Y
    yaw = float(np.degrees(np.arctan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])))
    rotation = _rot_z(yaw) @ tilt
    tilt_deg = float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0))))
    lines = []
    if tilt_deg > REPORT_DEGREES:
        if tilt_deg > 180.0 - AXIS_SNAP_DEGREES:
            how = "upside down: turned 180° to stand"
        else:
            how = (f"{'lying' if tilt_deg > 30.0 else 'leaning'} (its up along {axis_name(up)}, "
                   f"{tilt_deg:.0f}° from Z): tilted upright")
        lines.append(f"{who} was {how} onto {src}")
    if abs(yaw) > REPORT_DEGREES:
        lines.append(f"{who} turned {abs(yaw):.0f}° about Z ({'counter-' if yaw > 0 else ''}clockwise "
                     f"seen from above) to face as {src}")
    lines = [line[0].upper() + line[1:] for line in lines]
    if lines:
        aligned = (T - center) @ rotation.T + center
    else:
        rotation, aligned = np.eye(3), T.copy()   # exactly as placed
    return Placement(rotation=rotation, center=center, target=aligned, tilt_degrees=tilt_deg,
                     yaw_degrees=yaw, up_axis=axis_name(up), source_height=float(np.ptp(S[:, 2])),
                     target_height=float(np.ptp(aligned[:, 2])), lines=lines)


def _scale_hint(ratio):
    """'0.01' for a ratio near a power of ten (or 2.54 / 0.3048 for inches / feet), else None."""
    for value, text in ((0.0254, "0.0254 (inches)"), (0.3048, "0.3048 (feet)"),
                        (1 / 0.0254, "39.37 (inches)"), (1 / 0.3048, "3.281 (feet)")):
        if abs(np.log(ratio / value)) < 0.15:
            return text
    k = np.round(np.log10(ratio))
    if k != 0 and abs(np.log10(ratio) - k) < 0.15:
        return f"{10.0 ** k:g}"
    return None


def check_heights(source_height, target_height, max_ratio=3.0, names=None):
    """Raise UnitsError when target_height / source_height (metres, along Z) is outside
    [1 / max_ratio, max_ratio]; max_ratio None or inf: no limit."""
    if max_ratio is None or not np.isfinite(max_ratio):
        return
    src = _label(names, "source", "the Source")
    who = _label(names, "target", "the Target")
    hs, ht = float(source_height), float(target_height)
    if hs <= 0 or ht <= 0:
        raise errors.UnitsError(f"{src if hs <= 0 else who} has no height (flat along Z)")
    ratio = ht / hs
    if 1.0 / max_ratio <= ratio <= max_ratio:
        return
    # the one further from a human's 1.7 m is the likely culprit
    odd, h, r = (who, ht, ratio) if abs(np.log(ht / 1.7)) >= abs(np.log(hs / 1.7)) else (src, hs, 1.0 / ratio)
    hint = _scale_hint(h / 1.7) if h > 0 else None
    cause = (f"object scale {hint}?" if hint else "an unapplied object scale or other units?")
    raise errors.UnitsError(
        f"{odd} is {h:.3g} m tall: {cause} (Target {ht:.3g} m, Source {hs:.3g} m: ratio {ratio:.3g}, outside "
        f"1/{max_ratio:g}-{max_ratio:g}; apply the scale (Ctrl+A › Scale), or raise Max Height Ratio "
        "for true extremes)")


#: A posed source whose lowest vertex is more than this below the ground (metres) is sunk
#: into it (a rig moved down): the ground would push the result out. Motion capture puts
#: feet a few centimetres under the floor; a body lying on the ground is on it.
MAX_SINK = 0.10


def check_posed_frames(source_rest, frames, polygons, names=None, frame_numbers=None, ground=None):
    """``check_posed_scale`` on every frame (f, n, 3) of a motion, the message naming the
    first bad frame (``frame_numbers``: the scene's, default 0-based). A few milliseconds a
    frame: the add-on and the batch run it on every frame they solve, so a rig scaled or
    turned (about the wrong pivots) at any frame is refused. With ``ground`` (metres), a
    frame sunk more than MAX_SINK below it is refused too (PlacementError). How the posed
    source stands or lies is not checked: that is the motion (a fall is legitimate), and
    so is a motion above the ground (a jump; a lifted rig floats as the scene shows).
    Returns the ratios."""
    out = []
    E = polygon_half_edges(polygons)[::4]
    for k, frame in enumerate(frames):
        number = frame_numbers[k] if frame_numbers is not None else k
        out.append(check_posed_scale(source_rest, frame, polygons, names, frame=number, edges=E))
        if ground is not None:
            low = float(np.min(np.asarray(frame)[:, 2]))
            if low < ground - MAX_SINK:
                who = _label(names, "posed", "the posed source")
                raise errors.PlacementError(
                    f"{who} at frame {number} is {ground - low:.2f} m below the ground (its lowest vertex at "
                    f"z = {low:.3g} m, the ground at {ground:.3g} m): the ground would push the result out of it. "
                    "Move the rig up onto the ground, or set Ground Height to its feet")
    return out


def check_posed_scale(source_rest, source_posed, polygons, names=None, frame=None, edges=None):
    """Raise UnitsError when the posed source is not its rest's size or shape: the median
    edge length ratio (a pose barely changes it: 0.99-1.01 on the fixture poses) outside
    [1 / MAX_POSED_SCALE, MAX_POSED_SCALE] (an armature object scaled with its mesh), or
    edges changed by more than MAX_POSED_EDGE_CHANGE on average (a scaled armature object
    deforming an unscaled mesh: bones turn about the wrong pivots). Returns the ratio."""
    # every 4th half-edge (each edge appears twice on a closed mesh): 13k of the 53k on the
    # MakeHuman mesh; the ratio and the mean change agree with all edges' within 0.004 on
    # the fixture poses, in a quarter of the time
    E = polygon_half_edges(polygons)[::4] if edges is None else edges
    S = np.asarray(source_rest, dtype=np.float64)
    P = np.asarray(source_posed, dtype=np.float64)

    def lengths(V):
        d = V[E[:, 0]] - V[E[:, 1]]
        return np.sqrt(np.einsum("ij,ij->i", d, d))

    rest, posed = lengths(S), lengths(P)
    ratio = float(np.median(posed) / max(np.median(rest), 1e-30))
    who = _label(names, "posed", "the posed source") + (f" at frame {frame}" if frame is not None else "")
    src = _label(names, "source", "the Source")
    if 1.0 / MAX_POSED_SCALE <= ratio <= MAX_POSED_SCALE:
        change = float(np.mean(np.abs(posed / np.maximum(rest, 1e-30) - 1.0)))
        if change > MAX_POSED_EDGE_CHANGE:
            raise errors.UnitsError(
                f"{who} is distorted: its edges differ in length by {change * 100:.0f} % on average from "
                f"{src}'s standard pose (a pose changes them by at most {MAX_POSED_EDGE_CHANGE * 100:.0f} %): "
                "a scaled armature object deforming an unscaled mesh? Apply the scale to the rig "
                "(Ctrl+A › Scale), or check the posed source's modifiers and shape keys")
        return ratio
    hint = _scale_hint(ratio)
    raise errors.UnitsError(
        f"{who} is {ratio:.2g} times the size of {src}'s standard pose (median edge "
        f"{np.median(posed) * 1000:.3g} mm vs {np.median(rest) * 1000:.3g} mm, height {np.ptp(P[:, 2]):.3g} m): "
        + (f"armature or object scale {hint}? " if hint else "a scaled armature or object? ")
        + "Apply the scale to the rig and the mesh")


def place(source_rest, source_posed, target_rest, polygons, settings=None, names=None, upright=True,
          target_axes=None):
    """All placement checks, then the Target in the solve frame (a Placement).

    source_rest, source_posed, target_rest: (n, 3) metres in the scene; names:
    optional {"source", "posed", "target"} -> how messages name them ("Source 'Walker'");
    target_axes: optional (3, 3) rotation of the Target's object (``target_alignment``).
    Raises PlacementError (Source not upright; upright=False skips that check: core's
    validate does, as test primitives lie along X; the Target's up not readable) and
    UnitsError (heights, posed scale).
    """
    max_ratio = getattr(settings, "max_height_ratio", 3.0) if settings is not None else 3.0
    if upright:
        check_upright(source_rest, names)
    check_posed_scale(source_rest, source_posed, polygons, names)
    pl = target_alignment(source_rest, target_rest, names, target_axes)
    check_heights(pl.source_height, pl.target_height, max_ratio, names)
    return pl
