"""Rendering of Gaussian splats as PyTorch autograd functions over the compiled CPU kernels.

``render`` (training): projection (``project.py``) and compositing (``rasterize.py``) both in
numba kernels with hand-written backward passes. ``project_torch`` is the same projection in PyTorch
ops, differentiated by autograd; with ``rasterize`` (the compiled rasterizer over its output) or
``torch_raster.rasterize_torch`` it is the reference the kernels are tested against. The split
into a per-Gaussian and a per-pixel stage follows gsplat, which ``render`` calls on CUDA tensors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from wildsplat.splat.core import LOW_PASS, NEAR, RenderCamera, RenderInfo, eval_sh, quat_to_rotmat
from wildsplat.splat.gsplat_backend import render_gsplat
from wildsplat.splat.project import project_backward, project_forward
from wildsplat.splat.rasterize import Binning, rasterize_backward, rasterize_forward


@dataclass
class Projected:
    means2d: torch.Tensor
    conics: torch.Tensor
    colors: torch.Tensor
    opacities: torch.Tensor
    depths: torch.Tensor
    radii: torch.Tensor
    """Integer pixel radius (3 sigma); 0 for culled Gaussians."""


def project_torch(
    cam: RenderCamera,
    means: torch.Tensor,
    log_scales: torch.Tensor,
    quats: torch.Tensor,
    logit_opacities: torch.Tensor,
    sh: torch.Tensor,
    sh_degree: int,
) -> Projected:
    """EWA splatting (Zwicker et al. 2001) of world-space Gaussians into ``cam``."""
    xc = means @ cam.R.T + cam.t
    z = xc[:, 2]
    visible = z > NEAR
    zs = torch.where(visible, z, torch.ones_like(z))
    # Clamp the projected position as 3DGS does, so far off-screen splats keep a sane Jacobian.
    lim_x = 1.3 * 0.5 * cam.width / cam.fx
    lim_y = 1.3 * 0.5 * cam.height / cam.fy
    tx = (
        torch.clamp(
            xc[:, 0] / zs, -lim_x - cam.cx / cam.fx + 0.5 * cam.width / cam.fx, lim_x - cam.cx / cam.fx + 0.5 * cam.width / cam.fx
        )
        * zs
    )
    ty = (
        torch.clamp(
            xc[:, 1] / zs,
            -lim_y - cam.cy / cam.fy + 0.5 * cam.height / cam.fy,
            lim_y - cam.cy / cam.fy + 0.5 * cam.height / cam.fy,
        )
        * zs
    )
    zero = torch.zeros_like(zs)
    J = torch.stack([cam.fx / zs, zero, -cam.fx * tx / (zs * zs), zero, cam.fy / zs, -cam.fy * ty / (zs * zs)], -1).reshape(
        -1, 2, 3
    )
    # cov2d = (J W R S)(J W R S)^T, as broadcast sums: batched matmul is slow on 3x3 blocks.
    M = quat_to_rotmat(quats) * torch.exp(log_scales)[:, None, :]
    T = J @ cam.R
    TM = (T[:, :, :, None] * M[:, None, :, :]).sum(2)
    a = (TM[:, 0] * TM[:, 0]).sum(1) + LOW_PASS
    b = (TM[:, 0] * TM[:, 1]).sum(1)
    c = (TM[:, 1] * TM[:, 1]).sum(1) + LOW_PASS
    det = a * c - b * b
    ok = visible & (det > 0)
    det_s = torch.where(ok, det, torch.ones_like(det))
    conics = torch.stack([c / det_s, -b / det_s, a / det_s], -1)
    mid = 0.5 * (a + c)
    lam = mid + torch.sqrt(torch.clamp(mid * mid - det_s, min=0.1))
    radii = torch.where(ok, torch.ceil(3 * torch.sqrt(lam)), torch.zeros_like(lam)).detach().to(torch.int32)
    means2d = torch.stack([cam.fx * xc[:, 0] / zs + cam.cx, cam.fy * xc[:, 1] / zs + cam.cy], -1)
    dirs = means - cam.center
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    colors = torch.clamp(eval_sh(sh_degree, sh, dirs) + 0.5, min=0.0)
    return Projected(means2d, conics, colors, torch.sigmoid(logit_opacities).reshape(-1), z.detach(), radii)


class _Rasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, depths, radii, width, height, background):  # type: ignore[no-untyped-def, override]
        arrays = [x.detach().contiguous().numpy().astype(np.float32) for x in (means2d, conics, colors, opacities, background)]
        image, final_t, last, binning = rasterize_forward(
            arrays[0],
            arrays[1],
            arrays[2],
            arrays[3],
            depths.detach().numpy().astype(np.float32),
            radii.numpy().astype(np.int32),
            width,
            height,
            arrays[4],
        )
        ctx.saved = (arrays, final_t, last, binning)
        ctx.dtypes = [x.dtype for x in (means2d, conics, colors, opacities)]
        alpha = torch.from_numpy(1.0 - final_t).to(means2d.dtype)
        ctx.mark_non_differentiable(alpha)
        return torch.from_numpy(image).to(means2d.dtype), alpha

    @staticmethod
    def backward(ctx, grad_image, _grad_alpha):  # type: ignore[no-untyped-def, override]
        arrays, final_t, last, binning = ctx.saved
        binning_: Binning = binning
        grad = grad_image.contiguous().numpy().astype(np.float32)
        means2d, conics, colors, opacities, background = arrays
        g_means, g_conics, g_colors, g_opac = rasterize_backward(
            binning_, means2d, conics, colors, opacities, background, final_t, last, grad
        )
        grads = (g_means, g_conics, g_colors, g_opac)
        out = [torch.from_numpy(np.ascontiguousarray(g)).to(d) for g, d in zip(grads, ctx.dtypes, strict=True)]
        return out[0], out[1], out[2], out[3], None, None, None, None, None


def rasterize(p: Projected, width: int, height: int, background: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Image ``(H, W, 3)`` and accumulated opacity ``(H, W)``."""
    image, alpha = _Rasterize.apply(p.means2d, p.conics, p.colors, p.opacities, p.depths, p.radii, width, height, background)
    return image, alpha


