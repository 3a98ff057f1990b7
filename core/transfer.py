# SPDX-License-Identifier: GPL-3.0-or-later
"""transfer_pose: morph the posed source into the target's shape (the public entry point)."""

import hashlib
import time
from dataclasses import dataclass, field

import numpy as np

from . import inputs, minimize_fast, minimize_paper
from .contacts import _detect, body_height, kept_pairs
from .collision import CollisionModel
from .energy import TERMS, EnergyModel
from .initial import posed_by_parts
from .placement import target_alignment
from .mesh import _polygon_arrays
from .metrics import unmet_contacts
from .shape import ShapeOperator
from .settings import as_settings
from .validate import validate
from .warm_start import blend_weights


# The last topology's validated layout, Laplacian factorisation and part surfaces:
# the add-on and the benchmark transfer many poses on one topology.
_TOPOLOGY_CACHE = {}


def _topology_key(polygons, parts, root):
    corners, _, sizes = _polygon_arrays(polygons)
    h = hashlib.blake2b(digest_size=16)
    h.update(np.ascontiguousarray(corners, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(sizes, dtype=np.int64).tobytes())
    for name in parts:
        h.update(repr(name).encode())
        h.update(np.ascontiguousarray(np.asarray(parts[name]).reshape(-1), dtype=np.int64).tobytes())
    h.update(repr(root).encode())
    return h.hexdigest()


def clear_cache():
    """Forget the cached topology (layout, factorisations, part surfaces)."""
    _TOPOLOGY_CACHE.clear()


@dataclass
class TransferResult:
    """vertices (n, 3) metres; energies: dict term -> array, index 0 = the start, then
    one entry per iteration; the last entry is always the returned vertices' (the fast
    minimizer returns its lowest-energy iterate, appended again if it was an earlier
    one); terms as in core.energy.TERMS plus "total"; seconds: wall time of
    the whole call; iterations: outer iterations run; contacts: the contact groups
    used (kept and dropped); threshold: contact threshold in metres; minimizer;
    placement: report lines of how the Target was turned onto the Source (empty:
    used as placed; see ``core.placement``); unmet_contacts: the kept groups the
    result does not keep (``metrics.unmet_contacts``: parts, share of pairs kept,
    distances in mm), the farthest first."""

    vertices: np.ndarray
    energies: dict
    seconds: float
    iterations: int
    contacts: list
    threshold: float
    minimizer: str
    placement: list = None
    unmet_contacts: list = field(default_factory=list)


def transfer_pose(source_rest, source_posed, target_rest, polygons, parts, root, settings=None,
                  contacts=None, never_attract=None, on_iteration=None, progress=None, target_axes=None,
                  source_pivots=None, target_pivots=None):
    """Give the posed source the target's shape, keeping its kept contacts, without
    interpenetration.

    source_rest, source_posed, target_rest: (n, 3) metres, Z up, ground at
    settings.ground_height, the source's standard pose standing; the target may stand,
    face or lie any way (it is turned onto the source's rest first, see
    ``core.placement``; the result is where the posed source is; target_axes: optional
    (3, 3) rotation of the Target's object, whose axes are candidate ups besides the
    world's: a Target object turned any way is read exactly); polygons: shared
    (m, k) array or list of n-gons; parts:
    mapping part name -> vertex indices (each vertex in one part); root: root part.
    contacts: list of ContactGroup (default: ``detect_contacts`` with its defaults;
    only groups with keep=True attract). never_attract: (n,) bool mask of vertices
    that never attract. on_iteration(it, vertices, energies): optional hook after each
    iteration. progress(k, n): optional, called before iteration k of at most n (any
    thread; keep it cheap); returning True stops the transfer by raising
    ``errors.Cancelled`` (no result). settings: a Settings, a dict of its fields, or
    None (the defaults). Raises the typed errors of ``validate`` (and InputTypeError,
    SettingsError for wrong types and settings) before any work.
    source_pivots, target_pivots: optional {part name: (3,) metres}, the Source's and the
    Target's rig joints in ``source_rest``'s and ``target_rest``'s coordinates
    (``core.pivots.rig_pivots``): a part both give a joint starts turned about the Target's
    instead of its seam (docs/solver.md, "The rigs' joints as the limbs' pivots").
    """
    t0 = time.perf_counter()
    s = as_settings(settings)
    # types first: the cache key reads polygons and parts
    _polygon_arrays(polygons)
    parts = inputs.parts(parts)
    inputs.root(root, parts)
    inputs.callback("on_iteration", on_iteration)
    inputs.callback("progress", progress)
    key = _topology_key(polygons, parts, root)
    cached = _TOPOLOGY_CACHE.get(key)
    layout = validate(source_rest, source_posed, target_rest, polygons, parts, root, s,
                      layout=cached["layout"] if cached else None, target_axes=target_axes)
    if contacts is not None:
        contacts = inputs.contacts(contacts, layout.n_vertices, layout.names)
    never_attract = inputs.mask("never_attract", never_attract, layout.n_vertices)
    pivots = _pivots(source_pivots, target_pivots, layout.names)
    if cached is None:
        _TOPOLOGY_CACHE.clear()
        cached = _TOPOLOGY_CACHE[key] = {
            "layout": layout, "shape": ShapeOperator(polygons, layout.triangles, layout.n_vertices),
            "collision": CollisionModel(layout, s.joint_radius_factor),
            "blend": blend_weights(layout, polygons)}
    src_rest = np.asarray(source_rest, dtype=np.float64)
    posed = np.asarray(source_posed, dtype=np.float64)
    placed = target_alignment(src_rest, np.asarray(target_rest, dtype=np.float64), axes=target_axes)
    target = placed.target
    if contacts is None:
        contacts = _detect(src_rest, posed, layout, s, never_attract)
    pairs, ground = kept_pairs(contacts, layout.n_vertices, never_attract)
    threshold = s.threshold(body_height(target))
    model = EnergyModel(layout, polygons, target, s, pairs, ground, threshold,
                        shape_operator=cached["shape"], collision=cached["collision"],
                        volume_weights=cached["blend"])
    run = minimize_paper.minimize if s.minimizer == "paper" else minimize_fast.minimize
    start = posed if s.start_from() == "source" else posed_by_parts(
        layout, src_rest, posed, target, s.ground_height, weights=cached["blend"],
        pivots=None if pivots is None else (pivots[0], placed.apply(pivots[1])))
    V, history, iterations = run(model, start, s, on_iteration, progress)
    energies = {k: np.array([h[k] for h in history]) for k in TERMS + ("total",)}
    unmet = unmet_contacts(V, _without(contacts, never_attract), threshold, s.ground_height)
    return TransferResult(vertices=V, energies=energies, seconds=time.perf_counter() - t0,
                          iterations=iterations, contacts=list(contacts), threshold=threshold,
                          minimizer=s.minimizer, placement=list(placed.lines),
                          unmet_contacts=unmet)


def _pivots(source_pivots, target_pivots, names):
    """(source (p, 3), target (p, 3)) with NaN rows, or None unless both are given."""
    s = inputs.pivots(source_pivots, names, "source_pivots")
    t = inputs.pivots(target_pivots, names, "target_pivots")
    return None if s is None or t is None else (s, t)


def _without(groups, never_attract):
    """The groups with never-attract vertices' pairs removed (those are not asked for)."""
    if never_attract is None:
        return groups
    from .contacts import ContactGroup
    m = np.asarray(never_attract, dtype=bool).reshape(-1)
    out = []
    for g in groups:
        pr = np.asarray(g.pairs, dtype=np.int64).reshape(-1, 2)
        bad = m[pr[:, 0]] | (m[np.maximum(pr[:, 1], 0)] & (pr[:, 1] >= 0))
        out.append(ContactGroup(g.parts, pr[~bad], g.pose_driven, g.keep))
    return out
