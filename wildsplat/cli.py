"""``wildsplat``: a thin command line over the Python API (tyro subcommands).

Over 400 lines: one function per command, whose signature and docstring are that command's
flags and their help (tyro reads them); the single-stage commands take their config dataclasses
whole (``cli_configs``), and the camera commands the flags that ``_run_config`` spreads over
every camera method's config (``CameraFlags``, read whole by ``run`` and ``sfm``).
"""

from __future__ import annotations

import errno
import functools
import inspect
import io
import json
import logging
import os
import re
import sys
from collections.abc import Callable
from contextlib import redirect_stderr
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import tyro

from wildsplat import interrupt
from wildsplat.bench import METHODS, BenchConfig, command_line, parse_views, run_bench
from wildsplat.bench_datasets import PROJECT_DATASETS, find_datasets
from wildsplat.bench_table import markdown
from wildsplat.cameras import CamerasConfig, Method, MethodChoice
from wildsplat.clean import CleanConfig, removal_table
from wildsplat.cli_configs import REGISTRY, RunTrainConfig, SfmFeatureConfig, recast
from wildsplat.dense import DenseConfig
from wildsplat.errors import WildsplatError, check_range
from wildsplat.executor import ExecutorConfig, ExecutorKind, check_executor
from wildsplat.export import ExportConfig
from wildsplat.hybrid import HybridConfig
from wildsplat.ingest import IngestConfig
from wildsplat.interrupt import cores
from wildsplat.io.reference import ReferenceSpec
from wildsplat.masks import TurntableConfig
from wildsplat.pipeline import (
    RunConfig,
    Stage,
    evaluate,
    export_run,
    load_run_model,
    recording_warnings,
    run_pipeline,
    stage_train,
    write_run_report,
)
from wildsplat.pipeline_clouds import clean_mask_folder, stage_clean, stage_dense
from wildsplat.pointmap import AlignConfig
from wildsplat.pointmap.pipeline import PointmapConfig, Source
from wildsplat.pointmap.refine import RefineConfig
from wildsplat.pointmap.stereo import StereoConfig
from wildsplat.report import summary_tables
from wildsplat.runfolder import RunFolder, library_versions, open_run
from wildsplat.sfm.features import FeatureConfig, MatchConfig
from wildsplat.sfm.mapper import MapperConfig
from wildsplat.sfm.own import OwnSfmConfig
from wildsplat.sfm.verify import VerifyConfig
from wildsplat.splat.config import PRESETS, TrainConfig
from wildsplat.splat.mesh import MeshConfig
from wildsplat.synthetic import SceneConfig, write_scene
from wildsplat.triangulate import TriangulateConfig
from wildsplat.view import ViewConfig

log = logging.getLogger("wildsplat")

Out = Annotated[Path, tyro.conf.arg(aliases=("-o",))]
Input = tyro.conf.Positional[Path]
Workers = Annotated[int, tyro.conf.arg(aliases=("--threads",))]
"""``--workers``; ``--threads``, its name before, keeps the commands in the docs' older tables working."""
Config = TypeVar("Config")
Flat = Annotated[Config, tyro.conf.arg(name="")]
"""A config whose fields are the command's own flags (``--lr-means``, not ``--cfg.lr-means``); its
nested configs keep their prefix (``--stereo.block-size``)."""


@dataclass(frozen=True)
class ReferenceFlags:
    """The reference cameras that ``run``, ``pointmap`` and ``hybrid`` evaluate their cameras against."""

    reference: Path | None = None
    """Reference cameras for evaluation (COLMAP folder, transforms.json, cameras.npz, poses_bounds.npy)."""
    reference_images: Path | None = None
    """Image folder that a numbered reference (cameras.npz, poses_bounds.npy) refers to."""
    reference_crop: tuple[float, float] = (0.0, 0.0)
    """For cameras.npz: LEFT TOP crop in original pixels."""
    reference_scale: float = 1.0
    """For cameras.npz: scale from original to reference_images."""

    def spec(self) -> ReferenceSpec | None:
        if self.reference is None:
            return None
        return ReferenceSpec(self.reference, self.reference_images, self.reference_crop, self.reference_scale)


def _workers(workers: int) -> int:
    """``--workers`` checked: -1 (every core) or a count, clamped to the cores with a warning
    (threads beyond them only take turns)."""
    if workers == 0 or workers < -1:
        raise WildsplatError(f"--workers must be -1 (every core) or a positive count, not {workers}")
    available = os.cpu_count() or 1
    if workers > available:
        log.warning("--workers %d is more than this machine's %d cores: %d workers", workers, available, available)
        return available
    return workers


CameraMode = Literal["single", "per-image"]
Features = Literal["auto", "sift", "asift", "orb"]


