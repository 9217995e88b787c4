"""The main job: images or a video in, a splat-ready run folder with metrics and a report out.

    ingest -> cameras -> export -> evaluate -> report

Each stage is a function over a ``RunFolder``; a stage that finished before with the same
parameters is reused, so a rerun after a failure or a change of a late setting is cheap.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from wildsplat.clean import CleanConfig, CleanResult, Mask, auto_masks, clean_cloud, load_masks, write_masks
from wildsplat.errors import WildsplatError, check_range
from wildsplat.export import ExportConfig, export, write_init_cloud
from wildsplat.ingest import VIDEO_SUFFIXES, IngestConfig, IngestResult, ingest, load_ingest
from wildsplat.io.atomic import atomic_dir
from wildsplat.io.colmap import read_model, write_model
from wildsplat.io.ply import read_cloud, write_cloud
from wildsplat.io.reference import read_reference
from wildsplat.metrics import pose_metrics, reprojection_stats
from wildsplat.pointmap.pipeline import PointmapConfig, run_pointmaps
from wildsplat.reconstruction import Reconstruction
from wildsplat.report import write_report
from wildsplat.runfolder import RunFolder, open_run
from wildsplat.sfm.colmap import ColmapConfig, SolverResult, run_colmap
from wildsplat.sfm.features import read_image
from wildsplat.sfm.incremental import OwnSfmConfig, run_own

log = logging.getLogger(__name__)

Engine = Literal["own", "colmap", "colmap-global"]

REPORT_OUTPUTS = ("report.md", "report.html", "report")


@dataclass(frozen=True)
class ReferenceSpec:
    """Where the reference cameras are, for evaluation."""

    path: Path
    image_dir: Path | None = None
    """Images that a numbered reference (cameras.npz, poses_bounds.npy) refers to, in sorted order."""
    crop: tuple[float, float] = (0.0, 0.0)
    """For cameras.npz: left and top crop, in original pixels, applied before ``scale``."""
    scale: float = 1.0
    """For cameras.npz: resize factor from the original images to ``image_dir``'s."""

    def load(self) -> Reconstruction:
        return read_reference(self.path, self.image_dir, self.crop, self.scale)

    def __post_init__(self) -> None:
        check_range("reference_scale", self.scale, 0, low_open=True)
        check_range("reference_crop", min(self.crop), 0)

    def paths(self) -> list[Path | None]:
        return [self.path, self.image_dir]

    def to_json(self) -> dict[str, Any]:
        return {"path": str(self.path), "image_dir": None if self.image_dir is None else str(self.image_dir),
                "crop": list(self.crop), "scale": self.scale}  # fmt: skip

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> ReferenceSpec:
        image_dir = None if d["image_dir"] is None else Path(d["image_dir"])
        return cls(Path(d["path"]), image_dir, (float(d["crop"][0]), float(d["crop"][1])), float(d["scale"]))


@dataclass(frozen=True)
class RunConfig:
    engine: Engine = "colmap"
    """Camera solver: our own incremental SfM, COLMAP's incremental mapper, or its global mapper."""
    ingest: IngestConfig = field(default_factory=IngestConfig)
    colmap: ColmapConfig = field(default_factory=ColmapConfig)
    own: OwnSfmConfig = field(default_factory=OwnSfmConfig)
    export: ExportConfig = field(default_factory=ExportConfig)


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
        counts={"images_given": len(result.images) + len(result.skipped) + len(result.duplicates),
                "images_used": len(result.images)},
    )  # fmt: skip
    return result


