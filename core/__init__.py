# SPDX-License-Identifier: GPL-3.0-or-later
"""The solver: plain numpy/scipy plus mathutils' BVHTree. Never imports bpy."""
