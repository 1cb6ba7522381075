"""Helpers for Blender tests: a fresh empty scene in this process, and code run in a
FRESH Blender (a subprocess) for tests that need global state of their own
(bpy can be imported once per process; user resources are fixed at import).

Inside a Blender binary (tests/blender_runner.py) the subprocess is that binary
(``blender -b --factory-startup --python-expr``); with the bpy module it is this
interpreter (``python -c``).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
RESULT_TAG = "CI_RESULT_JSON "


def fresh_scene():
    """Reset to an empty factory scene and return it (imports bpy in this process)."""
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    return bpy.context.scene


def inside_blender_binary() -> bool:
    """True when running inside a Blender executable (bpy module mode has no binary_path)."""
    bpy = sys.modules.get("bpy")
    return bool(bpy is not None and getattr(bpy.app, "binary_path", ""))


def run_in_fresh_blender(code: str, env: dict | None = None, timeout: float = 600) -> dict:
    """Run ``code`` in a new Blender process; it reports by calling ``report(dict)``.

    Returns that dict; fails the test (with the process output) when the process
    fails or reports nothing.  The repository root is on sys.path.
    """
    prelude = textwrap.dedent(f"""
        import json, sys
        sys.path.insert(0, {str(REPO)!r})
        def report(d):
            print({RESULT_TAG!r} + json.dumps(d), flush=True)
        def _finish():
            # The bpy 4.2 MODULE segfaults at interpreter exit once a Python class with
            # methods has been registered (an Operator or Panel still registered, or any
            # PropertyGroup with a method, even unregistered); 5.x exits cleanly.
            # The work is done and reported: skip that teardown.
            import os, sys
            bpy = sys.modules.get("bpy")
            if bpy is not None and not bpy.app.binary_path and bpy.app.version < (4, 3, 0):
                sys.stdout.flush(); sys.stderr.flush()
                os._exit(0)
    """)
    full = prelude + textwrap.dedent(code) + "\n_finish()\n"
    e = dict(os.environ)
    e.pop("PYTHONSTARTUP", None)
    if env:
        e.update(env)
    if inside_blender_binary():
        import bpy
        cmd = [bpy.app.binary_path, "-b", "--factory-startup", "--python-exit-code", "1",
               "--python-expr", full]
    else:
        cmd = [sys.executable, "-c", full]
    p = subprocess.run(cmd, cwd=REPO, env=e, capture_output=True, text=True, timeout=timeout)
    out = p.stdout + p.stderr
    lines = [ln[len(RESULT_TAG):] for ln in p.stdout.splitlines() if ln.startswith(RESULT_TAG)]
    if p.returncode != 0 or not lines:
        tail = "\n".join(ln for ln in out.splitlines() if "leaked" not in ln)[-4000:]
        pytest.fail(f"fresh Blender process failed (exit {p.returncode}):\n{tail}")
    return json.loads(lines[-1])
