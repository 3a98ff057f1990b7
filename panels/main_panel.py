# SPDX-License-Identifier: GPL-3.0-or-later
"""The sidebar panels (3D View › Sidebar › Shape Transfer). Drawing only: every
action is an operator, every value a scene property; nothing heavy runs in draw()."""

import bpy

from ..operators.check_inputs import CST_OT_check_inputs
from ..operators.common import fit_object_of, input_problems, plural, target_has_other_topology
from ..operators.fit_store import far_line
from ..operators.energy_plot import term_colours


class _Sidebar:
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Shape Transfer"


def _colour_name(rgb):
    names = {"white": (0.95, 0.95, 0.95), "blue": (0.3, 0.6, 1.0), "green": (0.3, 0.85, 0.35),
             "red": (1.0, 0.3, 0.25), "orange": (1.0, 0.75, 0.15), "violet": (0.85, 0.4, 0.95),
             "cyan": (0.3, 0.9, 0.9)}
    return min(names, key=lambda n: sum((a - b) ** 2 for a, b in zip(names[n], rgb)))


def _draw_list(layout, context, list_class, data, prop, active_prop, rows=4):
    """A UI list; without a region (headless drawing, where template_list would crash)
    the same rows are drawn by the list's own draw_item, one after another."""
    if context.region is not None:
        layout.template_list(list_class.__name__, "", data, prop, data, active_prop, rows=rows)
        return
    column = layout.column(align=True)
    for index, item in enumerate(getattr(data, prop)):
        list_class.draw_item(None, context, column, data, item, 0, data, active_prop, index)


class CST_PT_main(_Sidebar, bpy.types.Panel):
    bl_label = "Contact Shape Transfer"
    bl_idname = "CST_PT_main"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.shape_transfer
        column = layout.column(align=True)
        column.prop(settings, "source")
        column.prop(settings, "posed_source")
        column.prop(settings, "target")
        problems = input_problems(settings)
        if problems:
            for problem in problems:
                layout.label(text=problem, icon='ERROR')
        elif not target_has_other_topology(settings):
            layout.label(text=f"{plural(len(settings.source.data.vertices), 'vertex', 'vertices')} each",
                         icon='CHECKMARK')
        if target_has_other_topology(settings):
            from .source_fit import draw_source_fit, draw_source_offer

            if not draw_source_fit(layout, context, settings):   # a Source of another topology
                _draw_fit(layout, context, settings)
                draw_source_offer(layout, context, settings)
        row = layout.row(align=True)
        row.operator(CST_OT_check_inputs.bl_idname)
        row.operator("shape_transfer.add_demo_characters", icon='OUTLINER_OB_ARMATURE')
        layout.operator("shape_transfer.load_motion", icon='ARMATURE_DATA')


def _draw_fit(layout, context, settings):
    """The Target has another topology: its template fit (numbers, buttons)."""
    from ..operators.fit_store import fit_summary

    box = layout.box()
    target, source = settings.target, settings.source
    box.label(text=f"Target '{target.name}' has another topology: {len(target.data.vertices)} vertices, "
                   f"Source {len(source.data.vertices)}", icon='MOD_MESHDEFORM')
    obj = fit_object_of(settings, context.scene)
    if settings.running:
        box.progress(factor=settings.progress, type='BAR', text=settings.status or "Working…")
    if obj is None:
        box.label(text="Fit the Source's mesh onto it (once; about a minute)")
        box.operator("shape_transfer.fit_template", icon='MOD_SHRINKWRAP')
        return
    summary = fit_summary(obj)
    column = box.column(align=True)
    column.label(text=f"Fit: {summary.get('text', '?')}", icon='ERROR' if summary.get("bad") else 'CHECKMARK')
    column.label(text=f"{far_line(int(summary.get('far_vertices', 0)))}; stored in '{obj.name}' (hidden)")
    for name in summary.get("bad", [])[:3]:
        part = summary.get("parts", {}).get(name, {})
        worst = max(v or 0.0 for v in (part.get("character_mean_mm"), part.get("template_mean_mm")))
        column.label(text=f"  {name}: {worst:.1f} mm mean off", icon='DOT')
    row = box.row(align=True)
    row.operator("shape_transfer.show_fit_error", icon='VPAINT_HLT').show = True
    row.operator("shape_transfer.show_fit_error", text="", icon='HIDE_ON').show = False
    row.operator("shape_transfer.fit_template", text="Fit Again", icon='FILE_REFRESH').force = True


