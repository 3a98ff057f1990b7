# SPDX-License-Identifier: GPL-3.0-or-later
"""The bridge to ``core``: settings, frame ranges, and a transfer job in small steps.

A ``TransferJob`` reads the posed source one frame per step (the depsgraph must be
used from the main thread), then solves, then writes the result object, the report
and the energy plot. The operators drive it: synchronously in background mode or
when not invoked, from a modal timer in the UI (Esc cancels between frames).
The job keeps object names, not Python references, across steps (undo and file
loads make references invalid).
"""

from __future__ import annotations

import time

import bpy
import numpy as np

from .. import core
from ..core import metrics
from . import mesh_io
from .common import check_source_placement, gather_inputs, plural, rig_pivots
from .jobs import StepJob

#: At most this many frames of a bake are evaluated for the report (metrics cost ~0.1 s a frame).
REPORT_SAMPLE_FRAMES = 5


def _decimal(value):
    """A float property's value as the decimal the user typed (float32 -> '0.1', not 0.10000000149)."""
    return float(f"{value:.7g}")


def core_settings(settings) -> "core.Settings":
    """The scene settings as ``core.Settings`` (the panel's units converted)."""
    return core.Settings(
        minimizer=settings.minimizer,
        gamma_shape=_decimal(settings.weight_shape),
        gamma_volume=_decimal(settings.weight_volume),
        gamma_repulsion=_decimal(settings.weight_repulsion),
        gamma_attraction=_decimal(settings.weight_attraction),
        gamma_ground_repulsion=_decimal(settings.weight_ground_repulsion),
        gamma_ground_attraction=_decimal(settings.weight_ground_attraction),
        epsilon=_decimal(settings.step),
        threshold_ratio=_decimal(settings.contact_threshold) / 100.0,
        resting_contact_ratio=_decimal(settings.resting_contacts) / 100.0,
        ground_height=_decimal(settings.ground_height),
        max_iterations=settings.iterations or None,
        tolerance=_decimal(settings.tolerance),
        max_height_ratio=_decimal(settings.max_height_ratio),
    )


#: core.Settings field or transfer_animation option -> (panel property, field-to-panel factor).
PANEL_FIELDS = {
    "gamma_shape": ("weight_shape", 1.0), "gamma_volume": ("weight_volume", 1.0),
    "gamma_repulsion": ("weight_repulsion", 1.0), "gamma_attraction": ("weight_attraction", 1.0),
    "gamma_ground_repulsion": ("weight_ground_repulsion", 1.0),
    "gamma_ground_attraction": ("weight_ground_attraction", 1.0),
    "epsilon": ("step", 1.0), "threshold_ratio": ("contact_threshold", 100.0),
    "resting_contact_ratio": ("resting_contacts", 100.0), "ground_height": ("ground_height", 1.0),
    "max_iterations": ("iterations", 1.0), "tolerance": ("tolerance", 1.0), "minimizer": ("minimizer", None),
    "filter_strength": ("filter_strength", 1.0), "warm_iterations": ("warm_iterations", 1.0),
}
_UNITS = {'PERCENTAGE': " %", 'DISTANCE': " m"}


def _panel_error(settings, error):
    """A core SettingsError in the panel's words: the property's label, its value and the
    allowed range in the panel's unit (percent for the thresholds)."""
    field = getattr(error, "field", None)
    if field not in PANEL_FIELDS:
        return error
    prop, factor = PANEL_FIELDS[field]
    rna = settings.bl_rna.properties[prop]
    unit = _UNITS.get(rna.subtype, "")
    shown = getattr(settings, prop)
    allowed = error.allowed
    from ..core import settings as core_settings_module
    from ..core.animation import ANIMATION_CHECKS

    table = {name: (kind, rng) for _group, rows in core_settings_module.CHECKS for name, kind, rng in rows}
    table.update({name: (kind, rng) for name, kind, rng in ANIMATION_CHECKS})
    kind, rng = table.get(field, (None, None))
    if factor is not None and kind in ("float", "int") and rng is not None:
        lo, hi, lo_open, hi_open = rng
        allowed = core_settings_module.describe_range(kind, (lo * factor, hi * factor, lo_open, hi_open))
        if field == "max_iterations":
            allowed += " (0: automatic)"
    value = f"{shown:.6g}" if isinstance(shown, float) else repr(shown)
    return mesh_io.MeshInputError(f"Settings › {rna.name}: {value}{unit} is not allowed; allowed: {allowed}{unit}")


