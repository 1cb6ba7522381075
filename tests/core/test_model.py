"""The image model on hand-made terms: each equation term where it should be."""
import numpy as np

from cloud_inverse.core.model import compose as model
from cloud_inverse.core.params import Params
from cloud_inverse.core.terms import Precomputed


def _pre(P=6, S=5, G=4, tail=False):
    rng = np.random.default_rng(0)
    sigma, g = np.linspace(0, 2, S), np.linspace(0, 0.9, G)
    multiple = rng.random((2, G, S, P)).astype(np.float32)
    kw = {}
    if tail:
        kw = dict(tail=rng.random((3, G, S, P)).astype(np.float32), tail_beta=np.array([0.0, 0.5, 1.0]))
    return Precomputed(3, 4, np.arange(P, dtype=np.int32) * 2, rng.random(P).astype(np.float32) * 5,
                       np.linspace(-1, 1, P).astype(np.float32), rng.random(P).astype(np.float32),
                       sigma, g, rng.random((S, P)).astype(np.float32), rng.random((S, P)).astype(np.float32),
                       multiple, np.array([2, 3]), meta={}, **kw)


def test_terms_on_grid_nodes_match_the_equations():
    pre = _pre()
    p = np.array([[2.0, 0.3, 1.0, 0.8, 0.5]])  # g=0.3 and sigma=1.0 are grid nodes
    sun, amb, trans = model.cloud_terms(pre, p)
    s, gi = 2, 1
    ph = model.hg_phase(pre.cos_theta.astype(float), 0.3)
    want = 2.0 * (0.8 * ph * pre.single[s] + 0.8 ** 2 * pre.multiple[0, gi, s] + 0.8 ** 3 * pre.multiple[1, gi, s])
    assert np.allclose(sun[0], want, rtol=1e-5)
    assert np.allclose(amb[0], 0.5 * pre.ambient[s], rtol=1e-6)
    assert np.allclose(trans[0], np.exp(-1.0 * pre.depth), rtol=1e-6)


def test_sigma_stencil_is_cubic_lagrange_on_any_grid():
    rng = np.random.default_rng(1)
    grid = 5.0 * np.linspace(0, 1, 11) ** 2                    # quadratic σ nodes
    x = np.concatenate([rng.uniform(0, 5, 200), grid, [-1.0, 7.0]])
    idx, w = model.sigma_stencil(grid, x)
    assert idx.shape == w.shape == (x.size, 4) and np.allclose(w.sum(1), 1.0)
    cubic = lambda s: 0.3 - 1.2 * s + 0.7 * s ** 2 - 0.09 * s ** 3
    want = cubic(np.clip(x, 0, 5))
    assert np.allclose((w * cubic(grid[idx])).sum(1), want, atol=1e-9)   # exact for cubics
    on = np.arange(200, 211)                                   # on a node: that node alone
    assert np.allclose(w[on].max(1), 1.0) and np.array_equal(grid[idx[on, np.argmax(w[on], 1)]], grid)
    for n in (1, 2, 3):                                        # fewer nodes: lower degree, padded
        g = np.linspace(0, 2, n)
        i, ww = model.sigma_stencil(g, np.array([0.5, 1.7]))
        assert np.allclose(ww.sum(1), 1.0) and np.all(i < n)
        if n == 2:
            assert np.allclose(ww[:, :2], [[0.75, 0.25], [0.15, 0.85]])


