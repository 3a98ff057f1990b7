# SPDX-License-Identifier: GPL-3.0-or-later
"""Animation transfer (paper section 6): a sequence of posed source frames, one
solve per frame, coherent over time. See docs/animation.md.

- Frame 0 is one pose: ``transfer_pose`` (cold start, the settings' iterations).
- Every later frame starts from the previous frame's correction carried onto
  this frame's cold start (``core.warm_start``) and runs ``warm_iterations``
  outer iterations of the same minimizer on an ``EnergyModel`` extended with
  two ground terms (``PinnedEnergyModel``); a frame that still penetrates the
  ground or another part by more than ``resolve_depth`` gets more iterations,
  one at a time, up to the cold budget.
- Planted feet: a vertex in ground contact in the source at t-1 and at t is
  pinned (the paper's max(d(v_t, v_t-1) - t, 0)^2 term, weight ``pin_weight``)
  to its previous result position moved by the source's own motion of that
  vertex (a rolling heel rolls; nothing slides that the source does not
  slide). Differences from the paper: the tolerance is ``pin_tolerance``
  (0.5 mm), not the contact threshold (1 % of a 1.7 m body is 17 mm, far
  above a visible slide), and only the horizontal distance counts (the
  height stays with the ground terms).
- Ground clearance (not in the paper): a vertex off the ground in the source
  (higher than its contact threshold) is kept at least ``clearance`` (1.0)
  times the target's threshold above it, so a swing foot that the shape change lowers
  does not scrape the floor (which reads as foot skating).
- Contacts are detected per frame (part pairs every ``detect_every``-th frame
  with ``detect_contacts``, the ground every frame) and merged by part pair
  across frames into ``AnimationContactGroup``s that carry their frames;
  keeping or dropping a group applies to all its frames.
- A zero-phase low-pass post-pass (``core.temporal_filter``, default strength
  0.5) on the result frames, holding planted vertices (pinned at t or t+1) to
  their unfiltered result, blended into their neighbours.
"""

import copy
import time
from dataclasses import dataclass, field

import numpy as np

from . import errors, frame_store, inputs, minimize_fast, minimize_paper, rigid, transfer
from .contacts import GROUND, ContactGroup, _close_pairs, _detect, body_height, never_attract_mask
from .energy import TERMS, EnergyModel
from .mesh import frame_anchors
from .metrics import GROUND_CONTACT_HEIGHT, MM, sequence_metrics
from .settings import MAX_COUNT, MAX_WEIGHT, _check_field, as_settings
from .temporal_filter import smooth_corrections
from .transfer import _pivots, transfer_pose
from .initial import posed_by_parts
from .placement import target_alignment
from .validate import validate
from .volume import part_volumes, volume_correction
from .warm_start import WarmStart

ANIMATION_TERMS = TERMS + ("ground_pin", "ground_clearance")


# Raised by (or for) a ``progress`` callback to stop early; one class for the whole core.
Cancelled = errors.Cancelled


@dataclass
class AnimationContactGroup(ContactGroup):
    """A contact group over a sequence. ``frames``: sorted (k,) frame indices where
    it occurs; ``frame_pairs``: {frame: (m, 2) pairs detected at that frame};
    ``pairs`` is the union over its frames (vertex, vertex; -1 for the ground)."""

    frames: np.ndarray = None
    frame_pairs: dict = field(default_factory=dict)

    def ranges(self):
        """Frame ranges as a list of inclusive (first, last) runs of consecutive frames."""
        f = np.asarray(self.frames if self.frames is not None else [], dtype=np.int64)
        if f.size == 0:
            return []
        cut = np.flatnonzero(np.diff(f) != 1)
        starts = np.concatenate([[0], cut + 1])
        ends = np.concatenate([cut, [len(f) - 1]])
        return [(int(f[a]), int(f[b])) for a, b in zip(starts, ends)]

    def pairs_at(self, frame):
        """(m, 2) int64 pairs at ``frame`` (empty if the group does not occur there)."""
        pr = self.frame_pairs.get(int(frame))
        return np.zeros((0, 2), dtype=np.int64) if pr is None else np.asarray(pr, dtype=np.int64)


def _frames_array(name, frames, n=None):
    """An (f, n, 3) array, or a ``core.frame_store.FrameSequence`` read frame by frame."""
    return frame_store.checked(name, frames, n)


# transfer_animation's own options: (name, kind, allowed) as in core.settings.CHECKS.
ANIMATION_CHECKS = (
    ("filter_strength", "float", (0.0, 1.0, False, False)),
    ("warm_iterations", "int", (1, MAX_COUNT, False, False)),
    ("warm_start", "bool", None),
    ("pin_weight", "float", (0.0, MAX_WEIGHT, False, False)),
    ("pin_tolerance", "float", (0.0, 1.0, False, False)),
    ("clearance", "float", (0.0, 10.0, False, False)),
    ("clearance_weight", "float", (0.0, MAX_WEIGHT, False, False)),
    ("resolve_depth", "float", (0.0, 1.0, False, False)),
    ("relax", "float", (0.0, 1.0, False, False)),
    ("detect_every", "int", (1, MAX_COUNT, False, False)),
    ("filter_hold", "bool", None),
    ("filter_target", "choice", ("result", "correction")),
    ("scale_root_motion", "bool", None),
    ("keep_unfiltered", "bool", None),
)


