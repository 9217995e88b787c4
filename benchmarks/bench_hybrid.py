"""The hybrid method on dtu24's 10 evenly spaced views: its stages at the pointmap poses and at the
ground-truth poses, and how it breaks as the poses get worse.

    .venv/bin/python benchmarks/bench_hybrid.py [--out /tmp/wildsplat-bench-hybrid] [--only stages,verified,curve,refine,sceaux]

stages: ``hybrid.hybrid_cloud`` (both triangulators on the same guided matches, our stereo,
the ICP and the merge) at the poses of the pointmap pipeline (``run_pointmaps``, focal
estimated, as ``wildsplat hybrid`` runs it) and at the ground-truth poses, with the pointmap
cloud brought into their frame.

verified: both triangulators at the ground-truth poses on matches that do not use them (ours:
ASIFT, ratio test, MAGSAC; COLMAP's: its SIFT, exhaustive matching and two-view geometry).

curve: the ground-truth poses with noise: each camera turned by ``deg`` degrees about a random
axis and its centre moved by ``deg`` (in radians) times its distance to the point the cameras
look at, in a random direction (the same angle seen from the object); 3 seeds per level.
Triangulated points (both triangulators), stereo points and the stereo's agreement (the mean
share of an image's depths that other views agree with, ``hybrid.agreement``), the merged cloud,
whether it fell back, and the clouds' accuracy: the median distance from their points to the stereo cloud at
the ground-truth poses, in % of that cloud's extent (``hybrid.extent``). A plot goes to
``docs/images/hybrid_fragility.png``.

refine: the same noisy poses through our triangulator with ``refine_poses`` on matches that do
not trust the poses (``verified``, computed once): the mean rotation error before and after.

sceaux (no reference): the pointmap method, then the hybrid on its cameras (the same run
folder), and our SfM with the dense stage (``run_pipeline --until dense``): points and
reprojection error; the time of the hybrid row is its dense stage (the cameras are reused).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pycolmap
from scipy.spatial import cKDTree

from wildsplat.cameras import CamerasConfig
from wildsplat.dense import DenseConfig
from wildsplat.hybrid import HybridConfig, agreement, extent, hybrid_cloud, into_frame
from wildsplat.io.reference import read_reference
from wildsplat.masks import convergence
from wildsplat.metrics import pose_metrics
from wildsplat.pipeline import RunConfig, run_pipeline
from wildsplat.pointmap.pipeline import PointmapConfig, run_pointmaps
from wildsplat.pointmap.stereo import StereoConfig
from wildsplat.reconstruction import DenseCloud, Image, Reconstruction
from wildsplat.sfm.features import read_image
from wildsplat.triangulate import TriangulateConfig, match_images, triangulate

DATA = Path(os.environ.get("WILDSPLAT_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
DOCS = Path(__file__).resolve().parents[1] / "docs" / "images"
LEVELS = (0.0, 0.1, 0.5, 1.0, 2.0, 5.0)
SEEDS = (0, 1, 2)
DENSE = DenseConfig(threads=2, stereo=StereoConfig(threads=2))

pycolmap.logging.minloglevel = 2  # COLMAP logs every image of every triangulation


def perturb(rec: Reconstruction, deg: float, seed: int) -> Reconstruction:
    """``rec`` with every camera turned by ``deg`` degrees and moved by the matching distance."""
    from wildsplat.geometry import rotation_about_axis

    rng = np.random.default_rng(seed)
    target, _ = convergence(rec)
    out = Reconstruction(dict(rec.cameras))
    for iid in sorted(rec.images):
        im = rec.images[iid]
        turn = rotation_about_axis(rng.normal(size=3), np.radians(deg))
        step = rng.normal(size=3)
        centre = im.center + np.radians(deg) * np.linalg.norm(im.center - target) * step / np.linalg.norm(step)
        R = turn @ im.R
        out.images[iid] = Image.from_Rt(iid, im.name, im.camera_id, R, -R @ centre)
    return out


def accuracy(cloud: DenseCloud | None, tree: cKDTree, size: float) -> float | None:
    """Median distance from ``cloud``'s points to the reference cloud, in % of its extent."""
    if cloud is None or not len(cloud):
        return None
    pick = np.random.default_rng(0).choice(len(cloud), min(50_000, len(cloud)), replace=False)
    d, _ = tree.query(np.asarray(cloud.xyz[pick], np.float64))
    return float(100 * np.median(d) / size)


