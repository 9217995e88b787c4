"""The dense stage's multi-view stereo, both depth methods, against ground truth and on real data.

    .venv/bin/python benchmarks/bench_dense.py [--out /tmp/wildsplat-dense] [--datasets synthetic dtu24 ethiopian_head]
        [--methods planesweep sgbm]

synthetic: the 16-view scene at 512x384, once on the true cameras (``SyntheticScene.sparse_model``)
and once on our SfM's (``wildsplat run --until export``, the cloud moved into the true frame by the
Sim(3) of the camera centres). Accuracy: the fused points' distance to the true surface (median,
and the share within 1% of the object's size), overall and near the object; completeness: the
share of the object's visible surface (every 7th object pixel of every view, lifted by its true
depth) within 1% of the object's size of a fused point.
dtu24, ethiopian_head (with its masks): ``wildsplat run --until export`` (our SfM, cached), then
``wildsplat dense`` per method in its own process (time and peak memory from /usr/bin/time).
Prints Markdown tables (docs/BENCHMARKS.md keeps the latest).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from wildsplat.dense import DenseConfig, dense_cloud
from wildsplat.io.colmap import read_model
from wildsplat.metrics import align_reconstruction
from wildsplat.synthetic import SceneConfig, SyntheticScene, write_scene

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
WILDSPLAT = str(ROOT / ".venv" / "bin" / "wildsplat")
REAL = {
    "dtu24": ["dtu24/image", "--method", "own"],
    "ethiopian_head": ["ethiopian_head/images", "--method", "own", "--masks", "ethiopian_head/masks"],
}


def surface_figures(scene: SyntheticScene, xyz: np.ndarray) -> str:
    size = scene.object_size
    d = scene.surface_distance(xyz)
    near = np.linalg.norm(xyz[:, :2], axis=1) < 0.9  # the object's region: the box is 1 wide, the wall 6 away
    visible = []
    for iid, im in scene.reconstruction.images.items():
        cam = scene.reconstruction.cameras[im.camera_id]
        _, depth, mask = scene.render(iid)
        rows, cols = np.nonzero(mask)
        pick = np.arange(0, len(rows), 7)
        visible.append(im.backproject(cam, np.stack([cols[pick] + 0.5, rows[pick] + 0.5], 1), depth[rows[pick], cols[pick]]))
    gap, _ = cKDTree(xyz).query(np.concatenate(visible), workers=-1)
    return (
        f"{len(xyz):,} | {np.median(d) / size:.3%} | {np.mean(d < 0.01 * size):.1%} | {np.median(d[near]) / size:.3%} | "
        f"{np.mean(d[near] < 0.01 * size):.1%} | {np.mean(gap < 0.01 * size):.1%}"
    )


def synthetic(out: Path, methods: list[str]) -> None:
    scene = SyntheticScene(SceneConfig())
    data = out / "synthetic"
    if not data.exists():
        write_scene(data, progress=False)
    run = out / "synthetic-run"
    if not (run / "sparse" / "0").exists():
        subprocess.run([WILDSPLAT, "run", str(data / "images"), "-o", str(run), "--until", "export", "--quiet"], check=True)
    ours = read_model(run / "sparse" / "0")
    sim3, _ = align_reconstruction(ours, scene.reconstruction)
    print(f"synthetic scene, 16 views at 512x384; object size {scene.object_size:.2f}\n")
    print(
        "| cameras | method | points | median distance (% of object) | within 1% | near the object: median | within 1% "
        "| completeness (object, 1%) | time (s) |\n|---|---|---|---|---|---|---|---|---|"
    )
    cases = [("true", scene.sparse_model(), data / "images", None), ("our SfM", ours, run / "images", sim3)]
    for label, rec, images, to_true in cases:
        for method in methods:
            t0 = time.perf_counter()
            result = dense_cloud(rec, images, DenseConfig(method=method, threads=2), progress=False)  # type: ignore[arg-type]
            seconds = time.perf_counter() - t0
            xyz = np.asarray(result.cloud.xyz, np.float64)
            if to_true is not None:
                xyz = to_true.apply(xyz)
            print(f"| {label} | {method} | {surface_figures(scene, xyz)} | {seconds:.0f} |", flush=True)


def real(out: Path, name: str, methods: list[str]) -> None:
    base = out / name
    if not (base / "sparse" / "0").exists():
        args = REAL[name]
        paths = [str(DATA / a) if "/" in a else a for a in args]
        subprocess.run([WILDSPLAT, "run", paths[0], "-o", str(base), "--until", "export", "--quiet", *paths[1:]], check=True)
    for method in methods:
        target = out / f"{name}-{method}"
        if target.exists():
            shutil.rmtree(target)
        shutil.copytree(base, target)
        t0 = time.perf_counter()
        proc = subprocess.run(
            ["/usr/bin/time", "-v", WILDSPLAT, "dense", str(target), "--method", method, "--quiet"],
            capture_output=True,
            text=True,
        )
        seconds = time.perf_counter() - t0
        peak = next((int(ln.split(":")[1]) / 2**20 for ln in proc.stderr.splitlines() if "Maximum resident" in ln), float("nan"))
        dense = json.loads((target / "summary.json").read_text()).get("dense", {})
        images = list(dense.get("images", {}).values())
        valid = np.mean([i["valid"] for i in images]) if images else 0.0
        agree = np.mean([i["agreement"] for i in images]) if images else 0.0
        counts = dense.get("counts", {})
        maps = f"{counts.get('depth_maps', '-')}/{counts.get('images', '-')}"
        points = counts.get("dense_points", 0)
        print(
            f"| {name} | {method} | {proc.returncode} | {maps} | {valid:.1%} | {agree:.1%} | {points:,} | "
            f"{seconds / 60:.1f} | {peak:.2f} |",
            flush=True,
        )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, default=Path("/tmp/wildsplat-dense"))
    parser.add_argument("--datasets", nargs="+", default=["synthetic", "dtu24", "ethiopian_head"])
    parser.add_argument("--methods", nargs="+", default=["planesweep", "sgbm"])
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if "synthetic" in args.datasets:
        synthetic(args.out, args.methods)
    real_sets = [d for d in args.datasets if d in REAL]
    if real_sets:
        print(
            "\n| dataset | method | exit | depth maps | pixels with a depth | agreed | fused points | time (min) | peak (GB) |"
            "\n|---|---|---|---|---|---|---|---|---|"
        )
    for name in real_sets:
        real(args.out, name, args.methods)


if __name__ == "__main__":
    main()
