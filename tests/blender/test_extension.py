"""The extension builds with Blender's own tool (--split-platforms), validates, installs
into an isolated user extension repository, and registers/unregisters cleanly twice.

Checks whatever the add-on defines: every module in ``cloud_inverse.blender._modules``
must have a ``classes`` tuple, each class registered after enable and none after
disable, and the preferences found under the add-on's module name.  Wheels are cached in wheels/ (the first run downloads ~250 MB).
"""
from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from bpy_helpers import REPO, inside_blender_binary, run_in_fresh_blender

pytestmark = pytest.mark.blender

PLATFORMS = {"linux_x64": "manylinux", "windows_x64": "win_amd64", "macos_arm64": "macosx"}
MODULE = "bl_ext.user_default.cloud_inverse"


@pytest.fixture(scope="module")
def zips(tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("dist")
    if inside_blender_binary():
        import bpy
        cmd = [bpy.app.binary_path, "--command", "extension", "build", "--split-platforms",
               "--source-dir", str(REPO), "--output-dir", str(out)]
        subprocess.run([sys.executable, str(REPO / "scripts" / "fetch_wheels.py")], check=True)
    else:
        cmd = [sys.executable, str(REPO / "scripts" / "build_extension.py"), "--out", str(out)]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=1800)
    assert p.returncode == 0, f"build failed:\n{(p.stdout + p.stderr)[-3000:]}"
    found = {z.stem.split("-")[-1]: z for z in out.glob("cloud_inverse-*.zip")}
    assert set(found) == set(PLATFORMS), f"zips built: {sorted(found)}"
    return found


def test_zips_hold_the_addon_and_only_their_platform_wheels(zips):
    for plat, z in zips.items():
        names = zipfile.ZipFile(z).namelist()
        assert "blender_manifest.toml" in names and "__init__.py" in names
        assert "cloud_inverse/core/scene.py" in names and "cloud_inverse/blender/__init__.py" in names
        for banned in ("tests/", "scripts/", ".venv", "dist/", ".git/", ".ci/", "__pycache__"):
            assert not any(n.startswith(banned) or f"/{banned}" in n for n in names), (plat, banned)
        wheels = [n for n in names if n.endswith(".whl")]
        assert not any(Path(w).name.startswith("numpy") for w in wheels)
        others = [t for p, t in PLATFORMS.items() if p != plat]
        assert not any(t in w for w in wheels for t in others), (plat, wheels)
        for pkg in ("opencv_contrib_python_headless", "pyopencl"):
            assert any(Path(w).name.startswith(pkg) for w in wheels), (plat, pkg)
        assert sum(Path(w).name.startswith("pyopencl-") for w in wheels) == 2  # cp311 + cp313


def test_validate_passes(zips):
    if inside_blender_binary():
        import bpy
        cmd = [bpy.app.binary_path, "--command", "extension", "validate"]
    else:
        sys.path.insert(0, str(REPO / "scripts"))
        from build_extension import find_blender_ext
        cmd = [sys.executable, str(find_blender_ext()), "validate"]
    for target in [REPO, *zips.values()]:
        p = subprocess.run([*cmd, str(target)], capture_output=True, text=True)
        assert p.returncode == 0, (p.stdout + p.stderr)[-2000:]


CHECK_CLASSES = r"""
import importlib, bpy, addon_utils
def raise_error(ex):
    raise ex
def addon_classes():
    pkg = importlib.import_module(MODULE + ".cloud_inverse.blender")
    out = []
    for m in pkg._modules:
        assert isinstance(getattr(m, "classes", None), tuple), f"{m.__name__} has no classes tuple"
        out += list(m.classes)
    return out
def registered(cls):
    if hasattr(cls, "is_registered"):
        return bool(cls.is_registered)
    return getattr(bpy.types, getattr(cls, "bl_idname", cls.__name__), None) is cls
def enabled():
    return MODULE in bpy.context.preferences.addons.keys()
def cycle(log):
    mod = addon_utils.enable(MODULE, default_set=True, handle_error=raise_error)
    assert mod is not None and enabled()
    classes = addon_classes()
    bad = [c.__name__ for c in classes if not registered(c)]
    assert not bad, f"not registered after enable: {bad}"
    # the preferences belong to the add-on's own module (their bl_idname)
    assert bpy.context.preferences.addons[MODULE].preferences is not None, "no add-on preferences"
    addon_utils.disable(MODULE, default_set=True, handle_error=raise_error)
    assert not enabled()
    bad = [c.__name__ for c in classes if registered(c)]
    assert not bad, f"still registered after disable: {bad}"
    log.append(len(classes))
"""


def test_install_enable_register_unregister_twice(zips, tmp_path):
    plat = {"linux": "linux_x64", "win32": "windows_x64", "darwin": "macos_arm64"}.get(sys.platform)
    if plat not in zips:
        pytest.skip(f"no zip for this platform ({sys.platform})")
    res = tmp_path / "user_resources"
    pyver = f"python{sys.version_info[0]}.{sys.version_info[1]}"
    # Must exist before bpy starts, or the venv's cv2/pyopencl shadow the bundled wheels.
    site = res / "extensions" / ".local" / "lib" / pyver / "site-packages"
    site.mkdir(parents=True)
    env = {"BLENDER_USER_RESOURCES": str(res)}
    first = run_in_fresh_blender(f"MODULE = {MODULE!r}\n" + CHECK_CLASSES + f"""
import sys
res = bpy.ops.extensions.package_install_files(filepath={str(zips[plat])!r}, repo="user_default",
                                               enable_on_install=True)
assert "FINISHED" in res, res
assert enabled(), "not enabled after install"
import cv2, pyopencl
# Ask for OpenCL platforms while enabled: Blender removes an extension's wheels from
# .local on disable, and pocl's library is only loaded at the first query.
try:
    n_platforms, ocl_error = len(pyopencl.get_platforms()), ""
except Exception as e:
    n_platforms, ocl_error = 0, repr(e)
log = []
addon_utils.disable(MODULE, default_set=True, handle_error=raise_error)
cycle(log); cycle(log)
report(dict(cycles=log, cv2=cv2.__file__, pyopencl=pyopencl.__file__, ocl_platforms=n_platforms, ocl_error=ocl_error))
""", env=env)
    assert first["cycles"] == [first["cycles"][0]] * 2
    assert first["cv2"].startswith(str(site)) and first["pyopencl"].startswith(str(site))
    if plat == "linux_x64":
        assert first["ocl_platforms"] >= 1, f"bundled pocl gives no OpenCL platform: {first['ocl_error']}"
    # A later session (the bpy module does not load saved preferences, so enable it
    # explicitly, as the headless tests and farms do): enable/disable works twice more.
    second = run_in_fresh_blender(f"MODULE = {MODULE!r}\n" + CHECK_CLASSES + """
import addon_utils
log = []
cycle(log); cycle(log)
report(dict(cycles=log))
""", env=env)
    assert second["cycles"] == first["cycles"]
