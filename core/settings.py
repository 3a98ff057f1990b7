# SPDX-License-Identifier: GPL-3.0-or-later
"""Solver settings: the paper's weights and the minimizers' controls."""

from dataclasses import dataclass

from . import errors

MINIMIZERS = ("fast", "paper")


@dataclass
class Settings:
    """Weights default to the paper's (Basset et al. 2019, section 4-5).

    Lengths are metres; the contact threshold is ``contact_threshold`` if set, else
    ``threshold_ratio`` times the body height (the source's when detecting
    contacts, the target's when attracting them).
    """

    minimizer: str = "fast"
    start: str = None                     # "source" (the paper) or "parts"; None: "source" for paper, "parts" for fast
    gamma_shape: float = 1.0
    gamma_volume: float = 1.0
    gamma_repulsion: float = 1.0
    gamma_attraction: float = 1.0
    gamma_ground_repulsion: float = 0.1
    gamma_ground_attraction: float = 0.1
    epsilon: float = 0.3                  # paper: vertex step length
    threshold_ratio: float = 0.01         # contact threshold / body height
    resting_contact_ratio: float = 0.15   # contacts of inner parts closer than this x height at rest are shape-driven (0: off)
    contact_threshold: float = None       # metres; overrides threshold_ratio
    ground_height: float = 0.0            # metres (z of the ground plane)
    use_ground: bool = True               # repel from and attract to the ground
    joint_radius_factor: float = 1.5      # seam neighbours overlap within this many seam radii of their joint
    max_iterations: int = None            # None: 500 for "paper", 5 for "fast"
    tolerance: float = 1e-4               # stop when |E_k - E_k-1| <= tolerance * E_k-1
    # fast minimizer
    proximal_weight: float = 0.05         # weight of the previous positions in the shape solve
    max_step_angle: float = 0.25          # fast: trust region, radians per part per Gauss-Newton step
    contact_steps: int = 2                # Gauss-Newton steps on the rotations per outer iteration
    attraction_margin: float = 0.3        # fast: pull kept pairs to (1 - margin) * threshold
    repulsion_boost: float = 1.0          # fast: repulsion weight factor in the rigid steps (no penetration wins)
    untangle_steps: int = 4               # fast: rigid steps before the loop while a vertex is deep inside
    untangle_depth: float = 0.01          # fast: ... deeper than this (m)
    final_separation: bool = True         # fast: end with rigid steps that only repel
    separation_steps: int = 6
    separation_depth: float = 0.001       # fast: push out only what is deeper than this (m)
    ground_boost: float = 10.0            # fast: ground repulsion weight factor in the rigid steps (paper: 0.1)
    reattach_steps: int = 0               # fast: after the push-out, rigid steps that attract without sinking in (the local contact step does this; 0: off)
    inside_never_attract: bool = False    # fast: vertices inside another part do not attract
    repulsion_margin: float = 0.0005      # fast: push penetrating vertices this far outside (m)
    motion_weight: float = 1e-4           # fast: damping per m^2 of vertex motion in the rigid steps
    local_steps: int = 3                  # fast: paper-style shape steps after each solve
    local_step: float = 0.5               # fast: their step length (the paper's epsilon)
    local_contact_rounds: int = 6         # fast: final non-rigid contact rounds (0: off)
    local_repair_rounds: int = 4          # fast: then rounds that only push out (while deeper than separation_depth)
    local_max_depth: float = 0.0015       # fast: ... prefer their states no deeper than this inside (m)
    local_contact_weight: float = 10.0    # fast: weight of their soft position constraints (per m^2)
    local_attraction_margin: float = 0.3  # fast: ... pulling kept pairs to (1 - margin) * threshold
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
        if self.minimizer not in MINIMIZERS:
            raise errors.TransferError(
                f"unknown minimizer {self.minimizer!r}; choose one of {', '.join(MINIMIZERS)}")
        if self.start not in (None, "source", "parts"):
            raise errors.TransferError(f"unknown start {self.start!r}; choose 'source' or 'parts'")
        for name in ("gamma_shape", "gamma_volume", "gamma_repulsion", "gamma_attraction",
                     "gamma_ground_repulsion", "gamma_ground_attraction", "epsilon", "threshold_ratio",
                     "tolerance", "proximal_weight", "resting_contact_ratio"):
            if not (getattr(self, name) >= 0):
                raise errors.TransferError(f"setting {name} must be >= 0, got {getattr(self, name)!r}")
        if not (self.max_height_ratio >= 1.0):   # NaN fails too; inf allowed (no limit)
            raise errors.TransferError(
                f"setting max_height_ratio must be >= 1 (inf: no limit), got {self.max_height_ratio!r}")
        return self

    def threshold(self, height):
        """Contact threshold in metres for a body of the given height (metres)."""
        if self.contact_threshold is not None:
            return float(self.contact_threshold)
        return float(self.threshold_ratio) * float(height)