def test_interpolation_is_cubic_in_sigma_and_in_g_and_batched():
    pre = _pre(tail=True)
    # terms that are cubic polynomials of σ per pixel: the model reproduces them off-node
    s = pre.sigma[:, None]
    coef = np.random.default_rng(2).random((4, pre.n_pixels))
    poly = (coef[0] + coef[1] * s + coef[2] * s ** 2 + coef[3] * s ** 3).astype(np.float32)
    pre.single[:], pre.ambient[:] = poly, 2 * poly
    pre.multiple[:] = poly
    pre.tail[:] = poly
    x = 0.83
    exact = coef[0] + coef[1] * x + coef[2] * x ** 2 + coef[3] * x ** 3
    sun, amb, _ = model.cloud_terms(pre, np.array([[1.0, 0.3, x, 0.5, 1.0]]))
    assert np.allclose(amb[0], 2 * exact, rtol=1e-5)
    ph = model.hg_phase(pre.cos_theta.astype(float), 0.3)
    tail = exact                                               # every tail node holds the same
    assert np.allclose(sun[0], 0.5 * ph * exact + 0.25 * exact + 0.125 * exact + tail, rtol=1e-5)
    # multiple scattering that is a cubic of g per pixel (4 g nodes) is reproduced
    # between the g nodes (a linear look-up was 1–2 % low there at high g), and one call
    # per individual = one batched call
    pre = _pre(tail=True)
    pre.single[:] = 0.0                                        # (its phase is exact in g)
    gg = pre.g[:, None, None]
    cg = np.random.default_rng(3).random((4, 1, pre.n_pixels))
    cubic_g = (cg[0] + cg[1] * gg + cg[2] * gg ** 2 + cg[3] * gg ** 3).astype(np.float32)   # (G, 1, P)
    pre.multiple[:] = cubic_g
    pre.tail[:] = cubic_g
    rows = np.array([[1.0, g, 0.75, 0.5, 0.1] for g in (0.0, 0.3, 0.15, 0.77)])
    batch = model.cloud_terms(pre, rows)[0]
    for i, g in enumerate(rows[:, 1]):
        ms = cg[0, 0] + cg[1, 0] * g + cg[2, 0] * g ** 2 + cg[3, 0] * g ** 3
        assert np.allclose(batch[i], (0.25 + 0.125 + 1.0) * ms, rtol=1e-5), g
    one = model.cloud_terms(pre, rows[2:3])[0]
    assert np.allclose(one[0], batch[2])


def test_hg_phase_normalised():
    mu = np.linspace(-1, 1, 200001)
    for g in (0.0, 0.5, 0.85):
        integral = 2 * np.pi * np.trapezoid(model.hg_phase(mu, g), mu)
        assert abs(integral - 1) < 1e-3


def test_compose_image_keeps_sky_outside_cloud_and_applies_haze():
    pre = _pre()
    sky = np.full((3, 4, 3), 0.25, np.float32)
    clear = model.compose_image(pre, Params(kappa_a=(0, 0, 0)), sky)
    hazy = model.compose_image(pre, Params(kappa_a=(50.0, 50.0, 50.0)), sky)
    m = pre.mask()
    assert np.allclose(clear[~m], 0.25) and np.allclose(hazy[m], 0.25, atol=1e-3)


def _primary_terms(sigma):
    """single, ambient (S, P) float64 of the test cloud at σ nodes ``sigma`` (no MS)."""
    import numpy as np
    from cloud_inverse.core import precompute as pc
    from cloud_inverse.core.precompute import backends
    from cloud_inverse.core.io import procedural
    sc = procedural.default_scene(shape=(48, 30, 48), width=64, height=48, seed=0)
    geo = pc.prepare_geometry(sc)
    hit = np.flatnonzero(geo.t1 > geo.t0)
    out = backends.get("numpy").march_primary(geo.density, geo.sun_depth, geo.origins[hit], geo.dirs[hit],
                                              geo.t0[hit], geo.t1[hit], 0.5 * geo.voxel_bu,
                                              np.asarray(sigma, np.float64))
    cloud = out["depth"] > 0
    return out["single"][:, cloud].astype(np.float64), out["ambient"][:, cloud].astype(np.float64)


