# SPDX-License-Identifier: GPL-3.0-or-later
"""Typed errors raised by the solver's validation (before any work is done)."""


class TransferError(ValueError):
    """Base class: the inputs cannot be transferred as given."""


class VertexCountMismatch(TransferError):
    """Source rest, source posed and target rest have different vertex counts."""


class PolygonMismatch(TransferError):
    """The polygon lists differ, or index vertices that do not exist."""


class PartAssignmentError(TransferError):
    """A vertex is in no part, in two parts, or a part index is out of range."""


class EmptyPartError(TransferError):
    """A part has no vertices."""


class PartTreeError(TransferError):
    """The parts are not connected into one tree, or the root is unknown."""


class OpenPartSurfaceError(TransferError):
    """A part's surface is not watertight after closing its seams."""


class NonFiniteError(TransferError):
    """NaN or infinite coordinates."""


class CoordinateRangeError(NonFiniteError):
    """Coordinates farther than ``MAX_COORDINATE`` (10 km) from the origin: what a
    clamped infinity looks like (Blender stores inf as 3.4e38)."""


class SettingsError(TransferError):
    """A setting or option is of the wrong type or outside its allowed range.

    ``field``: its name; ``value``: the value given; ``allowed``: the allowed range
    or choices, as text (the message names all three)."""

    def __init__(self, message, field=None, value=None, allowed=None):
        super().__init__(message)
        self.field, self.value, self.allowed = field, value, allowed


class InputTypeError(TransferError, TypeError):
    """An argument has the wrong type, shape or dtype (the message names the argument)."""


class DegenerateFaceError(TransferError):
    """A face repeats a vertex or has (near) zero area."""


class ContactError(TransferError):
    """Contact groups reference vertices or parts that do not exist."""


class DependencyError(TransferError):
    """mathutils.bvhtree is not importable (import bpy before calling the solver)."""


class Cancelled(Exception):
    """A ``progress`` callback asked to stop (not an input error: nothing is returned)."""


class PartIslandError(PartAssignmentError):
    """A part is more than one connected piece of surface (e.g. one group holding both hands)."""


class PlacementError(TransferError):
    """The scene's placement cannot be read: the Source's standard pose does not stand along Z."""


class UnitsError(TransferError):
    """The sizes do not match: a Target/Source height ratio out of range, or a posed source scaled."""
