#!/usr/bin/env python3
"""Download exactly the wheels that blender_manifest.toml lists into wheels/.

    python scripts/fetch_wheels.py [--check]

Wheels already present are skipped, so a second run costs nothing (CI should keep
wheels/ between runs: the first download is about 250 MB).  Each file is fetched
with pip (``pip download --no-deps --only-binary :all:``) for the platform and
Python its filename names; the downloaded filename must match the manifest exactly.
``--check`` only reports which wheels are missing (exit 1 if any).
numpy is never downloaded: Blender ships it (pyopencl's dependency on it is why
``--no-deps`` is used).
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    sys.exit("fetch_wheels.py needs Python 3.11 or newer (tomllib)")

REPO = Path(__file__).resolve().parents[1]


def manifest_wheels(repo: Path = REPO) -> list[Path]:
    """Paths (absolute) of the wheels the manifest lists, in manifest order."""
    with open(repo / "blender_manifest.toml", "rb") as f:
        manifest = tomllib.load(f)
    return [(repo / w).resolve() for w in manifest.get("wheels", [])]


def pip_args_for(filename: str) -> list[str]:
    """pip download arguments selecting exactly this wheel's platform and Python."""
    stem = filename[:-len(".whl")]
    parts = stem.split("-")
    if len(parts) not in (5, 6):
        raise ValueError(f"not a wheel filename: {filename}")
    name, version = parts[0], parts[1]
    pytag, abitag, plattag = parts[-3], parts[-2], parts[-1]
    args = [f"{name}=={version}", "--no-deps", "--only-binary", ":all:"]
    if plattag != "any":
        for p in plattag.split("."):
            args += ["--platform", p]
    if pytag.startswith("cp"):
        if abitag == "abi3":
            # A stable-ABI wheel serves every later CPython: ask as the newest we bundle.
            args += ["--implementation", "cp", "--python-version", "3.13", "--abi", "abi3"]
        else:
            digits = pytag[2:]
            args += ["--implementation", "cp", "--python-version", f"{digits[0]}.{digits[1:]}",
                     "--abi", abitag]
    return args


def fetch(wheel: Path, pip: list[str]) -> None:
    with tempfile.TemporaryDirectory(prefix="ci_wheel_") as tmp:
        cmd = [*pip, "download", "-q", "--disable-pip-version-check", "-d", tmp, *pip_args_for(wheel.name)]
        r = subprocess.run(cmd, capture_output=True, text=True)
        got = Path(tmp) / wheel.name
        if r.returncode != 0 or not got.exists():
            found = ", ".join(p.name for p in Path(tmp).iterdir()) or "nothing"
            raise SystemExit(f"fetch_wheels: could not download {wheel.name} (got {found}): "
                             f"{(r.stderr or r.stdout).strip().splitlines()[-1:] or ''}")
        wheel.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(got), wheel.with_suffix(".part"))
        wheel.with_suffix(".part").rename(wheel)  # atomic: a killed run leaves no half wheel


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only report missing wheels")
    args = ap.parse_args(argv)
    wheels = manifest_wheels()
    missing = [w for w in wheels if not w.exists()]
    listed = {w.name for w in wheels}
    wdir = REPO / "wheels"
    stray = sorted(p.name for p in wdir.glob("*.whl") if p.name not in listed) if wdir.is_dir() else []
    if stray:
        print(f"fetch_wheels: note: wheels/ holds files the manifest does not list (not bundled): {', '.join(stray)}")
    if args.check:
        for w in missing:
            print(f"missing: {w.name}")
        return 1 if missing else 0
    pip = [sys.executable, "-m", "pip"]
    for i, w in enumerate(missing, 1):
        print(f"fetch_wheels: [{i}/{len(missing)}] {w.name}", flush=True)
        fetch(w, pip)
    print(f"fetch_wheels: {len(wheels)} wheels in {wdir} ({len(missing)} downloaded)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
