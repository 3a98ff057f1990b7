# SPDX-License-Identifier: GPL-3.0-or-later
"""The fast minimizer (default): same energies, far fewer and cheaper iterations.

Each outer iteration:
1. Shape: with the local frames of the current mesh fixed, minimise
   |L X - D|^2 + mu |X - V|^2 in one sparse solve; L^T L + mu I never changes,
   so it is factorised once per transfer (the paper takes a 0.3 step towards
   d(v) instead, so low-frequency changes need hundreds of iterations).
2. Volume: Newton steps along the vertex normals, per part, scaled by the
   divergence theorem (s_P = dV_P / A_P), until every part has its target volume.
3. Contact: damped Gauss-Newton steps on the 17 part rotations (about their
   joints, applied to descendants) and the root translation, with the
   repulsion/attraction residuals and their analytic Jacobian; a step is kept
   only if the contact energy decreases. Kept pairs are pulled a margin inside
   the threshold and penetrating vertices pushed a margin outside, so the
   result lands strictly inside the paper's bounds (which only lowers Eq. 1).
Stops on the relative change of the total energy, like the paper, and returns
the iterate with the lowest total energy, the start included (the alternation is
not monotone when attraction and repulsion pull the same limb in opposite
directions, and a warm animation frame can start better than one iteration ends).
"""

from dataclasses import dataclass

import numpy as np

from .collision import Penetrations
from .errors import Cancelled
from .mesh import vertex_normals
from .volume import part_volumes, volume_correction


def _ground_scale(s, push_out=False):
    """Factor on the paper's ground repulsion weight (gamma_ground_repulsion) in the rigid
    steps: there a vertex below the ground weighs like one inside a part (gamma_repulsion),
    since both have the same 2 mm bound (the paper's 0.1 lets feet sink); in the final
    push-out steps ``PUSH_OUT_GROUND`` times that. 0 if the ground weight is 0 (off)."""
    g = s.gamma_ground_repulsion
    return (s.gamma_repulsion / g) * (PUSH_OUT_GROUND if push_out else 1.0) if g > 0 else 0.0


#: The push-out steps weigh the ground this many times more than parts, so the body is
#: lifted out of the ground rather than turned (set in session 2 with the ground boost; no
#: separate measurement of it is recorded).
PUSH_OUT_GROUND = 10.0


def _contact_value(model, V, pen, s, no_attract=None, ground_boost=None):
    r, _, _ = model.contact_residuals(V, pen, s.attraction_margin, s.repulsion_margin,
                                      1.0, no_attract, ground_boost, jacobian=False)
    return float(r @ r)


def _refused_without_penetrations(model, Vn, s, no_attract, ground_boost, damping, f0):
    """True if a rigid trial at Vn is refused by its energy (``contact_solve``: value +
    damping >= f0) whatever its penetrations: the rows that do not come from them (pairs,
    ground, pins, clearance) are a lower bound of its value, since the penetrations' rows
    only add squares. Then its inside query is not needed (onto the fat female 0.87 of a warm
    frame's 0.90 trials refused by their energy, the CMU walk's first 30 frames). The factor
    keeps the bound below the full sum under the sums' rounding (~1e-12 relative here), so
    the decision is the one the full value makes, bit for bit."""
    rest = _contact_value(model, Vn, Penetrations.none(), s, no_attract, ground_boost)
    return rest * (1.0 - 1e-9) + damping >= f0


def rigid_penetrations(model, V, pen):
    """The penetrations the untangling and the loop's rigid steps act on: ``pen`` without
    flexion-crease overlaps.

    Two parts that both border a third (belly and thigh across the hips, the two thighs,
    head and chest across the neck) press their flesh together when that joint bends: a
    seated fat target's belly starts 4-6 cm inside its thighs. That overlap is flesh to
    deform, like a seam neighbour's overlap at its joint, not a limb to turn: the loop's
    rigid steps turned the legs against it, ended 6.7 cm deep with half the contact
    pairs kept, and the push-out then moved whole limbs (fat male -> fat female sitting:
    PVE 26 -> 43 mm, every pair lost before the local step). A penetration is a crease
    overlap when its vertex lies within ``contacts.CREASE_RADII`` seam radii of its part's
    seam with a common neighbour and its nearest point within as many of the other part's
    seam with it (the rule that classifies crease contacts). The final push-out still
    sees every penetration (no penetration wins), and the local contact step pushes
    crease flesh out non-rigidly.
    """
    from .contacts import CREASE_RADII

    if not len(pen.vertex):
        return pen
    cm = model.collision
    lay = model.layout
    common = getattr(model, "_common_neighbours", None)
    if common is None:
        adj = lay.adjacent
        common = model._common_neighbours = (adj.astype(int) @ adj.astype(int)) > 0
    a, b = lay.label[pen.vertex], pen.part
    cand = np.flatnonzero(common[a, b] & ~lay.adjacent[a, b])
    if not cand.size:
        return pen
    joint, rad = cm._joint_arrays(V)
    crease = np.zeros(len(pen.vertex), dtype=bool)
    for c in range(lay.n_parts):
        sa, sb = cm._seam_of[a[cand], c], cm._seam_of[b[cand], c]
        ok = (sa >= 0) & (sb >= 0)
        if not ok.any():
            continue
        k = cand[ok]
        da = np.linalg.norm(V[pen.vertex[k]] - joint[sa[ok]], axis=1)
        db = np.linalg.norm(pen.nearest[k] - joint[sb[ok]], axis=1)
        crease[k[(da <= CREASE_RADII * rad[sa[ok]]) & (db <= CREASE_RADII * rad[sb[ok]])]] = True
    if not crease.any():
        return pen
    keep = ~crease
    return type(pen)(pen.vertex[keep], pen.part[keep], pen.nearest[keep], pen.depth[keep])


def _worst_depth(model, V, pen, s):
    """Deepest penetration or depth below the ground (metres)."""
    d = float(pen.depth.max()) if len(pen.depth) else 0.0
    return max(d, model.ground - float(V[:, 2].min())) if s.use_ground else d


def _outside_planes(x, planes, sweeps: int = 50):
    """The point nearest x on the outer side of every plane (point y, unit normal n: the
    half-space n . (p - y) >= 0), by Dykstra's alternating projections (exact for an
    intersection of half-spaces, a few sweeps for two or three)."""
    x = np.asarray(x, dtype=np.float64).copy()
    z = [np.zeros(3) for _ in planes]
    for _ in range(sweeps):
        moved = 0.0
        for i, (y, n) in enumerate(planes):
            w = x + z[i]
            g = float(n @ (w - y))
            p = w - min(g, 0.0) * n
            z[i] = w - p
            moved = max(moved, float(np.abs(p - x).max()))
            x = p
        if moved < 1e-9:
            break
    return x


