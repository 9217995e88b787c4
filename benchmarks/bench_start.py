"""What the splats start from, on dtu24 (all 49 views): `run`'s cameras and dense cloud, against the
reference cameras with the same cloud, and against our cameras with the sparse SfM points; on
ethiopian_head (66 photos, with its masks) the dense against the sparse start.

    .venv/bin/python benchmarks/bench_start.py [--dataset dtu24|ethiopian_head] [--out /tmp/wildsplat-start]
        [--iterations 1000] [--run FINISHED_RUN]

1. ``wildsplat run IMAGES --until clean`` (ethiopian_head: ``--masks``): our cameras, the dense
   cloud, cleaned; or ``--run``, a run folder of the dataset that has finished its cleaning.
2. dtu24: the reference cameras with that cloud moved into their frame (Sim(3) from our camera centres).
3. Our cameras with the sparse points of our SfM instead of the dense cloud (and the masks).
Each is trained with the CPU preset at ``--iterations`` (the same settings, seed and held-out
views: every 8th by name) and its held-out PSNR printed as a Markdown table.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from wildsplat.io.colmap import read_model, write_model
from wildsplat.io.ply import read_cloud, write_cloud
from wildsplat.io.reference import read_reference
from wildsplat.metrics import align_reconstruction
from wildsplat.reconstruction import DenseCloud
from wildsplat.runfolder import open_run
from wildsplat.splat.config import PRESETS
from wildsplat.splat.train import train

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def reference_start(ours: Path, out: Path) -> Path:
    """The reference cameras and images of dtu24 with the cloud of the run ``ours`` moved into their frame."""
    image_dir = DATA / "dtu24" / "image"
    ref = read_reference(DATA / "dtu24" / "cameras.npz", image_dir, (200.0, 0.0), 0.32)
    sim3, _ = align_reconstruction(read_model(ours / "sparse" / "0"), ref)
    cloud = read_cloud(ours / "points3D.ply")
    with open_run(out) as run, run.writing(run.images, run.sparse, run.ply):
        run.images.mkdir()
        for im in ref.images.values():
            shutil.copy(image_dir / im.name, run.images / im.name)
        write_model(ref, run.sparse)
        write_cloud(run.ply, DenseCloud(sim3.apply(np.asarray(cloud.xyz, np.float64)).astype(np.float32), cloud.rgb))
    return out


def sparse_start(ours: Path, out: Path) -> Path:
    """The run ``ours`` with its sparse SfM points as the start."""
    rec = read_model(ours / "sparse" / "0")
    with open_run(out) as run, run.writing(run.images, run.sparse, run.ply):
        shutil.copytree(ours / "images", run.images)
        if (ours / "masks").is_dir():
            with run.writing(run.masks):
                shutil.copytree(ours / "masks", run.masks)
        write_model(rec, run.sparse)
        write_cloud(run.ply, DenseCloud(rec.points_xyz().astype(np.float32), rec.points_rgb()))
    return out


RUNS = {
    "dtu24": ["dtu24/image"],
    "ethiopian_head": ["ethiopian_head/images", "--masks", "ethiopian_head/masks"],
}
"""The dataset's ``wildsplat run`` input and options, relative to the data root."""


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--dataset", choices=sorted(RUNS), default="dtu24")
    parser.add_argument("--out", type=Path, default=Path("/tmp/wildsplat-start"))
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--run", type=Path, help="a run folder of the dataset that has finished its cleaning (trained again)")
    args = parser.parse_args()
    ours = args.run or args.out / "run"
    if args.run is None:
        inputs = [str(DATA / a) if "/" in a else a for a in RUNS[args.dataset]]
        wildsplat = str(ROOT / ".venv" / "bin" / "wildsplat")
        subprocess.run([wildsplat, "run", *inputs, "-o", str(ours), "--until", "clean", "--quiet"], check=True)
    cfg = replace(PRESETS["cpu"], iterations=args.iterations, evaluations=0)
    print(f"{args.dataset}, CPU preset at {args.iterations} iterations\n")
    print("| cameras | start | points | Gaussians | held-out PSNR (dB) | SSIM | time (s) |\n|---|---|---|---|---|---|---|")
    starts = [("ours", "dense, cleaned", lambda: ours)]
    if args.dataset == "dtu24":
        starts.append(("reference", "the same dense cloud", lambda: reference_start(ours, args.out / "reference")))
    starts.append(("ours", "sparse SfM points", lambda: sparse_start(ours, args.out / "sparse")))
    for label, start, make in starts:
        run = make()
        t0 = time.perf_counter()
        result = train(run, cfg, progress=False)
        test = result.metrics["test"]
        points = len(read_cloud(run / "points3D.ply"))
        print(
            f"| {label} | {start} | {points} | {result.metrics['gaussians']} | {test['psnr']:.2f} | {test['ssim']:.4f} | "
            f"{time.perf_counter() - t0:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