def stage_cameras(run: RunFolder, ingested: IngestResult, cfg: RunConfig, progress: bool = True) -> Reconstruction:
    engine = cfg.engine
    solver_cfg: ColmapConfig | OwnSfmConfig
    if engine == "own":
        solver_cfg = cfg.own
    else:
        solver_cfg = replace(cfg.colmap, mapper="global" if engine == "colmap-global" else "incremental")
    params = {"engine": engine, "config": solver_cfg, "images": [i.name for i in ingested.images]}
    if run.is_done("cameras", params, [run.cameras / "images.bin"], after=["ingest"]):
        log.info("cameras: reusing the finished stage")
        return read_model(run.cameras)
    names = [i.name for i in ingested.images]
    sizes = {i.size for i in ingested.images}
    focal = ingested.focal_prior()
    result: SolverResult
    if isinstance(solver_cfg, OwnSfmConfig):
        video = Path(ingested.source).suffix.lower() in VIDEO_SUFFIXES
        result = run_own(run.input, names, solver_cfg, focal, video, progress)
    else:
        result = run_colmap(run.input, names, solver_cfg, focal, next(iter(sizes)) if len(sizes) == 1 else None)
    rec = result.reconstruction
    with run.writing(run.cameras):
        write_model(rec, run.cameras)
    run.mark_done("cameras", params, after=["ingest"])
    errors = rec.reprojection_errors()
    run.update_summary(
        timings={f"cameras.{k}": v for k, v in result.timings.items()},
        parameters={"cameras": {"engine": engine, "config": solver_cfg}},
        unregistered=result.unregistered,
        cameras=result.details,
        counts={"images_registered": len(rec.images), "sparse_points": len(rec.points3D),
                "mean_track_length": rec.mean_track_length()},
        metrics={"reprojection": reprojection_stats(errors)},
    )  # fmt: skip
    if result.unregistered:
        log.warning("%d image(s) not registered: %s", len(result.unregistered), ", ".join(result.unregistered))
    _hint_if_poor(run, len(rec.images), len(names), engine)
    return rec


ALTERNATIVES = {
    "colmap": "--engine own (our SfM) or --engine colmap-global",
    "colmap-global": "--engine own (our SfM)",
    "own": "--engine colmap-global, or --features asift",
    "pointmap": "--graph complete, or 'wildsplat sfm --engine own'",
}


def _hint_if_poor(run: RunFolder, registered: int, used: int, engine: str) -> None:
    """Fewer than 80% of the images posed: say so, and what to try, in the log and the summary."""
    hints = []
    if registered < 0.8 * used:
        others = ALTERNATIVES[engine] + ("" if engine == "pointmap" else ", or 'wildsplat pointmap' for few or sparse views")
        hints.append(f"only {registered} of {used} images registered ({100 * registered / used:.0f}%): try {others}; "
                     f"photos that overlap more (each part of the object in 3 or more) help every method")  # fmt: skip
        log.warning("%s", hints[0])
    run.update_summary(hints=hints)


def stage_pointmaps(run: RunFolder, ingested: IngestResult, cfg: PointmapConfig, progress: bool = True) -> Reconstruction:
    """Cameras and the dense cloud by pointmaps + global alignment, in ``cameras/`` (the cloud as
    ``cameras/dense.ply``)."""
    names = [i.name for i in ingested.images]
    params = {"engine": "pointmap", "config": cfg, "images": names}
    dense_path = run.cameras / "dense.ply"
    if run.is_done("cameras", params, [run.cameras / "images.bin", dense_path], after=["ingest"]):
        log.info("pointmaps: reusing the finished stage")
        rec = read_model(run.cameras)
        rec.dense = read_cloud(dense_path)
        return rec
    images = [read_image(run.input / n) for n in names]
    result = run_pointmaps(images, names, cfg, ingested.focal_prior(), progress)
    rec = result.reconstruction
    assert rec.dense is not None
    with run.writing(run.cameras), atomic_dir(run.cameras) as tmp:
        write_model(rec, tmp)
        write_cloud(tmp / "dense.ply", rec.dense)
    run.mark_done("cameras", params, after=["ingest"])
    run.update_summary(
        timings={f"cameras.{k}": v for k, v in result.timings.items()},
        parameters={"cameras": {"engine": "pointmap", "config": cfg}},
        unregistered=result.unconnected,
        cameras={**result.details, "dropped_pairs": result.dropped},
        counts=result.counts,
    )
    _hint_if_poor(run, len(rec.images), len(names), "pointmap")
    return rec