@dataclass(frozen=True)
class CameraFlags:
    """The flags of the images' intake and the camera stage that ``run`` and ``sfm`` share; the
    single-stage commands set the first few and leave the rest at their defaults."""

    max_size: int = 512
    """Long side of the working images (0 keeps the original size)."""
    fps: float = 2.0
    """Frames per second sampled from a video."""
    camera_model: str = "SIMPLE_RADIAL"
    """Camera model to estimate (own: SIMPLE_RADIAL or SIMPLE_PINHOLE)."""
    camera_mode: CameraMode = "single"
    """One camera for all images (one per image size; ours: per size, either way up, and lens), or one per image."""
    workers: Workers = -1
    """Parallel workers, -1 for every core (a count above the cores is clamped to them): the threads of
    every stage the command runs."""
    executor: ExecutorKind = "local"
    """Where the per-image and per-pair jobs run (our SfM's features, matching and verification, the stereo
    pairs, the plane sweep's depth maps): local (threads of this process) or ray (Ray tasks, the [distributed]
    extra: a cluster on this machine with --workers CPUs, or --ray-address)."""
    ray_address: str | None = None
    """The Ray cluster to join, HOST:PORT as 'ray start --head' prints it (its workers must see the run
    folder under the same path), or auto."""
    features: Features = "auto"
    """Local features of our SfM (auto: ASIFT up to 12 images, else SIFT)."""
    extraction: SfmFeatureConfig = field(default_factory=SfmFeatureConfig)
    """Our SfM's feature extraction beyond its kind (--features): where auto takes ASIFT, its tilts,
    the budget per image, SIFT's threshold."""
    feature_size: int | None = None
    """Long side of the copies our SfM (own, global, and auto's first try) detects features in, when
    above max_size (for example 1600: photos taken far apart often match only at a higher resolution; the
    keypoints are scaled to the working images). 0: the working images. Default: with --masks DIR, copies at
    twice max_size, which our incremental SfM detects in again when the working images register under 80%."""
    matching: MatchConfig = field(default_factory=MatchConfig)
    """Our SfM's matching (own, global, and auto's first try): which pairs, Lowe's ratio, the matcher."""
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    """Our SfM's geometric verification of the matches."""
    mapper: MapperConfig = field(default_factory=MapperConfig)
    """Our SfM's mapper (own, global, and auto's first try): the start, registration, triangulation and
    adjustment thresholds, the global engine's and the bundle adjustment's settings."""
    cameras: CamerasConfig = field(default_factory=CamerasConfig)
    """The camera stage: the pose check, auto's threshold, the masks' use, COLMAP's features."""
    ingest: IngestConfig = field(default_factory=IngestConfig)
    """The photos' and the video's intake beyond the working size and the frame rate."""


def _run_config(
    method: MethodChoice,
    flags: CameraFlags,
    colmap_text: bool = False,
    until: Stage = "export",
    pointmap: PointmapConfig | None = None,
    poses: Path | None = None,
    triangulate: TriangulateConfig | None = None,
    dense: DenseConfig = DenseConfig(),
) -> RunConfig:
    """The chain's config for a command's flags: each flag spread over every config that has it
    (one ``--camera-mode`` for COLMAP and our SfM, one ``--workers`` for every stage), over the
    configs given whole (``flags.cameras``: the camera stage's own settings)."""
    workers = _workers(flags.workers)
    executor = ExecutorConfig(flags.executor, flags.ray_address)
    check_executor(executor)
    pm = pointmap or PointmapConfig()
    if poses is not None and not poses.exists():
        raise WildsplatError(f"poses {poses} do not exist")
    camera_model, camera_mode, cameras = flags.camera_model, flags.camera_mode, flags.cameras
    if method in ("own", "global", "auto") and camera_model not in ("SIMPLE_RADIAL", "SIMPLE_PINHOLE"):
        raise WildsplatError(f"--method {method} (our SfM) estimates SIMPLE_RADIAL or SIMPLE_PINHOLE cameras, not {camera_model}")
    own_model: Literal["SIMPLE_RADIAL", "SIMPLE_PINHOLE"] = "SIMPLE_RADIAL"
    if camera_model == "SIMPLE_PINHOLE":
        own_model = "SIMPLE_PINHOLE"
    mapper = replace(flags.mapper, camera_mode=camera_mode, camera_model=own_model)
    camera_stage = replace(
        cameras,
        method=method,
        poses=poses,
        triangulate=replace(triangulate or TriangulateConfig(), num_threads=workers),
        colmap=replace(cameras.colmap, camera_model=camera_model, camera_mode=camera_mode, num_threads=workers),
        own=OwnSfmConfig(
            features=replace(recast(flags.extraction, FeatureConfig), kind=flags.features),
            matching=flags.matching,
            verify=flags.verify,
            mapper=mapper,
            num_threads=workers,
            executor=executor,
            larger_features="retry" if flags.feature_size is None else "first",
        ),
        pointmap=replace(
            pm, stereo=replace(pm.stereo, threads=cores(workers), executor=executor), align=replace(pm.align, threads=workers)
        ),
        check=replace(cameras.check, threads=workers),
    )
    ingest = replace(flags.ingest, max_size=flags.max_size, feature_size=flags.feature_size, fps=flags.fps)
    return RunConfig(
        until=until,
        ingest=ingest,
        cameras=camera_stage,
        export=ExportConfig(colmap_text=colmap_text),
        dense=_placed(dense, cores(workers), executor),
        clean_workers=workers,
    )


def _placed(cfg: DenseConfig, threads: int, executor: ExecutorConfig) -> DenseConfig:
    """The dense stage's config on ``threads`` threads, its jobs (and its stereo pairs') on ``executor``."""
    return replace(cfg, threads=threads, executor=executor, stereo=replace(cfg.stereo, threads=threads, executor=executor))


def _print_summary(summary: dict[str, object], out: Path) -> None:
    for name, _header, rows in summary_tables(summary):  # type: ignore[arg-type]
        print(f"\n{name}")
        for row in rows:
            print(f"  {row[0]:<45} {row[1]}")
    for hint in summary.get("hints", []):  # type: ignore[attr-defined]
        print(f"\nhint: {hint}")
    print(f"\nrun folder: {out}\nreport: {out / 'report.html'}")


