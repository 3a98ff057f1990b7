# SPDX-License-Identifier: GPL-3.0-or-later
"""Quality metrics for a retargeted mesh (the benchmark and the report box).

Inputs are (n, 3) float arrays in metres, Z up, one shared topology; parts are
a mapping part name -> vertex indices. Outputs are in millimetres (distances),
percent (shares, volume errors) or mm per frame (sequences).

Definitions (kept in line with ``shared/notes/peers-and-metrics.md``):

- PVE: mean per-vertex distance to the ground truth after removing the mean
  translation of each mesh.
- Penetration: share of vertices inside another part's closed surface (each
  part closed over its seams by fans to the seam centroids), and the largest
  depth: distance from a penetrating vertex to that closed surface. Parts that
  share a seam (parent and child in the part tree) always overlap a little
  around their joint after skinning, so between them a vertex counts only
  *away from the joint*: farther from the joint (the centroid of their seam)
  than ``JOINT_RADIUS_FACTOR`` times the seam's radius (the largest distance
  of a seam vertex from the joint), measured on the evaluated mesh. A vertex
  inside several parts counts once, with its largest depth; depths up to
  ``MIN_DEPTH`` do not count (a vertex on the surface). The depth and count
  are also given for non-adjacent parts alone (the solver's hard target).
  Separately, the largest depth below the ground plane.
- Contacts: share of the given contact vertex pairs (i, j) whose distance in
  the result is within the threshold (kept), and the minimum gap (distance)
  of the pairs, overall and per group. The vertex pairs are strict: a hand
  that touches the belly a few centimetres from where the source's did loses
  them. So a surface variant is given too: the share of pairs (i, j) where i
  is within the threshold of the closed surface of j's part or j of i's (in
  contact with the part, anywhere), and the per-group minimum of those
  distances.
- Mapped contacts (a character of another topology, driven through a template fit): the
  template's vertex pairs read at the points of the character's surface where the template's
  vertices sit (``binding.surface_points``), followed onto the driven character; kept within
  the threshold as above (issue #13's measure; docs/topology.md "Contacts on the character").
- Volume error: per part, signed volume of the closed part vs the target's
  rest, in percent of the target's.
- Shape error: mean distance between the local-frame Laplacian offsets of the
  result and of the target's rest (the shape representation of the paper).
- Foot skating: mean horizontal motion per frame of vertices that are within
  ``GROUND_CONTACT_HEIGHT`` of the ground in two consecutive frames.
- Jitter: mean norm of the second difference of vertex positions over time.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from .errors import TransferError
from .parts import seam_joints, seam_vertices
from .settings import Settings

MM = 1000.0
# Adjacent parts are judged only farther than this many seam radii from their
# joint (skinning collapses the armpit by 1-2.5 cm); the solver's repulsion
# uses the same rule, so metrics and solver agree on what penetrates.
JOINT_RADIUS_FACTOR = Settings.joint_radius_factor
# A vertex counts as inside only deeper than this (metres): vertices where three
# parts meet lie on a third part's seam fan, where ray parity is ambiguous.
MIN_DEPTH = 1e-4
# A vertex this close to the ground (metres) is in ground contact.
GROUND_CONTACT_HEIGHT = 0.005
# Default contact threshold as a fraction of the target's height (the solver's).
DEFAULT_THRESHOLD_FRACTION = Settings.threshold_ratio


class MetricError(TransferError):
    """Inputs a metric cannot be computed on (shapes or indices wrong)."""


def _points(name: str, a, n: int | None = None) -> np.ndarray:
    from .inputs import numeric_array

    a = numeric_array(name, a, "coordinates")  # InputTypeError for None, text, objects
    if a.ndim != 2 or a.shape[1] != 3:
        raise MetricError(f"{name} must be an (n, 3) array, got shape {a.shape}")
    if n is not None and len(a) != n:
        raise MetricError(f"{name} has {len(a)} vertices, expected {n}")
    return a


def _frames(name: str, a) -> np.ndarray:
    from .inputs import numeric_array

    a = numeric_array(name, a, "frames")
    if a.ndim != 3 or a.shape[2] != 3:
        raise MetricError(f"{name} must be an (f, n, 3) array, got shape {a.shape}")
    return a


def pve(result: np.ndarray, ground_truth: np.ndarray) -> float:
    """Mean per-vertex error vs the ground truth, mm, after removing each mean translation."""
    result = _points("result", result)
    ground_truth = _points("ground truth", ground_truth, len(result))
    d = (result - result.mean(axis=0)) - (ground_truth - ground_truth.mean(axis=0))
    return float(np.linalg.norm(d, axis=1).mean() * MM)


def ground_depth(vertices: np.ndarray, ground: float = 0.0) -> float:
    """Largest depth of any vertex below the ground plane z = ``ground``, mm (0 if none)."""
    vertices = _points("vertices", vertices)
    return float(max(0.0, ground - float(vertices[:, 2].min())) * MM)


def contact_distances(vertices: np.ndarray, pairs) -> np.ndarray:
    """Distances (metres) between the vertices of each (i, j) pair."""
    vertices = _points("vertices", vertices)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if len(pairs) and (pairs.min() < 0 or pairs.max() >= len(vertices)):
        raise MetricError(
            f"contact pairs index vertices {pairs.min()}..{pairs.max()}, "
            f"but the mesh has {len(vertices)} vertices")
    return np.linalg.norm(vertices[pairs[:, 0]] - vertices[pairs[:, 1]], axis=1)


def contacts(vertices: np.ndarray, pairs, threshold: float, groups=None) -> dict:
    """Contact preservation for vertex pairs expected to touch.

    ``pairs``: (k, 2) vertex indices; ``threshold``: metres (a pair is kept if
    its distance is <= threshold); ``groups``: optional (k,) labels (e.g. one
    per contact group) for a per-group minimum gap.

    Returns ``kept_percent`` (None without pairs), ``min_gap_mm`` (smallest
    pair distance), ``worst_group_gap_mm`` (the largest of the per-group
    minimum gaps: the contact that is farthest from touching), ``pairs``.
    """
    d = contact_distances(vertices, pairs)
    out = {"pairs": int(len(d)), "kept_percent": None, "min_gap_mm": None,
           "worst_group_gap_mm": None}
    if not len(d):
        return out
    out["kept_percent"] = float(np.mean(d <= threshold) * 100.0)
    out["min_gap_mm"] = float(d.min() * MM)
    if groups is None:
        out["worst_group_gap_mm"] = out["min_gap_mm"]
    else:
        groups = np.asarray(groups)
        if groups.shape != (len(d),):
            raise MetricError(f"{len(groups)} group labels for {len(d)} contact pairs")
        out["worst_group_gap_mm"] = float(max(d[groups == g].min() for g in np.unique(groups)) * MM)
    return out


# A kept contact group counts as unmet when fewer than this share of its pairs (percent)
# are within the threshold: the benchmark's contact target.
UNMET_KEPT_PERCENT = 95.0


def unmet_contacts(vertices: np.ndarray, groups, threshold: float, ground: float = 0.0,
                   min_kept_percent: float = UNMET_KEPT_PERCENT) -> list:
    """Kept contact groups the result does not keep (the solver gives a contact up rather
    than push a part inside another or deform it a lot; this says which and how far).

    ``groups``: objects with ``parts`` (name_a, name_b), ``pairs`` (k, 2) (-1 = the ground),
    ``keep`` and ``is_ground`` (``core.contacts.ContactGroup``); ``threshold`` metres; a
    ground pair's distance is its vertex's height above ``ground``. Returns, for each kept
    group with fewer than ``min_kept_percent`` of its pairs within the threshold (a ground
    group: none of its vertices within it, the foot off the ground), a dict:
    ``parts`` "a-b", ``pairs``, ``kept_percent``, ``closest_mm`` / ``median_mm`` /
    ``farthest_mm`` (pair distances), ``threshold_mm``; the farthest first.
    """
    vertices = _points("vertices", vertices)
    out = []
    for g in groups or ():
        pr = np.asarray(g.pairs, dtype=np.int64).reshape(-1, 2)
        if not g.keep or not len(pr):
            continue
        if g.is_ground:
            d = np.maximum(vertices[pr[:, 0], 2] - ground, 0.0)
        else:
            d = contact_distances(vertices, pr)
        kept = float(np.mean(d <= threshold) * 100.0)
        # a foot is on the ground when it touches it: the target's sole is not the source's,
        # so some of the source's sole vertices (arch, toes) float over it anyway
        if (d.min() <= threshold) if g.is_ground else (kept >= min_kept_percent):
            continue
        out.append({"parts": "-".join(g.parts), "pairs": int(len(d)), "kept_percent": kept,
                    "closest_mm": float(d.min() * MM), "median_mm": float(np.median(d) * MM),
                    "farthest_mm": float(d.max() * MM), "threshold_mm": float(threshold * MM)})
    return sorted(out, key=lambda e: -e["farthest_mm"])


# (frames x vertices) values per block of the sequence metrics: their temporaries are a
# block's (16 MB of float64 each), not the clip's (1,000 frames of 13,380 vertices are 306 MB)
BLOCK_VALUES = 1 << 21


def _frame_blocks(count, n):
    """(first, stop) ranges of at most BLOCK_VALUES // n (at least 1) of ``count`` items."""
    step = max(1, BLOCK_VALUES // max(int(n), 1))
    return [(a, min(a + step, count)) for a in range(0, count, step)]


def jitter(frames: np.ndarray) -> float:
    """Mean norm of the second time difference of vertex positions, mm/frame² (0 for < 3 frames).
    Summed a block of frames at a time (the same value to rounding, ~1e-15 relative)."""
    frames = _frames("frames", frames)
    if len(frames) < 3:
        return 0.0
    f, n = frames.shape[:2]
    total = 0.0
    for a, b in _frame_blocks(f - 2, n):
        acc = frames[a + 2:b + 2] - 2.0 * frames[a + 1:b + 1] + frames[a:b]
        total += float(np.linalg.norm(acc, axis=2).sum())
    return float(total / ((f - 2) * n) * MM)


def foot_skating(frames: np.ndarray, ground: float = 0.0,
                 contact_height: float = GROUND_CONTACT_HEIGHT) -> float | None:
    """Horizontal speed of ground-contact vertices while in contact, mm/frame.

    A vertex is in contact at a frame when its height above ``ground`` is at
    most ``contact_height`` (metres); for each pair of consecutive frames in
    which it is in contact at both, its XY displacement counts. Returns the
    mean over those (vertex, frame pair) samples, or None if there are none.
    Measured a block of frames at a time (as ``jitter``).
    """
    frames = _frames("frames", frames)
    if len(frames) < 2:
        return None
    total, count = 0.0, 0
    for a, b in _frame_blocks(len(frames) - 1, frames.shape[1]):
        touching = frames[a:b + 1, :, 2] - ground <= contact_height
        both = touching[1:] & touching[:-1]
        if not both.any():
            continue
        step = np.linalg.norm(frames[a + 1:b + 1, :, :2] - frames[a:b, :, :2], axis=2)[both]
        total += float(step.sum())
        count += step.size
    if count == 0:
        return None
    return float(total / count * MM)


# --- Metrics that need the part structure -----------------------------------------------

def _seam_joints(layout, vertices: np.ndarray) -> dict:
    """For each pair of parts sharing a seam, either order: (joint (3,), seam radius),
    metres (``core.parts.seam_joints``)."""
    return seam_joints(vertices, seam_vertices(layout))


def penetration(layout, vertices: np.ndarray, ground: float = 0.0,
                joint_radius_factor: float = JOINT_RADIUS_FACTOR) -> dict:
    """Vertices inside another part's closed surface (see the module docstring).

    ``layout``: ``core.parts.PartLayout``; ``vertices`` (n, 3) metres.
    Returns ``percent`` (of all n vertices), ``count``, ``max_depth_mm``
    (largest distance of a penetrating vertex to the surface it is inside),
    ``count_nonadjacent`` and ``max_depth_nonadjacent_mm`` (the same for parts
    that share no seam), ``ground_depth_mm``, ``by_pair``: {"inner>outer": vertex
    count}, ``depth_by_pair_mm``: {"inner>outer": largest depth}, ``worst_pair``: the
    "inner>outer" key of the largest depth (None without penetration), and
    ``vertex_depth_m``: (n,) each vertex's depth inside another part, metres (0 outside).
    """
    from .inside import build_tree, inside_vote_tree
    from .parts import closed_surface

    vertices = _points("vertices", vertices, layout.n_vertices)
    label = layout.label
    seams = _seam_joints(layout, vertices)
    depth = np.zeros(len(vertices))
    depth_far = np.zeros(len(vertices))  # inside non-adjacent parts only
    by_pair: dict = {}
    depth_by_pair: dict = {}
    for p in range(layout.n_parts):
        sv, st = closed_surface(layout, vertices, p)
        lo, hi = sv.min(axis=0), sv.max(axis=0)
        cand = np.flatnonzero(np.all((vertices >= lo) & (vertices <= hi), axis=1) & (label != p))
        if not cand.size:
            continue
        tree = build_tree(sv, st)
        cand = cand[inside_vote_tree(tree, vertices[cand], float(np.linalg.norm(hi - lo)))]
        # Seam neighbours overlap around their joint after skinning: judge them
        # only away from it.
        keep = np.ones(len(cand), dtype=bool)
        for q in np.unique(label[cand]):
            if (p, int(q)) in seams:
                joint, radius = seams[(p, int(q))]
                sel = label[cand] == q
                near = np.linalg.norm(vertices[cand] - joint, axis=1) <= joint_radius_factor * radius
                keep &= ~(sel & near)
        cand = cand[keep]
        if not cand.size:
            continue
        d = np.array([tree.find_nearest(vertices[i].tolist())[3] for i in cand], dtype=np.float64)
        deep = d > MIN_DEPTH
        cand, d = cand[deep], d[deep]
        depth[cand] = np.maximum(depth[cand], d)
        far = ~layout.adjacent[p, label[cand]]
        depth_far[cand[far]] = np.maximum(depth_far[cand[far]], d[far])
        for q, c in zip(*np.unique(label[cand], return_counts=True)):
            by_pair[f"{layout.names[q]}>{layout.names[p]}"] = int(c)
            depth_by_pair[f"{layout.names[q]}>{layout.names[p]}"] = float(d[label[cand] == q].max() * MM)
    hit = depth > 0
    return {
        "percent": float(hit.mean() * 100.0),
        "count": int(hit.sum()),
        "max_depth_mm": float(depth.max() * MM),
        "count_nonadjacent": int((depth_far > 0).sum()),
        "max_depth_nonadjacent_mm": float(depth_far.max() * MM),
        "ground_depth_mm": ground_depth(vertices, ground),
        "by_pair": dict(sorted(by_pair.items(), key=lambda kv: -kv[1])),
        "depth_by_pair_mm": dict(sorted(depth_by_pair.items(), key=lambda kv: -kv[1])),
        "worst_pair": max(depth_by_pair, key=depth_by_pair.get) if depth_by_pair else None,
        "vertex_depth_m": depth,
    }


def mapped_contacts(points, vertices: np.ndarray, pairs, threshold: float) -> dict:
    """Contacts kept on a character driven through a template fit (the mapped measure).

    ``points``: ``binding.SurfacePoints`` of the template's n vertices on the character's rest
    surface; ``vertices`` (m, 3) the driven character; ``pairs`` (k, 2) template vertex ids
    (a pair with a negative id, the ground, is left out); ``threshold`` metres. Returns
    ``kept_percent`` (None without pairs) and ``pairs``, as ``contacts``."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    pairs = pairs[(pairs >= 0).all(axis=1)]
    n = len(points.triangles)
    if len(pairs) and pairs.max() >= n:
        raise MetricError(f"contact pair index {int(pairs.max())} out of range for {n} template vertices")
    V = _points("vertices", vertices)
    if n and points.triangles.max() >= len(V):
        raise MetricError(f"the surface points index {int(points.triangles.max()) + 1} character vertices, "
                          f"got {len(V)}")
    used = np.unique(pairs)
    at = np.zeros((n, 3))
    at[used] = np.einsum("kc,kcj->kj", points.weights[used], V[points.triangles[used]])
    out = contacts(at, pairs, threshold)
    return {"kept_percent": out["kept_percent"], "pairs": out["pairs"]}


def volume_error(layout, vertices: np.ndarray, target_rest: np.ndarray,
                 target_volumes: np.ndarray | None = None) -> dict:
    """Per-part volume error vs the target's rest, percent of the target's volume.

    Returns ``per_part`` {name: signed %}, ``max_abs_percent``, ``mean_abs_percent``,
    ``worst_part``.
    """
    from .volume import part_volumes

    vertices = _points("vertices", vertices, layout.n_vertices)
    if target_volumes is None:
        target_volumes = part_volumes(layout, _points("target rest", target_rest, layout.n_vertices))
    err = (part_volumes(layout, vertices) - target_volumes) / np.abs(target_volumes) * 100.0
    worst = int(np.argmax(np.abs(err)))
    return {
        "per_part": {layout.names[q]: float(err[q]) for q in range(layout.n_parts)},
        "max_abs_percent": float(np.abs(err).max()),
        "mean_abs_percent": float(np.abs(err).mean()),
        "worst_part": layout.names[worst],
    }


def surface_contacts(layout, vertices: np.ndarray, pairs, threshold: float, groups=None) -> dict:
    """Contact with the other part's surface (see the module docstring).

    ``pairs`` (k, 2): vertices i and j (on different parts) should touch;
    ``threshold`` metres. A pair is kept if i is within the threshold of j's
    closed part surface or j of i's (a hand on the belly anywhere keeps the
    hand's side of the pairs even where the belly vertices it touched moved).
    Returns ``kept_percent`` (None without pairs) and ``worst_group_gap_mm``:
    the largest per-group minimum of those distances.
    """
    from .inside import build_tree
    from .parts import closed_surface

    vertices = _points("vertices", vertices, layout.n_vertices)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    contact_distances(vertices, pairs)  # index checks
    if not len(pairs):
        return {"kept_percent": None, "worst_group_gap_mm": None}
    probe = np.concatenate([pairs[:, 0], pairs[:, 1]])
    other = layout.label[np.concatenate([pairs[:, 1], pairs[:, 0]])]
    d = np.empty(len(probe))
    for q in np.unique(other):
        sel = np.flatnonzero(other == q)
        tree = build_tree(*closed_surface(layout, vertices, int(q)))
        d[sel] = [tree.find_nearest(vertices[i].tolist())[3] for i in probe[sel]]
    d = np.minimum(d[: len(pairs)], d[len(pairs):])
    groups = np.zeros(len(d), dtype=np.int64) if groups is None else np.asarray(groups)
    worst = max(d[groups == g].min() for g in np.unique(groups))
    return {"kept_percent": float(np.mean(d <= threshold) * 100.0), "worst_group_gap_mm": float(worst * MM)}


class ShapeReference:
    """Local-frame Laplacian offsets of a reference shape (the target's rest).

    Offsets are the uniform Laplacian L v expressed in each vertex's local frame
    (normal, fixed neighbour projected on the tangent plane, their cross
    product; ``core.mesh.local_frames``), so they do not change under a rigid
    motion of the surface around the vertex.
    """

    def __init__(self, reference: np.ndarray, polygons):
        from .mesh import frame_anchors, triangulate, uniform_laplacian

        reference = _points("reference", reference)
        n = len(reference)
        self.triangles = triangulate(polygons)
        self.laplacian = uniform_laplacian(n, polygons)
        self.anchors = frame_anchors(n, polygons)
        self.offsets = self.local_offsets(reference)

    def local_offsets(self, vertices: np.ndarray) -> np.ndarray:
        """(n, 3) Laplacian offsets of ``vertices`` in their local frames, metres."""
        from .mesh import local_frames

        frames = local_frames(vertices, self.triangles, self.anchors)
        return np.einsum("nij,nj->ni", frames, self.laplacian @ vertices)

    def error(self, vertices: np.ndarray) -> float:
        """Mean norm of the difference of local offsets vs the reference, mm."""
        vertices = _points("vertices", vertices, len(self.offsets))
        return float(np.linalg.norm(self.local_offsets(vertices) - self.offsets, axis=1).mean() * MM)


def shape_error(vertices: np.ndarray, target_rest: np.ndarray, polygons) -> float:
    """Mean difference of local-frame Laplacian offsets vs the target's rest, mm."""
    return ShapeReference(target_rest, polygons).error(vertices)


class Evaluator:
    """All metrics of results on one target, with the target-only work done once.

    ``target_rest`` (n, 3) metres; ``polygons``, ``parts`` (name -> vertex
    indices), ``root``: the shared topology; ``ground``: ground height, metres.
    """

    def __init__(self, target_rest, polygons, parts: Mapping[str, Sequence[int]], root: str,
                 ground: float = 0.0, layout=None):
        from .parts import part_layout
        from .volume import part_volumes

        self.target_rest = _points("target rest", target_rest)
        self.layout = layout if layout is not None else part_layout(polygons, parts, root)
        if self.layout.n_vertices != len(self.target_rest):
            raise MetricError(f"target rest has {len(self.target_rest)} vertices, "
                              f"the topology {self.layout.n_vertices}")
        self.ground = float(ground)
        self.target_volumes = part_volumes(self.layout, self.target_rest)
        self.shape = ShapeReference(self.target_rest, polygons)
        self.height = float(np.ptp(self.target_rest[:, 2]))

    def __call__(self, result_vertices, ground_truth=None, contact_pairs=None,
                 threshold: float | None = None, contact_groups=None, per_vertex: bool = False) -> dict:
        """Metrics of one result (n, 3); see ``evaluate`` for the keys. With ``per_vertex``
        also ``per_vertex``: {"inside_depth_mm": (n,) depth inside another part (0 outside),
        "contact": (n,) int8, 1 where a contact pair of the vertex is within the threshold,
        -1 where the vertex has pairs and none is, 0 where it has none}."""
        v = _points("result", result_vertices, len(self.target_rest))
        if threshold is None:
            threshold = DEFAULT_THRESHOLD_FRACTION * self.height
        pen = penetration(self.layout, v, ground=self.ground)
        vol = volume_error(self.layout, v, self.target_rest, self.target_volumes)
        out = {
            "pve_mm": pve(v, ground_truth) if ground_truth is not None else None,
            "penetration_percent": pen["percent"],
            "penetration_count": pen["count"],
            "max_depth_mm": pen["max_depth_mm"],
            "max_depth_nonadjacent_mm": pen["max_depth_nonadjacent_mm"],
            "penetration_count_nonadjacent": pen["count_nonadjacent"],
            "ground_depth_mm": pen["ground_depth_mm"],
            "lowest_point_mm": float((v[:, 2].min() - self.ground) * MM),
            "penetration_by_pair": pen["by_pair"],
            "penetration_worst_pair": pen["worst_pair"],
            "penetration_worst_pair_depth_mm": (pen["depth_by_pair_mm"][pen["worst_pair"]]
                                                if pen["worst_pair"] else 0.0),
            "volume_error_max_percent": vol["max_abs_percent"],
            "volume_error_mean_percent": vol["mean_abs_percent"],
            "volume_worst_part": vol["worst_part"],
            "volume_error_per_part": vol["per_part"],
            "shape_error_mm": self.shape.error(v),
            "contact_threshold_mm": float(threshold * MM),
        }
        c = contacts(v, np.zeros((0, 2), dtype=np.int64) if contact_pairs is None else contact_pairs,
                     threshold, contact_groups)
        sc = surface_contacts(self.layout, v, np.zeros((0, 2), dtype=np.int64)
                              if contact_pairs is None else contact_pairs, threshold, contact_groups)
        out.update({"contact_pairs": c["pairs"], "contacts_kept_percent": c["kept_percent"],
                    "contact_min_gap_mm": c["min_gap_mm"],
                    "contact_worst_group_gap_mm": c["worst_group_gap_mm"],
                    "contacts_surface_kept_percent": sc["kept_percent"],
                    "contact_surface_worst_group_gap_mm": sc["worst_group_gap_mm"]})
        if per_vertex:
            state = np.zeros(len(v), dtype=np.int8)
            if contact_pairs is not None and len(contact_pairs):
                pairs = np.asarray(contact_pairs, dtype=np.int64).reshape(-1, 2)
                kept = contact_distances(v, pairs) <= threshold
                state[pairs[~kept].ravel()] = -1
                state[pairs[kept].ravel()] = 1   # a vertex with one kept pair touches
            out["per_vertex"] = {"inside_depth_mm": (pen["vertex_depth_m"] * MM).astype(np.float32),
                                 "contact": state}
        return out


def worst_per_vertex(per_vertex_rows):
    """What a result shows over several frames, from ``Evaluator(..., per_vertex=True)``
    rows' "per_vertex": (inside_mm (n,) float32: the deepest inside another part at any
    frame, contact (n,) int8: -1 where a pair is lost at any frame, else 1 where one is
    kept at any frame, else 0)."""
    inside = np.max([r["inside_depth_mm"] for r in per_vertex_rows], axis=0).astype(np.float32)
    states = np.stack([r["contact"] for r in per_vertex_rows])
    contact = np.where((states < 0).any(axis=0), -1, np.where((states > 0).any(axis=0), 1, 0)).astype(np.int8)
    return inside, contact


def worst_pair(rows, frames=None):
    """The deepest part pair over metric rows (``Evaluator`` results; ``frames``: their
    frame numbers): {"inner", "outer", "depth_mm", "vertices", "frame"}, or None when no
    part is inside another."""
    best = None
    for k, row in enumerate(rows):
        pair = row.get("penetration_worst_pair")
        if pair and (best is None or row["penetration_worst_pair_depth_mm"] > best["depth_mm"]):
            inner, outer = pair.split(">", 1)
            best = {"inner": inner, "outer": outer, "depth_mm": float(row["penetration_worst_pair_depth_mm"]),
                    "vertices": int(row.get("penetration_by_pair", {}).get(pair, 0)),
                    "frame": None if frames is None else int(frames[k])}
    return best


def evaluate(result_vertices, target_rest, polygons, parts, root, ground_truth=None,
             contact_pairs=None, threshold: float | None = None, ground: float = 0.0,
             contact_groups=None) -> dict:
    """One summary dict of every metric for a result on the target (benchmark, report box).

    ``result_vertices``, ``target_rest``, ``ground_truth``: (n, 3) metres;
    ``contact_pairs``: (k, 2) vertex pairs expected to touch; ``threshold``:
    contact threshold in metres (default ``DEFAULT_THRESHOLD_FRACTION`` of the
    target's height); ``ground``: ground height, metres.

    Keys: ``pve_mm`` (None without ground truth), ``penetration_percent``,
    ``penetration_count``, ``max_depth_mm``, ``max_depth_nonadjacent_mm``,
    ``penetration_count_nonadjacent``, ``ground_depth_mm``, ``lowest_point_mm``
    (signed height of the lowest vertex above the ground),
    ``penetration_by_pair``, ``penetration_worst_pair`` ("inner>outer" of the deepest
    penetration, None without), ``penetration_worst_pair_depth_mm``, ``volume_error_max_percent``,
    ``volume_error_mean_percent``, ``volume_worst_part``,
    ``volume_error_per_part``, ``shape_error_mm``, ``contact_threshold_mm``,
    ``contact_pairs``, ``contacts_kept_percent`` (None without pairs),
    ``contact_min_gap_mm``, ``contact_worst_group_gap_mm``,
    ``contacts_surface_kept_percent``, ``contact_surface_worst_group_gap_mm``.
    """
    return Evaluator(target_rest, polygons, parts, root, ground)(
        result_vertices, ground_truth, contact_pairs, threshold, contact_groups)


def sequence_metrics(frames: np.ndarray, ground: float = 0.0) -> dict:
    """``foot_skating_mm_per_frame`` (None without ground contact) and ``jitter_mm_per_frame2``."""
    return {"foot_skating_mm_per_frame": foot_skating(frames, ground),
            "jitter_mm_per_frame2": jitter(frames)}
