"""The Laplace fill reproduces harmonic functions inside holes (the known answer)."""
import numpy as np
import pytest

from cloud_inverse.core.errors import CloudInverseError
from cloud_inverse.core.photo.poisson import laplace_fill


def _grid(n):
    y, x = np.mgrid[0:n, 0:n].astype(np.float64)
    return y, x


@pytest.mark.parametrize("n", [64, 200])
def test_saddle_and_ramp_reproduced_inside_a_hole_with_an_island(n):
    # x² − y² and linear ramps are exactly harmonic for the 5-point Laplacian too
    y, x = _grid(n)
    f = ((x - n / 2) ** 2 - (y - n / 3) ** 2) / n ** 2
    truth = np.stack([f, 0.2 + 0.5 * x / n, 0.5 - f + 0.3 * y / n], -1).astype(np.float32)
    unknown = np.zeros((n, n), bool)
    unknown[n // 8: 7 * n // 8, n // 5: 4 * n // 5] = True
    unknown &= ~((x - n / 2) ** 2 + (y - n / 2) ** 2 < (n / 10) ** 2)   # a known island inside
    given = truth.copy()
    given[unknown] = 7.0            # garbage where unknown: must not matter
    out, info = laplace_fill(given, unknown, tol=1e-7, max_iter=5000)
    err = np.abs(out - truth)[unknown].max()
    assert err < 2e-4 * np.ptp(truth), (err, info)
    assert np.array_equal(out[~unknown], truth[~unknown])     # known pixels kept exactly
    assert info["residual"] <= 1e-7


def test_hole_touching_the_border_uses_zero_flux_there():
    # f depends on x only, so ∂f/∂y = 0 at the top edge: the Neumann fill must reproduce it
    n = 96
    y, x = _grid(n)
    truth = (0.1 + 0.8 * x / n).astype(np.float32)
    unknown = np.zeros((n, n), bool)
    unknown[:40, 20:70] = True
    out, _ = laplace_fill(truth, unknown, tol=1e-8, max_iter=5000)
    assert out.shape == truth.shape
    assert np.abs(out - truth)[unknown].max() < 1e-4


def test_default_tolerance_is_close_and_max_side_upsamples_smoothly():
    n = 512
    y, x = _grid(n)
    truth = np.stack([0.3 + 0.2 * np.sin(np.pi * x / n) * np.sinh(np.pi * y / n) / np.sinh(np.pi)] * 3, -1)
    truth = truth.astype(np.float32)
    unknown = np.zeros((n, n), bool)
    unknown[100:400, 50:450] = True
    out, info = laplace_fill(truth, unknown)            # default tol
    assert np.abs(out - truth)[unknown].max() < 0.01 * np.ptp(truth)
    out2, info2 = laplace_fill(truth, unknown, max_side=256)
    assert info2["iterations"][-1] == 0                  # finest level only upsampled
    assert np.array_equal(out2[~unknown], truth[~unknown])
    assert np.abs(out2 - truth)[unknown].max() < 0.03 * np.ptp(truth)


def test_nothing_unknown_and_everything_unknown():
    v = np.random.default_rng(0).random((20, 30, 3)).astype(np.float32)
    out, info = laplace_fill(v, np.zeros((20, 30), bool))
    assert np.array_equal(out, v) and info["iterations"] == []
    with pytest.raises(CloudInverseError, match="no known pixel"):
        laplace_fill(v, np.ones((20, 30), bool))
    with pytest.raises(CloudInverseError, match="does not match"):
        laplace_fill(v, np.ones((10, 30), bool))