DEMO_ITERATIONS = 500
DEMO_RESOLUTION = 256
"""The demo's training: long enough for a held-out PSNR above 25 dB, short enough for the whole
chain in a few minutes on two cores (docs/BENCHMARKS.md)."""


def demo(
    out: Out = Path("demo_run"), views: int = 16, iterations: int = DEMO_ITERATIONS, workers: Workers = -1, quiet: bool = False
) -> None:
    """Render the synthetic ground-truth scene and run the whole chain on it (--method auto, dense stereo,
    cleaning with its masks, a short 3DGS training), then print the ATE and the held-out PSNR.

    Args:
        out: Run folder to write.
        views: Number of synthetic views on the orbit.
        iterations: Training iterations.
        workers: Parallel workers, -1 for every core (a count above the cores is clamped to them): the threads of
            every stage the command runs.
        quiet: No progress bars.
    """
    check_range("views", views, 3)
    with open_run(out) as run:
        scene_dir = out / "scene"
        cfg = SceneConfig(num_views=views)
        if (
            not (scene_dir / "scene.json").exists()
            or json.loads((scene_dir / "scene.json").read_text()).get("num_views") != views
        ):
            with run.writing(scene_dir):
                write_scene(scene_dir, cfg, progress=not quiet)
        reference = ReferenceSpec(scene_dir / "transforms.json")
        run_cfg = _run_config("auto", CameraFlags(workers=workers), until="train")
        train_cfg = replace(PRESETS["cpu"], iterations=iterations, resolution=DEMO_RESOLUTION, threads=_workers(workers))
        summary = run_pipeline(
            scene_dir / "images",
            out,
            replace(run_cfg, train=train_cfg),
            reference,
            scene_dir / "masks",
            progress=not quiet,
            command="demo",
        )
    _print_summary(summary, out)
    poses, test = summary["metrics"]["poses"], summary["train"]["test"]
    print(f"\ndemo: ATE {poses['ate_rmse_pct']:.3f}% of the trajectory diameter, held-out PSNR {test['psnr']:.2f} dB")


Preset = Literal["cpu", "quality"]
Model = Literal["3dgs", "2dgs"]


def _masks_option(masks: str | None) -> tuple[Path | None, str | None]:
    """``--masks DIR|auto|none`` as the mask folder of the run and the cleaning's masks."""
    if masks in ("auto", "none"):
        return None, masks
    return (None if masks is None else Path(masks)), None


RUN_TRAINING = recast(PRESETS["cpu"], RunTrainConfig)
"""``run``'s training without ``--preset``: the CPU preset, its default."""

RunMethod = Literal["auto", "own", "global", "colmap", "colmap-global", "pointmap", "hybrid"]


def run(
    input: Input,
    out: Out,
    method: RunMethod = "auto",
    until: Stage = "train",
    model: Model = "3dgs",
    preset: Preset = "cpu",
    iterations: int | None = None,
    masks: str | None = None,
    flags: Flat[CameraFlags] = CameraFlags(),
    dense: DenseConfig = DenseConfig(),
    clean: CleanConfig = CleanConfig(),
    train: RunTrainConfig = RUN_TRAINING,
    turntable: TurntableConfig = TurntableConfig(),
    reference: Flat[ReferenceFlags] = ReferenceFlags(),
    colmap_text: bool = False,
    force: bool = False,
    quiet: bool = False,
) -> None:
    """Photos or a video in; cameras, a dense clean cloud, trained splats and a report out.

    Stages: ingest, cameras, export (a splat-ready folder), dense, clean, train; then the evaluation
    and the report. A rerun reuses every stage whose inputs and settings are unchanged.

    Args:
        input: A folder of images or a video file.
        out: Run folder to write (reruns reuse finished stages).
        method: Camera method. auto: our SfM first; COLMAP's global mapper and the pointmap pipeline when
            ours registers under 80% of the images, fails the pose check, or passes it on too few photo pairs
            to be conclusive (then a model counts the images on which another method's model agrees with it;
            the model with the most images vouched for is kept). global: our global SfM (rotation averaging and
            positioning of every image at once, then bundle adjustment). hybrid: the pointmap pipeline's cameras, then
            points triangulated and stereo along them, merged with its cloud by ICP (see 'wildsplat hybrid').
        until: The last stage to run.
        model: 3dgs: Gaussians (Kerbl et al. 2023); 2dgs: surfels (Huang et al. 2024).
        preset: cpu: 3,000 iterations at long side 256 with at most 200k Gaussians (fox's 50 photos: 3DGS
            in 5.2 min on a 2-core machine); quality: the papers' 30,000 at the run's resolution.
            --iterations and the --train.* flags given with it override it.
        iterations: Training steps, one view each; the schedule is scaled to them (default: the preset's).
        masks: Object masks: a folder of <image name>.png, auto (drawn from the cameras and the cloud, for the cleaning), or none.
        dense: The dense stage (as 'wildsplat dense').
        clean: The cleaning (as 'wildsplat clean').
        train: The training (as 'wildsplat train'), from --preset's settings ('--preset quality --help' shows them).
        turntable: With --masks auto: how a turntable's object is masked by its motion, when the first model's pose
            check finds two rigid motions.
        colmap_text: Also write sparse/0 as text.
        force: Replace the outputs of a run folder that holds a run of another input.
        quiet: No progress bars.
    """
    solver: MethodChoice = "pointmap" if method == "hybrid" else method
    cfg = _run_config(solver, flags, colmap_text, until, dense=dense)
    if method == "hybrid":
        cfg = replace(cfg, hybrid=HybridConfig(triangulate=cfg.cameras.triangulate))
    mask_dir, clean_masks = _masks_option(masks)
    del preset  # main chose train's defaults by it before tyro read the flags given with it
    train_cfg = replace(recast(train, TrainConfig), model=model, threads=flags.workers)
    if iterations is not None:
        train_cfg = replace(train_cfg, iterations=iterations)
    cfg = replace(cfg, clean=clean, clean_masks=clean_masks, train=train_cfg, turntable=turntable)
    ref = reference.spec()
    summary = run_pipeline(input, out, cfg, ref, mask_dir, progress=not quiet, force=force)
    _print_summary(summary, out)


