"""``experiment photos``: one tiny case through the whole user path (neutral scene,
Cycles photograph with hidden parameters, estimate --apply, Cycles on applied.blend)
writes its scores, files and sheet. The figures themselves are the experiment's, at
320×240 (README); here only that the path runs and its outputs are consistent."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
from blender_subprocess import needs_openvdb
from conftest import REPO

pytestmark = [pytest.mark.blender, needs_openvdb]


def test_one_tiny_case_end_to_end(tmp_path, shared_data):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "cloud_inverse", "experiment", "photos", "--cases", "1", "--width", "64",
           "--height", "48", "--samples", "4", "--render-samples", "4", "--estimate-args=--generations 5",
           "--cache", str(tmp_path / "cache"), "--data", str(shared_data), "--out", str(out), "--json"]
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res == json.loads((out / "result.json").read_text())
    (row,) = res["cases"]
    assert "error" not in row, row
    O = row["O"]
    for k in ("applied", "model", "model_vs_cycles", "neutral", "reinhard"):
        assert 0.0 <= O[k] <= 2.0
    assert 0.0 <= O["mask_iou"] <= 1.0 and row["cloud_pixels"] > 0
    assert row["seconds"]["estimate.precompute_cached"] is True     # estimate found the experiment's precompute
    case = out / "case00"
    for f in ("neutral.blend", "sheet.png", "estimate/applied.blend", "estimate/result.json"):
        assert (case / f).is_file(), f
    assert (case / "photo.png").is_file() or (case / "photo.jpg").is_file()
    assert res["summary"]["cases"] == 1 and res["summary"]["failed"] == []
