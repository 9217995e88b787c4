"""Adam over the splat parameters, whose first dimension (the Gaussians) densification changes:
the moments are selected and extended with the parameters (``strategy.densify``). On the CPU one
numba kernel updates a tensor's moments and values in one pass, where PyTorch's in-place ops take
seven passes and two temporaries: 3.7 ms against 13.3 ms for 61k Gaussians of degree 3 on one
thread (docs/BENCHMARKS.md)."""

from __future__ import annotations

import numba
import numpy as np
import torch


@numba.njit(parallel=True, cache=True)
def _fused_step(p, g, m, v, lr, b1, a1, b2, a2, c1, c2, eps):  # type: ignore[no-untyped-def]
    """One Adam step of the flat float32 arrays ``p``, ``m``, ``v`` in place; the scalars are float32,
    ``a1 = 1 - b1`` and ``a2 = 1 - b2`` rounded from float64 (``1 - b2`` in float32 is 1.3e-5 off)."""
    for i in numba.prange(p.size):
        gi = g[i]
        mi = b1 * m[i] + a1 * gi
        vi = b2 * v[i] + a2 * gi * gi
        m[i], v[i] = mi, vi
        p[i] = p[i] - lr * (mi / c1) / (np.sqrt(vi / c2) + eps)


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
            m, v = self.m[k], self.v[k]
            # CUDA tensors, and strided ones whose flat view would be a copy, take PyTorch's ops.
            if p.is_cuda or not (p.is_contiguous() and m.is_contiguous() and v.is_contiguous()):
                m.mul_(b1).add_(p.grad, alpha=1 - b1)
                v.mul_(b2).addcmul_(p.grad, p.grad, value=1 - b2)
                p.addcdiv_(m / c1, (v / c2).sqrt_().add_(self.eps), value=-lrs[k])
                continue
            flat = [x.detach().numpy().reshape(-1) for x in (p, p.grad.contiguous(), m, v)]
            scalars = (lrs[k], b1, 1 - b1, b2, 1 - b2, c1, c2, self.eps)
            _fused_step(*flat, *(np.float32(x) for x in scalars))  # type: ignore[call-arg]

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
