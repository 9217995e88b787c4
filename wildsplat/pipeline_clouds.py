"""The stages of the main job (``pipeline.run_pipeline``) that make the cloud the splats start
from: the user's masks into the run folder, the dense stereo (``dense.dense_cloud``) or the hybrid
method's cloud, and the cleaning (``clean.clean_cloud``, with the masks given or made).
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from wildsplat.clean import CleanConfig, CleanResult, Mask, clean_cloud, load_masks, read_masks, write_masks
from wildsplat.dense import DenseConfig, DenseResult, dense_cloud
from wildsplat.errors import WildsplatError
from wildsplat.export import splat_init_cloud, write_init_cloud
from wildsplat.hybrid import HybridConfig, agreement, hybrid_cloud, into_frame
from wildsplat.ingest import IngestResult
from wildsplat.io.atomic import atomic_dir
from wildsplat.io.colmap import read_model, write_model
from wildsplat.io.ply import read_cloud, write_cloud
from wildsplat.masks import AutoMaskConfig, geometric_masks
from wildsplat.metrics import reprojection_stats
from wildsplat.pointmap.pipeline import PointmapConfig, run_pointmaps
from wildsplat.reconstruction import DenseCloud, Reconstruction
from wildsplat.runfolder import RunFolder, input_fingerprint
from wildsplat.sfm.features import read_image

if TYPE_CHECKING:
    pass


log = logging.getLogger(__name__)


def stage_masks(run: RunFolder, masks: Path, ingested: IngestResult) -> None:
    """Copy the object masks (``<image name>.png`` or ``<image stem>.png``) to ``input_masks/<image
    name>.png`` as 0/255 at the working images' size (nearest neighbour), for the cameras; the
    export undistorts them into ``masks/`` for the stages after it."""
    params = {"masks": str(masks.resolve()), "files": input_fingerprint(masks)}
    if run.is_done("masks", params, [run.input_masks], after=["ingest"]):
        log.info("masks: reusing the finished stage")
        return
    loaded, missing = read_masks({i.name: i.size for i in ingested.images}, masks)
    if not loaded:
        raise WildsplatError(f"{masks} has no mask named <image name>.png or <image stem>.png for any of the images")
    with run.writing(run.input_masks), atomic_dir(run.input_masks) as tmp:
        write_masks(loaded, tmp)
    run.mark_done("masks", params, after=["ingest"])
    if missing:
        log.warning("no mask for %d image(s): %s", len(missing), ", ".join(missing))


def write_depth_maps(folder: Path, result: DenseResult, image_dir: Path) -> None:
    """Each depth map as ``<image name>.npy`` (float32, 0 where none) and a preview
    ``<image name>.png``: the photo beside its inverse depth, coloured."""
    folder.mkdir()
    for name, dm in result.depths.items():
        np.save(folder / f"{name}.npy", dm.depth)
        photo = cv2.imread(str(image_dir / name), cv2.IMREAD_COLOR)
        valid = dm.depth > 0
        inv = np.zeros_like(dm.depth)
        inv[valid] = 1.0 / dm.depth[valid]
        lo, hi = np.percentile(inv[valid], [2, 98]) if valid.any() else (0.0, 1.0)
        scaled = np.clip((inv - lo) / max(hi - lo, 1e-12) * 255, 0, 255).astype(np.uint8)
        coloured = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
        coloured[~valid] = 0
        cv2.imwrite(str(folder / f"{name}.png"), np.concatenate([photo, coloured], axis=1))


def write_dense(run: RunFolder, cloud: DenseCloud, stereo: DenseResult | None, model: Reconstruction | None = None) -> None:
    """``dense/`` afresh: the cloud (``points.ply``), the stereo's depth maps (``depth/``), a model
    of the points the stage made (``sparse/``); the cloud is also the splats' start."""
    with run.writing(run.dense, run.ply, run.sparse / "points3D.ply"):
        shutil.rmtree(run.dense, ignore_errors=True)
        with atomic_dir(run.dense) as tmp:
            write_cloud(tmp / "points.ply", cloud)
            if model is not None:
                write_model(model, tmp / "sparse")
            if stereo is not None:
                write_depth_maps(tmp / "depth", stereo, run.images)
        write_init_cloud(run.root, cloud)


