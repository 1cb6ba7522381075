"""``demo``: the shipped CC0 photograph through the whole job at a tiny size: the sheet,
the Cycles render composited into the photo, demo.blend and result.json; and the
synthetic source (known parameters) as before."""
from __future__ import annotations

import json
import subprocess
import sys

import cv2
import pytest
from blender_subprocess import needs_openvdb
from conftest import REPO

pytestmark = [pytest.mark.blender, needs_openvdb]
TINY = ["--width", "48", "--samples", "4", "--generations", "3", "--shape", "24x16x24", "--spp", "32"]


def _demo(tmp_path, *extra):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "cloud_inverse", "demo", "--out", str(out), *TINY, *extra],
                       cwd=REPO, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return out, json.loads((out / "result.json").read_text())


def test_demo_on_the_shipped_photograph(tmp_path):
    from cloud_inverse.commands.demo import DEMO_PHOTO
    assert DEMO_PHOTO.is_file() and DEMO_PHOTO.stat().st_size < 300_000
    assert (DEMO_PHOTO.parent / "LICENSE-demo-photo.md").is_file()
    out, res = _demo(tmp_path)
    assert res["composited"] and res["truth"] is None and res["photo"] == str(DEMO_PHOTO)
    assert res["image"] == [48, 36]                       # the photograph's 4:3 at --width
    comp = cv2.imread(str(out / "composite.png"))
    assert comp.shape == (36, 48, 3)
    sheet = cv2.imread(str(out / "contact_sheet.png"))
    assert sheet is not None and sheet.shape[1] > 5 * 48  # photo, 4 candidates, the render
    assert (out / "demo.blend").is_file() and len(res["candidates"]) == 4
    # the cloud was framed into the photo's sky (above its trees and colonnade)
    fr = res["framing"]
    assert not fr["note"] and fr["window"] is not None
    (x0, y0, x1, y1), (wx0, wy0, wx1, wy1) = fr["box_after"], fr["window"]
    assert wx0 - 1 <= x0 and x1 <= wx1 + 1 and wy0 - 1 <= y0 and y1 <= wy1 + 1
    assert res["hidden_share"] <= 0.25, res["hidden_share"]   # little of it behind the ground


def test_demo_synthetic_source(tmp_path):
    out, res = _demo(tmp_path, "--synthetic")
    assert not res["composited"] and res["truth"] is not None
    assert (out / "render.png").is_file() and (out / "source.png").is_file()
