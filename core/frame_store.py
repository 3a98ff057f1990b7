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
  benchmarks: a clip skinned frame by frame; the character a fitted bake drives, frame by
  frame as the shape keys are written, ``keep`` holding the few frames the report reads).

Output: ``save_npz`` writes an ``.npz`` as ``np.savez_compressed`` does, with frames given
as ``AsType(frames, np.float32)`` converted and written a block at a time (the batch's
``--chunk``: no float32 copy of the clip beside the result). docs/mocap.md, "Memory model".
"""

import tempfile
import threading
import zipfile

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
    thread-safe; appending is meant for one writer (the reader of the scene).
    ``dtype``: how the values are stored (float64, or float32 for frames that are only
    written to float32 shape keys); frames are read back as float64 either way."""

    def __init__(self, n_vertices, directory=None, dtype=np.float64):
        self.n_vertices = int(n_vertices)
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.dtype(np.float64), np.dtype(np.float32)):
            raise errors.InputTypeError(f"a frame file stores float64 or float32, not {self.dtype}")
        self._size = self.n_vertices * 3 * self.dtype.itemsize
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
            self._file.write(V.astype(self.dtype, copy=False).tobytes())
            self._count += 1

    def _read(self, i):
        with self._lock:
            if self._file.closed:
                raise errors.InputTypeError(f"frame file closed: frame {i} is gone")
            self._file.seek(i * self._size)
            data = self._file.read(self._size)
        if len(data) != self._size:
            raise errors.InputTypeError(f"frame file: frame {i} is truncated ({len(data)} of {self._size} bytes)")
        return np.frombuffer(data, dtype=self.dtype).reshape(self.n_vertices, 3).astype(np.float64)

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
    """``count`` frames computed on demand: ``function(i)`` -> (n_vertices, 3) metres.

    Nothing is held: a frame read twice is computed twice, except the frames whose
    indices are in ``keep`` (held once computed, a new copy given on each read: at most
    ``len(keep)`` frames). ``computed``: how many times ``function`` ran."""

    def __init__(self, count, n_vertices, function, keep=()):
        self._count = int(count)
        self.n_vertices = int(n_vertices)
        self._function = function
        self._keep = {int(i) for i in keep}
        self._kept = {}
        self.computed = 0

    def __len__(self):
        return self._count

    @property
    def held(self):
        """How many frames are held (only kept ones)."""
        return len(self._kept)

    def _read(self, i):
        if i in self._kept:
            return self._kept[i].copy()
        V = np.asarray(self._function(i), dtype=np.float64).reshape(self.n_vertices, 3)
        self.computed += 1
        if i in self._keep:
            self._kept[i] = V.copy()
        return V


class AsType:
    """(f, n, 3) frames (an array or a FrameSequence) to be written as ``dtype`` a block of
    frames at a time (``save_npz``): ``shape``, ``dtype`` and ``blocks(frames)``."""

    def __init__(self, frames, dtype):
        self.frames = frames
        self.dtype = np.dtype(dtype)
        n = frames.n_vertices if isinstance(frames, FrameSequence) else np.shape(frames)[1]
        self.shape = (len(frames), int(n), 3)

    def blocks(self, count):
        """Consecutive pieces of at most ``count`` frames, converted."""
        for a in range(0, self.shape[0], count):
            b = min(a + count, self.shape[0])
            if isinstance(self.frames, FrameSequence):
                block = np.empty((b - a,) + self.shape[1:], dtype=self.dtype)
                for i in range(a, b):
                    block[i - a] = self.frames[i]
                yield block
            else:
                yield np.asarray(self.frames[a:b]).astype(self.dtype)


def save_npz(file, arrays, block_bytes=16 << 20):
    """Write ``arrays`` (name -> array or ``AsType``) to ``file`` (a path or a binary file
    object) as ``np.savez_compressed(file, **arrays)`` does (``np.load`` reads the same
    arrays back), an ``AsType`` block by block: at most ``block_bytes`` of converted
    values at once (at least one frame) instead of a converted copy of all frames."""
    from numpy.lib import format as npy

    with zipfile.ZipFile(file, mode="w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
        for name, value in arrays.items():
            with zf.open(name + ".npy", "w", force_zip64=True) as fh:
                if not isinstance(value, AsType):
                    npy.write_array(fh, np.asanyarray(value), allow_pickle=False)
                    continue
                npy.write_array_header_1_0(fh, {"descr": npy.dtype_to_descr(value.dtype),
                                                "fortran_order": False, "shape": value.shape})
                per_frame = max(1, value.shape[1] * 3 * value.dtype.itemsize)
                for block in value.blocks(max(1, int(block_bytes) // per_frame)):
                    fh.write(np.ascontiguousarray(block).tobytes())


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

