"""Rendering of 2D Gaussian surfels (2DGS) as PyTorch autograd functions over the compiled CPU
kernels, and the maps and losses 2DGS trains with: depth, normals, the normals of the depth map,
depth distortion.

``render_surfels`` (training): projection (``project_surfel.py``) and compositing
(``rasterize_surfel.py``) in numba kernels with hand-written backward passes.
``project_surfels`` is the same projection in PyTorch ops, differentiated by autograd; with
``rasterize_surfels`` or the tests' pure-PyTorch rasterizer it is the reference the kernels are
tested against.

A surfel has a centre, two scales along the first two columns of its rotation (the tangents)
and the third column as its normal (Huang et al. 2024). Normals are rendered in the camera
frame, turned to face the camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from wildsplat.splat.core import ALPHA_MIN, NEAR, RenderCamera, RenderInfo, SurfelRender, eval_sh, quat_to_rotmat
from wildsplat.splat.gsplat_backend import render_surfels_gsplat
from wildsplat.splat.project_surfel import pixel_boxes, project_surfels_backward, project_surfels_forward
from wildsplat.splat.rasterize_surfel import FEATS, rasterize_surfels_backward, rasterize_surfels_forward


@dataclass
class ProjectedSurfels:
    tmat: torch.Tensor
    """``(N, 9)``: rows ``Tu``, ``Tv``, ``Tw`` of the splat-to-screen matrix (``Tw . (u, v, 1)`` is the depth)."""
    center: torch.Tensor
    """``(N, 2)`` projected centre (COLMAP pixels)."""
    rects: np.ndarray
    """``(N, 4)`` int32 pixel box ``x0, x1, y0, y1`` where alpha can reach 1/255; empty when culled."""
    opacities: torch.Tensor
    feats: torch.Tensor
    """``(N, 6)``: colour, camera-space normal."""
    depths: torch.Tensor
    """Centre depths (the compositing order)."""


def project_surfels(
    cam: RenderCamera,
    means: torch.Tensor,
    log_scales: torch.Tensor,
    quats: torch.Tensor,
    logit_opacities: torch.Tensor,
    sh: torch.Tensor,
    sh_degree: int,
) -> ProjectedSurfels:
    """The per-surfel quantities the rasterizer composites, in PyTorch ops (differentiated by
    autograd): the reference of ``project_surfel.py``'s kernels."""
    dt = means.dtype
    K = torch.tensor([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]], dtype=dt)
    R, t = cam.R.to(dt), cam.t.to(dt)
    rot = quat_to_rotmat(quats)
    scales = torch.exp(log_scales)
    KR = K @ R
    tu = (rot[:, :, 0] * scales[:, :1]) @ KR.T
    tv = (rot[:, :, 1] * scales[:, 1:2]) @ KR.T
    xc = means @ R.T + t
    tw = xc @ K.T
    z = tw[:, 2]
    zs = torch.where(z > NEAR, z, torch.ones_like(z))
    center = tw[:, :2] / zs[:, None]
    normal = rot[:, :, 2] @ R.T
    facing = torch.where((normal * xc).sum(1, keepdim=True) > 0, -1.0, 1.0).to(dt)
    opac = torch.sigmoid(logit_opacities).reshape(-1)
    dirs = means - cam.center.to(dt)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    colors = torch.clamp(eval_sh(sh_degree, sh, dirs) + 0.5, min=0.0)
    tmat = torch.stack([tu, tv, tw], -1).reshape(-1, 9)  # rows: the screen x, y, w of (u, v, 1)
    rects = pixel_boxes(*_arrays(tmat, center, opac), cam.width, cam.height)  # type: ignore[call-arg]
    return ProjectedSurfels(tmat, center, rects, opac, torch.cat([colors, normal * facing], 1), z.detach())


def _arrays(*xs: torch.Tensor) -> list[np.ndarray]:
    return [np.ascontiguousarray(x.detach().numpy(), dtype=np.float32) for x in xs]


class _RasterizeSurfels(torch.autograd.Function):
    @staticmethod
    def forward(ctx, tmat, center, opacities, feats, rects, depths, width, height, background):  # type: ignore[no-untyped-def, override]
        arrays = _arrays(tmat, center, opacities, feats, background)
        tm, ce, op, fe, bg = arrays
        r = rasterize_surfels_forward(tm, ce, rects, op, fe, depths.detach().numpy().astype(np.float32), width, height, bg)
        ctx.saved = (arrays, rects, r)
        ctx.dtype = tmat.dtype
        median = torch.from_numpy(r.median).to(tmat.dtype)
        ctx.mark_non_differentiable(median)
        return torch.from_numpy(r.maps).to(tmat.dtype), torch.from_numpy(1.0 - r.final_t).to(tmat.dtype), median

    @staticmethod
    def backward(ctx, grad_maps, grad_alpha, _grad_median):  # type: ignore[no-untyped-def, override]
        (tm, ce, op, fe, bg), rects, r = ctx.saved
        grads = rasterize_surfels_backward(r, tm, ce, rects, op, fe, bg, *_arrays(grad_maps, grad_alpha))
        out = [torch.from_numpy(np.ascontiguousarray(g)).to(ctx.dtype) for g in grads]
        return out[0], out[1], out[2], out[3], None, None, None, None, None


