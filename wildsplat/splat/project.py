"""Fused CPU projection of 3D Gaussians (EWA splatting + spherical harmonics) with its
hand-written backward pass, compiled with numba, one Gaussian per task.

It computes exactly what ``render.project_torch`` computes with PyTorch ops (which is its test
reference), without autograd's hundreds of small tensor operations per step: on 100k Gaussians
the PyTorch version costs more than the rasterizer.
"""

from __future__ import annotations

import numba
import numpy as np

from wildsplat.splat.core import LOW_PASS, NEAR, SH_C0, SH_C1, SH_C2, SH_C3

C2_0, C2_1, C2_2, C2_3, C2_4 = SH_C2
C3_0, C3_1, C3_2, C3_3, C3_4, C3_5, C3_6 = SH_C3
CHUNK = 256
"""Gaussians a parallel task projects, with one set of scratch arrays: scratch rows for every
Gaussian (about 110 MB a backward call at 100k) came as fresh pages each call, whose faults cost
more than the arithmetic inside a training step."""


@numba.njit(cache=True, inline="always")
def _basis(x, y, z, degree, out):  # type: ignore[no-untyped-def]
    out[0] = SH_C0
    if degree >= 1:
        out[1], out[2], out[3] = -SH_C1 * y, SH_C1 * z, -SH_C1 * x
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out[4], out[5], out[6] = C2_0 * x * y, C2_1 * y * z, C2_2 * (2 * zz - xx - yy)
        out[7], out[8] = C2_3 * x * z, C2_4 * (xx - yy)
    if degree >= 3:
        xx, yy, zz = x * x, y * y, z * z
        out[9] = C3_0 * y * (3 * xx - yy)
        out[10] = C3_1 * x * y * z
        out[11] = C3_2 * y * (4 * zz - xx - yy)
        out[12] = C3_3 * z * (2 * zz - 3 * xx - 3 * yy)
        out[13] = C3_4 * x * (4 * zz - xx - yy)
        out[14] = C3_5 * z * (xx - yy)
        out[15] = C3_6 * x * (xx - 3 * yy)


@numba.njit(cache=True, inline="always")
def _basis_grad(x, y, z, degree, gx, gy, gz):  # type: ignore[no-untyped-def]
    """d basis_k / d(x, y, z)."""
    for k in range(16):
        gx[k] = gy[k] = gz[k] = 0.0
    if degree >= 1:
        gy[1], gz[2], gx[3] = -SH_C1, SH_C1, -SH_C1
    if degree >= 2:
        gx[4], gy[4] = C2_0 * y, C2_0 * x
        gy[5], gz[5] = C2_1 * z, C2_1 * y
        gx[6], gy[6], gz[6] = -2 * C2_2 * x, -2 * C2_2 * y, 4 * C2_2 * z
        gx[7], gz[7] = C2_3 * z, C2_3 * x
        gx[8], gy[8] = 2 * C2_4 * x, -2 * C2_4 * y
    if degree >= 3:
        xx, yy, zz = x * x, y * y, z * z
        gx[9], gy[9] = C3_0 * 6 * x * y, C3_0 * (3 * xx - 3 * yy)
        gx[10], gy[10], gz[10] = C3_1 * y * z, C3_1 * x * z, C3_1 * x * y
        gx[11], gy[11], gz[11] = C3_2 * -2 * x * y, C3_2 * (4 * zz - xx - 3 * yy), C3_2 * 8 * y * z
        gx[12], gy[12], gz[12] = C3_3 * -6 * x * z, C3_3 * -6 * y * z, C3_3 * (6 * zz - 3 * xx - 3 * yy)
        gx[13], gy[13], gz[13] = C3_4 * (4 * zz - 3 * xx - yy), C3_4 * -2 * x * y, C3_4 * 8 * x * z
        gx[14], gy[14], gz[14] = C3_5 * 2 * x * z, C3_5 * -2 * y * z, C3_5 * (xx - yy)
        gx[15], gy[15] = C3_6 * (3 * xx - 3 * yy), C3_6 * -6 * x * y


