# SPDX-License-Identifier: GPL-3.0-or-later
"""The frame chunks of a farm job and the manifest of the job's own chunk files.

A farm manager splits a chunked frame range into fixed-size chunks (OpenJD's CHUNK[INT]
with ``rangeConstraint: CONTIGUOUS`` and no ``targetRuntimeSeconds``: every chunk holds
``defaultTaskCount`` frames, the last one the rest). To keep the chunks balanced, the job
asks for the smallest size that needs no more chunks than the requested maximum size does:
80 frames at most 30 a chunk -> 3 chunks of 27, 27, 26 frames (not 30, 30, 20).

Each chunk writes ``<stem>_<first>-<last>.npz`` into the job's ``chunks`` folder — the name
``{{Task.Param.Frames}}`` expands to — and the merge reads exactly those files, listed in
a manifest written with the job (never a glob, which would pick up stale chunks of an
earlier run).
"""

from __future__ import annotations

import math


def balanced_size(frame_count: int, max_size: int) -> int:
    """Frames per chunk: as few chunks as ``max_size`` allows, as equal as fixed sizes allow."""
    if frame_count < 1 or max_size < 1:
        raise ValueError(f"need at least one frame and a chunk size >= 1 (got {frame_count}, {max_size})")
    count = math.ceil(frame_count / max_size)
    return math.ceil(frame_count / count)


def chunks(first: int, last: int, size: int) -> list[tuple[int, int]]:
    """Inclusive (first, last) frame pairs of fixed-size chunks, as the farm manager cuts them."""
    return [(lo, min(lo + size - 1, last)) for lo in range(first, last + 1, size)]


def range_text(lo: int, hi: int) -> str:
    """A chunk as OpenJD hands it over (CONTIGUOUS chunks are always 'first-last')."""
    return f"{lo}-{hi}"


def chunk_stem(stem: str, frames: str) -> str:
    """The file stem of one chunk: ``frames`` is 'first-last' (or the farm's placeholder)."""
    return f"{stem}_{frames}"


def manifest_lines(folder: str, stem: str, pieces) -> list[str]:
    """The chunk files of a job, one path a line (``folder`` may be a format string)."""
    return [f"{folder}/{chunk_stem(stem, range_text(lo, hi))}.npz" for lo, hi in pieces]