def _out_of_union(model, V, v, q, r, margin, trees):
    """Vertex v's push-out target through the skin of parts q and r together (their own
    triangles, no seam caps): (its nearest point there plus ``margin`` (metres) outward,
    the outward unit direction). trees: cache of the skin trees of V by (q, r)."""
    from .inside import bvh_class

    key = (min(q, r), max(q, r))
    if key not in trees:
        lay = model.layout
        tris = lay.triangles[(lay.tri_part == q) | (lay.tri_part == r)]
        used, local = np.unique(tris, return_inverse=True)
        trees[key] = bvh_class().FromPolygons(V[used].tolist(), local.reshape(-1, 3).tolist(),
                                              all_triangles=True)
    loc, _, _, _ = trees[key].find_nearest(V[v].tolist())
    near = np.array(loc, dtype=np.float64)
    d = near - V[v]
    ln = float(np.linalg.norm(d))
    n = d / ln if ln > 0 else np.zeros(3)
    return near + margin * n, n


def _apart_along_normals(model, V, crossing, apart, margin):
    """Two crossing vertices that are each other's anchor (v inside j's part with j the
    nearest vertex there, and j inside v's part with v the nearest vertex there) share one
    row of ``apart`` instead of two: their difference d = V[v] - V[j] moved along
    n = (N_j - N_v) / |N_j - N_v| (N: the vertex normals, outward) to d . n = margin, its
    tangential part kept, when their push-outs point the same way (pushed opposite ways,
    their two rows agree and are kept). crossing: {vertex: (anchor, push-out (3,))} of
    this round's crossing push-outs.

    Their two rows constrain the same difference. At the top of a crease, where two skins
    cross in a thin sliver, each vertex's nearest way out of the other part is along the
    sliver, the same way for both (upwards out of the seated thighs' crease: both 0.26 mm
    inside, 4.1 mm behind each other's tangent plane): the two rows then ask for opposite
    changes of d, the solve meets them half way, which is where d was, and the two stayed
    crossed (deeper each round by the volume steps). Pushed to those nearest points as
    absolute targets both moved the same way and the crossing moved with them. Only their
    skins' normals say which way they are apart."""
    done = set()
    normals = None
    for v, (j, push) in crossing.items():
        back = crossing.get(j)
        if v in done or back is None or back[0] != v:
            continue
        done.update((v, j))
        if float(push @ back[1]) <= 0.0:
            continue   # pushed opposite ways: the two rows agree (session 8's crossings)
        if normals is None:
            normals = vertex_normals(V, model.layout.triangles)
        n = normals[j] - normals[v]
        ln = float(np.linalg.norm(n))
        if ln <= 0.0:
            continue
        n = n / ln
        d = V[v] - V[j]
        apart.pop(j, None)
        apart[v] = (j, d + max(0.0, margin - float(d @ n)) * n)


def _push_targets(V, pen, margin):
    """Each penetrating vertex once, just outside the surface it is deepest inside: (v (k,)
    vertices, k (k,) their deepest rows of ``pen``, targets (k, 3) = nearest point + margin
    along the way out, the way out (k, 3) unit)."""
    o = np.argsort(-pen.depth, kind="stable")
    v, first = np.unique(pen.vertex[o], return_index=True)
    k = o[first]
    u = pen.nearest[k] - V[v]
    ln = np.linalg.norm(u, axis=1, keepdims=True)
    ln = np.where(ln > 0, ln, 1.0)
    return v, k, pen.nearest[k] + margin * u / ln, u / ln


def _set_volumes(model, X, s):
    """X after ``volume_steps`` Newton steps of the per-part volume correction (normals
    of X reused), blended across seams where the model has part weights."""
    tris = model.layout.triangles
    nrm = vertex_normals(X, tris, return_area=True)
    for _ in range(s.volume_steps):
        X = X + volume_correction(model.layout, X, model.target_volumes, tris, normals=nrm,
                                  weights=model.volume_weights)
    return X


def contact_solve(model, V, s, steps, exact=True, attract=True, ground_boost=None, pen=None,
                  creases=False, one_sided=False):
    """Damped Gauss-Newton on the rigid parameters; returns (V, penetrations of V).

    The damping is the vertex motion itself (motion_weight * sum |dv|^2, see
    rigid.motion_hessian), so each step is the smallest motion of the whole mesh
    that fixes the contacts, and parameters the contacts barely see stay put.
    Trial configurations are tested against the part surfaces of the starting
    configuration moved rigidly (no BVH rebuild); the returned penetrations are
    recomputed on fresh surfaces if ``exact`` (else those of the moved surfaces).
    pen: the exact penetrations of V if the caller has them (their surfaces are reused).
    creases: also act on flexion-crease overlaps (``rigid_penetrations``); the returned
    penetrations are always all of them.
    one_sided: the step's linear model drops the push rows it brings outside (``_push_step``).
    """
    from .rigid import motion_hessian, part_transforms

    ground_boost = _ground_scale(s) if ground_boost is None else ground_boost

    cm = model.collision
    p = model.layout.n_parts
    Rc, oc = np.tile(np.eye(3), (p, 1, 1)), np.zeros((p, 3))
    snap = cm.last_snapshot(V) if pen is not None else None
    if snap is None:
        snap = cm.snapshot(V)
        pen = cm.penetrations(V, snap=snap, transforms=(Rc, oc))
    no_attract = np.zeros(len(V), dtype=bool) if attract else np.ones(len(V), dtype=bool)
    moved = False
    lam = 1.0
    for _ in range(steps):
        act = pen if creases else rigid_penetrations(model, V, pen)
        r, J, c = model.contact_residuals(V, act, s.attraction_margin, s.repulsion_margin, 1.0,
                                          no_attract, ground_boost)
        if len(r) == 0:
            break
        f0 = float(r @ r)
        H = J.T @ J
        g = J.T @ r
        hinge = None
        if one_sided:
            hinge = np.zeros(len(r), dtype=bool)
            hinge[:model.push_rows(V, act)] = True
        M = s.motion_weight * motion_hessian(model.layout, V, c)
        # no rotation-translation coupling in the damping: otherwise a large rotation
        # of the whole body undone by a translation looks like a small motion
        M[-3:, :-3] = 0.0
        M[:-3, -3:] = 0.0
        accepted = False
        lab = model.layout.label
        # the trials of this step differ in their damping only: one decomposition for all
        Li = _metric_inverse(M)
        damped = _damped_steps(H, M, g, Li) if hinge is None else None
        refused = None   # the damping of a step refused by its energy
        for _try in range(5):
            if refused is not None and lam <= refused:
                # the trust region's damping still exceeds lam: the same step again, which
                # was refused (measured: shrinking the region instead, fat male -> fat
                # female sitting kept 92.2 % of the pairs instead of 98.0 %)
                lam *= 10.0
                continue
            # trust region by damping: at most max_step_angle per part per step
            if hinge is None:
                delta, lam_eff = damped(lam, s.max_step_angle)
            else:
                delta, lam_eff = _push_step(J, r, hinge, H, g, M, lam, s.max_step_angle, Li)
            R, o = part_transforms(model.layout, delta[:3 * p].reshape(p, 3), delta[3 * p:], c)
            Rn, on = R @ Rc, np.einsum("pij,pj->pi", R, oc) + o
            Vn = np.einsum("nij,nj->ni", R[lab], V) + o[lab]
            damping = lam_eff * float(delta @ M @ delta)
            if _refused_without_penetrations(model, Vn, s, no_attract, ground_boost, damping, f0):
                # refused below whatever its penetrations: no inside query for it
                refused = lam_eff
                lam *= 10.0
                continue
            pn = cm.penetrations(Vn, snap=snap, transforms=(Rn, on))
            f1 = _contact_value(model, Vn, pn if creases else rigid_penetrations(model, Vn, pn), s,
                                no_attract, ground_boost)
            if f1 + damping >= f0:
                refused = lam_eff
                lam *= 10.0
                continue
            if passes_through(model, snap, V, Vn, delta, c, Rc, oc, pen, pn):
                # too long for its path: a shorter step, more damped than this one
                lam = 10.0 * lam_eff
                continue
            V, pen, Rc, oc, moved = Vn, pn, Rn, on, True
            lam = max(lam * 0.5, 0.05)
            accepted = True
            break
        if not accepted or f1 < 1e-14:
            break
    if moved and exact:
        pen = cm.penetrations(V)
    return V, pen


