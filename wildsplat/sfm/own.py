"""Our own Structure-from-Motion, the driver: features -> verified pairs -> tracks -> cameras
and their first focal -> mapping (``focal_search``: incremental, or global with
``MapperConfig.engine = "global"``) -> a ``SolverResult``; with ``features.kind = "auto"``,
SIFT first and ASIFT when SIFT leaves images out (``run_own``).

Cameras are SIMPLE_RADIAL (or SIMPLE_PINHOLE) with the principal point at the image centre;
the focal starts from EXIF, else from a self-calibration over the fundamental matrices, else
``1.2 * max(W, H)``, and is refined by bundle adjustment.
"""

from __future__ import annotations

import functools
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from wildsplat.errors import WildsplatError, check_range
from wildsplat.executor import Executor, ExecutorConfig
from wildsplat.posecheck import PairMatches, PoseCheck, PoseCheckConfig, check_poses, match_photos, photos_of_solver
from wildsplat.sfm.colmap import SolverResult
from wildsplat.sfm.features import FeatureConfig, MatchConfig, extract_features, match_pairs, select_pairs
from wildsplat.sfm.focal_search import corner_distortion, focal_hypotheses, global_models, initial_intrinsics, map_hypotheses
from wildsplat.sfm.global_mapper import components, search_focal
from wildsplat.sfm.mapper import MapperConfig
from wildsplat.sfm.model import Model, camera_groups, on_camera_centres, points_seen, to_reconstruction
from wildsplat.sfm.tracks import Tracks, build_tracks
from wildsplat.sfm.verify import TwoView, VerifyConfig, verify_pairs

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


@dataclass(frozen=True)
class OwnSfmConfig:
    features: FeatureConfig = field(default_factory=FeatureConfig)
    """Local features (SIFT, ASIFT or ORB) and their budget."""
    matching: MatchConfig = field(default_factory=MatchConfig)
    """Which pairs are matched (exhaustive, sequential, retrieval) and how (FLANN, Lowe's ratio)."""
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    """Geometric verification of the matches (essential or fundamental matrix, homography)."""
    mapper: MapperConfig = field(default_factory=MapperConfig)
    """The incremental or global engine and its bundle adjustment."""
    num_threads: int = -1
    """Threads for features, matching and verification; -1 uses every core."""
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    """Where the features, matching and verification jobs run (Ray: with ``num_threads`` CPUs on
    a cluster this process starts)."""
    larger_features: Literal["retry", "first"] = "retry"
    """Where larger copies of the photos exist (``run_own``'s ``large_dir``): retry: features from the
    working images first, and from the copies when those register under ``larger_retry_below`` of the
    images (ethiopian_head inside its masks: 42 of 66 at 512 px, 66 at 1024), by the incremental
    engine only (the global engine's positions came out worse from the copies' features: fox 3 and
    5 views 0.22 -> 5.5% and 0.46 -> 10.4% ATE, sceaux 3 views 0.16 -> 0.92%, ethiopian_head
    inside its masks 46 of 66 at 0.19% -> 66 at 4.7%); first: from the copies only, both engines."""
    larger_retry_below: float = 0.8
    """``retry``: the share of the images registered below which the copies' features are tried."""

    def __post_init__(self) -> None:
        check_range("larger_retry_below", self.larger_retry_below, 0, 1)


