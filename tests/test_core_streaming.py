# SPDX-License-Identifier: GPL-3.0-or-later
"""Long clips streamed: frames read one at a time (core.frame_store), the post-pass in place."""

import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import animation, body_data, frame_store
from bl_ext.user_default.contact_shape_transfer.core.temporal_filter import smooth_corrections


def test_a_frame_file_gives_back_what_was_appended_and_is_gone_when_closed(tmp_path):
    rng = np.random.default_rng(3)
    frames = rng.normal(size=(5, 7, 3))
    store = frame_store.FrameFile(7, directory=tmp_path)
    for f in frames:
        store.append(f)
    assert len(store) == 5 and store.nbytes == 5 * 7 * 3 * 8
    assert all(np.array_equal(store[i], frames[i]) for i in range(5))   # float64, bit for bit
    assert np.array_equal(store[-1], frames[-1]) and np.array_equal(store.array(), frames)
    store[2][0, 0] = 99.0                       # a read is a copy
    assert store[2][0, 0] == frames[2, 0, 0]
    with pytest.raises(core.errors.VertexCountMismatch, match=r"frame 5 has shape \(6, 3\)"):
        store.append(np.zeros((6, 3)))
    with pytest.raises(IndexError):
        store[5]
    store.close()
    assert len(store) == 5 and not list(tmp_path.iterdir())   # the file is deleted
    with pytest.raises(core.errors.InputTypeError, match="closed"):
        store[0]


def test_streamed_frames_and_the_in_place_filter_give_the_same_bake():
    topo = body_data.load_topology()
    src, tgt = body_data.load_body("average_male"), body_data.load_body("fat_male")
    F = body_data.skin(topo, src, body_data.load_pose("average_male", "walk"))[:4]
    s = core.Settings(max_iterations=2)
    reads = []
    lazy = frame_store.LazyFrames(len(F), len(src.rest), lambda i: reads.append(i) or F[i])
    full = animation.transfer_animation(src.rest, F, tgt.rest, topo.polygons, topo.parts, topo.root, s)
    streamed = animation.transfer_animation(src.rest, lazy, tgt.rest, topo.polygons, topo.parts, topo.root, s,
                                            keep_unfiltered=False)
    assert full.unfiltered is not None and streamed.unfiltered is None
    assert sum(len(p) for p in full.pinned) > 0            # planted feet held by the filter
    assert np.array_equal(streamed.frames, full.frames)    # the same numbers
    assert max(reads.count(i) for i in range(len(F))) <= 5  # frame by frame: a few passes, not a stack
    # a bad frame is named when it is read
    bad = F.copy()
    bad[2, 5] = np.nan
    with pytest.raises(core.errors.NonFiniteError, match="frame 2"):
        animation.transfer_animation(src.rest, frame_store.LazyFrames(len(F), len(src.rest), lambda i: bad[i]),
                                     tgt.rest, topo.polygons, topo.parts, topo.root, s)
    with pytest.raises(core.errors.VertexCountMismatch):
        animation.transfer_animation(src.rest, frame_store.LazyFrames(3, len(src.rest) - 1, lambda i: F[i][1:]),
                                     tgt.rest, topo.polygons, topo.parts, topo.root, s)


def test_the_in_place_smoothing_equals_the_copying_one_with_held_vertices():
    rng = np.random.default_rng(5)
    R = np.cumsum(rng.normal(scale=1e-3, size=(40, 30, 3)), axis=0)
    P = R + rng.normal(scale=1e-3, size=R.shape)
    hold = np.zeros((40, 30), dtype=bool)
    hold[5:20, :4] = True

    def falloff(mask):   # held: 1, a few neighbours 0.25, the rest 0
        near = np.zeros(len(mask))
        near[4:8] = 0.25 if mask.any() else 0.0
        return np.maximum(mask.astype(float), near)

    for base in (None, P):
        expect = smooth_corrections(base, R, 0.6, hold, falloff)
        R2 = R.copy()
        got = smooth_corrections(base, R2, 0.6, hold, falloff, in_place=True)
        assert got is R2 and np.array_equal(got, expect)


def test_the_depth_guard_reads_the_solved_frames_when_the_filter_works_in_place(monkeypatch):
    """A streamed run filters in place, so the guard after the filter must get the solved
    frames from elsewhere (a frame file on disk); both runs must guard alike, and the
    volume pass over the guarded frames must take the hold masks of those frames."""
    topo = body_data.load_topology()
    src, tgt = body_data.load_body("average_male"), body_data.load_body("fat_female")
    F = body_data.skin(topo, src, body_data.load_pose("average_male", "walk"))[:4]
    s = core.Settings(max_iterations=2)
    real = animation._guard_depth
    seen = []

    def every_frame_guarded(collision, frames, solved, weights_of, depth, ground=None, **kw):
        seen.append(np.stack([solved[t] for t in range(len(frames))]))
        real(collision, frames, solved, weights_of, depth, ground, **kw)
        return np.arange(len(frames), dtype=np.int64)   # the volume pass runs on all of them

    monkeypatch.setattr(animation, "_guard_depth", every_frame_guarded)
    full = animation.transfer_animation(src.rest, F, tgt.rest, topo.polygons, topo.parts, topo.root, s)
    streamed = animation.transfer_animation(src.rest, F, tgt.rest, topo.polygons, topo.parts, topo.root, s,
                                            keep_unfiltered=False)
    assert len(seen) == 2 and np.array_equal(seen[0], seen[1])
    assert np.array_equal(seen[0], full.unfiltered)     # the solved frames, not the filtered ones
    assert not np.array_equal(full.frames, full.unfiltered)
    assert np.array_equal(streamed.frames, full.frames)