def _forget_hybrid(run: RunFolder, ideal: Reconstruction) -> None:
    """After a hybrid run in the same folder: its section, and the sparse count and reprojection
    of its points, give way to the export's."""
    if run.summary().get("hybrid"):
        run.update_summary(
            hybrid=None,
            counts={"sparse_points": len(ideal.points3D)},
            metrics={"reprojection": reprojection_stats(ideal.reprojection_errors())},
        )


def stage_dense(run: RunFolder, ideal: Reconstruction, cfg: DenseConfig, progress: bool = True) -> DenseCloud | None:
    """The dense cloud in ``dense/points.ply`` (the depth maps in ``dense/depth/``), also written as
    the splats' start (``points3D.ply``): the method's own when it made one (pointmaps), else
    multi-view stereo along the exported cameras, restricted to the run's masks when it has them.
    None when the stereo fails or fuses fewer than ``cfg.min_points``: the splats then start from
    the sparse points, with the reason in ``summary.json`` (``dense.failed``)."""
    params = {"config": cfg, "method_cloud": ideal.dense is not None}
    after = ["export", *(["masks"] if run.masks.is_dir() else [])]
    failed = run.summary().get("dense", {}).get("failed")
    if run.is_done("dense", params, [run.ply] if failed else [run.dense_ply, run.ply], after):
        log.info("dense: reusing the finished stage%s", f" (it failed: {failed})" if failed else "")
        return None if failed else read_cloud(run.dense_ply)
    t0 = time.perf_counter()
    result = None
    if ideal.dense is not None:
        cloud, counts, dropped = ideal.dense, {"dense_points": len(ideal.dense)}, {}
        timings = {"dense": time.perf_counter() - t0}
    else:
        masks = load_masks(ideal, run.masks)[0] if run.masks.is_dir() else None
        try:
            result = dense_cloud(ideal, run.images, cfg, masks, progress)
            least = max(cfg.min_points, len(ideal.points3D))
            if len(result.cloud) < least:
                raise WildsplatError(
                    f"multi-view stereo fused {len(result.cloud)} points, fewer than the {least} "
                    "the splats need (and than the sparse points)"
                )
        except WildsplatError as exc:
            log.warning("dense: %s; the splats start from the sparse points", exc)
            with run.writing(run.dense, run.ply, run.sparse / "points3D.ply"):
                shutil.rmtree(run.dense, ignore_errors=True)
                write_init_cloud(run.root, splat_init_cloud(ideal))
            run.update_summary(dense={"failed": str(exc)})
            _forget_hybrid(run, ideal)
            run.mark_done("dense", params, after)
            return None
        cloud, counts, dropped = result.cloud, result.counts, result.dropped
        timings = {f"dense.{k}": v for k, v in result.timings.items()}
    write_dense(run, cloud, result)
    run.mark_done("dense", params, after)
    run.update_summary(
        timings=timings,
        dense={
            "counts": counts,
            "dropped_images": dropped,
            "failed": None,
            "images": {} if result is None else result.images,
            "source": "the method's cloud" if ideal.dense is not None else f"multi-view stereo ({cfg.method})",
        },
        counts={"dense_points": len(cloud)},
    )
    _forget_hybrid(run, ideal)
    log.info("dense: %d points", len(cloud))
    return cloud


