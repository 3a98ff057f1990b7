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

import numpy as np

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
                  creases=False):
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
        M = s.motion_weight * motion_hessian(model.layout, V, c)
        # no rotation-translation coupling in the damping: otherwise a large rotation
        # of the whole body undone by a translation looks like a small motion
        M[-3:, :-3] = 0.0
        M[:-3, -3:] = 0.0
        accepted = False
        for _try in range(5):
            delta = -np.linalg.solve(H + lam * M + 1e-12 * np.eye(len(g)), g)
            # trust region: at most max_step_angle per part per step
            big = np.linalg.norm(delta[:-3].reshape(-1, 3), axis=1).max()
            if big > s.max_step_angle:
                delta *= s.max_step_angle / big
            R, o = part_transforms(model.layout, delta[:3 * p].reshape(p, 3), delta[3 * p:], c)
            Rn, on = R @ Rc, np.einsum("pij,pj->pi", R, oc) + o
            lab = model.layout.label
            Vn = np.einsum("nij,nj->ni", R[lab], V) + o[lab]
            pn = cm.penetrations(Vn, snap=snap, transforms=(Rn, on))
            f1 = _contact_value(model, Vn, pn if creases else rigid_penetrations(model, Vn, pn), s,
                                no_attract, ground_boost)
            if f1 + lam * float(delta @ M @ delta) < f0:
                V, pen, Rc, oc, moved = Vn, pn, Rn, on, True
                lam = max(lam * 0.5, 0.05)
                accepted = True
                break
            lam *= 10.0
        if not accepted or f1 < 1e-14:
            break
    if moved and exact:
        pen = cm.penetrations(V)
    return V, pen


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


def local_contact_solve(model, V, s, pen=None):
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

    cm = model.collision
    n = len(V)
    pen = cm.penetrations(V) if pen is None else pen

    def kept(V):
        return float(np.mean(model.pair_distances(V) <= model.threshold)) if len(model.pairs) else 1.0

    def rank(V, pen):
        # no deeper than local_max_depth, else within the 2 mm bound, else the shallowest
        wd = _worst_depth(model, V, pen, s)
        tier = 2 if wd <= s.local_max_depth else 1 if wd <= 0.002 else 0
        return (tier, kept(V) if tier else 0.0, -wd)

    best = (rank(V, pen), V, pen)
    w = s.local_contact_weight
    t = model.threshold * (1.0 - s.attraction_margin)
    # flesh gives a little, not a limb's length: pairs the rigid phase left farther apart
    # than this are not pulled (a heavy source's hands on its belly, seated, would drag
    # a child's belly 10 cm out to meet them)
    reach = model.threshold + s.local_reach
    held = {}   # vertex -> target position of the latest push-out
    rounds = s.local_contact_rounds
    for rnd in range(rounds + s.local_repair_rounds):
        repair = rnd >= rounds
        if _worst_depth(model, V, pen, s) <= s.separation_depth and (repair or kept(V) >= 1.0):
            break   # nothing deep inside, and (attraction rounds) every pair within t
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
            o = np.argsort(-pen.depth, kind="stable")
            v, first = np.unique(pen.vertex[o], return_index=True)
            k = o[first]
            u = pen.nearest[k] - V[v]
            ln = np.linalg.norm(u, axis=1, keepdims=True)
            y = pen.nearest[k] + s.repulsion_margin * u / np.where(ln > 0, ln, 1.0)
            held.update(zip(v.tolist(), y))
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
        V = model.shape.solve_local(V, free, s.local_proximal_weight, C, np.concatenate(wt), np.vstack(tg))
        if s.gamma_volume > 0:
            # the flesh that gave gets its part's volume back (the next round fixes what
            # this moves); parts the solve did not touch keep their current volume (zero
            # offset, unless blended in next to a touched seam)
            tris = model.layout.triangles
            touched = np.zeros(model.layout.n_parts, dtype=bool)
            touched[model.layout.label[free]] = True
            target = np.where(touched, model.target_volumes, part_volumes(model.layout, V))
            # the vertices this round constrains stay where the solve put them: the flesh a
            # contact displaces bulges elsewhere (offsetting them along their normals pushed
            # a pressed belly and thigh back into each other every round)
            V = V + volume_correction(model.layout, V, target, tris,
                                      normals=vertex_normals(V, tris, return_area=True),
                                      weights=model.volume_weights, fixed=seeds)
        pen = cm.penetrations(V)
        r = rank(V, pen)
        if r > best[0]:
            best = (r, V, pen)
    return best[1], best[2]


def heal_seams(model, V_before, V, s, min_angle=np.radians(2.0)):
    """Shape solve (frames of V fixed) over the seams whose parts turned relative to
    each other by more than ``min_angle`` between V_before and V, and ``seam_rings``
    rings around them; everything else stays put. Returns V itself if none did."""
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
        return V
    free = model.shape.op.grow(seeds, s.seam_rings)
    return model.shape.solve_local(V, free, s.local_proximal_weight)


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
        if not last and abs(history[-1]["total"] - e["total"]) <= s.tolerance * max(history[-1]["total"], 1e-300):
            pen = model.collision.penetrations(V)   # about to stop: record exact energies
            e = model.energies(V, pen)
        history.append(e)
        if on_iteration is not None:
            on_iteration(it, V, e)
        if e["total"] < best[1]["total"]:
            best = (V, e, pen, X)
        prev = history[-2]["total"]
        if abs(prev - e["total"]) <= s.tolerance * max(prev, 1e-300):
            break
    V, e, pen, X_loop = best   # X_loop: that iteration's state before its rigid steps
    changed = history[-1] is not e
    if changed:
        pen = model.collision.penetrations(V)  # an earlier iterate: exact penetrations
    if s.separation_steps:
        # attraction and repulsion balance with a hand a few mm inside a rounder belly;
        # no penetration wins: rigid push-out steps with the attraction off (one step
        # per call: each starts from fresh part surfaces)
        def inside(V, pen):
            # deeper than separation_depth inside a part or below the ground
            below = s.use_ground and V[:, 2].min() < model.ground - s.separation_depth
            return deep_inside(V, pen) or below

        keep = (worst(V, pen), V, pen)
        for _ in range(s.separation_steps):
            if not inside(V, pen):
                break
            deep = deep_inside(V, pen)
            V, pen = contact_solve(model, V, s, 1, exact=True, attract=not deep,
                                   ground_boost=_ground_scale(s, push_out=True), pen=pen, creases=True)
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
        if s.separation_steps and worst(V, pen) > s.separation_depth:
            deep = deep_inside(V, pen)
            V2, pen2 = contact_solve(model, V, s, 1, exact=True, attract=not deep,
                                     ground_boost=_ground_scale(s, push_out=True), pen=pen, creases=True)
            if worst(V2, pen2) < worst(V, pen):
                V, pen = V2, pen2
    if s.seam_rings:
        # the rigid steps since the last shape step (the best iteration's, and the final
        # push-outs) ran without a shape step after them: heal the seams they turned (a
        # seated hips part against the belly left a visible shelf; the rigid steps of a
        # warm animation frame's single iteration raised its shape energy 2-4x); the
        # local contact step then pushes out whatever this moves inside
        V2 = heal_seams(model, X_loop, V, s)
        if V2 is not V:
            if s.gamma_volume > 0:
                V2 = _set_volumes(model, V2, s)
            V, pen = V2, model.collision.penetrations(V2)
    if s.local_contact_rounds:
        V, pen = local_contact_solve(model, V, s, pen)
        changed = True
    if changed:
        history.append(model.energies(V, pen))
    return V, history, it
