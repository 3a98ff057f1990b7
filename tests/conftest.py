# SPDX-License-Identifier: GPL-3.0-or-later
"""Run every test inside real Blender (the PyPI ``bpy`` module), with the
checkout loaded the way Blender loads an installed extension.

Before ``bpy`` is imported, Blender's user folders are pointed at a temporary
directory (nothing is written to the home folder), the checkout is linked into
that folder's ``user_default`` extension repository, and the extension is
enabled as ``bl_ext.user_default.<id>``: relative imports, ``__package__`` and
registration are exercised exactly as in a user's Blender. Each test starts
from an empty scene.

Import the package in tests as ``bl_ext.user_default.contact_shape_transfer``
(see ``PACKAGE``), never as a plain top-level name, so there is one copy of it.
"""

import atexit
import os
import pathlib
import shutil
import sys
import tempfile

import pytest

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
EXTENSION_ID = "contact_shape_transfer"
EXTENSION_REPO = "user_default"
PACKAGE = f"bl_ext.{EXTENSION_REPO}.{EXTENSION_ID}"

_user_dir = pathlib.Path(tempfile.mkdtemp(prefix="cst-blender-user-"))
atexit.register(shutil.rmtree, _user_dir, ignore_errors=True)
os.environ["BLENDER_USER_RESOURCES"] = str(_user_dir / "resources")
os.environ["XDG_CACHE_HOME"] = str(_user_dir / "cache")
_repo_dir = _user_dir / "resources" / "extensions" / EXTENSION_REPO
_repo_dir.mkdir(parents=True)
(_repo_dir / EXTENSION_ID).symlink_to(REPO_ROOT, target_is_directory=True)

import bpy  # noqa: E402  (must come after the environment is set)
import addon_utils  # noqa: E402


def enable_extension():
    """Enable the checkout as an extension; return its package module."""
    module = addon_utils.enable(PACKAGE, default_set=True, handle_error=_raise)
    if module is None:
        raise RuntimeError(f"Blender could not enable {PACKAGE}")
    return module


def disable_extension():
    addon_utils.disable(PACKAGE, default_set=True, handle_error=_raise)


def _raise(exception):
    raise exception


enable_extension()


def pytest_report_header(config):
    return f"Blender {bpy.app.version_string} (bpy module), extension {PACKAGE} from {REPO_ROOT}"


@pytest.fixture(autouse=True)
def empty_scene():
    """Every test starts from an empty file; the extension stays enabled."""
    bpy.ops.wm.read_homefile(use_empty=True)
    yield


@pytest.fixture
def package():
    return sys.modules[PACKAGE]


_exit_status = 0


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session, exitstatus):
    global _exit_status
    _exit_status = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    # Blender 4.2's bpy module segfaults while the interpreter exits once any
    # PointerProperty with a `poll` callback was registered (even after
    # unregistering; 5.0 is fine). Measured with a 10-line script, independent
    # of this add-on. Everything has been reported by now: leave without
    # running the module's teardown, keeping pytest's exit status.
    if bpy.app.version < (4, 3, 0):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_exit_status)
