"""The main job: images or a video in, trained splats with metrics and a report out.

    ingest -> cameras -> export -> dense -> clean -> train -> evaluate -> report

Each stage is a function over a ``RunFolder`` (the cameras stage in ``pipeline_cameras``, the
masks, dense, hybrid and clean stages in ``pipeline_clouds``); a stage that finished before with
the same parameters and the same inputs (the stamps of the stages it reads) is reused, so a
rerun after a failure, an interruption or a change of a late setting redoes only what changed
and what follows it. ``export`` writes the splat-ready folder (undistorted ``images/``, ``sparse/0``)
that the dense stereo and the training read.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from wildsplat.cameras import CamerasConfig
from wildsplat.clean import CleanConfig
from wildsplat.dense import DenseConfig
from wildsplat.errors import WildsplatError
from wildsplat.export import ExportConfig, export
from wildsplat.hybrid import HybridConfig
from wildsplat.ingest import IngestConfig, IngestResult, ingest, load_ingest
from wildsplat.io.colmap import find_model, read_model
from wildsplat.io.reference import ReferenceSpec
from wildsplat.masks import TurntableConfig
from wildsplat.metrics import pose_metrics, reprojection_stats
from wildsplat.pipeline_cameras import stage_cameras
from wildsplat.pipeline_clouds import stage_clean, stage_dense, stage_hybrid, stage_masks
from wildsplat.reconstruction import Reconstruction
from wildsplat.report import write_report
from wildsplat.runfolder import RunFolder, input_fingerprint, open_run
from wildsplat.splat.config import PRESETS, TrainConfig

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
    """Frames from a video, working images, larger copies for the features, EXIF focals."""
    cameras: CamerasConfig = field(default_factory=CamerasConfig)
    """The camera method and each method's settings."""
    export: ExportConfig = field(default_factory=ExportConfig)
    """The splat-ready folder: COLMAP binary (and text), transforms.json, PLY."""
    dense: DenseConfig = field(default_factory=DenseConfig)
    """Multi-view stereo along the exported cameras."""
    clean: CleanConfig = field(default_factory=CleanConfig)
    """Mask filtering and outlier removal of the cloud the splats start from."""
    clean_masks: str | None = None
    """Masks of the cleaning: None (the run's masks/, when given), ``auto`` (from the geometry) or
    ``none``. ``auto`` without given masks also masks a turntable's object for the cameras."""
    turntable: TurntableConfig = field(default_factory=TurntableConfig)
    """How ``auto`` masks a turntable's object by its motion."""
    train: TrainConfig = PRESETS["cpu"]
    """Training settings; the CPU preset by default."""
    hybrid: HybridConfig | None = None
    """The hybrid method in place of the dense stage: points triangulated and stereo along the
    exported cameras, merged with the pointmap cloud (``hybrid.hybrid_cloud``)."""
    clean_workers: int = -1
    """Threads of the cleaning's neighbour queries, -1 for every core: ``--workers``, which the
    other stages take in their configs (``CleanConfig`` is the ``clean`` command's flags, which
    take ``--workers`` apart)."""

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


def stage_ingest(run: RunFolder, input_path: Path, cfg: IngestConfig, progress: bool = True) -> IngestResult:
    params = {"config": cfg, "input": str(input_path.resolve()), "files": input_fingerprint(input_path)}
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

    def key(c: TrainConfig) -> dict[str, Any]:  # the device does not change the result (nor threads: PLACEMENT_FIELDS)
        return {"config": replace(c, device="auto"), "masks": run.masks.is_dir(), "mesh": mesh}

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
                result = stage_clean(run, ideal, cfg.clean, cfg.clean_masks, progress, cfg.clean_workers)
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
