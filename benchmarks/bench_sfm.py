"""Our own incremental SfM against COLMAP (pycolmap) on the same images, same thread count.

    taskset -c 0 .venv/bin/python benchmarks/bench_sfm.py [--only dtu24,dtu24-sparse,sceaux,fox]

Cases: dtu24 (49 views, ground-truth cameras), 10 / 5 / 3 evenly spaced dtu24 views, sceaux at
long side 512 and 1600 (no poses: reprojection error), fox (50 phone frames, COLMAP reference
poses). Prints one markdown table; docs/BENCHMARKS.md holds its last output.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import numpy as np

import wildsplat  # noqa: F401 -- import order: cv2 before pycolmap
from wildsplat import cameras
from wildsplat.cameras import CamerasConfig, Prior
from wildsplat.errors import WildsplatError
from wildsplat.ingest import IngestConfig, ingest
from wildsplat.io.reference import read_reference, sorted_image_names
from wildsplat.metrics import pose_metrics
from wildsplat.reconstruction import Reconstruction
from wildsplat.sfm.colmap import ColmapConfig, SolverResult
from wildsplat.sfm.own import OwnSfmConfig

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
THREADS = 1


def solve(
    engine: str, image_dir: Path, names: list[str], focal: float | None, size: tuple[int, int] | None
) -> tuple[SolverResult | None, float]:
    t0 = time.perf_counter()
    cfg = CamerasConfig(own=OwnSfmConfig(num_threads=THREADS), colmap=ColmapConfig(num_threads=THREADS))
    try:
        result = cameras.solve(
            engine, image_dir, names, cfg, Prior({n: focal for n in names} if focal else {}, size=size), progress=False
        )  # type: ignore[arg-type]
    except WildsplatError:
        return None, time.perf_counter() - t0
    return result, time.perf_counter() - t0


def row(case: str, engine: str, n: int, result: SolverResult | None, seconds: float, ref: Reconstruction | None) -> str:
    if result is None:
        return f"| {case} | {engine} | 0/{n} | - | - | - | - | {seconds:.1f} |"
    rec = result.reconstruction
    err = rec.reprojection_errors()
    ate = rot = rot_off = "-"
    if ref is not None and len(rec.images) >= 3:
        m = pose_metrics(rec, ref)
        ate, rot, rot_off = f"{m.ate_rmse_pct:.3f}%", f"{m.rot_error_mean_deg:.2f}", f"{m.rot_error_offset_removed_mean_deg:.2f}"
    cells = [case, engine, f"{len(rec.images)}/{n}", ate, rot, rot_off, f"{err.mean():.3f}", f"{seconds:.1f}"]
    return "| " + " | ".join(cells) + " |"


def dtu(views: list[int | None], engines: list[str]) -> list[str]:
    image_dir = DATA / "dtu24" / "image"
    ref = read_reference(DATA / "dtu24" / "cameras.npz", image_dir, (200.0, 0.0), 0.32)
    names = sorted_image_names(image_dir)
    rows = []
    for n in views:
        sel = names if n is None else [names[round(k)] for k in np.linspace(0, len(names) - 1, n)]
        for engine in engines:
            result, seconds = solve(engine, image_dir, sel, None, (384, 384))
            rows.append(row(f"dtu24 {len(sel)} views", engine, len(sel), result, seconds, ref))
            print(rows[-1], flush=True)
    return rows


def working_images(source: Path, max_size: int, work: Path) -> tuple[Path, list[str], float | None, tuple[int, int] | None]:
    out = work / f"{source.parent.name}-{max_size}"
    ingested = ingest(source, out, IngestConfig(max_size=max_size), progress=False)
    sizes = {i.size for i in ingested.images}
    return out, [i.name for i in ingested.images], ingested.focal_prior(), next(iter(sizes)) if len(sizes) == 1 else None


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--only", default="dtu24,dtu24-sparse,sceaux,fox")
    only = parser.parse_args().only.split(",")
    logging.basicConfig(level=logging.WARNING)
    import pycolmap

    pycolmap.logging.minloglevel = 2
    columns = [
        "case",
        "engine",
        "registered",
        "ATE (% diam.)",
        "rot. err. (deg)",
        "rot. err., offset removed (deg)",
        "reproj. (px)",
        "time (s)",
    ]
    header = ["| " + " | ".join(columns) + " |", "|---" * len(columns) + "|"]
    print("\n".join(header), flush=True)
    rows = []
    if "dtu24" in only:
        rows += dtu([None], ["own", "colmap"])
    if "dtu24-sparse" in only:
        rows += dtu([10, 5, 3], ["own", "colmap", "colmap-global"])
    with tempfile.TemporaryDirectory() as tmp:
        if "sceaux" in only:
            for size in (512, 1600):
                image_dir, names, focal, wh = working_images(DATA / "sceaux" / "images", size, Path(tmp))
                for engine in ("own", "colmap"):
                    result, seconds = solve(engine, image_dir, names, focal, wh)
                    rows.append(row(f"sceaux {size}", engine, len(names), result, seconds, None))
                    print(rows[-1], flush=True)
        if "fox" in only:
            image_dir, names, focal, wh = working_images(DATA / "fox" / "images", 512, Path(tmp))
            ref = read_reference(DATA / "fox" / "transforms.json")
            for engine in ("own", "colmap"):
                result, seconds = solve(engine, image_dir, names, focal, wh)
                rows.append(row("fox 512", engine, len(names), result, seconds, ref))
                print(rows[-1], flush=True)
    print("\n" + "\n".join(header + rows))


if __name__ == "__main__":
    main()
