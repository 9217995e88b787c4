"""The CPU kernels against gsplat on a CUDA device: the same Gaussians and surfels rendered by
both (image agreement, gradient agreement), the CUDA training step, and the CPU preset's run on
the synthetic scene on CUDA. Needs a CUDA build of PyTorch and gsplat.

    .venv/bin/python benchmarks/bench_gsplat.py
"""

from __future__ import annotations

import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from wildsplat.metrics import psnr
from wildsplat.splat.config import PRESETS
from wildsplat.splat.core import RenderInfo
from wildsplat.splat.render import render
from wildsplat.splat.surfel import render_surfels
from wildsplat.splat.train import Trainer, train
from wildsplat.synthetic import SceneConfig, write_training_run

sys.path.insert(0, str(Path(__file__).parent))
from bench_splat import synthetic_trainer


def agreement(model: str) -> None:
    """One view rendered on both backends; the gradients of the same weighted sum of pixels."""
    trainer = synthetic_trainer(100_000, model)
    cam = trainer.train[0].camera
    weights = torch.randn(cam.height, cam.width, 3, generator=torch.Generator().manual_seed(0))
    images, grads = [], []
    for device in ("cpu", "cuda"):
        p = {k: v.detach().to(device).requires_grad_(True) for k, v in trainer.params.items()}
        sh = torch.cat([p["sh_dc"], p["sh_rest"]], 1)
        args = (
            cam,
            p["means"],
            p["log_scales"],
            p["quats"],
            p["logit_opacities"],
            sh,
            3,
            torch.zeros(3, device=device),
            RenderInfo(),
        )
        image = render_surfels(*args).image if model == "2dgs" else render(*args)[0]
        (image * weights.to(device)).sum().backward()
        images.append(image.detach().cpu().numpy())
        grads.append({k: v.grad.cpu().reshape(-1) for k, v in p.items() if v.grad is not None})
    diff = np.abs(images[0] - images[1])
    cos = {k: float(torch.nn.functional.cosine_similarity(grads[0][k], grads[1][k], dim=0)) for k in grads[0]}
    cells = ", ".join(f"{k} {v:.4f}" for k, v in cos.items())
    print(
        f"| {model} CPU vs gsplat, 512x384, 100k | image PSNR {psnr(images[1], images[0]):.1f} dB, max |diff| "
        f"{diff.max():.4f}, mean {diff.mean():.5f} | gradient cosine: {cells} |",
        flush=True,
    )


def step(model: str) -> None:
    trainer = synthetic_trainer(100_000, model)
    trainer = Trainer(trainer.train + trainer.test, trainer.gaussians(), replace(trainer.cfg, device="cuda"), 5.0)
    trainer.sh_active = 3
    for _ in range(5):
        trainer.step()
    torch.cuda.synchronize()
    times = []
    for _ in range(20):
        t0 = time.perf_counter()
        trainer.step()
        torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    print(
        f"| {model} step on CUDA (gsplat), 512x384, 100k | {1000 * float(np.median(times)):.1f} ms (median of 20) |", flush=True
    )


def preset(model: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "synthetic"
        write_training_run(run, SceneConfig(num_views=24), num_points=200_000)
        t0 = time.perf_counter()
        result = train(run, replace(PRESETS["cpu"], model=model, device="cuda"), progress=False)
        m = result.metrics
        print(
            f"| {model} CPU preset on CUDA, synthetic | test PSNR {m['test']['psnr']:.2f} dB, SSIM {m['test']['ssim']:.4f}, "
            f"{m['gaussians']} Gaussians | {time.perf_counter() - t0:.0f} s |",
            flush=True,
        )


def main() -> None:
    if not torch.cuda.is_available():
        raise SystemExit("bench_gsplat needs a CUDA device")
    print(f"device: {torch.cuda.get_device_name()}, torch {torch.__version__}")
    for model in ("3dgs", "2dgs"):
        agreement(model)
        step(model)
        preset(model)


if __name__ == "__main__":
    main()
