# SPDX-License-Identifier: GPL-3.0-or-later
"""Solver settings: the paper's weights and the minimizers' controls.

The fields are grouped (see ``CHECKS``, which range-checks each one):

- the paper's energy weights and step (gamma_*, epsilon),
- contacts and the ground (threshold_ratio, resting_contact_ratio,
  contact_threshold, ground_height, use_ground, joint_radius_factor),
- placement and units (max_height_ratio),
- the run (minimizer, start, max_iterations, tolerance, volume_steps),
- the fast minimizer's knobs (everything else; the paper minimizer ignores them).
"""

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

from . import errors

MINIMIZERS = ("fast", "paper")
STARTS = ("source", "parts")
#: Largest length anywhere in the solver (metres): 10 km, the coordinate limit too.
MAX_LENGTH = 1.0e4
#: Largest weight or weight factor accepted (a typo such as 1e30 is refused).
MAX_WEIGHT = 1.0e6
#: Largest iteration or step count accepted.
MAX_COUNT = 100000


@dataclass
class Settings:
    """Weights default to the paper's (Basset et al. 2019, section 4-5).

    Lengths are metres; the contact threshold is ``contact_threshold`` if set, else
    ``threshold_ratio`` times the body height (the source's when detecting
    contacts, the target's when attracting them).
    """

    # the run
    minimizer: str = "fast"
    start: str = None                     # "source" (the paper) or "parts"; None: "source" for paper, "parts" for fast
    # the paper's energy weights (Eq. 1) and vertex step: the paper's values
    gamma_shape: float = 1.0
    gamma_volume: float = 1.0
    gamma_repulsion: float = 1.0
    gamma_attraction: float = 1.0
    gamma_ground_repulsion: float = 0.1
    gamma_ground_attraction: float = 0.1
    epsilon: float = 0.3                  # paper: vertex step length
    # contacts and the ground
    threshold_ratio: float = 0.01         # contact threshold / body height
    resting_contact_ratio: float = 0.15   # contacts of inner parts closer than this x height at rest are shape-driven (0: off)
    contact_threshold: float = None       # metres; overrides threshold_ratio
    ground_height: float = 0.0            # metres (z of the ground plane)
    use_ground: bool = True               # repel from and attract to the ground
    joint_radius_factor: float = 1.5      # seam neighbours overlap within this many seam radii of their joint
    # the run
    max_iterations: int = None            # None: 500 for "paper", 5 for "fast"
    tolerance: float = 1e-4               # stop when |E_k - E_k-1| <= tolerance * E_k-1 (fast: also once the contacts are met; 0: never stop early)
    # the fast minimizer's knobs (not the paper's; each default's reason: docs/solver.md,
    # "Settings"); the paper minimizer ignores them
    proximal_weight: float = 0.05         # weight of the previous positions in the shape solve
    max_step_angle: float = 0.25          # fast: trust region, radians per part per Gauss-Newton step
    contact_steps: int = 2                # Gauss-Newton steps on the rotations per outer iteration
    attraction_margin: float = 0.3        # fast: pull kept pairs to (1 - margin) * threshold
    untangle_steps: int = 4               # fast: rigid steps before the loop while a vertex is deep inside
    untangle_depth: float = 0.01          # fast: ... deeper than this (m)
    separation_steps: int = 6             # fast: final rigid push-out steps while deeper than separation_depth (0: off)
    separation_depth: float = 0.001       # fast: push out only what is deeper than this (m)
    repulsion_margin: float = 0.0005      # fast: push penetrating vertices this far outside (m)
    motion_weight: float = 1e-4           # fast: damping per m^2 of vertex motion in the rigid steps
    local_steps: int = 3                  # fast: paper-style shape steps after each solve
    local_step: float = 0.5               # fast: their step length (the paper's epsilon)
    local_contact_rounds: int = 6         # fast: final non-rigid contact rounds (0: off)
    local_repair_rounds: int = 4          # fast: then rounds that only push out (while deeper than touch_depth; as many more while no state is shallow enough)
    local_max_depth: float = 0.0015       # fast: ... prefer their states no deeper than this inside (m)
    touch_depth: float = 0.0001           # fast: ... repair rounds go on while anything is deeper inside than this (m; animations: separation_depth)
    local_contact_weight: float = 10.0    # fast: weight of their soft position constraints (per m^2)
    local_rings: int = 8                  # fast: ... free vertices: constrained ones and this many rings around
    seam_rings: int = 4                   # fast: after the final rigid steps, heal the seams they turned over this many rings (0: off)
    local_reach: float = 0.10             # fast: ... pulling only pairs at most this much beyond the threshold (m)
    local_proximal_weight: float = 0.01   # fast: ... weight of the current positions there
    volume_steps: int = 3                 # Newton steps of the per-part volume correction
    max_height_ratio: float = 3.0         # refuse a Target/Source height ratio outside [1/r, r] (units; inf: no limit)

    def start_from(self):
        if self.start is not None:
            return self.start
        return "source" if self.minimizer == "paper" else "parts"

    def iterations(self):
        if self.max_iterations is not None:
            return int(self.max_iterations)
        return 500 if self.minimizer == "paper" else 5

    def check(self):
        """Check every field against ``CHECKS`` (type, finite, range, choices); return self.

        Raises SettingsError naming the field, the value and the allowed range."""
        for group, rows in CHECKS:
            for name, kind, allowed in rows:
                _check_field(name, getattr(self, name), kind, allowed, group)
        return self

    def threshold(self, height):
        """Contact threshold in metres for a body of the given height (metres)."""
        if self.contact_threshold is not None:
            return float(self.contact_threshold)
        return float(self.threshold_ratio) * float(height)