def _push_step(J, r, hinge, H, g, M, lam, max_angle, Li, rounds=20):
    """``_damped_step`` on the push rows' one-sided model: a push row (``hinge``) counts
    only while its linearised residual r + J d stays positive, as its energy does (a vertex
    pushed past the surface has none). The plain model also pulls the rows it pushes out
    back to zero, so a part moves by about the mean depth of its penetrating vertices and
    the deepest is left half way (5.7 -> 2.0 -> 1.3 -> 0.7 mm, a push-out each, onto the fat
    female); this one is the minimiser of the convex piecewise-quadratic model the energy
    has, found by re-solving on the rows the last step leaves positive until they repeat."""
    d, l = _damped_steps(H, M, g, Li)(lam, max_angle)
    active = np.ones(len(r), dtype=bool)
    for _ in range(rounds):
        now = ~hinge | (r + J @ d > 0.0)
        if np.array_equal(now, active):
            break
        active = now
        Ja, ra = J[active], r[active]
        d, l = _damped_steps(Ja.T @ Ja, M, Ja.T @ ra, Li)(lam, max_angle)
    return d, l


def _metric_inverse(M):
    """The inverse of M's Cholesky factor, or None if M is not positive definite."""
    try:
        return np.linalg.inv(np.linalg.cholesky(M))
    except np.linalg.LinAlgError:
        return None


def _damped_step(H, M, g, lam, max_angle):
    """The damped Gauss-Newton step -(H + l M)^-1 g with the smallest l >= lam whose step
    turns no part by more than ``max_angle`` (radians); returns (step, l).

    A trust region by damping, not by scaling: a step scaled down to the trust region
    keeps the direction of the undamped solve, which near-singular directions (a twist the
    residuals barely see) dominate, so any tiny change of the residuals turned it (issue
    12: 1e-9 m of noise moved average -> obese female hand on belly 2.2 mm mean). Raising
    the damping shortens those directions first, and the step moves continuously with its
    inputs. l is found by bisection in log l on the eigen-decomposition of H in M's metric
    (H + l M = L (A + l I) L^T), so each trial l costs a matrix-vector product."""
    return _damped_steps(H, M, g)(lam, max_angle)


def _damped_steps(H, M, g, Li=False):
    """``_damped_step`` for H, M, g as a function of (lam, max_angle): the decomposition is
    made once, for all the trials of one Gauss-Newton step (they differ in lam only).
    Li: ``_metric_inverse(M)`` if the caller has it."""
    n = len(g)
    Hr = H + 1e-12 * np.eye(n)
    if Li is False:
        Li = _metric_inverse(M)
    if Li is None:
        def step(l):
            d = -np.linalg.solve(Hr + l * M, g)
            return d, float(np.linalg.norm(d[:-3].reshape(-1, 3), axis=1).max())
    else:
        A = Li @ Hr @ Li.T
        w, Q = np.linalg.eigh(0.5 * (A + A.T))
        B = Li.T @ Q                       # step(l) = -B diag(1 / (w + l)) B^T g
        cg = B.T @ g

        def step(l):
            d = -B @ (cg / (w + l))
            return d, float(np.linalg.norm(d[:-3].reshape(-1, 3), axis=1).max())

    def solve(lam, max_angle):
        d, big = step(lam)
        if big <= max_angle:
            return d, lam
        lo, hi = lam, lam
        for _ in range(60):
            hi *= 4.0
            d, big = step(hi)
            if big <= max_angle:
                break
        else:
            return d * (max_angle / big), hi
        for _ in range(45):
            mid = np.sqrt(lo * hi)
            if step(mid)[1] > max_angle:
                lo = mid
            else:
                hi = mid
        d, big = step(hi)
        return (d * min(1.0, max_angle / big) if big > 0 else d), hi

    return solve


#: The deepest a vertex may be inside another part or below the ground in a result (m):
#: the issues' bound. The local contact step prefers its states within it; an animation
#: frame's push-outs stop there (``minimize``, ``push_depth``).
DEPTH_BOUND = 0.002

#: Most intermediate configurations a rigid trial is tested at (``passes_through``); a
#: trial that would need more is rejected as too long for its clearance.
MAX_PATH_SAMPLES = 8
#: Directions to a part's nearest skin more than 120 degrees apart (cosine below this) are
#: on opposite sides of it: a limb's two sides are ~180 degrees apart (a tapering one a
#: little less), while a vertex deep inside near a fold of the skin sees it turn by ~90
#: degrees without crossing anything (a hand vertex 3.4 cm inside the fat male's upper arm
#: near the armpit, arms crossed: 91-96 degrees, measured).
OPPOSITE = -0.5
#: A part crossed where its two skin points (the directions OPPOSITE apart) lie less than
#: this times the vertex's own part's thickness apart is crossed at a feature thinner than
#: half that part (the chin, a lip), which its vertices cross whenever they sink into it;
#: not its middle. Hand on cheek: 7-28 mm apart on the 147 mm head for a 43 mm hand. A
#: round section of thickness t seen at 120 degrees gives t sin 60 degrees = 0.87 t, less
#: a facet where the surface is a polygon: the U-tube's crossings measured 0.8-1.0 t.
OPPOSITE_CHORD = 0.5