def check_animation_options(**options):
    """Check options of ``transfer_animation`` by name (SettingsError naming the option,
    its value and the allowed range; unknown names are refused, listing the valid ones)."""
    table = {name: (kind, allowed) for name, kind, allowed in ANIMATION_CHECKS}
    for name, value in options.items():
        if name not in table:
            raise errors.SettingsError(
                f"unknown animation option {name!r}; the options are {', '.join(table)}",
                name, value, ", ".join(table))
        kind, allowed = table[name]
        _check_field(name, value, kind, allowed, "animation", optional=False)
    return options


def detect_animation_contacts(source_rest, source_frames, polygons, parts, root, settings=None,
                              detect_every=1, never_attract=None, layout=None, progress=None):
    """Contact groups of a posed source sequence, merged across frames.

    source_rest (n, 3), source_frames (f, n, 3): metres. Pairs between parts are
    detected on every ``detect_every``-th frame (and the last); a frame in between
    uses the pairs of the last detected frame before it. Ground contacts are
    detected on every frame. Groups are merged by (part a, part b, shape- or
    pose-driven) as in ``core.detect_contacts``; ground groups by part.
    Returns a list of AnimationContactGroup (keep: pose-driven part pairs and all
    ground contacts, as for one pose). progress(frame_index, frame_count): optional,
    called after each frame; returning True raises ``Cancelled`` (nothing is returned).
    The per-frame pairs are stored as int32 (``pairs_at`` gives int64), a frame whose
    pairs equal the previous frame's sharing its array: they are held for the whole clip.
    """
    s = copy.copy(as_settings(settings))
    # an animation's frames stop their local repair rounds where the rigid push-outs stop:
    # the temporal filter moves the last tenths of a millimetre anyway, and the rounds cost
    # time a frame (the CMU walk's frames changed by up to 50 mm through the warm starts,
    # their worst depth did not)
    s.touch_depth = max(s.touch_depth, s.separation_depth)
    check_animation_options(detect_every=detect_every)
    inputs.callback("progress", progress)
    rest = inputs.points("source rest", source_rest)
    F = _frames_array("source frames", source_frames, len(rest))
    lay = validate(rest, F[0], rest, polygons, parts, root, s, layout=layout)
    n = lay.n_vertices
    k = int(detect_every)
    excl = never_attract_mask(never_attract, n)
    t = s.threshold(body_height(rest))
    label = lay.label
    found = {}   # key -> {frame: pairs}
    nf = len(F)
    detected = set(range(0, nf, k)) | {nf - 1}
    s_parts = copy.copy(s)
    s_parts.use_ground = False   # ground contacts are taken on every frame below
    last = {}
    rest_pairs = _close_pairs(lay, rest, t, excl)   # the same on every frame
    for fr in range(nf):
        X = F[fr]
        if fr in detected:
            # one pose's contacts, exactly as detect_contacts defines them
            last = {}
            for g in _detect(rest, X, lay, s_parts, excl, rest_pairs):
                if not g.is_ground:
                    last[(g.parts[0], g.parts[1], not g.pose_driven)] = np.asarray(g.pairs, dtype=np.int32)
        for key, pr in last.items():
            _store_pairs(found.setdefault(key, {}), fr, pr)
        if s.use_ground:
            # ground contacts on every frame (cheap; the planted-foot pins need them)
            near = X[:, 2] - s.ground_height <= t
            if excl is not None:
                near &= ~excl
            for q in np.unique(label[near]).tolist():
                idx = np.flatnonzero(near & (label == q)).astype(np.int32)
                _store_pairs(found.setdefault((lay.names[q], GROUND, None), {}), fr,
                             np.stack([idx, np.full(len(idx), -1, dtype=np.int32)], axis=1))
        if progress is not None and progress(fr, nf):
            raise Cancelled(f"contact detection cancelled after {fr + 1} of {nf} frames")
    at_rest = rest[:, 2] - s.ground_height <= t
    groups = []
    for key in sorted(found, key=lambda kk: (kk[1] == GROUND, kk[0], kk[1], bool(kk[2]))):
        fp = found[key]
        frames = np.array(sorted(fp), dtype=np.int64)
        union = np.unique(np.concatenate([fp[f] for f in frames]), axis=0).astype(np.int64)
        if key[1] == GROUND:
            pose_driven = not bool(np.any(at_rest[union[:, 0]]))
            keep = True
        else:
            pose_driven = keep = not key[2]
        groups.append(AnimationContactGroup((key[0], key[1]), union, pose_driven, keep,
                                            frames=frames, frame_pairs=fp))
    return groups


def _store_pairs(by_frame, frame, pairs):
    """by_frame[frame] = pairs, sharing the previous frame's array when they are equal."""
    prev = by_frame.get(frame - 1)
    by_frame[frame] = prev if prev is not None and np.array_equal(prev, pairs) else pairs


