"""Laplace fill (paper §4.1, Pérez et al. 2003): the sky behind the clouds.

Solve ∇²u = 0 over the unknown pixels, per channel, with Dirichlet values taken from
the known neighbours and a zero-flux (Neumann) condition at the image border. The
5-point discrete Laplacian gives, for each unknown pixel p with in-image neighbours
N(p):   |N(p)| u_p − Σ_{q∈N(p) unknown} u_q = Σ_{q∈N(p) known} f_q,
a symmetric positive definite system (every connected unknown region touches a known
pixel), solved matrix-free by Jacobi-preconditioned conjugate gradients, coarse to fine: each
pyramid level starts from the upsampled solution of the level below, so the fine
levels only remove the high-frequency error near the boundary and need few iterations.
NumPy, and OpenCV for the bilinear upsampling; no SciPy (Blender does not ship it, and
OpenCV has no harmonic fill: its inpainting solves other equations).
"""
from __future__ import annotations

import cv2
import numpy as np

from ..errors import CloudInverseError

_COARSEST = 48  # solve levels down to about this many pixels on the short side


class _Operator:
    """Matrix-free system of one level on the full grid (shifted slices, no gathers).

    Vectors are (C, H, W) float32 arrays, zero at known pixels (channel-first, so each
    channel is one contiguous plane). ``w`` (H, W) is 1 at unknown pixels; ``deg`` (H, W)
    the number of in-image neighbours; ``b`` (C, H, W) the sum of the known neighbours'
    values at unknown pixels.
    """

    def __init__(self, values: np.ndarray, unknown: np.ndarray):
        c, h, w = values.shape
        self.w = unknown.astype(np.float32)
        deg = np.full((h, w), 4.0, np.float32)
        deg[0, :] -= 1
        deg[-1, :] -= 1
        deg[:, 0] -= 1
        deg[:, -1] -= 1
        self.deg = deg
        self.inv_d = self.w / deg
        known_vals = values * (1.0 - self.w)
        self.b = self._neighbour_sum(known_vals)
        self.b *= self.w
        self.n = int(unknown.sum())

    @staticmethod
    def _neighbour_sum(x: np.ndarray) -> np.ndarray:
        s = np.zeros_like(x)
        s[:, 1:] += x[:, :-1]
        s[:, :-1] += x[:, 1:]
        s[:, :, 1:] += x[:, :, :-1]
        s[:, :, :-1] += x[:, :, 1:]
        return s

    def apply(self, x: np.ndarray) -> np.ndarray:
        """A x for x (C, H, W), zero at known pixels."""
        out = x * self.deg
        out[:, 1:] -= x[:, :-1]
        out[:, :-1] -= x[:, 1:]
        out[:, :, 1:] -= x[:, :, :-1]
        out[:, :, :-1] -= x[:, :, 1:]
        out *= self.w
        return out


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-channel dot product of two (C, H, W) float32 arrays → (C,) float64 (BLAS)."""
    return np.array([float(np.dot(a[i].ravel(), b[i].ravel())) for i in range(a.shape[0])])


def _cg(op: _Operator, x: np.ndarray, tol: float, max_iter: int) -> tuple[np.ndarray, int, float]:
    """Jacobi-preconditioned CG on all channels at once (each channel its own scalars).

    x (C, H, W) start, zero at known pixels. Returns (x, iterations, relative residual
    ‖b − Ax‖/‖b‖ of the worst channel).
    """
    b = op.b
    bnorm = np.sqrt(np.maximum(_dot(b, b), 1e-60))
    r = b - op.apply(x)
    z = r * op.inv_d
    p = z.copy()
    rz = _dot(r, z)
    rel = float(np.max(np.sqrt(_dot(r, r)) / bnorm))
    it = 0
    while it < max_iter and rel > tol:
        ap = op.apply(p)
        pap = _dot(p, ap)
        alpha = np.where(pap > 0, rz / np.where(pap > 0, pap, 1), 0).astype(np.float32)[:, None, None]
        np.multiply(p, alpha, out=z)   # z is free until the preconditioner step
        x += z
        np.multiply(ap, alpha, out=ap)
        r -= ap
        it += 1
        rel = float(np.max(np.sqrt(_dot(r, r)) / bnorm))
        if rel <= tol:
            break
        np.multiply(r, op.inv_d, out=z)
        rz_new = _dot(r, z)
        beta = np.where(rz > 0, rz_new / np.where(rz > 0, rz, 1), 0).astype(np.float32)[:, None, None]
        p *= beta
        p += z
        rz = rz_new
    return x, it, rel


def _downsample(values: np.ndarray, unknown: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """2×2 block average of the known values; a coarse pixel is known if any child is."""
    h, w, c = values.shape
    h2, w2 = (h + 1) // 2, (w + 1) // 2
    ph, pw = h2 * 2 - h, w2 * 2 - w
    known = np.pad(~unknown, ((0, ph), (0, pw)), mode="edge").astype(np.float32)
    v = np.pad(values, ((0, ph), (0, pw), (0, 0)), mode="edge") * known[..., None]
    ks = known.reshape(h2, 2, w2, 2).sum(axis=(1, 3))
    vs = v.reshape(h2, 2, w2, 2, c).sum(axis=(1, 3))
    coarse_known = ks > 0
    out = np.zeros((h2, w2, c), np.float32)
    out[coarse_known] = vs[coarse_known] / ks[coarse_known][:, None]
    return out, ~coarse_known


def _upsample(coarse: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear upsampling (pixel centres aligned) of (h, w, C) to (H, W, C)."""
    up = cv2.resize(coarse, (2 * coarse.shape[1], 2 * coarse.shape[0]), interpolation=cv2.INTER_LINEAR)
    if up.ndim == 2:
        up = up[..., None]
    return up[: shape[0], : shape[1]]


