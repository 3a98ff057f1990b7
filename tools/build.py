# SPDX-License-Identifier: GPL-3.0-or-later
"""Build the installable extension packages (``make build``).

Blender ships numpy but not scipy, so every package bundles the scipy wheels of
its platform (cp311 for Blender 4.2-5.0, cp313 for 5.1+). Steps:

1. ``pip download --only-binary=:all: --no-deps`` the scipy wheels for each
   platform and Python version into a cache outside git (``build/wheels``);
   wheels already there are not fetched again.
2. Copy the package (in a git checkout: the tracked files, so work in progress
   never ships; minus development folders) into a staging folder and write a build copy of ``blender_manifest.toml`` with the
   ``platforms`` and ``wheels`` lists (the committed manifest stays clean).
3. Run Blender's own extension builder (``bl_pkg/cli/blender_ext.py``, shipped
   in the ``bpy`` wheel; plain Python) with ``--split-platforms``: one zip per
   platform holding only that platform's wheels. numpy is not bundled.

Exclusions (tests, tools, bench, docs, ...) come from the manifest's
``[build] paths_exclude_pattern``; the builder applies them.
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import re
import shutil
import subprocess
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCIPY_VERSION = "1.17.1"
# Blender platform -> the pip platform tag asked for. pip also accepts older
# compatible tags (manylinux_2_27, earlier macOS), so the oldest usable wheel wins.
PLATFORM_TAGS = {
    "linux-x64": "manylinux_2_28_x86_64",
    "windows-x64": "win_amd64",
    "macos-arm64": "macosx_12_0_arm64",   # the OpenBLAS build: runs on macOS 12+, not only 14+
    "macos-x64": "macosx_10_14_x86_64",   # Intel Macs (Blender 4.2 LTS): scipy 1.17.1 has cp311 and cp313
}
PYTHON_VERSIONS = ("3.11", "3.13")


class BuildError(RuntimeError):
    pass


class MissingWheel(BuildError):
    """The registry has no scipy wheel for a platform and Python: that platform is left out."""


def find_builder() -> pathlib.Path:
    """Blender's extension builder inside the installed ``bpy`` module (not imported)."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.origin:
        raise BuildError("the bpy module is not installed in this Python: run `make env` first")
    found = sorted(pathlib.Path(spec.origin).parent.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise BuildError(f"no bl_pkg/cli/blender_ext.py under {pathlib.Path(spec.origin).parent}")
    return found[-1]


def wheel_matches(name: str, package: str, version: str, python: str, tag: str) -> bool:
    """True if ``name`` is a wheel of package==version for cpXY and the platform family of tag."""
    cp = "cp" + python.replace(".", "")
    m = re.fullmatch(rf"{package}-{re.escape(version)}-{cp}-{cp}-(.+)\.whl", name)
    if not m:
        return False
    plat = m.group(1)
    if tag.startswith("manylinux"):
        return "manylinux" in plat and plat.endswith("_x86_64")
    if tag.startswith("macosx"):
        # The architecture is everything after macosx_<major>_<minor>_: "x86_64" or "arm64".
        # (Matching only the tag's last "_" piece took "64" for both: the Intel zip got the
        # arm64 wheels and the arm64 zip got them twice.)
        want = re.fullmatch(r"macosx_\d+_\d+_(.+)", tag).group(1)
        have = re.fullmatch(r"macosx_\d+_\d+_(.+)", plat)
        return bool(have) and have.group(1) == want
    return plat == tag


def fetch_wheels(cache: pathlib.Path, platforms, pythons, version: str, log) -> list[pathlib.Path]:
    cache.mkdir(parents=True, exist_ok=True)
    wheels = []
    for platform in platforms:
        tag = PLATFORM_TAGS[platform]
        for py in pythons:
            have = [p for p in sorted(cache.glob("scipy-*.whl"))
                    if wheel_matches(p.name, "scipy", version, py, tag)]
            if not have:
                log(f"downloading scipy {version} for {platform}, Python {py}")
                cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--disable-pip-version-check",
                       "--only-binary=:all:", "--no-deps", "--implementation", "cp",
                       "--platform", tag, "--python-version", py, f"scipy=={version}", "-d", str(cache)]
                run = subprocess.run(cmd, capture_output=True, text=True)
                if run.returncode != 0 and "No matching distribution" in run.stderr:
                    raise MissingWheel(f"scipy {version} has no wheel for {platform}, Python {py}")
                if run.returncode != 0:
                    raise BuildError(f"pip download of scipy {version} ({platform}, {py}) failed: "
                                     + (run.stderr.strip().splitlines() or ["no output"])[-1])
                have = [p for p in sorted(cache.glob("scipy-*.whl"))
                        if wheel_matches(p.name, "scipy", version, py, tag)]
                if not have:
                    raise BuildError(f"pip downloaded no scipy {version} wheel for {platform}, Python {py}")
            wheels.append(have[0])
    return wheels


def _top_level_excludes(patterns) -> set[str]:
    """Names at the package root that the manifest excludes ("/name/" or "/name"):
    not copied into the staging folder at all (.venv alone is gigabytes)."""
    out = set()
    for p in patterns:
        m = re.fullmatch(r"/([^/*?\[]+)/?", p)
        if m:
            out.add(m.group(1))
    return out


