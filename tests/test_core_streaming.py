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


def test_a_float32_frame_file_stores_what_float32_shape_keys_would():
    rng = np.random.default_rng(4)
    frames = rng.normal(size=(4, 6, 3))
    store = frame_store.FrameFile(6, dtype=np.float32)
    for f in frames:
        store.append(f)
    assert store.nbytes == 4 * 6 * 3 * 4
    back = store[1]
    assert back.dtype == np.float64 and np.array_equal(back, frames[1].astype(np.float32))
    assert np.array_equal(back.astype(np.float32), frames[1].astype(np.float32))   # the same key values
    with pytest.raises(core.errors.InputTypeError, match="float64 or float32"):
        frame_store.FrameFile(6, dtype=np.int32)


def test_lazy_frames_hold_only_the_kept_frames_and_count_their_computations():
    made = []
    lazy = frame_store.LazyFrames(6, 2, lambda i: made.append(i) or np.full((2, 3), float(i)), keep=(0, 5))
    assert [float(v[0, 0]) for v in lazy] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    assert lazy.computed == 6 and lazy.held == 2                  # one pass: each frame computed once
    lazy[0][0, 0] = 7.0                                            # a kept frame is given as a copy
    assert lazy[0][0, 0] == 0.0 and lazy[5][0, 0] == 5.0 and lazy.computed == 6   # not computed again
    assert lazy[3][0, 0] == 3.0 and lazy.computed == 7            # not kept: computed again
    assert made == [0, 1, 2, 3, 4, 5, 3]


def test_the_streamed_npz_reads_back_as_savez_compressed_writes_it(tmp_path):
    rng = np.random.default_rng(6)
    frames = rng.normal(size=(9, 5, 3))
    store = frame_store.FrameFile(5)
    for f in frames:
        store.append(f)
    plain = {"frames": np.arange(9), "name": "fat_male", "report": '{"a": 1}', "check": np.float32([1.5, 2.0])}
    np.savez_compressed(tmp_path / "reference.npz", **plain, vertices=frames.astype(np.float32),
                        solved=frames[2:5].astype(np.float32))
    # 2 frames a block (120 bytes): several blocks, the last one short
    with open(tmp_path / "streamed.npz", "wb") as fh:
        frame_store.save_npz(fh, {**plain, "vertices": frame_store.AsType(store, np.float32),
                                  "solved": frame_store.AsType(frames[2:5], np.float32)}, block_bytes=130)
    with np.load(tmp_path / "reference.npz") as ref, np.load(tmp_path / "streamed.npz") as out:
        assert sorted(ref.files) == sorted(out.files)
        for name in ref.files:
            assert out[name].dtype == ref[name].dtype and out[name].shape == ref[name].shape, name
            assert np.array_equal(out[name], ref[name]), name
    store.close()


def test_the_sequence_metrics_in_blocks_equal_the_whole_clip_at_once(monkeypatch):
    rng = np.random.default_rng(8)
    frames = np.cumsum(rng.normal(scale=1e-3, size=(23, 40, 3)), axis=0)
    frames[:, :10, 2] = rng.uniform(0.0, 0.002, size=(23, 10))      # some vertices on the ground
    frames[5:9, :10, 2] = 0.5                                         # ... lifted for a while

    def whole(F):
        acc = F[2:] - 2.0 * F[1:-1] + F[:-2]
        touching = F[:, :, 2] <= core.metrics.GROUND_CONTACT_HEIGHT
        both = touching[1:] & touching[:-1]
        step = np.linalg.norm(F[1:, :, :2] - F[:-1, :, :2], axis=2)
        return np.linalg.norm(acc, axis=2).mean() * 1000.0, step[both].mean() * 1000.0

    jitter, skating = whole(frames)
    for block in (1 << 21, 40 * 3, 41, 1):    # one block, 3 frames, 1 frame (at least one) a block
        monkeypatch.setattr(core.metrics, "BLOCK_VALUES", block)
        assert core.metrics.jitter(frames) == pytest.approx(jitter, rel=1e-13, abs=0)
        assert core.metrics.foot_skating(frames) == pytest.approx(skating, rel=1e-13, abs=0)
    frames[:, :, 2] = 1.0
    assert core.metrics.foot_skating(frames) is None
