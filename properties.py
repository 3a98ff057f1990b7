# SPDX-License-Identifier: GPL-3.0-or-later
"""Scene-level settings of the add-on: the objects a transfer reads."""

import bpy


def _is_mesh(_self, obj):
    return obj.type == 'MESH'


class CST_SceneSettings(bpy.types.PropertyGroup):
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


classes = (CST_SceneSettings,)
_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def register():
    _register_classes()
    bpy.types.Scene.shape_transfer = bpy.props.PointerProperty(type=CST_SceneSettings)


def unregister():
    del bpy.types.Scene.shape_transfer
    _unregister_classes()