def build_manifest_text(text: str, platforms, wheel_names) -> str:
    """The committed manifest plus the platforms and wheels lists."""
    data = tomllib.loads(text)
    for key in ("platforms", "wheels"):
        if key in data:
            raise BuildError(f"blender_manifest.toml already sets {key!r}: the build writes it; remove it")
    lines = [f"platforms = [{', '.join(repr(p).replace(chr(39), chr(34)) for p in platforms)}]",
             "# Written by tools/build.py: scipy for each platform and Python version; numpy ships with Blender.",
             "wheels = ["]
    lines += [f'  "./wheels/{w}",' for w in wheel_names]
    lines += ["]", ""]
    # Top-level keys must come before the first table header.
    m = re.search(r"^\[", text, flags=re.M)
    head, tail = (text[:m.start()], text[m.start():]) if m else (text, "")
    out = head.rstrip("\n") + "\n\n" + "\n".join(lines) + "\n" + tail
    tomllib.loads(out)  # still valid TOML
    return out


def package_files(skip) -> list[str]:
    """Files of the package, relative to the root: in a git checkout the tracked files (so
    work in progress never ships), else everything; minus the top-level names in ``skip``."""
    files = None
    if (ROOT / ".git").exists() and shutil.which("git"):
        run = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z"], capture_output=True)
        if run.returncode == 0:
            files = [f for f in run.stdout.decode().split("\0") if f and (ROOT / f).is_file()]
    if files is None:
        files = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*") if p.is_file()]
    return sorted(f for f in files
                  if f.split("/")[0] not in skip and f != "blender_manifest.toml"
                  and "__pycache__" not in f.split("/") and not f.endswith(".pyc"))


def stage(stage_dir: pathlib.Path, wheels, platforms) -> None:
    manifest_path = ROOT / "blender_manifest.toml"
    text = manifest_path.read_text(encoding="utf-8")
    data = tomllib.loads(text)
    skip = _top_level_excludes(data.get("build", {}).get("paths_exclude_pattern", []))
    skip |= {".git", ".venv", "build", "dist", "out"}
    if stage_dir.exists():
        shutil.rmtree(stage_dir)
    stage_dir.mkdir(parents=True)
    for rel in package_files(skip):
        dest = stage_dir / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, dest)
    (stage_dir / "wheels").mkdir()
    for w in wheels:
        shutil.copy2(w, stage_dir / "wheels" / w.name)
    (stage_dir / "blender_manifest.toml").write_text(
        build_manifest_text(text, platforms, [w.name for w in wheels]), encoding="utf-8")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--output-dir", type=pathlib.Path, default=ROOT / "dist",
                    help="where the zips go (default: dist/)")
    ap.add_argument("--wheel-cache", type=pathlib.Path, default=ROOT / "build" / "wheels",
                    help="downloaded wheels, reused between builds (default: build/wheels)")
    ap.add_argument("--stage-dir", type=pathlib.Path, default=ROOT / "build" / "stage",
                    help="staging copy of the package (default: build/stage)")
    ap.add_argument("--platforms", nargs="+", default=list(PLATFORM_TAGS), choices=list(PLATFORM_TAGS))
    ap.add_argument("--python-versions", nargs="+", default=list(PYTHON_VERSIONS))
    ap.add_argument("--scipy-version", default=SCIPY_VERSION)
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)

    def log(msg):
        if not args.quiet:
            print(f"build: {msg}", flush=True)

    try:
        builder = find_builder()
        platforms, wheels = [], []
        for platform in args.platforms:
            # A platform without a wheel for every Python is left out of the manifest (and
            # gets no zip) rather than shipped without scipy.
            try:
                wheels += fetch_wheels(args.wheel_cache, [platform], args.python_versions,
                                       args.scipy_version, log)
                platforms.append(platform)
            except MissingWheel as exc:
                log(f"leaving {platform} out: {exc}")
        if not platforms:
            raise BuildError("no platform has scipy wheels for every Python version")
        args.platforms = platforms
        stage_dir = args.stage_dir / "contact_shape_transfer"
        stage(stage_dir, wheels, args.platforms)
        log(f"staged {stage_dir} with {len(wheels)} wheel(s)")
        args.output_dir.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, str(builder), "build", "--source-dir", str(stage_dir),
               "--output-dir", str(args.output_dir), "--split-platforms"]
        run = subprocess.run(cmd, capture_output=True, text=True)
        if run.returncode != 0:
            raise BuildError("Blender's extension builder failed: "
                             + (run.stdout + run.stderr).strip().replace("\n", " | "))
        version = tomllib.loads((stage_dir / "blender_manifest.toml").read_text())["version"]
        for platform in args.platforms:
            z = args.output_dir / f"contact_shape_transfer-{version}-{platform.replace('-', '_')}.zip"
            if not z.exists():
                raise BuildError(f"the builder reported success but {z} is missing")
            log(f"{z}  {z.stat().st_size / 1e6:.1f} MB")
    except BuildError as exc:
        print(f"build: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