def _part_boxes(model, V):
    """Per-part axis-aligned boxes of V's vertices, (p, 2, 3) metres."""
    lay = model.layout
    cache = getattr(model, "_part_order", None)
    if cache is None:
        order = np.argsort(lay.label, kind="stable")
        starts = np.searchsorted(lay.label[order], np.arange(lay.n_parts))
        cache = model._part_order = (order, starts)
    order, starts = cache
    X = V[order]
    return np.stack([np.minimum.reduceat(X, starts, axis=0), np.maximum.reduceat(X, starts, axis=0)], axis=1)


def _lookup(keys_sorted, values, keys):
    """values at ``keys`` (rows of values follow keys_sorted) and a found mask."""
    if not len(keys_sorted):
        return np.zeros((len(keys),) + values.shape[1:]), np.zeros(len(keys), dtype=bool)
    i = np.minimum(np.searchsorted(keys_sorted, keys), len(keys_sorted) - 1)
    found = keys_sorted[i] == keys
    return np.where(found.reshape((-1,) + (1,) * (values.ndim - 1)), values[i], 0.0), found


def _on_caps(model, snap, parts, points):
    """(k,) bool: points (snapshot frame) lying on a closing cap of their part, not its skin."""
    from .mesh import closest_points_on_triangles

    cm, lay = model.collision, model.layout
    out = np.zeros(len(points), dtype=bool)
    for q in np.unique(parts):
        nskin = int(np.count_nonzero(lay.tri_part == q))
        caps = cm._surf_tris[q][nskin:]
        k = np.flatnonzero(parts == q)
        if not len(caps):
            continue
        sv = snap["sv"][q]
        P = np.repeat(points[k], len(caps), axis=0)
        t = np.tile(caps, (len(k), 1))
        d = np.linalg.norm(P - closest_points_on_triangles(P, sv[t[:, 0]], sv[t[:, 1]], sv[t[:, 2]]), axis=1)
        out[k] = d.reshape(len(k), len(caps)).min(axis=1) <= 1e-9
    return out


def passes_through(model, snap, V, Vn, delta, c, Rc, oc, pen, pn):
    """True if the rigid trial V -> Vn (increment ``delta`` about joints ``c``; V is the
    snapshot's configuration moved by (Rc, oc); ``pen``, ``pn`` the penetrations at both ends)
    carries a vertex across the middle of another part.

    A trial is tested at its end, and the repulsion pushes a vertex inside a part towards
    that part's nearest surface: a vertex past the middle is pushed on through. In the
    U-tube the damped step swung one arm through the other (and, over two steps, into it
    and out of its far side), ending 2 mm deep with the impossible contact met. Only a
    part at least as thick as the vertex's own counts: a thinner part's middle is crossed
    by a thicker one's vertices whenever it sinks into it, which leaves the thinner part
    half its thickness inside the thicker one, seen by the thicker part's test. A part's
    thickness h_q is the smallest extent of its oriented box (``CollisionModel.snapshot``).
    Two tests, from the geometry:

    1. *Sides.* A vertex inside a part at two configurations of the trial (start, end,
       the samples below) whose nearest points are on that part's skin and whose directions
       to them, in the part's own frame, are more than 120 degrees apart (``OPPOSITE``) has
       crossed between opposite sides of the part: its middle. Nearest points on a closing
       cap do not count (the body goes on past a cap; a hand deep in the obese female's
       belly turns from her skin to the cap by 111-117 degrees while it moves out).
    2. *Depth along the path*, for a vertex that enters and crosses within one trial: one
       crossing a part of thickness h along a path sampled every h/2 is at least h/4 deep
       at a sample. Each pair of non-adjacent parts that can meet within the trial (boxes
       closer than the sum of their largest vertex displacements D) is sampled along the
       trial's own path (the increment scaled by j/k) at most max(h_a, h_b)/2 apart in
       relative motion (D_a + D_b); a vertex deeper inside a part at a sample than at both
       ends by more than h/4 has passed through. A trial that would need more than
       ``MAX_PATH_SAMPLES`` samples counts as passing through (too long for its
       clearance: the caller retries with more damping).
    """
    from .rigid import part_transforms

    lay = model.layout
    p, n = lay.n_parts, len(V)
    lab = lay.label
    _, _, olo, ohi, _ = snap["obb"]
    h = np.min(ohi - olo, axis=1)
    seen = {"k": np.zeros(0, np.int64), "u": np.zeros((0, 3)), "y": np.zeros((0, 3))}

    def crosses(Vx, px, Rs, os_):
        # a (vertex, part) seen inside on the opposite side of that part's middle before
        keep = h[px.part] >= h[lab[px.vertex]]
        if not keep.any():
            return False
        q = px.part[keep]
        keys = q.astype(np.int64) * n + px.vertex[keep]
        # nearest points and directions in the snapshot's frame of their part
        y = np.einsum("kji,kj->ki", Rs[q], px.nearest[keep] - os_[q])
        u = np.einsum("kji,kj->ki", Rs[q], px.nearest[keep] - Vx[px.vertex[keep]])
        u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
        u_old, found = _lookup(seen["k"], seen["u"], keys)
        flip = np.flatnonzero(found & (np.einsum("ij,ij->i", u, u_old) < OPPOSITE))
        if flip.size:
            y_old, _ = _lookup(seen["k"], seen["y"], keys[flip])
            # only where the part is thick compared with the vertex's own (OPPOSITE_CHORD)
            wide = np.linalg.norm(y[flip] - y_old, axis=1) >= OPPOSITE_CHORD * h[lab[px.vertex[keep][flip]]]
            flip, y_old = flip[wide], y_old[wide]
        if flip.size:
            skin = ~_on_caps(model, snap, q[flip], y[flip]) & ~_on_caps(model, snap, q[flip], y_old)
            if skin.any():
                return True
        new = ~found
        o = np.argsort(np.concatenate([seen["k"], keys[new]]), kind="stable")
        seen["k"] = np.concatenate([seen["k"], keys[new]])[o]
        seen["u"] = np.concatenate([seen["u"], u[new]])[o]
        seen["y"] = np.concatenate([seen["y"], y[new]])[o]
        return False

    R1, o1 = part_transforms(lay, delta[:3 * p].reshape(p, 3), delta[3 * p:], c)
    crosses(V, pen, Rc, oc)
    if crosses(Vn, pn, R1 @ Rc, np.einsum("pij,pj->pi", R1, oc) + o1):
        return True
    moved = np.linalg.norm(Vn - V, axis=1)
    D = np.zeros(p)
    np.maximum.at(D, lab, moved)
    box = _part_boxes(model, V)
    gap = np.maximum(0.0, np.maximum(box[:, None, 0] - box[None, :, 1], box[None, :, 0] - box[:, None, 1])).max(axis=2)
    near = (gap <= D[:, None] + D[None, :]) & ~lay.adjacent & ~np.eye(p, dtype=bool)
    spacing = 0.5 * np.maximum(h[:, None], h[None, :])
    need = np.where(near, np.ceil((D[:, None] + D[None, :]) / np.maximum(spacing, 1e-9)), 1.0)
    k = int(need.max())
    if k <= 1:
        return False
    if k > MAX_PATH_SAMPLES + 1:
        return True
    involved = np.flatnonzero((need > 1).any(axis=1))
    cand = np.isin(lab, involved)

    def by_key(px):
        keys = px.part.astype(np.int64) * n + px.vertex
        o = np.argsort(keys)
        return keys[o], px.depth[o]

    k0, d0 = by_key(pen)
    k1, d1 = by_key(pn)
    for j in range(1, k):
        d = delta * (j / k)
        R, o = part_transforms(lay, d[:3 * p].reshape(p, 3), d[3 * p:], c)
        Rs, os_ = R @ Rc, np.einsum("pij,pj->pi", R, oc) + o
        Vs = np.einsum("nij,nj->ni", R[lab], V) + o[lab]
        ps = model.collision.penetrations(Vs, parts=involved, candidates=cand, snap=snap, transforms=(Rs, os_))
        if not len(ps.vertex):
            continue
        keys = ps.part.astype(np.int64) * n + ps.vertex
        ends = np.maximum(_lookup(k0, d0, keys)[0], _lookup(k1, d1, keys)[0])
        deeper = (ps.depth > ends + 0.25 * h[ps.part]) & (h[ps.part] >= h[lab[ps.vertex]])
        if np.any(deeper) or crosses(Vs, ps, Rs, os_):
            return True
    return False


