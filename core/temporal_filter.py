# SPDX-License-Identifier: GPL-3.0-or-later
"""Zero-phase low-pass filtering of vertex sequences (the paper's post-pass, section 6).

``lowpass``: a 2nd-order Butterworth filter run forwards and backwards
(scipy.signal.filtfilt), so the result has no phase lag (a foot strike stays on
its frame). ``strength`` in [0, 1]: 0 = off (the input is returned unchanged),
otherwise the cutoff is (1 - 0.9 * strength) times the Nyquist frequency
(0.5 cycles per frame), i.e. strength 1 keeps periods of 20 frames and longer.

``smooth_corrections`` filters only what the solver added to the source's
motion (result - posed source), not the motion itself: the source's own
accelerations (heel strikes) are kept, and where the correction is constant
(a planted foot) filtering changes nothing. Vertices in a pin mask (ground
contacts held in place) can be held to their unfiltered correction, blended
smoothly into their neighbours, so the filter cannot make planted feet slide.
"""

import numpy as np

from . import errors

MIN_CUTOFF = 0.1  # fraction of Nyquist at strength 1
BLOCK_VALUES = 1 << 21  # frames x columns filtered per filtfilt call (16 MB of float64)


def cutoff(strength):
    """Cutoff frequency as a fraction of Nyquist for a strength in (0, 1]."""
    return 1.0 - (1.0 - MIN_CUTOFF) * float(strength)


def lowpass(frames, strength, out=None):
    """Zero-phase low-pass of an (f, ...) array along axis 0 (frames).

    strength 0 (or fewer than 3 frames) returns a copy of the input. out: a C-contiguous
    float64 array of the same shape to write into (may be ``frames`` itself: filtered in
    place, block by block, the same numbers).
    """
    X = np.asarray(frames, dtype=np.float64)
    s = float(strength)
    if not (0.0 <= s <= 1.0):
        raise errors.TransferError(f"filter strength must be in [0, 1], got {strength!r}")
    if s == 0.0 or len(X) < 3:
        if out is None:
            return X.copy()
        out[...] = X
        return out
    from scipy.signal import butter, filtfilt

    b, a = butter(2, cutoff(s))
    # filtfilt needs more frames than its padding; short sequences pad less
    pad = min(3 * max(len(a), len(b)), len(X) - 1)
    shape = X.shape
    flat = X.reshape(len(X), -1)
    # Column blocks into one output: the same numbers as one call, but filtfilt's padded
    # copies and intermediate passes are a block's size, not the whole clip's (1,000
    # frames of 13,380 vertices are 306 MB each).
    if out is None:
        Y = np.empty_like(flat)
    else:
        if out.shape != shape or out.dtype != np.float64 or not out.flags.c_contiguous:
            raise errors.TransferError(f"lowpass: out must be a C-contiguous float64 {shape} array")
        Y = out.reshape(len(X), -1)
    block = max(1, BLOCK_VALUES // max(1, len(X)))
    for c in range(0, flat.shape[1], block):
        Y[:, c:c + block] = filtfilt(b, a, flat[:, c:c + block], axis=0, padlen=pad, padtype="odd")
    return Y.reshape(shape)


def smooth_corrections(source_frames, result_frames, strength, hold=None, hold_weights=None,
                       in_place=False):
    """Low-pass the correction result - source over time and add it back.

    source_frames, result_frames: (f, n, 3) metres (source_frames None: zero, i.e. the
    result itself is filtered, without allocating zeros). hold: optional (f, n) bool,
    vertices whose unfiltered result is kept at that frame (planted feet);
    hold_weights: optional function mapping an (n,) 0/1 array to (n,) weights in
    [0, 1] (a smooth falloff around the held vertices; default: the mask itself).
    hold may also be any object whose ``hold[t]`` is frame t's (n,) mask.
    in_place: filter ``result_frames`` itself (a C-contiguous float64 array), holding
    only the held neighbourhoods' unfiltered values aside: a long clip holds one copy
    of the frames, not two (the same numbers as a copy).
    Returns the filtered (f, n, 3) frames.
    """
    R = np.asarray(result_frames, dtype=np.float64)
    P = None if source_frames is None else np.asarray(source_frames, dtype=np.float64)
    if P is not None and P.shape != R.shape:
        raise errors.TransferError(f"source frames {P.shape} and result frames {R.shape} differ")
    if float(strength) == 0.0 or len(R) < 3:
        return R if in_place else R.copy()
    if in_place:
        return _smooth_in_place(P, R, strength, hold, hold_weights)
    if P is None:
        out = lowpass(R, strength)
    else:
        out = lowpass(R - P, strength)
        out += P
    if hold is not None:
        H = hold if not isinstance(hold, (list, tuple, np.ndarray)) else np.asarray(hold, dtype=bool)
        for t in range(len(R)):
            h = np.asarray(H[t], dtype=bool)
            if not h.any():
                continue
            w = h.astype(np.float64) if hold_weights is None else hold_weights(h)
            out[t] += w[:, None] * (R[t] - out[t])
    return out


def _smooth_in_place(P, R, strength, hold, hold_weights):
    """smooth_corrections on R itself: the held vertices and their falloff (w > 0; zero
    weights change nothing) keep their unfiltered values aside -- in a temporary file, not
    in memory (a few hundred vertices a frame, 30 MB over 1,000 frames of a walk): the
    weights are computed again when the values are put back (the same numbers)."""
    import tempfile

    if not (R.dtype == np.float64 and R.flags.c_contiguous and R.flags.writeable):
        raise errors.TransferError("in-place smoothing needs a writable C-contiguous float64 array")

    def held(t):
        h = np.asarray(hold[t], dtype=bool)
        if not h.any():
            return None
        w = h.astype(np.float64) if hold_weights is None else hold_weights(h)
        idx = np.flatnonzero(w > 0)
        return idx, w[idx]

    with tempfile.TemporaryFile(prefix="cst-held-") as aside:
        frames = []
        if hold is not None:
            for t in range(len(R)):
                h = held(t)
                if h is not None:
                    aside.write(R[t, h[0]].tobytes())
                    frames.append(t)
        if P is None:
            lowpass(R, strength, out=R)
        else:
            R -= P
            lowpass(R, strength, out=R)
            R += P
        aside.seek(0)
        for t in frames:
            idx, w = held(t)
            keep = np.frombuffer(aside.read(len(idx) * 24), dtype=np.float64).reshape(-1, 3)
            R[t, idx] += w[:, None] * (keep - R[t, idx])
    return R
