# SPDX-License-Identifier: GPL-3.0-or-later
"""Proxy trees (``CollisionModel.reuse``) answer exactly as building every tree, on a real bake."""

import numpy as np

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import body_data, collision


def test_proxy_trees_answer_as_building_every_tree_on_a_bake(monkeypatch):
    """Every penetration query of a short bake (walk onto the fat female) is answered again
    with reuse off on a copy of its surfaces: the same vertices, parts, depths and nearest
    points, bit for bit; and parts were decided on proxies (no tree built for them)."""
    topo = body_data.load_topology()
    P = body_data.skin(topo, body_data.load_body("average_male"), body_data.load_pose("average_male", "walk"))[:3]
    src, tgt = body_data.load_body("average_male"), body_data.load_body("fat_female")
    cls = collision.CollisionModel
    orig, proxy = cls.penetrations, cls._outside_by_proxy
    counts = {"queries": 0, "moved": 0, "proxied": 0}

    def proxied(self, snap, q, pts, extent):
        ok = proxy(self, snap, q, pts, extent)
        counts["proxied"] += ok
        return ok

    def checked(self, vertices, parts=None, candidates=None, snap=None, transforms=None):
        got = orig(self, vertices, parts, candidates, snap, transforms)
        used = self._last if snap is None else snap
        copy = dict(used, trees=dict(used["trees"]), fits={})   # its own trees: used's stay as they are
        state = dict(self._ref), self._had_inside.copy()
        self.reuse = False
        try:
            want = orig(self, vertices, parts, candidates, copy, transforms)
        finally:
            del self.reuse
            self._ref, self._had_inside = state
        for name in ("vertex", "part", "depth", "nearest"):
            assert np.array_equal(getattr(got, name), getattr(want, name)), name
        counts["queries"] += 1
        counts["moved"] += transforms is not None
        return got

    monkeypatch.setattr(cls, "penetrations", checked)
    monkeypatch.setattr(cls, "_outside_by_proxy", proxied)
    res = core.transfer_animation(src.rest, P, tgt.rest, topo.polygons, topo.parts, topo.root)
    assert res.frames_done == 3
    assert counts["queries"] > 20 and counts["moved"] > 5
    assert counts["proxied"] > 20, counts
