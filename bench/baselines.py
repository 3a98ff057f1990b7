# SPDX-License-Identifier: GPL-3.0-or-later
"""Peer methods the benchmark compares the solver against (no bpy here).

All take and return (n, 3) float arrays in metres, Z up, one shared topology.

- ``copy_pose``: the posed source unchanged (the baseline every paper reports).
- ``DeformationTransfer``: Sumner & Popovic 2004, "Deformation Transfer for
  Triangle Meshes", for the same-topology case: per-triangle deformation
  gradients of the source (rest -> posed) applied to the target's triangles,
  solved as one sparse linear least-squares problem. The system matrix depends
  only on the target's rest shape, so it is factorized once per target and
  every pose is a back-substitution.
- ``skeletal_copy`` lives in ``core.body_data`` (fixtures); the Blender
  Surface Deform peer is in ``bench/surface_deform.py`` (needs bpy).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

# The local-corner matrix G maps the 4 frame points (p1, p2, p3, p4) of a
# triangle to its 3 frame edges (p2 - p1, p3 - p1, p4 - p1).
_G = np.array([[-1.0, -1.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def copy_pose(source_posed: np.ndarray) -> np.ndarray:
    """The `copy` baseline: the posed source, unchanged (metres)."""
    return np.array(source_posed, dtype=np.float64, copy=True)


def _frames(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(m, 3, 3) per-triangle frames whose columns are v2-v1, v3-v1, v4-v1.

    v4 is the 4th-vertex trick of Sumner & Popovic: v1 + n / sqrt(|n|), with n
    the unnormalized face normal, so the frame is invertible and the normal
    direction scales like the triangle's edges.
    """
    p = vertices[triangles]
    e1 = p[:, 1] - p[:, 0]
    e2 = p[:, 2] - p[:, 0]
    n = np.cross(e1, e2)
    length = np.linalg.norm(n, axis=1)
    e3 = n / np.sqrt(np.maximum(length, 1e-300))[:, None]
    return np.stack([e1, e2, e3], axis=2)


class DeformationTransfer:
    """Deformation transfer onto one target (factorized once, reused per pose).

    ``target_rest`` (n, 3) metres, ``triangles`` (m, 3) vertex indices (one
    shared topology). Unknowns are the n vertices plus one 4th vertex per
    triangle; translation is the null space, removed by pinning vertex 0 during
    the solve and then placing the result (see ``transfer``).
    """

    def __init__(self, target_rest: np.ndarray, triangles: np.ndarray):
        target_rest = np.asarray(target_rest, dtype=np.float64)
        triangles = np.asarray(triangles, dtype=np.int64)
        if triangles.ndim != 2 or triangles.shape[1] != 3:
            raise ValueError(f"triangles must be (m, 3), got {triangles.shape}")
        n = len(target_rest)
        m = len(triangles)
        self.n_vertices = n
        self.triangles = triangles
        self.target_rest = target_rest
        w = _frames(target_rest, triangles)
        det = np.linalg.det(w)
        if np.any(np.abs(det) < 1e-18):
            bad = int(np.sum(np.abs(det) < 1e-18))
            raise ValueError(f"{bad} of {m} target triangles are degenerate")
        # T_j = P_j C_j with C_j = G W_j^-1 (4x3); P_j holds the 4 frame points
        # as columns. Row k of the least-squares system for triangle j is
        # column k of C_j, so that A @ X (X: points as rows) stacks T_j^T.
        c = _G[None] @ np.linalg.inv(w)  # (m, 4, 3)
        cols = np.concatenate([triangles, (n + np.arange(m))[:, None]], axis=1)  # (m, 4)
        rows = 3 * np.arange(m)[:, None, None] + np.arange(3)[None, None, :]  # (m, 1, 3)
        rows = np.broadcast_to(rows, (m, 4, 3))
        cols = np.broadcast_to(cols[:, :, None], (m, 4, 3))
        a = sp.csr_matrix((c.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * m, n + m))
        # Pin vertex 0 (column 0) to remove the translation null space.
        self._a_free = a[:, 1:].tocsc()
        self._a_t = self._a_free.T.tocsr()
        normal = (self._a_t @ self._a_free).tocsc()
        self._solve = spla.factorized(normal)

    def transfer(self, source_rest: np.ndarray, source_posed: np.ndarray,
                 anchor: np.ndarray | None = None, ground: float = 0.0) -> np.ndarray:
        """Target in the source's pose, (n, 3) metres.

        Placement (deformation transfer is translation-free): the centroid of
        ``anchor`` (vertex indices, e.g. the root part; default all vertices)
        moves like the source's, with the vertical component of that motion
        scaled by the ratio of the anchor's rest heights above ``ground`` (the
        root-motion scaling skeletal retargeting tools apply).
        """
        source_rest = np.asarray(source_rest, dtype=np.float64)
        source_posed = np.asarray(source_posed, dtype=np.float64)
        if source_rest.shape != (self.n_vertices, 3) or source_posed.shape != (self.n_vertices, 3):
            raise ValueError(
                f"source shapes {source_rest.shape} / {source_posed.shape} do not match "
                f"the target's {self.n_vertices} vertices")
        s = _frames(source_posed, self.triangles) @ np.linalg.inv(_frames(source_rest, self.triangles))
        b = np.transpose(s, (0, 2, 1)).reshape(-1, 3)  # rows: S_j^T stacked
        rhs = self._a_t @ b
        x = np.column_stack([self._solve(rhs[:, k]) for k in range(3)])
        result = np.vstack([np.zeros((1, 3)), x[: self.n_vertices - 1]])
        idx = slice(None) if anchor is None else np.asarray(anchor)
        src0 = source_rest[idx].mean(axis=0)
        src1 = source_posed[idx].mean(axis=0)
        tgt0 = self.target_rest[idx].mean(axis=0)
        motion = src1 - src0
        h_src = src0[2] - ground
        if abs(h_src) > 1e-9:
            motion[2] *= (tgt0[2] - ground) / h_src
        return result + (tgt0 + motion - result[idx].mean(axis=0))