def _frame_contacts(groups, frame, n, never_attract=None):
    """Kept pairs (k, 2) and ground vertices (g,) active at ``frame``.

    AnimationContactGroups contribute their pairs at that frame; plain
    ContactGroups (no frames) apply to every frame."""
    pairs, ground = [], []
    for g in groups:
        if not g.keep:
            continue
        if getattr(g, "frames", None) is not None:
            pr = g.pairs_at(frame)
        else:
            pr = np.asarray(g.pairs, dtype=np.int64).reshape(-1, 2)
        if not len(pr):
            continue
        (ground if g.is_ground else pairs).append(pr)
    P = np.concatenate(pairs) if pairs else np.zeros((0, 2), dtype=np.int64)
    G = np.unique(np.concatenate(ground)[:, 0]) if ground else np.zeros(0, dtype=np.int64)
    if never_attract is not None:
        P = P[~(never_attract[P[:, 0]] | never_attract[P[:, 1]])]
        G = G[~never_attract[G]]
    if len(P) and (P.min() < 0 or P.max() >= n) or len(G) and (G.min() < 0 or G.max() >= n):
        raise errors.ContactError(f"contact groups at frame {frame} index vertices outside 0..{n - 1}")
    return P, G


class PinnedEnergyModel(EnergyModel):
    """EnergyModel plus the planted-ground term: sum over pinned vertices of
    max(|v - target|_xy - tolerance, 0)^2 (m^2), weight ``pin_weight``, named
    ``ground_pin`` in the energies and added to the total. Only the horizontal
    distance counts: sliding is horizontal, and the height stays with the
    ground terms (a 3-D pin holding a vertex that the rigid parts cannot place
    exactly keeps it below the floor)."""

    #: The final rigid push-outs of a frame stop at this depth (m), not at the settings'
    #: separation_depth: the frame's local contact rounds push out everything deeper than
    #: touch_depth (= separation_depth here) in the solves they run anyway for the contact
    #: pairs. (Set when a push-out moved a part by about the mean depth of its penetrating
    #: vertices: the last 1-2 mm took 0.9 of the fat female's 2.3 push-outs a frame;
    #: docs/mocap.md, "Session 10".)
    push_depth = minimize_fast.DEPTH_BOUND
    #: The push-outs' steps drop the push rows their linear model brings outside
    #: (``minimize_fast._push_step``), so one step reaches the deepest vertex instead of
    #: halving it: 1.66 -> 0.76 push-outs a warm frame onto the fat female (docs/mocap.md,
    #: "Session 11"). Single poses keep the plain step: their continuity and contact-pose
    #: cases were not measured with it.
    one_sided_push = True

    def __init__(self, *args, pin_weight=1.0, pin_tolerance=0.0005, clearance_weight=1.0, **kw):
        super().__init__(*args, **kw)
        self.pin_weight = float(pin_weight)
        self.pin_tolerance = float(pin_tolerance)
        self.clearance_weight = float(clearance_weight)
        self.set_pins(np.zeros(0, dtype=np.int64), np.zeros((0, 3)))
        self.set_clearance(np.zeros(0, dtype=bool), 0.0)

    def set_clearance(self, mask, height):
        """Vertices (n,) bool that are off the ground in the source: keep them at
        least ``height`` metres above it (a swing foot must not scrape the floor)."""
        self.clear_mask = np.asarray(mask, dtype=bool)
        self.clear_height = float(height)

    def _clearance_gaps(self, V):
        if not self.clear_mask.any() or self.clearance_weight <= 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        h = V[:, 2] - self.ground
        idx = np.flatnonzero(self.clear_mask & (h < self.clear_height))
        return idx, self.clear_height - h[idx]

    def set_pins(self, vertices, targets):
        self.pin_vertices = np.asarray(vertices, dtype=np.int64)
        self.pin_targets = np.asarray(targets, dtype=np.float64).reshape(-1, 3)

    def pin_distances(self, V):
        """Horizontal (x, y) distances of the pinned vertices to their targets, metres."""
        return np.linalg.norm(V[self.pin_vertices, :2] - self.pin_targets[:, :2], axis=1)

    def energies(self, V, penetrations=None):
        e = super().energies(V, penetrations)
        gap = np.maximum(self.pin_distances(V) - self.pin_tolerance, 0.0)
        e["ground_pin"] = float(np.sum(gap ** 2))
        _, low = self._clearance_gaps(V)
        e["ground_clearance"] = float(np.sum(low ** 2))
        e["total"] += self.pin_weight * e["ground_pin"] + self.clearance_weight * e["ground_clearance"]
        return e

    def contact_residuals(self, V, pen, *args, **kw):
        # the base terms with whatever options the minimizer passes, then ours
        r, J, c = super().contact_residuals(V, pen, *args, **kw)
        jac = J is not None
        low_idx, low = self._clearance_gaps(V)
        if len(low_idx):
            sw = np.sqrt(self.clearance_weight)
            ez = np.tile([0.0, 0.0, 1.0], (len(low_idx), 1))
            r = np.concatenate([r, sw * low])
            if jac:
                J = np.vstack([J, -sw * rigid.point_jacobian_rows(self.layout, V[low_idx],
                                                                  self.layout.label[low_idx], ez, c)])
        if not len(self.pin_vertices) or self.pin_weight <= 0:
            return r, J, c
        # Every pinned vertex gives two rows (x, y), zero inside the tolerance
        # but always with their Jacobian: a hinge row only where it is already
        # violated would let a step move planted feet unseen, and the step would
        # then be rejected on the true energy.
        idx = self.pin_vertices
        x = V[idx, :2] - self.pin_targets[:, :2]
        d = np.linalg.norm(x, axis=1)
        shrink = np.maximum(d - self.pin_tolerance, 0.0) / np.where(d > 0, d, 1.0)
        sw = np.sqrt(self.pin_weight)
        rp = sw * (x * shrink[:, None]).T.reshape(-1)
        if not jac:
            return np.concatenate([r, rp]), None, c
        lab = self.layout.label[idx]
        rows = [sw * rigid.point_jacobian_rows(self.layout, V[idx], lab, np.tile(ax, (len(idx), 1)), c)
                for ax in np.eye(3)[:2]]
        return np.concatenate([r, rp]), np.vstack([J] + rows), c