def _pointmap_cloud(run: RunFolder, ideal: Reconstruction, cfg: PointmapConfig, progress: bool) -> DenseCloud | None:
    """The pointmap pipeline's cloud of the exported images, in the exported cameras' frame (for
    cameras from another method); None, with a warning, when that pipeline fails."""
    names = sorted(im.name for im in ideal.images.values())
    focals = {float(np.mean(c.focal)) for c in ideal.cameras.values()}
    try:
        result = run_pointmaps(
            [read_image(run.images / n) for n in names],
            names,
            replace(cfg, focal=focals.pop() if len(focals) == 1 else None),
            None,
            progress,
        )
        return into_frame(result.reconstruction, ideal)
    except WildsplatError as exc:
        log.warning("hybrid: no pointmap cloud to merge (%s)", exc)
        return None


def stage_hybrid(
    run: RunFolder, ideal: Reconstruction, cfg: HybridConfig, dense: DenseConfig, pointmap: PointmapConfig, progress: bool = True
) -> Reconstruction:
    """The hybrid method as the dense stage (``hybrid.hybrid_cloud``): the exported cameras with the
    points triangulated at them in ``dense/sparse/`` (``sparse/0`` stays the export's, which a
    later run without the hybrid reuses), the stereo's depth maps in ``dense/depth/``, the merged
    cloud (or, when it breaks, the pointmap cloud alone) in ``dense/points.ply`` and as the
    splats' start. The pointmap cloud is the camera method's own, or the pointmap pipeline's run
    on the exported images. Returns the exported model with the points and the merged cloud."""
    params = {
        "hybrid": cfg,
        "dense": dense,
        "method_cloud": ideal.dense is not None,
        "pointmap": None if ideal.dense is not None else pointmap,
    }
    after = ["export", *(["masks"] if run.masks.is_dir() else [])]
    if run.is_done("dense", params, [run.dense_ply, run.ply, run.dense / "sparse"], after):
        log.info("hybrid: reusing the finished stage")
        rec = read_model(run.dense / "sparse")
        rec.dense = read_cloud(run.dense_ply)
        return rec
    t0 = time.perf_counter()
    cloud = ideal.dense if ideal.dense is not None else _pointmap_cloud(run, ideal, pointmap, progress)
    masks = load_masks(ideal, run.masks)[0] if run.masks.is_dir() else None
    result = hybrid_cloud(ideal, run.images, cloud, cfg, dense, masks, progress)
    rec = result.reconstruction
    assert rec.dense is not None
    write_dense(run, rec.dense, result.stereo, replace(rec, dense=None))
    run.mark_done("dense", params, after)
    stereo = result.stereo
    source = "the pointmap cloud alone (the hybrid fell back)" if result.fallback else "hybrid: stereo + pointmap cloud"
    run.update_summary(
        timings={"hybrid": time.perf_counter() - t0, **{f"hybrid.{k}": v for k, v in result.timings.items()}},
        hybrid={
            "counts": result.counts,
            "fallback": result.fallback,
            "icp": None if result.icp is None else result.icp.as_dict(),
            "triangulations": result.triangulations,
            "stereo_agreement": None if stereo is None else agreement(stereo),
            "min_agreement": cfg.min_agreement,
        },
        dense={
            "counts": result.counts,
            "failed": None,
            "dropped_images": {} if stereo is None else stereo.dropped,
            "images": {} if stereo is None else stereo.images,
            "source": source,
        },
        counts={"dense_points": len(rec.dense), "sparse_points": len(rec.points3D), "mean_track_length": rec.mean_track_length()},
        metrics={"reprojection": reprojection_stats(rec.reprojection_errors())},
    )
    log.info(
        "hybrid: %d points triangulated, %d in the merged cloud%s",
        len(rec.points3D),
        len(rec.dense),
        f" (fell back: {result.fallback})" if result.fallback else "",
    )
    return rec


def clean_mask_folder(run: RunFolder, masks: str | None) -> Path | None:
    """The folder ``stage_clean`` reads masks from for its ``masks`` argument: the given folder,
    the run's own ``masks/`` for None, no folder for ``auto`` and ``none``."""
    if masks in ("auto", "none"):
        return None
    return run.masks if masks is None else Path(masks)


