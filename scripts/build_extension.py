#!/usr/bin/env python3
"""Build the per-platform extension zips with Blender's own extension tool.

    python scripts/build_extension.py [--out dist] [--no-fetch] [--blender-ext PATH]

1. fetches the manifest's wheels (scripts/fetch_wheels.py; cached in wheels/),
2. runs ``blender_ext.py build --split-platforms`` on the repository root (the
   extension's source root: thin ``__init__.py`` + ``blender_manifest.toml``),
3. runs ``blender_ext.py validate`` on the source and on every zip.

blender_ext.py is taken from the bpy module of the running interpreter (found with
importlib.util.find_spec, bpy is not imported) or given with --blender-ext.  With a
Blender binary instead: ``blender --command extension build --split-platforms``.
Prints the zip paths, one per line, after "built:".
"""
from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def find_blender_ext() -> Path:
    """Path of blender_ext.py inside the installed bpy wheel (bpy is not imported)."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.origin:
        raise SystemExit("build_extension: bpy is not installed in this Python; "
                         "run it with .venv/bin/python or pass --blender-ext PATH")
    bpy_dir = Path(spec.origin).parent
    found = sorted(bpy_dir.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise SystemExit(f"build_extension: no blender_ext.py under {bpy_dir}")
    return found[-1]


def run(cmd: list[str]) -> None:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    r = subprocess.run([str(c) for c in cmd])
    if r.returncode != 0:
        raise SystemExit(f"build_extension: command failed (exit {r.returncode})")


def build(out: Path, fetch: bool = True, blender_ext: Path | None = None) -> list[Path]:
    """Build and validate; returns the zip paths (one per platform)."""
    if fetch:
        run([sys.executable, REPO / "scripts" / "fetch_wheels.py"])
    tool = blender_ext or find_blender_ext()
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("cloud_inverse-*.zip"):
        old.unlink()  # a stale zip from an older version must not be picked up
    run([sys.executable, tool, "validate", REPO])
    run([sys.executable, tool, "build", "--source-dir", REPO, "--output-dir", out, "--split-platforms"])
    zips = sorted(out.glob("cloud_inverse-*.zip"))
    if not zips:
        raise SystemExit(f"build_extension: no zip written to {out}")
    for z in zips:
        run([sys.executable, tool, "validate", z])
    return zips


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / "dist", help="output folder (default dist/)")
    ap.add_argument("--no-fetch", action="store_true", help="do not download missing wheels")
    ap.add_argument("--blender-ext", type=Path, help="path of Blender's blender_ext.py")
    args = ap.parse_args(argv)
    zips = build(args.out.resolve(), fetch=not args.no_fetch, blender_ext=args.blender_ext)
    print("built:")
    for z in zips:
        print(z)
    return 0


if __name__ == "__main__":
    sys.exit(main())
