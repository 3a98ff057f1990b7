# SPDX-License-Identifier: GPL-3.0-or-later
"""A re-run replaces only the result object the scene created itself: duplicates
(Shift+D, Alt+D), renamed results and objects appended from another file are the
user's, whatever custom properties they carry. Through the real operators."""

import bpy
import numpy as np

from bl_ext.user_default.contact_shape_transfer.operators import mesh_io
from test_addon_demo import demo_blend, open_demo  # noqa: F401 (fixture)

NAME = "fat_male from average_male frame 1"


def _quick(settings):
    settings.iterations = 1
    return settings


def _select(obj):
    for other in bpy.context.view_layer.objects:
        other.select_set(other == obj)
    bpy.context.view_layer.objects.active = obj


def _duplicate(obj, linked=False):
    """Shift+D (or Alt+D): the new object, selected and active."""
    _select(obj)
    before = set(bpy.data.objects)
    with bpy.context.temp_override(active_object=obj, object=obj, selected_objects=[obj],
                                   selected_editable_objects=[obj]):
        assert bpy.ops.object.duplicate('EXEC_DEFAULT', True, linked=linked) == {'FINISHED'}
    (new,) = set(bpy.data.objects) - before
    return new


def _delete(obj, undo=False):
    _select(obj)
    with bpy.context.temp_override(active_object=obj, object=obj, selected_objects=[obj],
                                   selected_editable_objects=[obj]):
        assert bpy.ops.object.delete('EXEC_DEFAULT', undo) == {'FINISHED'}


def _keep_this_version(obj):
    """What a user does with a kept copy: moves it aside and edits it a little."""
    obj.location = (3.0, 0.0, 0.0)
    block = obj.data.shape_keys.key_blocks[-1]
    co = np.empty(len(block.data) * 3, dtype=np.float32)
    block.data.foreach_get("co", co)
    co[:3] += 0.25  # a marker edit of vertex 0
    block.data.foreach_set("co", co)
    obj.data.update()
    return _state(obj)


def _state(obj):
    block = obj.data.shape_keys.key_blocks[-1]
    co = np.empty(len(block.data) * 3, dtype=np.float32)
    block.data.foreach_get("co", co)
    return obj.name, tuple(obj.location), obj.data.name, co.copy()


def _same(a, b):
    return a[:3] == b[:3] and np.array_equal(a[3], b[3])


def _transfer(undo=False):
    assert bpy.ops.shape_transfer.transfer_pose('EXEC_DEFAULT', undo) == {'FINISHED'}
    return bpy.context.scene.shape_transfer.report_result


def test_a_duplicate_survives_a_rerun_with_the_original_present_and_deleted(demo_blend, tmp_path):
    _quick(open_demo(demo_blend))
    original = _transfer()
    assert original.name == NAME
    # Save and reopen: the record of what the scene created survives.
    path = str(tmp_path / "with_result.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    original = bpy.data.objects[NAME]
    copy = _duplicate(original)
    assert copy.get(mesh_io.SETUP_PROPERTY) == original.get(mesh_io.SETUP_PROPERTY)  # props copied
    kept = _keep_this_version(copy)

    again = _transfer()
    assert again == original and again.name == NAME  # the scene's own result is replaced
    assert mesh_io.find_result(again[mesh_io.SETUP_PROPERTY]) == again
    assert _same(_state(copy), kept)  # the duplicate is untouched

    # "Keep this version": delete the original and re-run -> a new result, the copy untouched.
    objects = len(bpy.data.objects)
    _delete(bpy.data.objects[NAME])
    fresh = _transfer()
    # a new object, under the same name: the deleted one (kept alive only by the
    # scene's references) is removed, so nothing piles up
    assert fresh != copy and fresh.name == NAME and len(bpy.data.objects) == objects
    assert fresh.users_collection
    assert _same(_state(copy), kept)
    assert tuple(fresh.location) == (0.0, 0.0, 0.0)


def test_a_linked_duplicate_keeps_its_mesh_when_the_original_is_replaced(demo_blend):
    _quick(open_demo(demo_blend))
    original = _transfer()
    linked = _duplicate(original, linked=True)
    assert linked.data == original.data
    shared = linked.data
    kept = _state(linked)
    _delete(original)
    fresh = _transfer()
    assert fresh != linked and linked.data == shared and _same(_state(linked), kept)
    assert fresh.data != shared and fresh.users_collection  # a new result, in the scene


def test_a_renamed_result_is_the_users_and_a_rerun_makes_a_new_one(demo_blend):
    _quick(open_demo(demo_blend))
    original = _transfer()
    original.name = "fat_male keeper"
    kept = _keep_this_version(original)
    fresh = _transfer()
    assert fresh != original and fresh.name == NAME
    assert _same(_state(bpy.data.objects["fat_male keeper"]), kept)
    # The new one is the scene's now: the next re-run replaces it, nothing piles up.
    count = len(bpy.data.objects)
    assert _transfer() == fresh and len(bpy.data.objects) == count


def test_an_object_appended_from_another_file_is_the_users(demo_blend, tmp_path):
    _quick(open_demo(demo_blend))
    _transfer()
    path = str(tmp_path / "other.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    _quick(open_demo(demo_blend))  # the same setup, no result yet
    with bpy.data.libraries.load(path, link=False) as (source, dest):
        dest.objects = [NAME]
    (appended,) = dest.objects
    bpy.context.scene.collection.objects.link(appended)
    kept = _keep_this_version(appended)
    fresh = _transfer()
    assert fresh != appended and _same(_state(appended), kept)


def test_undo_and_redo_keep_the_ownership_consistent(demo_blend):
    _quick(open_demo(demo_blend))
    bpy.ops.ed.undo_push(message="demo")
    _transfer(undo=True)
    copy = _duplicate(bpy.data.objects[NAME])
    copy_name = copy.name
    kept = _keep_this_version(copy)
    bpy.ops.ed.undo_push(message="kept copy")
    _delete(bpy.data.objects[NAME], undo=True)
    assert bpy.ops.ed.undo() == {'FINISHED'}  # the original is back, and still the scene's
    assert NAME in bpy.data.objects
    assert _transfer(undo=True) == bpy.data.objects[NAME]
    assert _same(_state(bpy.data.objects[copy_name]), kept)
    assert bpy.ops.ed.undo() == {'FINISHED'}  # back to before that re-run
    assert _same(_state(bpy.data.objects[copy_name]), kept)
    _delete(bpy.data.objects[NAME], undo=True)  # now delete it for good and re-run
    fresh = _transfer()
    assert fresh.name == NAME and fresh.users_collection  # a new result, in the scene
    assert _same(_state(bpy.data.objects[copy_name]), kept)
