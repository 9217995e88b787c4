"""CPU rasterizer for 2D Gaussian surfels (2DGS, Huang et al. 2024): ray-splat intersection,
front-to-back compositing of colour, normal and depth channels, and its hand-written backward
pass, compiled with numba (``parallel=True``, one tile per task).

A surfel is given by its 3x3 splat-to-screen matrix ``T = K [R|t] [s_u t_u, s_v t_v, p]``
(rows ``Tu``, ``Tv``, ``Tw``): the surfel point ``(u, v)`` lands on the homogeneous pixel
``T (u, v, 1)``. A pixel's ray meets the surfel plane where ``(u, v, 1)`` is parallel to
``(x Tw - Tu) x (y Tw - Tv)`` -- the intersection of two planes through the camera centre, exact
and without inverting ``T``. The Gaussian is evaluated there; as in the 2DGS code, the smaller of
that and a screen-space Gaussian of variance 1/2 px^2 around the projected centre is used
(``rho = min(rho3d, rho2d)``), so a surfel seen edge-on still covers about a pixel.

Channels, per pixel, each ``sum_i w_i f_i`` with ``w_i = alpha_i T_i``: colour (3), camera-space
normal (3), depth ``z``, and ``m``, ``m^2`` of the NDC-mapped depth ``m`` the depth-distortion
loss uses (``sum_ij w_i w_j (m_i - m_j)^2 / 2 = A M2 - M1^2`` with ``A`` the alpha, so the loss
is a function of the channels and needs no pass of its own). The median depth (where the
transmittance crosses 1/2) is returned too, without gradient. The compositing rules, the tiles,
the depth order (of surfel centres) and the backward recursion are those of ``rasterize.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from wildsplat.splat.core import ALPHA_MAX, ALPHA_MIN, FILTER, NEAR, T_MIN, TILE
from wildsplat.splat.rasterize import Binning, backward_tile_state, bin_tiles, reduce_entries, tile_box

FAR = 100.0
"""Far plane of the NDC depth mapping ``m = FAR / (FAR - NEAR) (1 - NEAR / z)`` (2DGS's values)."""
FEATS = 6
"""Per-surfel channels: colour and camera-space normal."""
CHANNELS = FEATS + 3
"""Output channels: colour (3), normal (3), depth, m, m^2."""
M_SCALE = FAR / (FAR - NEAR)

F32 = NDArray[np.float32]


@numba.njit(cache=True, inline="always", fastmath=True)
def _intersect(tmat, center, g, x, y):  # type: ignore[no-untyped-def]
    """``rho``, depth, whether the 3D term won, ``u``, ``v``, and ``p2`` (the homogeneous scale of
    the intersection, which the backward pass divides by) of surfel ``g`` at pixel ``(x, y)``."""
    kx0, kx1, kx2 = x * tmat[g, 6] - tmat[g, 0], x * tmat[g, 7] - tmat[g, 1], x * tmat[g, 8] - tmat[g, 2]
    ky0, ky1, ky2 = y * tmat[g, 6] - tmat[g, 3], y * tmat[g, 7] - tmat[g, 4], y * tmat[g, 8] - tmat[g, 5]
    p0, p1, p2 = kx1 * ky2 - kx2 * ky1, kx2 * ky0 - kx0 * ky2, kx0 * ky1 - kx1 * ky0
    dx, dy = center[g, 0] - x, center[g, 1] - y
    rho2 = FILTER * (dx * dx + dy * dy)
    if p2 == 0.0:
        return rho2, tmat[g, 8], False, 0.0, 0.0, p2
    u, v = p0 / p2, p1 / p2
    rho3 = u * u + v * v
    if rho3 <= rho2:
        return rho3, u * tmat[g, 6] + v * tmat[g, 7] + tmat[g, 8], True, u, v, p2
    return rho2, tmat[g, 8], False, u, v, p2


@numba.njit(parallel=True, cache=True, fastmath=True)
def _forward(ids, ranges, tiles_x, width, height, tmat, center, rects, opacities, feats, background):  # type: ignore[no-untyped-def]
    maps = np.zeros((height, width, CHANNELS), np.float32)
    final_t = np.ones((height, width), np.float32)
    last = np.zeros((height, width), np.int64)
    median = np.zeros((height, width), np.float32)
    for t in numba.prange(ranges.shape[0]):
        start, end = ranges[t, 0], ranges[t, 1]
        X0, Y0, X1, Y1 = tile_box(t, tiles_x, width, height)
        npix = (X1 - X0 + 1) * (Y1 - Y0 + 1)
        T = np.ones(TILE * TILE)
        acc = np.zeros((TILE * TILE, CHANNELS))
        med = np.zeros(TILE * TILE)
        stop = np.full(TILE * TILE, start)
        done = np.zeros(TILE * TILE, np.bool_)
        n_done = 0
        for k in range(start, end):
            g = ids[k]
            op = opacities[g]
            for py in range(max(Y0, rects[g, 2]), min(Y1, rects[g, 3]) + 1):
                for px in range(max(X0, rects[g, 0]), min(X1, rects[g, 1]) + 1):
                    i = (py - Y0) * TILE + (px - X0)
                    if done[i]:
                        continue
                    rho, z, _, _, _, _ = _intersect(tmat, center, g, px + 0.5, py + 0.5)
                    if z < NEAR:
                        continue
                    alpha = min(ALPHA_MAX, op * np.exp(-0.5 * rho))
                    if alpha < ALPHA_MIN:
                        continue
                    test_t = T[i] * (1.0 - alpha)
                    if test_t < T_MIN:
                        done[i] = True
                        n_done += 1
                        continue
                    w = alpha * T[i]
                    for c in range(FEATS):
                        acc[i, c] += feats[g, c] * w
                    m = M_SCALE * (1.0 - NEAR / z)
                    acc[i, FEATS] += z * w
                    acc[i, FEATS + 1] += m * w
                    acc[i, FEATS + 2] += m * m * w
                    if T[i] > 0.5:
                        med[i] = z
                    T[i] = test_t
                    stop[i] = k + 1
            if n_done == npix:
                break
        for py in range(Y0, Y1 + 1):
            for px in range(X0, X1 + 1):
                i = (py - Y0) * TILE + (px - X0)
                for c in range(CHANNELS):
                    maps[py, px, c] = acc[i, c]
                for c in range(3):
                    maps[py, px, c] += T[i] * background[c]
                final_t[py, px] = T[i]
                last[py, px] = stop[i]
                median[py, px] = med[i]
    return maps, final_t, last, median


@numba.njit(parallel=True, cache=True, fastmath=True)
def _backward(  # type: ignore[no-untyped-def]
    ids,
    ranges,
    tiles_x,
    width,
    height,
    tmat,
    center,
    rects,
    opacities,
    feats,
    background,
    final_t,
    last,
    grad_maps,
    grad_alpha,
):
    # Per entry: d T (9), d centre (2), d opacity (1), d features (6).
    grads = np.zeros((ids.shape[0], 18), np.float32)
    for t in numba.prange(ranges.shape[0]):
        start = ranges[t, 0]
        X0, Y0, X1, Y1 = tile_box(t, tiles_x, width, height)
        T, t_final, stop, dpix, bg_dot, end = backward_tile_state(X0, Y0, X1, Y1, start, final_t, last, grad_maps, background)
        for py in range(Y0, Y1 + 1):  # the final transmittance multiplies the background seen, minus the alpha
            for px in range(X0, X1 + 1):
                bg_dot[(py - Y0) * TILE + (px - X0)] -= grad_alpha[py, px]
        acc = np.zeros((TILE * TILE, CHANNELS))
        last_alpha = np.zeros(TILE * TILE)
        last_f = np.zeros((TILE * TILE, CHANNELS))
        f = np.zeros(CHANNELS)
        gk = np.zeros(18)
        for k in range(end - 1, start - 1, -1):
            g = ids[k]
            op = opacities[g]
            for c in range(18):
                gk[c] = 0.0
            Tw0, Tw1, Tw2 = tmat[g, 6], tmat[g, 7], tmat[g, 8]
            for py in range(max(Y0, rects[g, 2]), min(Y1, rects[g, 3]) + 1):
                for px in range(max(X0, rects[g, 0]), min(X1, rects[g, 1]) + 1):
                    i = (py - Y0) * TILE + (px - X0)
                    if k >= stop[i]:
                        continue
                    x, y = px + 0.5, py + 0.5
                    rho, z, is3d, u, v, p2 = _intersect(tmat, center, g, x, y)
                    if z < NEAR:
                        continue
                    G = np.exp(-0.5 * rho)
                    raw = op * G
                    alpha = min(ALPHA_MAX, raw)
                    if alpha < ALPHA_MIN:
                        continue
                    T[i] = T[i] / (1.0 - alpha)
                    w = alpha * T[i]
                    m = M_SCALE * (1.0 - NEAR / z)
                    for c in range(FEATS):
                        f[c] = feats[g, c]
                        gk[12 + c] += w * dpix[i, c]
                    f[FEATS], f[FEATS + 1], f[FEATS + 2] = z, m, m * m
                    la = last_alpha[i]
                    d_alpha = 0.0
                    for c in range(CHANNELS):
                        acc[i, c] = la * last_f[i, c] + (1.0 - la) * acc[i, c]
                        last_f[i, c] = f[c]
                        d_alpha += (f[c] - acc[i, c]) * dpix[i, c]
                    last_alpha[i] = alpha
                    d_alpha = d_alpha * T[i] - t_final[i] / (1.0 - alpha) * bg_dot[i]
                    dm = M_SCALE * NEAR / (z * z)
                    dz = w * (dpix[i, FEATS] + dm * (dpix[i, FEATS + 1] + 2.0 * m * dpix[i, FEATS + 2]))
                    d_rho = 0.0
                    if raw < ALPHA_MAX:  # clamped: alpha does not depend on the surfel
                        d_rho = -0.5 * op * G * d_alpha
                        gk[11] += G * d_alpha
                    if is3d:
                        du = 2.0 * u * d_rho + dz * Tw0
                        dv = 2.0 * v * d_rho + dz * Tw1
                        gk[6] += dz * u
                        gk[7] += dz * v
                        gk[8] += dz
                        # (u, v) = (p0, p1) / p2 with p = kx x ky, kx = x Tw - Tu, ky = y Tw - Tv.
                        g0, g1, g2 = du / p2, dv / p2, -(du * u + dv * v) / p2
                        kx0, kx1, kx2 = x * Tw0 - tmat[g, 0], x * Tw1 - tmat[g, 1], x * Tw2 - tmat[g, 2]
                        ky0, ky1, ky2 = y * Tw0 - tmat[g, 3], y * Tw1 - tmat[g, 4], y * Tw2 - tmat[g, 5]
                        dkx0, dkx1, dkx2 = ky1 * g2 - ky2 * g1, ky2 * g0 - ky0 * g2, ky0 * g1 - ky1 * g0
                        dky0, dky1, dky2 = g1 * kx2 - g2 * kx1, g2 * kx0 - g0 * kx2, g0 * kx1 - g1 * kx0
                        gk[0] -= dkx0
                        gk[1] -= dkx1
                        gk[2] -= dkx2
                        gk[3] -= dky0
                        gk[4] -= dky1
                        gk[5] -= dky2
                        gk[6] += x * dkx0 + y * dky0
                        gk[7] += x * dkx1 + y * dky1
                        gk[8] += x * dkx2 + y * dky2
                    else:
                        gk[8] += dz
                        gk[9] += d_rho * 2.0 * FILTER * (center[g, 0] - x)
                        gk[10] += d_rho * 2.0 * FILTER * (center[g, 1] - y)
            for c in range(18):
                grads[k, c] = gk[c]
    return grads


@dataclass
class SurfelRaster:
    """The forward pass's results, and what its backward pass needs."""

    maps: F32
    """``(H, W, CHANNELS)``: colour over the background, normal, depth, m, m^2 (unnormalised sums)."""
    final_t: F32
    median: F32
    """Depth where the transmittance crosses 1/2; 0 where it never does."""
    last: NDArray[np.int64]
    binning: Binning


def bin_rects(rects: NDArray[np.int32], depths: F32, width: int, height: int) -> Binning:
    """Tiles of each surfel's pixel box ``(x0, x1, y0, y1)`` (empty: ``x0 > x1``), by depth."""
    empty = (rects[:, 0] > rects[:, 1]) | (rects[:, 2] > rects[:, 3])
    tiles = np.stack([rects[:, 0] // TILE, rects[:, 1] // TILE + 1, rects[:, 2] // TILE, rects[:, 3] // TILE + 1], 1)
    tiles[empty] = 0
    return bin_tiles(tiles.astype(np.int64), depths, width, height)


def rasterize_surfels_forward(
    tmat: F32,
    center: F32,
    rects: NDArray[np.int32],
    opacities: F32,
    feats: F32,
    depths: F32,
    width: int,
    height: int,
    background: F32,
) -> SurfelRaster:
    binning = bin_rects(rects, depths, width, height)
    maps, final_t, last, median = _forward(
        binning.ids, binning.ranges, binning.tiles_x, width, height, tmat, center, rects, opacities, feats, background
    )
    return SurfelRaster(maps, final_t, median, last, binning)


def rasterize_surfels_backward(
    r: SurfelRaster,
    tmat: F32,
    center: F32,
    rects: NDArray[np.int32],
    opacities: F32,
    feats: F32,
    background: F32,
    grad_maps: F32,
    grad_alpha: F32,
) -> tuple[F32, F32, F32, F32]:
    """Gradients w.r.t. ``tmat`` ``(N, 9)``, ``center`` ``(N, 2)``, opacities ``(N,)``, features ``(N, 6)``."""
    h, w = r.final_t.shape
    b = r.binning
    grads = _backward(
        b.ids,
        b.ranges,
        b.tiles_x,
        w,
        h,
        tmat,
        center,
        rects,
        opacities,
        feats,
        background,
        r.final_t,
        r.last,
        grad_maps,
        grad_alpha,
    )
    total = reduce_entries(b.ids, grads, len(tmat))
    return total[:, 0:9], total[:, 9:11], total[:, 11], total[:, 12:18]