def dtu10() -> tuple[Path, list[str], Reconstruction]:
    image_dir = DATA / "dtu24" / "image"
    names = sorted(p.name for p in image_dir.iterdir())
    sel = [names[round(k)] for k in np.linspace(0, len(names) - 1, 10)]
    ref = read_reference(image_dir.parent / "cameras.npz", image_dir, (200.0, 0.0), 0.32)
    return image_dir, sel, ref.without_images([n for n in names if n not in sel])


def _pointmaps(image_dir: Path, sel: list[str], out: Path) -> Reconstruction:
    from wildsplat.io.colmap import read_model, write_model
    from wildsplat.io.ply import read_cloud, write_cloud

    cache = out / "pointmap"
    if (cache / "images.bin").exists():
        rec = read_model(cache)
        rec.dense = read_cloud(cache / "dense.ply")
        return rec
    t0 = time.perf_counter()
    rec = run_pointmaps(
        [read_image(image_dir / n) for n in sel], sel, PointmapConfig(stereo=StereoConfig(threads=2)), progress=False
    ).reconstruction
    print(f"pointmap pipeline: {len(rec.images)} images posed in {time.perf_counter() - t0:.1f} s", flush=True)
    write_model(rec, cache)
    assert rec.dense is not None
    write_cloud(cache / "dense.ply", rec.dense)
    return rec


def _row(result: object) -> dict[str, object]:
    from wildsplat.hybrid import HybridResult

    assert isinstance(result, HybridResult)
    return {
        "counts": result.counts,
        "fallback": result.fallback,
        "icp": None if result.icp is None else result.icp.as_dict(),
        "timings": result.timings,
        "triangulations": result.triangulations,
    }


