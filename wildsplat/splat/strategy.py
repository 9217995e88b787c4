"""Adaptive density control (Kerbl et al. 2023, section 5.2; gsplat's ``DefaultStrategy``): the
schedule, scaled to the run's length, the statistics each step gathers, and the densification that
clones, splits and prunes Gaussians, carrying the optimizer's moments of the survivors.

The 3DGS schedule is for 30,000 iterations: densify every 100 from 500 to 15,000, reset the
opacities every 3,000, one more SH degree every 1,000. ``scaled`` maps its steps to a shorter run,
so that a CPU run of 3,000 iterations keeps the same shape.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from wildsplat.splat.adam import Adam
from wildsplat.splat.config import TrainConfig
from wildsplat.splat.core import quat_to_rotmat
from wildsplat.splat.model import PARAMS

SCREEN_RADIUS_MAX = 20
"""Pixels: when large Gaussians are pruned, those drawn with a larger radius in any view since the
last densification go (3DGS's ``max_screen_size``)."""
WORLD_SCALE_MAX = 0.1
"""Fraction of the scene extent: when large Gaussians are pruned, those with a longer axis go (3DGS)."""
SPLIT_SHRINK = 1.6
"""A split Gaussian becomes two samples of itself, each this many times smaller (3DGS)."""
RESET_OPACITY = 0.01
"""An opacity reset caps every opacity at this (3DGS), so that densification can find the Gaussians
that the views need again."""


def scaled(cfg: TrainConfig, step: int) -> int:
    """A step of the 30,000-iteration schedule, scaled to ``cfg.iterations``."""
    return max(1, round(step * cfg.iterations / 30_000))


def schedule(cfg: TrainConfig, iteration: int) -> tuple[bool, bool, bool]:
    """Whether ``iteration`` densifies, prunes large Gaussians when it does, and resets opacities."""
    if not scaled(cfg, cfg.densify_from) <= iteration <= scaled(cfg, cfg.densify_until):
        return False, False, False
    reset_every = max(scaled(cfg, cfg.opacity_reset_every), 1_000) if cfg.opacity_reset_every else 0
    return iteration % cfg.densify_every == 0, 0 < reset_every < iteration, bool(reset_every) and iteration % reset_every == 0


@dataclass
class DensifyStats:
    """Per Gaussian, since the last densification: the summed norm of its view-space positional
    gradient (NDC units, as 3DGS), the number of views that saw it and its largest screen radius."""

    grad_accum: torch.Tensor
    denom: torch.Tensor
    max_radii: torch.Tensor

    @classmethod
    def zeros(cls, n: int, device: torch.device) -> DensifyStats:
        return cls(torch.zeros(n, device=device), torch.zeros(n, device=device), torch.zeros(n, device=device))

    def restart(self, n: int) -> None:
        """Zeros for ``n`` Gaussians: a densification has changed the rows."""
        self.grad_accum, self.denom, self.max_radii = DensifyStats.zeros(n, self.grad_accum.device).tensors()

    def tensors(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.grad_accum, self.denom, self.max_radii

    @torch.no_grad()
    def add(self, radii: torch.Tensor, screen_grad: torch.Tensor, width: int, height: int) -> None:
        """One view's radii (pixels, 0 where unseen) and gradient w.r.t. the screen positions (pixels)."""
        visible = radii > 0
        ndc = torch.stack([screen_grad[:, 0] * width / 2, screen_grad[:, 1] * height / 2], 1).norm(dim=1)
        # Whole-tensor ops rather than boolean indexing, which gathers and scatters (a third of the time).
        self.grad_accum += torch.where(visible, ndc, 0.0)
        self.denom += visible
        torch.maximum(self.max_radii, radii.float(), out=self.max_radii)  # an unseen one's radius is 0


@torch.no_grad()
def densify(
    params: dict[str, torch.Tensor], adam: Adam, stats: DensifyStats, cfg: TrainConfig, extent: float, prune_big: bool
) -> None:
    """Clone the small Gaussians whose mean gradient reaches ``cfg.densify_grad_threshold`` and split
    the large ones (the hottest first while ``cfg.max_gaussians`` leaves room), then prune the
    transparent and (``prune_big``) the large ones. ``params``, ``adam`` and ``stats`` change in
    place: the survivors keep their moments, new Gaussians start with zero ones, the statistics restart."""
    p = params
    grads = stats.grad_accum / stats.denom.clamp(min=1)
    max_scale = torch.exp(p["log_scales"]).max(dim=1).values
    hot = grads >= cfg.densify_grad_threshold
    room = cfg.max_gaussians - len(grads)
    if room <= 0:
        hot[:] = False
    elif int(hot.sum()) > room // 2:  # a split adds two; keep the hottest that fit
        order = torch.argsort(torch.where(hot, grads, torch.zeros_like(grads)), descending=True)
        hot[:] = False
        hot[order[: room // 2]] = True
    small = max_scale <= cfg.percent_dense * extent
    clone, split = hot & small, hot & ~small
    new: dict[str, torch.Tensor] = {k: v[clone] for k, v in p.items()}
    if split.any():
        # A surfel's samples stay in its plane.
        s = torch.exp(p["log_scales"][split]).repeat(2, 1)
        R = quat_to_rotmat(p["quats"][split]).repeat(2, 1, 1)
        s3 = torch.nn.functional.pad(s, (0, 3 - s.shape[1]))
        offset = (R @ (torch.randn_like(s3) * s3)[:, :, None])[:, :, 0]
        part = {k: v[split].repeat(2, *([1] * (v.dim() - 1))) for k, v in p.items()}
        part["means"] = part["means"] + offset
        part["log_scales"] = torch.log(s / SPLIT_SHRINK)
        new = {k: torch.cat([new[k], part[k]]) for k in p}
    n_old, n_new = len(grads), len(new["means"])
    for k in PARAMS:
        p[k] = torch.cat([p[k].detach(), new[k]]).requires_grad_(True)
    adam.extend(n_new)
    opacity = torch.sigmoid(p["logit_opacities"][:, 0])
    prune = opacity < cfg.prune_opacity
    prune[:n_old] |= split
    if prune_big:
        max_radii = torch.cat([stats.max_radii, stats.max_radii.new_zeros(n_new)])
        longest = torch.exp(p["log_scales"]).max(dim=1).values
        prune |= (max_radii > SCREEN_RADIUS_MAX) | (longest > WORLD_SCALE_MAX * extent)
    keep = ~prune
    for k in PARAMS:
        p[k] = p[k].detach()[keep].requires_grad_(True)
    adam.select(keep)
    stats.restart(len(p["means"]))


@torch.no_grad()
def reset_opacity(params: dict[str, torch.Tensor], adam: Adam) -> None:
    """Cap every opacity at ``RESET_OPACITY`` and forget its moments."""
    cap = math.log(RESET_OPACITY / (1 - RESET_OPACITY))
    params["logit_opacities"] = torch.clamp(params["logit_opacities"].detach(), max=cap).requires_grad_(True)
    adam.reset("logit_opacities")
