# SPDX-License-Identifier: GPL-3.0-or-later
"""The solver: plain numpy/scipy plus mathutils' BVHTree. Never imports bpy.

Public API: Settings, detect_contacts, transfer_pose, validate, ContactGroup,
TransferResult, the typed errors, and the geometry primitives. Every public
function checks its arguments first (``core.inputs``, ``Settings.check``,
``check_animation_options``) and raises a typed error naming the argument
(docs/inputs.md); ``compare_polygons`` compares two polygon lists as meshes.
"""

from . import errors, mesh, parts, volume, inside
from .errors import TransferError
from .mesh import triangulate, unique_edges, uniform_laplacian, vertex_normals, local_frames
from .parts import PartLayout, part_layout, closed_surface, joints
from .volume import part_volumes
from .inside import inside_mask
from .settings import Settings
from .contacts import ContactGroup, detect_contacts
from .validate import validate
from .transfer import TransferResult, transfer_pose
from .animation import (AnimationContactGroup, AnimationResult, Cancelled,
                        detect_animation_contacts, transfer_animation)
from .animation import check_animation_options
from .errors import SettingsError, InputTypeError
from .face_sets import compare_polygons
from . import metrics, body_data
from . import template_fit, binding, settle, source_fit
from . import placement
from . import frame_store
