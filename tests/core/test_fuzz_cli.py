"""Fuzz the command line with odd and bad input, seeded and quick.

Each case runs ``cli.main([...])`` in this process and must end in one of two ways:
exit 0 with a sane result, or exit 2 with a one-line reason on stderr ("error: …"). Never a traceback; the inputs are byte-identical
afterwards; nothing is written outside --out. The cases come from tables: numbers
out of range for each option (parsed only: nothing runs), and photographs of odd
sizes, bit depths, colour models, NaN/inf and broken files through ``analyze``.
"""
from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest

from cloud_inverse import cli
from cloud_inverse.core import limits

RNG_SEED = 16

# -- numbers out of range: (command's fixed arguments, option, bad values) --------------------
EST = ["estimate", "--blend", "s.blend", "--photo", "p.jpg", "--out", "o"]
BAD_NUMBERS = [
    (EST, "--width", ["-5", "0", "7", "2049", "100000", "abc", "1.5", ""]),
    (EST, "--seed", ["-1", str(2 ** 31), "1e3", "x"]),
    (EST, "--top-k", ["0", "-1", "101"]),
    (EST, "--eps", ["nan", "inf", "-inf", "-1", "-0.001", "x"]),
    (EST, "--generations", ["-3", "0", "100001"]),
    (EST, "--spp", ["0", "-1", "1000001"]),
    (EST, "--path-factor", ["0", "-1", "65", "1.5"]),
    (EST, "--n-suc", ["0", "-2"]),
    (EST, "--levels", ["1", "0", "65537"]),
    (EST, "--composite-samples", ["0", "-4", "65537"]),
    (["analyze", "--photo", "p.jpg", "--out", "o"], "--levels", ["1", "-64", "1e9"]),
    (["demo"], "--width", ["-5", "0", "3000"]),
    (["demo"], "--height", ["7", "-1"]),
    (["demo"], "--k-max", ["0", "1025"]),
    (["demo"], "--samples", ["0", "-8"]),
    (["demo"], "--eps", ["nan", "-1"]),
    (["demo"], "--top-k", ["0"]),
    (["demo"], "--seed", ["-1"]),
    (["demo"], "--path-factor", ["0"]),
    (["bench"], "--width", ["0", "-1", "100000"]),
    (["bench"], "--height", ["1"]),
    (["bench"], "--cycles-samples", ["0"]),
    (["bench"], "--spp", ["0"]),
]
NUMBER_CASES = [(base, opt, v) for base, opt, vals in BAD_NUMBERS for v in vals]
# values at the edges that must parse
GOOD_NUMBERS = [
    (EST, "--width", str(limits.IMAGE_SIDE[0])), (EST, "--width", str(limits.IMAGE_SIDE[1])),
    (EST, "--seed", "0"), (EST, "--seed", str(limits.SEED[1])), (EST, "--eps", "0"),
    (EST, "--top-k", "1"), (EST, "--generations", "1"), (EST, "--spp", "1"), (EST, "--levels", "2"),
]


def _one_reason(err: str) -> str:
    """The single 'error: …' line of stderr; fails on a traceback or on several."""
    assert "Traceback" not in err, err
    lines = [ln for ln in err.strip().splitlines() if "error:" in ln]
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize("base,opt,value", NUMBER_CASES, ids=[f"{b[0]}{o}={v}" for b, o, v in NUMBER_CASES])
def test_number_out_of_range_is_one_line(base, opt, value, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([*base, f"{opt}={value}"])
    assert e.value.code == 2
    line = _one_reason(capsys.readouterr().err)
    assert opt in line and ("must be" in line or "expected" in line), line


@pytest.mark.parametrize("base,opt,value", GOOD_NUMBERS, ids=[f"{o}={v}" for _, o, v in GOOD_NUMBERS])
def test_number_at_the_edge_parses(base, opt, value):
    args = cli.build_parser().parse_args([*base, opt, value])
    got = getattr(args, opt[2:].replace("-", "_"))
    assert math.isfinite(got) and got == float(value)


def test_limits_are_what_the_operator_properties_use():
    """The add-on's properties take their min/max from core.limits (one validation)."""
    pytest.importorskip("bpy")
    from cloud_inverse.blender.ui import props
    ann = props.CLOUDINVERSE_PG_settings.__annotations__ if hasattr(props, "CLOUDINVERSE_PG_settings") else None
    if ann is None:
        pytest.skip("settings property group not found under its expected name")
    for name, lim in (("seed", limits.SEED), ("top_k", limits.TOP_K), ("ga_size", limits.POPULATION),
                      ("ga_iterations", limits.GENERATIONS)):
        prop = ann[name]
        prop = eval(prop, vars(props)) if isinstance(prop, str) else prop  # postponed annotations
        kw = prop.keywords
        assert (kw["min"], kw["max"]) == lim, name


# -- odd photographs through analyze --------------------------------------------------------
def _sky_cloud(h, w, rng):
    """A blue sky with a grey-white blob (linear 0..1 RGB float)."""
    y, x = np.mgrid[0:h, 0:w]
    sky = np.stack([0.25 + 0 * x, 0.45 + 0 * x, 0.9 + 0 * x], -1).astype(np.float32)
    blob = np.exp(-(((x - w / 2) / max(w / 4, 1)) ** 2 + ((y - h / 2) / max(h / 4, 1)) ** 2))[..., None]
    img = sky * (1 - blob) + 0.85 * blob + rng.normal(0, 0.01, (h, w, 1))
    return np.clip(img, 0, 1).astype(np.float32)


def _write(path, img):
    import cv2
    if img.ndim == 3 and img.shape[2] >= 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA if img.shape[2] == 4 else cv2.COLOR_RGB2BGR)
    assert cv2.imwrite(str(path), img), path


