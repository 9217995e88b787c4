"""The Gaussians being trained: parameters (before activation, as 3DGS stores them), their
initialisation from a point cloud, and the 3DGS PLY layout that SuperSplat and nerfstudio read
(2DGS surfels: the same with two scales).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from wildsplat.errors import WildsplatError
from wildsplat.io.ply import read_vertices, write_vertices
from wildsplat.splat.core import SH_C0

PARAMS = ("means", "log_scales", "quats", "logit_opacities", "sh_dc", "sh_rest")


def num_sh(degree: int) -> int:
    return (degree + 1) ** 2


@dataclass
class Gaussians:
    means: torch.Tensor
    log_scales: torch.Tensor
    quats: torch.Tensor
    """Unnormalised ``w x y z``."""
    logit_opacities: torch.Tensor
    """``(N, 1)``."""
    sh_dc: torch.Tensor
    """``(N, 1, 3)``."""
    sh_rest: torch.Tensor
    """``(N, (degree + 1)^2 - 1, 3)``."""

    def __len__(self) -> int:
        return len(self.means)

    @property
    def sh(self) -> torch.Tensor:
        return torch.cat([self.sh_dc, self.sh_rest], 1)

    @property
    def degree(self) -> int:
        return round(float(np.sqrt(self.sh_rest.shape[1] + 1))) - 1

    def tensors(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in PARAMS}

    @classmethod
    def from_tensors(cls, t: dict[str, torch.Tensor]) -> Gaussians:
        return cls(**{k: t[k] for k in PARAMS})

    @classmethod
    def from_points(
        cls,
        xyz: NDArray[np.floating],
        rgb: NDArray[np.uint8],
        degree: int = 3,
        opacity: float = 0.1,
        surfels: bool = False,
        seed: int = 0,
    ) -> Gaussians:
        """One Gaussian per point: colour from the point, isotropic scale from the mean distance to
        the three nearest neighbours (3DGS's rule), opacity ``opacity``. ``surfels`` (2DGS): two
        scales and uniformly random orientations, so the normals start unbiased."""
        if len(xyz) < 4:
            raise WildsplatError(f"{len(xyz)} points are too few to initialise Gaussians")
        xyz = np.asarray(xyz, np.float64)
        d, _ = cKDTree(xyz).query(xyz, k=4)
        dist2 = np.maximum(np.mean(d[:, 1:] ** 2, axis=1), 1e-10)
        n = len(xyz)
        if surfels:
            quats = np.random.default_rng(seed).normal(size=(n, 4))
            quats /= np.linalg.norm(quats, axis=1, keepdims=True)
        else:
            quats = np.zeros((n, 4))
            quats[:, 0] = 1
        f32 = torch.float32
        return cls(
            torch.tensor(xyz, dtype=f32),
            torch.tensor(np.repeat(np.log(np.sqrt(dist2))[:, None], 2 if surfels else 3, 1), dtype=f32),
            torch.tensor(quats, dtype=f32),
            torch.full((n, 1), float(np.log(opacity / (1 - opacity))), dtype=f32),
            torch.tensor((rgb.astype(np.float64) / 255.0 - 0.5) / SH_C0, dtype=f32)[:, None, :],
            torch.zeros((n, num_sh(degree) - 1, 3), dtype=f32),
        )

    @property
    def surfels(self) -> bool:
        """2DGS surfels (two scales) rather than 3DGS Gaussians."""
        return self.log_scales.shape[1] == 2

    def write_ply(self, path: str | Path) -> None:
        """The 3DGS layout: values before activation, ``f_rest`` channel-major; surfels have
        ``scale_0..1`` only (the 2DGS layout)."""
        n = len(self)
        cols: dict[str, NDArray[np.generic]] = {}
        means = self.means.detach().numpy().astype(np.float32)
        for k, axis in enumerate("xyz"):
            cols[axis] = means[:, k]
        for axis in ("nx", "ny", "nz"):
            cols[axis] = np.zeros(n, np.float32)
        dc = self.sh_dc.detach().numpy().reshape(n, 3).astype(np.float32)
        rest = self.sh_rest.detach().numpy().transpose(0, 2, 1).reshape(n, -1).astype(np.float32)
        for k in range(3):
            cols[f"f_dc_{k}"] = dc[:, k]
        for k in range(rest.shape[1]):
            cols[f"f_rest_{k}"] = rest[:, k]
        cols["opacity"] = self.logit_opacities.detach().numpy().reshape(n).astype(np.float32)
        scales = self.log_scales.detach().numpy().astype(np.float32)
        for k in range(scales.shape[1]):
            cols[f"scale_{k}"] = scales[:, k]
        quats = self.quats.detach().numpy().astype(np.float32)
        for k in range(4):
            cols[f"rot_{k}"] = quats[:, k]
        write_vertices(path, cols)

    @classmethod
    def read_ply(cls, path: str | Path) -> Gaussians:
        v = read_vertices(path)
        if "f_dc_0" not in v or "scale_0" not in v:
            raise WildsplatError(f"{path} is not a Gaussian splat PLY (no f_dc_0 / scale_0 properties)")
        n = len(v["x"])
        rest_names = sorted((k for k in v if k.startswith("f_rest_")), key=lambda k: int(k.split("_")[-1]))
        scale_names = sorted(k for k in v if k.startswith("scale_"))

        def stack(names: list[str]) -> torch.Tensor:
            return torch.tensor(
                np.stack([np.asarray(v[k], np.float32) for k in names], 1) if names else np.zeros((n, 0), np.float32)
            )

        rest = stack(rest_names).reshape(n, 3, -1).transpose(1, 2).contiguous()
        return cls(
            stack(["x", "y", "z"]),
            stack(scale_names),
            stack([f"rot_{k}" for k in range(4)]),
            stack(["opacity"]),
            stack([f"f_dc_{k}" for k in range(3)]).reshape(n, 1, 3),
            rest,
        )