def test_sigma_grid_interpolation_error_off_nodes():
    """Off-node σ_t: the model interpolates every term cubically over 4 σ nodes
    (model.sigma_stencil, as the search's TermTable does). Measured, image proxy
    0.36·single + 0.05·ambient on the test cloud over σ 0.02–5: the default quadratic
    11-node grid within 1.35 % in mean (per-pixel rms 1.24 %; linear interpolation:
    3.3 % / 2.6 %), a uniform grid 12.7 % (linear: 18 %); the default 16 quadratic
    nodes 0.31 % (rms 0.28 %). Multiple scattering and the composed image:
    model.sigma_stencil's and precompute.sigma_grid's docstrings."""
    import numpy as np
    from cloud_inverse.core.model import compose as model
    from cloud_inverse.core import precompute as pc
    dense = np.linspace(0.02, 5.0, 120)
    sd, ad = _primary_terms(dense)

    def worst(nodes):
        sn, an = _primary_terms(nodes)
        idx, w = model.sigma_stencil(nodes, dense)
        img_all = 0.36 * model.stencil_rows(sn, idx, w) + 0.05 * model.stencil_rows(an, idx, w)
        errs = []
        for j in range(dense.size):
            img, ref = img_all[j], 0.36 * sd[j] + 0.05 * ad[j]
            errs.append((abs(img.mean() / ref.mean() - 1), np.sqrt(np.mean((img / ref - 1) ** 2))))
        return np.max(errs, axis=0)

    quad = pc.sigma_grid(pc.PrecomputeConfig(sigma_max=5.0, n_sigma=11), None)
    assert quad[0] == 0 and np.all(np.diff(quad) > 0) and quad[1] < 0.1
    uni = pc.sigma_grid(pc.PrecomputeConfig(sigma_max=5.0, n_sigma=11, sigma_spacing=1.0), None)
    np.testing.assert_allclose(uni, np.linspace(0, 5, 11))
    # the irregular-grid path of _grid_weights is the same interpolation as the regular one
    a, b = model._grid_weights(uni, dense), model._grid_weights_irregular(uni, dense)
    assert np.array_equal(a[0], b[0]) and np.allclose(a[1], b[1])
    q, u = worst(quad), worst(uni)
    d = worst(pc.sigma_grid(pc.PrecomputeConfig(sigma_max=5.0), None))      # the default, 16 nodes
    assert q[0] <= 0.02 and q[1] <= 0.018, q
    assert u[0] >= 3 * q[0], (u, q)
    assert d[0] <= 0.005 and d[1] <= 0.005, d


def test_the_tail_between_albedo_nodes_follows_geometric_orders():
    """Orders that fall off as f^(k) = c_q·r^k, r its own at every (g, σ) node: the tail
    summed at the default albedo nodes is read back at albedos between them to 0.2 %
    (the decay fit finds each node's r), where the chord between two nodes, the
    linear weight the model used to take, is too bright by up to 4.4 % here."""
    from cloud_inverse.core.precompute.config import DEFAULT_TAIL_BETA
    pre = _pre(P=8, S=5, G=4, tail=True)
    first, last = pre.n_max + 1, 24
    pre.meta["k_max"] = last
    nodes = np.array(DEFAULT_TAIL_BETA)
    r = np.linspace(0.5, 0.95, pre.g.size * pre.sigma.size).reshape(pre.g.size, pre.sigma.size)
    c = np.random.default_rng(3).random(pre.n_pixels) + 0.5

    def exact(beta, gi, si):
        return c * sum((beta * r[gi, si]) ** k for k in range(first, last + 1))

    pre.tail = np.stack([[[exact(b, gi, si) for si in range(pre.sigma.size)] for gi in range(pre.g.size)]
                         for b in nodes]).astype(np.float32)
    pre.tail_beta = nodes
    assert np.abs(pre.tail_decay() - r).max() <= 0.005
    worst_chord = 0.0
    for beta in (0.75, 0.93, 0.965, 0.99):
        for gi in range(pre.g.size):
            for si in range(1, pre.sigma.size):
                b0, w = model.tail_weights(pre, pre.g[[gi]], pre.sigma[[si]], np.array([beta]))
                got = (1 - w[0]) * pre.tail[b0[0], gi, si] + w[0] * pre.tail[b0[0] + 1, gi, si]
                np.testing.assert_allclose(got, exact(beta, gi, si), rtol=2e-3)
                wl = (beta - nodes[b0[0]]) / (nodes[b0[0] + 1] - nodes[b0[0]])
                chord = (1 - wl) * pre.tail[b0[0], gi, si] + wl * pre.tail[b0[0] + 1, gi, si]
                worst_chord = max(worst_chord, float((chord / exact(beta, gi, si)).max()) - 1)
    assert worst_chord > 0.01
    # on a node: that node exactly; a sub-sampled copy interpolates with the same decay
    b0, w = model.tail_weights(pre, pre.g[[1]], pre.sigma[[2]], np.array([nodes[9]]))
    assert b0[0] + w[0] in (9, 10) and (w[0] == 0.0 or w[0] == 1.0)
    sub = pre.at_pixels(np.array([0, 3]))
    assert sub.tail_decay() is pre.tail_decay()
