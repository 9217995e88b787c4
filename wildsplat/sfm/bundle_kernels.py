"""The numba kernels of bundle adjustment (``bundle.py``): residuals, Jacobians, the normal
equations with the point blocks eliminated, observation by observation over the free parameters.

Apart from ``bundle.py`` and imported where they run, so that the modules which only read the
adjustment's settings (the command line does, at every start) do not load numba (0.12-0.14 s).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def _rotated(R, points, obs_image, obs_point, o):  # type: ignore[no-untyped-def]
    """``R X`` of observation ``o``'s point in its image, as scalars (no allocation per observation)."""
    Ri, X = R[obs_image[o]], points[obs_point[o]]
    return (
        Ri[0, 0] * X[0] + Ri[0, 1] * X[1] + Ri[0, 2] * X[2],
        Ri[1, 0] * X[0] + Ri[1, 1] * X[1] + Ri[1, 2] * X[2],
        Ri[2, 0] * X[0] + Ri[2, 1] * X[1] + Ri[2, 2] * X[2],
    )


@numba.njit(cache=True)
def reprojection(R, t, camera, intrinsics, points, obs_image, obs_point, obs_xy):  # type: ignore[no-untyped-def]
    res = np.empty((len(obs_image), 2))
    for o in range(len(obs_image)):
        i = obs_image[o]
        x, y, z = _rotated(R, points, obs_image, obs_point, o)
        x, y, z = x + t[i, 0], y + t[i, 1], z + t[i, 2]
        z = z if abs(z) > 1e-12 else 1e-12  # a point in the camera plane: callers test the depth
        u, v = x / z, y / z
        f, cx, cy, k = intrinsics[camera[i]]
        d = 1 + k * (u * u + v * v)
        res[o, 0], res[o, 1] = f * d * u + cx - obs_xy[o, 0], f * d * v + cy - obs_xy[o, 1]
    return res


@numba.njit(cache=True)
def linearize(R, t, camera, intrinsics, points, obs_image, obs_point, obs_xy):  # type: ignore[no-untyped-def]
    n = len(obs_image)
    res, J_pose, J_intr, J_pt = np.empty((n, 2)), np.empty((n, 2, 6)), np.zeros((n, 2, 4)), np.empty((n, 2, 3))
    J_xc = np.empty((2, 3))
    for o in range(n):
        i = obs_image[o]
        Ri = R[i]
        rx, ry, rz = _rotated(R, points, obs_image, obs_point, o)
        z = rz + t[i, 2]
        u, v = (rx + t[i, 0]) / z, (ry + t[i, 1]) / z
        f, cx, cy, k = intrinsics[camera[i]]
        r2 = u * u + v * v
        d = 1 + k * r2
        res[o, 0], res[o, 1] = f * d * u + cx - obs_xy[o, 0], f * d * v + cy - obs_xy[o, 1]
        # d pixel / d camera point: the distortion's 2x2 times the projection's 2x3.
        a00, a01, a11 = f * (d + 2 * k * u * u), f * 2 * k * u * v, f * (d + 2 * k * v * v)
        J_xc[0, 0], J_xc[0, 1], J_xc[0, 2] = a00 / z, a01 / z, -(a00 * u + a01 * v) / z
        J_xc[1, 0], J_xc[1, 1], J_xc[1, 2] = a01 / z, a11 / z, -(a01 * u + a11 * v) / z
        for r in range(2):
            # A left increment dw moves the camera point by dw x RX = -[RX]x dw.
            J_pose[o, r, 0] = J_xc[r, 2] * ry - J_xc[r, 1] * rz
            J_pose[o, r, 1] = J_xc[r, 0] * rz - J_xc[r, 2] * rx
            J_pose[o, r, 2] = J_xc[r, 1] * rx - J_xc[r, 0] * ry
            for c in range(3):
                J_pose[o, r, 3 + c] = J_xc[r, c]
                J_pt[o, r, c] = J_xc[r, 0] * Ri[0, c] + J_xc[r, 1] * Ri[1, c] + J_xc[r, 2] * Ri[2, c]
        J_intr[o, 0, 0], J_intr[o, 1, 0] = d * u, d * v
        J_intr[o, 0, 1] = J_intr[o, 1, 2] = 1.0
        J_intr[o, 0, 3], J_intr[o, 1, 3] = f * u * r2, f * v * r2
    return res, J_pose, J_intr, J_pt


@numba.njit(cache=True)
def normal_equations(Jc, Jp, res, cols, slots, obs_point, n_pts, nc):  # type: ignore[no-untyped-def]
    """The normal equations' blocks from the weighted per-observation Jacobians: ``U`` ``(nc, nc)``
    and ``gc`` ``(nc,)`` over the free camera columns (``cols``, ``slots``: see
    ``_observation_layout``), ``W`` ``(N, 10, 3)`` (one camera-by-point block per observation),
    ``V`` ``(P, 3, 3)`` and ``gp`` ``(P, 3)``."""
    n = Jc.shape[0]
    U, gc = np.zeros((nc, nc)), np.zeros(nc)
    W, V, gp = np.empty((n, 10, 3)), np.zeros((n_pts, 3, 3)), np.zeros((n_pts, 3))
    for o in range(n):
        q = obs_point[o]
        for a in range(10):
            for k in range(3):
                W[o, a, k] = Jc[o, 0, a] * Jp[o, 0, k] + Jc[o, 1, a] * Jp[o, 1, k]
            sa = slots[o, a]
            if sa < 0:
                continue
            ca = cols[o, sa]
            gc[ca] += Jc[o, 0, sa] * res[o, 0] + Jc[o, 1, sa] * res[o, 1]
            for b in range(10):
                sb = slots[o, b]
                if sb < 0:
                    break
                U[ca, cols[o, sb]] += Jc[o, 0, sa] * Jc[o, 0, sb] + Jc[o, 1, sa] * Jc[o, 1, sb]
        for k in range(3):
            gp[q, k] += Jp[o, 0, k] * res[o, 0] + Jp[o, 1, k] * res[o, 1]
            for j in range(3):
                V[q, k, j] += Jp[o, 0, k] * Jp[o, 0, j] + Jp[o, 1, k] * Jp[o, 1, j]
    return U, gc, W, V, gp


