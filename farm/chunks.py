# SPDX-License-Identifier: GPL-3.0-or-later
"""What a chunk file (``batch.py --chunk``) records, and the checks of ``--merge``.

With chunks coming back from many machines the merge must refuse what does not belong
together. Every chunk carries a *fingerprint*: the objects (source, posed source, target
names, vertex count, a hash of the polygons and of the target's rest coordinates), the
parts, the solver settings and options, the scene's frame range, the frames written and
solved, the overlap and the extension version. ``check`` compares them all, and the
written ranges (no gap, no frame written twice), before anything is written, and raises
``ChunkMismatch`` with one line that names the chunk files and the field that differs.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass

import numpy as np

FORMAT = 2  # 1: no fingerprint (refused: re-run the chunk)

# Fields every chunk of one merge must share (compared as JSON values).
SHARED = ("source", "posed_source", "target", "vertices", "topology", "target_rest", "parts",
          "root", "settings", "animation_options", "mode", "contact_rules", "scene_frames",
          "overlap", "extension")


class ChunkMismatch(Exception):
    """Chunks that must not be merged (argument error, exit 2)."""


def topology_hash(polygons) -> str:
    """sha256 (16 hex digits) of the polygons' corner counts and vertex indices, in order."""
    if isinstance(polygons, np.ndarray):
        sizes = np.full(len(polygons), polygons.shape[1] if polygons.ndim == 2 else 0, np.int64)
        corners = np.asarray(polygons, np.int64).ravel()
    else:
        sizes = np.array([len(p) for p in polygons], np.int64)
        corners = np.concatenate([np.asarray(p, np.int64) for p in polygons]) if len(polygons) \
            else np.zeros(0, np.int64)
    h = hashlib.sha256(sizes.tobytes())
    h.update(corners.tobytes())
    return h.hexdigest()[:16]


def coordinates_hash(vertices) -> str:
    """sha256 (16 hex digits) of (n, 3) coordinates in metres, rounded to 1 µm."""
    q = np.round(np.asarray(vertices, np.float64) * 1e6).astype(np.int64)
    return hashlib.sha256(q.tobytes()).hexdigest()[:16]


def parts_digest(parts) -> dict:
    """{part name: 'count:hash'} of each part's sorted vertex indices."""
    out = {}
    for name in sorted(parts):
        idx = np.sort(np.asarray(parts[name], np.int64))
        out[name] = f"{len(idx)}:{hashlib.sha256(idx.tobytes()).hexdigest()[:12]}"
    return out


def solved_range(written, overlap, scene_frames):
    """The frames a chunk writing ``written`` (lo, hi) solves: W more on each side, clamped
    to the scene's range (never beyond what the chunk writes). Same rule as batch.py."""
    lo, hi = int(written[0]), int(written[1])
    start, end = int(scene_frames[0]), int(scene_frames[1])
    return [max(lo - overlap, min(start, lo)), min(hi + overlap, max(end, hi))]


@dataclass
class Chunk:
    """One chunk file as read for a merge."""
    path: str
    fingerprint: dict | None
    frames: np.ndarray          # written frames
    solved: np.ndarray          # solved frames
    vertex_count: int           # columns of the stored vertices
    stored_frames: int          # rows of the stored (written) vertices
    format: int


def _show(value) -> str:
    text = json.dumps(value, sort_keys=True, default=str)
    return text if len(text) <= 48 else text[:45] + "..."


def _names(chunks) -> str:
    return ", ".join(os.path.basename(c.path) if c.path else "?" for c in chunks)


def _differs(field, chunks, values) -> str:
    groups = {}
    for c, v in zip(chunks, values):
        groups.setdefault(json.dumps(v, sort_keys=True, default=str), (v, []))[1].append(c)
    if len(groups) == 1:
        return ""
    parts = [f"{_show(v)} in {_names(cs)}" for v, cs in sorted(groups.values(), key=lambda g: -len(g[1]))]
    return f"chunks differ in '{field}': " + "; ".join(parts)