def checked_settings(settings) -> "core.Settings":
    """``core_settings`` checked by ``core.Settings.check``; a bad value raises
    MeshInputError naming the panel's field, its value and the allowed range."""
    try:
        return core_settings(settings).check()
    except core.errors.SettingsError as error:
        raise _panel_error(settings, error) from None


def checked_animation_options(settings) -> dict:
    """The bake's own options from the panel (smoothing, later-frame iterations), checked."""
    options = {"filter_strength": _decimal(settings.filter_strength),
               "warm_iterations": settings.warm_iterations,
               "scale_root_motion": bool(settings.scale_root_motion)}
    try:
        return core.check_animation_options(**options)
    except core.errors.SettingsError as error:
        raise _panel_error(settings, error) from None


def frame_range(scene, settings):
    """The frames a bake solves, as a list of ints (MeshInputError when empty)."""
    if settings.use_scene_range:
        start, end, where = scene.frame_start, scene.frame_end, "the scene's"
    else:
        start, end, where = settings.frame_start, settings.frame_end, "the bake's"
    if end < start:
        raise mesh_io.MeshInputError(f"empty frame range: {where} End {end} is before its Start {start}")
    return list(range(start, end + 1))


def _report_sample(count):
    """The frame indices (of ``count``) the report measures in full."""
    return sorted(set(np.linspace(0, count - 1, min(count, REPORT_SAMPLE_FRAMES)).round().astype(int).tolist()))


def result_name(kind, posed_source, target, frame=None):
    """A new result's name: the target, the posed source and (a pose) the frame,
    e.g. "fat_male from average_male frame 12", "fat_male from walker animation"."""
    what = f"frame {int(frame)}" if kind == 'POSE' else "animation"
    return f"{target.name} from {posed_source.name} {what}"


def _worst_pair_line(row, frame=None):
    """'Worst pair: hand.R inside belly, 12.3 mm deep (8 vertices)' from an Evaluator row."""
    pair = row["penetration_worst_pair"]
    if not pair:
        return "Worst pair: no part inside another"
    inner, outer = pair.split(">", 1)
    count = row["penetration_by_pair"].get(pair, 0)
    at = f", frame {frame}" if frame is not None else ""
    return (f"Worst pair: {inner} inside {outer}, {row['penetration_worst_pair_depth_mm']:.1f} mm deep "
            f"({plural(count, 'vertex', 'vertices')}{at})")


def _duration(seconds):
    """'45 s', '3 min 20 s', '1 h 05 min'."""
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"


def _contacts_line(kept_values, pair_count, on_character=(), character=None):
    """The report's contacts line: the share of the kept pairs within the threshold (the worst
    sampled frame). A fitted ``character``: first the share on its own surface
    (``on_character``: the mapped measure, issue #13's), then the template's as solved."""
    if not kept_values:
        return "Contacts kept: no kept contacts between parts"
    pairs = plural(pair_count, 'pair')
    if character is None or not on_character:
        return f"Contacts kept: {min(kept_values):.0f} % of {pairs}"
    return (f"Contacts kept: {min(on_character):.1f} % of {pairs} on '{character}' itself (each pair at the "
            f"points of its surface where the template's vertices sit); {min(kept_values):.0f} % on the template")


