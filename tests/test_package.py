# SPDX-License-Identifier: GPL-3.0-or-later
"""The installable packages: build them as ``make build`` does (every platform, cp311 and
cp313; the wheels are cached in build/wheels), validate each with Blender's own builder and
check its wheels, install the Linux one into a fresh headless Blender with
``package_install_files`` and use the installed copy.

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


# The wheel each platform's zip must carry, by its platform tag (independent of build.py).
WHEEL_PLATFORM = {
    "linux-x64": r"manylinux_\d+_\d+_x86_64(\.manylinux_\d+_\d+_x86_64)*",
    "windows-x64": r"win_amd64",
    "macos-arm64": r"macosx_\d+_\d+_arm64",
    "macos-x64": r"macosx_\d+_\d+_x86_64",
}
PYTHONS = ("cp311", "cp313")  # Blender 4.2-5.0, and 5.1+


@pytest.fixture(scope="module")
def package_zips(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("package")
    run = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "build.py"), "--output-dir", str(tmp / "dist"),
         "--stage-dir", str(tmp / "stage")],
        capture_output=True, text=True, timeout=900, env=_env(tmp))
    assert run.returncode == 0, run.stdout + run.stderr
    version = tomllib.loads((ROOT / "blender_manifest.toml").read_text())["version"]
    zips = {p: tmp / "dist" / f"{EXTENSION_ID}-{version}-{p.replace('-', '_')}.zip" for p in build.PLATFORM_TAGS}
    assert sorted(x.name for x in (tmp / "dist").iterdir()) == sorted(z.name for z in zips.values()), run.stdout
    return zips


@pytest.fixture(scope="module")
def package_zip(package_zips):
    return package_zips["linux-x64"]


def test_wheel_match_tells_the_mac_architectures_apart():
    names = {"x64": "scipy-1.17.1-cp311-cp311-macosx_10_14_x86_64.whl",
             "arm64": "scipy-1.17.1-cp311-cp311-macosx_12_0_arm64.whl"}
    for platform, arch in (("macos-x64", "x64"), ("macos-arm64", "arm64")):
        tag = build.PLATFORM_TAGS[platform]
        assert [k for k, n in names.items() if build.wheel_matches(n, "scipy", "1.17.1", "3.11", tag)] == [arch]
        assert not build.wheel_matches(names[arch], "scipy", "1.17.1", "3.13", tag)


@pytest.mark.parametrize("platform", list(WHEEL_PLATFORM))
def test_every_platform_zip_holds_its_own_wheels_and_validates(package_zips, platform):
    """Exactly one scipy wheel per supported Python, of the zip's own platform, listed once."""
    import re
    path = package_zips[platform]
    run = subprocess.run([sys.executable, str(build.find_builder()), "validate", str(path)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        manifest = tomllib.loads(zf.read("blender_manifest.toml").decode())
    wheels = sorted(n for n in names if n.endswith(".whl"))
    assert len(wheels) == len(set(wheels)) == len(PYTHONS), wheels
    for cp, wheel in zip(PYTHONS, wheels):
        assert re.fullmatch(rf"wheels/scipy-1\.17\.\d+-{cp}-{cp}-{WHEEL_PLATFORM[platform]}\.whl", wheel), wheel
    generated = manifest["build"]["generated"]  # what Blender installs from this zip
    assert generated["platforms"] == [platform]
    assert sorted(generated["wheels"]) == ["./" + w for w in wheels]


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
    assert "farm/flamenco_contact_shape_transfer.js" in names and "farm/openjd.py" in names
    wheels = sorted(n for n in names if n.endswith(".whl"))
    assert [w.split("-")[2] for w in wheels] == list(PYTHONS) and all("manylinux" in w for w in wheels)
    assert not any("numpy" in n for n in wheels)  # Blender ships numpy
    assert manifest["build"]["generated"]["platforms"] == ["linux-x64"]
    assert sorted(manifest["build"]["generated"]["wheels"]) == ["./" + w for w in wheels]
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