@dataclass
class AnimationResult:
    """frames (frames_done, n, 3) metres (filtered if filter_strength > 0);
    unfiltered: the per-frame solutions before the filter (None without it);
    energies: per frame, dict term -> (iterations + 1,) array (ANIMATION_TERMS and
    "total"); seconds, iterations: per frame (solve incl. warm start and contact
    bookkeeping); total_seconds: the whole call (setup, detection, filter);
    partial: cancelled before the last frame; frames_done; frame_count (requested);
    metrics: per frame, dict of cheap metrics (see ``frame_metrics``); contacts:
    the AnimationContactGroups used; pinned: per frame, the pinned vertex indices;
    threshold: contact threshold in metres; placement: report lines of how the
    Target was turned onto the Source (``core.placement``; empty: used as placed)."""

    frames: np.ndarray
    unfiltered: np.ndarray
    energies: list
    seconds: np.ndarray
    iterations: np.ndarray
    total_seconds: float
    partial: bool
    frames_done: int
    frame_count: int
    metrics: list
    contacts: list
    pinned: list
    threshold: float
    filter_strength: float = 0.0
    ground_height: float = 0.0
    placement: list = None

    def sequence_metrics(self):
        """Foot skating (mm/frame) and jitter (mm/frame^2) of the result frames."""
        return sequence_metrics(self.frames, self.ground_height)


def frame_metrics(frames, ground=0.0, pairs=None, threshold=None, pinned=None, pin_targets=None):
    """Cheap per-frame metrics of result frames (f, n, 3), a list of dicts:
    ``ground_depth_mm`` (deepest vertex below the ground), ``skating_mm`` and
    ``skating_max_mm`` (mean / largest XY step from the previous frame of vertices
    within metrics.GROUND_CONTACT_HEIGHT of the ground in both; None if none),
    ``contacts_kept_percent`` (of the frame's kept pairs within ``threshold``;
    None without pairs), ``pinned`` (count)."""
    F = np.asarray(frames, dtype=np.float64)
    out = []
    for t in range(len(F)):
        V = F[t]
        m = {"ground_depth_mm": float(max(0.0, ground - V[:, 2].min()) * MM),
             "skating_mm": None, "skating_max_mm": None, "contacts_kept_percent": None,
             "pinned": int(len(pinned[t])) if pinned is not None else 0}
        if t > 0:
            both = (V[:, 2] - ground <= GROUND_CONTACT_HEIGHT) & (F[t - 1][:, 2] - ground <= GROUND_CONTACT_HEIGHT)
            if both.any():
                step = np.linalg.norm(V[both, :2] - F[t - 1][both, :2], axis=1)
                m["skating_mm"], m["skating_max_mm"] = float(step.mean() * MM), float(step.max() * MM)
        pt = pairs[t] if pairs is not None else None
        if pt is not None and len(pt) and threshold is not None:
            d = np.linalg.norm(V[pt[:, 0]] - V[pt[:, 1]], axis=1)
            m["contacts_kept_percent"] = float(np.mean(d <= threshold) * 100.0)
        out.append(m)
    return out


def _hold_weights(L, steps=4):
    def weights(mask):
        m = mask.astype(np.float64)
        w = m.copy()
        for _ in range(steps):
            w = np.maximum(w + 0.5 * (L @ w), m)
        return np.clip(w, 0.0, 1.0)
    return weights


def _restore_volumes(layout, frames, target_volumes, hold=None, tolerance=0.005, steps=3, copy=True):
    """Per frame, move parts whose volume is off by more than ``tolerance`` (relative)
    along their normals back to the target's volume (m^3), leaving ``hold`` (f, n)
    vertices where they are; Newton steps, as in the single-pose solver. ``copy=False``
    works in place on a float64 array (the filter's fresh output)."""
    out = np.array(frames, dtype=np.float64, copy=copy)
    tv = np.asarray(target_volumes, dtype=np.float64)
    for t in range(len(out)):
        X = out[t]
        for _ in range(steps):
            vol = part_volumes(layout, X)
            off = np.abs(vol / tv - 1.0) > tolerance
            if not off.any():
                break
            d = volume_correction(layout, X, np.where(off, tv, vol), layout.triangles)
            if hold is not None:
                d[hold[t]] = 0.0
            X = X + d
        out[t] = X
    return out