@numba.njit(cache=True, inline="always")
def quat_rotation(q, R):  # type: ignore[no-untyped-def]
    """Rotation of the (unnormalised) quaternion ``q`` into ``R``; returns |q| and the unit one."""
    n = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    w, x, y, z = q[0] / n, q[1] / n, q[2] / n, q[3] / n
    R[0, 0], R[0, 1], R[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    R[1, 0], R[1, 1], R[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    R[2, 0], R[2, 1], R[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    return n, w, x, y, z


@numba.njit(cache=True, inline="always")
def quat_rotation_backward(G, qn, w, x, y, z, d_quats, g):  # type: ignore[no-untyped-def]
    """``d_quats[g]`` from ``G = d L / d R`` (3x3) of ``R = quat_rotation(q)`` (unit ``w x y z``, ``|q| = qn``)."""
    dw = 2 * (-z * G[0, 1] + y * G[0, 2] + z * G[1, 0] - x * G[1, 2] - y * G[2, 0] + x * G[2, 1])
    dx = 2 * (
        y * G[0, 1] + z * G[0, 2] + y * G[1, 0] - 2 * x * G[1, 1] - w * G[1, 2] + z * G[2, 0] + w * G[2, 1] - 2 * x * G[2, 2]
    )
    dy = 2 * (
        -2 * y * G[0, 0] + x * G[0, 1] + w * G[0, 2] + x * G[1, 0] + z * G[1, 2] - w * G[2, 0] + z * G[2, 1] - 2 * y * G[2, 2]
    )
    dz = 2 * (
        -2 * z * G[0, 0] - w * G[0, 1] + x * G[0, 2] + w * G[1, 0] - 2 * z * G[1, 1] + y * G[1, 2] + x * G[2, 0] + y * G[2, 1]
    )
    qdot = dw * w + dx * x + dy * y + dz * z
    d_quats[g, 0] = (dw - w * qdot) / qn
    d_quats[g, 1] = (dx - x * qdot) / qn
    d_quats[g, 2] = (dy - y * qdot) / qn
    d_quats[g, 3] = (dz - z * qdot) / qn


@numba.njit(cache=True, inline="always")
def sh_color(g, means, sh, center, degree, basis, colors):  # type: ignore[no-untyped-def]
    """``colors[g]``: the SH colour towards ``means[g]`` from the camera ``center``, + 0.5, clamped at 0."""
    vx, vy, vz = means[g, 0] - center[0], means[g, 1] - center[1], means[g, 2] - center[2]
    dn = max(np.sqrt(vx * vx + vy * vy + vz * vz), 1e-12)
    _basis(vx / dn, vy / dn, vz / dn, degree, basis)
    K = (degree + 1) ** 2
    for c in range(3):
        v = 0.0
        for k in range(K):
            v += basis[k] * sh[g, k, c]
        colors[g, c] = max(v + 0.5, 0.0)


@numba.njit(cache=True, inline="always")
def sh_color_backward(g, means, sh, center, degree, colors, g_colors, basis, gx, gy, gz, d_sh, d_means):  # type: ignore[no-untyped-def]
    """``d_sh[g]`` and the view direction's part of ``d_means[g]``; clamped channels pass nothing."""
    vx, vy, vz = means[g, 0] - center[0], means[g, 1] - center[1], means[g, 2] - center[2]
    dn = max(np.sqrt(vx * vx + vy * vy + vz * vz), 1e-12)
    ex, ey, ez = vx / dn, vy / dn, vz / dn
    _basis(ex, ey, ez, degree, basis)
    _basis_grad(ex, ey, ez, degree, gx, gy, gz)
    K = (degree + 1) ** 2
    ddx = ddy = ddz = 0.0
    for c in range(3):
        if colors[g, c] <= 0.0:
            continue
        gc = g_colors[g, c]
        for k in range(K):
            d_sh[g, k, c] = basis[k] * gc
            s = sh[g, k, c] * gc
            ddx += gx[k] * s
            ddy += gy[k] * s
            ddz += gz[k] * s
    dot = ddx * ex + ddy * ey + ddz * ez
    d_means[g, 0] += (ddx - ex * dot) / dn
    d_means[g, 1] += (ddy - ey * dot) / dn
    d_means[g, 2] += (ddz - ez * dot) / dn


@numba.njit(cache=True, inline="always")
def _clamp_limits(fx, fy, cx, cy, width, height):  # type: ignore[no-untyped-def]
    mid_x, mid_y = (0.5 * width - cx) / fx, (0.5 * height - cy) / fy
    lim_x, lim_y = 1.3 * 0.5 * width / fx, 1.3 * 0.5 * height / fy
    return mid_x - lim_x, mid_x + lim_x, mid_y - lim_y, mid_y + lim_y


@numba.njit(cache=True, inline="always")
def _covariance(g, xc, z, ux, uy, fx, fy, Rc, quats, log_scales, Rg, S, M, T, TM):  # type: ignore[no-untyped-def]
    """Fill Rg, S, M = Rg diag(S), T = J Rc and TM = T M of Gaussian ``g`` (its scratch);
    returns the 2D covariance (a, b, c) with the low-pass added, and the quaternion terms."""
    qn, w, qx, qy, qz = quat_rotation(quats[g], Rg)
    for j in range(3):
        S[j] = np.exp(log_scales[g, j])
    for i in range(3):
        for j in range(3):
            M[i, j] = Rg[i, j] * S[j]
    j00, j02, j11, j12 = fx / z, -fx * ux / z, fy / z, -fy * uy / z
    for k in range(3):
        T[0, k] = j00 * Rc[0, k] + j02 * Rc[2, k]
        T[1, k] = j11 * Rc[1, k] + j12 * Rc[2, k]
    for i in range(2):
        for j in range(3):
            TM[i, j] = T[i, 0] * M[0, j] + T[i, 1] * M[1, j] + T[i, 2] * M[2, j]
    a = TM[0, 0] ** 2 + TM[0, 1] ** 2 + TM[0, 2] ** 2 + LOW_PASS
    b = TM[0, 0] * TM[1, 0] + TM[0, 1] * TM[1, 1] + TM[0, 2] * TM[1, 2]
    c = TM[1, 0] ** 2 + TM[1, 1] ** 2 + TM[1, 2] ** 2 + LOW_PASS
    return a, b, c, qn, w, qx, qy, qz


@numba.njit(parallel=True, cache=True)
def project_forward(means, log_scales, quats, logits, sh, degree, Rc, tc, fx, fy, cx, cy, width, height):  # type: ignore[no-untyped-def]
    n = means.shape[0]
    means2d = np.zeros((n, 2), np.float32)
    conics = np.zeros((n, 3), np.float32)
    colors = np.zeros((n, 3), np.float32)
    opacities = np.zeros(n, np.float32)
    depths = np.zeros(n, np.float32)
    radii = np.zeros(n, np.int32)
    center = -(Rc.T @ tc)
    lo_x, hi_x, lo_y, hi_y = _clamp_limits(fx, fy, cx, cy, width, height)
    for chunk in numba.prange((n + CHUNK - 1) // CHUNK):
        basis, Rg, M, S, T, TM = np.empty(16), np.empty((3, 3)), np.empty((3, 3)), np.empty(3), np.empty((2, 3)), np.empty((2, 3))
        for g in range(chunk * CHUNK, min(n, (chunk + 1) * CHUNK)):
            x = Rc[0, 0] * means[g, 0] + Rc[0, 1] * means[g, 1] + Rc[0, 2] * means[g, 2] + tc[0]
            y = Rc[1, 0] * means[g, 0] + Rc[1, 1] * means[g, 1] + Rc[1, 2] * means[g, 2] + tc[1]
            z = Rc[2, 0] * means[g, 0] + Rc[2, 1] * means[g, 1] + Rc[2, 2] * means[g, 2] + tc[2]
            depths[g] = z
            opacities[g] = 1.0 / (1.0 + np.exp(-logits[g]))
            sh_color(g, means, sh, center, degree, basis, colors)
            if z <= NEAR:
                continue
            ux = min(max(x / z, lo_x), hi_x)
            uy = min(max(y / z, lo_y), hi_y)
            a, b, c, _, _, _, _, _ = _covariance(g, (x, y, z), z, ux, uy, fx, fy, Rc, quats, log_scales, Rg, S, M, T, TM)
            det = a * c - b * b
            if det <= 0:
                continue
            conics[g, 0], conics[g, 1], conics[g, 2] = c / det, -b / det, a / det
            mid = 0.5 * (a + c)
            lam = mid + np.sqrt(max(mid * mid - det, 0.1))
            radii[g] = int(np.ceil(3.0 * np.sqrt(lam)))
            means2d[g, 0] = fx * x / z + cx
            means2d[g, 1] = fy * y / z + cy
    return means2d, conics, colors, opacities, depths, radii


@numba.njit(parallel=True, cache=True)
def project_backward(  # type: ignore[no-untyped-def]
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
    width,
    height,
    radii,
    colors,
    g_means2d,
    g_conics,
    g_colors,
    g_opac,
):
    n = means.shape[0]
    d_means = np.zeros((n, 3), np.float32)
    d_scales = np.zeros((n, 3), np.float32)
    d_quats = np.zeros((n, 4), np.float32)
    d_logits = np.zeros(n, np.float32)
    d_sh = np.zeros(sh.shape, np.float32)
    center = -(Rc.T @ tc)
    lo_x, hi_x, lo_y, hi_y = _clamp_limits(fx, fy, cx, cy, width, height)
    for chunk in numba.prange((n + CHUNK - 1) // CHUNK):
        basis, gx, gy, gz = np.empty(16), np.empty(16), np.empty(16), np.empty(16)
        Rg, M, S, T, TM = np.empty((3, 3)), np.empty((3, 3)), np.empty(3), np.empty((2, 3)), np.empty((2, 3))
        dTM, dM, G = np.empty((2, 3)), np.empty((3, 3)), np.empty((3, 3))
        for g in range(chunk * CHUNK, min(n, (chunk + 1) * CHUNK)):
            op = 1.0 / (1.0 + np.exp(-logits[g]))
            d_logits[g] = g_opac[g] * op * (1.0 - op)
            sh_color_backward(g, means, sh, center, degree, colors, g_colors, basis, gx, gy, gz, d_sh, d_means)
            if radii[g] <= 0:
                continue
            x = Rc[0, 0] * means[g, 0] + Rc[0, 1] * means[g, 1] + Rc[0, 2] * means[g, 2] + tc[0]
            y = Rc[1, 0] * means[g, 0] + Rc[1, 1] * means[g, 1] + Rc[1, 2] * means[g, 2] + tc[1]
            z = Rc[2, 0] * means[g, 0] + Rc[2, 1] * means[g, 1] + Rc[2, 2] * means[g, 2] + tc[2]
            # means2d = (fx x / z + cx, fy y / z + cy)
            dxc0 = g_means2d[g, 0] * fx / z
            dxc1 = g_means2d[g, 1] * fy / z
            dxc2 = -(g_means2d[g, 0] * fx * x + g_means2d[g, 1] * fy * y) / (z * z)
            ux_raw, uy_raw = x / z, y / z
            ux, uy = min(max(ux_raw, lo_x), hi_x), min(max(uy_raw, lo_y), hi_y)
            a, b, c, qn, w, qx, qy, qz = _covariance(g, (x, y, z), z, ux, uy, fx, fy, Rc, quats, log_scales, Rg, S, M, T, TM)
            det = a * c - b * b
            # The conic is the inverse of [[a, b], [b, c]]; the rasterizer's B multiplies dx*dy once.
            qa, qb, qc = c / det, -b / det, a / det
            ga, gb, gc2 = g_conics[g, 0], 0.5 * g_conics[g, 1], g_conics[g, 2]
            p00, p01 = qa * ga + qb * gb, qa * gb + qb * gc2
            p10, p11 = qb * ga + qc * gb, qb * gb + qc * gc2
            s00, s01 = -(p00 * qa + p01 * qb), -(p00 * qb + p01 * qc)
            s10, s11 = -(p10 * qa + p11 * qb), -(p10 * qb + p11 * qc)
            for j in range(3):
                dTM[0, j] = 2.0 * (s00 * TM[0, j] + s01 * TM[1, j])
                dTM[1, j] = 2.0 * (s10 * TM[0, j] + s11 * TM[1, j])
            for k in range(3):
                for j in range(3):
                    dM[k, j] = T[0, k] * dTM[0, j] + T[1, k] * dTM[1, j]
            # dJ = dTM M^T Rc^T; only J's four non-zero entries matter.
            dJ00 = dJ02 = dJ11 = dJ12 = 0.0
            for k in range(3):
                dT0k = dTM[0, 0] * M[k, 0] + dTM[0, 1] * M[k, 1] + dTM[0, 2] * M[k, 2]
                dT1k = dTM[1, 0] * M[k, 0] + dTM[1, 1] * M[k, 1] + dTM[1, 2] * M[k, 2]
                dJ00 += dT0k * Rc[0, k]
                dJ02 += dT0k * Rc[2, k]
                dJ11 += dT1k * Rc[1, k]
                dJ12 += dT1k * Rc[2, k]
            for j in range(3):
                d_scales[g, j] = S[j] * (dM[0, j] * Rg[0, j] + dM[1, j] * Rg[1, j] + dM[2, j] * Rg[2, j])
            # d L / d Rg = dM diag(S), then through the quaternion's rotation matrix.
            for i in range(3):
                for j in range(3):
                    G[i, j] = dM[i, j] * S[j]
            quat_rotation_backward(G, qn, w, qx, qy, qz, d_quats, g)
            # J = [[fx/z, 0, -fx u/z], [0, fy/z, -fy v/z]] with u, v the clamped x/z, y/z.
            free_x = 1.0 if lo_x < ux_raw < hi_x else 0.0
            free_y = 1.0 if lo_y < uy_raw < hi_y else 0.0
            z2 = z * z
            dxc2 += -dJ00 * fx / z2 - dJ11 * fy / z2
            dxc2 += dJ02 * (fx * ux / z2 + free_x * fx * x / (z2 * z)) + dJ12 * (fy * uy / z2 + free_y * fy * y / (z2 * z))
            dxc0 -= dJ02 * free_x * fx / z2
            dxc1 -= dJ12 * free_y * fy / z2
            for i in range(3):
                d_means[g, i] += Rc[0, i] * dxc0 + Rc[1, i] * dxc1 + Rc[2, i] * dxc2
    return d_means, d_scales, d_quats, d_logits, d_sh
