"""Cleaning on a synthetic dense cloud with known labels.

    taskset -c 0 .venv/bin/python benchmarks/bench_clean.py      # one core, as the target says

1.5M object-surface points, 750k background points (floor and wall, back-projected from the
true depth maps), 10% uniform floaters around the object, 3 mm noise; masks: the true object
masks, then the 'auto' masks that ``geometric_masks`` draws from the cameras and this cloud.
Prints a Markdown table.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from wildsplat.clean import CleanConfig, clean_cloud, write_masks
from wildsplat.masks import geometric_masks
from wildsplat.metrics import chamfer
from wildsplat.reconstruction import DenseCloud
from wildsplat.synthetic import SceneConfig, SyntheticScene, noisy_dense_cloud, write_scene


def main() -> None:
    scene = SyntheticScene(SceneConfig(num_views=16))
    cloud, labels = noisy_dense_cloud(scene, 1_500_000, 750_000, floater_fraction=0.10)
    cloud = DenseCloud(cloud.xyz, cloud.rgb, np.arange(len(cloud), dtype=np.float32))
    truth = scene.sample_surface(500_000, seed=7)
    true_masks = {iid: scene.render(iid)[2] for iid in scene.reconstruction.images}
    out = Path("/tmp/wildsplat-bench-clean")
    write_scene(out, scene.config, progress=False)
    t0 = time.perf_counter()
    auto = geometric_masks(scene.reconstruction, out / "images", cloud.xyz).masks
    t_auto = time.perf_counter() - t0
    write_masks({scene.reconstruction.images[i].name: m for i, m in auto.items()}, out / "masks_auto")
    iou = np.mean([(auto[i] & true_masks[i]).sum() / (auto[i] | true_masks[i]).sum() for i in true_masks])
    before = chamfer(cloud.xyz, truth)
    print(
        f"raw: {len(cloud)} points ({(labels == 0).sum()} object, {(labels == 1).sum()} background, "
        f"{(labels == 2).sum()} floaters); Chamfer to the true surface {before['chamfer']:.4f}"
    )
    print(f"auto masks (geometric, 16 views): mean IoU with the true masks {iou:.3f}, {t_auto:.1f} s\n")
    print("| masks | SOR | object kept | background removed | floaters removed | Chamfer | points left | time |")
    print("|---|---|---|---|---|---|---|---|")
    for mask_name, masks in (("true", true_masks), ("auto", auto)):
        for cfg in (CleanConfig(), CleanConfig(adaptive=True)):
            t0 = time.perf_counter()
            result = clean_cloud(cloud, scene.reconstruction, masks, cfg)
            dt = time.perf_counter() - t0
            assert result.cloud.confidence is not None
            lab = labels[result.cloud.confidence.astype(np.int64)]

            def frac(k: int, lab: np.ndarray = lab) -> float:
                return float((lab == k).sum() / (labels == k).sum())

            c = chamfer(result.cloud.xyz, truth)["chamfer"]
            sor = "adaptive" if cfg.adaptive else "k=30, std 2.0"
            print(
                f"| {mask_name} | {sor} | {100 * frac(0):.2f}% | {100 * (1 - frac(1)):.2f}% | "
                f"{100 * (1 - frac(2)):.2f}% | {c:.4f} | {len(result.cloud)} | {dt:.1f} s |"
            )


if __name__ == "__main__":
    main()
