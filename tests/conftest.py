"""Shared fixtures. Third-party data is read from ../shared/data beside the checkout
(never copied into the repository); tests that need it skip when it is absent."""
from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("CLOUD_INVERSE_DATA", REPO.parent / "shared" / "data"))

HAVE_BPY = importlib.util.find_spec("bpy") is not None

# Test helpers shared by tests/core, tests/blender and tests/reference (bpy_helpers,
# blender_subprocess, helpers_volumes) are imported by their plain module names.
sys.path.insert(0, str(Path(__file__).resolve().parent / "support"))


def shared_file(rel: str) -> Path:
    """Path of a file in ../shared/data, or skip the test with the reason."""
    p = SHARED_DATA / rel
    if not p.exists():
        pytest.skip(f"shared data not found: {p} (CI lays ../shared/data beside the checkout)")
    return p


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data folder not found: {SHARED_DATA}")
    return SHARED_DATA


def pytest_collection_modifyitems(config, items):
    if HAVE_BPY:
        return
    skip = pytest.mark.skip(reason="bpy (Blender as a Python module) is not installed in this interpreter")
    for item in items:
        if "blender" in item.keywords:
            item.add_marker(skip)


def _bpy_wheel_version() -> tuple:
    try:
        from importlib.metadata import version
        return tuple(int(x) for x in version("bpy").split(".")[:2])
    except Exception:
        return ()


_EXIT_STATUS = {}


def pytest_sessionfinish(session, exitstatus):
    _EXIT_STATUS["status"] = int(exitstatus)


def pytest_unconfigure(config):
    # The bpy 4.2 module segfaults at interpreter exit once add-on classes were
    # registered in-process; leave with pytest's own status instead of exit 139.
    v = _bpy_wheel_version()
    if v and v < (4, 3) and "bpy" in __import__("sys").modules and "status" in _EXIT_STATUS:
        import sys
        sys.stdout.flush(); sys.stderr.flush()
        os._exit(_EXIT_STATUS["status"])