def sfm(
    input: Input,
    out: Out,
    method: Method = "own",
    flags: Flat[CameraFlags] = CameraFlags(),
    masks: Path | None = None,
    force: bool = False,
    quiet: bool = False,
) -> None:
    """The camera stage alone: cameras and a sparse cloud from images or a video, exported as a run
    folder ('wildsplat run --until export' with one method).

    Args:
        input: A folder of images or a video file.
        out: Run folder to write.
        method: Camera solver: our own incremental (own) or global (global) SfM, COLMAP (incremental / global)
            through pycolmap, or the pointmap pipeline.
        masks: Folder of object masks named <image name>.png or <image stem>.png (a model that fails the pose
            check is solved again with features inside them).
        force: Replace the outputs of a run folder that holds a run of another input.
        quiet: No progress bars.
    """
    cfg = _run_config(method, flags)
    summary = run_pipeline(input, out, cfg, masks=masks, progress=not quiet, force=force, command="sfm")
    _print_summary(summary, out)


def pointmap(
    input: Input,
    out: Out,
    source: Source = "stereo",
    checkpoint: str | None = None,
    graph: str = "auto",
    focal: float | None = None,
    align_size: int = 128,
    iterations: int = 300,
    min_confidence: float | None = None,
    device: str = "auto",
    precision: Literal["auto", "float32", "bfloat16"] = "auto",
    max_size: int = 512,
    fps: float = 2.0,
    refine: bool = True,
    refinement: RefineConfig = RefineConfig(),
    clean: bool = True,
    align: AlignConfig = AlignConfig(),
    stereo: StereoConfig = StereoConfig(),
    masks: Path | None = None,
    reference: Flat[ReferenceFlags] = ReferenceFlags(),
    workers: Workers = -1,
    executor: ExecutorKind = "local",
    ray_address: str | None = None,
    force: bool = False,
    quiet: bool = False,
) -> None:
    """The camera stage by pointmaps + global alignment (DUSt3R-style, no SfM): cameras and a dense
    cloud, exported and cleaned ('wildsplat run --method pointmap --until clean' with its options).

    Args:
        input: A folder of images (one size) or a video file.
        out: Run folder to write (reruns reuse finished stages).
        source: stereo (offline dense stereo) or dust3r (the network; needs --checkpoint).
        checkpoint: DUSt3R weights: a .pth file, a Hugging Face folder, or (online) a hub id (default:
            $WILDSPLAT_DUST3R_CHECKPOINT).
        graph: Pair graph: auto (complete up to 20 images, then matches-5, or swin-5 with dust3r), complete, swin-K,
            logwin-K, oneref[-R], or matches-K (stereo: each image with the K it shares the most verified matches
            with; for videos and larger sets).
        focal: Known focal length in pixels of the working images, for the pointmap pipeline (default: EXIF, else
            estimated).
        align_size: Long side of the grid the global alignment runs on.
        iterations: Global alignment iterations (cosine schedule).
        min_confidence: Confidence a pixel needs to enter the dense cloud (default: 0 stereo, 3 dust3r).
        device: DUSt3R device: auto, cpu, cuda.
        precision: DUSt3R arithmetic (auto: bfloat16 where the hardware has it).
        max_size: Long side of the working images (0 keeps the original size).
        fps: Frames per second sampled from a video.
        refine: Stereo: bundle adjustment of the aligned poses on the matches, then a second stereo pass and
            alignment along them (--no-refine keeps the aligned poses).
        refinement: That bundle adjustment's rounds and what it keeps.
        clean: Statistical outlier removal (and mask filtering) of the dense cloud (--no-clean skips it).
        align: The global alignment's optimiser (its iterations are --iterations, its focal --focal).
        stereo: The stereo source's pairs: features, matching, verification and semi-global block matching.
        masks: Folder of object masks named <image name>.png or <image stem>.png (the cleaning and the training use them).
        workers: Parallel workers, -1 for every core (a count above the cores is clamped to them): the threads of
            every stage the command runs.
        executor: Where the per-image and per-pair jobs run (features, matches, stereo pairs, depth maps): local
            (threads of this process) or ray (Ray tasks, the [distributed] extra; the same results).
        ray_address: The Ray cluster to join, HOST:PORT as 'ray start --head' prints it, or auto.
        force: Replace the outputs of a run folder that holds a run of another input.
        quiet: No progress bars.
    """
    if source == "dust3r":  # before any work: the weights are the one thing we cannot make
        from wildsplat.pointmap.dust3r_checkpoint import resolve_checkpoint

        checkpoint = str(resolve_checkpoint(checkpoint))
    workers = _workers(workers)
    cfg = PointmapConfig(
        source=source,
        graph=graph,
        align=replace(align, iterations=iterations),
        stereo=stereo,
        align_size=align_size,
        min_confidence=min_confidence,
        checkpoint=checkpoint,
        device=device,
        precision=precision,
        focal=focal,
        refine=replace(refinement, enabled=refine),
    )
    ref = reference.spec()
    flags = CameraFlags(max_size=max_size, fps=fps, workers=workers, executor=executor, ray_address=ray_address)
    run_cfg = _run_config("pointmap", flags, until="clean" if clean else "export", pointmap=cfg)
    summary = run_pipeline(input, out, run_cfg, ref, masks, progress=not quiet, force=force, command="pointmap")
    _print_summary(summary, out)


