# SPDX-License-Identifier: GPL-3.0-or-later
"""Transfer Pose and Bake Animation: one operator each, two drivers each.

In background mode, or when called without invoke (scripts, the batch), ``execute``
runs the job synchronously. In the UI, ``invoke`` starts a modal timer: each tick
reads frames or polls the solver's worker thread, the sidebar shows a progress bar
and status text, and Esc cancels: a bake between frames, a single pose between the
iterations of its solve (its status says "iteration k of n"). On cancel the frames already
solved are kept and written (a warning says how many); cancelling before any frame
was solved changes nothing. Both operators have an undo step.
"""

from __future__ import annotations

import time

import bpy

from .common import ObjectsPoll, reports_errors, settings_of
from .solver import TransferJob, frame_range

#: Seconds of main-thread work per modal tick (frames read back to back within it).
TICK_BUDGET = 0.1


class TransferDriver:
    """The two drivers, as plain methods (tests step ``modal_step`` with stand-in events).

    The host needs ``report(type, message)`` and ``make_job(context)``.
    """

    job = None
    _timer = None

    def runs_modally(self, context):
        """Modal with progress and Esc in a UI; synchronous headless (no window to drive it)."""
        return not bpy.app.background and context.window is not None

    @reports_errors
    def execute(self, context):
        return self.run_sync(context)

    @reports_errors
    def invoke(self, context, _event):
        if not self.runs_modally(context):
            return self.run_sync(context)
        self.start_job(context)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.05, window=context.window)
        wm.modal_handler_add(self)
        return {'RUNNING_MODAL'}

    def modal(self, context, event):
        return self.modal_step(context, event)

    def cancel(self, context):
        # Blender ends the modal operator (file load, window closed): stop cleanly.
        if self.job is not None:
            self.job.cancel()
        self.stop(context)

    def run_sync(self, context):
        job = self.make_job(context)
        job.run()
        return self.finish(context, job)

    def start_job(self, context):
        self.job = self.make_job(context)
        settings = settings_of(context)
        settings.running = True
        settings.progress = 0.0
        settings.status = self.job.status
        context.window_manager.progress_begin(0.0, 1.0)

    def modal_step(self, context, event):
        job = self.job
        settings = settings_of(context)
        if event.type == 'ESC':
            job.cancel()
            settings.status = getattr(job, "cancel_status", "Cancelling…")
            return {'RUNNING_MODAL'}
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        try:
            deadline = time.perf_counter() + TICK_BUDGET
            done = job.step(threaded=True)
            while not done and job.phase == 'READ' and time.perf_counter() < deadline:
                done = job.step(threaded=True)
        except ValueError as error:
            self.stop(context)
            self.report({'ERROR'}, str(error))
            return {'CANCELLED'}
        except Exception as error:  # noqa: BLE001
            import traceback

            traceback.print_exc()
            self.stop(context)
            self.report({'ERROR'}, f"{getattr(self, 'bl_label', 'Transfer')} failed unexpectedly: "
                                  f"{type(error).__name__}: {error}")
            return {'CANCELLED'}
        settings.progress = job.fraction
        settings.status = job.status
        context.window_manager.progress_update(job.fraction)
        if context.area is not None:
            context.area.tag_redraw()
        for area in (context.screen.areas if context.screen else ()):
            if area.type == 'VIEW_3D':
                area.tag_redraw()
        if not done:
            return {'RUNNING_MODAL'}
        self.stop(context)
        return self.finish(context, job)

    def stop(self, context):
        settings = settings_of(context)
        settings.running = False
        settings.status = ""
        settings.progress = 0.0
        context.window_manager.progress_end()
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None

    def finish(self, context, job):
        count = len(job.frames)
        if job.result_name is None:
            self.report({'WARNING'}, "Cancelled before any frame was solved: nothing changed")
            return {'CANCELLED'}
        solved = len(job.solved)
        summary = "; ".join(job.report[1:4] + [f"Placement: {line}" for line in job.placement])
        if job.cancelled and solved < count:
            self.report({'WARNING'}, f"Cancelled: kept {solved} of {count} frames in '{job.result_name}'; {summary}")
        else:
            self.report({'INFO'}, f"'{job.result_name}': {summary}")
        return {'FINISHED'}


class _TransferOperator(TransferDriver, ObjectsPoll):
    bl_options = {'REGISTER', 'UNDO'}



class CST_OT_transfer_pose(_TransferOperator, bpy.types.Operator):
    """Give the Target the Posed Source's pose at the current frame, as a new result object"""

    bl_idname = "shape_transfer.transfer_pose"
    bl_label = "Transfer Pose"

    def make_job(self, context):
        return TransferJob(context, 'POSE', [context.scene.frame_current])


class CST_OT_bake_animation(_TransferOperator, bpy.types.Operator):
    """Transfer every frame of the frame range into one result object with a shape key per frame"""

    bl_idname = "shape_transfer.bake_animation"
    bl_label = "Bake Animation"

    def make_job(self, context):
        return TransferJob(context, 'ANIMATION', frame_range(context.scene, settings_of(context)))


classes = (CST_OT_transfer_pose, CST_OT_bake_animation)