def run_own(
    image_dir: Path,
    names: list[str],
    cfg: OwnSfmConfig = OwnSfmConfig(),
    focal_priors: dict[str, float] | None = None,
    video: bool = False,
    progress: bool = True,
    mask_dir: Path | None = None,
    large_dir: Path | None = None,
    check: PoseCheckConfig | None = PoseCheckConfig(),
    photos: Callable[[], PairMatches] | None = None,
) -> SolverResult:
    """Solve cameras for ``names`` in ``image_dir`` with our own pipeline; keeps the largest model.
    ``focal_priors``: EXIF focal in pixels per image name (images without one are left out).
    ``mask_dir``: features only inside ``<name>.png`` (object masks of a turntable capture).
    ``large_dir``: larger copies of the images to detect features in (``extract_features``).
    ``photos``: the ``check``'s matches of these photos (inside ``mask_dir``), made when first
    called: a caller that checks the model afterwards passes its own, so that they are made once.

    With ``features.kind == "auto"`` SIFT runs first; when it leaves images out of a set of at
    most ``asift_max_images``, the set is solved again with ASIFT; with larger copies to retry
    in (``cfg.larger_features``), both again from those when the best model so far registers too
    few. Of the attempts' models the one with more images is kept, unless the pose ``check``
    (None: none) fails it and not the other: on 5 fox views ASIFT's 5 images are 26% off and
    fail it, SIFT's 4 pass at 0.27% (timings add up every attempt; ``details["feature_attempts"]``
    has their verdicts).
    """
    threads = (os.cpu_count() or 1) if cfg.num_threads < 0 else cfg.num_threads
    cv2.setNumThreads(threads)
    executor = Executor(cfg.executor, threads)
    timings: dict[str, float] = {}
    kinds: list[Literal["sift", "asift", "orb"]] = ["sift", "asift"] if cfg.features.kind == "auto" else [cfg.features.kind]
    sources: list[Path | None] = [None]
    if large_dir is not None and cfg.larger_features == "first":
        sources = [large_dir]
    elif large_dir is not None and cfg.mapper.engine == "incremental":
        sources = [None, large_dir]
    best: SolverResult | None = None
    error: WildsplatError | None = None
    attempts: list[SolverResult] = []
    verdicts: dict[int, PoseCheck] = {}
    judge: Callable[[SolverResult], PoseCheck] | None = None

    def made() -> PairMatches | None:
        """The check's matches from the first attempt that made them."""
        return next((r.photos for r in attempts if r.photos is not None), None)

    if check is not None:
        pose_cfg = check
        shared = photos or functools.cache(lambda: match_photos(image_dir, names, pose_cfg, progress, mask_dir, executor))

        def matched() -> PairMatches:
            return made() or shared()

        def judge(r: SolverResult) -> PoseCheck:
            if id(r) not in verdicts:
                verdicts[id(r)] = check_poses(r.reconstruction, matched(), pose_cfg)
            return verdicts[id(r)]

    for large in sources:
        if large is not None and best is not None:
            if len(best.reconstruction.images) >= cfg.larger_retry_below * len(names):
                break
            log.info(
                "own SfM: %d of %d images registered; features again from the larger copies",
                len(best.reconstruction.images),
                len(names),
            )
        for kind in kinds:
            if kind == "asift" and (len(names) > cfg.features.asift_max_images or (best is not None and not best.unregistered)):
                break
            # Where ASIFT follows SIFT, SIFT's pairs that meet the thresholds only when relaxed wait for
            # ASIFT's (5 dtu24 views: mapping 4.3 -> 6.5-9.1 s, ASIFT's model kept all the same).
            asift_next = kind == "sift" and kinds == ["sift", "asift"] and len(names) <= cfg.features.asift_max_images
            mapper = replace(cfg.mapper, relaxed_start=cfg.mapper.relaxed_start and not asift_next)
            try:
                result = _solve(
                    image_dir,
                    names,
                    replace(cfg, features=replace(cfg.features, kind=kind), mapper=mapper),
                    focal_priors or {},
                    video,
                    executor,
                    progress,
                    timings,
                    mask_dir,
                    large,
                    check,
                )
            except WildsplatError as exc:
                error = exc
                continue
            attempts.append(result)
            best = result if best is None else _checked_better(best, result, judge, timings)
    if best is None:
        assert error is not None
        raise error
    if verdicts:
        best.details["feature_attempts"] = [
            {
                "features": r.details["features"],
                "larger_copies": r.details["larger_copies"],
                "registered": len(r.reconstruction.images),
                "check": verdicts[id(r)].reason if id(r) in verdicts else None,
            }
            for r in attempts
        ]
    best.timings = timings
    best.photos = made()
    return best


def _checked_better(
    first: SolverResult, second: SolverResult, judge: Callable[[SolverResult], PoseCheck] | None, timings: dict[str, float]
) -> SolverResult:
    """Of two attempts' models, the one with more images (of as many, more registered by PnP:
    nle_tower's 7 photos give SIFT 4 images, 2 of them from their pairs, and ASIFT the same 4 by
    PnP with 5 times the points), unless the pose check (``judge``; None: none) fails it and not
    the other. The images a passing check contradicts do not count: they leave the model (5 fox
    frames: ASIFT's 5 pass without 0001.jpg, and those 4 are 6.7% off where SIFT's 4 are 0.27%)."""

    def size(r: SolverResult, contradicted: int = 0) -> tuple[int, int]:
        n = len(r.reconstruction.images) - contradicted
        return n, n - len(r.details["registered_from_pairs"])

    if size(second) <= size(first):
        return first
    if judge is None:
        return second
    t0 = time.perf_counter()
    checks = [judge(first), judge(second)]
    timings["feature_check"] = timings.get("feature_check", 0.0) + time.perf_counter() - t0
    fails = [v.judged and not v.passed for v in checks]
    if fails[1] and not fails[0]:
        log.info(
            "own SfM: kept the %d images of %s, as the %d of %s fail the pose check (%s)",
            len(first.reconstruction.images),
            _features_label(first),
            len(second.reconstruction.images),
            _features_label(second),
            checks[1].reason,
        )
        return first
    kept = [len(v.contradicted) if v.passed else 0 for v in checks]
    if not fails[1] and size(second, kept[1]) <= size(first, kept[0]):
        log.info(
            "own SfM: kept the %d images of %s, as %d of the %d of %s are contradicted by their pairs",
            len(first.reconstruction.images),
            _features_label(first),
            kept[1],
            len(second.reconstruction.images),
            _features_label(second),
        )
        return first
    return second