def hybrid(
    input: Input,
    out: Out,
    poses: str = "pointmap",
    cfg: Flat[HybridConfig] = HybridConfig(),
    focal: float | None = None,
    until: Stage = "clean",
    masks: Path | None = None,
    max_size: int = 512,
    fps: float = 2.0,
    reference: Flat[ReferenceFlags] = ReferenceFlags(),
    workers: Workers = -1,
    force: bool = False,
    quiet: bool = False,
) -> None:
    """The hybrid method: cameras from the pointmap pipeline (or our SfM, or a given model), then points
    triangulated and multi-view stereo along them, merged with the pointmap cloud by ICP; when it breaks (too few
    points, or stereo views that disagree), the pointmap cloud alone ('wildsplat run --method hybrid --until
    clean' with its options).

    Args:
        input: A folder of images (one size) or a video file.
        out: Run folder to write (reruns reuse finished stages).
        poses: pointmap, own (our SfM), or a COLMAP model folder or run folder (its sparse/0) that poses the input
            images (for a run folder: its images/).
        focal: Known focal length in pixels of the working images, for the pointmap pipeline (default: EXIF, else
            estimated).
        until: The last stage to run.
        masks: Folder of object masks named <image name>.png or <image stem>.png.
        max_size: Long side of the working images (0 keeps the original size).
        fps: Frames per second sampled from a video.
        workers: Parallel workers, -1 for every core (a count above the cores is clamped to them): the threads of
            every stage the command runs.
        force: Replace the outputs of a run folder that holds a run of another input.
        quiet: No progress bars.
    """
    method: MethodChoice = poses if poses in ("pointmap", "own") else "given"  # type: ignore[assignment]
    run_cfg = _run_config(
        method,
        CameraFlags(max_size=max_size, fps=fps, workers=workers),
        until=until,
        pointmap=PointmapConfig(focal=focal),
        poses=None if method != "given" else Path(poses),
        triangulate=cfg.triangulate,
    )
    run_cfg = replace(run_cfg, hybrid=replace(cfg, triangulate=run_cfg.cameras.triangulate))
    ref = reference.spec()
    summary = run_pipeline(input, out, run_cfg, ref, masks, progress=not quiet, force=force, command="hybrid")
    _print_summary(summary, out)


def triangulate(
    input: Input,
    poses: Path,
    out: Out,
    cfg: Flat[TriangulateConfig] = TriangulateConfig(),
    max_size: int = 512,
    workers: Workers = -1,
    colmap_text: bool = False,
    force: bool = False,
    quiet: bool = False,
) -> None:
    """A sparse model from known poses (a phone's AR session, a robot, a calibrated rig, another run): the
    images' features matched and triangulated at the poses of a COLMAP model, checked against the photos
    and exported as a run folder ('wildsplat run --until export' with the given poses).

    Args:
        input: A folder of images (matched to the model's images by file name).
        poses: COLMAP model folder (cameras, images; points are ignored) or run folder (its sparse/0); its cameras are
            scaled to the working images.
        out: Run folder to write.
        max_size: Long side of the working images (0 keeps the original size).
        workers: Parallel workers, -1 for every core (a count above the cores is clamped to them): the threads of
            every stage the command runs.
        colmap_text: Also write sparse/0 as text.
        force: Replace the outputs of a run folder that holds a run of another input.
        quiet: No progress bars.
    """
    flags = CameraFlags(max_size=max_size, workers=workers)
    run_cfg = _run_config("given", flags, colmap_text, poses=poses, triangulate=cfg)
    summary = run_pipeline(input, out, run_cfg, progress=not quiet, force=force, command="triangulate")
    _print_summary(summary, out)


def eval(
    run_dir: Input,
    reference: Path,
    reference_images: Path | None = None,
    reference_crop: tuple[float, float] = (0.0, 0.0),
    reference_scale: float = 1.0,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
) -> None:
    """Compare the cameras of a run folder (or a COLMAP model folder) with reference cameras.

    Args:
        run_dir: Run folder, or a COLMAP model folder.
        reference: Reference cameras for evaluation (COLMAP folder, transforms.json, cameras.npz, poses_bounds.npy).
        reference_images: Image folder that a numbered reference (cameras.npz, poses_bounds.npy) refers to.
        reference_crop: For cameras.npz: LEFT TOP crop in original pixels.
        reference_scale: For cameras.npz: scale from original to reference_images.
        json_output: Print the metrics as JSON.
    """
    spec = ReferenceSpec(reference, reference_images, reference_crop, reference_scale)
    est = load_run_model(run_dir)
    if RunFolder(run_dir).is_run_folder:  # the metrics join its summary; a plain COLMAP folder is only read
        with open_run(run_dir, spec.paths(), existing=True) as run:
            metrics = evaluate(run, est, spec)
    else:
        metrics = evaluate(None, est, spec)
    if json_output:
        print(json.dumps(metrics, indent=2))
        return
    for name, _header, rows in summary_tables({"metrics": metrics}):
        print(name)
        for row in rows:
            print(f"  {row[0]:<45} {row[1]}")


