"""Fused CPU projection of 2DGS surfels with its hand-written backward pass, compiled with numba,
one surfel per task: the splat-to-screen matrix, projected centre, pixel box, opacity, SH colour
and camera-facing normal that ``rasterize_surfel.py`` composites.

It computes what ``surfel.project_surfels`` computes with PyTorch ops (its test reference); the
autograd version costs about 0.17 s per step on 100k surfels, this one about 0.07 s (one core).
"""

from __future__ import annotations

import numba
import numpy as np

from wildsplat.splat.core import FILTER, NEAR
from wildsplat.splat.project import CHUNK, quat_rotation, quat_rotation_backward, sh_color, sh_color_backward


@numba.njit(cache=True, inline="always")
def _pixel_box(tm, cx, cy, op, width, height, rect):  # type: ignore[no-untyped-def]
    """``rect`` (x0, x1, y0, y1): where alpha can reach 1/255, the projected ellipse
    ``u^2 + v^2 = c^2`` (``c^2 = 2 ln(255 opacity)``), from its dual conic ``T diag(c^2, c^2, -1) T^T``,
    joined with the screen-space filter's disc; empty (1, 0, 1, 0) when culled."""
    rect[0], rect[1], rect[2], rect[3] = 1, 0, 1, 0
    if op * 255.0 <= 1.0 or tm[8] <= NEAR:
        return
    c2 = 2.0 * np.log(255.0 * op)
    d00 = c2 * (tm[0] * tm[0] + tm[1] * tm[1]) - tm[2] * tm[2]
    d11 = c2 * (tm[3] * tm[3] + tm[4] * tm[4]) - tm[5] * tm[5]
    d02 = c2 * (tm[0] * tm[6] + tm[1] * tm[7]) - tm[2] * tm[8]
    d12 = c2 * (tm[3] * tm[6] + tm[4] * tm[7]) - tm[5] * tm[8]
    d22 = c2 * (tm[6] * tm[6] + tm[7] * tm[7]) - tm[8] * tm[8]
    if d22 >= -1e-12:  # the ellipse reaches behind the camera: no bounded image
        return
    mx, my = d02 / d22, d12 / d22
    hx, hy = np.sqrt(max(mx * mx - d00 / d22, 0.0)), np.sqrt(max(my * my - d11 / d22, 0.0))
    disc = np.sqrt(c2 / FILTER)
    # Pixel p is covered when its centre p + 0.5 is inside [lo, hi].
    x0 = np.ceil(min(mx - hx, cx - disc) - 0.5)
    x1 = np.floor(max(mx + hx, cx + disc) - 0.5)
    y0 = np.ceil(min(my - hy, cy - disc) - 0.5)
    y1 = np.floor(max(my + hy, cy + disc) - 0.5)
    if not (np.isfinite(x0) and np.isfinite(x1) and np.isfinite(y0) and np.isfinite(y1)):
        return
    if x1 < 0 or y1 < 0 or x0 >= width or y0 >= height:
        return
    rect[0], rect[1] = int(max(x0, 0)), int(min(x1, width - 1))
    rect[2], rect[3] = int(max(y0, 0)), int(min(y1, height - 1))


@numba.njit(parallel=True, cache=True)
def pixel_boxes(tmat, center, opacities, width, height):  # type: ignore[no-untyped-def]
    """``_pixel_box`` of every surfel: ``(N, 4)`` int32."""
    rects = np.empty((tmat.shape[0], 4), np.int32)
    for g in numba.prange(tmat.shape[0]):
        _pixel_box(tmat[g].astype(np.float64), center[g, 0], center[g, 1], opacities[g], width, height, rects[g])
    return rects


