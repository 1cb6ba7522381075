"""Run a bpy script in a fresh interpreter (the add-on registers classes and loads files:
global state that must not leak between tests) and return the JSON it prints last."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

from conftest import REPO

PRELUDE = f"""
import os, sys, json, tempfile
sys.path.insert(0, {str(REPO)!r})
TMP = tempfile.mkdtemp(prefix="ci_test_")
os.environ["CLOUD_INVERSE_CACHE"] = os.path.join(TMP, "cache")
import numpy as np
import bpy
from cloud_inverse import blender as B
B.register()
bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)

def emit(obj):
    print("RESULT " + json.dumps(obj, default=float))
"""


def run_bpy(body: str, timeout: float = 600) -> dict:
    # os._exit: the bpy 4.2 wheel can crash in interpreter teardown (SIGSEGV after
    # everything ran); the result is already printed, so skip the teardown
    code = PRELUDE + textwrap.dedent(body) + "\nsys.stdout.flush()\nos._exit(0)\n"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout)
    lines = [l for l in p.stdout.splitlines() if l.startswith("RESULT ")]
    if p.returncode != 0 or not lines:
        raise AssertionError(f"bpy script failed (rc {p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
    return json.loads(lines[-1][7:])


def _have_openvdb() -> bool:
    try:
        from cloud_inverse.core.io.vdb import have_openvdb
        return bool(have_openvdb())
    except Exception:
        return False


#: tests that write or read a .vdb (reading the cloud into the precompute needs OpenVDB's
#: Python module, which the bpy 4.2 wheel lacks; Blender 4.2 itself renders .vdb files)
needs_openvdb = __import__("pytest").mark.skipif(
    not _have_openvdb(), reason="OpenVDB's Python module is not in this bpy wheel (bpy 4.2): no .vdb I/O")
