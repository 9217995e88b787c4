"""A pure-PyTorch rasterizer with the same rules as the compiled one, differentiated by autograd.

It is the reference the compiled backward pass is tested against, and the baseline the training
benchmark times: per tile, every pixel against every Gaussian of the tile, with the masks of the
3DGS rules (skip below 1/255, clamp at 0.99, stop below transmittance 1e-4) built without
gradient so both rasterizers differentiate the same function.
"""

from __future__ import annotations

import torch

from wildsplat.splat.core import ALPHA_MAX, ALPHA_MIN, T_MIN, TILE
from wildsplat.splat.rasterize import bin_gaussians
from wildsplat.splat.render import Projected


def rasterize_torch(p: Projected, width: int, height: int, background: torch.Tensor) -> torch.Tensor:
    binning = bin_gaussians(p.means2d.detach().numpy(), p.radii.numpy(), p.depths.numpy(), width, height)
    rows = []
    for ty in range(binning.tiles_y):
        tiles = []
        for tx in range(binning.tiles_x):
            t = ty * binning.tiles_x + tx
            y0, x0 = ty * TILE, tx * TILE
            h, w = min(TILE, height - y0), min(TILE, width - x0)
            ys, xs = torch.meshgrid(
                torch.arange(h, dtype=p.means2d.dtype) + y0 + 0.5,
                torch.arange(w, dtype=p.means2d.dtype) + x0 + 0.5,
                indexing="ij",
            )
            pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1)
            start, end = binning.ranges[t]
            if end == start:
                tiles.append(background.expand(h, w, 3))
                continue
            ids = torch.from_numpy(binning.ids[start:end].astype("int64"))
            d = p.means2d[ids][None] - pix[:, None]
            con = p.conics[ids]
            power = -0.5 * (con[:, 0] * d[..., 0] ** 2 + con[:, 2] * d[..., 1] ** 2) - con[:, 1] * d[..., 0] * d[..., 1]
            alpha = torch.clamp(p.opacities[ids] * torch.exp(power), max=ALPHA_MAX)
            with torch.no_grad():
                valid = (power <= 0) & (alpha >= ALPHA_MIN)
                a = torch.where(valid, alpha, torch.zeros_like(alpha))
                before = torch.cumprod(torch.cat([torch.ones_like(a[:, :1]), 1 - a[:, :-1]], 1), 1)
                stop = valid & (before * (1 - a) < T_MIN)
                stopped = torch.cumsum(stop.to(torch.int32), 1) > 0
                keep = valid & ~stopped
            a = torch.where(keep, alpha, torch.zeros_like(alpha))
            trans = torch.cumprod(torch.cat([torch.ones_like(a[:, :1]), 1 - a], 1), 1)
            weights = a * trans[:, :-1]
            color = weights @ p.colors[ids] + trans[:, -1:] * background
            tiles.append(color.reshape(h, w, 3))
        rows.append(torch.cat(tiles, 1))
    return torch.cat(rows, 0)