def run_pointmap_pipeline(
    input_path: Path,
    out: Path,
    cfg: PointmapConfig | None = None,
    ingest_cfg: IngestConfig | None = None,
    reference: ReferenceSpec | None = None,
    masks: Path | None = None,
    clean: CleanConfig | None = None,
    progress: bool = True,
    force: bool = False,
) -> dict[str, Any]:
    """Method 2: ingest -> pointmaps + global alignment -> export -> clean (when ``clean`` is
    given) -> evaluate -> report. ``cfg`` and ``ingest_cfg`` default to their defaults."""
    cfg = cfg or PointmapConfig()
    with _open_pipeline(input_path, out, reference, masks, force) as run:
        run.update_summary(input=str(input_path), command="pointmap")
        ingested = stage_ingest(run, input_path, ingest_cfg or IngestConfig(), progress)
        rec = stage_pointmaps(run, ingested, cfg, progress)
        if masks is not None:
            stage_masks(run, masks, rec)
        ideal = stage_export(run, rec, ExportConfig(), progress)
        if clean is not None:
            result = stage_clean(run, ideal, clean)
            run.update_summary(counts={"points_cleaned": len(result.cloud)})
        if reference is not None:
            evaluate(run, ideal, reference)
        write_run_report(run, ideal)
        return run.summary()


@contextmanager
def _open_pipeline(
    input_path: Path, out: Path, reference: ReferenceSpec | None, masks: Path | None, force: bool
) -> Iterator[RunFolder]:
    """The run folder of a pipeline, opened after the input, the masks and the reference are
    known to exist and to lie where no output goes."""
    if not input_path.exists():
        raise WildsplatError(f"input {input_path} does not exist")
    if masks is not None and not masks.is_dir():
        raise WildsplatError(f"mask folder {masks} does not exist")
    if reference is not None:
        for path in reference.paths():
            if path is not None and not path.exists():
                raise WildsplatError(f"reference {path} does not exist")
    inputs = [input_path, masks, *(reference.paths() if reference else [])]
    with open_run(out, inputs, source=input_path, force=force) as run:
        yield run


def stage_masks(run: RunFolder, masks: Path, rec: Reconstruction) -> None:
    """Copy ``masks/<image name>.png`` as 0/255 at working resolution (nearest neighbour)."""
    params = {"masks": str(masks.resolve()), "files": _fingerprint(masks)}
    if run.is_done("masks", params, [run.masks], after=["cameras"]):
        log.info("masks: reusing the finished stage")
        return
    loaded, missing = load_masks(rec, masks)
    with run.writing(run.masks), atomic_dir(run.masks) as tmp:
        write_masks(loaded, rec, tmp)
    run.mark_done("masks", params, after=["cameras"])
    if missing:
        log.warning("no mask for %d image(s): %s", len(missing), ", ".join(missing))


def export_outputs(run: RunFolder) -> list[Path]:
    """What an export writes into a run folder."""
    return [run.images, run.sparse, run.ply, run.raw_ply, run.transforms]


def stage_export(
    run: RunFolder, rec: Reconstruction, cfg: ExportConfig, progress: bool = True, reuse: bool = True
) -> Reconstruction:
    """The splat-ready model and folders (``images/``, ``sparse/0``, ``points3D.ply``,
    ``transforms.json``); reused when the cameras and the parameters are unchanged, unless not
    ``reuse`` (``wildsplat export`` always writes)."""
    params = {"config": cfg, "masks": run.masks.is_dir()}
    after = ["cameras", *(["masks"] if run.masks.is_dir() else [])]
    if reuse and run.is_done("export", params, [run.sparse / "images.bin", run.ply, run.transforms, run.images], after):
        log.info("export: reusing the finished stage")
        ideal = read_model(run.sparse)
        ideal.dense = rec.dense
        return ideal
    t0 = time.perf_counter()
    with run.writing(*export_outputs(run)):
        ideal = export(rec, run.input, run.root, cfg, run.masks if run.masks.is_dir() else None, progress)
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
        masks = run.masks if run.masks.is_dir() else None
        if out is None or out.resolve() == run.root.resolve():
            return stage_export(run, rec, cfg, progress, reuse=False)
        with open_run(out, [image_dir, masks, source]) as target, target.writing(*export_outputs(target)):
            return export(rec, image_dir, target.root, cfg, masks, progress)


