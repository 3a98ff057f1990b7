# SPDX-License-Identifier: GPL-3.0-or-later
"""A source of another topology (issue #13, item 5): a fitted template stands in for it.

The solver needs Source, Posed Source and Target in one topology. When the source
character has a mesh of its own (another base mesh, a scan), the template (a mesh of
the solver's topology with its part labels, e.g. the shipped MakeHuman body) is:

1. fitted onto the source's rest mesh (``template_fit.fit_template``): the fitted
   template is the source's shape in the solver's topology (the solver's Source);
2. bound to the source's surface (``binding.bind`` the other way round: each template
   vertex bound to its nearest source triangle, barycentric weights and a local-frame
   offset; the source's vertices carry the part labels the fit gave them);
3. driven by every posed frame of the source (``drive``): the binding evaluated on the
   posed source mesh gives the posed template (the solver's Posed Source).

Then ``core.transfer_pose`` / ``transfer_animation`` solve on the template as for any
source of the solver's topology; a target of another topology is driven from the
solved template by its own binding (``binding``, ``settle``). Units: metres, Z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import binding as _binding
from .template_fit import FitResult, FitSettings, fit_template


@dataclass
class FittedSource:
    """template_rest: (n, 3) the fitted template (the solver's Source rest); binding:
    the template's vertices bound to the source's surface; source_labels: (m,) part
    id per source vertex (from the fit); fit: the FitResult (stages, times)."""

    template_rest: np.ndarray
    binding: _binding.Binding
    source_labels: np.ndarray
    fit: FitResult

    @property
    def source_vertex_count(self) -> int:
        return len(self.binding.template_rest)


def fit_source(template_rest, template_polygons, template_labels, source_rest, source_polygons,
               settings: FitSettings | None = None, max_distance: float = 0.03, matrix=None,
               **fit_options) -> FittedSource:
    """Fit the template (n vertices, polygons, (n,) part labels) onto the source's rest
    mesh (m vertices, its polygons) and bind the fitted template to the source's
    surface. ``fit_options``: the landmarks and hooks of ``fit_template`` (``progress``).
    Raises ``template_fit.FitError`` for bad input.

    The fit runs on the given (world, Z up) coordinates. ``matrix`` (4x4, the source
    object's world matrix): the binding and ``template_rest`` are then in the source's
    **local** space (``max_distance`` stays world metres), so that a moved, turned or
    scaled source keeps its fit; ``drive`` then takes local posed vertices."""
    fit = fit_template(template_rest, template_polygons, template_labels, source_rest, source_polygons,
                       settings=settings, **fit_options)
    template, rest, far = fit.vertices, np.asarray(source_rest, dtype=np.float64), max_distance
    if matrix is not None:
        M = np.asarray(matrix, dtype=np.float64)
        inverse = np.linalg.inv(M)
        template = template @ inverse[:3, :3].T + inverse[:3, 3]
        rest = rest @ inverse[:3, :3].T + inverse[:3, 3]
        far = max_distance / max(float(np.cbrt(abs(np.linalg.det(M[:3, :3])))), 1e-9)
    b = _binding.bind(template, rest, source_polygons, fit.character_labels, max_distance=far)
    return FittedSource(template_rest=template, binding=b, source_labels=fit.character_labels, fit=fit)


def drive(fitted: FittedSource, source_posed) -> np.ndarray:
    """The posed template for posed source vertices: (m, 3) -> (n, 3), or frames
    (f, m, 3) -> (f, n, 3). Raises ``binding.BindingError`` when the vertex count is not
    the source's."""
    P = np.asarray(source_posed, dtype=np.float64)
    m = fitted.source_vertex_count
    if P.ndim not in (2, 3) or P.shape[-2:] != (m, 3):
        raise _binding.BindingError(f"the source has {m} vertices; posed source of shape {P.shape} "
                                    f"(expected ({m}, 3) or (frames, {m}, 3))")
    if P.ndim == 2:
        return _binding.evaluate(fitted.binding, P)
    return np.stack([_binding.evaluate(fitted.binding, f) for f in P])