def _photo_cases(folder):
    """name → file: odd sizes, depths, colour models, non-finite values, broken files."""
    rng = np.random.default_rng(RNG_SEED)
    base = _sky_cloud(48, 64, rng)
    made = {}

    def img(name, a):
        made[name] = folder / name
        _write(made[name], a)

    def raw(name, data: bytes):
        made[name] = folder / name
        made[name].write_bytes(data)

    img("tiny_1x1.png", (base[:1, :1] * 255).astype(np.uint8))
    img("tiny_3x2.png", (base[:2, :3] * 255).astype(np.uint8))
    img("thin_1x64.png", (base[:1] * 255).astype(np.uint8))
    img("grey8.png", (base.mean(-1) * 255).astype(np.uint8))
    img("grey16.png", (base.mean(-1) * 65535).astype(np.uint16))
    img("rgb16.png", (base * 65535).astype(np.uint16))
    img("rgba8.png", np.concatenate([(base * 255), np.full(base.shape[:2] + (1,), 128.0)], -1).astype(np.uint8))
    img("rgba16.png", np.concatenate([(base * 65535), np.zeros(base.shape[:2] + (1,))], -1).astype(np.uint16))
    img("white.png", np.full((48, 64, 3), 255, np.uint8))
    img("black.png", np.zeros((48, 64, 3), np.uint8))
    img("clear_sky.png", (np.clip(base * 0 + [0.25, 0.45, 0.9], 0, 1) * 255).astype(np.uint8))
    img("noise.png", rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    img("ok.jpg", (base * 255).astype(np.uint8))
    f = base.copy()
    f[5:9, 5:9] = np.nan
    f[20:24, 30:34] = np.inf
    f[30:32, 10:12] = -np.inf
    img("nan_inf.tiff", f)
    img("nan_inf.hdr", f)
    img("all_nan.tiff", np.full((16, 16, 3), np.nan, np.float32))
    img("huge_values.tiff", base * 1e30)
    img("negative.tiff", base - 2.0)
    # OpenEXR (float, the format HDR photos and renders come in), built by hand: the pip
    # OpenCV cannot write it. +inf over the blob's centre (an overexposed highlight)
    from test_photo_loading import _minimal_exr
    raw("nan_inf.exr", _minimal_exr(f))
    g = base.copy()
    g[18:30, 24:40] = np.inf
    raw("inf_blob.exr", _minimal_exr(g))
    raw("all_nan.exr", _minimal_exr(np.full((16, 16, 3), np.nan, np.float32)))
    raw("empty.png", b"")
    jpg = made["ok.jpg"].read_bytes()
    raw("truncated.jpg", jpg[: len(jpg) // 2])
    raw("header_only.jpg", jpg[:20])
    raw("text.jpg", b"this is not an image\n" * 10)
    raw("random.png", rng.integers(0, 256, 300, dtype=np.uint8).tobytes())
    return made


PHOTO_NAMES = ["tiny_1x1.png", "tiny_3x2.png", "thin_1x64.png", "grey8.png", "grey16.png", "rgb16.png",
               "rgba8.png", "rgba16.png", "white.png", "black.png", "clear_sky.png", "noise.png", "ok.jpg",
               "nan_inf.tiff", "nan_inf.hdr", "all_nan.tiff", "nan_inf.exr", "inf_blob.exr", "all_nan.exr",
               "huge_values.tiff", "negative.tiff", "empty.png",
               "truncated.jpg", "header_only.jpg", "text.jpg", "random.png"]


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    pytest.importorskip("cv2")
    d = tmp_path_factory.mktemp("photos")
    return _photo_cases(d)


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def _run_contract(argv, inputs_dir, out, capsys):
    """cli.main(argv) → rc; asserts the contract (rc 0, or rc 2 with one reason line;
    no traceback; inputs unchanged; nothing new beside the inputs but --out)."""
    before = _digest(inputs_dir)
    names_before = {p.name for p in inputs_dir.iterdir()}
    try:
        rc = cli.main(argv)
    except SystemExit as e:
        rc = e.code
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err + cap.out, cap.err
    assert rc in (0, 2), (rc, cap.err[-2000:])
    if rc == 2:
        _one_reason(cap.err)
        assert not out.exists() or not any(out.iterdir()), "a failed run left files in --out"
    assert _digest(inputs_dir) == before, "an input changed"
    assert {p.name for p in inputs_dir.iterdir()} - {out.name} == names_before, "files left beside the inputs"
    return rc, cap


@pytest.mark.parametrize("name", PHOTO_NAMES)
def test_analyze_odd_photo(photos, name, tmp_path, capsys):
    import cv2
    photo = photos[name]
    out = photo.parent / f"out_{photo.stem}_{photo.suffix[1:]}"
    rc, cap = _run_contract(["analyze", "--photo", str(photo), "--out", str(out)], photo.parent, out, capsys)
    if rc == 0:
        rep = json.loads((out / "analysis.json").read_text())
        assert 0.0 <= rep["cloud_fraction"] <= 1.0
        assert all(math.isfinite(v) and v >= 0 for v in rep["c_in"]), rep["c_in"]
        mask = cv2.imread(str(out / "mask.png"), cv2.IMREAD_UNCHANGED)
        from cloud_inverse.core.photo import load_photo      # reads EXR too (pip OpenCV does not)
        assert mask is not None and mask.dtype == np.uint8 and mask.shape[:2] == load_photo(photo).full_size
        assert set(np.unique(mask)) <= {0, 255}


@pytest.mark.parametrize("name", ["nan_inf.exr", "inf_blob.exr", "nan_inf.tiff"])
def test_non_finite_pixels_are_said_and_inf_is_bright(photos, name, tmp_path, capsys):
    """+inf is light too bright to store: bright (cloud here), not black; NaN / −inf are
    left out; the analysis says both (not silently black)."""
    photo = photos[name]
    out = tmp_path / "out"
    rc, cap = _run_contract(["analyze", "--photo", str(photo), "--out", str(out)], photo.parent, out, capsys)
    assert rc == 0 and "+inf pixel(s), taken as its brightest value" in cap.err, cap.err
    rep = json.loads((out / "analysis.json").read_text())
    assert any("+inf" in w for w in rep["warnings"]), rep["warnings"]
    if name == "inf_blob.exr":
        import cv2
        mask = cv2.imread(str(out / "mask.png"), cv2.IMREAD_UNCHANGED)
        assert (mask[18:30, 24:40] == 255).mean() > 0.9        # the +inf highlight is cloud


def test_all_nan_exr_is_one_line(photos, tmp_path, capsys):
    out = tmp_path / "out"
    rc, cap = _run_contract(["analyze", "--photo", str(photos["all_nan.exr"]), "--out", str(out)],
                            photos["all_nan.exr"].parent, out, capsys)
    assert rc == 2 and "no pixel with a value" in cap.err, cap.err


#: a cloud mask of another size than the 64×48 photo: same shape → scaled, with a warning;
#: another shape → refused (stretching would move every pixel); the same for the region mask
MASK_SIZES = [((64, 48), None), ((32, 24), "scaled"), ((128, 96), "scaled"), ((48, 48), "shape"),
              ((64, 47), "shape"), ((48, 64), "shape")]


@pytest.mark.parametrize("opt", ["--mask", "--region-mask"])
@pytest.mark.parametrize("size,what", MASK_SIZES, ids=[f"{w}x{h}" for (w, h), _ in MASK_SIZES])
def test_mask_of_another_size_is_said_or_refused(photos, opt, size, what, tmp_path, capsys):
    import cv2
    w, h = size
    m = np.zeros((h, w), np.uint8)
    m[h // 4: 3 * h // 4, w // 4: 3 * w // 4] = 255
    if opt == "--region-mask":
        m = 255 - m // 2        # most of the frame is sky region
    src = tmp_path / "in"
    src.mkdir()
    assert cv2.imwrite(str(src / "mask.png"), m)
    out = tmp_path / "out"
    rc, cap = _run_contract(["analyze", "--photo", str(photos["ok.jpg"]), "--out", str(out), opt,
                             str(src / "mask.png")], src, out, capsys)
    if what == "shape":
        assert rc == 2 and "another shape" in cap.err, cap.err
    elif what == "scaled":
        assert rc == 0 and "scaled to the photo" in cap.err, cap.err
    else:
        assert rc == 0 and "scaled" not in cap.err, cap.err


BAD_ANALYZE_ARGS = [
    ["--crop", "nan", "0", "10", "10"],
    ["--crop", "0", "0", "inf", "10"],
    ["--crop", "40", "30", "2", "2"],          # inverted
    ["--crop", "-100", "-100", "-50", "-50"],  # outside the photo
    ["--horizon", "nan"],
    ["--horizon", "1e30"],
    ["--horizon", "-5"],
    ["--horizon", "1", "2"],                   # neither one value nor four
    ["--mask", "MISSING.png"],
    ["--region-mask", "MISSING.png"],
]


@pytest.mark.parametrize("extra", BAD_ANALYZE_ARGS, ids=[" ".join(a) for a in BAD_ANALYZE_ARGS])
def test_analyze_odd_region(photos, extra, tmp_path, capsys):
    photo = photos["ok.jpg"]
    extra = [str(tmp_path / a) if a.startswith("MISSING") else a for a in extra]
    out = tmp_path / "out"
    rc, _ = _run_contract(["analyze", "--photo", str(photo), "--out", str(out), *extra], photo.parent, out, capsys)
    if rc == 0:
        assert (out / "analysis.json").is_file()


def test_analyze_out_is_a_file(photos, tmp_path, capsys):
    out = tmp_path / "occupied"
    out.write_text("mine")
    rc, cap = _run_contract(["analyze", "--photo", str(photos["ok.jpg"]), "--out", str(out)],
                            photos["ok.jpg"].parent, tmp_path / "nothing", capsys)
    assert rc == 2 and "is a file" in cap.err and out.read_text() == "mine"


# -- the model's frame and the ranges a scene gets ---------------------------------------------
FRAMES = [((0, 0), None), ((64, 0), None), ((3, 2), None), ((19, 10), 4), ((10000, 10), 2048),
          ((2048, 2048), 2048), ((64, 48), 100000)]


@pytest.mark.parametrize("render,width", FRAMES, ids=[f"{r[0]}x{r[1]}@{w}" for r, w in FRAMES])
def test_model_size_out_of_limits_is_a_reason(render, width):
    from cloud_inverse.commands.estimate import model_size
    from cloud_inverse.core.errors import CloudInverseError
    with pytest.raises(CloudInverseError) as e:
        model_size(*render, width)
    assert "\n" not in str(e.value) and "px" in str(e.value)


def test_model_size_of_ordinary_renders():
    from cloud_inverse.commands.estimate import model_size
    assert model_size(64, 48, None) == (64, 48)
    assert model_size(1920, 1080, None) == (320, 180)
    assert model_size(19, 10, None) == (19, 10)       # 1920×1080 at 1 %


@pytest.mark.parametrize("scale", [1e-6, 1e-2, 1.0, 1e2, 1e4, 1e10, 1e30])
def test_ranges_follow_the_density_scale(scale):
    """σ_t's range scales as 1/density and L_amb's follows it outside the usual band
    (params.AMBIENT_SIGMA_BAND); every bound finite and positive."""
    import dataclasses
    from cloud_inverse.core.io import procedural
    from cloud_inverse.core.params import AMBIENT_SIGMA_BAND, default_ranges
    sc = procedural.default_scene((24, 16, 24), width=32, height=24, seed=0)
    base = default_ranges(sc.volume, sc.camera)
    assert base.sigma_t == (0.0, 5.0) and base.L_amb == (0.0, 1.0)   # today's ranges for today's cloud
    vol = dataclasses.replace(sc.volume, density=(sc.volume.density * scale).astype(sc.volume.density.dtype))
    r = default_ranges(vol, sc.camera)
    for k in ("sigma_t", "L_amb", "kappa_a", "L_in"):
        assert math.isfinite(getattr(r, k)[1]) and getattr(r, k)[1] > 0, (k, getattr(r, k))
    assert r.sigma_t[1] == pytest.approx(base.sigma_t[1] / scale, rel=1.5)
    sig_raw = 4.43 / scale                                      # this cloud's unrounded σ_t bound
    if AMBIENT_SIGMA_BAND[0] <= sig_raw <= AMBIENT_SIGMA_BAND[1]:
        assert r.L_amb == (0.0, 1.0)
    else:
        assert r.L_amb[1] < 1.0 if sig_raw < AMBIENT_SIGMA_BAND[0] else r.L_amb[1] > 1.0
