# SPDX-License-Identifier: GPL-3.0-or-later
"""The one step machine of the long operators: read (main thread), work (a worker
thread), write (main thread).

Contact detection (``contacts.DetectJob``), the transfer (``solver.TransferJob``) and the
template fit (``fit.FitJob``) are each a ``StepJob``: the modal driver of
``transfer.TransferDriver`` (progress, Esc) and the synchronous ``run`` drive them alike.

Phases: 'READ' one frame of ``frames`` per step (the depsgraph must be used from the
main thread; a job without frames starts at 'SOLVE'), 'SOLVE' the heavy work (directly,
or in a worker thread the next steps poll so the UI stays live; the worker touches no
Blender data), 'WRITE' the result into the scene, 'DONE'. ``cancel()`` asks the job to
stop: while reading it stops at once (the playhead is restored), while working the
job's own progress callbacks see ``cancelled`` (``core.errors.Cancelled`` raised by
the core ends the work without output). A job keeps names, not Python references to
Blender data, across steps (undo and file loads make references invalid).
"""

from __future__ import annotations

import time

import bpy

from .. import core


class StepJob:
    """Subclasses set ``frames`` (possibly empty) in their constructor (after
    ``super().__init__``) and implement ``read_frame``, ``work``, ``has_output`` and
    ``write``; ``status`` and ``fraction`` are theirs too."""

    #: The status shown after Esc.
    cancel_status = "Cancelling…"

    def __init__(self, context, frames=()):
        self.scene_name = context.scene.name
        self.original_frame = context.scene.frame_current  # the playhead, restored after reading
        self.frames = [int(f) for f in frames]
        self.posed = []
        self.phase = 'READ' if self.frames else 'SOLVE'
        self.cancelled = False
        self.error = None
        self._thread = None

    # --- what a job does ------------------------------------------------------------------
    def read_frame(self, scene, frame):
        """Main thread: read what frame ``frame`` needs; returns the item appended to ``posed``."""
        raise NotImplementedError

    def work(self):
        """The heavy part; may run in a worker thread: no Blender data."""
        raise NotImplementedError

    def has_output(self) -> bool:
        """After the work: is there anything to write?"""
        raise NotImplementedError

    def write(self, scene):
        """Main thread: write the output into the scene."""
        raise NotImplementedError

    # --- the machine ------------------------------------------------------------------------
    def cancel(self):
        self.cancelled = True

    def _restore_playhead(self, scene):
        if scene.frame_current != self.original_frame:
            scene.frame_set(self.original_frame)

    def step(self, threaded=False):
        """One frame read, the work (or a poll of its thread), or the write. Returns True
        when the job is over. Worker errors are re-raised here, on the main thread."""
        scene = bpy.data.scenes[self.scene_name]
        if self.phase == 'READ':
            if self.cancelled:
                self._restore_playhead(scene)
                self.phase = 'DONE'
                return True
            try:
                self.posed.append(self.read_frame(scene, self.frames[len(self.posed)]))
            except Exception:
                self._restore_playhead(scene)
                raise
            if len(self.posed) == len(self.frames):
                self._restore_playhead(scene)
                self.phase = 'SOLVE'
            return False
        if self.phase == 'SOLVE':
            if threaded:
                if self._thread is None:
                    import threading

                    self._thread = threading.Thread(target=self._work_guarded, daemon=True)
                    self._thread.start()
                    return False
                if self._thread.is_alive():
                    return False
                self._thread = None
            else:
                self._work_guarded()
            if self.error is not None:
                self.phase = 'DONE'
                raise self.error
            self.phase = 'WRITE' if self.has_output() else 'DONE'
            return self.phase == 'DONE'
        if self.phase == 'WRITE':
            self.write(scene)
            self.phase = 'DONE'
            return True
        return True

    def run(self):
        """The synchronous driver (background mode, or not invoked)."""
        while not self.step():
            pass

    def _work_guarded(self):
        try:
            self.work()
        except core.errors.Cancelled:
            self.cancelled = True
        except Exception as error:  # noqa: BLE001 - re-raised on the main thread by step()
            self.error = error


class FitStepJob(StepJob):
    """A template fit as a job (``fit.FitJob``, ``source_topology.SourceFitJob``): no
    frames, progress by the fit's iterations (``progress`` is the core's callback), Esc
    stores nothing. A subclass sets ``fitting`` (what the status names) and calls
    ``start_progress`` at the end of its constructor; it implements ``work`` and ``write``."""

    cancel_status = "Cancelling the fit: nothing is stored…"

    def start_progress(self, reused):
        if reused:
            self.phase = 'DONE'
        self.done, self.total = 0, 1
        self.stage = "aligning"
        self.output = None
        self.message = ""
        self.bad = False
        self.started = time.perf_counter()

    def progress(self, done, total):
        """The fit's progress callback (worker thread): True asks it to stop."""
        self.done, self.total = done, total
        self.stage = "fitting" if done < total else "binding and measuring"
        return self.cancelled

    @property
    def fraction(self):
        return 1.0 if self.phase == 'DONE' else 0.9 * self.done / max(self.total, 1) + (self.phase == 'WRITE') * 0.1

    @property
    def status(self):
        if self.phase == 'SOLVE':
            return (f"Fitting {self.fitting}: {self.stage} "
                    f"(step {min(self.done + 1, self.total)} of {self.total}, "
                    f"{time.perf_counter() - self.started:.0f} s)")
        if self.phase == 'WRITE':
            return "Storing the fit"
        return "Cancelled" if self.cancelled else "Done"

    def read_frame(self, scene, frame):  # no frames
        raise AssertionError("the fit reads no frames")

    def has_output(self):
        return self.output is not None and not self.cancelled
