# SPDX-License-Identifier: GPL-3.0-or-later
"""What the user reads: every operator and each of its properties has a tooltip, and
counts agree with their nouns ("1 vertex", "2 vertices")."""

import bpy

from bl_ext.user_default.contact_shape_transfer.operators import mesh_io
from test_addon_mesh_io import mesh_object, tube


def test_every_operator_and_each_of_its_properties_has_a_tooltip(package):
    operators = [cls for cls in package.operators.classes if issubclass(cls, bpy.types.Operator)]
    assert len(operators) >= 12
    missing = []
    for cls in operators:
        group, name = cls.bl_idname.split(".")
        rna = getattr(getattr(bpy.ops, group), name).get_rna_type()
        if not rna.description.strip():
            missing.append(cls.bl_idname)
        for prop in rna.properties:
            if prop.identifier != "rna_type" and not prop.description.strip():
                missing.append(f"{cls.bl_idname}.{prop.identifier}")
            if getattr(prop, "enum_items", None):
                missing += [f"{cls.bl_idname}.{prop.identifier}:{item.identifier}"
                            for item in prop.enum_items if not item.description.strip()]
    assert not missing, missing


def test_counts_agree_with_their_nouns():
    assert [mesh_io.plural(n, "vertex", "vertices") for n in (0, 1, 2)] == ["0 vertices", "1 vertex", "2 vertices"]
    assert mesh_io.plural(1, "contact group") == "1 contact group"
    report = mesh_io.partition_report(4, {"a": [0, 1], "b": [1, 2]})
    assert report.problems() == ["1 of 4 vertices is in no part", "1 vertex is in more than one part"]


def test_operator_reports_with_one_of_a_kind(capfd):
    obj = mesh_object("One", *tube())
    obj.vertex_groups.new(name="body").add(list(range(len(obj.data.vertices))), 1.0, 'REPLACE')
    settings = bpy.context.scene.shape_transfer
    settings.source = settings.posed_source = settings.target = obj
    bpy.ops.shape_transfer.detect_parts()
    settings.root_part = "body"
    assert bpy.ops.shape_transfer.validate_segmentation() == {'FINISHED'}
    assert settings.validation_ok
    out = capfd.readouterr().out
    assert "1 of 1 vertex group of 'One' is a part; root 'body'" in out
    assert "Segmentation OK: 1 part, root 'body'" in out