@numba.njit(parallel=True, cache=True)
def project_surfels_forward(means, log_scales, quats, logits, sh, degree, Rc, tc, fx, fy, cx, cy, width, height):  # type: ignore[no-untyped-def]
    n = means.shape[0]
    tmat = np.zeros((n, 9), np.float32)
    center2d = np.zeros((n, 2), np.float32)
    rects = np.zeros((n, 4), np.int32)
    opacities = np.zeros(n, np.float32)
    feats = np.zeros((n, 6), np.float32)
    depths = np.zeros(n, np.float32)
    colors = np.empty((n, 3))
    cam_center = -(Rc.T @ tc)
    for chunk in numba.prange((n + CHUNK - 1) // CHUNK):
        basis, Rg, tm = np.empty(16), np.empty((3, 3)), np.empty(9)
        for g in range(chunk * CHUNK, min(n, (chunk + 1) * CHUNK)):
            quat_rotation(quats[g], Rg)
            su, sv = np.exp(log_scales[g, 0]), np.exp(log_scales[g, 1])
            for i in range(3):
                xc = Rc[i, 0] * means[g, 0] + Rc[i, 1] * means[g, 1] + Rc[i, 2] * means[g, 2] + tc[i]
                tu = su * (Rc[i, 0] * Rg[0, 0] + Rc[i, 1] * Rg[1, 0] + Rc[i, 2] * Rg[2, 0])
                tv = sv * (Rc[i, 0] * Rg[0, 1] + Rc[i, 1] * Rg[1, 1] + Rc[i, 2] * Rg[2, 1])
                nc = Rc[i, 0] * Rg[0, 2] + Rc[i, 1] * Rg[1, 2] + Rc[i, 2] * Rg[2, 2]
                # Camera frame for now; K is applied below.
                tm[3 * i], tm[3 * i + 1], tm[3 * i + 2] = tu, tv, xc
                feats[g, 3 + i] = nc
            facing = tm[2] * feats[g, 3] + tm[5] * feats[g, 4] + tm[8] * feats[g, 5]
            if facing > 0:
                for i in range(3):
                    feats[g, 3 + i] = -feats[g, 3 + i]
            for j in range(3):  # rows x, y of K [R|t] H: f * row + c * (depth row)
                tm[j] = fx * tm[j] + cx * tm[6 + j]
                tm[3 + j] = fy * tm[3 + j] + cy * tm[6 + j]
            for k in range(9):
                tmat[g, k] = tm[k]
            z = tm[8]
            depths[g] = z
            zs = z if z > NEAR else 1.0
            center2d[g, 0], center2d[g, 1] = tm[2] / zs, tm[5] / zs
            op = 1.0 / (1.0 + np.exp(-logits[g]))
            opacities[g] = op
            sh_color(g, means, sh, cam_center, degree, basis, colors)
            for c in range(3):
                feats[g, c] = colors[g, c]
            _pixel_box(tm, center2d[g, 0], center2d[g, 1], op, width, height, rects[g])
    return tmat, center2d, rects, opacities, feats, depths


@numba.njit(parallel=True, cache=True)
def project_surfels_backward(  # type: ignore[no-untyped-def]
    means,
    log_scales,
    quats,
    logits,
    sh,
    degree,
    Rc,
    tc,
    fx,
    fy,
    cx,
    cy,
    tmat,
    feats,
    g_tmat,
    g_center,
    g_opac,
    g_feats,
):
    n = means.shape[0]
    d_means = np.zeros((n, 3), np.float32)
    d_scales = np.zeros((n, 2), np.float32)
    d_quats = np.zeros((n, 4), np.float32)
    d_logits = np.zeros(n, np.float32)
    d_sh = np.zeros(sh.shape, np.float32)
    colors, g_colors = np.empty((n, 3)), np.empty((n, 3))
    cam_center = -(Rc.T @ tc)
    for chunk in numba.prange((n + CHUNK - 1) // CHUNK):
        basis, gx, gy, gz = np.empty(16), np.empty(16), np.empty(16), np.empty(16)
        Rg, G, dcol = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
        for g in range(chunk * CHUNK, min(n, (chunk + 1) * CHUNK)):
            op = 1.0 / (1.0 + np.exp(-logits[g]))
            d_logits[g] = g_opac[g] * op * (1.0 - op)
            for c in range(3):
                colors[g, c], g_colors[g, c] = feats[g, c], g_feats[g, c]
            sh_color_backward(g, means, sh, cam_center, degree, colors, g_colors, basis, gx, gy, gz, d_sh, d_means)
            qn, w, qx, qy, qz = quat_rotation(quats[g], Rg)
            su, sv = np.exp(log_scales[g, 0]), np.exp(log_scales[g, 1])
            # The matrix's rows x, y are f * (camera row) + c * (depth row); dcol[column, camera axis]
            # collects the gradients of the camera-frame columns tu, tv and the centre xc.
            z = tmat[g, 8]
            for j in range(3):
                gxr, gyr, gzr = g_tmat[g, j], g_tmat[g, 3 + j], g_tmat[g, 6 + j]
                if j == 2 and z > NEAR:  # the projected centre is (x / z, y / z) of this column
                    gxr += g_center[g, 0] / z
                    gyr += g_center[g, 1] / z
                    gzr -= (g_center[g, 0] * tmat[g, 2] + g_center[g, 1] * tmat[g, 5]) / (z * z)
                dcol[j, 0] = fx * gxr
                dcol[j, 1] = fy * gyr
                dcol[j, 2] = cx * gxr + cy * gyr + gzr
            # The normal is turned to face the camera; the sign is piecewise constant.
            facing = 0.0
            for i in range(3):
                xc = Rc[i, 0] * means[g, 0] + Rc[i, 1] * means[g, 1] + Rc[i, 2] * means[g, 2] + tc[i]
                facing += xc * (Rc[i, 0] * Rg[0, 2] + Rc[i, 1] * Rg[1, 2] + Rc[i, 2] * Rg[2, 2])
            sign = -1.0 if facing > 0 else 1.0
            for a in range(3):  # world axis a: Rc^T times the camera-frame gradients
                d_means[g, a] += Rc[0, a] * dcol[2, 0] + Rc[1, a] * dcol[2, 1] + Rc[2, a] * dcol[2, 2]
                du = Rc[0, a] * dcol[0, 0] + Rc[1, a] * dcol[0, 1] + Rc[2, a] * dcol[0, 2]
                dv = Rc[0, a] * dcol[1, 0] + Rc[1, a] * dcol[1, 1] + Rc[2, a] * dcol[1, 2]
                dn = Rc[0, a] * g_feats[g, 3] + Rc[1, a] * g_feats[g, 4] + Rc[2, a] * g_feats[g, 5]
                # tu = su Rc Rg[:, 0], tv = sv Rc Rg[:, 1], normal = sign Rc Rg[:, 2]
                G[a, 0], G[a, 1], G[a, 2] = su * du, sv * dv, sign * dn
            # d log s = s (d s) and d s = d tu . (Rc Rg[:, 0]) = G[:, 0] . Rg[:, 0] / s
            d_scales[g, 0] = G[0, 0] * Rg[0, 0] + G[1, 0] * Rg[1, 0] + G[2, 0] * Rg[2, 0]
            d_scales[g, 1] = G[0, 1] * Rg[0, 1] + G[1, 1] * Rg[1, 1] + G[2, 1] * Rg[2, 1]
            quat_rotation_backward(G, qn, w, qx, qy, qz, d_quats, g)
    return d_means, d_scales, d_quats, d_logits, d_sh
