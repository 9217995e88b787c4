"""Adam over the splat parameters, whose first dimension (the Gaussians) densification changes:
the moments are selected and extended with the parameters (``strategy.densify``)."""

from __future__ import annotations

import torch


class Adam:
    """Adam (Kingma and Ba 2015) over a dict of tensors, one learning rate per tensor per step."""

    def __init__(self, params: dict[str, torch.Tensor], betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-15) -> None:
        self.m = {k: torch.zeros_like(v) for k, v in params.items()}
        self.v = {k: torch.zeros_like(v) for k, v in params.items()}
        self.step_count = 0
        self.betas, self.eps = betas, eps

    @torch.no_grad()
    def step(self, params: dict[str, torch.Tensor], lrs: dict[str, float]) -> None:
        self.step_count += 1
        b1, b2 = self.betas
        c1, c2 = 1 - b1**self.step_count, 1 - b2**self.step_count
        for k, p in params.items():
            if p.grad is None:
                continue
            self.m[k].mul_(b1).add_(p.grad, alpha=1 - b1)
            self.v[k].mul_(b2).addcmul_(p.grad, p.grad, value=1 - b2)
            p.addcdiv_(self.m[k] / c1, (self.v[k] / c2).sqrt_().add_(self.eps), value=-lrs[k])

    def select(self, keep: torch.Tensor) -> None:
        """Keep the moments of the Gaussians ``keep`` (a boolean mask) selects."""
        for d in (self.m, self.v):
            for k in d:
                d[k] = d[k][keep]

    def extend(self, count: int) -> None:
        """Zero moments for ``count`` Gaussians appended to the parameters."""
        for d in (self.m, self.v):
            for k in d:
                d[k] = torch.cat([d[k], d[k].new_zeros((count, *d[k].shape[1:]))])

    def reset(self, name: str) -> None:
        """Forget the moments of the parameter ``name`` (after its values were reset)."""
        self.m[name].zero_()
        self.v[name].zero_()
