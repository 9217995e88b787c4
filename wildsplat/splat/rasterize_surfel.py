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

A surfel's matrix is read into float64 locals once per tile rather than once a pixel, a row's
share of the intersection (``_row``) once a row, and a pixel whose ``rho`` is surely past the
1/255 cut skips its ``exp``: a fifth off the forward pass and the backward one
(docs/BENCHMARKS.md), the maps the same to the float32 bit.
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


@numba.njit(cache=True)
def _surfel(tmat, center, opacities, g):  # type: ignore[no-untyped-def]
    """Surfel ``g``'s rows ``Tu``, ``Tv``, ``Tw`` and centre in float64, loaded once a surfel
    rather than once a pixel, and the ``rho`` beyond which its alpha is surely below 1/255
    (``2 ln(255 opacity)``, plus a margin of 1e-4 so the exact test after the ``exp`` decides
    at the border)."""
    tu = (np.float64(tmat[g, 0]), np.float64(tmat[g, 1]), np.float64(tmat[g, 2]))
    tv = (np.float64(tmat[g, 3]), np.float64(tmat[g, 4]), np.float64(tmat[g, 5]))
    tw = (np.float64(tmat[g, 6]), np.float64(tmat[g, 7]), np.float64(tmat[g, 8]))
    cut = 2.0 * np.log(255.0 * max(opacities[g], 1e-30)) + 1e-4
    return tu, tv, tw, np.float64(center[g, 0]), np.float64(center[g, 1]), cut


@numba.njit(cache=True)
def _row(tu, tv, tw, cy, y):  # type: ignore[no-untyped-def]
    """What a row ``y`` of pixels shares: ``ky = y Tw - Tv``, and ``Tw x ky``, ``Tu x ky``, with
    which ``p = kx x ky`` is ``x (Tw x ky) - Tu x ky`` (``kx = x Tw - Tu``): three products a
    pixel instead of two vectors and a cross product; and the row's part of the filter's ``rho``."""
    ky = (y * tw[0] - tv[0], y * tw[1] - tv[1], y * tw[2] - tv[2])
    a = (tw[1] * ky[2] - tw[2] * ky[1], tw[2] * ky[0] - tw[0] * ky[2], tw[0] * ky[1] - tw[1] * ky[0])
    b = (tu[1] * ky[2] - tu[2] * ky[1], tu[2] * ky[0] - tu[0] * ky[2], tu[0] * ky[1] - tu[1] * ky[0])
    return ky, a, b, FILTER * (cy - y) * (cy - y)


