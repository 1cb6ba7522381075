"""``experiment cycles``: the model against Cycles renders of the applied parameters,
as a command. A tiny case checks the plumbing (every field there and finite, the
images written, the mean brightness agreeing); at 16 spp O measures Cycles' noise, so
only the brightness ratio is bounded here. The converged figure is the command's
default (the bench case), not a test.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from blender_subprocess import needs_openvdb
from conftest import REPO

TINY = ["--shape", "24", "16", "24", "--width", "48", "--height", "36", "--samples", "16",
        "--cycles-seeds", "2", "--model-seeds", "2", "--spp", "500"]


def _cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "cloud_inverse", "experiment", "cycles", *args],
                          cwd=REPO, capture_output=True, text=True, timeout=timeout)


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


@pytest.mark.blender
@needs_openvdb
def test_experiment_cycles_tiny(tmp_path):
    p = _cli(*TINY, "--sun", "90,30", "--json", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    print(json.dumps({k: out[k] for k in ("summary", "floor_O", "floor_O_blur", "cloud_pixels", "timings")}))
    assert out["experiment"] == "cycles" and out["volume"] == [24, 16, 24] and out["image"] == [48, 36]
    assert out["cloud_pixels"] > 100
    assert [r["seed"] for r in out["per_seed"]] == [1, 2]
    metrics = ("O", "O_blur", "rmse", "rmse_blur", "mean_ratio")
    for r in out["per_seed"]:
        assert all(_finite(r[k]) for k in metrics + ("precompute_s",)), r
        assert set(r["band_ratios"]) == set(out["band_pixels"])
        # a band with pixels has a finite ratio, an empty one None
        for b, v in r["band_ratios"].items():
            assert (v is None) == (out["band_pixels"][b] == 0) and (v is None or _finite(v)), (b, v)
        assert 0 <= r["O"] <= 2 and 0 <= r["O_blur"] <= 2
    for k in metrics:
        assert _finite(out["summary"][k]["mean"]) and _finite(out["summary"][k]["std"]), k
    assert 0.9 <= out["summary"]["mean_ratio"]["mean"] <= 1.1, out["summary"]
    assert all(_finite(out[k]) for k in ("floor_O", "floor_O_blur", "floor_rmse"))
    cfg = out["config"]
    # --sun 90,30: the light comes from +X, 30° up, so it travels towards −X and down
    assert np.allclose(cfg["sun_direction"], [-np.cos(np.radians(30)), 0.0, -0.5], atol=1e-9), cfg
    assert cfg["cycles_samples"] == 16 and cfg["cycles_seeds"] == [1, 2] and cfg["k_max"] >= 4
    assert cfg["spp"] == 500 and cfg["ms_window"] >= 1 and cfg["tail_window"] >= 1
    t = out["timings"]
    assert len(t["cycles_render_s"]) == 2 and len(t["precompute_s"]) == 2 and _finite(t["total_s"])
    names = {f.name for f in tmp_path.iterdir()}
    for n in ("cycles_seed1", "cycles_seed2", "cycles_reference", "model_seed1", "model_seed2"):
        assert {f"{n}.npy", f"{n}.png"} <= names, names
    assert {"ratio_model1.png", "mask.npy", "sky.npy", "result.json"} <= names
    ref = np.load(tmp_path / "cycles_reference.npy")
    assert ref.shape == (36, 48, 3) and np.isfinite(ref).all()


@pytest.mark.parametrize("args, says", [
    (["--samples", "0"], "--samples must be at least 1"),
    (["--model-seeds", "0"], "--model-seeds must be at least 1"),
    (["--params", "{not json"], "--params is neither JSON nor a file"),
    (["--params", '{"gamma": 1}'], "unknown field"),
    (["--params", '{"beta": 1.5}'], "out of range"),
    (["--params", '{"c_in": [1, 2]}'], "bad value for c_in"),
    (["--volume", "/nonexistent/cloud.vdb"], ".vdb file not found"),
    (["--shape", "2", "8", "8"], "at least 4 voxels"),
    (["--sun", "45"], "--sun wants AZIMUTH,ELEVATION"),
    (["--sun", "45,-10"], "elevation in (0, 90]"),
])
def test_experiment_cycles_bad_input(args, says):
    """Bad input: one line on stderr, non-zero exit, before any work."""
    own_volume = "--volume" in args or "--shape" in args
    p = _cli(*TINY[4:8], *([] if own_volume else TINY[:4]), *args, timeout=120)
    assert p.returncode != 0
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and says in err[0], p.stderr[-2000:]
