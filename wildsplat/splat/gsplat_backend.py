"""gsplat (Ye et al. 2024) behind the renderers' interface, for models on a CUDA device:
``render.render`` and ``surfel.render_surfels`` call it when the means are CUDA tensors.

The rules are passed so that both backends draw the same thing: near plane ``NEAR``, the 0.3 px
low-pass (``eps2d``), SH colours + 0.5 clamped at zero. Two things differ and are gsplat's own:
its 2DGS depth channel is each surfel's centre depth, and its distortion map is the L1 form
(``sum w_i w_j |m_i - m_j|``), not the squared one of the CPU kernels.

gsplat is optional (``pip install gsplat``; its CUDA kernels compile on first use).
"""

from __future__ import annotations

from typing import Any

import torch

from wildsplat.errors import WildsplatError
from wildsplat.splat.core import LOW_PASS, NEAR, RenderCamera, RenderInfo, SurfelRender


def gsplat() -> Any:
    try:
        import gsplat as gs
    except ImportError as exc:
        raise WildsplatError(f"rendering on CUDA uses gsplat: pip install gsplat ({exc})") from None
    return gs


def available() -> bool:
    """Whether CUDA and gsplat are both there (what ``--device auto`` picks CUDA on)."""
    if not torch.cuda.is_available():
        return False
    try:
        gsplat()
    except WildsplatError:
        return False
    return True


def _view(cam: RenderCamera, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    viewmat = torch.eye(4, device=device)
    viewmat[:3, :3], viewmat[:3, 3] = cam.R.to(device), cam.t.to(device)
    K = torch.tensor([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]], device=device)
    return viewmat[None], K[None]


def _track(info: RenderInfo, meta: dict[str, Any], means2d: torch.Tensor) -> None:
    """Radii and the screen-space positions whose gradient densification reads after backward."""
    radii = meta["radii"][0]
    if radii.dim() == 2:  # gsplat >= 1.5 keeps one radius per axis
        radii = radii.max(dim=-1).values
    info.radii = radii.int().cpu().numpy()
    if means2d.requires_grad:
        means2d.retain_grad()
        info.means2d = means2d


def render_gsplat(
    cam: RenderCamera,
    means: torch.Tensor,
    log_scales: torch.Tensor,
    quats: torch.Tensor,
    logit_opacities: torch.Tensor,
    sh: torch.Tensor,
    sh_degree: int,
    background: torch.Tensor,
    info: RenderInfo,
) -> tuple[torch.Tensor, torch.Tensor]:
    viewmats, Ks = _view(cam, means.device)
    colors, alphas, meta = gsplat().rasterization(
        means,
        quats,
        torch.exp(log_scales),
        torch.sigmoid(logit_opacities).reshape(-1),
        sh,
        viewmats,
        Ks,
        cam.width,
        cam.height,
        near_plane=NEAR,
        eps2d=LOW_PASS,
        sh_degree=sh_degree,
        backgrounds=background.to(means.device)[None],
        packed=False,
    )
    _track(info, meta, meta["means2d"])
    return colors[0], alphas[0, ..., 0]


def render_surfels_gsplat(
    cam: RenderCamera,
    means: torch.Tensor,
    log_scales: torch.Tensor,
    quats: torch.Tensor,
    logit_opacities: torch.Tensor,
    sh: torch.Tensor,
    sh_degree: int,
    background: torch.Tensor,
    info: RenderInfo,
) -> SurfelRender:
    device = means.device
    viewmats, Ks = _view(cam, device)
    scales = torch.nn.functional.pad(torch.exp(log_scales), (0, 1))  # gsplat takes three; the third is unused
    colors, alphas, normals, _, distort, median, meta = gsplat().rasterization_2dgs(
        means,
        quats,
        scales,
        torch.sigmoid(logit_opacities).reshape(-1),
        sh,
        viewmats,
        Ks,
        cam.width,
        cam.height,
        near_plane=NEAR,
        eps2d=LOW_PASS,
        sh_degree=sh_degree,
        backgrounds=background.to(device)[None],
        render_mode="RGB+ED",
        distloss=True,
        packed=False,
    )
    # gsplat's 2DGS densification gradient lives in its own tensor (the means2d have none).
    _track(info, meta, meta["gradient_2dgs"])
    # Back to the camera frame, as the CPU kernels render normals.
    normal_cam = normals[0] @ cam.R.to(device).T
    alpha = alphas[0, ..., 0]
    return SurfelRender(colors[0, ..., :3], alpha, normal_cam, colors[0, ..., 3], median[0, ..., 0], distort[0, ..., 0])
