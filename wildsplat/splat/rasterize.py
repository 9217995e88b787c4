"""CPU rasterizer for 3D Gaussian splats: tile binning, front-to-back compositing, and its
hand-written backward pass, compiled with numba (``parallel=True``, one tile per task).

The rules are those of the 3DGS CUDA rasterizer (Kerbl et al. 2023): 16x16 tiles, Gaussians
sorted by depth per tile, ``alpha = min(0.99, opacity * exp(power))``, splats below 1/255 are
skipped, and a pixel stops once its transmittance would drop below 1e-4. Pixel centres are at
``(x + 0.5, y + 0.5)`` (COLMAP convention), so ``means2d`` are COLMAP pixel coordinates.

Within a tile the loops are splat-major: each splat visits only the pixels of its footprint
(where its alpha can reach 1/255, an exact bound), with per-pixel transmittance kept in arrays;
every pixel still sees its splats in depth order, so the result is the pixel-major one. The
backward pass walks the splats back to front and rebuilds the transmittance by division, as the
CUDA code does. Each (tile, Gaussian) entry owns its own gradient slot, so tiles run in
parallel without atomics; the slots are summed per Gaussian afterwards.

Along a row of a footprint the exponent is a quadratic in x, so its ``exp`` is carried from
pixel to pixel by two products (``_row_start``): three ``exp`` a row instead of one a pixel, which
took a third off both passes (docs/BENCHMARKS.md) and left the step's image and gradients the
same to the last float32 bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from wildsplat.splat.core import ALPHA_MAX, ALPHA_MIN, T_MIN, TILE

F32 = NDArray[np.float32]


@dataclass
class Binning:
    ids: NDArray[np.int32]
    """Gaussian of every (tile, Gaussian) entry, sorted by tile, then depth."""
    ranges: NDArray[np.int64]
    """``(tiles, 2)`` start and end of each tile's entries."""
    tiles_x: int
    tiles_y: int


@numba.njit(cache=True)
def _tile_rects(means2d, radii, tiles_x, tiles_y):  # type: ignore[no-untyped-def]
    """Tiles ``[x0, x1) x [y0, y1)`` of each Gaussian's square of half-side ``radius``; empty when culled."""
    n = means2d.shape[0]
    rect = np.zeros((n, 4), np.int64)
    for g in range(n):
        r = radii[g]
        if r <= 0:
            continue
        rect[g, 0] = max(0, min(tiles_x, int(np.floor((means2d[g, 0] - r) / TILE))))
        rect[g, 1] = max(0, min(tiles_x, int(np.floor((means2d[g, 0] + r) / TILE)) + 1))
        rect[g, 2] = max(0, min(tiles_y, int(np.floor((means2d[g, 1] - r) / TILE))))
        rect[g, 3] = max(0, min(tiles_y, int(np.floor((means2d[g, 1] + r) / TILE)) + 1))
    return rect


@numba.njit(cache=True)
def _bin(rect, order, tiles_x, tiles_y):  # type: ignore[no-untyped-def]
    counts = np.zeros(tiles_x * tiles_y + 1, np.int64)
    for g in range(rect.shape[0]):
        for ty in range(rect[g, 2], rect[g, 3]):
            for tx in range(rect[g, 0], rect[g, 1]):
                counts[ty * tiles_x + tx + 1] += 1
    starts = np.cumsum(counts)
    fill = starts[:-1].copy()
    ids = np.empty(starts[-1], np.int32)
    for k in range(len(order)):  # in depth order, so each tile's list comes out sorted (counting sort)
        g = order[k]
        for ty in range(rect[g, 2], rect[g, 3]):
            for tx in range(rect[g, 0], rect[g, 1]):
                t = ty * tiles_x + tx
                ids[fill[t]] = g
                fill[t] += 1
    ranges = np.empty((tiles_x * tiles_y, 2), np.int64)
    ranges[:, 0] = starts[:-1]
    ranges[:, 1] = starts[1:]
    return ids, ranges