def _shape_step(model, V, s):
    """The global solve as a search direction: with the frames fixed it ignores how
    frames turn with the surface, so near convergence a full step can raise the
    true shape energy; take the longest of 1, 1/2, 1/4 that lowers it (else none)."""
    sh = model.shape
    e0 = sh.energy(V)
    D = sh.solve(V, s.proximal_weight * s.gamma_shape, anchor=V) - V
    for a in (1.0, 0.5, 0.25):
        X = V + a * D
        if sh.energy(X) < e0:
            return X
    return V


def local_contact_solve(model, V, s, pen=None, heal=None):
    """Non-rigid contact step: soft constraints solved with the shape term, locally.

    A rigid hand on a rounder belly cannot keep all of a thinner source's vertex
    pairs; real flesh gives a little. Each round pulls every kept pair farther than
    (1 - attraction_margin) t, but not farther than t + local_reach, to that
    distance (both vertices move), puts every
    penetrating vertex just outside the surface it is inside (its nearest point plus
    repulsion_margin) and lifts vertices below the ground, with weight
    local_contact_weight, minimising those terms plus E_shape (frames fixed) and a
    small proximal term over the constrained vertices and local_rings rings around
    them; everything else stays put. Vertices constrained in an earlier round keep
    their latest target, so fixing one contact does not undo another.
    Of the input and the rounds' states, returns the one keeping most pairs within t
    among those no deeper than local_max_depth (else among those within 2 mm, else
    the shallowest):
    (V, penetrations of V).
    """
    import scipy.sparse as sp
    from scipy.spatial import cKDTree

    cm = model.collision
    n = len(V)
    pen = cm.penetrations(V) if pen is None else pen

    def kept(V):
        return float(np.mean(model.pair_distances(V) <= model.threshold)) if len(model.pairs) else 1.0

    # a single pose's goal is a contact that touches (touch_depth, below what the rigid
    # steps leave): a state that reaches it outranks a deeper one keeping one more pair
    # (fat male -> thin tall male hand on belly: 0.11 mm with 242 of 242 pairs chosen
    # over 0.0 mm with 241). Animations keep touch_depth = separation_depth, and their
    # ranking as it was (changes there travel through the warm starts, docs/solver.md)
    touch = s.touch_depth if s.touch_depth < s.separation_depth else -1.0

    def rank(V, pen):
        # touching, else no deeper than local_max_depth, else within the 2 mm bound,
        # else the shallowest
        wd = _worst_depth(model, V, pen, s)
        tier = 3 if wd <= touch else 2 if wd <= s.local_max_depth else 1 if wd <= DEPTH_BOUND else 0
        return (tier, kept(V) if tier else 0.0, -wd)

    def heal_alone(V):
        V = model.shape.solve_local(V, heal, s.local_proximal_weight)
        if s.gamma_volume > 0:
            V = _set_volumes(model, V, s)
        return V, cm.penetrations(V)

    if heal is not None and _worst_depth(model, V, pen, s) <= s.separation_depth and kept(V) >= 1.0:
        # nothing to push or pull: the seams are healed alone, as before the step
        V, pen = heal_alone(V)
        heal = None
    # (a state whose seams are still to heal is not returned)
    best = (rank(V, pen), V, pen) if heal is None else ((-1,), V, pen)
    w = s.local_contact_weight
    t = model.threshold * (1.0 - s.attraction_margin)
    # flesh gives a little, not a limb's length: pairs the rigid phase left farther apart
    # than this are not pulled (a heavy source's hands on its belly, seated, would drag
    # a child's belly 10 cm out to meet them)
    reach = model.threshold + s.local_reach
    held = {}   # vertex -> target position of the latest push-out
    planes = {}  # vertex -> {part: (anchor vertex or -1, target, outward normal)} of its push-outs
    through_cap = {}   # vertex -> the two neighbouring parts it went back and forth between
    lay = model.layout
    neighbour = np.zeros((lay.n_parts,) * 2, dtype=bool)
    nb = lay.loop_neighbor >= 0
    neighbour[lay.loop_part[nb], lay.loop_neighbor[nb]] = True
    neighbour |= neighbour.T
    apart = {}  # vertex -> (other part's vertex, target difference) of a crossing's push-out
    rounds = s.local_contact_rounds
    # a crossing of two skins that both give (a heavy seated belly on the thighs) settles
    # over more repair rounds than one hand on a belly, and not monotonically (each round's
    # push-outs move the neighbours into new overlaps): while no state so far is within
    # local_max_depth, up to local_repair_rounds more (fat male -> fat female sitting: best
    # of the first 4 repair rounds 2.1 mm deep, 0.9 mm in the 6th)
    # A single pose goes on while no state touches (within touch_depth): a crossing at the
    # top of a crease settles over the extra rounds too (docs/solver.md, "Crossing vertices
    # that are each other's anchor"); animations keep local_max_depth (their rounds as before)
    enough = 3 if touch >= 0 else 2   # the rank tier a state needs (``rank``: 3 touches, 2 local_max_depth)
    for rnd in range(rounds + 2 * s.local_repair_rounds):
        repair = rnd >= rounds
        if rnd >= rounds + s.local_repair_rounds and best[0][0] >= enough:
            break
        # a contact touches: the rigid push-outs leave up to separation_depth for the flesh
        # to give, these rounds push out what is left deeper than touch_depth (a hand
        # resting on a belly ended 0.2-1.0 mm inside it on 51 of 320 bench cases)
        if _worst_depth(model, V, pen, s) <= s.touch_depth and (repair or kept(V) >= 1.0):
            break   # nothing inside, and (attraction rounds) every pair within t
        rows_i, rows_j, tg, wt = [], [], [], []
        if len(model.pairs) and model.weights["attraction"] > 0:
            d = model.pair_distances(V)
            # attraction rounds pull the pairs beyond (1 - margin) t in; repair rounds
            # only push out, holding the pairs already within t as they are
            sel = d <= model.threshold if repair else (d > t) & (d <= reach)
            if len(pen.vertex):
                # a vertex inside the other part touches it already: push, don't pull
                inside = np.zeros(n, dtype=bool)
                inside[pen.vertex] = True
                sel &= ~(inside[model.pairs[:, 0]] | inside[model.pairs[:, 1]])
            if np.any(sel):
                i, j = model.pairs[sel, 0], model.pairs[sel, 1]
                u = (V[i] - V[j]) / d[sel][:, None]
                rows_i.append(i)
                rows_j.append(j)
                tg.append(V[i] - V[j] if repair else t * u)
                wt.append(np.full(len(i), w))
        if len(pen.vertex):
            v, k, y, nrm = _push_targets(V, pen, s.repulsion_margin)
            # in the repair rounds, two skins crossing (each part inside the other: thighs
            # pressed together seated) are held apart relative to each other: the vertex at
            # its target offset from the other part's vertex nearest its nearest point, so
            # both sides give. Pushed each onto the other's surface as it was, both moved
            # and crossed again every round (fat male -> old heavy male seated hands on
            # knees: 2.1-3.1 mm thigh in thigh over 10 rounds; docs/solver.md, "Crossing
            # skins"). Not in the attraction rounds: there the pairs pull the same flesh
            # (every round: 6 bench cases broke, sitting 2.3-4.0 mm deep or 11-32 % kept)
            lab = model.layout.label
            both = np.zeros((model.layout.n_parts,) * 2, dtype=bool)
            both[lab[pen.vertex], pen.part] = True
            mutual = both[pen.part[k], lab[v]] & repair
            anchor = np.full(len(v), -1, dtype=np.int64)
            for q in np.unique(pen.part[k][mutual]).tolist():
                sel = np.flatnonzero(mutual & (pen.part[k] == q))
                mem = model.layout.members[q]
                _, near = cKDTree(V[mem]).query(pen.nearest[k[sel]])
                anchor[sel] = mem[near]
            # a vertex in a crease of two other parts, pushed out of one, can land in the
            # other: each push-out is kept as a half-space (its target's tangent plane,
            # moving with the anchor vertex of a crossing) and the target is the nearest
            # point outside all of them
            union_trees = {}   # this round's skin trees of two neighbouring parts
            crossing = {}      # this round's crossing push-outs: vertex -> (anchor, push-out (3,))
            for vv, qq, jj, yy, nn in zip(v.tolist(), pen.part[k].tolist(), anchor.tolist(), y, nrm):
                sides = planes.setdefault(vv, {})
                # pushed out of a part through its seam cap, a vertex lands in the neighbour
                # across it and is pushed back through the same cap, round after round (a
                # fingertip at the chest and neck seam, hand on shoulder: 0.2-0.7 mm inside
                # at every round's end): it is inside the two parts' union, whose way out
                # is through their skin, not the cap between them
                across = [o for o, (_, _, m) in sides.items() if o != qq and m @ nn < -0.5]
                pair = through_cap.get(vv)
                if pair is None and any(neighbour[qq, o] for o in across):
                    pair = through_cap[vv] = (qq, next(o for o in across if neighbour[qq, o]))
                if pair is not None and qq in pair:
                    yy, nn = _out_of_union(model, V, vv, *pair, s.repulsion_margin, union_trees)
                    jj = -1
                    for o in pair:
                        sides.pop(o, None)
                # a vertex squeezed between two skins facing each other has no point
                # outside both: the latest push-out wins, as before
                for other in across:
                    sides.pop(other, None)
                sides[qq] = (jj, yy - V[jj] if jj >= 0 else yy, nn)
                if len(sides) > 1:
                    yy = _outside_planes(V[vv], [(V[a] + off if a >= 0 else off, m)
                                                 for a, off, m in sides.values()])
                if jj >= 0:
                    held.pop(vv, None)
                    apart[vv] = (jj, yy - V[jj])
                    crossing[vv] = (jj, yy - V[vv])
                else:
                    apart.pop(vv, None)
                    held[vv] = yy
            if touch >= 0 and crossing:
                _apart_along_normals(model, V, crossing, apart, s.repulsion_margin)
        if apart:
            av = np.fromiter(apart.keys(), dtype=np.int64, count=len(apart))
            rows_i.append(av)
            rows_j.append(np.array([a[0] for a in apart.values()], dtype=np.int64))
            tg.append(np.array([a[1] for a in apart.values()]))
            wt.append(np.full(len(av), w))
        if s.use_ground:
            below = np.flatnonzero(V[:, 2] < model.ground)
            for b in below.tolist():
                y = held.get(b, V[b]).copy()
                y[2] = max(y[2], model.ground + s.repulsion_margin)
                held[b] = y
        if held:
            hv = np.fromiter(held.keys(), dtype=np.int64, count=len(held))
            rows_i.append(hv)
            rows_j.append(np.full(len(hv), -1))
            tg.append(np.array(list(held.values())))
            wt.append(np.full(len(hv), w))
        if not rows_i:
            if heal is not None:
                V, pen = heal_alone(V)
                best = (rank(V, pen), V, pen)
            break
        ri, rj = np.concatenate(rows_i), np.concatenate(rows_j)
        k = len(ri)
        pair = rj >= 0
        r = np.concatenate([np.arange(k), np.flatnonzero(pair)])
        c = np.concatenate([ri, rj[pair]])
        val = np.concatenate([np.ones(k), -np.ones(int(pair.sum()))])
        C = sp.csr_matrix((val, (r, c)), shape=(k, n))
        seeds = np.zeros(n, dtype=bool)
        seeds[ri] = True
        seeds[rj[pair]] = True
        free = model.shape.op.grow(seeds, s.local_rings)
        if heal is not None:
            free |= heal   # the seams the rigid steps turned, healed by the same solve
            heal = None
        before = part_volumes(model.layout, V) if s.gamma_volume > 0 else None
        V = model.shape.solve_local(V, free, s.local_proximal_weight, C, np.concatenate(wt), np.vstack(tg))
        if s.gamma_volume > 0:
            # the flesh that gave gets its part's volume back (the next round fixes what
            # this moves); parts the solve did not touch get back the volume they had
            # before it: their seam caps are made of the touched neighbour's vertices, so
            # the solve changes them too (held at their new volume, the untouched neck of
            # fat male -> teen female sitting grew 0.3 % a round to 2.05 %)
            tris = model.layout.triangles
            touched = np.zeros(model.layout.n_parts, dtype=bool)
            touched[model.layout.label[free]] = True
            target = np.where(touched, model.target_volumes, before)
            # the vertices this round constrains stay where the solve put them: the flesh a
            # contact displaces bulges elsewhere (offsetting them along their normals pushed
            # a pressed belly and thigh back into each other every round)
            # volume_steps Newton steps, as _set_volumes: the first-order step misses what
            # a part's seam cap gets from its neighbour's offsets (one step a round let
            # that neck grow on by 0.1-0.5 % a round; with one step, a round that also
            # healed seams left seated poses 1-2 % off in the healed parts)
            nrm = vertex_normals(V, tris, return_area=True)
            for _ in range(max(s.volume_steps, 1)):
                V = V + volume_correction(model.layout, V, target, tris, normals=nrm,
                                          weights=model.volume_weights, fixed=seeds)
        pen = cm.penetrations(V)
        r = rank(V, pen)
        if r > best[0]:
            best = (r, V, pen)
    if touch >= 0 and best[0][0] < 3:
        best = _polish(model, best, rank, s)
    return best[1], best[2]


