"""Foundation benchmarks: synthetic rendering speed and the demo end to end.

    .venv/bin/python benchmarks/bench_foundation.py [--out /tmp/wildsplat-bench]

Prints Markdown tables (docs/BENCHMARKS.md keeps the latest one).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

from wildsplat.cli import main
from wildsplat.errors import WildsplatError
from wildsplat.io.transforms import read_transforms
from wildsplat.metrics import pose_metrics
from wildsplat.sfm.colmap import run_colmap
from wildsplat.synthetic import SceneConfig, write_scene


def view_sweep(out: Path) -> None:
    """COLMAP on the synthetic orbit as the spacing between views grows."""
    print("\n| views (spacing) | registered | models | points | ATE RMSE % |\n|---|---|---|---|---|")
    for n in (8, 10, 12, 16, 20):
        d = out / f"sweep{n}"
        write_scene(d, SceneConfig(num_views=n), progress=False)
        names = sorted(p.name for p in (d / "images").iterdir())
        try:
            r = run_colmap(d / "images", names)
        except WildsplatError:
            print(f"| {n} ({360 / n:g} deg) | 0 | 0 | 0 | - |")
            continue
        rec = r.reconstruction
        ate = pose_metrics(rec, read_transforms(d / "transforms.json")).ate_rmse_pct if len(rec.images) >= 3 else float("nan")
        print(f"| {n} ({360 / n:g} deg) | {len(rec.images)} | {r.num_models} | {len(rec.points3D)} | {ate:.3f} |")


def main_bench() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, default=Path("/tmp/wildsplat-bench"))
    args = parser.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    rows = []
    t0 = time.perf_counter()
    write_scene(args.out / "scene10", SceneConfig(num_views=10), progress=False)
    rows.append(("render 10 synthetic views at 512x384", f"{time.perf_counter() - t0:.2f} s"))
    t0 = time.perf_counter()
    assert main(["demo", "-o", str(args.out / "demo"), "--quiet"]) == 0
    rows.append(("wildsplat demo (16 views, render + COLMAP + export + report)", f"{time.perf_counter() - t0:.2f} s"))
    summary = json.loads((args.out / "demo" / "summary.json").read_text())
    poses = summary["metrics"]["poses"]
    rows.append(("demo: registered / given", f"{summary['counts']['images_registered']} / {summary['counts']['images_given']}"))
    rows.append(("demo: ATE RMSE (% of trajectory diameter)", f"{poses['ate_rmse_pct']:.3f}%"))
    rows.append(("demo: mean rotation error", f"{poses['rot_error_mean_deg']:.3f} deg"))
    rows.append(("demo: mean reprojection error", f"{summary['metrics']['reprojection']['mean']:.3f} px"))
    print(f"cores: {os.cpu_count()}\n")
    print("| measurement | value |\n|---|---|")
    for name, value in rows:
        print(f"| {name} | {value} |")
    view_sweep(args.out)


if __name__ == "__main__":
    main_bench()