def clean_mask_folder(run: RunFolder, masks: str | None) -> Path | None:
    """The folder ``stage_clean`` reads masks from for its ``masks`` argument: the given folder,
    the run's own ``masks/`` for None, no folder for ``auto`` and ``none``."""
    if masks in ("auto", "none"):
        return None
    return run.masks if masks is None else Path(masks)


def stage_clean(run: RunFolder, rec: Reconstruction, cfg: CleanConfig, masks: str | None = None) -> CleanResult:
    """Clean the cloud of the run whose exported model is ``rec``, in place; the unfiltered cloud
    stays as ``points3D.raw.ply``.

    ``masks``: a folder of ``<image name>.png``, ``auto`` (GrabCut, written to ``masks_auto/``),
    ``none``, or None for the run's own ``masks/`` when it has one. Reused when the export, the
    masks and the parameters are unchanged.
    """
    folder = clean_mask_folder(run, masks)
    params = {"config": cfg, "masks": masks, "files": _fingerprint(folder) if folder is not None and folder.is_dir() else None}
    after = ["export", *(["masks"] if masks is None and run.masks.is_dir() else [])]
    if run.is_done("clean", params, [run.ply, run.raw_ply], after):
        log.info("clean: reusing the finished stage")
        return CleanResult(read_cloud(run.ply), run.summary().get("clean", {}).get("counts", {}))
    raw_path = run.raw_ply
    if not raw_path.exists():
        if not run.ply.exists():
            raise WildsplatError(f"{run.root} has no points3D.ply: run 'wildsplat run' or 'wildsplat sfm' first")
        with run.writing(raw_path):
            shutil.copy2(run.ply, raw_path)
    cloud = read_cloud(raw_path)
    mask_dict: dict[int, Mask] | None = None
    missing: list[str] = []
    if masks == "auto":
        mask_dict = auto_masks(rec, run.images)
        with run.writing(run.masks_auto), atomic_dir(run.masks_auto) as tmp:
            write_masks(mask_dict, rec, tmp)
    elif folder is not None and (masks is not None or folder.is_dir()):  # the run's own masks/ are optional
        mask_dict, missing = load_masks(rec, folder)
        if not mask_dict:
            raise WildsplatError(f"{folder} has no mask named <image name>.png for any image of the model")
    if missing:
        log.warning("no mask for %d image(s), they do not vote: %s", len(missing), ", ".join(missing))
    result = clean_cloud(cloud, rec, mask_dict, cfg)
    with run.writing(run.ply, run.sparse / "points3D.ply"):
        write_init_cloud(run.root, result.cloud)
    run.mark_done("clean", params, after)
    run.update_summary(
        parameters={"clean": {**cfg.__dict__, "masks": masks or "run masks/"}},
        clean={"counts": result.counts, "images_without_mask": missing},
        timings={f"clean.{k}": v for k, v in result.timings.items()},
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
    ref = ReferenceSpec.from_json(summary["reference"]).load() if "reference" in summary else None
    with run.writing(*(run.root / name for name in REPORT_OUTPUTS)):
        write_report(run.root, summary, est, ref)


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
    """Run every stage on ``input_path`` into the run folder ``out``; returns summary.json.
    ``force``: replace the outputs of a run folder that holds a run of another input; ``command``
    is recorded in the summary."""
    with _open_pipeline(input_path, out, reference, masks, force) as run:
        run.update_summary(input=str(input_path), command=command)
        ingested = stage_ingest(run, input_path, cfg.ingest, progress)
        rec = stage_cameras(run, ingested, cfg, progress)
        if masks is not None:
            stage_masks(run, masks, rec)
        ideal = stage_export(run, rec, cfg.export, progress)
        if reference is not None:
            evaluate(run, ideal, reference)
        write_run_report(run, ideal)
        return run.summary()


def load_run_model(path: Path) -> Reconstruction:
    """The exported model of a run folder, or a COLMAP model folder given directly."""
    for candidate in (path / "sparse" / "0", path):
        if (candidate / "images.bin").exists() or (candidate / "images.txt").exists():
            return read_model(candidate)
    raise WildsplatError(f"{path} holds no sparse/0 model: run 'wildsplat run' or 'wildsplat sfm' first")
