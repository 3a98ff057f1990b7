# SPDX-License-Identifier: GPL-3.0-or-later
"""Shape term (paper Eqs. 2-3): the target's uniform-Laplacian offsets expressed in
per-vertex local frames, and the desired positions they give on the current mesh.

E_shape(V) = sum_i |v_i - d(v_i)|^2 = |L V - D(V)|^2, where D(V) are the target's
frame coordinates rebuilt in V's frames. Units: metres, energy in m^2.
"""

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .mesh import frame_anchors, local_frames, uniform_laplacian


def factor_spd(A):
    """Sparse LU of a symmetric positive definite matrix: a symmetric ordering and
    no pivoting (SuperLU's symmetric mode; 1.3-3x faster than its default here)."""
    return spla.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                     options={"SymmetricMode": True})


class ShapeOperator:
    """The topology's part of the shape term: Laplacian, frame anchors and the
    factorisations of L^T L + w I (kept per weight, reused across transfers)."""

    def __init__(self, polygons, triangles, n):
        self.n = int(n)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.L = uniform_laplacian(self.n, polygons)
        self.LT = self.L.T.tocsr()
        self.anchors = frame_anchors(self.n, polygons)
        self._factors = {}
        self._LTL = None
        self._adj = None

    @property
    def LTL(self):
        if self._LTL is None:
            self._LTL = (self.LT @ self.L).tocsr()
        return self._LTL

    def grow(self, mask, rings):
        """(n,) bool: mask dilated by ``rings`` rings of polygon edges."""
        if self._adj is None:
            A = abs(self.L).tocsr()
            A.data[:] = 1.0
            self._adj = A
        m = np.asarray(mask, dtype=bool)
        for _ in range(int(rings)):
            m = m | (self._adj @ m.astype(np.float64) > 0)
        return m

    def shifted(self, weight):
        """L^T L + weight I (csr), kept per weight (local solves build on it)."""
        cache = self.__dict__.setdefault("_shifted", {})
        A = cache.get(weight)
        if A is None:
            import scipy.sparse as sp
            A = cache[weight] = (self.LTL + weight * sp.identity(self.n, format="csr")).tocsr()
        return A

    def factor(self, weight):
        f = self._factors.get(weight)
        if f is None:
            f = self._factors[weight] = factor_spd(self.LT @ self.L + weight * sp.identity(self.n))
        return f


class ShapeModel:
    """Target shape representation on a shared topology.

    polygons: the shared polygons; triangles: their triangulation (for normals);
    target_rest: (n, 3) metres; operator: a ShapeOperator of the same topology to reuse;
    omega: the target's frame coordinates if already computed.
    """

    def __init__(self, polygons, triangles, target_rest, operator=None, omega=None):
        target = np.asarray(target_rest, dtype=np.float64)
        self.n = len(target)
        self.op = operator if operator is not None else ShapeOperator(polygons, triangles, self.n)
        self.triangles = self.op.triangles
        self.L = self.op.L
        self.anchors = self.op.anchors
        if omega is None:
            F = local_frames(target, self.triangles, self.anchors)
            # omega[i, k] = coordinate of the target's Laplacian offset along frame row k
            omega = np.einsum("nkj,nj->nk", F, self.L @ target)
        self.omega = omega

    def frames(self, vertices):
        """Local frames of ``vertices``; the last array's are kept (callers never
        modify vertex arrays in place, so identity is a safe key)."""
        cache = getattr(self, "_frames_cache", None)
        if cache is not None and cache[0] is vertices:
            return cache[1]
        F = local_frames(vertices, self.triangles, self.anchors)
        self._frames_cache = (vertices, F)
        return F

    def offsets(self, vertices, frames=None):
        """(n, 3) the target's offsets expressed in the frames of ``vertices``."""
        F = self.frames(vertices) if frames is None else frames
        return np.einsum("nk,nkj->nj", self.omega, F)

    def desired(self, vertices, frames=None):
        """(n, 3) desired positions d(v_i) = mean of neighbours - offset (Eq. 2)."""
        V = np.asarray(vertices, dtype=np.float64)
        return V + self.L @ V - self.offsets(vertices, frames)

    def residual(self, vertices, frames=None):
        """(n, 3) v_i - d(v_i)."""
        V = np.asarray(vertices, dtype=np.float64)
        return self.offsets(vertices, frames) - self.L @ V

    def energy(self, vertices, frames=None):
        """E_shape in m^2 (Eq. 3)."""
        r = self.residual(vertices, frames)
        return float(np.einsum("ij,ij->", r, r))

    def solve(self, vertices, weight, anchor=None):
        """Minimise |L X - D(V)|^2 + weight |X - anchor|^2 with the frames of V fixed.

        One prefactored sparse solve (the matrix L^T L + weight I does not change);
        anchor defaults to V. Returns X (n, 3).
        """
        V = np.asarray(vertices, dtype=np.float64)
        Y = V if anchor is None else np.asarray(anchor, dtype=np.float64)
        rhs = self.op.LT @ self.offsets(V) + weight * Y
        return self.op.factor(weight).solve(rhs)

    def solve_local(self, vertices, free, weight, C=None, c_weight=None, c_target=None):
        """Minimise |L X - D(V)|^2 + weight |X - V|^2 + sum_k w_k |(C X)_k - y_k|^2 over
        the ``free`` vertices, the others staying at V (frames of V fixed).

        free: (n,) bool; C: sparse (k, n) rows of soft linear constraints on vertex
        positions (a vertex, or a difference of two); c_weight (k,); c_target (k, 3) metres.
        A local solve: one small sparse factorisation of the free block. Returns X (n, 3).
        """
        import scipy.sparse as sp
        V = np.asarray(vertices, dtype=np.float64)
        A = self.op.shifted(weight)       # L^T L + weight I, kept per weight
        b = self.op.LT @ self.offsets(V) + weight * V
        f = np.flatnonzero(free)
        Af = A[f] if f.size else None      # the free rows, sliced once
        if C is not None and C.shape[0]:
            W = sp.diags(np.asarray(c_weight, dtype=np.float64))
            CtW = (C.T @ W).tocsr()
            # the constraints added to the free rows only: entry by entry the same sums
            # as adding them to the whole (n, n) matrix first, at a fraction of the cost
            if f.size:
                Af = (Af + (CtW @ C).tocsr()[f]).tocsr()
            b = b + CtW @ np.asarray(c_target, dtype=np.float64)
        if f.size == 0:
            return V.copy()
        fixed = np.flatnonzero(~np.asarray(free, dtype=bool))
        Aff = Af[:, f]
        rhs = b[f] - Af[:, fixed] @ V[fixed]
        X = V.copy()
        X[f] = factor_spd(Aff).solve(rhs)
        return X
