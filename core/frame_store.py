# SPDX-License-Identifier: GPL-3.0-or-later
"""Frames streamed one at a time: the input of a long bake without holding the whole clip.

``core.animation.transfer_animation`` and ``detect_animation_contacts`` take the posed
source either as an (f, n, 3) array or as a ``FrameSequence``: ``len()`` frames, each
read as an (n, 3) float64 array (metres) by ``seq[i]`` when it is needed. Two kinds:

- ``FrameFile``: frames appended one at a time to an anonymous temporary file (deleted
  when closed or collected) and read back one at a time. The add-on and the batch read
  the posed source frame by frame from Blender's depsgraph (main thread only) into one,
  and the solve (a worker thread in the add-on) reads it back: the clip is held on disk,
  not in memory (1,000 frames of 13,380 vertices are 306 MB as float64). The values are
  stored as float64: the solve sees exactly what it would see from an array.
- ``LazyFrames``: frames computed on demand by a function of the frame index (tests,
  benchmarks: a clip skinned frame by frame).
"""

import tempfile
import threading

import numpy as np

from . import errors


class FrameSequence:
    """Base class: ``len(seq)`` frames of ``seq.n_vertices`` vertices; ``seq[i]`` (negative
    indices allowed) is frame i, a new (n, 3) float64 array; ``seq.array()`` stacks all."""

    n_vertices = 0

    def __len__(self):
        raise NotImplementedError

    def _read(self, i):
        raise NotImplementedError

    def __getitem__(self, i):
        if not isinstance(i, (int, np.integer)):
            raise errors.InputTypeError(f"frame index must be an integer, got {type(i).__name__}")
        f = len(self)
        j = int(i) + f if int(i) < 0 else int(i)
        if not 0 <= j < f:
            raise IndexError(f"frame {int(i)} of {f}")
        return self._read(j)

    def __iter__(self):
        for i in range(len(self)):
            yield self._read(i)

    def array(self, count=None):
        """The first ``count`` frames (default all) as one (count, n, 3) array (memory!)."""
        count = len(self) if count is None else int(count)
        out = np.empty((count, self.n_vertices, 3))
        for i in range(count):
            out[i] = self._read(i)
        return out


class FrameFile(FrameSequence):
    """Frames of ``n_vertices`` vertices appended to a temporary file (``directory``:
    where; default the system's temporary folder) and read back on demand. Reads are
    thread-safe; appending is meant for one writer (the reader of the scene)."""

    def __init__(self, n_vertices, directory=None):
        self.n_vertices = int(n_vertices)
        self._size = self.n_vertices * 3 * 8
        self._file = tempfile.TemporaryFile(prefix="cst-frames-", dir=directory)
        self._count = 0
        self._lock = threading.Lock()

    def __len__(self):
        return self._count

    @property
    def nbytes(self):
        """Bytes on disk."""
        return self._count * self._size

    def append(self, vertices):
        """Store one frame ((n, 3) metres) at the end."""
        V = np.ascontiguousarray(vertices, dtype=np.float64)
        if V.shape != (self.n_vertices, 3):
            raise errors.VertexCountMismatch(
                f"frame {self._count} has shape {V.shape}, the frame file holds ({self.n_vertices}, 3)")
        with self._lock:
            self._file.seek(self._count * self._size)
            self._file.write(V.tobytes())
            self._count += 1

    def _read(self, i):
        with self._lock:
            if self._file.closed:
                raise errors.InputTypeError(f"frame file closed: frame {i} is gone")
            self._file.seek(i * self._size)
            data = self._file.read(self._size)
        if len(data) != self._size:
            raise errors.InputTypeError(f"frame file: frame {i} is truncated ({len(data)} of {self._size} bytes)")
        return np.frombuffer(data, dtype=np.float64).reshape(self.n_vertices, 3).copy()

    def close(self):
        """Delete the file: the frames are gone (reading raises), ``len`` stays."""
        if not self._file.closed:
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:   # noqa: BLE001 - interpreter shutdown
            pass


class LazyFrames(FrameSequence):
    """``count`` frames computed on demand: ``function(i)`` -> (n_vertices, 3) metres."""

    def __init__(self, count, n_vertices, function):
        self._count = int(count)
        self.n_vertices = int(n_vertices)
        self._function = function

    def __len__(self):
        return self._count

    def _read(self, i):
        return np.asarray(self._function(i), dtype=np.float64).reshape(self.n_vertices, 3)


def checked(role, frames, n=None):
    """An (f, n, 3) array (``inputs.frames``) or a FrameSequence whose frames are checked
    as they are read (shape, finite, within MAX_COORDINATE): the same errors either way."""
    from . import inputs

    if not isinstance(frames, FrameSequence):
        return inputs.frames(role, frames, n)
    if len(frames) == 0:
        raise errors.InputTypeError(f"{role}: expected at least one frame, got 0")
    if n is not None and frames.n_vertices != n:
        raise errors.VertexCountMismatch(
            f"{role} have {frames.n_vertices} vertices per frame, the rest shapes {n}")
    return _Checked(role, frames)


class _Checked(FrameSequence):
    def __init__(self, role, inner):
        self.role, self.inner, self.n_vertices = role, inner, inner.n_vertices

    def __len__(self):
        return len(self.inner)

    def _read(self, i):
        from . import inputs

        V = self.inner[i]
        if V.shape != (self.n_vertices, 3):
            raise errors.VertexCountMismatch(f"{self.role}, frame {i}: shape {V.shape}, expected "
                                             f"({self.n_vertices}, 3)")
        if not (np.abs(V) <= inputs.MAX_COORDINATE).all():
            inputs.check_coordinates(f"{self.role}, frame {i}", V)
        return V

