# SPDX-License-Identifier: GPL-3.0-or-later
"""Hand-made test bodies: a closed, segmented tube along +X (metres).

Used by the tests and for developing without the MakeHuman fixtures: the tube is
closed by one cap vertex at each end, oriented outward, and cut into parts by
ring index ranges, so the part tree is a chain rooted at the first part.
"""

import numpy as np


def tube(lengths, radius=0.05, ring_vertices=16, rings_per_part=6, radius_profile=None):
    """A segmented tube: returns (vertices (n, 3), polygons list, parts dict name -> indices).

    lengths: length of each part along +X in metres; parts are named "p0", "p1", ...
    radius: tube radius in metres, or a callable x -> radius. ring_vertices: vertices
    per ring. rings_per_part: rings per part. Quads between rings, triangles at the caps.
    """
    lengths = np.asarray(lengths, dtype=np.float64)
    n_parts = len(lengths)
    edges = np.concatenate([[0.0], np.cumsum(lengths)])
    xs, owner = [], []
    for p in range(n_parts):
        xp = np.linspace(edges[p], edges[p + 1], rings_per_part, endpoint=False) + lengths[p] / (2 * rings_per_part)
        xs.extend(xp)
        owner.extend([p] * rings_per_part)
    xs = np.asarray(xs)
    rad = radius if callable(radius) else (lambda x: radius + 0 * x)
    theta = np.arange(ring_vertices) * 2 * np.pi / ring_vertices
    verts = []
    for x in xs:
        r = float(rad(x))
        verts.append(np.stack([np.full(ring_vertices, x), r * np.cos(theta), r * np.sin(theta)], axis=1))
    verts = np.concatenate(verts)
    k = ring_vertices
    nr = len(xs)
    start_cap = len(verts)
    end_cap = start_cap + 1
    verts = np.vstack([verts, [[edges[0], 0, 0], [edges[-1], 0, 0]]])
    polys = []
    for j in range(nr - 1):
        for i in range(k):
            a, b = j * k + i, j * k + (i + 1) % k
            polys.append([a, b, b + k, a + k])
    for i in range(k):
        polys.append([start_cap, (i + 1) % k, i])
        last = (nr - 1) * k
        polys.append([end_cap, last + i, last + (i + 1) % k])
    label = np.repeat(owner, k)
    label = np.concatenate([label, [0, n_parts - 1]])
    parts = {f"p{p}": np.flatnonzero(label == p) for p in range(n_parts)}
    return verts, polys, parts


def rotation_matrix(axis, angle):
    """3x3 rotation about a unit axis by an angle in radians (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