RADIX_BITS = 11
"""Digits of the depth sort: three passes over a float32's 32 bits, 2,048 buckets each."""


@numba.njit(cache=True)
def depth_order(depths, rect):  # type: ignore[no-untyped-def]
    """The Gaussians whose tile rectangle is not empty, by depth: the order of a stable argsort,
    from an LSD radix sort of the depths' bits (flipped so that their unsigned order is the
    floats' order). It sorts only what the tiles will hold: 2 ms at 100k Gaussians, where
    numpy's stable argsort of all the depths took 12 ms."""
    order = np.empty(rect.shape[0], np.int64)
    keys = np.empty(rect.shape[0], np.uint32)
    bits = depths.view(np.uint32)
    n = 0
    for g in range(rect.shape[0]):
        if rect[g, 0] < rect[g, 1] and rect[g, 2] < rect[g, 3]:
            b = bits[g]
            keys[n] = ~b if b >> np.uint32(31) else b | np.uint32(0x80000000)
            order[n] = g
            n += 1
    order, keys = order[:n], keys[:n]
    out, out_keys = np.empty_like(order), np.empty_like(keys)
    mask = np.uint32((1 << RADIX_BITS) - 1)
    for shift in range(0, 32, RADIX_BITS):
        counts = np.zeros((1 << RADIX_BITS) + 1, np.int64)
        for j in range(n):
            counts[((keys[j] >> np.uint32(shift)) & mask) + 1] += 1
        for d in range(1, len(counts)):
            counts[d] += counts[d - 1]
        for j in range(n):
            d = (keys[j] >> np.uint32(shift)) & mask
            out[counts[d]], out_keys[counts[d]] = order[j], keys[j]
            counts[d] += 1
        order, out, keys, out_keys = out, order, out_keys, keys
    return order


def bin_tiles(tile_rects: NDArray[np.int64], depths: F32, width: int, height: int) -> Binning:
    """Entries of each Gaussian in its tiles ``[x0, x1) x [y0, y1)``, sorted by tile, then depth."""
    tiles_x, tiles_y = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    order = depth_order(np.ascontiguousarray(depths, np.float32), tile_rects)
    ids, ranges = _bin(tile_rects, order, tiles_x, tiles_y)
    return Binning(ids, ranges, tiles_x, tiles_y)


def bin_gaussians(means2d: F32, radii: NDArray[np.int32], depths: F32, width: int, height: int) -> Binning:
    tiles_x, tiles_y = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    return bin_tiles(_tile_rects(means2d, radii, tiles_x, tiles_y), depths, width, height)