@numba.njit(cache=True)
def schur_terms(W, Vinv, gp, cols, slots, by_point, starts, nc):  # type: ignore[no-untyped-def]
    """What eliminating the points takes from the camera system: ``sum_p W_p V_p^-1 W_p^T``
    ``(nc, nc)`` and ``sum_p W_p V_p^-1 gp_p`` ``(nc,)``, point by point over its observations
    with free camera parameters (``_observation_layout``). A point's blocks that fall in the same
    column (a shared camera's intrinsics, in every one of its observations) are summed first, so
    the point costs the square of its distinct columns (6 an image and 4 a camera, where it was
    10 an image: a long track of one camera's images costs a third of what it did)."""
    Z, z = np.zeros((nc, nc)), np.zeros(nc)
    longest = 0
    for q in range(len(starts) - 1):
        longest = max(longest, starts[q + 1] - starts[q])
    row_of = np.full(nc, -1, np.int64)
    rows, M, Y = np.empty(10 * longest, np.int64), np.empty((10 * longest, 3)), np.empty((10 * longest, 3))
    for q in range(len(starts) - 1):
        m = 0
        for ia in range(starts[q], starts[q + 1]):
            a = by_point[ia]
            for i in range(10):
                si = slots[a, i]
                if si < 0:
                    break
                c = cols[a, si]
                r = row_of[c]
                if r < 0:
                    r, row_of[c], rows[m] = m, m, c
                    M[m, 0] = M[m, 1] = M[m, 2] = 0.0
                    m += 1
                for k in range(3):
                    M[r, k] += W[a, si, k]
        for r in range(m):
            row_of[rows[r]] = -1
            for k in range(3):
                Y[r, k] = M[r, 0] * Vinv[q, 0, k] + M[r, 1] * Vinv[q, 1, k] + M[r, 2] * Vinv[q, 2, k]
            z[rows[r]] += Y[r, 0] * gp[q, 0] + Y[r, 1] * gp[q, 1] + Y[r, 2] * gp[q, 2]
        # Z is symmetric (so is V_p^-1): each pair of rows once, mirrored.
        for r in range(m):
            cr = rows[r]
            for s in range(r, m):
                v = Y[r, 0] * M[s, 0] + Y[r, 1] * M[s, 1] + Y[r, 2] * M[s, 2]
                Z[cr, rows[s]] += v
                if s != r:
                    Z[rows[s], cr] += v
    return Z, z


@numba.njit(cache=True)
def damped_inverses(V, lam):  # type: ignore[no-untyped-def]
    """``(V_p + diag(lam V_p + 1e-12))^-1`` of every point's 3x3 block, by cofactors."""
    out = np.empty_like(V)
    for q in range(V.shape[0]):
        a, b, c = V[q, 0, 0] * (1 + lam) + 1e-12, V[q, 0, 1], V[q, 0, 2]
        d, e, f = V[q, 1, 0], V[q, 1, 1] * (1 + lam) + 1e-12, V[q, 1, 2]
        g, h, k = V[q, 2, 0], V[q, 2, 1], V[q, 2, 2] * (1 + lam) + 1e-12
        A, B, C = e * k - f * h, f * g - d * k, d * h - e * g
        inv_det = 1.0 / (a * A + b * B + c * C)
        out[q, 0, 0], out[q, 0, 1], out[q, 0, 2] = A * inv_det, (c * h - b * k) * inv_det, (b * f - c * e) * inv_det
        out[q, 1, 0], out[q, 1, 1], out[q, 1, 2] = B * inv_det, (a * k - c * g) * inv_det, (c * d - a * f) * inv_det
        out[q, 2, 0], out[q, 2, 1], out[q, 2, 2] = C * inv_det, (b * g - a * h) * inv_det, (a * e - b * d) * inv_det
    return out


@numba.njit(cache=True)
def point_steps(W, Vinv, gp, cols, slots, obs_point, dc):  # type: ignore[no-untyped-def]
    """The points' steps ``V_p^-1 (-gp_p - W_p^T dc)`` ``(P, 3)`` given the cameras' ``dc``."""
    rhs = -gp.copy()
    for o in range(W.shape[0]):
        q = obs_point[o]
        for i in range(10):
            si = slots[o, i]
            if si < 0:
                break
            d = dc[cols[o, si]]
            for k in range(3):
                rhs[q, k] -= W[o, si, k] * d
    out = np.empty_like(rhs)
    for q in range(rhs.shape[0]):
        for k in range(3):
            out[q, k] = Vinv[q, k, 0] * rhs[q, 0] + Vinv[q, k, 1] * rhs[q, 1] + Vinv[q, k, 2] * rhs[q, 2]
    return out
