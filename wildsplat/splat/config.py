"""Training settings, apart from the trainer so that the pipeline and the command line read them
without loading PyTorch."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Literal

from wildsplat.errors import WildsplatError, check_range

LAMBDA_NORMAL = 0.05
LAMBDA_DISTORTION = 1000.0
"""The published 2DGS weights for bounded (object) scenes; the normal loss from iteration 7,000
and the distortion loss from 3,000 of 30,000."""


@dataclass(frozen=True)
class TrainConfig:
    model: Literal["3dgs", "2dgs"] = "3dgs"
    """3dgs: Gaussians (Kerbl et al. 2023); 2dgs: surfels (Huang et al. 2024)."""
    iterations: int = 30_000
    resolution: int = 0
    """Long side of the training images in pixels; 0 keeps the run's images."""
    sh_degree: int = 3
    init_gaussians: int = 100_000
    """The initial cloud is voxel-downsampled to about this many points."""
    max_gaussians: int = 1_000_000
    """Densification never grows the model beyond this (memory)."""
    lambda_dssim: float = 0.2
    lambda_normal: float = LAMBDA_NORMAL
    """2DGS normal consistency, from ``normal_from``."""
    lambda_distortion: float = LAMBDA_DISTORTION
    """2DGS depth distortion, from ``distortion_from``."""
    normal_from: int = 7_000
    distortion_from: int = 3_000
    lr_means: float = 1.6e-4
    """Times the scene extent; decays exponentially to ``lr_means_final``."""
    lr_means_final: float = 1.6e-6
    lr_sh_dc: float = 2.5e-3
    lr_sh_rest: float = 2.5e-3 / 20
    lr_opacity: float = 0.05
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    densify_from: int = 500
    densify_until: int = 15_000
    densify_every: int = 100
    """Not scaled: the positional-gradient statistics need this many views to mean anything."""
    opacity_reset_every: int = 3_000
    """0: never reset opacities (short runs: a reset costs more than it can win back)."""
    sh_up_every: int = 1_000
    """Schedule steps for a 30,000-iteration run (all but ``densify_every``; the 2DGS loss starts
    above too); scaled by ``iterations / 30000``, the opacity reset to no less than every 1,000 iterations (the model
    needs that long to recover from one)."""
    densify_grad_threshold: float = 0.0002
    """Mean view-space positional gradient (NDC units, as 3DGS) above which a Gaussian densifies."""
    percent_dense: float = 0.01
    """Clone below, split above this fraction of the scene extent."""
    prune_opacity: float = 0.005
    test_every: int = 8
    """Every n-th image (sorted by name) is held out for evaluation."""
    evaluations: int = 3
    """Held-out evaluations during training, besides the final one."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = 0
    threads: int = -1
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto: CUDA through gsplat when both are there, else the CPU kernels."""
    checkpoint_every_s: float = 300.0
    """Seconds of training between two checkpoints (besides those at the evaluations, at the end
    and on an interruption)."""

    def __post_init__(self) -> None:
        check_range("iterations", self.iterations, 1)
        check_range("resolution", self.resolution, 0)
        check_range("sh_degree", self.sh_degree, 0, 3)
        check_range("init_gaussians", self.init_gaussians, 1)
        check_range("max_gaussians", self.max_gaussians, 1)
        check_range("test_every", self.test_every, 0)
        check_range("checkpoint_every_s", self.checkpoint_every_s, 0, low_open=True)


PRESETS: dict[str, dict[str, Any]] = {
    "quality": {},
    "cpu": {"iterations": 3_000, "resolution": 256, "init_gaussians": 60_000, "max_gaussians": 200_000, "opacity_reset_every": 0},
}
"""``quality``: the papers' 30,000 iterations at the run's resolution. ``cpu``: at most 15 minutes
on one core of the development machine (docs/BENCHMARKS.md). No opacity reset: on the synthetic
scene a reset at iteration 1,000 of 3,000 took the held-out PSNR from 32.6 dB to 19.5 dB, and
2,000 iterations won back only 29.2 dB."""


def resolve_config(cfg: TrainConfig, preset: str | None, **explicit: Any) -> TrainConfig:
    """``cfg`` with a preset's values, then the ``explicit`` ones: a preset sets defaults that
    options given with it override (``--preset cpu --iterations 500`` trains 500 iterations)."""
    if preset is not None and preset not in PRESETS:
        raise WildsplatError(f"unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    return replace(cfg, **{**(PRESETS[preset] if preset else {}), **explicit})
