# SPDX-License-Identifier: GPL-3.0-or-later
"""The main panel's box for a Source of another topology (operators/source_topology.py).
Drawing only."""

from ..operators import source_topology
from ..operators.common import fit_object_of, plural


def _fit_lines(column, summary, whose):
    column.label(text=f"{whose} fit: {summary.get('text', '?')}", icon='ERROR' if summary.get("bad") else 'CHECKMARK')
    for name in summary.get("bad", [])[:3]:
        part = summary.get("parts", {}).get(name, {})
        worst = max(v or 0.0 for v in (part.get("character_mean_mm"), part.get("template_mean_mm")))
        column.label(text=f"  {name}: {worst:.1f} mm mean off", icon='DOT')


def draw_both(layout, context, settings, template):
    """A Source and a Target both of other topologies: the Template's box, with the state of
    each of the two fits and its button (Fit Template › Source, › Target)."""
    from ..operators.fit_store import fit_summary

    source, target = settings.source, settings.target
    box = layout.box()
    box.label(text=f"Source and Target both have other topologies: {len(source.data.vertices)} and "
                   f"{len(target.data.vertices)} vertices", icon='MOD_MESHDEFORM')
    box.prop(settings, "template")
    box.label(text=f"Template '{template.name}' ({plural(len(template.data.vertices), 'vertex', 'vertices')}) "
                   "is fitted onto each; the solver runs on the two fits")
    if settings.running:
        box.progress(factor=settings.progress, type='BAR', text=settings.status or "Working…")
    for role, obj in (("Source", source_topology.fit_object(settings, context.scene)),
                      ("Target", fit_object_of(settings, context.scene))):
        column = box.column(align=True)
        if obj is None:
            column.label(text=f"{role} '{getattr(settings, role.lower()).name}': not fitted yet", icon='INFO')
            column.operator("shape_transfer.fit_template", text=f"Fit Template › {role}",
                            icon='MOD_SHRINKWRAP').role = role.upper()
            continue
        _fit_lines(column, fit_summary(obj), role)
        row = column.row(align=True)
        show = row.operator("shape_transfer.show_fit_error", text=f"Show {role} Fit Error", icon='VPAINT_HLT')
        show.show, show.role = True, role.upper()
        hide = row.operator("shape_transfer.show_fit_error", text="", icon='HIDE_ON')
        hide.show, hide.role = False, role.upper()
        again = row.operator("shape_transfer.fit_template", text=f"Fit {role} Again", icon='FILE_REFRESH')
        again.role, again.force = role.upper(), True


def draw_source_fit(layout, context, settings) -> bool:
    """The Source has a template fit (or a Template is used: ``draw_both``): its box
    (numbers, buttons); True when drawn (the Target's fit box is then not drawn)."""
    template = source_topology.template_of(settings)
    if template is not None:
        draw_both(layout, context, settings, template)
        return True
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
    _fit_lines(column, summary, "Source")
    column.label(text=f"template to Source mean {summary.get('mean_template_mm', float('nan')):.2f} mm; "
                      f"stored in '{obj.name}' (hidden)")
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
    box.label(text="Both of other topologies: pick a Template of a third topology (with the parts)")
    row = box.row(align=True)
    row.prop(settings, "template", text="")
    row.operator("shape_transfer.add_template_body", text="Add Template Body", icon='OUTLINER_OB_ARMATURE')
