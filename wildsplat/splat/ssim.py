"""The training loss's SSIM (11x11 Gaussian window, sigma 1.5, zero padding, as 3DGS's loss).

``ssim_torch`` is the PyTorch ops (CUDA, and the reference); ``ssim_loss`` on CPU tensors runs
numba kernels with a hand-written backward instead, since PyTorch's grouped convolutions took
53-59 ms of a 0.44-0.49 s step on one core, the kernels 15-18 ms (docs/BENCHMARKS.md). The
window is separable and symmetric, so each blur is two 1-D passes, and the adjoint of the
zero-padded blur is the blur itself: the gradient with respect to the image is three more
blurs, ``blur(dS/dmu_x) + 2 x blur(dS/dE[xx]) + y blur(dS/dE[xy])``.
"""

from __future__ import annotations

import numba
import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

RADIUS = 5
SIGMA = 1.5
C1, C2 = 0.01**2, 0.03**2
"""SSIM's constants for images in [0, 1] (Wang et al. 2004: K1 = 0.01, K2 = 0.03)."""


def window() -> NDArray[np.float64]:
    """The 1-D Gaussian of the separable 11x11 window, summing to 1 (float64: each caller rounds
    it to its images' precision, so float64 images keep a float64 window)."""
    g = np.exp(-((np.arange(2 * RADIUS + 1) - RADIUS) ** 2) / (2 * SIGMA**2))
    return g / g.sum()


def ssim_torch(img: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Differentiable mean SSIM of ``(H, W, 3)`` images, in PyTorch ops."""
    x = img.permute(2, 0, 1)[None]
    y = ref.permute(2, 0, 1)[None]
    g = torch.from_numpy(window()).to(device=x.device, dtype=x.dtype)
    # Five maps blurred at once, the separable window as two 1-D passes.
    stack = torch.cat([x, y, x * x, y * y, x * y], 1)
    rows = g.reshape(1, 1, 1, 11).expand(15, 1, 1, 11).contiguous()
    blurred = F.conv2d(F.conv2d(stack, rows, padding=(0, 5), groups=15), rows.transpose(2, 3), padding=(5, 0), groups=15)
    mu_x, mu_y, exx, eyy, exy = blurred.split(3, 1)
    sxx, syy, sxy = exx - mu_x**2, eyy - mu_y**2, exy - mu_x * mu_y
    return (((2 * mu_x * mu_y + C1) * (2 * sxy + C2)) / ((mu_x**2 + mu_y**2 + C1) * (sxx + syy + C2))).mean()


@numba.njit(cache=True, inline="always")
def _product(u, v, product):  # type: ignore[no-untyped-def]
    if product == 0:
        return u
    if product == 1:
        return v
    if product == 2:
        return u * u
    if product == 3:
        return v * v
    return u * v


@numba.njit(parallel=True, cache=True, fastmath=True)
def _blur(a, b, products, w):  # type: ignore[no-untyped-def]
    """Blurred maps of ``a`` and ``b`` ``(C, H, W)`` by the window ``w``, zero padded, for each
    product of ``products`` (0: a, 1: b, 2: a a, 3: b b, 4: a b), ``(len(products) C, H, W)``, made
    on the fly. Rows, then columns, through zero-padded copies, so that every inner loop runs over
    consecutive floats with no bounds to test (loops the compiler vectorises)."""
    c, h, wd = a.shape
    taps = len(w)
    r = taps // 2
    out = np.empty((len(products) * c, h, wd), np.float32)
    for m in numba.prange(len(products) * c):
        product, ch = products[m // c], m % c
        line = np.zeros(wd + 2 * r, np.float32)
        rows = np.zeros((h + 2 * r, wd), np.float32)
        for i in range(h):
            for j in range(wd):
                line[r + j] = _product(a[ch, i, j], b[ch, i, j], product)
            row = rows[i + r]
            for k in range(taps):
                wk = w[k]
                for j in range(wd):
                    row[j] += wk * line[j + k]
        for i in range(h):
            dst = out[m, i]
            dst[:] = 0.0
            for k in range(taps):
                wk = w[k]
                src = rows[i + k]
                for j in range(wd):
                    dst[j] += wk * src[j]
    return out


@numba.njit(parallel=True, cache=True, fastmath=True)
def _ssim_maps(x, y, blurred):  # type: ignore[no-untyped-def]
    """The mean SSIM, and per pixel its derivatives with respect to mu_x, E[xx] and E[xy] (the
    blurred maps that depend on ``x``), from the five blurred maps of ``x, y, xx, yy, xy``."""
    c, h, wd = x.shape
    grads = np.empty((3 * c, h, wd), np.float32)
    total = np.zeros(c)
    for ch in numba.prange(c):
        s_sum = 0.0
        for i in range(h):
            for j in range(wd):
                mx, my = blurred[ch, i, j], blurred[c + ch, i, j]
                exx, eyy, exy = blurred[2 * c + ch, i, j], blurred[3 * c + ch, i, j], blurred[4 * c + ch, i, j]
                a1 = 2.0 * mx * my + C1
                a2 = 2.0 * (exy - mx * my) + C2
                b1 = mx * mx + my * my + C1
                b2 = (exx - mx * mx) + (eyy - my * my) + C2
                s = a1 * a2 / (b1 * b2)
                s_sum += s
                grads[ch, i, j] = 2.0 * my * (a2 - a1) / (b1 * b2) - 2.0 * mx * s / b1 + 2.0 * mx * s / b2
                grads[c + ch, i, j] = -s / b2
                grads[2 * c + ch, i, j] = 2.0 * a1 / (b1 * b2)
        total[ch] = s_sum
    return total.sum() / (c * h * wd), grads


FIVE = np.arange(5)
"""The maps SSIM blurs: x, y, xx, yy, xy."""
ONE = np.zeros(1, np.int64)


def _channels(t: torch.Tensor) -> NDArray[np.float32]:
    return np.ascontiguousarray(t.detach().permute(2, 0, 1).numpy(), dtype=np.float32)


class _Ssim(torch.autograd.Function):
    @staticmethod
    def forward(ctx, img, ref):  # type: ignore[no-untyped-def, override]
        x, y = _channels(img), _channels(ref)
        w = window().astype(np.float32)
        value, grads = _ssim_maps(x, y, _blur(x, y, FIVE, w))
        ctx.saved = (x, y, grads, w)
        return torch.tensor(value, dtype=img.dtype)

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[no-untyped-def, override]
        x, y, grads, w = ctx.saved
        c = x.shape[0]
        b = _blur(grads, grads, ONE, w)
        d = (b[:c] + 2.0 * x * b[c : 2 * c] + y * b[2 * c :]) * (float(grad_out) / x.size)
        return torch.from_numpy(np.ascontiguousarray(d.transpose(1, 2, 0))), None


def ssim_loss(img: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of ``(H, W, 3)`` images, differentiable in ``img``: numba kernels on the CPU,
    PyTorch ops elsewhere."""
    if img.device.type != "cpu" or ref.requires_grad:
        return ssim_torch(img, ref)
    return _Ssim.apply(img, ref)  # type: ignore[no-any-return]
