# SPDX-License-Identifier: GPL-3.0-or-later
"""Scene-level settings of the add-on, stored in the .blend (``scene.shape_transfer``).

Objects to read, the segmentation (which vertex groups are parts, the root),
the detected contact groups with the user's keep choices, the solver settings,
the progress of a running bake and the report of the last run.
"""

import bpy


def _is_mesh(_self, obj):
    return obj.type == 'MESH'


def _clear_validation(self, _context):
    # Any edit of the segmentation makes the last validation stale.
    settings = self.id_data.shape_transfer
    settings.validation = ""
    settings.validation_ok = False


class CST_PartItem(bpy.types.PropertyGroup):
    """One vertex group of the source; ``use`` makes it a body part."""

    # ``name`` (inherited) is the vertex group's name.
    use: bpy.props.BoolProperty(
        name="Part", default=True, update=_clear_validation,
        description="Use this vertex group as a body part (each vertex must be in exactly one part)")
    vertex_count: bpy.props.IntProperty(name="Vertices", description="Vertices in this group", min=0)


class CST_ContactItem(bpy.types.PropertyGroup):
    """One contact group found in the posed source, and whether the next transfer keeps it."""

    # ``name`` (inherited) is the label "part A – part B".
    part_a: bpy.props.StringProperty(name="Part A")
    part_b: bpy.props.StringProperty(name="Part B")
    pair_count: bpy.props.IntProperty(name="Pairs", description="Vertex pairs in contact", min=0)
    frame_start: bpy.props.IntProperty(name="First Frame")
    frame_end: bpy.props.IntProperty(name="Last Frame")
    driver: bpy.props.EnumProperty(
        name="Cause",
        items=(
            ('POSE', "Pose", "The contact appears with the pose (e.g. a hand on the belly)"),
            ('SHAPE', "Shape", "The contact exists already in the standard pose "
                               "(e.g. heavy thighs touching): it comes from the body's shape"),
        ),
        default='POSE')
    keep: bpy.props.BoolProperty(
        name="Keep", default=True,
        description="Attract this contact in the result; off: the parts are free to move apart")
    # Vertex pairs "a0 b0 a1 b1 ..." (source vertex indices): for Show Contacts and
    # for handing the same groups to the solver. Text keeps the .blend format simple.
    pairs: bpy.props.StringProperty(name="Vertex Pairs", options={'HIDDEN'})


