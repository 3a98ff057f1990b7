# SPDX-License-Identifier: GPL-3.0-or-later
"""The installable package: build it (linux-x64, cp311 only, to keep the download to one
wheel; cached in build/wheels), validate it with Blender's own builder, install it into a
fresh headless Blender with ``package_install_files`` and use the installed copy.

The install runs in a subprocess with its own user folders: this test session already has
the checkout enabled as ``bl_ext.user_default.contact_shape_transfer``.
"""

import json
import os
import pathlib
import subprocess
import sys
import textwrap
import tomllib
import zipfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
EXTENSION_ID = "contact_shape_transfer"

sys.path.insert(0, str(ROOT / "tools"))
import build  # noqa: E402  (tools/build.py: the builder's location and settings)

sys.path.remove(str(ROOT / "tools"))


def _env(tmp):
    env = dict(os.environ)
    env["BLENDER_USER_RESOURCES"] = str(tmp / "user" / "resources")
    env["XDG_CACHE_HOME"] = str(tmp / "user" / "cache")
    return env


@pytest.fixture(scope="module")
def package_zip(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("package")
    run = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "build.py"), "--platforms", "linux-x64",
         "--python-versions", "3.11", "--output-dir", str(tmp / "dist"),
         "--stage-dir", str(tmp / "stage")],
        capture_output=True, text=True, timeout=600, env=_env(tmp))
    assert run.returncode == 0, run.stdout + run.stderr
    version = tomllib.loads((ROOT / "blender_manifest.toml").read_text())["version"]
    path = tmp / "dist" / f"{EXTENSION_ID}-{version}-linux_x64.zip"
    assert path.exists(), run.stdout
    return path


def test_built_package_is_valid_and_holds_what_it_should(package_zip):
    run = subprocess.run([sys.executable, str(build.find_builder()), "validate", str(package_zip)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    with zipfile.ZipFile(package_zip) as zf:
        names = zf.namelist()
        manifest = tomllib.loads(zf.read("blender_manifest.toml").decode())
    top = {n.split("/")[0] for n in names}
    assert {"__init__.py", "core", "operators", "panels", "data", "wheels"} <= top
    assert not top & {"tests", "tools", "bench", "docs", ".ci", ".git", ".venv", "Makefile", "build"}
    assert "batch.py" in names  # the headless entry ships with the extension
    assert "data/topology.npz" in names and any(n.startswith("data/body_") for n in names)
    assert not any(n.endswith((".pyc",)) or "__pycache__" in n for n in names)
    wheels = [n for n in names if n.endswith(".whl")]
    assert len(wheels) == 1 and wheels[0].startswith("wheels/scipy-1.17") and "cp311" in wheels[0]
    assert "manylinux" in wheels[0]
    assert not any("numpy" in n for n in wheels)  # Blender ships numpy
    assert manifest["build"]["generated"]["platforms"] == ["linux-x64"]
    assert manifest["wheels"] == ["./" + wheels[0]]
    assert set(manifest["permissions"]) == {"files"}  # what the batch writes, nothing more
    # The committed manifest stays clean: the build wrote a copy.
    committed = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert "wheels" not in committed and "platforms" not in committed


INSTALL_SCRIPT = textwrap.dedent("""
    import importlib, json, os, pathlib, sys
    import bpy
    out = {}
    zip_path, user = sys.argv[1], pathlib.Path(sys.argv[2])
    out["install"] = list(bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="user_default", enable_on_install=True))
    name = "bl_ext.user_default.contact_shape_transfer"
    pkg = sys.modules[name]
    out["file"] = pkg.__file__
    out["enabled"] = name in bpy.context.preferences.addons
    local = user / "resources" / "extensions" / ".local"
    out["site"] = [str(p) for p in local.glob("lib/python*/site-packages") if (p / "scipy").is_dir()]
    core = importlib.import_module(name + ".core")
    bd = importlib.import_module(name + ".core.body_data")
    topo = bd.load_topology()
    src, tgt = bd.load_body("average_male"), bd.load_body("fat_male")
    posed = bd.skin(topo, src, bd.load_pose("average_male", "walk"), frames=[5])
    r = core.transfer_pose(src.rest, posed, tgt.rest, topo.polygons, topo.parts, topo.root,
                           core.Settings(max_iterations=3))
    v = r.vertices
    out["transfer"] = {"shape": list(v.shape), "finite": bool((v == v).all()),
                       "moved_from_target_rest": float(abs(v - tgt.rest).max()),
                       "moved_from_posed_source": float(abs(v - posed).max())}
    # The installed operators work on objects from the installed copy's data.
    scene = bpy.context.scene
    for role, verts in (("source", src.rest), ("posed_source", posed), ("target", tgt.rest)):
        mesh = bpy.data.meshes.new(role)
        mesh.from_pydata(verts.tolist(), [], topo.polygons.tolist())
        obj = bpy.data.objects.new(role, mesh)
        scene.collection.objects.link(obj)
        setattr(scene.shape_transfer, role, obj)
    out["check"] = list(bpy.ops.shape_transfer.check_inputs())
    print("RESULT " + json.dumps(out), flush=True)
    # Blender 4.2's bpy module segfaults at interpreter exit once a PointerProperty with a
    # Python poll callback was registered (properties.py has one): skip the teardown.
    os._exit(0)
""")


def test_installed_package_enables_and_works(package_zip, tmp_path):
    run = subprocess.run([sys.executable, "-c", INSTALL_SCRIPT, str(package_zip), str(tmp_path / "user")],
                         capture_output=True, text=True, timeout=300, env=_env(tmp_path))
    lines = [ln for ln in run.stdout.splitlines() if ln.startswith("RESULT ")]
    assert run.returncode == 0 and lines, run.stdout[-3000:] + run.stderr[-3000:]
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["install"] == ["FINISHED"] and out["enabled"]
    installed = pathlib.Path(out["file"]).resolve()
    assert installed.is_relative_to((tmp_path / "user").resolve())  # the copy, not the checkout
    assert out["check"] == ["FINISHED"]
    t = out["transfer"]  # core.transfer_pose ran inside the installed copy
    assert t["shape"] == [13380, 3] and t["finite"]
    assert t["moved_from_target_rest"] > 0.05 and t["moved_from_posed_source"] > 0.005
    # The headless entry runs from the installed extension folder.
    run = subprocess.run([sys.executable, str(installed.parent / "batch.py"), "--help"],
                         capture_output=True, text=True, timeout=120, env=_env(tmp_path))
    assert run.returncode == 0 and "--frames" in run.stdout, run.stderr
    # The bundled scipy wheel was unpacked and imports (with Blender's numpy) on its own.
    assert len(out["site"]) == 1
    site = out["site"][0]
    probe = subprocess.run(
        [sys.executable, "-c",
         "import sys; sys.path.insert(0, sys.argv[1]); import scipy, scipy.sparse.linalg, "
         "scipy.spatial; print(scipy.__version__, scipy.__file__)", site],
        capture_output=True, text=True, timeout=120, env=_env(tmp_path))
    assert probe.returncode == 0, probe.stderr
    version, where = probe.stdout.split()
    assert version.startswith("1.17.") and pathlib.Path(where).is_relative_to(site)