class TransferJob(StepJob):
    """One transfer (one frame: kind 'POSE'; several: kind 'ANIMATION') as a ``jobs.StepJob``:
    reading one frame per step (main thread), then solving all frames (directly, or in a
    worker thread that the next steps poll, so the UI stays live), then writing.
    ``cancel()`` asks the job to stop after the current frame; the solved frames
    are kept and written (the report says how many). The worker thread touches
    no Blender data. Raises MeshInputError / core.TransferError from the
    constructor for bad input, before anything in the scene changed.

    A Target of another topology with a stored template fit (``Inputs.fit``): the solve
    runs on the fitted template, the binding drives the character's own vertices, the
    result object is the character's mesh with a shape key per frame and the report is
    measured on it (docs/topology.md).
    """

    def __init__(self, context, kind, frames):
        from .contacts import item_key  # (contacts imports this module)

        if not list(frames):
            raise mesh_io.MeshInputError("empty frame range")
        super().__init__(context, frames)
        settings = context.scene.shape_transfer
        self.inputs = gather_inputs(settings)
        self.kind = kind
        self.settings = checked_settings(settings)
        options = checked_animation_options(settings)
        self.filter_strength = options["filter_strength"]
        self.warm_iterations = options["warm_iterations"]
        self.scale_root_motion = options["scale_root_motion"]
        self.choices = {item_key(item): item.keep for item in settings.contacts}
        inp = self.inputs
        # The core checks topology, parts, tree and closed part surfaces, the Source standing
        # and the heights (core.placement) before any work.
        self.object_names = {"source": (f"Source '{inp.source.name}'" if inp.source_fit is None
                                        else f"the template fit of Source '{inp.source.name}'"),
                             "posed": f"Posed Source '{inp.posed_source.name}'",
                             "target": (f"Target '{inp.target.name}'" if inp.fit is None
                                        else f"the template fit of Target '{inp.target.name}'")}
        check_source_placement(inp)   # a rig or object turned off Z: refused, not solved tilted
        layout = core.validate(inp.source_rest, inp.source_rest, inp.target_rest, inp.polygons, inp.parts,
                               inp.root, self.settings, names=self.object_names, target_axes=inp.target_axes)
        self.source_pivots, self.target_pivots, self.pivot_line = rig_pivots(inp, layout, settings.use_rigs)
        # the Source must stand; how core.transfer_pose will turn the Target, for the report
        self.placement = core.placement.place(inp.source_rest, inp.source_rest, inp.target_rest, inp.polygons,
                                              self.settings, self.object_names,
                                              target_axes=inp.target_axes).lines
        self.names = (inp.source.name, inp.posed_source.name, inp.target.name)
        self._points = self.character_evaluator = None
        self.settled_mm = 0.0
        self.folds = self.folds_left = 0
        if inp.fit is not None:
            self._measure_on_character(inp)
        # A bake streams its frames: read one at a time into a temporary file (float64, as
        # read) that the solve reads back one at a time, so the clip is not held in memory
        # (core.frame_store; 1,000 frames of 13,380 vertices are 306 MB).
        self.posed = core.frame_store.FrameFile(len(inp.source_rest)) if kind == 'ANIMATION' else []
        self.detecting = None   # the frame contact detection is at (a bake, before solving)
        self.solved = []
        self.frames_solved = 0  # advanced by the solver's progress callback (worker thread)
        self.iteration = 0      # a pose: the iteration running (1-based) of at most ``iterations``
        self.iterations = 0
        self.results = []
        self.animation = None
        self.shown = None  # the written frames: the result, or with a fit the character's (streamed, LazyFrames)
        self._volume_errors = None  # with a fit: per frame, the character's part volume errors (%)
        self.started = time.perf_counter()
        self.solve_started = None  # set when solving starts (the time left is measured from it)
        self.solve_seconds = 0.0
        self.result_name = None
        self.report = []

    def _measure_on_character(self, inp):
        """A fitted character: the report's metrics on its own mesh, with the part labels carried
        through the binding, and the point of its rest surface where each template vertex sits
        (contacts: the mapped measure, docs/topology.md "Contacts on the character").
        Checked here, before anything changed."""
        from ..core import binding

        fit = inp.fit
        try:
            self.character_evaluator = metrics.Evaluator(
                inp.character_rest, inp.character_polygons, binding.parts_of(fit.binding, fit.part_names),
                inp.root, ground=self.settings.ground_height)
        except ValueError as error:
            raise mesh_io.MeshInputError(
                f"Target '{inp.target.name}': the parts carried onto it through its template fit cannot be "
                f"measured ({error})") from None
        # the template as bound, in the character's own pose (target_rest is the solver's: a
        # pre-posed fit in the template's pose)
        self._points = binding.surface_points(fit.template_world(inp.target), inp.character_rest,
                                              inp.character_polygons)

    # --- progress -------------------------------------------------------------------------
    @property
    def fraction(self):
        count = len(self.frames)
        within = 0.0
        if self.phase == 'SOLVE' and self.iterations and self.frames_solved < count:
            within = (self.iteration - 1) / self.iterations  # share of the current frame's iterations done
        return (len(self.posed) + self.frames_solved + within + (self.phase == 'DONE')) / (2 * count + 1)

    @property
    def status(self):
        count = len(self.frames)
        if self.phase == 'READ':
            return f"Reading frame {len(self.posed) + 1} of {count}"
        if self.phase == 'SOLVE':
            done = self.frames_solved
            detecting = getattr(self, "detecting", None)
            if detecting is not None and not done:
                return f"Finding contacts: frame {detecting + 1} of {count}"
            text = f"Solving frame {min(done + 1, count)} of {count} ({self.frames[min(done, count - 1)]})"
            if self.iterations and done < count:
                text += f", iteration {self.iteration} of {self.iterations}"
            if done and self.solve_started is not None and count > 1:
                per_frame = (time.perf_counter() - self.solve_started) / done
                text += f", {per_frame:.2f} s a frame, about {_duration(per_frame * (count - done))} left"
            return text
        if self.phase == 'WRITE':
            return "Writing the result"
        return "Cancelled" if self.cancelled else "Done"

    @property
    def cancel_status(self):
        # a pose stops within its solve (no result); a bake after its current frame (kept)
        return ("Cancelling after the current iteration…" if self.kind == 'POSE'
                else "Cancelling after the current frame…")

    # --- work -----------------------------------------------------------------------------
    def _objects(self):
        objects = bpy.data.objects
        missing = [name for name in self.names if objects.get(name) is None]
        if missing:
            raise mesh_io.MeshInputError(f"object {', '.join(missing)} disappeared during the transfer")
        return [objects[name] for name in self.names]

    def read_frame(self, scene, frame):
        _source, posed, _target = self._objects()
        # a Source of another topology: the template its fit drives (source_topology)
        vertices = self.inputs.drive_posed(mesh_io.posed_vertices(posed, frame=frame, scene=scene))
        # every frame solved, as the batch (a rig scaled, torn or sunk into the ground at any
        # frame: refused before the solve; ~2 ms a frame; core.placement.check_posed_frames)
        core.placement.check_posed_frames(self.inputs.source_rest, [vertices], self.inputs.polygons,
                                          self.object_names, [frame], self.settings.ground_height)
        return vertices

    def work(self):
        self._solve_all()

    def has_output(self):
        return bool(self.solved)

    def write(self, scene):
        self._write(scene)

    def _apply_choices(self, groups):
        from .contacts import group_key

        for group in groups:
            key = group_key(group.parts, group.pose_driven)
            if key in self.choices:
                group.keep = self.choices[key]
        return groups

    def _solve_all(self):
        self.solve_started = time.perf_counter()
        if self.kind == 'ANIMATION':
            self._solve_animation()
            return
        inp = self.inputs

        def progress(iteration, iterations):
            self.iteration, self.iterations = iteration, iterations
            return self.cancelled

        for posed in self.posed:
            if self.cancelled:
                break
            t0 = time.perf_counter()
            groups = self._apply_choices(core.detect_contacts(
                inp.source_rest, posed, inp.polygons, inp.parts, inp.root, self.settings))
            try:
                result = core.transfer_pose(inp.source_rest, posed, inp.target_rest, inp.polygons,
                                            inp.parts, inp.root, self.settings, contacts=groups,
                                            progress=progress, target_axes=inp.target_axes,
                                            source_pivots=self.source_pivots,
                                            target_pivots=self.target_pivots)
            except core.errors.Cancelled:
                break  # Esc within the pose: this frame is dropped, nothing half-written
            self.iteration = self.iterations = 0
            self.solve_seconds += time.perf_counter() - t0
            self.results.append(result)
            self.solved.append(result.vertices)
            self.frames_solved = len(self.solved)

    def _solve_animation(self):
        """The whole range in one core call: warm starts, planted feet, the temporal filter."""
        inp = self.inputs
        frames = self.posed        # a FrameFile: read back one frame at a time
        t0 = time.perf_counter()

        def detected(index, _count):
            self.detecting = index
            return self.cancelled

        try:
            groups = self._apply_choices(core.detect_animation_contacts(
                inp.source_rest, frames, inp.polygons, inp.parts, inp.root, self.settings,
                progress=detected))
        except core.errors.Cancelled:
            frames.close()
            return   # Esc before any frame was solved: nothing changes
        self.detecting = None
        self.solve_started = time.perf_counter()   # the time left counts the solve only

        def progress(index, _count):
            self.frames_solved = index + 1
            return self.cancelled

        try:
            result = core.transfer_animation(inp.source_rest, frames, inp.target_rest, inp.polygons,
                                             inp.parts, inp.root, self.settings, contacts=groups,
                                             progress=progress, filter_strength=self.filter_strength,
                                             warm_iterations=self.warm_iterations,
                                             scale_root_motion=self.scale_root_motion,
                                             keep_unfiltered=False,   # filtered in place: one copy
                                             target_axes=inp.target_axes,
                                             source_pivots=self.source_pivots,
                                            target_pivots=self.target_pivots)
        finally:
            frames.close()   # the temporary file goes; its frame count stays (progress)
        self.solve_seconds = time.perf_counter() - t0
        self.animation = result
        self.solved = list(result.frames)
        self.frames_solved = len(self.solved)

    def _frame_view(self, index):
        """(vertices, kept body contact pairs or None, threshold, energies) of one solved frame
        (with a template fit: the template's)."""
        if self.animation is not None:
            res = self.animation
            kept = [g.pairs_at(index) for g in res.contacts if g.keep and not g.is_ground]
            energies, threshold = res.energies[index], res.threshold
        else:
            res = self.results[index]
            kept = [np.asarray(g.pairs) for g in res.contacts if g.keep and not g.is_ground]
            energies, threshold = res.energies, res.threshold
        kept = [k.reshape(-1, 2) for k in kept if len(k)]
        pairs = np.concatenate(kept) if kept else None
        return self.solved[index], pairs, threshold, energies

    def _frame_groups(self, index):
        """The contact groups of one solved frame, with that frame's pairs."""
        from types import SimpleNamespace

        res = self.animation if self.animation is not None else self.results[index]
        return [SimpleNamespace(parts=g.parts, keep=g.keep, is_ground=g.is_ground,
                                pairs=g.pairs_at(index) if self.animation is not None else g.pairs)
                for g in res.contacts]

    def _on_character(self, row, index, pairs, threshold):
        """A template's metrics row -> the row shown for the fitted character: penetration,
        ground and volumes measured on its own mesh (``character_evaluator``), the contacts
        kept as solved on the template, each character vertex showing the contact state of
        the template vertex it is bound to most; and the share of the pairs kept on the
        character's own surface (``metrics.mapped_contacts``: each template vertex at the
        point of the character's surface where it sits, followed onto the result -- issue
        #13's measure), or None without pairs."""
        fit = self.inputs.fit
        own = self.character_evaluator(self.shown[index], per_vertex=True)
        carried = fit.binding.triangles[np.arange(fit.binding.n_vertices), np.argmax(fit.binding.weights, axis=1)]
        own["per_vertex"]["contact"] = row["per_vertex"]["contact"][carried]
        for key in ("contacts_kept_percent", "contact_pairs"):
            own[key] = row[key]
        kept = None
        if pairs is not None and len(pairs):
            kept = metrics.mapped_contacts(self._points, self.shown[index], pairs, threshold)["kept_percent"]
        return own, kept

    def _drive_character(self, target, solved, sample):
        """The character's own vertices (f, m, 3), world space, for solved templates (f, n, 3),
        streamed: a ``LazyFrames`` that drives a frame when the writer reads it (the binding
        evaluated and settled on the character's own surface, ``StoredFit.driver``: the same
        numbers as ``StoredFit.drive``), keeps the report's ``sample`` frames and measures each
        frame's part volumes on the way (``_volume_errors``): no (f, m, 3) array is held."""
        from ..core.volume import part_volumes

        inp = self.inputs
        drive = inp.fit.driver(target, inp.character_rest, inp.character_polygons, inp.root,
                               self.settings.ground_height, template_polygons=inp.polygons)
        layout, volumes = self.character_evaluator.layout, self.character_evaluator.target_volumes
        self._volume_errors = {}

        def frame(i):
            out = drive(solved[i])
            self._volume_errors[i] = np.abs((part_volumes(layout, out) - volumes) / np.abs(volumes)) * 100.0
            self.settled_mm, self.folds, self.folds_left = drive.deepest_mm, drive.folds, drive.folds_left
            return out
        return core.frame_store.LazyFrames(len(solved), len(inp.character_rest), frame, keep=sample)

    def _write(self, scene):
        source, posed, target = self._objects()
        frames = self.frames[:len(self.solved)]
        # a bake's result is one array already (no second copy of a long clip)
        solved = self.animation.frames if self.animation is not None else np.stack(self.solved)
        self._volume_errors = None
        self.shown = solved if self.inputs.fit is None else \
            self._drive_character(target, solved, _report_sample(len(frames)))
        setup = mesh_io.setup_key(self.kind, source, posed, target,
                                  frame=frames[0] if self.kind == 'POSE' else None)
        obj = mesh_io.write_result(target, frames, self.shown, setup, scene=scene,
                                   name=result_name(self.kind, posed, target, frames[0]))
        self.result_name = obj.name
        if self.inputs.fit is not None:  # the character's own modifiers (not the deforming ones)
            from .fit_store import copy_modifiers

            self.copied_modifiers = copy_modifiers(target, obj)
        self._report(scene, obj, frames)

    def _report(self, scene, obj, frames):
        from .energy_plot import write_plot

        inp = self.inputs
        fit_lines = []
        evaluator = metrics.Evaluator(inp.target_rest, inp.polygons, inp.parts, inp.root,
                                      ground=self.settings.ground_height)
        if inp.fit is not None:
            from .fit_store import far_line

            fit_lines = [f"Character: {plural(len(inp.character_rest), 'vertex', 'vertices')} of "
                         f"'{inp.target.name}' driven through its template fit; "
                         + far_line(inp.fit.binding.far_count),
                         f"Settled on the character's own surface: up to {self.settled_mm:.1f} mm inside "
                         "another part or the ground before, pushed out; "
                         + (f"{plural(self.folds, 'face')} folded by the binding repaired"
                            + (f", {self.folds_left} left" if self.folds_left else "")
                            if self.folds else "no face folded by the binding"),
                         "Fit: " + inp.fit.report.get("text", "no fit report")
                         + ("" if inp.fit.solve_local is None else
                            f"; {inp.fit.report.get('prepose', 'pre-posed')}, solved in the Source's pose")]
        count = len(frames)
        sample = _report_sample(count)
        rows, unmet, surface = [], {}, []
        for i in sample:
            vertices, pairs, threshold, _energies = self._frame_view(i)
            row = evaluator(vertices, contact_pairs=pairs, threshold=threshold, per_vertex=True)
            if inp.fit is not None:
                row, kept_on_surface = self._on_character(row, i, pairs, threshold)
                if kept_on_surface is not None:
                    surface.append(kept_on_surface)
            rows.append(row)
            for u in metrics.unmet_contacts(vertices, self._frame_groups(i), threshold,
                                            self.settings.ground_height):
                if u["parts"] not in unmet or u["farthest_mm"] > unmet[u["parts"]]["farthest_mm"]:
                    unmet[u["parts"]] = dict(u, frame=frames[i])
        # What the artist sees on the result: the worst over the evaluated frames (deepest
        # inside per vertex; a contact lost at any of them is lost).
        inside, contact = metrics.worst_per_vertex([r["per_vertex"] for r in rows])
        mesh_io.write_check_attributes(obj, inside, contact)
        worst_pen = max(rows, key=lambda r: r["max_depth_nonadjacent_mm"])
        worst_pair = max(zip(sample, rows), key=lambda fr: fr[1]["penetration_worst_pair_depth_mm"])
        kept_values = [r["contacts_kept_percent"] for r in rows if r["contacts_kept_percent"] is not None]
        pair_count = sum(r["contact_pairs"] for r in rows)
        worst_volume = max(rows, key=lambda r: r["volume_error_max_percent"])
        # Part volumes are cheap (a few ms a frame): held on every frame, not on the sample.
        from ..core.volume import part_volumes

        volumes_on = evaluator if inp.fit is None else self.character_evaluator
        target_volumes = volumes_on.target_volumes
        if self._volume_errors is not None:   # measured as the character's frames were driven
            volume_errors = np.array([self._volume_errors[i] for i in range(count)])
        else:
            volume_errors = np.array([np.abs((part_volumes(volumes_on.layout, vertices) - target_volumes)
                                             / np.abs(target_volumes)) for vertices in self.shown[:count]]) * 100.0
        worst_frame, worst_part = np.unravel_index(np.argmax(volume_errors), volume_errors.shape)
        seconds = time.perf_counter() - self.started
        where = f"frame {frames[0]}" if count == 1 else f"{count} frames ({frames[0]}-{frames[-1]})"
        lines = [
            f"Result: {obj.name}",
            f"Time: {seconds:.2f} s for {where}, solver {self.solve_seconds / count:.2f} s a frame",
            f"Penetration: {worst_pen['penetration_percent']:.2f} % of vertices, "
            f"deepest {worst_pen['max_depth_nonadjacent_mm']:.1f} mm (non-adjacent parts), "
            f"ground {worst_pen['ground_depth_mm']:.1f} mm",
            _contacts_line(kept_values, pair_count, surface, inp.target.name if inp.fit is not None else None),
            (f"Volume error: max {worst_volume['volume_error_max_percent']:.2f} % "
             f"({worst_volume['volume_worst_part']})" if count == 1 else
             f"Volume error: max {volume_errors.max():.2f} % ({volumes_on.layout.names[worst_part]}, "
             f"frame {frames[worst_frame]}; every frame)"),
            _worst_pair_line(worst_pair[1], frames[worst_pair[0]] if count > 1 else None),
        ]
        for u in sorted(unmet.values(), key=lambda u: -u["farthest_mm"]):
            # a kept contact the solver gave up rather than push a part inside another
            lines.append(f"Contact not kept: {u['parts']} {u['kept_percent']:.1f} % of {u['pairs']} pairs, "
                         f"up to {u['farthest_mm']:.0f} mm apart"
                         + (f" (frame {u['frame']})" if count > 1 else ""))
        if count > 1:
            lines.append(f"Penetration and contacts over {len(sample)} of {count} frames (worst shown)")
        if self.animation is not None and count > 1:
            motion = self.animation.sequence_metrics()
            skating = motion.get("foot_skating_mm_per_frame")
            lines.append("Foot skating: " + (f"{skating:.2f} mm a frame" if skating is not None
                                             else "no ground contact")
                         + f", jitter {motion['jitter_mm_per_frame2']:.2f} mm/frame²")
        lines += fit_lines
        from .source_topology import report_lines

        lines += report_lines(inp)
        lines += [f"Placement: {line}" for line in self.placement]
        lines.append("Rig: " + self.pivot_line[0].upper() + self.pivot_line[1:])
        if self.cancelled:
            lines.insert(1, f"Cancelled: kept {count} of {len(self.frames)} frames")
        self.report = lines
        settings = scene.shape_transfer
        settings.report_lines = "\n".join(lines)
        settings.report_result = obj
        # The first frame is solved from a cold start: its iterations tell the most.
        settings.report_plot = write_plot(self._frame_view(0)[3])
        settings.report_plot["cst_frame"] = frames[0]