class CST_UL_parts(bpy.types.UIList):
    """Vertex groups of the Source; the checkbox makes a group a body part."""

    def draw_item(self, _context, layout, data, item, _icon, _active_data, _active_prop, _index=0, _flt_flag=0):
        row = layout.row(align=True)
        row.prop(item, "use", text="")
        root = item.name == data.root_part
        row.label(text=item.name, icon='PIVOT_CURSOR' if root else 'GROUP_VERTEX')
        row.label(text=str(item.vertex_count))


class CST_PT_segmentation(_Sidebar, bpy.types.Panel):
    bl_label = "Segmentation"
    bl_idname = "CST_PT_segmentation"
    bl_parent_id = "CST_PT_main"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.shape_transfer
        row = layout.row(align=True)
        row.prop(settings, "segmentation_preset", text="")
        row.operator("shape_transfer.segment_from_armature", text="From Armature", icon='ARMATURE_DATA')
        layout.operator("shape_transfer.detect_parts", icon='GROUP_VERTEX')
        if len(settings.parts):
            _draw_list(layout, context, CST_UL_parts, settings, "parts", "parts_index")
            chosen = sum(1 for item in settings.parts if item.use)
            layout.label(text=f"{chosen} of {plural(len(settings.parts), 'vertex group')} "
                              f"{'is a part' if chosen == 1 else 'are parts'}")
        layout.prop_search(settings, "root_part", settings, "parts", icon='PIVOT_CURSOR')
        row = layout.row(align=True)
        row.operator("shape_transfer.validate_segmentation", icon='VIEWZOOM')
        row.operator("shape_transfer.select_offending_vertices", text="Select Offending", icon='RESTRICT_SELECT_OFF')
        if settings.validation:
            box = layout.box()
            for line in settings.validation.split("\n"):
                box.label(text=line, icon='ERROR')
        elif settings.validation_ok:
            layout.label(text="Segmentation valid", icon='CHECKMARK')


def contact_cause(item):
    """(short label, sentence) of a contact group's cause. Ground groups are their own
    kind: kept by default, whether or not the feet touch the ground in the standard pose
    (their stored cause is then 'SHAPE', which for part pairs means dropped by default)."""
    if item.part_b == "ground":
        return "Ground", "touches the ground (kept by default)"
    if item.driver == 'POSE':
        return "Pose", "appears with the pose (kept by default)"
    return "Shape", "exists in the standard pose: shape-driven (dropped by default)"


class CST_UL_contacts(bpy.types.UIList):
    """Contact groups of the posed source; the checkbox keeps a group in the next transfer."""

    def draw_item(self, _context, layout, _data, item, _icon, _active_data, _active_prop, _index=0, _flt_flag=0):
        row = layout.row(align=True)
        row.prop(item, "keep", text="")
        row.label(text=item.name, icon='SNAP_FACE' if item.part_b != "ground" else 'SNAP_GRID')
        row.label(text=plural(item.pair_count, "pair"))
        frames = (str(item.frame_start) if item.frame_start == item.frame_end
                  else f"{item.frame_start}-{item.frame_end}")
        row.label(text=frames)
        row.label(text=contact_cause(item)[0])


class CST_PT_contacts(_Sidebar, bpy.types.Panel):
    bl_label = "Contacts"
    bl_idname = "CST_PT_contacts"
    bl_parent_id = "CST_PT_main"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.shape_transfer
        row = layout.row(align=True)
        row.operator("shape_transfer.detect_contacts", text="Detect: Current Frame").scope = 'CURRENT'
        row.operator("shape_transfer.detect_contacts", text="Frame Range").scope = 'RANGE'
        if settings.running:  # a detection over the range (or a bake): the same bar as the Transfer panel
            layout.progress(factor=settings.progress, type='BAR', text=settings.status or "Working…")
        if not len(settings.contacts):
            layout.label(text="No contacts listed: the transfer uses the defaults", icon='INFO')
            return
        layout.label(text=f"Detected on {settings.contacts_scope}")
        _draw_list(layout, context, CST_UL_contacts, settings, "contacts", "contacts_index")
        kept = sum(1 for item in settings.contacts if item.keep)
        layout.label(text=f"{kept} of {plural(len(settings.contacts), 'group')} kept")
        if 0 <= settings.contacts_index < len(settings.contacts):
            item = settings.contacts[settings.contacts_index]
            layout.label(text=f"{item.name}: {plural(item.pair_count, 'pair')}, {contact_cause(item)[1]}")
        row = layout.row(align=True)
        row.operator("shape_transfer.show_contacts", text="Show Kept").which = 'KEPT'
        row.operator("shape_transfer.show_contacts", text="Show Active").which = 'ACTIVE'


