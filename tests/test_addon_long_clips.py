# SPDX-License-Identifier: GPL-3.0-or-later
"""A bake streams its frames (read into a temporary file, solved from it), shows the frame
count and the time left, and Esc keeps the solved frames: the modal driver stepped by hand."""

import time
from types import SimpleNamespace

import bpy
import numpy as np

from bl_ext.user_default.contact_shape_transfer.core import frame_store
from bl_ext.user_default.contact_shape_transfer.operators import mesh_io
from bl_ext.user_default.contact_shape_transfer.operators.solver import TransferJob
from test_addon_demo import demo_blend, open_demo  # noqa: F401 (fixture)
from test_addon_transfer import StandIn, _quick, _tick


def _run(driver, job, esc_when=None):
    """Tick the driver until it ends; ``esc_when(job)`` True: press Esc (once). Returns
    (final state, statuses seen)."""
    seen, pressed = [], False
    for _ in range(20000):
        event = 'TIMER'
        if esc_when is not None and not pressed and esc_when(job):
            event, pressed = 'ESC', True
        state = _tick(driver, event)
        seen.append(bpy.context.scene.shape_transfer.status)
        if state != {'RUNNING_MODAL'}:
            return state, seen
        if job._thread is not None:
            job._thread.join(0.02)
    raise AssertionError("the bake did not end")


def test_a_bake_streams_its_frames_through_a_file_and_counts_down(demo_blend):
    _quick(open_demo(demo_blend))
    driver = StandIn('ANIMATION', list(range(1, 6)))
    driver.start_job(bpy.context)
    job = driver.job
    assert isinstance(job.posed, frame_store.FrameFile)     # not a list of arrays in memory
    state, seen = _run(driver, job)
    assert state == {'FINISHED'}
    assert len(job.posed) == 5 and job.posed._file.closed    # read once, deleted after the solve
    left = [s for s in seen if " left" in s]
    assert left and all(s.startswith("Solving frame ") and " of 5 (" in s and " s a frame, about " in s
                        for s in left)
    result = bpy.data.objects["fat_male from average_male animation"]
    assert mesh_io.shape_key_frames(result) == [1, 2, 3, 4, 5]
    assert job.animation.unfiltered is None                  # filtered in place: one copy
    # the shape keys are the solver's frames (float32 in Blender)
    key = result.data.shape_keys.key_blocks[mesh_io.frame_key_name(3)]
    co = np.empty(len(key.data) * 3, dtype=np.float32)
    key.data.foreach_get("co", co)
    assert np.abs(co.reshape(-1, 3) - job.animation.frames[2]).max() < 1e-5


def test_esc_while_solving_a_bake_keeps_the_solved_frames(demo_blend):
    _quick(open_demo(demo_blend))
    driver = StandIn('ANIMATION', list(range(1, 9)))
    driver.start_job(bpy.context)
    job = driver.job
    state, seen = _run(driver, job, esc_when=lambda j: j.frames_solved >= 2)
    assert state == {'FINISHED'}
    kept = len(job.solved)
    assert 2 <= kept < 8
    assert driver.reports[-1][1].startswith(f"Cancelled: kept {kept} of 8 frames")
    result = bpy.data.objects["fat_male from average_male animation"]
    assert mesh_io.shape_key_frames(result) == list(range(1, kept + 1))
    assert job.posed._file.closed


def test_esc_while_finding_contacts_changes_nothing(demo_blend):
    settings = _quick(open_demo(demo_blend))
    objects = len(bpy.data.objects)
    driver = StandIn('ANIMATION', list(range(1, 9)))
    driver.start_job(bpy.context)
    job = driver.job
    # Esc once the status has shown the detection's progress (pressing it the moment
    # detection starts left no tick to show it on a fast machine); no such status: no Esc,
    # the bake finishes and the first assertion fails
    state, seen = _run(driver, job, esc_when=lambda j: j.detecting is not None and bpy.context.scene
                       .shape_transfer.status.startswith("Finding contacts: frame "))
    assert state == {'CANCELLED'} and not job.solved
    assert any(s.startswith("Finding contacts: frame ") and s.endswith(" of 8") for s in seen)
    assert driver.reports == [('WARNING', "Cancelled before any frame was solved: nothing changed")]
    assert len(bpy.data.objects) == objects and not settings.running


def test_the_status_while_finding_contacts_and_solving():
    job = SimpleNamespace(frames=list(range(1, 1001)), phase='SOLVE', frames_solved=0, posed=[], iterations=0,
                          solve_started=None, detecting=249)
    assert TransferJob.status.fget(job) == "Finding contacts: frame 250 of 1000"
    job.detecting, job.frames_solved, job.solve_started = None, 100, time.perf_counter() - 30.0
    status = TransferJob.status.fget(job)
    assert status.startswith("Solving frame 101 of 1000 (101), 0.30 s a frame, about 4 min ")
    assert status.endswith(" left")
