"""COLMAP through pycolmap: SIFT, exhaustive matching, incremental or global mapping.

This is the reference every other camera solver is measured against, so it runs COLMAP's own
pipeline with its defaults; only the camera model, the focal prior and the seed are set here.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from wildsplat.errors import WildsplatError, check_range
from wildsplat.io.colmap import read_model
from wildsplat.reconstruction import Reconstruction

if TYPE_CHECKING:
    from wildsplat.posecheck import PairMatches

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ColmapConfig:
    mapper: Literal["incremental", "global"] = "incremental"
    """COLMAP's incremental mapper, or its global mapper (GLOMAP, part of COLMAP 4)."""
    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model to estimate."""
    camera_mode: Literal["single", "per-image"] = "single"
    """One camera shared by all images (one device), or one per image."""
    max_num_features: int = 8192
    """SIFT features per image at most."""
    num_threads: int = -1
    """Threads for extraction, matching and mapping; -1 uses every core."""
    seed: int = 0
    """pycolmap's random seed (its mappers repeat their results exactly only on one thread)."""

    def __post_init__(self) -> None:
        check_range("max_num_features", self.max_num_features, 1)


@dataclass
class SolverResult:
    reconstruction: Reconstruction
    unregistered: list[str]
    timings: dict[str, float] = field(default_factory=dict)
    num_models: int = 1
    details: dict[str, Any] = field(default_factory=dict)
    """Solver-specific counts for summary.json."""
    unregistered_why: dict[str, str] = field(default_factory=dict)
    """Why an unregistered image is not in the model, where the solver can tell."""
    photos: PairMatches | None = None
    """The pose check's matches of the photos, where the solver made them on its way (``posecheck.photos_of_solver``)."""


def run_colmap(
    image_dir: Path,
    names: list[str],
    cfg: ColmapConfig = ColmapConfig(),
    focal_prior: float | None = None,
    image_size: tuple[int, int] | None = None,
    mask_dir: Path | None = None,
) -> SolverResult:
    """Solve cameras for ``names`` in ``image_dir``; keeps the model with most registered images.

    ``image_size`` is the common size of all images, or None when they differ. ``mask_dir``:
    features only inside ``<name>.png`` (COLMAP's own mask convention).
    """
    import pycolmap

    pycolmap.set_random_seed(cfg.seed)
    timings: dict[str, float] = {}
    work = Path(tempfile.mkdtemp(prefix="wildsplat-colmap-"))
    try:
        db = work / "database.db"
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = cfg.camera_model
        if mask_dir is not None:
            reader.mask_path = str(mask_dir)
        if focal_prior is not None and image_size is not None and cfg.camera_mode == "single":
            w, h = image_size
            n_extra = {"SIMPLE_PINHOLE": 0, "PINHOLE": 0, "SIMPLE_RADIAL": 1, "RADIAL": 2, "OPENCV": 4}[cfg.camera_model]
            focal = [focal_prior] * (2 if cfg.camera_model in ("PINHOLE", "OPENCV") else 1)
            reader.camera_params = ",".join(map(str, [*focal, w / 2, h / 2] + [0.0] * n_extra))
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = cfg.num_threads
        extraction.sift.max_num_features = cfg.max_num_features
        if cfg.camera_mode == "per-image":
            mode = pycolmap.CameraMode.PER_IMAGE
        elif image_size is None:
            # Images of several sizes (a portrait among landscapes) cannot share one camera:
            # COLMAP's AUTO mode makes one camera per distinct size.
            log.warning("images differ in size: one camera per image size instead of a single camera")
            mode = pycolmap.CameraMode.AUTO
        else:
            mode = pycolmap.CameraMode.SINGLE
        t0 = time.perf_counter()
        pycolmap.extract_features(
            db,
            image_dir,
            image_names=names,
            camera_mode=mode,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
        timings["features"] = time.perf_counter() - t0
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = cfg.num_threads
        t0 = time.perf_counter()
        pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
        timings["matching"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = work / "sparse"
        out.mkdir()
        if cfg.mapper == "incremental":
            opts = pycolmap.IncrementalPipelineOptions()
            opts.num_threads = cfg.num_threads
            opts.random_seed = cfg.seed
            models = pycolmap.incremental_mapping(db, image_dir, out, options=opts)
        else:
            gopts = pycolmap.GlobalPipelineOptions()
            models = pycolmap.global_mapping(db, image_dir, out, options=gopts)
        timings["mapping"] = time.perf_counter() - t0
        if not models:
            raise WildsplatError(f"COLMAP registered none of the {len(names)} images (no model could be started)")
        best = max(models.values(), key=lambda r: r.num_reg_images())
        model_dir = work / "best"
        model_dir.mkdir()
        best.write_binary(str(model_dir))
        rec = read_model(model_dir)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    registered = {im.name for im in rec.images.values()}
    unregistered = sorted(set(names) - registered)
    return SolverResult(rec, unregistered, timings, num_models=len(models))