def laplace_fill(values: np.ndarray, unknown: np.ndarray, tol: float = 1e-4,
                 max_iter: int = 2000, coarse_iter: int | None = None,
                 max_side: int | None = None) -> tuple[np.ndarray, dict]:
    """Fill the unknown pixels of ``values`` with the harmonic interpolant of the known ones.

    values  (H, W) or (H, W, C) float: known pixels are kept exactly; unknown ones ignored.
    unknown (H, W) bool: the pixels to solve for.
    tol     relative residual ‖b − Au‖/‖b‖ (worst channel) to reach at full resolution.
    max_iter  CG iterations allowed at full resolution.
    coarse_iter  CG iterations per coarser level (None: to ``tol`` too).
    max_side  solve only on pyramid levels whose longest side is at most this; the finer
              ones get the bilinear upsampling of that solution (known pixels are always
              kept exactly). The fill is smooth, so this trades little accuracy for time.
    Returns (filled array, same shape and float32; info dict: iterations per level, residual).
    """
    vals = np.asarray(values, dtype=np.float32)
    squeeze = vals.ndim == 2
    if squeeze:
        vals = vals[..., None]
    unknown = np.asarray(unknown, dtype=bool)
    if unknown.shape != vals.shape[:2]:
        raise CloudInverseError(f"Laplace fill: mask {unknown.shape} does not match image {vals.shape[:2]}")
    out = vals.copy()
    info = {"iterations": [], "residual": 0.0, "unknown": int(unknown.sum())}
    if not unknown.any():
        return (out[..., 0] if squeeze else out), info
    if unknown.all():
        raise CloudInverseError("Laplace fill: no known pixel to fill from (the whole image is unknown)")

    pyramid = [(vals, unknown)]
    while min(pyramid[-1][1].shape) > 2 * _COARSEST and pyramid[-1][1].any():
        pyramid.append(_downsample(*pyramid[-1]))

    def solved(level: int) -> bool:
        # the coarsest level is always solved; finer ones up to max_side
        return level == len(pyramid) - 1 or max_side is None or max(pyramid[level][1].shape) <= max_side

    guess = None
    for level in range(len(pyramid) - 1, -1, -1):
        v, unk = pyramid[level]
        sol = v.copy()
        if guess is not None:
            sol[unk] = guess[unk]
        else:
            sol[unk] = v[~unk].mean(axis=0)   # coarsest level: start from the known mean
        if not solved(level):
            info["iterations"].append(0)      # only upsampled here
        elif unk.any():
            vc = np.ascontiguousarray(np.moveaxis(v, 2, 0))
            op = _Operator(vc, unk)
            x = np.ascontiguousarray(np.moveaxis(sol, 2, 0)) * op.w
            finest = level == 0 or not solved(level - 1)
            iters = max_iter if (finest or coarse_iter is None) else coarse_iter
            x, it, rel = _cg(op, x, tol, iters)
            sol = np.moveaxis(vc * (1.0 - op.w) + x, 0, 2)
            info["iterations"].append(it)
            if finest:
                info["residual"] = rel
        if level > 0:
            guess = _upsample(sol, pyramid[level - 1][0].shape[:2])
    out = sol
    return (out[..., 0] if squeeze else out), info
