"""A pure-PyTorch 2DGS rasterizer with the compiled one's rules, differentiated by autograd:
every pixel against every surfel, in depth order, with the masks of the compositing rules (the
pixel box, near plane, 1/255, 0.99, transmittance 1e-4) built without gradient."""

from __future__ import annotations

import torch

from wildsplat.splat.surfel import ProjectedSurfels

# The rules of the 2DGS code, stated here rather than read from the module under test.
NEAR, FAR = 0.2, 100.0
M_SCALE = FAR / (FAR - NEAR)
FILTER = 2.0
ALPHA_MIN, ALPHA_MAX, T_MIN = 1.0 / 255.0, 0.99, 1e-4


def rasterize_surfels_torch(
    p: ProjectedSurfels, width: int, height: int, background: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Channel maps ``(H, W, 9)`` and alpha ``(H, W)``."""
    rects = torch.from_numpy(p.rects.astype("int64"))
    order = torch.argsort(p.depths, stable=True)
    ids = order[(rects[order, 0] <= rects[order, 1]) & (rects[order, 2] <= rects[order, 3])]
    dt = p.tmat.dtype
    ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    px, py = xs.reshape(-1, 1), ys.reshape(-1, 1)
    x, y = px.to(dt) + 0.5, py.to(dt) + 0.5
    tm = p.tmat[ids]
    tu, tv, tw = tm[:, 0:3], tm[:, 3:6], tm[:, 6:9]
    kx = x[..., None] * tw[None] - tu[None]
    ky = y[..., None] * tw[None] - tv[None]
    q = torch.cross(kx, ky, dim=-1)
    u, v = q[..., 0] / q[..., 2], q[..., 1] / q[..., 2]
    rho3 = u * u + v * v
    d = p.center[ids][None] - torch.stack([x, y], -1)
    rho2 = FILTER * (d * d).sum(-1)
    with torch.no_grad():
        use3 = rho3 <= rho2
    rho = torch.where(use3, rho3, rho2)
    z = torch.where(use3, u * tw[:, 0] + v * tw[:, 1] + tw[:, 2], tw[:, 2].expand_as(u))
    alpha = torch.clamp(p.opacities[ids] * torch.exp(-0.5 * rho), max=ALPHA_MAX)
    r = rects[ids]
    with torch.no_grad():
        inside = (px >= r[:, 0]) & (px <= r[:, 1]) & (py >= r[:, 2]) & (py <= r[:, 3])
        valid = inside & (z >= NEAR) & (alpha >= ALPHA_MIN)
        a = torch.where(valid, alpha, torch.zeros_like(alpha))
        before = torch.cumprod(torch.cat([torch.ones_like(a[:, :1]), 1 - a[:, :-1]], 1), 1)
        stop = valid & (before * (1 - a) < T_MIN)
        keep = valid & ~(torch.cumsum(stop.to(torch.int32), 1) > 0)
    a = torch.where(keep, alpha, torch.zeros_like(alpha))
    trans = torch.cumprod(torch.cat([torch.ones_like(a[:, :1]), 1 - a], 1), 1)
    weights = a * trans[:, :-1]
    zs = torch.where(keep, z, torch.ones_like(z))
    m = M_SCALE * (1 - NEAR / zs)
    feats = p.feats[ids][None].expand(len(x), -1, -1)
    f = torch.cat([feats, zs[..., None], m[..., None], (m * m)[..., None]], -1)
    maps = (weights[..., None] * f).sum(1)
    maps = torch.cat([maps[:, :3] + trans[:, -1:] * background, maps[:, 3:]], 1)
    return maps.reshape(height, width, -1), (1 - trans[:, -1]).reshape(height, width)
