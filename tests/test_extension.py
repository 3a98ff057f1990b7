# SPDX-License-Identifier: GPL-3.0-or-later
"""The extension loads, registers and unregisters cleanly in real Blender."""

import ast
import importlib
import pathlib
import sys

import bpy
import pytest

from conftest import PACKAGE, REPO_ROOT, disable_extension, enable_extension


def _registered_classes(package):
    return [cls for module in package._modules for cls in getattr(module, "classes", ())]


def test_loaded_as_an_extension(package):
    assert package.__name__ == PACKAGE
    assert package.__package__ == PACKAGE
    core = importlib.import_module(PACKAGE + ".core")
    assert core.__name__ == PACKAGE + ".core"


def test_operators_and_panels_registered(package):
    classes = _registered_classes(package)
    assert any(issubclass(cls, bpy.types.Operator) for cls in classes)
    assert any(issubclass(cls, bpy.types.Panel) for cls in classes)
    for cls in classes:
        assert cls.is_registered, cls.__name__
    assert bpy.ops.shape_transfer.check_inputs.poll()
    assert "CST_PT_main" in dir(bpy.types)
    assert hasattr(bpy.types.Scene, "shape_transfer")


def test_disable_removes_everything_and_enable_restores(package):
    classes = _registered_classes(package)
    disable_extension()
    try:
        assert PACKAGE not in sys.modules or not any(cls.is_registered for cls in classes)
        for cls in classes:
            assert not cls.is_registered, cls.__name__
        assert not hasattr(bpy.types.Scene, "shape_transfer")
        assert "CST_PT_main" not in dir(bpy.types)
    finally:
        enable_extension()
    assert hasattr(bpy.types.Scene, "shape_transfer")
    assert bpy.ops.shape_transfer.check_inputs.poll()


def test_core_never_imports_bpy():
    offenders = []
    for path in (REPO_ROOT / "core").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            if any(name.split(".")[0] in {"bpy", "bmesh", "bpy_extras", "gpu"} for name in names):
                offenders.append(f"{path.relative_to(REPO_ROOT)}:{node.lineno}")
    assert not offenders, offenders


def test_manifest_is_valid():
    """Blender's own extension tool (shipped in the bpy wheel) accepts the manifest."""
    import subprocess

    scripts = pathlib.Path(bpy.utils.system_resource('SCRIPTS'))
    script = scripts / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
    assert script.exists(), script
    result = subprocess.run(
        [sys.executable, str(script), "validate", str(REPO_ROOT)],
        capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr


def _mesh_object(name, vertex_count):
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(vertex_count)
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def test_check_inputs_names_objects_and_counts():
    settings = bpy.context.scene.shape_transfer
    settings.source = _mesh_object("Thin", 8)
    settings.posed_source = settings.source
    settings.target = _mesh_object("Heavy", 12)
    # An ERROR report makes bpy.ops raise: the message is what the user reads.
    with pytest.raises(RuntimeError) as error:
        bpy.ops.shape_transfer.check_inputs()
    assert "Source 'Thin' has 8" in str(error.value)
    assert "Target 'Heavy' has 12" in str(error.value)


def test_check_inputs_accepts_matching_meshes():
    settings = bpy.context.scene.shape_transfer
    settings.source = _mesh_object("A", 5)
    settings.posed_source = _mesh_object("B", 5)
    settings.target = _mesh_object("C", 5)
    assert bpy.ops.shape_transfer.check_inputs() == {'FINISHED'}


def test_panel_draws_the_picked_objects_and_their_problem():
    """The sidebar panel draws on a real layout headless (never end the popover: it segfaults)."""
    from types import SimpleNamespace

    settings = bpy.context.scene.shape_transfer
    settings.source = _mesh_object("Thin", 8)
    settings.target = _mesh_object("Heavy", 12)
    popup = bpy.context.window_manager.popover_begin__internal(ui_units_x=12)
    bpy.types.CST_PT_main.draw(SimpleNamespace(layout=popup.layout), bpy.context)
    shown = repr(popup.layout.introspect())
    assert "Posed Source is not set" in shown
    assert "Heavy" in shown and "12" in shown
    assert "shape_transfer.check_inputs" in shown.lower() or "SHAPE_TRANSFER_OT_check_inputs" in shown
