"""Global alignment on synthetic pairwise pointmaps with known cameras.

    taskset -c 0 .venv/bin/python benchmarks/bench_pointmap.py

10 views of the synthetic scene at 128x96 (focal 105 px), the complete graph (90 ordered pairs),
each pair's pointmaps scaled by a random factor (0.5 to 2) with Gaussian noise of 1% of each
point's distance; 300 iterations, lr 0.01, cosine schedule, one thread.
"""

from __future__ import annotations

import resource
import time

import numpy as np
import torch

from wildsplat.metrics import pose_metrics
from wildsplat.pointmap.align import AlignConfig, global_align
from wildsplat.pointmap.graph import make_pairs
from wildsplat.synthetic import SceneConfig, SyntheticScene, synthetic_pointmaps


def main() -> None:
    torch.set_num_threads(1)
    scene = SyntheticScene(SceneConfig(num_views=10, width=128, height=96, focal=105.0))
    pairs, images = synthetic_pointmaps(scene, make_pairs(10, "complete"), noise=0.01)
    t0 = time.perf_counter()
    result = global_align(pairs, 10, AlignConfig(iterations=300, threads=1), progress=False)
    seconds = time.perf_counter() - t0
    names = [scene.reconstruction.images[i].name for i in sorted(scene.reconstruction.images)]
    m = pose_metrics(result.reconstruction(names, images), scene.reconstruction)
    focal_err = float(np.max(np.abs(result.focals / 105.0 - 1)) * 100)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print("| pairs | ATE (% diam.) | rot. err. (deg) | max focal err. | time (s) | of it, init (s) | peak memory (GiB) |")
    print("|---|---|---|---|---|---|---|")
    print(f"| {len(pairs)} | {m.ate_rmse_pct:.4f}% | {m.rot_error_mean_deg:.4f} | {focal_err:.3f}% | {seconds:.1f} | "
          f"{result.timings['init']:.2f} | {peak:.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