def export_cmd(
    run_dir: Input,
    out: Annotated[Path | None, tyro.conf.arg(aliases=("-o",))] = None,
    colmap_text: bool = False,
    quiet: bool = False,
) -> None:
    """Write a run's cameras as COLMAP binary (and text), transforms.json and PLY.

    Args:
        run_dir: Run folder with a camera model (cameras/ or sparse/0).
        out: Folder to write (default: the run folder itself).
        colmap_text: Also write sparse/0 as text.
        quiet: No progress bars.
    """
    rec = export_run(run_dir, out, ExportConfig(colmap_text=colmap_text), not quiet)
    print(f"exported {len(rec.images)} cameras to {out or run_dir}")


def clean(run_dir: Input, cfg: Flat[CleanConfig] = CleanConfig(), masks: str | None = None, workers: Workers = -1) -> None:
    """Remove background and floaters from a run's point cloud (points3D.ply, in place).

    Args:
        run_dir: Run folder with sparse/0 and points3D.ply.
        masks: Mask folder (<image name>.png), 'auto' (drawn from the cameras and the cloud), 'none'; default: the run's.
        workers: Parallel workers, -1 for every core (a count above the cores is clamped to them): the threads of
            every stage the command runs.
    """
    mask_folder = clean_mask_folder(RunFolder(run_dir), masks)
    own = RunFolder(run_dir)
    if mask_folder is not None and mask_folder.resolve() in (own.masks.resolve(), own.masks_auto.resolve()):
        mask_folder = None  # the run's own masks/ or corrected masks_auto/: cleaning reads them and writes elsewhere
    with open_run(run_dir, [mask_folder], existing=True) as run:
        rec = load_run_model(run_dir)
        with recording_warnings(run, "clean"):
            result = stage_clean(run, rec, cfg, masks, workers=_workers(workers))
        write_run_report(run, rec)
    for stage, points, removed in removal_table(result.counts):
        print(f"  {stage:<14} {points:>10}  {removed:6.2f}% removed")


def dense(
    run_dir: Input,
    cfg: Flat[DenseConfig] = DenseConfig(),
    workers: Workers = -1,
    executor: ExecutorKind = "local",
    ray_address: str | None = None,
    quiet: bool = False,
) -> None:
    """Multi-view stereo along a run's exported cameras: a depth map per image (dense/depth/) and
    the fused cloud (dense/points.ply, also the splats' start points3D.ply). The run command's dense stage.

    Args:
        run_dir: Run folder with the exported model (sparse/0) and its images (images/).
        workers: Parallel workers, -1 for every core (a count above the cores is clamped to them): the threads of
            every stage the command runs.
        executor: Where the per-image and per-pair jobs run (features, matches, stereo pairs, depth maps): local
            (threads of this process) or ray (Ray tasks, the [distributed] extra; the same results).
        ray_address: The Ray cluster to join, HOST:PORT as 'ray start --head' prints it, or auto.
        quiet: No progress bars.
    """
    placement = ExecutorConfig(executor, ray_address)
    check_executor(placement)
    cfg = _placed(cfg, cores(_workers(workers)), placement)
    with open_run(run_dir, existing=True) as run:
        rec = load_run_model(run_dir)
        with recording_warnings(run, "dense"):
            cloud = stage_dense(run, rec, cfg, not quiet)
        write_run_report(run, rec)
    if cloud is None:
        raise WildsplatError(f"dense: {run.summary()['dense']['failed']}")
    print(f"dense: {len(cloud)} points in {run.dense_ply}")


