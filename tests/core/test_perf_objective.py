"""The search's fast paths (issue #15) against their references: the blocked OpenCL
kernel on a float16 term table (subnormals included) and both look-up table widths
counts exactly what the per-pixel reference kernel counts; the vectorised
coefficients are the per-corner ones, row for row; the NumPy path, one individual at
a time, agrees with the OpenCL one; the stage clock of ``bench --profile``. No timings
are asserted."""
import numpy as np
import pytest

from cloud_inverse.core.errors import CloudInverseError
from cloud_inverse.core.model import compose as model, objective
from cloud_inverse.core.model.visible import visible
from cloud_inverse.core.search import kappa_grid
from cloud_inverse.core.search.synthetic import synthetic_precomputed, synthetic_ranges

from synthetic_case import TRUE, composed_source


def _half_case(height=24, width=32):
    """The synthetic terms stored as float16 (as the precompute stores them), with a
    share of the multiple-scattering values pushed into float16's subnormal range."""
    pre, sky_img, _, px = composed_source(height, width)
    rng = np.random.default_rng(11)
    tiny = rng.random(pre.multiple.shape) < 0.2
    pre.multiple = np.where(tiny, pre.multiple * 1e-4, pre.multiple).astype(np.float16)
    pre.tail = pre.tail.astype(np.float16)
    m = pre.multiple.astype(np.float32)
    assert ((m > 0) & (m < 6.1e-5)).any()           # float16 subnormals are exercised
    return pre, model.sky_at_pixels(pre, sky_img), px


def _objective(pre, sky, px, n_levels=64, kappas=None, backend="opencl"):
    target = objective.histograms(px.T, n_levels)
    kap = kappa_grid(synthetic_ranges()) if kappas is None else kappas
    try:
        return objective.KappaObjective(pre, target, TRUE.c_in, sky, kap, backend=backend)
    except CloudInverseError:
        pytest.skip("no OpenCL device")


def _individuals(n=9, seed=3):
    p5 = np.random.default_rng(seed).random((n, 5)) * [10, 0.9, 1, 1, 1]
    p5[0] = TRUE.vector()
    p5[1, 2] = 0.0                                  # no visible pixel at all
    return p5


@pytest.mark.parametrize("n_levels, n_kappa", [(64, None), (300, 5), (64, 20)])
def test_fused_kernel_on_a_float16_table_counts_what_the_reference_counts(n_levels, n_kappa):
    """uchar and ushort look-up tables, the float16 bit-pattern table (exact conversion,
    subnormals included), and a block size reduced for many κ values."""
    pre, sky, px = _half_case()
    kap = None if n_kappa is None else np.linspace(0.0, 0.1, n_kappa)
    obj = _objective(pre, sky, px, n_levels, kap)
    assert obj.cl.fused and obj.terms.half_exact
    co = obj.terms.coefficients(_individuals())
    fast = obj.cl.counts_fused(co, obj.c_in)
    ref = obj.cl.counts_fused(co, obj.c_in, reference=True)
    n_vis = visible(co["sig"], pre.depth).sum(-1)
    assert (fast.sum(-1) == n_vis[:, None, None]).all() and n_vis[1] == 0
    assert np.array_equal(fast, ref)


def test_float16_table_reads_back_exactly():
    pre, _, _ = _half_case(12, 16)
    t = objective.TermTable(pre)
    bits = t.table_half_bits()
    assert bits.dtype == np.uint16 and np.array_equal(bits.view(np.float16).astype(np.float32), t.table)
    pre32 = synthetic_precomputed(12, 16)           # float32 terms: the kernel reads float32
    assert not objective.TermTable(pre32).half_exact


def test_chunk_count_does_not_change_the_counts():
    pre, sky, px = _half_case()
    obj = _objective(pre, sky, px)
    co = obj.terms.coefficients(_individuals())
    a = obj.cl.counts_fused(co, obj.c_in)
    for chunks in (3, obj.cl.C + 5):                # fewer, and more (a larger output buffer)
        obj.cl.C = chunks
        assert np.array_equal(obj.cl.counts_fused(co, obj.c_in), a)