class _KeptPairs:
    """Per frame, the kept pairs (k, 2) ``_frame_contacts`` gives, computed when asked for."""

    def __init__(self, groups, n, never_attract=None):
        self.groups, self.n, self.never_attract = groups, n, never_attract

    def __getitem__(self, t):
        return _frame_contacts(self.groups, t, self.n, self.never_attract)[0]


class _HoldMasks:
    """Per frame, the (n,) bool mask of the vertices pinned at t or t+1 (planted feet the
    filter holds), built when asked for: an (f, n) array would grow with the clip."""

    def __init__(self, pinned, count, n):
        self.pinned, self.count, self.n = pinned, int(count), int(n)

    def __len__(self):
        return self.count

    def __getitem__(self, t):
        m = np.zeros(self.n, dtype=bool)
        m[self.pinned[t]] = True
        if t + 1 < self.count:
            m[self.pinned[t + 1]] = True
        return m

    def __array__(self, dtype=None, copy=None):
        out = np.stack([self[t] for t in range(self.count)])
        return out if dtype is None else out.astype(dtype)


def _guard_depth(collision, frames, unfiltered, weights_of, depth, ground=None, reach=0.02, rounds=3):
    """Undo the filter where it sinks a part into another (in place on ``frames``).

    The post-pass moves each vertex on its own: where two parts pass close (a fat walker's
    thighs, an arm swinging past the belly) the smoothed frame can put a vertex deeper
    inside another part than the solve left it. Per frame, vertices deeper than ``depth``
    metres inside another part (``collision``: the solver's repulsion, the same rule as the
    metrics) or below ``ground`` (None: no ground), and every vertex within ``reach`` metres
    of them (the surface they are in), are blended back to the unfiltered frame with the
    hold's smooth falloff (``weights_of``), up to ``rounds`` times; from the second round on,
    the whole of both parts of each pair still deep goes back with them (a neighbourhood
    next to a still-filtered rest of its part can end deeper than it started). Returns the
    indices of the frames changed."""
    from scipy.spatial import cKDTree

    changed = []
    n = frames.shape[1]
    label = collision.layout.label
    for t in range(len(frames)):
        touched = False
        for rnd in range(rounds):
            X = frames[t]
            pen = collision.penetrations(X)
            mask = np.zeros(n, dtype=bool)
            hit = pen.depth > depth
            deep = pen.vertex[hit]
            mask[deep] = True
            if ground is not None:
                mask |= X[:, 2] < ground - depth
            if not mask.any():
                break
            if len(deep):
                near = cKDTree(X).query_ball_point(X[np.unique(deep)], reach)
                mask[np.unique(np.concatenate([np.asarray(k, dtype=np.int64) for k in near]))] = True
                if rnd > 0:
                    # the neighbourhood alone did not do it: the rest of the two parts is
                    # still filtered, and the closed surface of the part it is in (its seam
                    # fans) moves with all of it (an armpit vertex went 1.2 -> 1.8 mm deeper
                    # as its 2 cm went back): both parts go back to their solved place
                    mask |= np.isin(label, np.unique(np.concatenate([label[deep], pen.part[hit]])))
            w = weights_of(mask)
            frames[t] += w[:, None] * (unfiltered[t] - X)
            touched = True
        if touched:
            changed.append(t)
    return np.array(changed, dtype=np.int64)


def _planted_start(layout, V, pinned, targets, weights_of):
    """The warm start with its planted parts where their pins say (a new (n, 3) array).

    A cold start follows the source's root travel scaled to the target's legs, so its
    planted foot slides by (1 - scale) x the root's travel (2 mm a frame for a shorter
    target), and the carried correction slides with it. Each part with pinned vertices
    moves horizontally by their mean offset to their targets (``pinned`` (k,), ``targets``
    (k, 3), metres), fading into its neighbours with ``weights_of`` (the filter hold's
    falloff): the solve then starts with the feet planted. Without it a start whose
    other terms the solve's iteration could not improve on was returned as it was, feet
    2 mm off their pins (a walk onto the obese female skated 1.6 mm/frame, 0.3 before)."""
    out = np.array(V, dtype=np.float64, copy=True)
    lab = layout.label[pinned]
    for q in np.unique(lab).tolist():
        sel = lab == q
        d = np.zeros(3)
        d[:2] = (targets[sel, :2] - V[pinned[sel], :2]).mean(axis=0)
        w = weights_of(layout.label == q)
        out += w[:, None] * d
    return out


def _pose_groups(groups, frame):
    """The groups occurring at ``frame`` as plain ContactGroups (for transfer_pose)."""
    out = []
    for g in groups:
        if getattr(g, "frames", None) is not None:
            pr = g.pairs_at(frame)
            if len(pr):
                out.append(ContactGroup(g.parts, pr, g.pose_driven, g.keep))
        else:
            out.append(g)
    return out


def _deepest(model, V, energies, depth):
    """The larger of V's depth below the ground and its deepest vertex inside another
    part, metres; the part test is skipped when the repulsion energy (a sum of
    squared depths) shows that no vertex is deeper than ``depth``."""
    d = max(model.ground - float(V[:, 2].min()), 0.0) if model.settings.use_ground else 0.0
    if energies["repulsion"] > depth ** 2:
        pen = model.collision.penetrations(V)
        if len(pen.depth):
            d = max(d, float(pen.depth.max()))
    return d