class CST_PT_settings(_Sidebar, bpy.types.Panel):
    bl_label = "Settings"
    bl_idname = "CST_PT_settings"
    bl_parent_id = "CST_PT_main"
    bl_options = {'DEFAULT_CLOSED'}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        settings = context.scene.shape_transfer
        column = layout.column(heading="Weights", align=True)
        for name in ("weight_shape", "weight_volume", "weight_repulsion", "weight_attraction",
                     "weight_ground_repulsion", "weight_ground_attraction"):
            column.prop(settings, name)
        column = layout.column(align=True)
        column.prop(settings, "contact_threshold")
        column.prop(settings, "resting_contacts")
        column.prop(settings, "ground_height")
        column.prop(settings, "max_height_ratio")
        column = layout.column(align=True)
        column.prop(settings, "minimizer")
        column.prop(settings, "iterations")
        column.prop(settings, "warm_iterations")
        column.prop(settings, "tolerance")
        if settings.minimizer == 'paper':
            column.prop(settings, "step")
        column = layout.column(align=True)
        column.prop(settings, "filter_strength")
        column.prop(settings, "scale_root_motion")
        column.prop(settings, "use_rigs")
        column.prop(settings, "use_scene_range")
        sub = column.column(align=True)
        sub.enabled = not settings.use_scene_range
        sub.prop(settings, "frame_start")
        sub.prop(settings, "frame_end")


class CST_PT_run(_Sidebar, bpy.types.Panel):
    bl_label = "Transfer"
    bl_idname = "CST_PT_run"
    bl_parent_id = "CST_PT_main"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.shape_transfer
        scene = context.scene
        if settings.running:
            layout.progress(factor=settings.progress, type='BAR', text=settings.status or "Working…")
            layout.label(text="Esc cancels (solved frames are kept)", icon='CANCEL')
            return
        column = layout.column(align=True)
        column.operator("shape_transfer.transfer_pose", icon='POSE_HLT')
        column.label(text=f"Current frame {scene.frame_current} → a new result object")
        column = layout.column(align=True)
        column.operator("shape_transfer.bake_animation", icon='RENDER_ANIMATION')
        start, end = ((scene.frame_start, scene.frame_end) if settings.use_scene_range
                      else (settings.frame_start, settings.frame_end))
        text = (f"Frames {start}-{end} → one shape key per frame" if end >= start
                else f"Empty frame range: End {end} is before Start {start}")
        column.label(text=text, icon='NONE' if end >= start else 'ERROR')


class CST_PT_report(_Sidebar, bpy.types.Panel):
    bl_label = "Last Run"
    bl_idname = "CST_PT_report"
    bl_parent_id = "CST_PT_main"

    @classmethod
    def poll(cls, context):
        settings = getattr(context.scene, "shape_transfer", None)
        return settings is not None and bool(settings.report_lines)

    def draw(self, context):
        layout = self.layout
        settings = context.scene.shape_transfer
        box = layout.box()
        for line in settings.report_lines.split("\n"):
            box.label(text=line)
        if settings.report_result is not None:
            layout.prop(settings, "report_result")
            row = layout.row(align=True)
            row.operator("shape_transfer.show_problems", icon='VPAINT_HLT').show = True
            row.operator("shape_transfer.show_problems", text="", icon='MATERIAL').show = False
            column = layout.column(align=True)
            column.label(text="red: inside another part (full at 10 mm)")
            column.label(text="green: contact kept, orange: contact lost")
            if len(settings.report_result.get("cst_frames", [])) > 1:
                column.label(text="(worst over the evaluated frames)")
        plot = settings.report_plot
        if plot is not None:
            terms = list(plot.get("cst_terms", []))
            column = layout.column(align=True)
            column.label(text=f"Energy plot (log scale over iterations, frame {plot.get('cst_frame', '?')}):")
            for name, rgb in term_colours(terms).items():
                column.label(text=f"{_colour_name(rgb)}: {name}")
            layout.operator("shape_transfer.open_energy_plot", icon='IMAGE_DATA')


classes = (CST_PT_main, CST_UL_parts, CST_PT_segmentation, CST_UL_contacts, CST_PT_contacts,
           CST_PT_settings, CST_PT_run, CST_PT_report)