def _coefficients_per_corner(t: objective.TermTable, p5):
    """TermTable.coefficients' rows and weights, corner by corner (the straightforward
    form the vectorised one replaced; the kernel sums the rows in this order)."""
    pre = t.pre
    L_in, g, sig, beta = p5[:, 0], p5[:, 1], p5[:, 2], p5[:, 3]
    si, sw = model.sigma_stencil(pre.sigma, sig)
    gi, gw = model.cubic_stencil(pre.g, g)
    corners = [(gi[:, b], si[:, a], gw[:, b] * sw[:, a]) for b in range(4) for a in range(4)]
    slots = [(np.full(g.shape, j, np.intp), beta ** int(k)) for j, k in enumerate(pre.orders)]
    if t.B:
        b0, wb = model.tail_weights(pre, g, sig, beta)
        slots += [(t.K + b0, 1 - wb), (t.K + np.minimum(b0 + 1, t.B - 1), wb)]
    rows = np.stack([(j * t.G + gi) * t.S + s for j, _ in slots for gi, s, _ in corners], 1)
    wts = np.stack([L_in * coef * w for _, coef in slots for _, _, w in corners], 1).astype(np.float32)
    return rows, wts


@pytest.mark.parametrize("tail", [True, False])
def test_vectorised_coefficients_are_the_per_corner_ones(tail):
    pre = synthetic_precomputed(12, 16, **({} if tail else {"tail_beta": None}))
    t = objective.TermTable(pre)
    p5 = _individuals(12)
    rows, wts = _coefficients_per_corner(t, p5)
    c = t.coefficients(p5)
    assert np.array_equal(c["rows"], rows) and np.array_equal(c["wts"], wts)


def test_numpy_path_agrees_with_opencl_on_a_float16_table():
    pre, sky, px = _half_case()
    a = _objective(pre, sky, px, backend="numpy")
    b = _objective(pre, sky, px)
    p5 = _individuals()
    sa, sb = a.channel_scores(p5), b.channel_scores(p5)
    # float32 sums without FMA may move a pixel across a level boundary
    assert np.abs(sa - sb).max() <= 4.0 / pre.n_pixels and np.abs(sa - sb).mean() < 0.2 / pre.n_pixels
    assert np.array_equal(a(p5)[1][0], b(p5)[1][0])


def test_numpy_lit_one_is_the_term_table():
    pre = synthetic_precomputed(16, 20)
    t = objective.TermTable(pre)
    p5 = _individuals()
    lit, trans = t(p5)
    sun, amb, tr = model.cloud_terms(pre, p5)
    assert np.allclose(lit, sun + amb, rtol=2e-5, atol=1e-6) and np.allclose(trans, tr, rtol=1e-5)
    c = t.coefficients(p5)
    assert np.array_equal(t.lit_one(c, 4), lit[4])


@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_stage_clock_times_the_objective_stages(backend):
    pre, sky, px = _half_case(12, 16)
    clock = objective.StageClock()
    objective.KappaObjective.PROFILE = clock
    try:
        obj = _objective(pre, sky, px, backend=backend)
    finally:
        objective.KappaObjective.PROFILE = None
    obj(_individuals())
    want = {"numpy scores"} if backend == "numpy" else {"coefficients", "kernel", "distances"}
    assert want <= set(clock.seconds) and "kappa selection" in clock.seconds
    assert all(v >= 0 for v in clock.seconds.values()) and all(n == 1 for n in clock.calls.values())
    assert _objective(pre, sky, px, backend=backend).clock is None


def test_batched_looks_are_the_model_s_display_values():
    """model.looks in float32 from the term table (one gather per call) against the
    float64 model (compose.cloud_radiance + apply_atmosphere): the same display values
    to float32 rounding, and lit_batch is lit_one for every individual."""
    from cloud_inverse.core.colour import linear_to_srgb
    from cloud_inverse.core.model import looks
    pre, sky, _ = _half_case()
    p5 = _individuals()
    kappa = np.random.default_rng(5).random((p5.shape[0], 3)) * 0.3
    lk = looks.Looks(pre, sky, TRUE.c_in, max_pixels=200)
    got = lk(p5, kappa)
    sub, idx = looks.subsample(pre, 200)
    L_c = model.cloud_radiance(sub, p5, TRUE.c_in, np.asarray(sky, np.float64)[idx])
    ref = linear_to_srgb(np.clip(model.apply_atmosphere(L_c, sub.t_c, kappa, np.asarray(sky, np.float64)[idx]),
                                 0.0, 1.0)).reshape(p5.shape[0], -1)
    assert got.dtype == np.float32 and got.shape == ref.shape
    np.testing.assert_allclose(got, ref, atol=2e-5)
    tt = objective.TermTable(pre)
    c = tt.coefficients(p5)
    batch = tt.lit_batch(c)
    for i in range(p5.shape[0]):
        np.testing.assert_allclose(batch[i], tt.lit_one(c, i), rtol=2e-6, atol=1e-7)