class _Render(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, log_scales, quats, logits, sh, cam, degree, background, info):  # type: ignore[no-untyped-def, override]
        arrays = [
            np.ascontiguousarray(x.detach().numpy(), dtype=np.float32) for x in (means, log_scales, quats, logits.reshape(-1), sh)
        ]
        view = (
            cam.R.detach().numpy().astype(np.float64),
            cam.t.detach().numpy().astype(np.float64),
            float(cam.fx),
            float(cam.fy),
            float(cam.cx),
            float(cam.cy),
            cam.width,
            cam.height,
        )
        means2d, conics, colors, opac, depths, radii = project_forward(*arrays, degree, *view)  # type: ignore[call-arg]
        bg = background.detach().numpy().astype(np.float32)
        image, final_t, last, binning = rasterize_forward(means2d, conics, colors, opac, depths, radii, cam.width, cam.height, bg)
        ctx.saved = (arrays, view, degree, means2d, conics, colors, opac, radii, bg, final_t, last, binning, info)
        info.radii = radii
        alpha = torch.from_numpy(1.0 - final_t)
        ctx.mark_non_differentiable(alpha)
        return torch.from_numpy(image), alpha

    @staticmethod
    def backward(ctx, grad_image, _grad_alpha):  # type: ignore[no-untyped-def, override]
        arrays, view, degree, means2d, conics, colors, opac, radii, bg, final_t, last, binning, info = ctx.saved
        g2d, gcon, gcol, gop = rasterize_backward(
            binning, means2d, conics, colors, opac, bg, final_t, last, np.ascontiguousarray(grad_image.numpy(), dtype=np.float32)
        )
        info.means2d_grad = g2d
        d_means, d_scales, d_quats, d_logits, d_sh = project_backward(  # type: ignore[call-arg]
            *arrays, degree, *view, radii, colors, g2d, gcon, gcol, gop
        )
        t = torch.from_numpy
        return t(d_means), t(d_scales), t(d_quats), t(d_logits).reshape(-1, 1), t(d_sh), None, None, None, None


def render(
    cam: RenderCamera,
    means: torch.Tensor,
    log_scales: torch.Tensor,
    quats: torch.Tensor,
    logit_opacities: torch.Tensor,
    sh: torch.Tensor,
    sh_degree: int,
    background: torch.Tensor,
    info: RenderInfo | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Image ``(H, W, 3)`` and alpha of float32 Gaussians, projection and compositing both in the
    compiled kernels (``project.py``, ``rasterize.py``); CUDA tensors go to gsplat."""
    if means.is_cuda:
        return render_gsplat(cam, means, log_scales, quats, logit_opacities, sh, sh_degree, background, info or RenderInfo())
    return _Render.apply(means, log_scales, quats, logit_opacities, sh, cam, sh_degree, background, info or RenderInfo())