def _features_label(r: SolverResult) -> str:
    return r.details["features"] + (" from the larger copies" if r.details["larger_copies"] else "")


def _solve(
    image_dir: Path,
    names: list[str],
    cfg: OwnSfmConfig,
    focal_priors: dict[str, float],
    video: bool,
    executor: Executor,
    progress: bool,
    timings: dict[str, float],
    mask_dir: Path | None,
    large_dir: Path | None,
    check: PoseCheckConfig | None,
) -> SolverResult:
    """One attempt of ``run_own``; its result carries the ``check``'s matches where it made them (``photos_of_solver``)."""

    def lap(stage: str, t0: float) -> float:
        now = time.perf_counter()
        timings[stage] = timings.get(stage, 0.0) + now - t0
        return now

    t0 = time.perf_counter()
    features = extract_features(
        image_dir, names, cfg.features, progress=progress, mask_dir=mask_dir, large_dir=large_dir, executor=executor
    )
    t0 = lap("features", t0)
    pairs = select_pairs(features, cfg.matching, video)
    matches = match_pairs(features, pairs, cfg.matching, progress=progress, executor=executor)
    t0 = lap("matching", t0)
    geometries = verify_pairs(features, matches, cfg.verify, executor=executor)
    t0 = lap("verification", t0)
    threads = executor.workers
    if not geometries:
        raise WildsplatError(f"no two of the {len(names)} images overlap (no pair has {cfg.verify.min_inliers} verified matches)")
    tracks = build_tracks([len(f.keypoints) for f in features], geometries)
    priors = np.array([focal_priors.get(n, np.nan) for n in names])
    camera_of = camera_groups([f.size for f in features], cfg.mapper.camera_mode, priors)
    seen = on_camera_centres(features, camera_of)
    # Fundamental matrices are in the photos' own pixels: a turned photo's have another centre.
    upright = {(i, j): g for (i, j), g in geometries.items() if seen[i] is features[i] and seen[j] is features[j]}
    intrinsics, focal_sources = initial_intrinsics(seen, camera_of, upright, priors)
    free = np.array([s != "exif" for s in focal_sources])
    focal_prior = np.where(free, np.nan, intrinsics[:, 0])
    hypotheses = [intrinsics]
    engine: dict[str, Any] = {"engine": cfg.mapper.engine}
    if free.any() and len(names) <= cfg.mapper.focal_search_max_images:
        hypotheses += focal_hypotheses(seen, camera_of, intrinsics, free)
    elif free.any() and cfg.mapper.engine == "global" and cfg.mapper.global_mapper.focal_search:
        # Too many images to adjust once per focal: the rotations' agreement picks one.
        searched, residual = search_focal(seen, geometries, camera_of, intrinsics, free, cfg.mapper.global_mapper, threads)
        hypotheses = [searched]
        focal_sources = ["rotation cycles" if f else s for s, f in zip(focal_sources, free, strict=True)]
        engine["focal_cycle_residual_deg"] = round(residual, 3)
    if cfg.mapper.engine == "global":
        models, counts = global_models(
            seen, tracks, geometries, camera_of, hypotheses, cfg.mapper, progress, threads, focal_prior
        )
        engine.update(counts)
    else:
        models = map_hypotheses(seen, tracks, geometries, camera_of, hypotheses, cfg.mapper, progress, focal_prior)
    lap("mapping", t0)
    degenerate = sum(g.degenerate for g in geometries.values())
    rotations = sum(g.rotation_only for g in geometries.values())
    if not models and cfg.mapper.engine == "global":
        glob = cfg.mapper.global_mapper
        raise WildsplatError(
            f"no view graph: none of the {len(geometries)} verified pairs has {glob.min_pair_inliers} "
            f"essential-matrix inliers and parallax, or no track is seen from directions "
            f"{glob.min_track_angle} degrees apart"
        )
    if not models:
        # A pair that no third image joins is no model (``_build_models``): say which of the two failed.
        what, joins = (
            ("start a model", "") if len(names) == 2 else ("build a model of three images", ", or no third image joins one")
        )
        raise WildsplatError(
            f"could not {what}: no image pair has {cfg.mapper.init_min_inliers} verified matches seen under "
            f"{cfg.mapper.init_min_angle} degrees of parallax{joins} ({degenerate} of {len(geometries)} verified pairs fit a "
            f"homography, {rotations} of them a pure rotation: identical views, a camera turning on the spot, or a flat scene)"
        )
    if degenerate > len(geometries) / 2:
        log.warning(
            "%d of %d verified pairs fit a homography (a flat scene or a rotating camera): the cameras may be poorly constrained",
            degenerate,
            len(geometries),
        )
    best = models[0]
    if best.relaxed_start:
        log.warning(
            "no image pair has %d verified matches seen under %.1f degrees of parallax: the model starts from one "
            "with %d and %.1f, so its poses are less certain",
            cfg.mapper.init_min_inliers,
            cfg.mapper.init_min_angle,
            cfg.mapper.relaxed_init_min_inliers,
            cfg.mapper.relaxed_init_min_angle,
        )
    distortion = corner_distortion(best, seen, camera_of)
    if np.any(np.abs(distortion) > cfg.mapper.max_corner_distortion):
        log.warning(
            "the camera's distortion moves the image corners by %.0f%%: the views do not pin its focal down and "
            "the poses are doubtful",
            100 * np.abs(distortion).max(),
        )
    rec = to_reconstruction(best, features, tracks, camera_of, names, cfg.mapper.camera_model)
    unregistered = sorted(set(names) - {names[i] for i in best.registered})
    details = {
        "features": cfg.features.kind,
        "larger_copies": large_dir is not None,
        "keypoints_mean": float(np.mean([len(f.keypoints) for f in features])),
        "pairs_matched": len(pairs),
        "pairs_verified": len(geometries),
        "pairs_degenerate": degenerate,
        "pairs_rotation_only": rotations,
        "images_turned": sum(s is not f for s, f in zip(seen, features, strict=True)),
        "tracks": tracks.num_tracks,
        "tracks_conflicting": tracks.num_conflicting,
        "focal_source": focal_sources,
        "focal_hypotheses": len(hypotheses),
        "models": [len(m.registered) for m in models],
        "corner_distortion": [round(float(d), 4) for d in distortion],
        "relaxed_start": best.relaxed_start,
        "registered_from_pairs": [names[i] for i in best.from_pairs],
        **engine,
    }
    photos = None
    if check is not None and large_dir is None:
        photos = photos_of_solver(names, features, pairs, matches, cfg.features, cfg.matching, check)
    return SolverResult(
        rec,
        unregistered,
        timings,
        num_models=len(models),
        details=details,
        unregistered_why=why_unregistered(best, tracks, geometries, names, cfg),
        photos=photos,
    )