def rasterize_surfels(
    p: ProjectedSurfels, width: int, height: int, background: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Channel maps ``(H, W, 9)`` (see ``rasterize_surfel``), alpha ``(H, W)``, median depth ``(H, W)``
    of surfels projected by PyTorch ops (the reference path of the tests)."""
    maps, alpha, median = _RasterizeSurfels.apply(
        p.tmat, p.center, p.opacities, p.feats, p.rects, p.depths, width, height, background
    )
    return maps, alpha, median


class _RenderSurfels(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, log_scales, quats, logits, sh, cam, degree, background, info):  # type: ignore[no-untyped-def, override]
        arrays = _arrays(means, log_scales, quats, logits.reshape(-1), sh)
        view = (
            cam.R.detach().numpy().astype(np.float64),
            cam.t.detach().numpy().astype(np.float64),
            float(cam.fx),
            float(cam.fy),
            float(cam.cx),
            float(cam.cy),
        )
        tmat, center, rects, opac, feats, depths = project_surfels_forward(*arrays, degree, *view, cam.width, cam.height)  # type: ignore[call-arg]
        bg = _arrays(background)[0]
        r = rasterize_surfels_forward(tmat, center, rects, opac, feats, depths, cam.width, cam.height, bg)
        ctx.saved = (arrays, view, degree, tmat, center, rects, opac, feats, bg, r, info)
        extent = np.maximum(rects[:, 1] - rects[:, 0], rects[:, 3] - rects[:, 2]) + 1
        info.radii = np.where(rects[:, 0] <= rects[:, 1], (extent + 1) // 2, 0).astype(np.int32)
        median = torch.from_numpy(r.median)
        ctx.mark_non_differentiable(median)
        return torch.from_numpy(r.maps), torch.from_numpy(1.0 - r.final_t), median

    @staticmethod
    def backward(ctx, grad_maps, grad_alpha, _grad_median):  # type: ignore[no-untyped-def, override]
        arrays, view, degree, tmat, center, rects, opac, feats, bg, r, info = ctx.saved
        g_t, g_c, g_o, g_f = rasterize_surfels_backward(r, tmat, center, rects, opac, feats, bg, *_arrays(grad_maps, grad_alpha))
        # What densification thresholds: the gradient w.r.t. a screen-space shift (dx, dy) of the
        # surfel, which adds dx Tw to Tu, dy Tw to Tv and moves the centre.
        tw = tmat[:, 6:9]
        info.means2d_grad = np.stack([(g_t[:, 0:3] * tw).sum(1), (g_t[:, 3:6] * tw).sum(1)], 1) + g_c
        grads = project_surfels_backward(*arrays, degree, *view, tmat, feats, g_t, g_c, g_o, g_f)  # type: ignore[call-arg]
        d_means, d_scales, d_quats, d_logits, d_sh = (torch.from_numpy(g) for g in grads)
        return d_means, d_scales, d_quats, d_logits.reshape(-1, 1), d_sh, None, None, None, None


def render_surfels(
    cam: RenderCamera,
    means: torch.Tensor,
    log_scales: torch.Tensor,
    quats: torch.Tensor,
    logit_opacities: torch.Tensor,
    sh: torch.Tensor,
    sh_degree: int,
    background: torch.Tensor,
    info: RenderInfo | None = None,
) -> SurfelRender:
    """The maps of float32 surfels, projection and compositing both in the compiled kernels
    (``project_surfel.py``, ``rasterize_surfel.py``); CUDA tensors go to gsplat."""
    if means.is_cuda:
        return render_surfels_gsplat(
            cam, means, log_scales, quats, logit_opacities, sh, sh_degree, background, info or RenderInfo()
        )
    maps, alpha, median = _RenderSurfels.apply(
        means, log_scales, quats, logit_opacities, sh, cam, sh_degree, background, info or RenderInfo()
    )
    return surfel_maps(maps, alpha, median)


def surfel_maps(maps: torch.Tensor, alpha: torch.Tensor, median: torch.Tensor) -> SurfelRender:
    """The named maps of the rasterizer's channels: depth normalised by alpha, the distortion
    ``A M2 - M1^2``."""
    depth = maps[..., FEATS] / alpha.clamp(min=ALPHA_MIN)
    distortion = alpha * maps[..., FEATS + 2] - maps[..., FEATS + 1] ** 2
    return SurfelRender(maps[..., :3], alpha, maps[..., 3:6], depth, median, distortion)


def depth_to_normal(cam: RenderCamera, depth: torch.Tensor) -> torch.Tensor:
    """Camera-frame unit normals ``(H, W, 3)``, facing the camera, of the surface a depth map
    describes (central differences of the back-projected points, as 2DGS); zero on the border."""
    h, w = depth.shape
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=depth.dtype, device=depth.device) + 0.5,
        torch.arange(w, dtype=depth.dtype, device=depth.device) + 0.5,
        indexing="ij",
    )
    pts = torch.stack([(xs - cam.cx) / cam.fx * depth, (ys - cam.cy) / cam.fy * depth, depth], -1)
    right = pts[1:-1, 2:] - pts[1:-1, :-2]
    down = pts[2:, 1:-1] - pts[:-2, 1:-1]
    n = torch.nn.functional.normalize(torch.cross(down, right, dim=-1), dim=-1)  # towards the camera
    return torch.nn.functional.pad(n.permute(2, 0, 1), (1, 1, 1, 1)).permute(1, 2, 0)


def normal_consistency(cam: RenderCamera, r: SurfelRender) -> torch.Tensor:
    """2DGS's normal loss: ``mean(1 - n . N)`` between the rendered normals and the normals of the
    rendered depth (weighted by the detached alpha, so empty pixels do not count)."""
    surf = depth_to_normal(cam, r.depth) * r.alpha.detach()[..., None]
    return (1 - (r.normal * surf).sum(-1)).mean()