def check(chunks, target=None, frames=None):
    """Refuse chunks that do not belong together; return them sorted by first written frame.

    ``target``: what the merge's own target is, {"target": name, "vertices": n,
    "topology": hash, "target_rest": hash} (any subset); ``frames``: the range (lo, hi)
    the merge must cover exactly, if given. Raises ChunkMismatch (one line).
    """
    if not chunks:
        raise ChunkMismatch("no chunks to merge")
    for c in chunks:
        if c.format != FORMAT or not isinstance(c.fingerprint, dict):
            raise ChunkMismatch(f"chunk '{c.path}' has format {c.format}, not {FORMAT} (no fingerprint): "
                                "re-run it with this batch")
        missing = [k for k in SHARED + ("frames",) if k not in c.fingerprint]
        if missing:
            raise ChunkMismatch(f"chunk '{c.path}': fingerprint lacks {', '.join(missing)}")
    # Each chunk agrees with itself: stored arrays, recorded frames, the overlap rule.
    for c in chunks:
        fp = c.fingerprint
        w, s = fp["frames"].get("written"), fp["frames"].get("solved")
        if len(c.frames) == 0 or [int(c.frames[0]), int(c.frames[-1])] != list(w) \
                or not np.array_equal(c.frames, np.arange(w[0], w[1] + 1)):
            raise ChunkMismatch(f"chunk '{c.path}': its frames do not match its fingerprint's {w}")
        if c.stored_frames != len(c.frames) or c.vertex_count != fp["vertices"]:
            raise ChunkMismatch(f"chunk '{c.path}': holds {c.stored_frames} frame(s) of {c.vertex_count} "
                                f"vertices, its fingerprint says {len(c.frames)} of {fp['vertices']}")
        expect = solved_range(w, int(fp["overlap"]), fp["scene_frames"])
        if list(s) != expect or [int(c.solved[0]), int(c.solved[-1])] != expect:
            raise ChunkMismatch(f"chunk '{c.path}': solved {list(s)} but frames {list(w)} with overlap "
                                f"{fp['overlap']} solve {expect}")
    # All chunks agree with each other.
    for field in SHARED:
        msg = _differs(field, chunks, [c.fingerprint[field] for c in chunks])
        if msg:
            raise ChunkMismatch(msg)
    # The merge's own target is the chunks' target.
    fp0 = chunks[0].fingerprint
    for field, value in (target or {}).items():
        if fp0.get(field) != value:
            what = {"target": "object", "vertices": "vertex count", "topology": "polygons",
                    "target_rest": "rest shape"}.get(field, field)
            raise ChunkMismatch(f"the merge's target '{(target or {}).get('target', '?')}' is not the chunks' "
                                f"target '{fp0['target']}' ({_names(chunks)}): '{field}' differs ({what}: "
                                f"{_show(value)} here, {_show(fp0.get(field))} in the chunks)")
    # Written ranges tile one range: no frame twice, no gap.
    order = sorted(chunks, key=lambda c: int(c.frames[0]))
    for a, b in zip(order, order[1:]):
        a_hi, b_lo = int(a.frames[-1]), int(b.frames[0])
        if b_lo <= a_hi:
            raise ChunkMismatch(f"chunks {_names([a])} ({int(a.frames[0])}..{a_hi}) and {_names([b])} "
                                f"({b_lo}..{int(b.frames[-1])}) both write frames {b_lo}..{min(a_hi, int(b.frames[-1]))}")
        if b_lo > a_hi + 1:
            raise ChunkMismatch(f"chunks leave frames {a_hi + 1}..{b_lo - 1} out, between {_names([a])} "
                                f"({int(a.frames[0])}..{a_hi}) and {_names([b])} ({b_lo}..{int(b.frames[-1])})")
    if frames is not None:
        lo, hi = int(order[0].frames[0]), int(order[-1].frames[-1])
        if (lo, hi) != (int(frames[0]), int(frames[1])):
            raise ChunkMismatch(f"chunks cover frames {lo}..{hi}, the merge asks for {frames[0]}..{frames[1]} "
                                f"({_names(order)})")
    return order


def read_manifest(path) -> list[str]:
    """Chunk paths listed in a manifest: one a line, relative ones to the manifest's folder;
    blank lines and lines starting with # are skipped."""
    base = os.path.dirname(os.path.abspath(path))
    out = []
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            line = line.strip()
            if line and not line.startswith("#"):
                out.append(line if os.path.isabs(line) else os.path.join(base, line))
    return out
