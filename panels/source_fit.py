# SPDX-License-Identifier: GPL-3.0-or-later
"""The main panel's box for a Source of another topology (operators/source_topology.py).
Drawing only."""

from ..operators import source_topology
from ..operators.common import fit_object_of, plural


def draw_source_fit(layout, context, settings) -> bool:
    """The Source has a template fit: its box (numbers, buttons); True when drawn (the
    Target's fit box is then not drawn)."""
    obj = source_topology.fit_object(settings, context.scene)
    if obj is None:
        return False
    from ..operators.fit_store import fit_summary

    source = settings.source
    box = layout.box()
    box.label(text=f"Source '{source.name}' has another topology: {len(source.data.vertices)} vertices, "
                   f"template {len(obj.data.vertices)}", icon='MOD_MESHDEFORM')
    if settings.running:
        box.progress(factor=settings.progress, type='BAR', text=settings.status or "Working…")
    summary = fit_summary(obj)
    column = box.column(align=True)
    column.label(text=f"Source fit: {summary.get('text', '?')}",
                 icon='ERROR' if summary.get("bad") else 'CHECKMARK')
    column.label(text=f"template to Source mean {summary.get('mean_template_mm', float('nan')):.2f} mm; "
                      f"stored in '{obj.name}' (hidden)")
    for name in summary.get("bad", [])[:3]:
        part = summary.get("parts", {}).get(name, {})
        worst = max(v or 0.0 for v in (part.get("character_mean_mm"), part.get("template_mean_mm")))
        column.label(text=f"  {name}: {worst:.1f} mm mean off", icon='DOT')
    row = box.row(align=True)
    show = row.operator("shape_transfer.show_fit_error", icon='VPAINT_HLT')
    show.show, show.role = True, 'SOURCE'
    hide = row.operator("shape_transfer.show_fit_error", text="", icon='HIDE_ON')
    hide.show, hide.role = False, 'SOURCE'
    op = row.operator("shape_transfer.fit_template", text="Fit Source Again", icon='FILE_REFRESH')
    op.role, op.force = 'SOURCE', True
    return True


def draw_source_offer(layout, context, settings):
    """No fit yet: offer the fit the other way (the Source is the character of another topology)."""
    if fit_object_of(settings, context.scene) is not None:
        return
    box = layout.box()
    box.label(text=f"Or the Source has another topology ({plural(len(settings.source.data.vertices), 'vertex', 'vertices')}):",
              icon='INFO')
    box.label(text=f"fit the Target '{settings.target.name}' (its part vertex groups) onto it")
    box.operator("shape_transfer.fit_template", text="Fit Template › Source", icon='MOD_SHRINKWRAP').role = 'SOURCE'
