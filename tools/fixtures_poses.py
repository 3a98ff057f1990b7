# SPDX-License-Identifier: GPL-3.0-or-later
"""Procedural pose parameters for the fixtures (contact-free poses and gait cycles).

Rotations follow ``core/body_data.py``: rotation vectors in rest world axes about each
bone's rest head. Hinge axes are derived from the reference body's rest bones
(``axes``), and the SAME numbers are used on every body for contact-free poses.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

FRONT = np.array([0.0, -1.0, 0.0])   # characters face -Y
UP = np.array([0.0, 0.0, 1.0])


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


class Rig:
    """Bone lookup and hinge axes on one body's rest skeleton."""

    def __init__(self, bone_names, heads, tails):
        self.names = list(bone_names)
        self.index = {n: i for i, n in enumerate(self.names)}
        self.heads, self.tails = np.asarray(heads), np.asarray(tails)

    def dir(self, bone):
        i = self.index[bone]
        return unit(self.tails[i] - self.heads[i])

    def flex_axis(self, bone, toward=FRONT):
        """Axis whose positive rotation swings the bone's direction toward ``toward``."""
        d = self.dir(bone)
        return unit(np.cross(d, toward))

    def elbow_axis(self, side):
        """Hinge axis of the elbow: positive rotation bends it further (the rest mesh
        already has the elbow bent ~45 degrees forward)."""
        return unit(np.cross(self.dir(f"upperarm02.{side}"), self.dir(f"lowerarm01.{side}")))

    def zeros(self, frames=1):
        return np.zeros((frames, len(self.names), 3))


def compose(*rotvecs):
    """Rotation vector of R1 . R2 . ... (R1 applied last)."""
    R = Rotation.identity()
    for r in rotvecs:
        R = R * Rotation.from_rotvec(r)
    return R.as_rotvec()


def arm_down_rotvec(rig: Rig, side: str, angle: float):
    """Rotate the whole arm about the front axis, bringing it from the A-pose toward the side."""
    sign = 1.0 if side == "L" else -1.0   # +Y rotation lowers the +X (left) arm
    return np.array([0.0, sign * angle, 0.0])


def a_pose_angle(rig: Rig, side="L"):
    """Angle (rad) between the upper arm and straight down, in the frontal plane."""
    d = rig.dir(f"upperarm01.{side}")
    return float(np.arctan2(abs(d[0]), -d[2]))


def arms_down(rig: Rig, angle: float, elbow=np.radians(-30.0)):
    rot = rig.zeros()
    for s in "LR":
        rot[0, rig.index[f"upperarm01.{s}"]] = arm_down_rotvec(rig, s, angle)
        rot[0, rig.index[f"lowerarm01.{s}"]] = elbow * rig.elbow_axis(s)
    return rot


def _bump(phase, centre, width):
    """Periodic Gaussian bump on the unit-cycle phase."""
    d = (phase - centre + 0.5) % 1.0 - 0.5
    return np.exp(-0.5 * (d / width) ** 2)


GAITS = {
    # degrees; hip = mean + amp * cos(2 pi phase); knee/ankle as bumps; arms swing opposite
    "walk": dict(frames=48, hip_mean=7.5, hip_amp=17.5, knee_base=5.0, knee_stance=12.0,
                 knee_swing=55.0, swing_centre=0.72, ankle_toeoff=-12.0, ankle_swing=6.0,
                 arm_swing=16.0, elbow=-20.0, lean=3.0, arm_down=0.8),
    "run": dict(frames=40, hip_mean=12.0, hip_amp=30.0, knee_base=15.0, knee_stance=25.0,
                knee_swing=90.0, swing_centre=0.68, ankle_toeoff=-20.0, ankle_swing=8.0,
                arm_swing=30.0, elbow=35.0, lean=9.0, arm_down=0.8),
}


def gait(rig: Rig, kind: str, arm_down_angle: float):
    """(f, b, 3) rotations of one procedural gait cycle (root translation comes from the
    ground rule in core.body_data)."""
    g = GAITS[kind]
    f = g["frames"]
    rot = rig.zeros(f)
    t = np.arange(f) / f
    deg = np.radians
    for s, off in (("L", 0.0), ("R", 0.5)):
        ph = (t + off) % 1.0
        hip = g["hip_mean"] + g["hip_amp"] * np.cos(2 * np.pi * ph)
        knee = (g["knee_base"] + g["knee_stance"] * _bump(ph, 0.15, 0.08)
                + g["knee_swing"] * _bump(ph, g["swing_centre"], 0.13))
        ankle = g["ankle_toeoff"] * _bump(ph, 0.58, 0.06) + g["ankle_swing"] * _bump(ph, 0.8, 0.1)
        hip_ax = rig.flex_axis(f"upperleg01.{s}")
        knee_ax = rig.flex_axis(f"lowerleg01.{s}", -FRONT)
        ankle_ax = rig.flex_axis(f"foot.{s}", UP)         # + = toes up
        rot[:, rig.index[f"upperleg01.{s}"]] = deg(hip)[:, None] * hip_ax
        rot[:, rig.index[f"lowerleg01.{s}"]] = deg(knee)[:, None] * knee_ax
        rot[:, rig.index[f"foot.{s}"]] = deg(ankle)[:, None] * ankle_ax
        # arm swings opposite to the same-side leg: forward when that leg is back
        swing = -g["arm_swing"] * np.cos(2 * np.pi * ph)
        down = arm_down_rotvec(rig, s, g["arm_down"] * arm_down_angle)
        for i in range(f):
            sw = deg(swing[i]) * np.array([-1.0, 0.0, 0.0])   # +: arm forward (-Y)
            rot[i, rig.index[f"upperarm01.{s}"]] = compose(sw, down)
        rot[:, rig.index[f"lowerarm01.{s}"]] = deg(g["elbow"]) * rig.elbow_axis(s)
    # forward lean of the trunk and a little counter-rotation of the chest
    rot[:, rig.index["spine04"]] = deg(g["lean"]) * np.array([-1.0, 0.0, 0.0])
    twist = 4.0 * np.sin(2 * np.pi * t)
    rot[:, rig.index["spine02"]] = deg(twist)[:, None] * UP
    return rot


def sitting_legs(rig: Rig, rot, hip=np.radians(88.0), knee=np.radians(88.0)):
    """Thighs horizontal forward, shins vertical: sitting on an implied chair."""
    for s in "LR":
        rot[:, rig.index[f"upperleg01.{s}"]] = hip * rig.flex_axis(f"upperleg01.{s}")
        rot[:, rig.index[f"lowerleg01.{s}"]] = knee * rig.flex_axis(f"lowerleg01.{s}", -FRONT)
    return rot
