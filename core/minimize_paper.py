# SPDX-License-Identifier: GPL-3.0-or-later
"""The paper's alternation (section 5), the reference minimizer.

Each iteration: (1) move every vertex by eps * (gS * ds + gV * dv), where ds points
to the desired position d(v) (Eq. 2) and dv is the normal scaled so that a full
step would close the part's volume gap (divergence theorem: a normal offset s
changes the volume by s * area), (2) one gradient-descent step on the part
rotations and the root translation for the contact energy (Eq. 8). The paper
uses automatic differentiation; the gradient here is analytic, with the step
1 / ||J||^2 (the inverse of the gradient's Lipschitz bound, so a step never
overshoots the linearised energy). Stop when the total energy changes by less
than ``tolerance`` relative to the previous iteration.
"""

import numpy as np

from .errors import Cancelled
from .volume import volume_correction


def minimize(model, V0, settings, on_iteration=None, progress=None):
    """Returns (V, history of energies, iterations run). progress(k, n): optional, called
    before iteration k of at most n; returning True raises ``errors.Cancelled``."""
    s = settings
    V = np.array(V0, dtype=np.float64)
    history = [model.energies(V)]
    it = 0
    for it in range(1, s.iterations() + 1):
        if progress is not None and progress(it, s.iterations()):
            raise Cancelled(f"cancelled before iteration {it} of {s.iterations()}")
        ds = model.shape.desired(V) - V
        dv = volume_correction(model.layout, V, model.target_volumes, model.layout.triangles)
        V = V + s.epsilon * (s.gamma_shape * ds + s.gamma_volume * dv)
        pen = model.collision.penetrations(V)
        r, J, c = model.contact_residuals(V, pen)
        if len(r):
            g = J.T @ r
            lip = np.linalg.norm(J, 2) ** 2
            if lip > 0:
                V = model.apply_increment(V, -g / lip, c)
        e = model.energies(V)
        history.append(e)
        if on_iteration is not None:
            on_iteration(it, V, e)
        prev = history[-2]["total"]
        if abs(prev - e["total"]) <= s.tolerance * max(prev, 1e-300):
            break
    return V, history, it
