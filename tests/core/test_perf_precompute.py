"""The precompute kernels' inline builtins (issue #15): on pocl's CPU driver the simple
builtins (fmin, fmax, floor, mad, dot, fabs, clamp, sqrt, mul_hi) are replaced by
inline forms; every precomputed term must come out bit for bit as with pocl's own.
Skips where no OpenCL device exists. No timings are asserted."""
from __future__ import annotations

import numpy as np
import pytest

from cloud_inverse.core import precompute as pc
from cloud_inverse.core.io import procedural
from cloud_inverse.core.precompute.backends import opencl_backend as ob

needs_cl = pytest.mark.skipif(not ob.devices(), reason="no OpenCL device here")


@needs_cl
@pytest.mark.parametrize("sun_mis", [0, 2])
def test_inline_builtins_give_the_same_terms_bit_for_bit(sun_mis):
    fast = ob.OpenCLBackend()
    if not fast.inline_builtins:
        pytest.skip("not pocl's CPU driver: the builtins stay pocl's own")
    plain = ob.OpenCLBackend()
    plain.inline_builtins = False
    scene = procedural.default_scene((40, 24, 40), width=48, height=36, seed=3)
    cfg = pc.PrecomputeConfig(seed=5, spp=32, sun_mis=sun_mis)
    a, b = pc.precompute(scene, cfg, backend=plain), pc.precompute(scene, cfg, backend=fast)
    assert a.n_pixels > 100
    for name in ("t_c", "depth", "single", "ambient", "multiple", "tail"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
