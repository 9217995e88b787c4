"""Rotations, rigid and similarity transforms.

Conventions (see docs/ARCHITECTURE.md): poses are world-to-camera, ``x_cam = R @ x_world + t``;
quaternions are Hamilton ``(w, x, y, z)`` as COLMAP writes them; the camera centre is
``C = -R.T @ t``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def qvec_to_rotmat(q: Array) -> Array:
    """Rotation matrix of a Hamilton quaternion ``(w, x, y, z)``; the quaternion need not be unit."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_qvec(R: ArrayLike) -> Array:
    """Unit Hamilton quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix.

    Uses the eigenvector of the symmetric 4x4 matrix of Bar-Itzhack, which stays accurate for
    matrices that are only approximately orthonormal.
    """
    R = np.asarray(R, dtype=np.float64)
    Rxx, Ryx, Rzx, Rxy, Ryy, Rzy, Rxz, Ryz, Rzz = R.flat
    K = (
        np.array(
            [
                [Rxx - Ryy - Rzz, 0, 0, 0],
                [Ryx + Rxy, Ryy - Rxx - Rzz, 0, 0],
                [Rzx + Rxz, Rzy + Ryz, Rzz - Rxx - Ryy, 0],
                [Ryz - Rzy, Rzx - Rxz, Rxy - Ryx, Rxx + Ryy + Rzz],
            ]
        )
        / 3.0
    )
    eigvals, eigvecs = np.linalg.eigh(K)
    q = eigvecs[[3, 0, 1, 2], np.argmax(eigvals)]
    if q[0] < 0:
        q = -q
    return q / np.linalg.norm(q)


def rotation_angle_deg(R: Array) -> float:
    """Angle of a rotation matrix in degrees, numerically safe near 0 and 180 degrees."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def rotation_about_axis(axis: Array, angle_rad: float) -> Array:
    """Rodrigues' formula."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * Kx + (1 - np.cos(angle_rad)) * Kx @ Kx


def look_at(center: Array, target: Array, up: Array) -> tuple[Array, Array]:
    """World-to-camera ``(R, t)`` of an OpenCV camera at ``center`` looking at ``target``.

    ``up`` is the world direction that should appear upwards in the image (image y points down).
    """
    center = np.asarray(center, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - center
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


@dataclass(frozen=True)
class Sim3:
    """``x -> scale * R @ x + t``."""

    scale: float
    R: Array
    t: Array

    def apply(self, x: Array) -> Array:
        return self.scale * (np.asarray(x) @ self.R.T) + self.t

    def inverse(self) -> Sim3:
        Rinv = self.R.T
        return Sim3(1.0 / self.scale, Rinv, -(Rinv @ self.t) / self.scale)


def umeyama(src: Array, dst: Array, with_scale: bool = True) -> Sim3:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991) over corresponding rows."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[0] < 3:
        raise ValueError("umeyama needs two (N, 3) arrays with N >= 3")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var_s = (xs**2).sum() / len(src)
    scale = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - scale * R @ mu_s
    return Sim3(scale, R, t)