def train(
    run_dir: Input,
    preset: Literal["none", "cpu", "quality"] = "none",
    cfg: Flat[TrainConfig] = TrainConfig(),
    mesh: bool = False,
    mesh_voxels: int = 512,
    tsdf: MeshConfig = MeshConfig(),
    resume: bool = False,
    workers: Workers = -1,
    quiet: bool = False,
) -> None:
    """Train Gaussian splats on a run folder (its undistorted cameras, images and points3D.ply).

    Writes splats/point_cloud.ply (3DGS layout: SuperSplat, nerfstudio, the 3DGS viewers; 2DGS: the
    2DGS layout, two scales), splats/renders/ (held-out views beside their renders, and for 2DGS
    their normals), splats/orbit.gif, splats/checkpoint.pt, and with --mesh splats/mesh.ply.

    Args:
        run_dir: Run folder written by 'wildsplat run' or 'wildsplat sfm' (then optionally 'clean').
        preset: The settings the other flags start from ('--preset cpu --help' shows them as the defaults). cpu: 3,000
            iterations at long side 256 with at most 200k Gaussians (fox's 50 photos: 3DGS in 5.2 min on a 2-core
            machine); quality: the papers' 30,000 at the run's resolution; none: as quality.
        mesh: 2dgs: fuse the rendered depths of the training views into a mesh (TSDF, needs wildsplat[mesh]).
        mesh_voxels: TSDF voxels across the fused depth range (twice the scene extent).
        tsdf: The depth fusion's range, truncation and the pieces it keeps.
        resume: Continue the run in splats/checkpoint.pt with its own settings (iterations, schedule, resolution,
            budgets); only --workers and --device apply.
        workers: Parallel workers, -1 for every core (a count above the cores is clamped to them): the threads of
            every stage the command runs.
        quiet: No progress bars.
    """
    del preset  # main chose cfg's defaults by it before tyro read the flags given with it
    cfg = replace(cfg, threads=_workers(workers))
    mesh_cfg = replace(tsdf, voxels=mesh_voxels)
    with open_run(run_dir, existing=True) as run:
        with recording_warnings(run, "train"):
            stage_train(run, cfg, None, not quiet, resume, mesh_cfg if mesh else None)
        if run.sparse.is_dir():
            write_run_report(run, load_run_model(run_dir))
        metrics = run.summary()["train"]
    test = metrics["test"]
    split = "held-out" if test["held_out"] else "training"
    print(f"{metrics['gaussians']} Gaussians, {split} PSNR {test['psnr']:.2f} dB, SSIM {test['ssim']:.4f}")
    print(f"splats: {run_dir / 'splats' / 'point_cloud.ply'}")
    if "mesh" in metrics:
        m = metrics["mesh"]
        print(f"mesh: {run_dir / 'splats' / 'mesh.ply'} ({m['vertices']} vertices, {m['faces']} triangles)")


def view(run_dir: Input, cfg: Flat[ViewConfig] = ViewConfig()) -> None:
    """Look at a run folder in the browser: its cameras with their photos, the sparse and dense clouds
    and the trained splats (viser; needs the 'view' extra: pip install -e '.[view]'). Serves until
    Ctrl-C; only reads the run folder.

    Args:
        run_dir: Run folder written by 'wildsplat run' (any stage finished).
    """
    from wildsplat.view import view as serve

    serve(run_dir, cfg)


def bench(
    datasets: tyro.conf.Positional[list[Path]],
    out: Out = Path("bench"),
    views: str = "3,5,10,all",
    methods: str = ",".join(METHODS),
    until: Literal["cameras", "dense"] = "dense",
    train: bool = False,
    timeout: float = BenchConfig.timeout,
    workers: Workers = -1,
    feature_size: int | None = None,
    config: Path | None = None,
) -> None:
    """Every camera method on every dataset and view count, side by side: images registered, pose
    check, ATE and rotation error against the reference, dense points, time per stage and peak
    memory, in OUT/bench.json and OUT/bench.md. One process per method run; a rerun reuses the
    finished cases.

    Args:
        datasets: Data roots holding the datasets of the configuration (../shared/data), or dataset folders
            (with a dataset.toml, or images/, a reference and masks/ as they are).
        out: Bench folder to write (runs/, cases/, bench.json, bench.md).
        views: View counts, evenly spaced in name order (all: every image).
        methods: Camera methods to compare (wildsplat run --method), comma-separated.
        until: The last stage of every run: cameras, or dense (the dense cloud's points).
        train: Also train (the CPU preset) and report the held-out PSNR and SSIM.
        timeout: Seconds one method run may take; a run stopped is a row with its time.
        workers: Parallel workers, -1 for every core (a count above the cores is clamped to them): for every run; 1
            makes COLMAP's mappers repeat their results exactly.
        feature_size: Long side of the copies our SfM (own, global, and auto's first try) detects features in, when
            above max_size (for example 1600: photos taken far apart often match only at a higher resolution; the
            keypoints are scaled to the working images). 0: the working images. Default: with --masks DIR, copies at
            twice max_size, which our incremental SfM detects in again when the working images register under 80%.
        config: Dataset descriptions (TOML); default: the project's benchmarks/datasets.toml.
    """
    cfg = BenchConfig(
        parse_views(views),
        tuple(m.strip() for m in methods.split(",") if m.strip()),
        "train" if train else until,
        timeout,
        workers,
        feature_size,
    )
    if config is None and PROJECT_DATASETS.exists():
        config = PROJECT_DATASETS
    found = find_datasets(datasets, config)
    report = run_bench(found, out, cfg, command_line(["bench", *sys.argv[2:]] if sys.argv[1:2] == ["bench"] else ["bench"]))
    print(markdown(report), end="")
    print(f"\nwildsplat: bench written to {out / 'bench.md'} and {out / 'bench.json'}")


COMMANDS: dict[str, Callable[..., None]] = {
    "run": run,
    "demo": demo,
    "sfm": sfm,
    "pointmap": pointmap,
    "hybrid": hybrid,
    "triangulate": triangulate,
    "dense": dense,
    "clean": clean,
    "train": train,
    "eval": eval,
    "export": export_cmd,
    "view": view,
    "bench": bench,
}


def _deferred(command: Callable[..., None], defaults: dict[str, object]) -> Callable[..., Callable[[], None]]:
    """``command`` with its call put off: tyro parses the arguments, ``main`` runs it after; its
    parameters named in ``defaults`` default to those values. Its docstring's paragraphs and
    ``Args:`` descriptions are joined into one line each, since tyro keeps the source's line
    breaks before a line that starts with other than a letter, mid-sentence."""

    def parse_only(*args: Any, **kwargs: Any) -> Callable[[], None]:
        return functools.partial(command, *args, **kwargs)

    functools.update_wrapper(parse_only, command)
    del parse_only.__wrapped__  # type: ignore[attr-defined]  # tyro would read the wrapped docstring
    signature = inspect.signature(command)
    parameters = [p.replace(default=defaults.get(name, p.default)) for name, p in signature.parameters.items()]
    parse_only.__signature__ = signature.replace(parameters=parameters)  # type: ignore[attr-defined]
    parse_only.__doc__ = re.sub(r"\n {12}(?=\S)|(?<=\S)\n {4}(?=\S)", " ", command.__doc__ or "")
    return parse_only


