# SPDX-License-Identifier: GPL-3.0-or-later
"""The energy plot of a run (like the paper's Fig. 5b) as a packed image datablock.

Each term's energy is drawn over the iterations on a logarithmic axis, one colour
per term (``TERM_COLOURS``; the panel prints the legend, images carry no text).
Grid lines mark each power of ten. The image is packed so it survives saving.
"""

from __future__ import annotations

import bpy
import numpy as np

from .common import settings_of

PLOT_NAME = "Shape Transfer Energies"
#: RGB per energy term name (terms not listed get the fallback colours in order).
TERM_COLOURS = {
    "total": (0.95, 0.95, 0.95),
    "shape": (0.30, 0.60, 1.00),
    "volume": (0.30, 0.85, 0.35),
    "repulsion": (1.00, 0.30, 0.25),
    "attraction": (1.00, 0.75, 0.15),
    "ground_repulsion": (0.85, 0.40, 0.95),
    "ground_attraction": (0.30, 0.90, 0.90),
}
_FALLBACK = ((0.7, 0.7, 0.4), (0.6, 0.4, 0.3), (0.4, 0.6, 0.6), (0.8, 0.5, 0.7))
_BACKGROUND = (0.09, 0.09, 0.10)
_GRID = (0.22, 0.22, 0.24)


def term_colours(names):
    """name -> RGB for the given term names (stable: listed terms keep their colour)."""
    out, spare = {}, iter(_FALLBACK * 4)
    for name in names:
        out[name] = TERM_COLOURS.get(name) or next(spare)
    return out


def energy_series(energies):
    """Normalise the core's per-term energies into {term: (k,) float array}.

    Accepts a mapping term -> sequence, or a sequence of per-iteration mappings.
    """
    if isinstance(energies, dict):
        return {str(k): np.asarray(v, dtype=np.float64).ravel() for k, v in energies.items()}
    rows = list(energies)
    names = []
    for row in rows:
        names += [k for k in row if k not in names]
    return {k: np.array([float(row.get(k, np.nan)) for row in rows]) for k in names}


def render(series, width=512, height=256, margin=8):
    """RGBA float32 pixels (height, width, 4), row 0 at the bottom (Blender's order)."""
    img = np.empty((height, width, 4), dtype=np.float32)
    img[..., :3] = _BACKGROUND
    img[..., 3] = 1.0
    values = np.concatenate([v[np.isfinite(v) & (v > 0)] for v in series.values()] or [np.zeros(0)])
    if not len(values):
        return img
    lo, hi = np.floor(np.log10(values.min())), np.ceil(np.log10(values.max()))
    hi = max(hi, lo + 1)
    length = max(len(v) for v in series.values())
    x_span, y_span = width - 2 * margin - 1, height - 2 * margin - 1

    def to_y(v):
        return margin + (np.log10(v) - lo) / (hi - lo) * y_span

    for decade in np.arange(lo, hi + 1):
        row = int(round(to_y(10.0 ** decade)))
        img[row, margin:width - margin, :3] = _GRID
    for name, colour in term_colours(series).items():
        v = series[name]
        keep = np.isfinite(v) & (v > 0)
        if keep.sum() == 0:
            continue
        x = margin + np.flatnonzero(keep) / max(length - 1, 1) * x_span
        y = to_y(v[keep])
        if len(x) == 1:
            x, y = np.array([x[0], x[0] + 2]), np.array([y[0], y[0]])
        # Dense samples along each segment, drawn two pixels thick.
        steps = np.maximum(np.ceil(np.hypot(np.diff(x), np.diff(y))).astype(int), 1)
        t = np.concatenate([np.arange(s) / s for s in steps] + [[1.0]])
        seg = np.concatenate([np.full(s, i) for i, s in enumerate(steps)] + [[len(steps) - 1]])
        px = x[seg] + (x[seg + 1] - x[seg]) * t
        py = y[seg] + (y[seg + 1] - y[seg]) * t
        for dy in (0, 1):
            cols = np.clip(np.round(px).astype(int), 0, width - 1)
            rows = np.clip(np.round(py).astype(int) + dy, 0, height - 1)
            img[rows, cols, :3] = colour
    return img


def write_plot(energies, name=PLOT_NAME, width=512, height=256):
    """Create or replace the plot image; returns the packed ``bpy.types.Image``."""
    series = energy_series(energies)
    pixels = render(series, width, height)
    image = bpy.data.images.get(name)
    if image is not None and tuple(image.size) != (width, height):
        bpy.data.images.remove(image)
        image = None
    if image is None:
        image = bpy.data.images.new(name, width, height, alpha=True)
    image.pixels.foreach_set(pixels.ravel())
    image.pack()  # a generated image would come back blank after saving
    image["cst_terms"] = list(series)
    return image


class CST_OT_open_energy_plot(bpy.types.Operator):
    """Show the energy plot of the last run in an Image Editor (a new window when none is open)"""

    bl_idname = "shape_transfer.open_energy_plot"
    bl_label = "Open Energy Plot"
    # Changes only what an editor shows, not data: no undo step.
    bl_options = {'REGISTER'}

    @classmethod
    def poll(cls, context):
        settings = settings_of(context)
        if settings is None or settings.report_plot is None:
            cls.poll_message_set("Run a transfer first: it makes the plot")
            return False
        if context.window is None or context.screen is None:
            cls.poll_message_set("Needs a window")
            return False
        return True

    def execute(self, context):
        image = settings_of(context).report_plot
        for area in context.screen.areas:
            if area.type == 'IMAGE_EDITOR':
                area.spaces.active.image = image
                self.report({'INFO'}, f"Showing '{image.name}' in the Image Editor")
                return {'FINISHED'}
        windows = set(context.window_manager.windows[:])
        try:
            bpy.ops.wm.window_new()
        except RuntimeError:
            pass
        new = [w for w in context.window_manager.windows if w not in windows]
        if not new:
            self.report({'WARNING'}, f"No new window could be opened: show image '{image.name}' "
                                     "in any Image Editor")
            return {'CANCELLED'}
        area = max(new[0].screen.areas, key=lambda a: a.width * a.height)
        area.type = 'IMAGE_EDITOR'
        area.spaces.active.image = image
        return {'FINISHED'}


classes = (CST_OT_open_energy_plot,)
