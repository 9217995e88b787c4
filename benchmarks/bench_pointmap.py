"""Global alignment on synthetic pairwise pointmaps with known cameras, and the stereo source.

    taskset -c 0 .venv/bin/python benchmarks/bench_pointmap.py [--only align,stereo]

align:

10 views of the synthetic scene at 128x96 (focal 105 px), the complete graph (90 ordered pairs),
each pair's pointmaps scaled by a random factor (0.5 to 2) with Gaussian noise of 1% of each
point's distance; 300 iterations, lr 0.01, cosine schedule, one thread.

stereo: the whole pointmap pipeline (``run_pointmaps``: stereo source, complete graph, alignment
at long side 128, then the pose refinement and a second stereo + alignment pass) on 6 synthetic
views over a 100 degree arc, and on 10 and 5 evenly spaced dtu24 views (ground-truth cameras),
with the true focal length given and without (our SfM's focal search); one thread for PyTorch,
two for matching. The ``refined`` column is the ATE of the bundle-adjusted poses (before the
second pass); ``aligned`` that of the first alignment.
"""

from __future__ import annotations

import argparse
import os
import resource
import time
from pathlib import Path

import numpy as np
import torch

from wildsplat.errors import WildsplatError
from wildsplat.io.reference import read_reference
from wildsplat.metrics import pose_metrics
from wildsplat.pointmap import AlignConfig
from wildsplat.pointmap.align import global_align
from wildsplat.pointmap.graph import make_pairs
from wildsplat.pointmap.pipeline import PointmapConfig, run_pointmaps
from wildsplat.pointmap.stereo import StereoConfig
from wildsplat.reconstruction import Image, Reconstruction
from wildsplat.sfm.features import read_image
from wildsplat.synthetic import SceneConfig, SyntheticScene, synthetic_pointmaps

DATA = Path(os.environ.get("WILDSPLAT_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))


def align() -> None:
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
    print(
        "| pairs | ATE (% diam.) | rot. err. (deg) | max focal err. | time (s) | of it, spanning-tree start (s) "
        "| peak memory (GiB) |"
    )
    print("|---|---|---|---|---|---|---|")
    print(
        f"| {len(pairs)} | {m.ate_rmse_pct:.4f}% | {m.rot_error_mean_deg:.4f} | {focal_err:.3f}% | {seconds:.1f} | "
        f"{result.timings['init']:.2f} | {peak:.2f} |"
    )


def _ate(poses: dict[str, tuple[np.ndarray, np.ndarray]], ref: Reconstruction) -> str:
    rec = Reconstruction()
    for k, (name, (R, t)) in enumerate(poses.items()):
        rec.images[k + 1] = Image.from_Rt(k + 1, name, 1, R, t)
    return f"{pose_metrics(rec, ref).ate_rmse_pct:.3f}%"


def stereo_row(case: str, rgbs: list[np.ndarray], names: list[str], ref: Reconstruction, focal: float | None) -> None:
    cfg = PointmapConfig(focal=focal, stereo=StereoConfig(threads=2))
    t0 = time.perf_counter()
    try:
        result = run_pointmaps(rgbs, names, cfg, progress=False)
    except WildsplatError as exc:
        print(
            f"| {case} | {'given' if focal else 'estimated'} | - | - | - | - | - | - | - | {time.perf_counter() - t0:.1f} |"
            f" {exc} |"
        )
        return
    seconds = time.perf_counter() - t0
    m = pose_metrics(result.reconstruction, ref)
    c = result.counts
    f = next(iter(result.reconstruction.cameras.values())).params[0]
    aligned, refined = (_ate(result.stages[k], ref) if k in result.stages else "-" for k in ("aligned", "refined"))
    print(
        f"| {case} | {'given' if focal else 'estimated'} ({f:.0f} px) | {c['images_registered']}/{len(rgbs)} | "
        f"{c['pairs_used']}/{c['pairs_requested']} | {aligned} | {refined} | {m.ate_rmse_pct:.3f}% | "
        f"{m.rot_error_mean_deg:.2f} | {c['dense_points']:,} | {seconds:.1f} | |",
        flush=True,
    )


def stereo() -> None:
    torch.set_num_threads(1)
    print(
        "| case | focal | posed | pairs used | aligned | refined | ATE (% diam.) | rot. err. (deg) | dense points | time (s) "
        "| note |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    scene = SyntheticScene(SceneConfig(num_views=6, arc_degrees=100.0))
    ids = sorted(scene.reconstruction.images)
    rgbs = [scene.render(i)[0] for i in ids]
    names = [scene.reconstruction.images[i].name for i in ids]
    for focal in (scene.config.focal, None):
        stereo_row("synthetic, 6 views over 100 deg", rgbs, names, scene.reconstruction, focal)
    image_dir = DATA / "dtu24" / "image"
    if not image_dir.is_dir():
        print(f"dtu24 not found under {DATA}: skipped")
        return
    ref = read_reference(DATA / "dtu24" / "cameras.npz", image_dir, (200.0, 0.0), 0.32)
    all_names = sorted(p.name for p in image_dir.iterdir())
    true_focal = float(next(iter(ref.cameras.values())).params[0])
    for n in (10, 5):
        sel = [all_names[round(k)] for k in np.linspace(0, len(all_names) - 1, n)]
        rgbs = [read_image(image_dir / name) for name in sel]
        for focal in (true_focal, None):
            stereo_row(f"dtu24, {n} views", rgbs, sel, ref, focal)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--only", default="align,stereo")
    only = parser.parse_args().only.split(",")
    if "align" in only:
        align()
    if "stereo" in only:
        stereo()


if __name__ == "__main__":
    main()
