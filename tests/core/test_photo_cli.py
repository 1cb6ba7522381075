"""``python -m cloud_inverse analyze``: mask.png, sky.png, analysis.json, and one-line errors."""
import json
import subprocess
import sys

import numpy as np

from cloud_inverse.cli import main
import cloud_inverse.core.photo  # noqa: F401 (before cv2: it sets OpenCV's environment)
import cv2  # noqa: E402

from conftest import REPO, shared_file
from sky_photos import sky_photo


def _photo(tmp_path, h=180, w=240):
    p = tmp_path / "photo.png"
    cv2.imwrite(str(p), cv2.cvtColor(sky_photo(h, w), cv2.COLOR_RGB2BGR))
    return p


def test_analyze_writes_mask_sky_and_json(tmp_path, capsys):
    photo = _photo(tmp_path)
    out = tmp_path / "out"
    assert main(["analyze", "--photo", str(photo), "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    mask = cv2.imread(str(out / "mask.png"), cv2.IMREAD_UNCHANGED)
    sky = cv2.imread(str(out / "sky.png"), cv2.IMREAD_UNCHANGED)
    assert mask.shape == (180, 240) and mask.dtype == np.uint8 and set(np.unique(mask)) <= {0, 255}
    assert sky.shape == (180, 240, 3) and sky.dtype == np.uint8
    on_disk = json.loads((out / "analysis.json").read_text())
    assert on_disk == report
    for key in ("c_in", "cloud_fraction", "sky_region", "warnings", "timings"):
        assert key in report
    assert abs(report["cloud_fraction"] - (mask == 255).mean()) < 0.01
    assert len(report["c_in"]) == 3 and max(report["c_in"]) == 1.0
    # ground rows of the synthetic photo are not cloud
    assert not mask[int(0.76 * 180):].any()


def test_region_options_and_painted_mask_fed_back(tmp_path, capsys):
    photo = _photo(tmp_path)
    out = tmp_path / "o1"
    assert main(["analyze", "--photo", str(photo), "--out", str(out), "--horizon", "60"]) == 0
    capsys.readouterr()
    mask = cv2.imread(str(out / "mask.png"), cv2.IMREAD_UNCHANGED)
    assert not mask[61:].any()
    assert main(["analyze", "--photo", str(photo), "--out", str(tmp_path / "o2"),
                 "--crop", "0", "0", "120", "180", "--horizon", "0", "50", "240", "100"]) == 0
    capsys.readouterr()
    m2 = cv2.imread(str(tmp_path / "o2" / "mask.png"), cv2.IMREAD_UNCHANGED)
    assert not m2[:, 121:].any()
    painted = cv2.imread(str(out / "mask.png"), cv2.IMREAD_UNCHANGED)
    painted[:, :120] = 0
    pm = tmp_path / "painted.png"
    cv2.imwrite(str(pm), painted)
    assert main(["analyze", "--photo", str(photo), "--out", str(tmp_path / "o3"), "--mask", str(pm), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["classification"]["source"] == "user cloud mask"
    m3 = cv2.imread(str(tmp_path / "o3" / "mask.png"), cv2.IMREAD_UNCHANGED)
    assert not m3[:, :120].any() and m3[:, 120:].any()


def _run(*args):
    return subprocess.run([sys.executable, "-m", "cloud_inverse", "analyze", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


def test_bad_input_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    for args, word in (
        (["--photo", str(tmp_path / "missing.png"), "--out", str(tmp_path / "o")], "not found"),
        (["--photo", str(bad), "--out", str(tmp_path / "o")], "truncated"),
        (["--photo", str(_photo(tmp_path)), "--out", str(tmp_path / "o"), "--horizon", "1", "2"], "horizon"),
    ):
        r = _run(*args)
        assert r.returncode == 2, (args, r.stderr)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:") and word in lines[0], r.stderr


def test_clear_sky_is_a_clear_error(tmp_path):
    p = tmp_path / "clear.png"
    cv2.imwrite(str(p), cv2.cvtColor(sky_photo(120, 160, clouds=False), cv2.COLOR_RGB2BGR))
    r = _run("--photo", str(p), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "no clouds" in r.stderr


def test_overcast_photo_warns_on_the_command_line(tmp_path):
    photo = shared_file("photos/humus_heroessquare_posx_overcast.jpg")
    r = _run("--photo", str(photo), "--out", str(tmp_path / "o"), "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["overcast"] and rep["c_in"] == [1.0, 1.0, 1.0] and rep["warnings"]
    assert "warning: overcast" in r.stderr
    mask = cv2.imread(str(tmp_path / "o" / "mask.png"), cv2.IMREAD_UNCHANGED)
    assert mask.shape == (2048, 2048) and not mask[int(0.52 * 2048):].any()


def test_analyze_method_option_names_the_mask_in_the_json(tmp_path, capsys):
    """--method picks the classifier; analysis.json's classification says which made the
    mask and how confident it is, with no arrays in it."""
    photo = _photo(tmp_path)
    reports = {}
    for m in ("sky_model", "chroma"):
        assert main(["analyze", "--photo", str(photo), "--out", str(tmp_path / m), "--json", "--method", m]) == 0
        rep = json.loads(capsys.readouterr().out)
        cls = rep["classification"]
        assert cls["method"] == m and "confidence" in cls
        assert all(not isinstance(v, list) or len(v) <= 4 for v in cls.values())
        mask = cv2.imread(str(tmp_path / m / "mask.png"), cv2.IMREAD_UNCHANGED)
        assert mask.any() and not mask[int(0.76 * 180):].any()
        reports[m] = rep
    assert 0.0 <= reports["sky_model"]["classification"]["confidence"] <= 1.0
    r = _run("--photo", str(photo), "--out", str(tmp_path / "bad"), "--method", "nope")
    assert r.returncode == 2 and "invalid choice" in r.stderr