def why_unregistered(
    model: Model, tracks: Tracks, geometries: dict[tuple[int, int], TwoView], names: list[str], cfg: OwnSfmConfig
) -> dict[str, str]:
    """Why each image outside ``model`` is not in it, in the terms a photographer can act on: the
    photo overlaps no other, its group of photos overlaps none of the model's (the view graph is
    split: the group is named), its overlap with the model's photos is a pure rotation, or it sees
    too few of the model's points for a pose (PnP needs ``pnp_min_inliers``)."""
    n = len(names)
    registered = np.zeros(n, bool)
    registered[model.registered] = True
    partners: list[list[tuple[int, int, bool]]] = [[] for _ in range(n)]  # verified matches, other image, pure rotation
    for (i, j), g in geometries.items():
        partners[i].append((g.num_inliers, j, g.rotation_only))
        partners[j].append((g.num_inliers, i, g.rotation_only))
    component = components(n, list(geometries))
    seen = points_seen(model, tracks, n, supported=False)

    def listed(images: list[int]) -> str:
        return ", ".join(names[k] for k in images[:5]) + (" ..." if len(images) > 5 else "")

    reasons = {}
    for i in (int(k) for k in np.flatnonzero(~registered)):
        mine = partners[i]
        with_model = [(m, j, rotation) for m, j, rotation in mine if registered[j]]
        group = [int(k) for k in np.flatnonzero(component == component[i])]
        if not mine:
            why = f"it overlaps no other photo: no pair with it has {cfg.verify.min_inliers} verified matches"
        elif not registered[group].any():
            why = (
                f"the photos form separate groups: its group of {len(group)}, {listed(group)}, has no verified pair "
                "with the model's photos"
            )
        elif not with_model:
            why = f"its verified pairs are only with photos outside the model: {listed(sorted(j for _, j, _ in mine))}"
        elif all(rotation for _, _, rotation in with_model):
            why = "its pairs with the model's photos are pure rotations: there is no parallax to place it by"
        else:
            matches, j, _ = max(m for m in with_model if not m[2])
            why = (
                f"it sees {seen[i]} of the model's points, "
                + (
                    f"fewer than the {cfg.mapper.pnp_min_inliers} a pose needs"
                    if seen[i] < cfg.mapper.pnp_min_inliers
                    else f"but no pose of it agrees with {cfg.mapper.pnp_min_inliers} of them"
                )
                + f", though its best pair with the model, {names[j]}, has {matches} verified matches"
            )
        reasons[names[i]] = why
    return reasons