# What each field may hold, by group: (name, kind, allowed). kind: "float" (a finite
# real number), "int" (an integer, not a bool), "bool", "choice"; allowed: for numbers
# (low, high, low_open, high_open), for choices the tuple of values. A name in
# OPTIONAL may also be None (its docstring says what None means).
CHECKS = (
    ("paper weights", (
        ("gamma_shape", "float", (0.0, MAX_WEIGHT, False, False)),
        ("gamma_volume", "float", (0.0, MAX_WEIGHT, False, False)),
        ("gamma_repulsion", "float", (0.0, MAX_WEIGHT, False, False)),
        ("gamma_attraction", "float", (0.0, MAX_WEIGHT, False, False)),
        ("gamma_ground_repulsion", "float", (0.0, MAX_WEIGHT, False, False)),
        ("gamma_ground_attraction", "float", (0.0, MAX_WEIGHT, False, False)),
        ("epsilon", "float", (0.0, 1.0, False, False)),
    )),
    ("contacts and ground", (
        ("threshold_ratio", "float", (0.0, 0.25, True, False)),
        ("resting_contact_ratio", "float", (0.0, 1.0, False, False)),
        ("contact_threshold", "float", (0.0, 10.0, True, False)),
        ("ground_height", "float", (-MAX_LENGTH, MAX_LENGTH, False, False)),
        ("use_ground", "bool", None),
        ("joint_radius_factor", "float", (0.0, 100.0, True, False)),
    )),
    ("placement and units", (
        ("max_height_ratio", "float_or_inf", (1.0, math.inf, False, False)),   # inf: no limit
    )),
    ("run", (
        ("minimizer", "choice", MINIMIZERS),
        ("start", "choice", STARTS),
        ("max_iterations", "int", (1, MAX_COUNT, False, False)),
        ("tolerance", "float", (0.0, 1.0, False, False)),
        ("volume_steps", "int", (0, 100, False, False)),
    )),
    ("fast minimizer", (
        ("proximal_weight", "float", (0.0, MAX_WEIGHT, False, False)),
        ("max_step_angle", "float", (0.0, math.pi, True, False)),
        ("contact_steps", "int", (0, MAX_COUNT, False, False)),
        ("attraction_margin", "float", (0.0, 1.0, False, True)),
        ("untangle_steps", "int", (0, MAX_COUNT, False, False)),
        ("untangle_depth", "float", (0.0, 1.0, False, False)),
        ("separation_steps", "int", (0, MAX_COUNT, False, False)),
        ("separation_depth", "float", (0.0, 1.0, False, False)),
        ("repulsion_margin", "float", (0.0, 0.1, False, False)),
        ("motion_weight", "float", (0.0, MAX_WEIGHT, False, False)),
        ("local_steps", "int", (0, MAX_COUNT, False, False)),
        ("local_step", "float", (0.0, 1.0, False, False)),
        ("local_contact_rounds", "int", (0, MAX_COUNT, False, False)),
        ("local_repair_rounds", "int", (0, MAX_COUNT, False, False)),
        ("local_max_depth", "float", (0.0, 1.0, False, False)),
        ("touch_depth", "float", (0.0, 1.0, False, False)),
        ("local_contact_weight", "float", (0.0, MAX_WEIGHT, False, False)),
        ("local_rings", "int", (0, 1000, False, False)),
        ("seam_rings", "int", (0, 1000, False, False)),
        ("local_reach", "float", (0.0, 10.0, False, False)),
        ("local_proximal_weight", "float", (0.0, MAX_WEIGHT, False, False)),
    )),
)
OPTIONAL = ("start", "contact_threshold", "max_iterations")