@numba.njit(cache=True, inline="always")
def tile_box(t, tiles_x, width, height):  # type: ignore[no-untyped-def]
    """Inclusive pixel bounds ``X0, Y0, X1, Y1`` of tile ``t`` (the last row and column of tiles
    may be cut by the image border)."""
    X0, Y0 = (t % tiles_x) * TILE, (t // tiles_x) * TILE
    return X0, Y0, min(X0 + TILE, width) - 1, min(Y0 + TILE, height) - 1


@numba.njit(cache=True, inline="always", fastmath=True)
def _footprint(means2d, conics, opacity, g, x_lo, x_hi, y_lo, y_hi):  # type: ignore[no-untyped-def]
    """Pixel box (inclusive) of the tile where splat ``g`` can reach alpha >= 1/255, empty when
    ``x0 > x1``, and the exponent below which it surely does not. Outside the ellipse
    ``d^T S^-1 d = 2 ln(255 opacity)`` alpha is below 1/255, so visiting only this box changes
    nothing but the work; the box is the ellipse's bounding box, so about a fifth of it lies
    outside, where a pixel whose exponent is under the floor is skipped before its ``exp``. The
    floor's margin of 1e-4 leaves the exact test after the ``exp`` the one that decides at the border."""
    a, b, c = conics[g, 0], conics[g, 1], conics[g, 2]
    det = a * c - b * b
    if opacity * 255.0 <= 1.0 or det <= 0.0:
        return 1, 0, 1, 0, 0.0
    r2 = 2.0 * np.log(opacity * 255.0)
    hx, hy = np.sqrt(r2 * c / det), np.sqrt(r2 * a / det)
    mx, my = means2d[g, 0], means2d[g, 1]
    x0 = max(x_lo, int(np.ceil(mx - hx - 0.5)))
    x1 = min(x_hi, int(np.floor(mx + hx - 0.5)))
    y0 = max(y_lo, int(np.ceil(my - hy - 0.5)))
    y1 = min(y_hi, int(np.floor(my + hy - 0.5)))
    return x0, x1, y0, y1, -0.5 * r2 - 1e-4


@numba.njit(cache=True, inline="always")
def _row_steps(conics, g):  # type: ignore[no-untyped-def]
    """The conic of splat ``g`` in float64, and ``exp(-a)``: along a row of pixels the exponent
    is a quadratic in x whose step changes by ``-a`` a pixel, so ``exp`` of it is a product of
    factors that change by ``exp(-a)`` (``_row_start``)."""
    ca, cb, cc = np.float64(conics[g, 0]), np.float64(conics[g, 1]), np.float64(conics[g, 2])
    return ca, cb, cc, np.exp(-ca)


@numba.njit(cache=True, inline="always")
def _row_start(means2d, ca, cb, cc, g, x0, py):  # type: ignore[no-untyped-def]
    """At pixel ``(x0, py)``: the exponent, its step to the next pixel of the row, its ``exp``
    and the step's ``exp``. Three ``exp`` a row instead of one a pixel; the products drift from
    ``exp`` of the exponent by a few float64 roundings over a tile's 16 pixels. The forward and
    the backward pass take the same steps, so they see the same alpha bit for bit."""
    dx, dy = np.float64(means2d[g, 0]) - (x0 + 0.5), np.float64(means2d[g, 1]) - (py + 0.5)
    power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
    step = ca * dx - 0.5 * ca + cb * dy
    return power, step, np.exp(power), np.exp(step)


@numba.njit(parallel=True, cache=True, fastmath=True)
def _forward(ids, ranges, tiles_x, width, height, means2d, conics, colors, opacities, background):  # type: ignore[no-untyped-def]
    image = np.zeros((height, width, 3), np.float32)
    final_t = np.ones((height, width), np.float32)
    last = np.zeros((height, width), np.int64)
    for t in numba.prange(ranges.shape[0]):
        start, end = ranges[t, 0], ranges[t, 1]
        X0, Y0, X1, Y1 = tile_box(t, tiles_x, width, height)
        npix = (X1 - X0 + 1) * (Y1 - Y0 + 1)
        # Splat-major: each splat visits only its footprint; per-pixel state lives in these.
        T = np.ones(TILE * TILE)
        acc = np.zeros((TILE * TILE, 3))
        stop = np.full(TILE * TILE, start)
        done = np.zeros(TILE * TILE, np.bool_)
        n_done = 0
        for k in range(start, end):
            g = ids[k]
            op = opacities[g]
            x0, x1, y0, y1, floor = _footprint(means2d, conics, op, g, X0, X1, Y0, Y1)
            if x0 > x1 or y0 > y1:
                continue  # its alpha reaches 1/255 nowhere in this tile
            ca, cb, cc, q = _row_steps(conics, g)
            c0, c1, c2 = colors[g, 0], colors[g, 1], colors[g, 2]  # loaded once, not once a pixel
            for py in range(y0, y1 + 1):
                power, step, G, ratio = _row_start(means2d, ca, cb, cc, g, x0, py)
                for px in range(x0, x1 + 1):
                    here, G_here = power, G
                    power, step, G, ratio = power + step, step - ca, G * ratio, ratio * q
                    i = (py - Y0) * TILE + (px - X0)
                    if done[i]:
                        continue
                    if here > 0.0 or here < floor:
                        continue
                    alpha = min(ALPHA_MAX, op * G_here)
                    if alpha < ALPHA_MIN:
                        continue
                    test_t = T[i] * (1.0 - alpha)
                    if test_t < T_MIN:
                        done[i] = True
                        n_done += 1
                        continue
                    w = alpha * T[i]
                    acc[i, 0] += c0 * w
                    acc[i, 1] += c1 * w
                    acc[i, 2] += c2 * w
                    T[i] = test_t
                    stop[i] = k + 1
            if n_done == npix:
                break
        for py in range(Y0, Y1 + 1):
            for px in range(X0, X1 + 1):
                i = (py - Y0) * TILE + (px - X0)
                for ch in range(3):
                    image[py, px, ch] = acc[i, ch] + T[i] * background[ch]
                final_t[py, px] = T[i]
                last[py, px] = stop[i]
    return image, final_t, last


@numba.njit(cache=True, inline="always", fastmath=True)
def backward_tile_state(X0, Y0, X1, Y1, start, final_t, last, grad, background):  # type: ignore[no-untyped-def]
    """A tile's per-pixel state for the backward pass, from the forward's outputs: the
    transmittance (which the pass divides back through the splats) and its final value, the
    list end, the gradient of the ``grad.shape[2]`` output channels and that of the colour
    channels dotted with the background; and the end of the tile's longest list."""
    T = np.ones(TILE * TILE)
    t_final = np.ones(TILE * TILE)
    stop = np.zeros(TILE * TILE, np.int64)
    dpix = np.zeros((TILE * TILE, grad.shape[2]))
    bg_dot = np.zeros(TILE * TILE)
    end = start
    for py in range(Y0, Y1 + 1):
        for px in range(X0, X1 + 1):
            i = (py - Y0) * TILE + (px - X0)
            T[i] = t_final[i] = final_t[py, px]
            stop[i] = last[py, px]
            end = max(end, stop[i])
            for c in range(grad.shape[2]):
                dpix[i, c] = grad[py, px, c]
            bg_dot[i] = background[0] * dpix[i, 0] + background[1] * dpix[i, 1] + background[2] * dpix[i, 2]
    return T, t_final, stop, dpix, bg_dot, end


@numba.njit(parallel=True, cache=True, fastmath=True)
def _backward(ids, ranges, tiles_x, width, height, means2d, conics, colors, opacities, background, final_t, last, grad_image):  # type: ignore[no-untyped-def]
    # Per entry: d mean (2), d conic (3), d colour (3), d opacity (1).
    grads = np.zeros((ids.shape[0], 9), np.float32)
    for t in numba.prange(ranges.shape[0]):
        start = ranges[t, 0]
        X0, Y0, X1, Y1 = tile_box(t, tiles_x, width, height)
        T, t_final, stop, dpix, bg_dot, end = backward_tile_state(X0, Y0, X1, Y1, start, final_t, last, grad_image, background)
        # The colour the splats behind have added, in the pixel's weights: what a splat's alpha
        # covers of it is this over the splat's (1 - alpha), as in gsplat's backward pass.
        behind = np.zeros((TILE * TILE, 3))
        for k in range(end - 1, start - 1, -1):
            g = ids[k]
            op = opacities[g]
            x0, x1, y0, y1, floor = _footprint(means2d, conics, op, g, X0, X1, Y0, Y1)
            if x0 > x1 or y0 > y1:
                continue  # its alpha reaches 1/255 nowhere in this tile
            ca, cb, cc, q = _row_steps(conics, g)
            mx, my = means2d[g, 0], means2d[g, 1]
            col = (colors[g, 0], colors[g, 1], colors[g, 2])
            gm0 = gm1 = gc0 = gc1 = gc2 = gr = gg = gb = go = 0.0
            for py in range(y0, y1 + 1):
                power, step, E, ratio = _row_start(means2d, ca, cb, cc, g, x0, py)
                for px in range(x0, x1 + 1):
                    here, G = power, E
                    power, step, E, ratio = power + step, step - ca, E * ratio, ratio * q
                    i = (py - Y0) * TILE + (px - X0)
                    if k >= stop[i]:
                        continue
                    if here > 0.0 or here < floor:
                        continue
                    dx, dy = mx - (px + 0.5), my - (py + 0.5)
                    raw = op * G
                    alpha = min(ALPHA_MAX, raw)
                    if alpha < ALPHA_MIN:
                        continue
                    keep = 1.0 / (1.0 - alpha)
                    T[i] *= keep
                    w = alpha * T[i]
                    gr += w * dpix[i, 0]
                    gg += w * dpix[i, 1]
                    gb += w * dpix[i, 2]
                    d_alpha = -t_final[i] * keep * bg_dot[i]
                    for ch in range(3):
                        d_alpha += (col[ch] * T[i] - behind[i, ch] * keep) * dpix[i, ch]
                        behind[i, ch] += col[ch] * w
                    if raw >= ALPHA_MAX:
                        continue  # clamped: alpha does not depend on the splat
                    d_power = G * op * d_alpha
                    gm0 += d_power * -(ca * dx + cb * dy)
                    gm1 += d_power * -(cc * dy + cb * dx)
                    gc0 += d_power * (-0.5 * dx * dx)
                    gc1 += d_power * (-dx * dy)
                    gc2 += d_power * (-0.5 * dy * dy)
                    go += G * d_alpha
            grads[k, 0], grads[k, 1], grads[k, 2], grads[k, 3], grads[k, 4] = gm0, gm1, gc0, gc1, gc2
            grads[k, 5], grads[k, 6], grads[k, 7], grads[k, 8] = gr, gg, gb, go
    return grads


@numba.njit(cache=True)
def reduce_entries(ids, grads, n):  # type: ignore[no-untyped-def]
    """Per-Gaussian sums ``(n, C)`` of the per-entry gradient slots ``grads`` ``(entries, C)``."""
    out = np.zeros((n, grads.shape[1]), np.float32)
    for k in range(ids.shape[0]):
        g = ids[k]
        for c in range(grads.shape[1]):
            out[g, c] += grads[k, c]
    return out


def rasterize_forward(
    means2d: F32,
    conics: F32,
    colors: F32,
    opacities: F32,
    depths: F32,
    radii: NDArray[np.int32],
    width: int,
    height: int,
    background: F32,
) -> tuple[F32, F32, NDArray[np.int64], Binning]:
    """Image ``(H, W, 3)``, final transmittance, per-pixel list ends, and the binning (for backward)."""
    binning = bin_gaussians(means2d, radii, depths, width, height)
    image, final_t, last = _forward(
        binning.ids, binning.ranges, binning.tiles_x, width, height, means2d, conics, colors, opacities, background
    )
    return image, final_t, last, binning


def rasterize_backward(
    binning: Binning,
    means2d: F32,
    conics: F32,
    colors: F32,
    opacities: F32,
    background: F32,
    final_t: F32,
    last: NDArray[np.int64],
    grad_image: F32,
) -> tuple[F32, F32, F32, F32]:
    """Gradients w.r.t. means2d ``(N, 2)``, conics ``(N, 3)``, colours ``(N, 3)``, opacities ``(N,)``."""
    h, w = final_t.shape
    grads = _backward(
        binning.ids,
        binning.ranges,
        binning.tiles_x,
        w,
        h,
        means2d,
        conics,
        colors,
        opacities,
        background,
        final_t,
        last,
        grad_image,
    )
    total = reduce_entries(binning.ids, grads, len(means2d))
    return total[:, 0:2], total[:, 2:5], total[:, 5:8], total[:, 8]
