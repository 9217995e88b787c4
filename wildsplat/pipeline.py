"""The main job: images or a video in, trained splats with metrics and a report out.

    ingest -> cameras -> export -> dense -> clean -> train -> evaluate -> report

Each stage is a function over a ``RunFolder``; a stage that finished before with the same
parameters and the same inputs (the stamps of the stages it reads) is reused, so a rerun after a
failure, an interruption or a change of a late setting redoes only what changed and what
follows it. ``export`` writes the splat-ready folder (undistorted ``images/``, ``sparse/0``)
that the dense stereo and the training read.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import cv2
import numpy as np

from wildsplat.cameras import CamerasConfig, Prior, solve_checked
from wildsplat.clean import CleanConfig, CleanResult, Mask, clean_cloud, load_masks, read_masks, write_masks
from wildsplat.dense import DenseConfig, DenseResult, dense_cloud
from wildsplat.errors import ResultKept, WildsplatError
from wildsplat.executor import ExecutorConfig
from wildsplat.export import ExportConfig, export, splat_init_cloud, write_init_cloud
from wildsplat.hybrid import HybridConfig, agreement, hybrid_cloud, into_frame
from wildsplat.ingest import VIDEO_SUFFIXES, IngestConfig, IngestResult, ingest, load_ingest
from wildsplat.io.atomic import atomic_dir
from wildsplat.io.colmap import find_model, read_model, write_model
from wildsplat.io.ply import read_cloud, write_cloud
from wildsplat.io.reference import ReferenceSpec
from wildsplat.masks import TurntableConfig, geometric_masks, motion_masks
from wildsplat.metrics import pose_metrics, reprojection_stats
from wildsplat.pointmap.pipeline import PointmapConfig, run_pointmaps
from wildsplat.reconstruction import DenseCloud, Reconstruction
from wildsplat.report import write_report
from wildsplat.runfolder import RunFolder, open_run
from wildsplat.sfm.colmap import SolverResult
from wildsplat.sfm.features import read_image
from wildsplat.splat.config import TrainConfig, resolve_config

if TYPE_CHECKING:
    from wildsplat.splat.mesh import MeshConfig
    from wildsplat.splat.train import TrainResult

log = logging.getLogger(__name__)

Stage = Literal["cameras", "export", "dense", "clean", "train"]
STAGES: tuple[Stage, ...] = ("cameras", "export", "dense", "clean", "train")

REPORT_OUTPUTS = ("report.md", "report.html", "report")


@dataclass(frozen=True)
class RunConfig:
    until: Stage = "train"
    """The last stage to run: cameras, export (a splat-ready folder with the method's own cloud),
    dense, clean or train."""
    ingest: IngestConfig = field(default_factory=IngestConfig)
    cameras: CamerasConfig = field(default_factory=CamerasConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    dense: DenseConfig = field(default_factory=DenseConfig)
    clean: CleanConfig = field(default_factory=CleanConfig)
    clean_masks: str | None = None
    """Masks of the cleaning: None (the run's masks/, when given), ``auto`` (from the geometry) or
    ``none``. ``auto`` without given masks also masks a turntable's object for the cameras."""
    turntable: TurntableConfig = field(default_factory=TurntableConfig)
    """How ``auto`` masks a turntable's object by its motion."""
    train: TrainConfig = field(default_factory=lambda: resolve_config(TrainConfig(), "cpu"))
    """Training settings; the CPU preset by default."""
    hybrid: HybridConfig | None = None
    """The hybrid method in place of the dense stage: points triangulated and stereo along the
    exported cameras, merged with the pointmap cloud (``hybrid.hybrid_cloud``)."""

    def runs(self, stage: Stage) -> bool:
        return STAGES.index(stage) <= STAGES.index(self.until)

    def plan(self, masks: bool, reference: bool) -> str:
        """The stages this configuration runs, in one line (``run`` says it before it starts)."""
        steps = ["ingest", *(["masks"] if masks else []), f"cameras ({self.cameras.method})"]
        steps += [
            ("hybrid (triangulation, stereo, ICP)" if s == "dense" and self.hybrid else s)
            for s in ("export", "dense", "clean")
            if self.runs(s)
        ]
        if self.runs("train"):
            t = self.train
            steps.append(f"train ({t.model}, {t.iterations} iterations" + (f" at {t.resolution} px)" if t.resolution else ")"))
        return " -> ".join([*steps, *(["evaluate"] if reference else []), "report"])


def _fingerprint(path: Path) -> list[Any]:
    """Cheap identity of the input: names, sizes and modification times."""
    files = sorted(path.iterdir()) if path.is_dir() else [path]
    return [[p.name, p.stat().st_size, int(p.stat().st_mtime)] for p in files if p.is_file()]


def stage_ingest(run: RunFolder, input_path: Path, cfg: IngestConfig, progress: bool = True) -> IngestResult:
    params = {"config": cfg, "input": str(input_path.resolve()), "files": _fingerprint(input_path)}
    if run.is_done("ingest", params, [run.input / "ingest.json"]):
        log.info("ingest: reusing the finished stage")
        return load_ingest(run.input)
    t0 = time.perf_counter()
    with run.writing(run.input):
        result = ingest(input_path, run.input, cfg, progress)
    run.mark_done("ingest", params)
    run.update_summary(
        timings={"ingest": time.perf_counter() - t0},
        parameters={"ingest": cfg},
        ingest={"skipped": result.skipped, "duplicates": result.duplicates, "focal_prior_px": result.focal_prior()},
        counts={
            "images_given": len(result.images) + len(result.skipped) + len(result.duplicates),
            "images_used": len(result.images),
        },
    )
    return result


def stage_cameras(
    run: RunFolder, ingested: IngestResult, cfg: CamerasConfig, progress: bool = True, turntable: TurntableConfig | None = None
) -> Reconstruction:
    """Cameras by ``cfg.method`` (``cameras.solve_checked``) into ``cameras/`` (a method's dense
    cloud as ``cameras/dense.ply``), with every method's try and pose check in the summary.
    ``auto`` fails when no model passes the check, and keeps the best one in
    ``cameras-failed-check/``. With ``turntable`` (auto masks asked for, none given): when the
    first model's check finds two rigid motions, the object is masked by its motion
    (``masks.motion_masks``, into ``input_masks/``) and the cameras are solved again inside."""
    names = [i.name for i in ingested.images]

    def inputs() -> tuple[dict[str, Any], list[str]]:
        masked = run.input_masks.is_dir()
        return {"config": _cameras_params(cfg), "images": names, "masks": masked}, ["ingest", *(["masks"] if masked else [])]

    params, after = inputs()
    dense_path = run.cameras / "dense.ply"
    if run.is_done("cameras", params, [run.cameras / "images.bin"], after):
        log.info("cameras: reusing the finished stage")
        rec = read_model(run.cameras)
        if dense_path.exists():
            rec.dense = read_cloud(dense_path)
        return rec
    sizes = {i.size for i in ingested.images}
    prior = Prior(
        ingested.focal_priors(),
        Path(ingested.source).suffix.lower() in VIDEO_SUFFIXES,
        next(iter(sizes)) if len(sizes) == 1 else None,
        run.input_masks if run.input_masks.is_dir() else None,
        run.input_features if any(i.feature_size for i in ingested.images) else None,
    )
    turning = turntable is not None and prior.masks is None
    choice = solve_checked(cfg.method, run.input, names, cfg, prior, progress, stop_on_two_motions=turning)
    if turning and choice.check is not None and choice.check.two_motions and choice.photos is not None:
        assert turntable is not None
        figures = choice.check.figures
        why = (
            f"{100 * figures.get('second_motion_pairs_fraction', 0.0):.1f}% of {figures.get('pairs_checked', 0)} photo "
            f"pairs of the {choice.trial.label} model hold a second rigid motion"
        )
        log.warning(
            "cameras: a turntable, it seems (%s): the object is masked by its motion and the cameras solved "
            "again inside the masks",
            why,
        )
        t0 = time.perf_counter()
        moving = motion_masks(choice.photos, [i.size for i in ingested.images], turntable)
        with run.writing(run.input_masks), atomic_dir(run.input_masks) as tmp:
            write_masks(moving, tmp)
        run.mark_done("masks", {"auto": "turntable", "config": turntable}, after=["ingest"])
        run.update_summary(
            masks={"source": "auto: turntable (the object's motion)", "why": why}, timings={"masks": time.perf_counter() - t0}
        )
        params, after = inputs()
        prior = replace(prior, masks=run.input_masks)
        choice = solve_checked(cfg.method, run.input, names, replace(cfg, mask_features="always"), prior, progress)
    rec = choice.result.reconstruction
    passed = choice.trial.eligible
    folder = run.cameras if passed or cfg.method != "auto" else run.failed_cameras
    with run.writing(folder), atomic_dir(folder) as tmp:
        write_model(rec, tmp)
        if rec.dense is not None:
            write_cloud(tmp / "dense.ply", rec.dense)
    result = choice.result
    errors = rec.reprojection_errors()
    summary = {
        "timings": {f"cameras.{k}": v for k, v in result.timings.items()},
        "parameters": {"cameras": cfg},
        "unregistered": result.unregistered,
        "unregistered_why": result.unregistered_why,
        "cameras": {
            **result.details,
            "method": choice.method,
            "why": choice.why,
            "check": None if choice.check is None else choice.check.as_dict(),
            "unconfirmed_images": choice.unconfirmed,
            "tried": [t.as_dict() for t in choice.trials],
        },
        "counts": {
            "images_registered": len(rec.images),
            "sparse_points": len(rec.points3D),
            "mean_track_length": rec.mean_track_length(),
            **({"dense_points": len(rec.dense)} if rec.dense else {}),
        },
        "metrics": {"reprojection": reprojection_stats(errors)},
    }
    run.update_summary(**summary)
    log.info("cameras: %s (%s)", choice.method, choice.why)
    if not passed and cfg.method == "auto":
        raise ResultKept(f"{choice.why}; the best model is kept in {folder} (it failed the check)")
    if result.unregistered:
        log.warning("%d image(s) not registered: %s", len(result.unregistered), _unregistered_lines(result))
    hints = _registration_hints(len(rec.images), len(names), choice.method)
    larger = _larger_features(ingested, choice.trial.masked and prior.large is None, result.details)
    if hints and larger:
        hints.append(larger)
    unconfirmed = choice.unconfirmed
    if passed and choice.check is not None and unconfirmed:
        what = "could not judge" if not choice.check.judged else "is not conclusive about"
        listed = ", ".join(unconfirmed[:5]) + (" ..." if len(unconfirmed) > 5 else "")
        hints.append(
            f"the pose check {what} the {choice.method} model ({choice.check.reason}), and no other method's "
            f"model agrees with {len(unconfirmed)} of its {len(rec.images)} images ({listed}): their cameras "
            "are unconfirmed; more photos, each overlapping its neighbours, let the check judge them"
        )
    elif not passed:
        assert choice.check is not None
        hints.append(
            f"the {choice.method} model failed the pose check ({choice.check.reason}): "
            f"try --method auto or {ALTERNATIVES[choice.method]}"
        )
    for hint in hints:
        log.warning("%s", hint)
    run.update_summary(hints=hints)
    run.mark_done("cameras", params, after)
    return rec


def _unregistered_lines(result: SolverResult, most: int = 10) -> str:
    """The unregistered images with the solver's reason for each, where it has one (``most`` of them;
    summary.json has all)."""
    lines = [
        f"{name} ({result.unregistered_why[name]})" if name in result.unregistered_why else name
        for name in result.unregistered[:most]
    ]
    more = len(result.unregistered) - most
    return "; ".join(lines) + (f"; and {more} more (summary.json: unregistered_why)" if more > 0 else "")


def _cameras_params(cfg: CamerasConfig) -> dict[str, Any]:
    """What the camera stage's result depends on: a chosen method's settings (and the check's),
    all of them for ``auto``; not where our SfM's jobs run (Ray's workers compute what threads here do)."""
    cfg = replace(cfg, own=replace(cfg.own, executor=ExecutorConfig()))
    check = cfg.check if cfg.run_check else None
    if cfg.method == "auto":
        return {"method": "auto", "config": cfg}
    if cfg.method == "given":
        assert cfg.poses is not None
        return {
            "method": "given",
            "poses": str(cfg.poses.resolve()),
            "files": _fingerprint(find_model(cfg.poses) or cfg.poses),
            "config": cfg.triangulate,
            "check": check,
        }
    settings = {"own": cfg.own, "global": cfg.own, "colmap": cfg.colmap, "colmap-global": cfg.colmap, "pointmap": cfg.pointmap}
    return {"method": cfg.method, "config": settings[cfg.method], "check": check, "mask_features": cfg.mask_features}


ALTERNATIVES = {
    "colmap": "--method own (our SfM) or --method colmap-global",
    "colmap-global": "--method own (our SfM)",
    "own": "--method colmap-global, --method global (our global SfM), or --features asift",
    "global": "--method own (our incremental SfM) or --method colmap-global",
    "pointmap": "a denser --graph (matches-10; the default is complete up to 20 images), or --method own",
    "given": "other poses, or --method auto to solve the cameras from the photos",
}


def _registration_hints(registered: int, used: int, method: str) -> list[str]:
    """Fewer than 80% of the images posed: say so, and what to try."""
    if registered >= 0.8 * used:
        return []
    others = ALTERNATIVES[method] + ("" if method == "pointmap" else ", or --method pointmap for few or sparse views")
    return [
        f"only {registered} of {used} images registered ({100 * registered / used:.0f}%): try {others}; "
        f"photos that overlap more (each part of the object in 3 or more) help every method"
    ]


def _larger_features(ingested: IngestResult, masked: bool, details: dict[str, Any]) -> str | None:
    """With features inside the masks of the working images (``masked``, no larger copies: masks
    drawn by the run, or ``--feature-size 0``), where the photos are larger: the suggestion to
    detect them in copies twice the size. On ethiopian_head's 66 photos (1600 px, the object a
    quarter of each) our SfM has 570 keypoints a photo inside the masks at 512 px and registers
    42; from copies at 1024 px, 66 at 0.84% ATE."""
    working = max(max(i.size) for i in ingested.images)
    size = min(2 * working, min(max(i.original_size) for i in ingested.images))
    if not masked or "keypoints_mean" not in details or size <= working:
        return None
    return (
        f"the masks leave {details['keypoints_mean']:.0f} features a photo at {working} px: --feature-size {size} "
        "detects our SfM's features in larger copies of the photos (slower; see docs/BENCHMARKS.md)"
    )


@contextmanager
def _open_pipeline(
    input_path: Path, out: Path, reference: ReferenceSpec | None, masks: Path | None, force: bool, poses: Path | None = None
) -> Iterator[RunFolder]:
    """The run folder of a pipeline, opened after the input, the masks and the reference are
    known to exist and to lie, with the given poses' model, where no output goes."""
    if not input_path.exists():
        raise WildsplatError(f"input {input_path} does not exist")
    if masks is not None and not masks.is_dir():
        raise WildsplatError(f"mask folder {masks} does not exist")
    if reference is not None:
        for path in reference.paths():
            if not path.exists():
                raise WildsplatError(f"reference {path} does not exist")
        reference.load()  # a bad reference stops the run before its work, not after the training
    inputs = [input_path, masks, poses, *(reference.paths() if reference else [])]
    with open_run(out, inputs, source=input_path, force=force) as run:
        yield run


def stage_masks(run: RunFolder, masks: Path, ingested: IngestResult) -> None:
    """Copy the object masks (``<image name>.png`` or ``<image stem>.png``) to ``input_masks/<image
    name>.png`` as 0/255 at the working images' size (nearest neighbour), for the cameras; the
    export undistorts them into ``masks/`` for the stages after it."""
    params = {"masks": str(masks.resolve()), "files": _fingerprint(masks)}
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


def export_outputs(run: RunFolder) -> list[Path]:
    """What an export writes into a run folder."""
    return [run.images, run.masks, run.sparse, run.ply, run.raw_ply, run.transforms]


def stage_export(
    run: RunFolder, rec: Reconstruction, cfg: ExportConfig, progress: bool = True, reuse: bool = True
) -> Reconstruction:
    """The splat-ready model and folders (``images/``, ``sparse/0``, ``points3D.ply``,
    ``transforms.json``); reused when the cameras and the parameters are unchanged, unless not
    ``reuse`` (``wildsplat export`` always writes)."""
    params = {"config": cfg, "masks": run.input_masks.is_dir()}
    after = ["cameras", *(["masks"] if run.input_masks.is_dir() else [])]
    if reuse and run.is_done("export", params, [run.sparse / "images.bin", run.ply, run.transforms, run.images], after):
        log.info("export: reusing the finished stage")
        ideal = read_model(run.sparse)
        ideal.dense = rec.dense
        return ideal
    t0 = time.perf_counter()
    with run.writing(*export_outputs(run)):
        ideal = export(rec, run.input, run.root, cfg, run.input_masks if run.input_masks.is_dir() else None, progress)
    run.mark_done("export", params, after)
    run.update_summary(
        timings={"export": time.perf_counter() - t0},
        counts={"points_exported": len(ideal.points_xyz()) if ideal.dense is None else len(ideal.dense)},
    )
    return ideal


def export_run(run_dir: Path, out: Path | None = None, cfg: ExportConfig | None = None, progress: bool = True) -> Reconstruction:
    """Export the cameras of the run folder ``run_dir`` again, into itself or into ``out`` (a new,
    empty or run folder; the run's images are never written there)."""
    cfg = cfg or ExportConfig()
    with open_run(run_dir, existing=True) as run:
        source = run.cameras if run.cameras.is_dir() else run.sparse
        rec = read_model(source)
        image_dir = run.input if run.input.is_dir() else run.images
        masks = run.input_masks if run.input_masks.is_dir() else None
        if out is None or out.resolve() == run.root.resolve():
            return stage_export(run, rec, cfg, progress, reuse=False)
        with open_run(out, [image_dir, masks, source]) as target, target.writing(*export_outputs(target)):
            return export(rec, image_dir, target.root, cfg, masks, progress)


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
    run: RunFolder, rec: Reconstruction, cloud: DenseCloud, progress: bool
) -> tuple[dict[int, Mask] | None, dict[str, Any]]:
    """Geometric object masks of the exported images, written to ``masks_auto/``; None (and
    the reason, in a warning and in the summary) when the capture is not object-centric."""
    try:
        result = geometric_masks(rec, run.images, cloud.xyz, progress=progress)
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
    run: RunFolder, rec: Reconstruction, cfg: CleanConfig, masks: str | None = None, progress: bool = True
) -> CleanResult:
    """Clean the cloud of the run whose exported model is ``rec`` into ``points3D.ply``; it starts
    from the dense stage's ``dense/points.ply``, or in a run without one from the exported cloud,
    kept unfiltered as ``points3D.raw.ply``.

    ``masks``: a folder of ``<image name>.png``, ``auto`` (``masks.geometric_masks``, written to
    ``masks_auto/``), ``none``, or None for the run's own ``masks/`` when it has one. Reused when
    the export, the masks and the parameters are unchanged.
    """
    folder = clean_mask_folder(run, masks)
    params = {"config": cfg, "masks": masks, "files": _fingerprint(folder) if folder is not None and folder.is_dir() else None}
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
        mask_dict, auto = _auto_masks(run, rec, cloud, progress)
    elif folder is not None and (masks is not None or folder.is_dir()):  # the run's own masks/ are optional
        mask_dict, missing = load_masks(rec, folder)
        if not mask_dict:
            raise WildsplatError(f"{folder} has no mask named <image name>.png for any image of the model")
    if missing:
        log.warning("no mask for %d image(s), they do not vote: %s", len(missing), ", ".join(missing))
    result = clean_cloud(cloud, rec, mask_dict, cfg, progress)
    with run.writing(run.ply, run.sparse / "points3D.ply"):
        write_init_cloud(run.root, result.cloud)
    run.mark_done("clean", params, after)
    run.update_summary(
        parameters={"clean": {**cfg.__dict__, "masks": masks or "run masks/"}},
        clean={"counts": result.counts, "images_without_mask": missing, "auto_masks": auto or None},
        timings={f"clean.{k}": v for k, v in result.timings.items()},
    )
    return result