#: vertex-only push-outs after the local contact rounds (``_polish``)
POLISH_ROUNDS = 3


def _polish(model, best, rank, s):
    """What the rounds' smooth solves leave inside (a few vertices, a fraction of a mm),
    pushed out vertex by vertex: each just outside the surface it is deepest inside.

    The rounds move a vertex with its rings; where two skins interlock (fingers of clasped
    hands) each round's solve pushes one side out and the other back in, and the vertices
    trade places round after round (average male -> average female hands clasped: 0.21 mm
    after 14 rounds, 3 vertices). Moving only the vertex ends that: it is a sub-millimetre
    bump on a surface already in contact. Single poses only (animation frames keep their
    rounds, docs/solver.md); a state is kept only if it ranks higher.
    (rank, V, penetrations) in and out.
    """
    cm = model.collision
    _, V, pen = best
    for _ in range(POLISH_ROUNDS):
        if not len(pen.vertex) or _worst_depth(model, V, pen, s) <= s.touch_depth:
            break
        v, _, y, _ = _push_targets(V, pen, s.repulsion_margin)
        V = V.copy()
        V[v] = y
        pen = cm.penetrations(V)
        r = rank(V, pen)
        if r > best[0]:
            best = (r, V, pen)
    return best


def heal_seams(model, V_before, V, s, min_angle=np.radians(2.0)):
    """Shape solve (frames of V fixed) over the seams whose parts turned relative to
    each other by more than ``min_angle`` between V_before and V, and ``seam_rings``
    rings around them; everything else stays put. Returns V itself if none did."""
    free = seam_region(model, V_before, V, s, min_angle)
    if free is None:
        return V
    return model.shape.solve_local(V, free, s.local_proximal_weight)