def preset_defaults(args: list[str]) -> dict[str, dict[str, object]]:
    """``train --preset NAME``: the preset's ``TrainConfig`` as the default of ``cfg`` (``run
    --preset NAME``: of ``train``). A preset is a config that the flags given with it override,
    so it is chosen before tyro fills in the values of the flags not given."""
    if args[:1] not in (["train"], ["run"]):
        return {}
    for i, arg in enumerate(args):
        name = (
            arg.partition("=")[2]
            if arg.startswith("--preset=")
            else args[i + 1]
            if arg == "--preset" and i + 1 < len(args)
            else None
        )
        if name in PRESETS:
            if args[0] == "run":
                return {"run": {"train": recast(PRESETS[name], RunTrainConfig)}}
            return {"train": {"cfg": PRESETS[name]}}
    return {}


def usage_error(text: str) -> str:
    """One line from tyro's boxed usage message (UTF-8 or ASCII boxes): its first sentence, the
    options it lists and where the help is."""
    sections: list[list[str]] = [[]]
    for raw in text.splitlines()[1:]:  # the first line is the box's title
        stripped = raw.strip()
        inner = raw.rstrip()[raw.index("│") + 1 : -1] if stripped.startswith("│") else raw.rstrip()
        if stripped and set(stripped) <= set("│╭╮╰╯─- "):  # a rule: the next section starts
            sections.append([])
        elif inner.strip():
            sections[-1].append(inner)
    body = next((section for section in sections if section), [])
    help_hint = next(
        (m.group(1) for ln in text.splitlines() if (m := re.search(r"(wildsplat[\w -]*--help)", ln))), "wildsplat --help"
    )
    if not body:
        return f"invalid arguments (see {help_hint})"
    indents = [len(b) - len(b.lstrip()) for b in body]
    listed = [b.strip() for b, indent in zip(body[1:], indents[1:], strict=True) if indent == min(indents[1:])]
    return f"{' '.join([body[0].strip(), ', '.join(listed)]).strip()} (see {help_hint})"


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args in (["--version"], ["-V"]):
        print(f"wildsplat {library_versions().get('wildsplat', '?')}")
        return 0
    logging.basicConfig(level=logging.INFO, format="wildsplat: %(message)s", stream=sys.stderr)
    logging.getLogger("matplotlib").setLevel(logging.WARNING)
    logging.getLogger("PIL").setLevel(logging.WARNING)
    try:
        import pycolmap

        pycolmap.logging.minloglevel = 2 if not os.environ.get("WILDSPLAT_VERBOSE") else 0
    except ImportError:
        pass
    interrupt.install()
    captured = io.StringIO()
    columns = os.environ.get("COLUMNS")
    try:
        if not {"-h", "--help"} & set(args):  # an error is one line: tyro wraps its boxes at the terminal's width
            os.environ["COLUMNS"] = "1000"
        with redirect_stderr(captured):
            defaults = preset_defaults(args)
            command = tyro.extras.subcommand_cli_from_dict(
                {name: _deferred(f, defaults.get(name, {})) for name, f in COMMANDS.items()},
                prog="wildsplat",
                args=args,
                registry=REGISTRY,
            )
    except SystemExit as exc:
        if exc.code in (0, None):
            sys.stderr.write(captured.getvalue())
            return 0
        print(f"wildsplat: error: {usage_error(captured.getvalue())}", file=sys.stderr)
        return 2
    except WildsplatError as exc:  # a config's __post_init__, run by tyro as it builds the config
        print(f"wildsplat: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if columns is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = columns
    try:
        command()
    except WildsplatError as exc:
        print(f"wildsplat: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("wildsplat: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        if exc.errno not in _ENVIRONMENT_ERRNOS:
            return _internal_error(exc)
        where = "" if exc.filename is None else f": {exc.filename}"
        print(f"wildsplat: error: {exc.strerror}{where}", file=sys.stderr)
        return 2
    except Exception as exc:
        if interrupt.is_interrupt(exc):
            print("wildsplat: interrupted", file=sys.stderr)
            return 130
        return _internal_error(exc)
    return 0


_ENVIRONMENT_ERRNOS = {
    errno.EACCES,
    errno.EPERM,
    errno.EROFS,
    errno.ENOSPC,
    errno.EDQUOT,
    errno.ENOTDIR,
    errno.EISDIR,
    errno.EEXIST,
    errno.ENAMETOOLONG,
    errno.EMFILE,
}
"""Errors of the machine or the paths given (full disk, read-only, permissions), not of wildsplat."""


def _internal_error(exc: BaseException) -> int:
    """A bug, not bad input: one line, and the traceback on request."""
    if os.environ.get("WILDSPLAT_DEBUG"):
        raise exc
    print(f"wildsplat: internal error: {type(exc).__name__}: {exc} (set WILDSPLAT_DEBUG=1 for the traceback)", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