def stage_train(
    run: RunFolder,
    cfg: TrainConfig,
    after: str | None = None,
    progress: bool = True,
    resume: bool = False,
    mesh: MeshConfig | None = None,
) -> TrainResult | None:
    """Splats in ``splats/`` (``splat.train.train``); None when the stage is reused (the cloud
    stage ``after`` and the settings unchanged; ``after`` defaults to the run's last cloud stage).
    An interrupted training with the same inputs and settings continues from its checkpoint, as
    does ``resume`` (with the checkpoint's own settings)."""
    from wildsplat.splat.train import train  # PyTorch and numba load only for training

    inputs = [
        after or next((s for s in ("clean", "dense", "export") if run.finished(s)), "export"),
        *(["masks"] if run.masks.is_dir() else []),
    ]

    def key(c: TrainConfig) -> dict[str, Any]:  # threads and device do not change the result
        return {"config": replace(c, threads=-1, device="auto"), "masks": run.masks.is_dir(), "mesh": mesh}

    outputs = [run.splats / "point_cloud.ply"]
    if not resume and run.is_done("train", key(cfg), outputs, inputs):
        log.info("train: reusing the finished stage")
        return None
    resume = resume or run.is_done("train.started", key(cfg), [run.splats / "checkpoint.pt"], inputs)
    if not resume:
        run.mark_done("train.started", key(cfg), inputs)
    result = train(run.root, cfg, resume=resume, progress=progress, mesh=mesh)
    run.mark_done("train", key(result.config or cfg), inputs)
    run.update_summary(
        train=result.metrics, timings={f"train.{k}": v for k, v in result.timings.items()}, parameters={"train": result.config}
    )
    return result