def seam_region(model, V_before, V, s, min_angle=np.radians(2.0)):
    """(n,) bool: the vertices ``heal_seams`` frees (the seams whose parts turned relative
    to each other by more than ``min_angle`` and ``seam_rings`` rings around them), or
    None if no seam turned that much."""
    from .warm_start import part_alignments

    lay = model.layout
    R, _ = part_alignments(lay, V_before, V)
    seeds = np.zeros(lay.n_vertices, dtype=bool)
    for k, loop in enumerate(lay.loops):
        a, b = int(lay.loop_part[k]), int(lay.loop_neighbor[k])
        if b < 0:
            continue
        rel = R[a].T @ R[b]
        if np.arccos(np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0)) > min_angle:
            seeds[loop] = True
    if not seeds.any():
        return None
    return model.shape.op.grow(seeds, s.seam_rings)


#: The outer iterations stop early, after at least this many, once an iterate meets the
#: contact terms (``ContactState.met``): the local contact rounds after the loop take what
#: is left, and the rest of the budget only traded shape energy against contacts already
#: met. An iterate short of them goes on even when the last iteration did not bring more
#: pairs within the threshold: the rounds after the loop start from where it ends, and the
#: full budget kept contacts that an early stop lost (docs/solver.md, "Outer iterations that
#: stop when the contacts are met"). ``tolerance`` = 0 turns every early stop off, this one
#: too: the whole ``max_iterations`` budget runs.
MIN_ITERATIONS = 2
#: met: at least this share of the kept pairs (and of the kept ground vertices) within the
#: threshold, and nothing deeper than DEPTH_BOUND inside another part or below the ground
KEPT_SHARE = 0.95


@dataclass
class ContactState:
    """How an iterate meets the contact terms: kept pairs and kept ground vertices within the
    threshold (of how many), and its worst depth inside another part or below the ground (m)."""

    pairs_within: int
    pairs: int
    ground_within: int
    ground: int
    depth: float

    def met(self):
        return (self.pairs_within >= KEPT_SHARE * self.pairs and self.ground_within >= KEPT_SHARE * self.ground
                and self.depth <= DEPTH_BOUND)


def _contact_state(model, V, pen, s):
    d = model.pair_distances(V)
    g = V[model.ground_vertices, 2] - model.ground
    depth = float(pen.depth.max()) if len(pen.depth) else 0.0
    if s.use_ground:
        depth = max(depth, model.ground - float(V[:, 2].min()))
    return ContactState(int(np.count_nonzero(d <= model.threshold)), len(d),
                        int(np.count_nonzero(g <= model.threshold)), len(g), depth)