class CST_SceneSettings(bpy.types.PropertyGroup):
    # --- objects ---------------------------------------------------------------------------
    source: bpy.props.PointerProperty(
        name="Source",
        description="The source character in its standard pose (A-pose or T-pose)",
        type=bpy.types.Object,
        poll=_is_mesh,
    )
    posed_source: bpy.props.PointerProperty(
        name="Posed Source",
        description=(
            "The same source character in the pose to transfer; may be the Source "
            "object itself driven by an armature (its undeformed mesh is then the rest pose)"
        ),
        type=bpy.types.Object,
        poll=_is_mesh,
    )
    target: bpy.props.PointerProperty(
        name="Target",
        description="The character that should take the pose, in the same standard pose as the source",
        type=bpy.types.Object,
        poll=_is_mesh,
    )
    template: bpy.props.PointerProperty(
        name="Template",
        description=("Only when the Source and the Target both have topologies of their own: a body of a "
                     "third topology with the parts as vertex groups (e.g. Add Template Body, the shipped "
                     "average body), fitted onto each; the solver runs on the two fits"),
        type=bpy.types.Object,
        poll=_is_mesh,
    )

    # --- segmentation ----------------------------------------------------------------------
    parts: bpy.props.CollectionProperty(
        type=CST_PartItem, description="The Source's vertex groups; the checked ones are body parts")
    parts_index: bpy.props.IntProperty(name="Active Part", min=0, description="The group selected in the list")
    root_part: bpy.props.StringProperty(
        name="Root", update=_clear_validation,
        description="The part the others hang from (usually the hips); it carries the ground translation")
    segmentation_preset: bpy.props.EnumProperty(
        name="Preset",
        description="How bones are grouped into the 17 body parts",
        items=(
            ('AUTO', "Automatic", "Recognise the rig from its bone names; else merge bones into chains"),
            ('MPFB', "MakeHuman / MPFB", "MakeHuman's and MPFB's default rig"),
            ('MIXAMO', "Mixamo", "Mixamo bone names (mixamorig:Hips, LeftForeArm, ...)"),
            ('SMPL', "SMPL / SMPL-X", "SMPL joint names (Pelvis, L_Hip, L_Knee, ...)"),
            ('GENERIC', "Bone Chains", "Any rig: each chain of single-child bones becomes one part"),
        ),
        default='AUTO')
    validation: bpy.props.StringProperty(
        name="Validation", description="Problems found by the last segmentation check, one per line")
    validation_ok: bpy.props.BoolProperty(
        name="Segmentation Valid", description="The last check found no problem (cleared by any edit)")

    # --- contacts --------------------------------------------------------------------------
    contacts: bpy.props.CollectionProperty(
        type=CST_ContactItem, description="Contact groups of the posed source with the user's keep choices")
    contacts_index: bpy.props.IntProperty(
        name="Active Contact", min=0, description="The contact group selected in the list")
    contacts_scope: bpy.props.StringProperty(
        name="Detected On", description="Where the listed contacts were detected (object and frames)")

    # --- solver settings (defaults = core.Settings() and transfer_animation's; tested) --------
    weight_shape: bpy.props.FloatProperty(
        name="Shape", default=1.0, min=0.0, soft_max=10.0,
        description="Weight of the shape term: keep the target's local surface detail (Laplacian offsets)")
    weight_volume: bpy.props.FloatProperty(
        name="Volume", default=1.0, min=0.0, soft_max=10.0,
        description="Weight of the volume term: keep each part's volume equal to the target's")
    weight_repulsion: bpy.props.FloatProperty(
        name="Repulsion", default=1.0, min=0.0, soft_max=10.0,
        description="Weight of the repulsion term: push vertices out of other body parts")
    weight_attraction: bpy.props.FloatProperty(
        name="Attraction", default=1.0, min=0.0, soft_max=10.0,
        description="Weight of the attraction term: pull the kept contacts of the source back within the threshold")
    weight_ground_repulsion: bpy.props.FloatProperty(
        name="Ground Repulsion", default=0.1, min=0.0, soft_max=10.0,
        description="Weight of the ground repulsion: push vertices above the ground")
    weight_ground_attraction: bpy.props.FloatProperty(
        name="Ground Attraction", default=0.1, min=0.0, soft_max=10.0,
        description="Weight of the ground attraction: keep vertices that touch the ground in the source on it")
    contact_threshold: bpy.props.FloatProperty(
        name="Contact Threshold", default=1.0, min=0.01, soft_max=5.0, subtype='PERCENTAGE', precision=2,
        description="Vertices of different parts closer than this (percent of the source's height) are in contact")
    resting_contacts: bpy.props.FloatProperty(
        name="Resting Contacts", default=15.0, min=0.0, soft_max=30.0, subtype='PERCENTAGE', precision=1,
        description=("Contacts between arms, legs and trunk whose vertices were closer than this (percent "
                     "of the source's height) in the standard pose are shape-driven, as a heavy body's "
                     "arms resting on its belly (dropped by default); creases at a bent joint stay "
                     "pose-driven. 0: only contacts present in the standard pose are shape-driven"))
    ground_height: bpy.props.FloatProperty(
        name="Ground Height", default=0.0, subtype='DISTANCE', unit='LENGTH',
        description="Height (world Z) of the ground the characters stand on")
    max_height_ratio: bpy.props.FloatProperty(
        name="Max Height Ratio", default=3.0, min=1.0, max=1e6, soft_max=100.0, precision=1,
        description=("Refuse a Target whose height is more than this many times the Source's, or less "
                     "than its inverse: usually an unapplied object scale or a file in other units; "
                     "raise it for true extremes"))
    minimizer: bpy.props.EnumProperty(
        name="Minimizer",
        description="How the energy is minimized",
        items=(
            ('fast', "Fast", "Prefactored sparse solves and analytic gradients: the same energies in well under a second"),
            ('paper', "Paper", "The paper's alternation of vertex steps and rotation gradient steps (slow reference)"),
        ),
        default='fast')
    iterations: bpy.props.IntProperty(
        name="Iterations", default=0, min=0, soft_max=1000,
        description=("Most iterations per frame (0: automatic, 5 for Fast, 500 for Paper); "
                     "the solver stops earlier when the energy stops changing"))
    warm_iterations: bpy.props.IntProperty(
        name="Later Frames", default=1, min=1, soft_max=50,
        description=("Bake: iterations for each frame after the first; each starts from the previous "
                     "frame's solution, so few are needed (more: slower, closer to a full solve)"))
    step: bpy.props.FloatProperty(
        name="Step", default=0.3, min=0.0, soft_max=1.0,
        description="Paper minimizer: how far each iteration moves the vertices along the shape and volume directions")
    tolerance: bpy.props.FloatProperty(
        name="Tolerance", default=1e-4, min=0.0, soft_max=0.1, precision=6,
        description=("Stop when the total energy changes by less than this fraction between iterations; "
                     "the fast minimizer also stops once the contacts are met "
                     "(0: every iteration runs)"))
    filter_strength: bpy.props.FloatProperty(
        name="Smoothing", default=0.5, min=0.0, max=1.0, subtype='FACTOR',
        description="Strength of the zero-phase low-pass filter run over a baked animation (0: off)")
    scale_root_motion: bpy.props.BoolProperty(
        name="Scale Root Motion", default=True,
        description=("Bake: scale the source's travel over the ground by the ratio of hip heights "
                     "(target / source), so a smaller character takes shorter steps with its feet "
                     "planted; off: follow the source's path exactly"))
    use_rigs: bpy.props.BoolProperty(
        name="Rigs' Joints", default=True,
        description=("When the Source and the Target both have an armature that weights their mesh, "
                     "turn the limbs about their joints, so they bend where the Target's rig bends "
                     "them; off: about the seams between the parts (rigging-free)"))
    use_scene_range: bpy.props.BoolProperty(
        name="Scene Range", default=True,
        description="Bake the scene's frame range; off: use the frame range below")
    frame_start: bpy.props.IntProperty(name="Start", default=1, description="First frame to bake")
    frame_end: bpy.props.IntProperty(name="End", default=48, description="Last frame to bake")

    # --- a running bake --------------------------------------------------------------------
    running: bpy.props.BoolProperty(
        name="Running", options={'SKIP_SAVE'}, description="A transfer is running in the background of the UI")
    progress: bpy.props.FloatProperty(
        name="Progress", subtype='FACTOR', min=0.0, max=1.0, options={'SKIP_SAVE'},
        description="Share of the frames done (Esc cancels)")
    status: bpy.props.StringProperty(
        name="Status", options={'SKIP_SAVE'}, description="What the running transfer is doing")

    # --- the report of the last run --------------------------------------------------------
    report_result: bpy.props.PointerProperty(
        name="Result", type=bpy.types.Object, description="The object the last run wrote")
    report_plot: bpy.props.PointerProperty(
        name="Energy Plot", type=bpy.types.Image,
        description="Per-term energies over the iterations of the last run (open it in an Image Editor)")
    report_lines: bpy.props.StringProperty(name="Report", description="Summary of the last run, one item per line")


classes = (CST_PartItem, CST_ContactItem, CST_SceneSettings)
_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


@bpy.app.handlers.persistent
def _not_running_after_load(_filepath):
    # A file saved while a bake ran must not open with every operator disabled.
    for scene in bpy.data.scenes:
        settings = getattr(scene, "shape_transfer", None)
        if settings is not None and settings.running:
            settings.running = False
            settings.status = ""


def register():
    _register_classes()
    bpy.types.Scene.shape_transfer = bpy.props.PointerProperty(type=CST_SceneSettings)
    bpy.app.handlers.load_post.append(_not_running_after_load)


def unregister():
    if _not_running_after_load in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_not_running_after_load)
    del bpy.types.Scene.shape_transfer
    _unregister_classes()