def _cold_start(layout, source_rest, posed, target_rest, settings, weights=None, stride=None, pivots=None):
    """What transfer_pose starts one pose from: the target's rest posed part by part
    (the fast minimizer's default) or the posed source. stride: (3,) horizontal
    offset added to the parts start (see ``_stride_offsets``). pivots: the (source, target)
    rig joints in the solve frame, or None (``posed_by_parts``)."""
    start = settings.start_from() if hasattr(settings, "start_from") else "source"
    if start == "source":
        X = posed
    else:
        X = posed_by_parts(layout, source_rest, posed, target_rest, settings.ground_height, weights, pivots)
    return X if stride is None else X + stride


def _stride_offsets(layout, source_rest, frames, target_rest, origin=None):
    """(f, 3) per-frame horizontal offsets that scale the source's root travel since
    the first frame by the ratio of hip heights (target / source), as skeletal
    retargeting does: a child takes shorter steps. Without it the cold starts
    follow the adult's stride while the planted feet are pinned, and the legs
    drift apart from the hips (85 mm by frame 7 of a run, adult to child).
    origin: (3,) the source's root centroid the travel is measured from (metres;
    default: the first frame's)."""
    root = layout.members[layout.root]

    def hip_height(X):
        return float(X[root, 2].mean() - X[:, 2].min())

    k = hip_height(np.asarray(target_rest, dtype=np.float64)) / max(
        hip_height(np.asarray(source_rest, dtype=np.float64)), 1e-12)
    if isinstance(frames, np.ndarray):
        c = frames[:, root, :].mean(axis=1)
    else:   # a FrameSequence: one frame at a time
        c = np.array([frames[t][root].mean(axis=0) for t in range(len(frames))])
    c0 = c[0] if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
    out = (k - 1.0) * (c - c0)
    out[:, 2] = 0.0
    return out


def _cached_operators(polygons, parts, root):
    """transfer_pose's cached shape factorisation and part surfaces for this topology
    (filled by the first frame's transfer_pose), as EnergyModel keyword arguments."""
    cache = getattr(transfer, "_TOPOLOGY_CACHE", None)
    if not cache or not hasattr(transfer, "_topology_key"):
        return {}
    hit = cache.get(transfer._topology_key(polygons, parts, root))
    if not hit:
        return {}
    return {"shape_operator": hit.get("shape"), "collision": hit.get("collision")}


