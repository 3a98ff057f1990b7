# SPDX-License-Identifier: GPL-3.0-or-later
"""Measure the "skeletal copy" failure on the generated fixtures and record it.

    .venv/blender-5.0.1/bin/python tools/fixtures_report.py

The average male's contact-pose joint angles copied unchanged to other bodies
(core.body_data.skeletal_copy rule), measured like the per-body solutions: depth of the
hand inside the rest of the body (ray parity), vertices inside, and the palm gap.
Results are merged into tests/data/measurements.json under "skeletal_copy".
"""

from __future__ import annotations

import sys

import make_fixtures as mf
import fixtures_geometry as geo
import fixtures_ik as fik

SIDES = {"hand_on_belly": "R", "hand_on_shoulder": "R", "arms_crossed": "LR", "sitting": "LR"}


def main():
    bd = mf.bd
    topo = bd.load_topology()
    src_name = "average_male"
    results = {}
    for pose_name, sides in SIDES.items():
        if pose_name not in bd.list_poses(src_name):
            continue
        src = bd.load_pose(src_name, pose_name)
        for target in bd.list_bodies():
            if target == src_name:
                continue
            body = bd.load_body(target)
            T = bd.ground_root_translation(topo, body, src.rotations)
            info = {}
            for side in sides:
                m = fik.measure(topo, body, side, src.rotations, T, geo)
                info.update({f"{k}_{side}": v for k, v in m.items()})
            results[(f"{src_name}->{target}", pose_name)] = info
            print(f"skeletal copy {pose_name} {src_name} -> {target}: "
                  + ", ".join(f"{k} {v:.1f}" for k, v in info.items()))
    wrapped = {(k[0], "skeletal_copy/" + k[1]): v for k, v in results.items()}
    mf.record(wrapped)
    return 0


if __name__ == "__main__":
    sys.exit(main())