def evaluate(run: RunFolder | None, est: Reconstruction, reference: ReferenceSpec) -> dict[str, Any]:
    """Pose metrics against the reference and reprojection statistics, stored in the summary of
    ``run`` (when given)."""
    ref = reference.load()
    metrics = {"poses": pose_metrics(est, ref).as_dict(), "reprojection": reprojection_stats(est.reprojection_errors())}
    if run is not None:
        run.update_summary(metrics=metrics, reference=reference.to_json())
    return metrics


def write_run_report(run: RunFolder, est: Reconstruction) -> None:
    """(Re)write the report, with the reference that ``evaluate`` recorded, if any."""
    summary = run.summary()
    evaluated = "reference" in summary and summary.get("metrics", {}).get("poses")
    ref = ReferenceSpec.from_json(summary["reference"]).load() if evaluated else None
    with run.writing(*(run.root / name for name in REPORT_OUTPUTS)):
        write_report(run.root, summary, est, ref)


class _Recorder(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


@contextmanager
def recording_warnings(run: RunFolder, stage: str, every_run: bool = False) -> Iterator[None]:
    """Keep the warnings logged while ``stage`` runs in ``summary.json`` (``warnings.<stage>``), for the
    report; a stage that was reused keeps those of the run that made it. ``every_run``: a step that
    runs every time (the evaluation), whose warnings are always those of this run."""
    recorder = _Recorder()
    logger = logging.getLogger("wildsplat")
    before = run.stamp(stage)
    logger.addHandler(recorder)
    try:
        yield
    finally:
        logger.removeHandler(recorder)
    if every_run or run.stamp(stage) != before:
        run.update_summary(warnings={stage: recorder.messages})


def run_pipeline(
    input_path: Path,
    out: Path,
    cfg: RunConfig = RunConfig(),
    reference: ReferenceSpec | None = None,
    masks: Path | None = None,
    progress: bool = True,
    force: bool = False,
    command: str = "run",
) -> dict[str, Any]:
    """Run the stages up to ``cfg.until`` on ``input_path`` into the run folder ``out``; returns
    summary.json. ``masks``: a folder of object masks (``<image name>.png``) for the stages
    after the cameras. ``force``: replace the outputs of a run folder that holds a run of another
    input; ``command`` is recorded in the summary."""
    with _open_pipeline(input_path, out, reference, masks, force, cfg.cameras.poses) as run:
        log.info("plan: %s", cfg.plan(masks is not None, reference is not None))
        run.update_summary(input=str(input_path), command=command, until=cfg.until)
        with recording_warnings(run, "ingest"):
            ingested = stage_ingest(run, input_path, cfg.ingest.with_masks(masks is not None), progress)
        if masks is not None:
            with recording_warnings(run, "masks"):
                stage_masks(run, masks, ingested)
        with recording_warnings(run, "cameras"):
            turntable = cfg.turntable if cfg.clean_masks == "auto" and masks is None else None
            rec = stage_cameras(run, ingested, cfg.cameras, progress, turntable)
        ideal = rec
        if cfg.runs("export"):
            with recording_warnings(run, "export"):
                ideal = stage_export(run, rec, cfg.export, progress)
        cloud_stage = "export"
        if cfg.runs("dense"):
            with recording_warnings(run, "dense"):
                if cfg.hybrid is not None:
                    ideal = stage_hybrid(run, ideal, cfg.hybrid, cfg.dense, cfg.cameras.pointmap, progress)
                    cloud_stage = "dense"
                elif stage_dense(run, ideal, cfg.dense, progress) is not None:
                    cloud_stage = "dense"
        if cfg.runs("clean"):
            with recording_warnings(run, "clean"):
                result = stage_clean(run, ideal, cfg.clean, cfg.clean_masks, progress)
            run.update_summary(counts={"points_cleaned": len(result.cloud)})
            cloud_stage = "clean"
        if cfg.runs("train"):
            with recording_warnings(run, "train"):
                stage_train(run, cfg.train, cloud_stage, progress)
        if reference is not None:
            with recording_warnings(run, "evaluation", every_run=True):
                try:
                    evaluate(run, ideal, reference)
                    run.update_summary(evaluation={"skipped": None})
                except WildsplatError as exc:  # the reference was read at the start: what fails is the model's overlap
                    log.warning("no pose metrics against the reference: %s", exc)
                    run.update_summary(evaluation={"skipped": str(exc)}, metrics={"poses": None})
        write_run_report(run, ideal)
        return run.summary()


def load_run_model(path: Path) -> Reconstruction:
    """The exported model of a run folder, or a COLMAP model folder given directly."""
    folder = find_model(path)
    if folder is None:
        raise WildsplatError(f"{path} holds no sparse/0 model: run 'wildsplat run' or 'wildsplat sfm' first")
    return read_model(folder)