def _auto_masks(
    run: RunFolder, rec: Reconstruction, cloud: DenseCloud, cfg: AutoMaskConfig, progress: bool
) -> tuple[dict[int, Mask] | None, dict[str, Any]]:
    """Geometric object masks of the exported images, written to ``masks_auto/``; None (and
    the reason, in a warning and in the summary) when the capture is not object-centric."""
    try:
        result = geometric_masks(rec, run.images, cloud.xyz, cfg, progress)
    except WildsplatError as exc:
        log.warning("clean: %s; the cloud is cleaned without masks", exc)
        with run.writing(run.masks_auto):
            shutil.rmtree(run.masks_auto, ignore_errors=True)
        return None, {"skipped": str(exc)}
    with run.writing(run.masks_auto), atomic_dir(run.masks_auto) as tmp:
        write_masks({rec.images[iid].name: m for iid, m in result.masks.items()}, tmp)
    log.info("clean: auto masks of %d images in masks_auto/ (%d object points)", len(result.masks), result.object_points)
    return result.masks, {
        "skipped": None,
        "object_points": result.object_points,
        "plane": result.plane is not None,
        "timings": result.timings,
    }


def stage_clean(
    run: RunFolder, rec: Reconstruction, cfg: CleanConfig, masks: str | None = None, progress: bool = True, workers: int = -1
) -> CleanResult:
    """Clean the cloud of the run whose exported model is ``rec`` into ``points3D.ply``; it starts
    from the dense stage's ``dense/points.ply``, or in a run without one from the exported cloud,
    kept unfiltered as ``points3D.raw.ply``.

    ``masks``: a folder of ``<image name>.png``, ``auto`` (``masks.geometric_masks``, written to
    ``masks_auto/``), ``none``, or None for the run's own ``masks/`` when it has one. Reused when
    the export, the masks and the parameters are unchanged.
    """
    folder = clean_mask_folder(run, masks)
    params = {
        "config": cfg,
        "masks": masks,
        "files": input_fingerprint(folder) if folder is not None and folder.is_dir() else None,
    }
    dense = run.dense_ply.exists()
    after = ["dense" if dense else "export", *(["masks"] if masks is None and run.masks.is_dir() else [])]
    source = run.dense_ply if dense else run.raw_ply
    if run.is_done("clean", params, [run.ply, source], after):
        log.info("clean: reusing the finished stage")
        return CleanResult(read_cloud(run.ply), run.summary().get("clean", {}).get("counts", {}))
    if not source.exists():
        if not run.ply.exists():
            raise WildsplatError(f"{run.root} has no points3D.ply: run 'wildsplat run' or 'wildsplat sfm' first")
        with run.writing(source):
            shutil.copy2(run.ply, source)
    cloud = read_cloud(source)
    mask_dict: dict[int, Mask] | None = None
    missing: list[str] = []
    auto: dict[str, Any] = {}
    if masks == "auto":
        mask_dict, auto = _auto_masks(run, rec, cloud, cfg.auto_masks, progress)
    elif folder is not None and (masks is not None or folder.is_dir()):  # the run's own masks/ are optional
        mask_dict, missing = load_masks(rec, folder)
        if not mask_dict:
            raise WildsplatError(f"{folder} has no mask named <image name>.png for any image of the model")
    if missing:
        log.warning("no mask for %d image(s), they do not vote: %s", len(missing), ", ".join(missing))
    result = clean_cloud(cloud, rec, mask_dict, cfg, progress, workers)
    with run.writing(run.ply, run.sparse / "points3D.ply"):
        write_init_cloud(run.root, result.cloud)
    run.mark_done("clean", params, after)
    run.update_summary(
        parameters={"clean": {**cfg.__dict__, "masks": masks or "run masks/"}},
        clean={"counts": result.counts, "images_without_mask": missing, "auto_masks": auto or None},
        timings={f"clean.{k}": v for k, v in result.timings.items()},
    )
    return result