def describe_range(kind, allowed, optional=False):
    """The allowed values as text: '[0, 1)', 'an integer in [1, 100000]', "'fast' or 'paper'"."""
    if kind == "bool":
        text = "True or False"
    elif kind == "choice":
        text = " or ".join(repr(c) for c in allowed)
    else:
        lo, hi, lo_open, hi_open = allowed
        text = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        if kind == "int":
            text = f"an integer in {text}"
    return text + (" or None" if optional else "")


def _check_field(name, value, kind, allowed, group=None, optional=None):
    """Raise SettingsError unless ``value`` is a valid ``kind`` within ``allowed``."""
    optional = name in OPTIONAL if optional is None else optional
    if value is None and optional:
        return
    where = f"setting {name}" + (f" ({group})" if group else "")
    rng = describe_range(kind, allowed, optional)

    def fail(why):
        raise errors.SettingsError(f"{where} = {value!r} {why}; allowed: {rng}", name, value, rng)

    if kind == "bool":
        if not isinstance(value, (bool, np.bool_)):
            fail(f"is {_kind_of(value)}, not True or False")
        return
    if kind == "choice":
        if not isinstance(value, str) or value not in allowed:
            fail("is not one of the choices")
        return
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        fail(f"is {_kind_of(value)}, not a number")
    if kind == "int" and not isinstance(value, numbers.Integral):
        fail(f"is {_kind_of(value)}, not an integer")
    if not math.isfinite(float(value)) and not (kind == "float_or_inf" and float(value) == math.inf):
        fail("is not finite")
    lo, hi, lo_open, hi_open = allowed
    v = float(value)
    if v < lo or v > hi or (lo_open and v == lo) or (hi_open and v == hi):
        fail("is out of range")


def _kind_of(value):
    if value is None:
        return "None"
    name = type(value).__name__
    return ("an " if name[:1] in "aeiou" else "a ") + name


def field_names():
    """Every field of Settings, in declaration order."""
    return tuple(f.name for f in fields(Settings))


def as_settings(settings):
    """The checked Settings of an entry point's ``settings`` argument.

    None: the defaults. A Settings: checked as is. A mapping of field names to values
    (e.g. ``{"max_iterations": 3}``): converted, unknown names refused naming the valid
    ones. Anything else: SettingsError."""
    if settings is None:
        return Settings().check()
    if isinstance(settings, Settings):
        return settings.check()
    if isinstance(settings, Mapping):
        names = field_names()
        unknown = [k for k in settings if k not in names]
        if unknown:
            import difflib
            hints = []
            for k in unknown:
                close = difflib.get_close_matches(str(k), names, n=1)
                hints.append(f"{k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
            raise errors.SettingsError(
                f"settings: unknown field(s) {', '.join(hints)}; the fields are {', '.join(names)}",
                str(unknown[0]), settings[unknown[0]], ", ".join(names))
        return Settings(**settings).check()
    raise errors.SettingsError(
        f"settings must be a core.Settings (or a dict of its fields), got {_kind_of(settings)}",
        "settings", settings, "core.Settings")