@numba.njit(cache=True, fastmath=True)
def _intersect(a, b, tw, cx, rho_row, x):  # type: ignore[no-untyped-def]
    """``rho``, depth, whether the 3D term won, ``u``, ``v``, and ``p2`` (the homogeneous scale of
    the intersection, which the backward pass divides by) at ``x`` on a row set up by ``_row``.
    The forward and the backward pass call it alike, so they see the same alpha bit for bit."""
    p0, p1, p2 = x * a[0] - b[0], x * a[1] - b[1], x * a[2] - b[2]
    rho2 = FILTER * (cx - x) * (cx - x) + rho_row
    if p2 == 0.0:
        return rho2, tw[2], False, 0.0, 0.0, p2
    u, v = p0 / p2, p1 / p2
    rho3 = u * u + v * v
    if rho3 <= rho2:
        return rho3, u * tw[0] + v * tw[1] + tw[2], True, u, v, p2
    return rho2, tw[2], False, u, v, p2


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
            x0, x1, y0, y1 = max(X0, rects[g, 0]), min(X1, rects[g, 1]), max(Y0, rects[g, 2]), min(Y1, rects[g, 3])
            if x0 > x1 or y0 > y1:
                continue
            tu, tv, tw, cx, cy, cut = _surfel(tmat, center, opacities, g)
            f = (feats[g, 0], feats[g, 1], feats[g, 2], feats[g, 3], feats[g, 4], feats[g, 5])
            for py in range(y0, y1 + 1):
                _, a, b, rho_row = _row(tu, tv, tw, cy, py + 0.5)
                for px in range(x0, x1 + 1):
                    i = (py - Y0) * TILE + (px - X0)
                    if done[i]:
                        continue
                    rho, z, _, _, _, _ = _intersect(a, b, tw, cx, rho_row, px + 0.5)
                    if z < NEAR or rho > cut:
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
                        acc[i, c] += f[c] * w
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
        # What the splats behind have added to each channel, in the pixel's weights: what a
        # splat's alpha covers of them is this over the splat's (1 - alpha).
        behind = np.zeros((TILE * TILE, CHANNELS))
        f = np.zeros(CHANNELS)
        for k in range(end - 1, start - 1, -1):
            g = ids[k]
            op = opacities[g]
            x0, x1, y0, y1 = max(X0, rects[g, 0]), min(X1, rects[g, 1]), max(Y0, rects[g, 2]), min(Y1, rects[g, 3])
            if x0 > x1 or y0 > y1:
                continue
            tu, tv, tw, cx, cy, cut = _surfel(tmat, center, opacities, g)
            for c in range(FEATS):
                f[c] = feats[g, c]
            # The entry's gradient in scalars, which stay in registers: T (9), centre, opacity, features.
            gt0 = gt1 = gt2 = gt3 = gt4 = gt5 = gt6 = gt7 = gt8 = gcx = gcy = gop = 0.0
            gf0 = gf1 = gf2 = gf3 = gf4 = gf5 = 0.0
            for py in range(y0, y1 + 1):
                y = py + 0.5
                ky, a, b, rho_row = _row(tu, tv, tw, cy, y)
                for px in range(x0, x1 + 1):
                    i = (py - Y0) * TILE + (px - X0)
                    if k >= stop[i]:
                        continue
                    x = px + 0.5
                    rho, z, is3d, u, v, p2 = _intersect(a, b, tw, cx, rho_row, x)
                    if z < NEAR or rho > cut:
                        continue
                    G = np.exp(-0.5 * rho)
                    raw = op * G
                    alpha = min(ALPHA_MAX, raw)
                    if alpha < ALPHA_MIN:
                        continue
                    keep = 1.0 / (1.0 - alpha)
                    T[i] *= keep
                    w = alpha * T[i]
                    m = M_SCALE * (1.0 - NEAR / z)
                    gf0 += w * dpix[i, 0]
                    gf1 += w * dpix[i, 1]
                    gf2 += w * dpix[i, 2]
                    gf3 += w * dpix[i, 3]
                    gf4 += w * dpix[i, 4]
                    gf5 += w * dpix[i, 5]
                    f[FEATS], f[FEATS + 1], f[FEATS + 2] = z, m, m * m
                    d_alpha = -t_final[i] * keep * bg_dot[i]
                    for c in range(CHANNELS):
                        d_alpha += (f[c] * T[i] - behind[i, c] * keep) * dpix[i, c]
                        behind[i, c] += f[c] * w
                    dm = M_SCALE * NEAR / (z * z)
                    dz = w * (dpix[i, FEATS] + dm * (dpix[i, FEATS + 1] + 2.0 * m * dpix[i, FEATS + 2]))
                    d_rho = 0.0
                    if raw < ALPHA_MAX:  # clamped: alpha does not depend on the surfel
                        d_rho = -0.5 * op * G * d_alpha
                        gop += G * d_alpha
                    if is3d:
                        du = 2.0 * u * d_rho + dz * tw[0]
                        dv = 2.0 * v * d_rho + dz * tw[1]
                        # (u, v) = (p0, p1) / p2 with p = kx x ky, kx = x Tw - Tu, ky = y Tw - Tv.
                        g0, g1, g2 = du / p2, dv / p2, -(du * u + dv * v) / p2
                        kx0, kx1, kx2 = x * tw[0] - tu[0], x * tw[1] - tu[1], x * tw[2] - tu[2]
                        dkx0, dkx1, dkx2 = ky[1] * g2 - ky[2] * g1, ky[2] * g0 - ky[0] * g2, ky[0] * g1 - ky[1] * g0
                        dky0, dky1, dky2 = g1 * kx2 - g2 * kx1, g2 * kx0 - g0 * kx2, g0 * kx1 - g1 * kx0
                        gt0 -= dkx0
                        gt1 -= dkx1
                        gt2 -= dkx2
                        gt3 -= dky0
                        gt4 -= dky1
                        gt5 -= dky2
                        gt6 += x * dkx0 + y * dky0 + dz * u
                        gt7 += x * dkx1 + y * dky1 + dz * v
                        gt8 += x * dkx2 + y * dky2 + dz
                    else:
                        gt8 += dz
                        gcx += d_rho * 2.0 * FILTER * (cx - x)
                        gcy += d_rho * 2.0 * FILTER * (cy - y)
            grads[k, 0], grads[k, 1], grads[k, 2], grads[k, 3], grads[k, 4] = gt0, gt1, gt2, gt3, gt4
            grads[k, 5], grads[k, 6], grads[k, 7], grads[k, 8], grads[k, 9] = gt5, gt6, gt7, gt8, gcx
            grads[k, 10], grads[k, 11], grads[k, 12], grads[k, 13], grads[k, 14] = gcy, gop, gf0, gf1, gf2
            grads[k, 15], grads[k, 16], grads[k, 17] = gf3, gf4, gf5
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