def stages(out: Path) -> dict[str, object]:
    image_dir, sel, gt = dtu10()
    pm = _pointmaps(image_dir, sel, out)
    rows: dict[str, object] = {}
    print(
        "| poses | ATE (% diam.) | rot. err. (deg) | pointmap cloud | triangulated, own | triangulated, COLMAP | stereo "
        "| stereo agreement | aligned | merged | ICP overlap / scale | time (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for label, poses in (("pointmap", pm), ("ground truth", gt)):
        t0 = time.perf_counter()
        result = hybrid_cloud(poses, image_dir, into_frame(pm, poses), HybridConfig(), DENSE, progress=False)
        seconds = time.perf_counter() - t0
        m = pose_metrics(poses, gt)
        c, icp = result.counts, result.icp
        print(
            f"| {label} | {m.ate_rmse_pct:.3f}% | {m.rot_error_mean_deg:.2f} | {c['pointmap_cloud']:,} | "
            f"{c['triangulated_own']:,} | {c['triangulated_colmap']:,} | {c['stereo'] or 0:,} | "
            f"{'-' if result.stereo is None else f'{agreement(result.stereo):.2f}'} | {c['aligned'] or 0:,} | "
            f"{c['merged']:,} | {'-' if icp is None else f'{icp.overlap:.3f} / {icp.transform.scale:.4f}'} | {seconds:.0f} |",
            flush=True,
        )
        rows[label] = {**_row(result), "ate_pct": m.ate_rmse_pct, "rot_deg": m.rot_error_mean_deg, "seconds": seconds}
        if label == "ground truth" and result.stereo is not None:
            from wildsplat.io.ply import write_cloud

            write_cloud(out / "reference_stereo.ply", result.stereo.cloud)
    return rows


def curve(out: Path) -> dict[str, object]:
    from wildsplat.io.ply import read_cloud

    image_dir, sel, gt = dtu10()
    pm = _pointmaps(image_dir, sel, out)
    ref_cloud = read_cloud(out / "reference_stereo.ply")
    tree, size = cKDTree(np.asarray(ref_cloud.xyz, np.float64)), extent(ref_cloud.xyz)
    rows = []
    print(
        "| noise (deg) | seed | rot. err. (deg) | triangulated, own | triangulated, COLMAP | stereo | stereo agreement "
        "| merged | fell back | stereo accuracy (% extent) | merged accuracy (% extent) | time (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for deg in LEVELS:
        for seed in SEEDS if deg else SEEDS[:1]:
            poses = perturb(gt, deg, seed)
            t0 = time.perf_counter()
            result = hybrid_cloud(poses, image_dir, into_frame(pm, poses), HybridConfig(), DENSE, progress=False)
            seconds = time.perf_counter() - t0
            c = result.counts
            stereo = None if result.stereo is None else result.stereo.cloud
            row = {
                "deg": deg,
                "seed": seed,
                "rot_deg": pose_metrics(poses, gt).rot_error_mean_deg,
                **_row(result),
                "agreement": None if result.stereo is None else agreement(result.stereo),
                "stereo_accuracy_pct": accuracy(stereo, tree, size),
                "merged_accuracy_pct": accuracy(result.reconstruction.dense, tree, size),
                "seconds": seconds,
            }
            rows.append(row)
            fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
            print(
                f"| {deg:g} | {seed} | {row['rot_deg']:.2f} | {c['triangulated_own']:,} | {c['triangulated_colmap']:,} | "
                f"{c['stereo'] or 0:,} | {fmt(row['agreement'])} | {c['merged']:,} | {'yes' if result.fallback else 'no'} | "
                f"{fmt(row['stereo_accuracy_pct'])} | {fmt(row['merged_accuracy_pct'])} | {seconds:.0f} |",
                flush=True,
            )
    return {"rows": rows}


def refine(out: Path) -> dict[str, object]:
    image_dir, _, gt = dtu10()
    cfg = TriangulateConfig(refine_poses=True, matching="verified")
    matched = match_images(gt, image_dir, cfg, False, {})  # pose-independent: the same for every level
    rows = []
    print("| noise (deg) | seed | rot. err. before (deg) | after (deg) | ATE after (% diam.) | points | time (s) |")
    print("|---|---|---|---|---|---|---|")
    for deg in LEVELS:
        for seed in SEEDS if deg else SEEDS[:1]:
            poses = perturb(gt, deg, seed)
            t0 = time.perf_counter()
            result = triangulate(poses, image_dir, cfg, False, matched)
            seconds = time.perf_counter() - t0
            before, after = pose_metrics(poses, gt), pose_metrics(result.reconstruction, gt)
            rows.append(
                {
                    "deg": deg,
                    "seed": seed,
                    "before_deg": before.rot_error_mean_deg,
                    "after_deg": after.rot_error_mean_deg,
                    "ate_after_pct": after.ate_rmse_pct,
                    "points": result.counts["points"],
                    "seconds": seconds,
                }
            )
            print(
                f"| {deg:g} | {seed} | {before.rot_error_mean_deg:.2f} | {after.rot_error_mean_deg:.2f} | "
                f"{after.ate_rmse_pct:.3f}% | {result.counts['points']:,} | {seconds:.1f} |",
                flush=True,
            )
    return {"rows": rows}


def verified(out: Path) -> dict[str, object]:
    """Both triangulators at the true poses on matches that do not use them."""
    image_dir, _, gt = dtu10()
    rows: dict[str, object] = {}
    print("| triangulator (verified matching) | matches | points | images observing | reprojection mean (px) |")
    print("|---|---|---|---|---|")
    for name in ("own", "colmap"):
        result = triangulate(gt, image_dir, TriangulateConfig(triangulator=name, matching="verified"), False)  # type: ignore[arg-type]
        c = result.counts
        print(
            f"| {name} | {c.get('matches', '-')} | {c['points']:,} | {c['images_observing']} | {c['reprojection_px_mean']} |",
            flush=True,
        )
        rows[name] = c
    return rows


def sceaux(out: Path) -> dict[str, object]:
    images = DATA / "sceaux" / "images"
    rows: dict[str, object] = {}
    print("| method | images posed | sparse points | reprojection mean / median (px) | dense points | time (s) |")
    print("|---|---|---|---|---|---|")
    base = RunConfig(until="dense", dense=DENSE)
    # The hybrid runs in the pointmap run's folder: it reuses its cameras and redoes the dense stage.
    configs = {
        "pointmap only": ("pointmap", replace(base, cameras=CamerasConfig(method="pointmap"))),
        "hybrid (pointmap poses)": ("pointmap", replace(base, cameras=CamerasConfig(method="pointmap"), hybrid=HybridConfig())),
        "our SfM + stereo": ("own", replace(base, cameras=CamerasConfig(method="own"))),
    }
    for label, (folder, cfg) in configs.items():
        t0 = time.perf_counter()
        summary = run_pipeline(images, out / "sceaux" / folder, cfg, progress=False)
        seconds = time.perf_counter() - t0
        counts, rep = summary["counts"], summary["metrics"]["reprojection"]
        mean = "-" if rep.get("mean") is None else f"{rep['mean']:.2f} / {rep['median']:.2f}"
        print(
            f"| {label} | {counts['images_registered']}/11 | {counts.get('sparse_points', 0):,} | {mean} | "
            f"{counts.get('dense_points', 0):,} | {seconds:.0f} |",
            flush=True,
        )
        rows[label] = {"counts": counts, "reprojection": rep, "seconds": seconds, "hybrid": summary.get("hybrid")}
    return rows


def plot(curve_rows: list[dict[str, object]], refine_rows: list[dict[str, object]], pointmap_rot: float | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))

    def series(rows: list[dict[str, object]], key: object) -> tuple[list[float], list[float]]:
        by: dict[float, list[float]] = {}
        for r in rows:
            v = key(r) if callable(key) else r[key]  # type: ignore[index]
            # Both axes are logarithmic: a zero (the reference against itself, no stereo) is not drawn.
            by.setdefault(float(r["deg"]), []).append(np.nan if not v else float(v))  # type: ignore[arg-type]
        xs = sorted(by)
        return [max(x, 0.03) for x in xs], [float(np.nanmean(by[x])) if not np.all(np.isnan(by[x])) else np.nan for x in xs]

    for label, key in (
        ("triangulated (own)", lambda r: r["counts"]["triangulated_own"]),
        ("triangulated (COLMAP)", lambda r: r["counts"]["triangulated_colmap"]),
        ("stereo", lambda r: r["counts"]["stereo"]),
        ("merged", lambda r: r["counts"]["merged"]),
    ):
        a.plot(*series(curve_rows, key), marker="o", label=label)
    a.axhline(HybridConfig().min_points, color="grey", ls="--", lw=1, label="fallback below")
    if pointmap_rot is not None:
        a.axvline(pointmap_rot, color="black", ls=":", lw=1, label="pointmap poses' error vs the reference")
    a.set(
        xscale="log",
        yscale="log",
        xlabel="pose noise (deg; 0 drawn at 0.03)",
        ylabel="points (mean of 3 seeds)",
        title="dtu24, 10 views: points vs pose noise",
    )
    a.legend(fontsize=7)
    b.plot(*series(curve_rows, "stereo_accuracy_pct"), marker="o", label="stereo cloud accuracy (% extent)")
    b.plot(*series(curve_rows, "merged_accuracy_pct"), marker="o", label="merged cloud accuracy (% extent)")
    b.plot(*series(refine_rows, "after_deg"), marker="s", label="rot. error after --refine-poses (deg)")
    b.plot(*series(refine_rows, "before_deg"), ls="--", color="grey", label="rot. error before (deg)")
    b.set(xscale="log", yscale="log", xlabel="pose noise (deg; 0 drawn at 0.03)", title="accuracy and pose refinement")
    b.legend(fontsize=7)
    fig.tight_layout()
    DOCS.mkdir(parents=True, exist_ok=True)
    fig.savefig(DOCS / "hybrid_fragility.png", dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, default=Path("/tmp/wildsplat-bench-hybrid"))
    parser.add_argument("--only", default="stages,verified,curve,refine,sceaux")
    args = parser.parse_args()
    only = args.only.split(",")
    args.out.mkdir(parents=True, exist_ok=True)
    results_path = args.out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    for name, fn in (("stages", stages), ("verified", verified), ("curve", curve), ("refine", refine), ("sceaux", sceaux)):
        if name in only:
            print(f"\n## {name}", flush=True)
            results[name] = fn(args.out)
            results_path.write_text(json.dumps(results, indent=1, default=str))
    if "curve" in results and "refine" in results:
        rot = results.get("stages", {}).get("pointmap", {}).get("rot_deg")
        plot(results["curve"]["rows"], results["refine"]["rows"], rot)


if __name__ == "__main__":
    main()