def minimize(model, V0, settings, on_iteration=None, progress=None):
    """Returns (V, history of energies, iterations run). progress(k, n): optional, called
    before outer iteration k of at most n; returning True raises ``errors.Cancelled``."""
    s = settings
    V = np.array(V0, dtype=np.float64)
    # the inside test's rays turn with the body: a scene turned about Z gives the same result
    model.collision.set_ray_frame(V)

    def worst(V, pen):
        return _worst_depth(model, V, pen, s)

    def deep_inside(V, pen):
        return bool(len(pen.depth) and pen.depth.max() > s.separation_depth)

    pen = model.collision.penetrations(V)
    history = [model.energies(V, pen)]
    # a deep start (a hand 5 cm inside a heavier belly) needs more rigid steps than one
    # outer iteration gives: untangle first, a fresh surface snapshot per step
    e = history[0]
    for _ in range(s.untangle_steps):
        d = rigid_penetrations(model, V, pen).depth
        if not len(d) or d.max() <= s.untangle_depth:
            break
        V, pen = contact_solve(model, V, s, 1, exact=True, pen=pen)
        e = None
    # the start competes too: a warm animation frame starts close to its solution, and
    # one iteration's rigid steps can leave it worse than it started
    best = (V, model.energies(V, pen) if e is None else e, pen, V)
    best_exact = True   # best's penetrations are those of fresh surfaces (the start's are)
    it = 0
    for it in range(1, s.iterations() + 1):
        if progress is not None and progress(it, s.iterations()):
            raise Cancelled(f"cancelled before iteration {it} of {s.iterations()}")
        X = _shape_step(model, V, s) if s.gamma_shape > 0 else V
        # a few of the paper's local steps (frames refreshed each time) smooth what the
        # global solve (frames fixed) leaves behind; then the volumes are set exactly
        for _ in range(s.local_steps if s.gamma_shape > 0 else 0):
            X = X + s.local_step * (model.shape.desired(X) - X)
        if s.gamma_volume > 0:
            X = _set_volumes(model, X, s)
        last = it == s.iterations()
        V, pen = contact_solve(model, X, s, s.contact_steps, exact=last)
        e = model.energies(V, pen)
        exact = last
        done = False
        if not last and abs(history[-1]["total"] - e["total"]) <= s.tolerance * max(history[-1]["total"], 1e-300):
            pen = model.collision.penetrations(V)   # about to stop: record exact energies
            e = model.energies(V, pen)
            exact = True
        elif not last and s.tolerance > 0 and it >= MIN_ITERATIONS and _contact_state(model, V, pen, s).met():
            # judged on the moved surfaces of the rigid steps' snapshot: stop if fresh ones agree
            pen = model.collision.penetrations(V)
            e = model.energies(V, pen)
            exact = True
            done = _contact_state(model, V, pen, s).met()
        history.append(e)
        if on_iteration is not None:
            on_iteration(it, V, e)
        if e["total"] < best[1]["total"]:
            best = (V, e, pen, X)
            best_exact = exact
        prev = history[-2]["total"]
        if abs(prev - e["total"]) <= s.tolerance * max(prev, 1e-300) or done:
            break
    V, e, pen, X_loop = best   # X_loop: that iteration's state before its rigid steps
    changed = history[-1] is not e
    if changed and not best_exact:
        # an earlier iterate whose penetrations were those of moved surfaces: exact ones
        # (the start's are exact already: a warm frame's start wins on a third of the
        # frames, and asking again cost a fresh query there)
        pen = model.collision.penetrations(V)
    # the push-outs stop at separation_depth inside a part, or deeper where the model says
    # its local contact rounds take the rest (an animation frame: ``PinnedEnergyModel.
    # push_depth``); below the ground always at separation_depth (the body is lifted
    # rigidly, its pinned soles are not reshaped by the local rounds)
    push_depth = max(s.separation_depth, getattr(model, "push_depth", 0.0))
    one_sided = bool(getattr(model, "one_sided_push", False))
    if s.separation_steps:
        # attraction and repulsion balance with a hand a few mm inside a rounder belly;
        # no penetration wins: rigid push-out steps with the attraction off (one step
        # per call: each starts from fresh part surfaces)
        def inside(V, pen):
            # deeper than push_depth inside a part or separation_depth below the ground
            below = s.use_ground and V[:, 2].min() < model.ground - s.separation_depth
            return bool(len(pen.depth) and pen.depth.max() > push_depth) or below

        keep = (worst(V, pen), V, pen)
        for _ in range(s.separation_steps):
            if not inside(V, pen):
                break
            deep = deep_inside(V, pen)
            V, pen = contact_solve(model, V, s, 1, exact=True, attract=not deep,
                                   ground_boost=_ground_scale(s, push_out=True), pen=pen, creases=True,
                                   one_sided=one_sided)
            changed = True
            if worst(V, pen) < keep[0]:
                keep = (worst(V, pen), V, pen)
        # pushing one part out can push it into another: keep the shallowest state
        _, V, pen = keep
    # big rigid turns shear the seams and change small parts' volumes: set them again,
    # then push out whatever that moved inside
    vol = part_volumes(model.layout, V)
    if s.gamma_volume > 0 and np.max(np.abs(vol - model.target_volumes) / np.abs(model.target_volumes)) > 0.01:
        V = _set_volumes(model, V, s)
        pen = model.collision.penetrations(V)
        changed = True
        below = s.use_ground and V[:, 2].min() < model.ground - s.separation_depth
        if s.separation_steps and (below or (len(pen.depth) and pen.depth.max() > push_depth)):
            deep = deep_inside(V, pen)
            V2, pen2 = contact_solve(model, V, s, 1, exact=True, attract=not deep,
                                     ground_boost=_ground_scale(s, push_out=True), pen=pen, creases=True,
                                     one_sided=one_sided)
            if worst(V2, pen2) < worst(V, pen):
                V, pen = V2, pen2
    if s.seam_rings:
        # the rigid steps since the last shape step (the best iteration's, and the final
        # push-outs) ran without a shape step after them: heal the seams they turned (a
        # seated hips part against the belly left a visible shelf; the rigid steps of a
        # warm animation frame's single iteration raised its shape energy 2-4x); the
        # local contact step then pushes out whatever this moves inside
        heal = seam_region(model, X_loop, V, s)
        if heal is not None and not s.local_contact_rounds:
            V2 = model.shape.solve_local(V, heal, s.local_proximal_weight)
            if s.gamma_volume > 0:
                V2 = _set_volumes(model, V2, s)
            V, pen = V2, model.collision.penetrations(V2)
            heal = None
    else:
        heal = None
    if s.local_contact_rounds:
        V, pen = local_contact_solve(model, V, s, pen, heal=heal)
        changed = True
    if changed:
        history.append(model.energies(V, pen))
    return V, history, it
