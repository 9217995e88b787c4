"""Training settings, apart from the trainer so that the pipeline and the command line read them
without loading PyTorch."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from wildsplat.errors import check_range

LAMBDA_NORMAL = 0.05
LAMBDA_DISTORTION = 1000.0
"""The published 2DGS weights for bounded (object) scenes; the normal loss from iteration 7,000
and the distortion loss from 3,000 of 30,000."""


@dataclass(frozen=True)
class TrainConfig:
    """The schedule's steps (``*_from``, ``*_until``, ``*_every``) are those of a 30,000-iteration
    run, scaled by ``iterations / 30000``, all but ``densify_every``; the opacity reset to no less
    than every 1,000 iterations (the model needs that long to recover from one)."""

    model: Literal["3dgs", "2dgs"] = "3dgs"
    """3dgs: Gaussians (Kerbl et al. 2023); 2dgs: surfels (Huang et al. 2024)."""
    iterations: int = 30_000
    """Training steps, one view each; the schedule below is scaled to them."""
    resolution: int = 0
    """Long side of the training images in pixels; 0 keeps the run's images."""
    sh_degree: int = 3
    """Spherical-harmonics degree of the colours (0-3), raised one step every ``sh_up_every``."""
    init_gaussians: int = 100_000
    """The initial cloud is voxel-downsampled to about this many points."""
    max_gaussians: int = 1_000_000
    """Densification never grows the model beyond this (memory)."""
    lambda_dssim: float = 0.2
    """Weight of the D-SSIM term against L1 in the photometric loss (3DGS's 0.2)."""
    lambda_normal: float = LAMBDA_NORMAL
    """Weight of the 2DGS normal-consistency loss, from ``normal_from``."""
    lambda_distortion: float = LAMBDA_DISTORTION
    """Weight of the 2DGS depth-distortion loss, from ``distortion_from``."""
    normal_from: int = 7_000
    """Iteration from which the 2DGS normal loss counts (of 30,000; scaled)."""
    distortion_from: int = 3_000
    """Iteration from which the 2DGS distortion loss counts (of 30,000; scaled)."""
    lr_means: float = 1.6e-4
    """Learning rate of the positions at the start, times the scene extent; decays exponentially to
    ``lr_means_final``."""
    lr_means_final: float = 1.6e-6
    """Learning rate of the positions at the last iteration, times the scene extent."""
    lr_sh_dc: float = 2.5e-3
    """Learning rate of the base colour (3DGS's values for every rate below)."""
    lr_sh_rest: float = 2.5e-3 / 20
    """Learning rate of the higher spherical-harmonics coefficients (1/20 of the base colour's)."""
    lr_opacity: float = 0.05
    """Learning rate of the opacities (as logits)."""
    lr_scales: float = 5e-3
    """Learning rate of the scales (as logarithms)."""
    lr_quats: float = 1e-3
    """Learning rate of the rotations (quaternions)."""
    densify_from: int = 500
    """Iteration at which densification starts (of 30,000; scaled)."""
    densify_until: int = 15_000
    """Iteration at which densification stops (of 30,000; scaled)."""
    densify_every: int = 100
    """Iterations between densification steps; not scaled: the positional-gradient statistics need
    this many views to mean anything."""
    opacity_reset_every: int = 3_000
    """Iterations between opacity resets; 0: never (short runs: a reset costs more than it can win
    back)."""
    sh_up_every: int = 1_000
    """Iterations between two raises of the spherical-harmonics degree."""
    densify_grad_threshold: float = 0.0002
    """Mean view-space positional gradient (NDC units, as 3DGS) above which a Gaussian densifies."""
    percent_dense: float = 0.01
    """Clone below, split above this fraction of the scene extent."""
    prune_opacity: float = 0.005
    """Gaussians below this opacity are removed at every densification step."""
    test_every: int = 8
    """Every n-th image (sorted by name) is held out for evaluation."""
    evaluations: int = 3
    """Held-out evaluations during training, besides the final one."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Colour (RGB, 0-1) behind the splats, and of the masked-out pixels of the training images."""
    seed: int = 0
    """Seed of the view order, the initial cloud's subsampling and PyTorch."""
    threads: int = -1
    """Threads of the rasterizer and PyTorch; -1 uses every core."""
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


PRESETS: dict[str, TrainConfig] = {
    "quality": TrainConfig(),
    "cpu": TrainConfig(iterations=3_000, resolution=256, init_gaussians=60_000, max_gaussians=200_000, opacity_reset_every=0),
}
"""Starting points that options given with them override (``--preset cpu --iterations 500``
trains 500 iterations at the CPU preset's resolution). ``quality``: the papers' 30,000 iterations
at the run's resolution. ``cpu``: at most 15 minutes on one core of the development machine
(docs/BENCHMARKS.md). No opacity reset: on the synthetic scene a reset at iteration 1,000 of
3,000 took the held-out PSNR from 32.6 dB to 19.5 dB, and 2,000 iterations won back only 29.2 dB."""
