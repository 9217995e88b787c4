"""What every splat renderer shares: the camera, the render's outputs besides the image, the
quaternion and spherical-harmonics maths, and the constants of the 3DGS rasterization rules.

A leaf: it imports nothing of wildsplat, so that the numba kernels, their PyTorch reference, the
gsplat backend, the surfels and the pointmap aligner import it instead of one another.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

# The real spherical-harmonics basis constants and signs of the 3DGS code.
SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)

NEAR = 0.2
"""Gaussians closer to the camera than this (scene units) are culled, as in 3DGS."""
LOW_PASS = 0.3
"""Pixels^2 added to the 2D covariance's diagonal: no splat is thinner than about a pixel."""

TILE = 16
"""Tiles of 16x16 pixels, as the 3DGS CUDA rasterizer's."""
ALPHA_MIN = 1.0 / 255.0
"""A splat whose alpha at a pixel is below this is skipped there."""
ALPHA_MAX = 0.99
"""Alphas are clamped to this: no splat hides everything behind it."""
T_MIN = 1e-4
"""A pixel stops compositing once its transmittance would drop below this."""
FILTER = 2.0
"""``rho2d = FILTER |pixel - centre|^2``: the screen-space filter, as 2DGS."""


@dataclass
class RenderCamera:
    """A pinhole camera for rendering: world-to-camera ``R``, ``t``; COLMAP pixel convention."""

    R: torch.Tensor
    t: torch.Tensor
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def center(self) -> torch.Tensor:
        return -self.R.T @ self.t


@dataclass
class RenderInfo:
    """What a training step needs besides the image: filled by the forward and backward passes."""

    radii: np.ndarray | None = None
    means2d_grad: np.ndarray | None = None
    means2d: torch.Tensor | None = None
    """gsplat: the screen positions, whose gradient backward leaves in ``.grad``."""

    def screen_grad(self) -> np.ndarray:
        """``(N, 2)`` gradient w.r.t. the projected positions (pixels), after backward."""
        if self.means2d_grad is not None:
            return self.means2d_grad
        if self.means2d is None or self.means2d.grad is None:
            raise RuntimeError("no screen-space gradient: render with an info and call backward first")
        return self.means2d.grad[0].cpu().numpy()


@dataclass
class SurfelRender:
    image: torch.Tensor
    """``(H, W, 3)``."""
    alpha: torch.Tensor
    normal: torch.Tensor
    """``(H, W, 3)`` camera frame, weighted by alpha (not unit length)."""
    depth: torch.Tensor
    """``(H, W)`` expected depth (the weighted mean; 0 where nothing was rendered)."""
    median_depth: torch.Tensor
    distortion: torch.Tensor
    """``(H, W)`` ``sum_ij w_i w_j (m_i - m_j)^2 / 2`` over NDC-mapped depths."""


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def sh_basis(degree: int, dirs: torch.Tensor) -> torch.Tensor:
    """Real spherical-harmonics basis ``(N, (degree + 1)^2)`` at unit ``dirs`` (3DGS's signs)."""
    x, y, z = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [SH_C2[0] * x * y, SH_C2[1] * y * z, SH_C2[2] * (2 * zz - xx - yy), SH_C2[3] * x * z, SH_C2[4] * (xx - yy)]
    if degree >= 3:
        out += [
            SH_C3[0] * y * (3 * xx - yy),
            SH_C3[1] * x * y * z,
            SH_C3[2] * y * (4 * zz - xx - yy),
            SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            SH_C3[4] * x * (4 * zz - xx - yy),
            SH_C3[5] * z * (xx - yy),
            SH_C3[6] * x * (xx - 3 * yy),
        ]
    return torch.stack(out, 1)


def eval_sh(degree: int, sh: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Colour of ``sh`` ``(N, K, 3)`` coefficients along unit ``dirs`` ``(N, 3)``.

    One broadcast product with the basis: slicing ``sh`` per coefficient would make autograd
    build a full-size zero gradient for every slice, and ``bmm`` is slow on tiny matrices."""
    basis = sh_basis(degree, dirs)
    return (basis[:, :, None] * sh[:, : basis.shape[1]]).sum(1)
