"""Run the test suite INSIDE a Blender executable (what artists and farms run):

    blender -b --factory-startup --python-exit-code 1 --python tests/blender_runner.py -- [pytest args]

Without pytest args it runs the Blender tests (``-m blender``) of tests/.  Blender's
own Python has no pytest: this script adds the site-packages of a virtual environment
with the same Python version (``$CLOUD_INVERSE_VENV``, else ``.venv`` or
``.venv-bpy42`` of the repository) AFTER Blender's own paths, so Blender's numpy and
OpenVDB win and pytest, cv2, pyopencl come from the venv.  Exits with pytest's code.
With the bpy module instead of a binary (``python tests/blender_runner.py -- ...``) it
simply runs pytest in that interpreter.
"""
from __future__ import annotations

import importlib.machinery
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _add_venv_site_packages() -> None:
    pyver = f"python{sys.version_info[0]}.{sys.version_info[1]}"
    cands = [os.environ.get("CLOUD_INVERSE_VENV"), REPO / ".venv", REPO / ".venv-bpy42"]
    for c in cands:
        if not c:
            continue
        site = Path(c) / "lib" / pyver / "site-packages"
        if site.is_dir():
            if str(site) not in sys.path:
                sys.path.append(str(site))
            return
    raise SystemExit(f"blender_runner: no virtual environment with {pyver} site-packages found "
                     f"(set CLOUD_INVERSE_VENV; Blender's Python is {sys.version.split()[0]})")


def main() -> int:
    import bpy
    # importlib.util.find_spec('bpy') (conftest, core/vdb) raises on a module without a spec.
    if getattr(bpy, "__spec__", None) is None:
        bpy.__spec__ = importlib.machinery.ModuleSpec("bpy", None, origin="built-in")
    try:
        import pytest  # noqa: F401
    except ImportError:
        _add_venv_site_packages()
    import pytest
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    if not argv:
        argv = ["-q", "-rs", "-m", "blender", str(REPO / "tests")]
    os.chdir(REPO)
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    print(f"blender_runner: Blender {bpy.app.version_string} ({bpy.app.binary_path}), pytest {' '.join(argv)}",
          flush=True)
    return int(pytest.main(argv))


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    # sys.exit inside --python is honoured by Blender; os._exit guarantees the code.
    os._exit(code)