def transfer_animation(source_rest, source_frames, target_rest, polygons, parts, root, settings=None,
                       contacts=None, progress=None, filter_strength=0.5, warm_iterations=1,
                       warm_start=True, pin_weight=1.0, pin_tolerance=0.0005, clearance=1.0,
                       clearance_weight=1.0, resolve_depth=0.001, relax=0.1, detect_every=1,
                       never_attract=None, filter_hold=True, filter_target="result",
                       scale_root_motion=True, root_origin=None, keep_unfiltered=True,
                       target_axes=None, source_pivots=None, target_pivots=None):
    """Give every frame of the posed source the target's shape (see the module docstring).

    source_rest, target_rest (n, 3); source_frames (f, n, 3); metres, Z up.
    polygons, parts, root: the shared topology (as ``transfer_pose``).
    contacts: AnimationContactGroups (``detect_animation_contacts``; default:
    detected with its defaults) or plain ContactGroups (applied to every frame);
    only kept groups attract. progress(frame_index, frame_count): called after
    each solved frame (0-based index); returning True or raising ``Cancelled``
    stops the run: the result then holds the frames done, partial=True.
    filter_strength in [0, 1]: zero-phase low-pass post-pass, 0 = off;
    filter_hold: keep pinned vertices at their unfiltered result; filter_target:
    "result" (filter the frames) or "correction" (filter result - posed source).
    warm_iterations: outer iterations per frame after the first (the first
    uses the settings'). warm_start=False starts every frame from its posed
    source (cold; for comparison). pin_weight, pin_tolerance (metres): the
    planted-ground term. clearance (fraction of the target's contact threshold),
    clearance_weight: vertices off the ground in the source (higher than its
    threshold) are kept at least that high (0 = off). resolve_depth (metres): a
    warm frame still deeper than this below the ground or inside another part
    gets more iterations, one at a time, while they reduce that depth by 10 %,
    up to the settings' budget (0 = never).
    relax in [0, 1]: share of the carried rigid correction given back to the
    cold start per frame (0 = carry all), so a correction the energies no longer
    need fades instead of persisting. detect_every: contact
    detection stride (frames). scale_root_motion: the starts follow the source's
    root travel scaled by the ratio of hip heights (target / source), as skeletal
    retargeting does, so a child's planted feet do not have to keep up with an
    adult's stride; False keeps the source's travel. root_origin: (3,) source
    root centroid (metres) the travel is measured from (default: the first
    frame's); farmed chunks of one range pass the same origin so they agree.
    source_frames may also be a ``core.frame_store.FrameSequence`` (frames read one at
    a time, e.g. a ``FrameFile`` on disk): memory then does not grow with the clip
    beyond the result. keep_unfiltered=False filters the result in place
    (``AnimationResult.unfiltered`` is None; the same frames): a long bake holds one
    result, not two.
    target_axes: optional (3, 3) rotation of the Target's object (as ``transfer_pose``).
    source_pivots, target_pivots: optional {part name: (3,) metres}, the rigs' joints (as
    ``transfer_pose``): every frame's cold start turns the parts both give about them.
    """
    t_start = time.perf_counter()
    s = copy.copy(as_settings(settings))
    # an animation's frames stop their local repair rounds where the rigid push-outs stop:
    # the temporal filter moves the last tenths of a millimetre anyway, and the rounds cost
    # time a frame (the CMU walk's frames changed by up to 50 mm through the warm starts,
    # their worst depth did not)
    s.touch_depth = max(s.touch_depth, s.separation_depth)
    check_animation_options(
        filter_strength=filter_strength, warm_iterations=warm_iterations, warm_start=warm_start,
        pin_weight=pin_weight, pin_tolerance=pin_tolerance, clearance=clearance,
        clearance_weight=clearance_weight, resolve_depth=resolve_depth, relax=relax,
        detect_every=detect_every, filter_hold=filter_hold, filter_target=filter_target,
        scale_root_motion=scale_root_motion, keep_unfiltered=keep_unfiltered)
    inputs.callback("progress", progress)
    if root_origin is not None:
        try:
            ro = np.asarray(root_origin, dtype=np.float64)
        except (TypeError, ValueError):
            ro = None
        if ro is None or ro.shape != (3,) or not np.all(np.abs(ro) <= inputs.MAX_COORDINATE):
            raise errors.SettingsError(
                f"root_origin must be 3 finite numbers (metres) within 10 km, got {root_origin!r}",
                "root_origin", root_origin, "3 finite numbers")
    rest_arr = inputs.points("source rest", source_rest)
    n = rest_arr.shape[0]
    P = _frames_array("source frames", source_frames, n)
    layout = validate(source_rest, P[0], target_rest, polygons, parts, root, s, target_axes=target_axes)
    src_rest = rest_arr
    placed = target_alignment(src_rest, np.asarray(target_rest, dtype=np.float64), axes=target_axes)
    target = placed.target   # the frames' transfer_pose then finds it aligned
    pivots = _pivots(source_pivots, target_pivots, layout.names)
    if pivots is not None:
        pivots = (pivots[0], placed.apply(pivots[1]))
        have = np.isfinite(pivots[0][:, 0]) & np.isfinite(pivots[1][:, 0])   # NaN rows are no input
        pivots_aligned = ({layout.names[q]: pivots[0][q] for q in np.flatnonzero(have)},
                          {layout.names[q]: pivots[1][q] for q in np.flatnonzero(have)})
    else:
        pivots_aligned = (None, None)
    na = inputs.mask("never_attract", never_attract, layout.n_vertices)
    if contacts is None:
        contacts = detect_animation_contacts(src_rest, P, polygons, parts, root, s, detect_every, na, layout)
    contacts = inputs.contacts(contacts, layout.n_vertices, layout.names)
    threshold = s.threshold(body_height(target))
    threshold_src = s.threshold(body_height(src_rest))
    model = None
    run = minimize_paper.minimize if s.minimizer == "paper" else minimize_fast.minimize
    s_warm = copy.copy(s)
    s_warm.max_iterations = int(warm_iterations)
    s_one = copy.copy(s)
    s_one.max_iterations = 1
    starter = WarmStart(layout, polygons, layout.triangles, frame_anchors(layout.n_vertices, polygons))
    if scale_root_motion:
        stride = _stride_offsets(layout, src_rest, P, target, root_origin)
    else:
        stride = np.zeros((len(P), 3))

    f = len(P)
    # the result, filled frame by frame (pages are committed as frames are written)
    R = np.empty((f, layout.n_vertices, 3))
    energies, seconds, iters, pinned = [], [], [], []
    prev_ground = None
    falloff = None
    partial = False
    done = 0
    P_prev = None
    for t in range(f):
        t0 = time.perf_counter()
        P_t = P[t]
        pairs, ground = _frame_contacts(contacts, t, layout.n_vertices, na)
        if t == 0 or not warm_start:
            # a first (or cold) frame is one pose: exactly what transfer_pose does
            # shifted by the scaled root travel (the solve is translation-invariant
            # along the ground)
            res = transfer_pose(src_rest, P_t + stride[t], target, polygons, parts, root, s,
                                contacts=_pose_groups(contacts, t), never_attract=na,
                                source_pivots=pivots_aligned[0], target_pivots=pivots_aligned[1])
            V, it = res.vertices, res.iterations
            hist = dict(res.energies)
            hist["ground_pin"] = np.zeros_like(hist["total"])
            hist["ground_clearance"] = np.zeros_like(hist["total"])
            pins = np.zeros(0, dtype=np.int64)
        else:
            if model is None:
                model = PinnedEnergyModel(layout, polygons, target, s, pairs, ground, threshold,
                                          pin_weight=pin_weight, pin_tolerance=pin_tolerance,
                                          clearance_weight=clearance_weight, volume_weights=starter.weights,
                                          **_cached_operators(polygons, parts, root))
            model.pairs, model.ground_vertices = pairs, ground
            if clearance > 0 and s.use_ground:
                off = P_t[:, 2] - s.ground_height > threshold_src
                off[ground] = False
                model.set_clearance(off, clearance * threshold)
            pv = np.intersect1d(prev_ground, ground)
            # where the planted vertex would be if it moved exactly as the source's does
            model.set_pins(pv, R[t - 1][pv] + (P_t[pv] - P_prev[pv]))
            base_now = _cold_start(layout, src_rest, P_t, target, s, starter.weights, stride[t], pivots)
            V0 = starter(base_prev, R[t - 1], base_now, relax)
            if len(pv) and pin_weight > 0:
                if falloff is None:
                    from .mesh import uniform_laplacian
                    falloff = _hold_weights(uniform_laplacian(layout.n_vertices, polygons))
                V0 = _planted_start(layout, V0, pv, model.pin_targets, falloff)
            V, history, it = run(model, V0, s_warm)
            # contacts the few warm iterations left unresolved (a foot landing) get
            # more, one at a time, up to the cold start's budget
            deep = _deepest(model, V, history[-1], resolve_depth) if resolve_depth > 0 else 0.0
            while it < s.iterations() and deep > resolve_depth:
                V, more, k = run(model, V, s_one)
                history += more[1:]
                it += k
                now = _deepest(model, V, history[-1], resolve_depth)
                if now > 0.9 * deep:    # no real progress: a rigid step cannot do better
                    break
                deep = now
            hist = {k: np.array([h[k] for h in history]) for k in ANIMATION_TERMS + ("total",)}
            pins = model.pin_vertices.copy()
        base_prev = base_now if t > 0 and warm_start else _cold_start(layout, src_rest, P_t, target, s,
                                                                      starter.weights, stride[t], pivots)
        P_prev = P_t
        R[t] = V
        done = t + 1
        energies.append(hist)
        seconds.append(time.perf_counter() - t0)
        iters.append(it)
        pinned.append(pins)
        prev_ground = ground
        if progress is not None:
            try:
                stop = progress(t, f)
            except Cancelled:
                stop = True
            if stop:
                partial = t < f - 1
                break
    R = R[:done]   # a cancelled run: the frames done (a view)
    unfiltered = None
    if filter_strength > 0 and done >= 3:
        if keep_unfiltered:
            unfiltered = R
        hold, weights = None, None
        if filter_hold:
            hold = _HoldMasks(pinned, done, layout.n_vertices)
            from .mesh import uniform_laplacian
            weights = _hold_weights(uniform_laplacian(layout.n_vertices, polygons))
        # "correction": filter result - posed source (keeps the source's own
        # accelerations); "result": filter the result itself
        base = None
        if filter_target == "correction":
            base = P[:done] if isinstance(P, np.ndarray) else P.array(done)
        # the depth guard below needs the solved frames; a streamed run keeps them on
        # disk (FrameFile), not in memory
        solved = unfiltered
        if resolve_depth > 0 and not keep_unfiltered:
            from .frame_store import FrameFile
            solved = FrameFile(layout.n_vertices)
            for t in range(done):
                solved.append(R[t])
        R = smooth_corrections(base, R, filter_strength, hold, weights, in_place=not keep_unfiltered)
        # Held (planted) vertices keep their unfiltered place while their neighbours
        # are filtered: at stance handovers that changed a foot's volume by up to 6 %.
        R = _restore_volumes(layout, R, part_volumes(layout, target), hold, copy=False)
        if resolve_depth > 0:
            # the filter must not undo what the solve fixed: where it sinks a part into
            # another deeper than resolve_depth, that neighbourhood keeps its solved place
            if model is not None:
                collision = model.collision
            else:
                from .collision import CollisionModel
                collision = CollisionModel(layout, s.joint_radius_factor)
                collision.ignore_rest_overlaps(target)
            if weights is None:
                from .mesh import uniform_laplacian
                weights = _hold_weights(uniform_laplacian(layout.n_vertices, polygons))
            guarded = _guard_depth(collision, R, solved, weights, resolve_depth,
                                   s.ground_height if s.use_ground else None)
            if solved is not unfiltered:
                solved.close()
            if len(guarded):
                # the blend bends the skin between solved and filtered places, as the hold
                # does (a fat female's hand lost 7.4 % at a swing): volumes once more, frame
                # by frame in place (R[guarded] was a copy of every guarded frame)
                volumes = part_volumes(layout, target)
                for t in guarded.tolist():
                    _restore_volumes(layout, R[t:t + 1], volumes, None if hold is None else [hold[t]],
                                     copy=False)
    # the frames' kept pairs again, frame by frame (a list of them grew with the clip)
    met = frame_metrics(R, s.ground_height, _KeptPairs(contacts, layout.n_vertices, na), threshold, pinned)
    for t in range(done):
        met[t]["repulsion"] = float(energies[t]["repulsion"][-1])
    return AnimationResult(frames=R, unfiltered=unfiltered, energies=energies, seconds=np.array(seconds),
                           iterations=np.array(iters), total_seconds=time.perf_counter() - t_start,
                           partial=partial, frames_done=done, frame_count=f, metrics=met,
                           contacts=contacts, pinned=pinned, threshold=threshold,
                           filter_strength=float(filter_strength), ground_height=s.ground_height,
                           placement=list(placed.lines))
