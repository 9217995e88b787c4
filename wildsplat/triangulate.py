"""Sparse points from known poses: the images' features matched and triangulated, the poses kept.

    triangulate(rec, image_dir, cfg) -> Triangulation

A user with poses from elsewhere (a phone's AR session, a robot, a calibrated rig, or the
pointmap pipeline's alignment) needs points for them: for the splats to start from, for the
multi-view stereo's depth ranges and source views. Two triangulators, the same thresholds:

- ``own``: our tracks and multi-view triangulation with its outlier filter and track
  completion (``IncrementalMapper.triangulate_given``).
- ``colmap``: pycolmap's ``triangulate_points`` at the given poses (COLMAP's point triangulator:
  its track building, merging and filtering).

Matches (``match_images``) come either from the images alone (``verified``: the ratio test and a
RANSAC fundamental matrix; for ``colmap``, COLMAP's own SIFT, exhaustive matching and two-view
geometry) or from the poses (``guided``, our SIFT or ASIFT features for both triangulators: the
ratio test among the candidates that lie within ``epipolar_max`` pixels of each other's
epipolar lines, as COLMAP's guided matching does with an estimated geometry). Views far apart
share few matches that survive a ratio test over all features, while the known epipolar lines
leave a handful of candidates per keypoint (dtu24, 10 of 49 views, true poses: COLMAP's
triangulator makes 471 points on its own matching, 4,971 on guided matches; docs/BENCHMARKS.md).
Guided matching trusts the poses: with poses degrees off it finds wrong matches or none, which
is the fragility the hybrid method measures.

The thresholds are the relaxed ones of the sparse-view method this project starts from
(minimum triangulation angle 0.5 degrees, maximum reprojection error 12 px): poses from a
global alignment are pixels off, and a strict filter would throw away every point.
``refine_poses`` lets a bundle adjustment move the poses (our triangulator; the outlier
threshold tightens from 32 px to ``max_error`` round by round).

Over 400 lines: our triangulator and COLMAP's share the guided matching along the known poses
(``match_images``) and the assembly of the result (``_with_points``).
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from wildsplat.errors import WildsplatError, check_range
from wildsplat.geometry import rotation_angle_deg
from wildsplat.interrupt import thread_map
from wildsplat.io.colmap import find_model, read_model, write_model
from wildsplat.io.reference import image_size
from wildsplat.reconstruction import Camera, Image, Reconstruction
from wildsplat.sfm.bundle import BundleConfig
from wildsplat.sfm.features import FeatureConfig, Features, MatchConfig, extract_features, match_pairs, select_pairs
from wildsplat.sfm.mapper import IncrementalMapper, MapperConfig
from wildsplat.sfm.model import to_reconstruction
from wildsplat.sfm.tracks import Tracks, build_tracks, consistent_tracks
from wildsplat.sfm.verify import TwoView, VerifyConfig, verify_pairs

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
Triangulator = Literal["own", "colmap"]

GUIDED_BLOCK = 1024
"""Keypoints of the first image that guided matching compares at once."""


@dataclass(frozen=True)
class TriangulateConfig:
    triangulator: Triangulator = "own"
    """``own`` (our matches, tracks and multi-view triangulation) or ``colmap`` (pycolmap's
    ``triangulate_points``)."""
    matching: Literal["guided", "verified"] = "guided"
    """``guided``: candidates near the poses' epipolar lines, then the ratio test among them;
    ``verified``: the ratio test over all features and a RANSAC fundamental matrix, which does
    not trust the poses."""
    epipolar_max: float = 4.0
    """Guided matching: largest distance (pixels) of a match from its epipolar line, both ways."""
    ratio: float = 0.7
    """Guided matching: Lowe's ratio among the candidates near the epipolar line. Stricter than
    the 0.75 over all features: a repeated texture puts wrong candidates on the line that the
    known poses cannot tell apart (synthetic scene, 5 views, SIFT: the 90th percentile of the
    points' distance to the surfaces is 20% of the object's size at 0.8 and 2.0% at 0.7, for 15%
    fewer points)."""
    min_angle: float = 0.5
    """Points seen under a smaller triangulation angle (degrees) are dropped."""
    max_error: float = 12.0
    """Observations that reproject worse than this (pixels) are dropped."""
    features: Literal["auto", "sift", "asift"] = "auto"
    """Our features (guided matching for both triangulators, verified matching for ours):
    ``auto`` takes ASIFT up to ``FeatureConfig.asift_max_images`` images (as our SfM does: few
    views lie far apart), SIFT beyond."""
    refine_poses: bool = False
    """Our triangulator: a bundle adjustment that moves the poses (and the focal, when the images
    share one camera)."""
    max_features: int = 8192
    """Feature budget per image."""
    num_threads: int = -1
    """Threads for features and matching; -1 uses every core."""

    def __post_init__(self) -> None:
        check_range("epipolar_max", self.epipolar_max, 0.0, low_open=True)
        check_range("ratio", self.ratio, 0.0, 1.0, low_open=True)
        check_range("min_angle", self.min_angle, 0.0, 90.0)
        check_range("max_error", self.max_error, 0.0, low_open=True)
        if self.refine_poses and self.triangulator != "own":
            raise WildsplatError("refine_poses adjusts the poses with our triangulator: use triangulator 'own'")


@dataclass
class Triangulation:
    reconstruction: Reconstruction
    """The given cameras and poses (refined with ``refine_poses``) with the triangulated points."""
    counts: dict[str, Any]
    timings: dict[str, float]


def _threads(cfg: TriangulateConfig) -> int:
    return (os.cpu_count() or 1) if cfg.num_threads < 0 else cfg.num_threads


def relative_essential(R1: Array, t1: Array, R2: Array, t2: Array) -> Array:
    """The essential matrix ``E`` with ``x2^T E x1 = 0`` for normalised rays of two world-to-camera poses."""
    R = R2 @ R1.T
    t = t2 - R @ t1
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return tx @ R


def _scaled_lines(lines: Array, focal: float, limit: float) -> NDArray[np.float32]:
    """Epipolar lines scaled so that ``|line . ray| <= 1`` holds for rays within ``limit`` pixels."""
    norm = np.maximum(np.linalg.norm(lines[:, :2], axis=1, keepdims=True), 1e-12)
    return (lines / norm * (focal / limit)).astype(np.float32)


def guided_matches(
    d1: Array, d2: Array, r1: Array, r2: Array, E: Array, f1: float, f2: float, cfg: TriangulateConfig
) -> tuple[NDArray[np.int64], Array]:
    """Mutual nearest descriptors among the keypoints that lie within ``cfg.epipolar_max`` pixels
    of each other's epipolar lines, passing the ratio test among those candidates, and their
    descriptor distances. ``d1``, ``d2``: L2-normalised descriptors; ``r1``, ``r2``: normalised
    rays; ``E``: from 1 to 2."""
    none = np.zeros((0, 2), np.int64), np.zeros(0)
    if len(d1) < 2 or len(d2) < 2:
        return none
    d1, d2 = d1.astype(np.float32), d2.astype(np.float32)
    lines1 = _scaled_lines(r1 @ E.T, f2, cfg.epipolar_max)  # image 1's keypoints' lines in image 2
    lines2 = _scaled_lines(r2 @ E, f1, cfg.epipolar_max).T  # and image 2's in image 1
    rays1, rays2 = r1.astype(np.float32), np.ascontiguousarray(r2.T, dtype=np.float32)
    best = np.zeros(len(d1), np.int64)
    first = np.full(len(d1), np.inf, np.float32)
    second = np.full(len(d1), np.inf, np.float32)
    col_best = np.full(len(d2), np.inf, np.float32)
    col_arg = np.zeros(len(d2), np.int64)
    # Row blocks keep the distance matrices small (ASIFT gives 8,192 features an image).
    for a in range(0, len(d1), GUIDED_BLOCK):
        b = min(a + GUIDED_BLOCK, len(d1))
        near = (np.abs(lines1[a:b] @ rays2) <= 1) & (np.abs(rays1[a:b] @ lines2) <= 1)
        dist = np.sqrt(np.maximum(2.0 - 2.0 * (d1[a:b] @ d2.T), 0.0))
        dist[~near] = np.inf
        part = np.partition(dist, 1, axis=1)[:, :2]
        first[a:b], second[a:b] = part[:, 0], part[:, 1]
        best[a:b] = np.argmin(dist, axis=1)
        arg = np.argmin(dist, axis=0)
        value = dist[arg, np.arange(len(d2))]
        better = value < col_best
        col_best[better], col_arg[better] = value[better], arg[better] + a
    rows = np.arange(len(d1))
    keep = np.isfinite(first) & (first < cfg.ratio * second) & (col_arg[best] == rows)
    return np.stack([rows[keep], best[keep]], axis=1).astype(np.int64), first[keep].astype(np.float64)


def _unit(d: NDArray[Any]) -> Array:
    d = np.asarray(d, np.float64)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def _intrinsics(cam: Camera) -> Array:
    """Our triangulator's per-camera row ``[f, cx, cy, k]``: one focal, radial distortion at most."""
    (fx, fy), (cx, cy) = cam.focal, cam.principal_point
    if cam.model not in ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL") or abs(fx - fy) > 5e-3 * fx:
        raise WildsplatError(
            f"camera {cam.id} ({cam.model}, fx {fx:.1f}, fy {fy:.1f}): our triangulator takes one focal "
            "and at most radial distortion; give it the undistorted export (sparse/0), or use "
            "--triangulator colmap"
        )
    return np.array([(fx + fy) / 2, cx, cy, cam.params[3] if cam.model == "SIMPLE_RADIAL" else 0.0])


def _ordered(rec: Reconstruction) -> list[Image]:
    return sorted(rec.images.values(), key=lambda im: im.name)


@dataclass
class Matched:
    """Our features of a model's images (in name order) and their matches."""

    features: list[Features]
    geometries: dict[tuple[int, int], TwoView]
    costs: dict[tuple[int, int], Array] | None
    """Guided matching: the descriptor distance of every match."""

    def tracks(self) -> Tracks:
        sizes = [len(f.keypoints) for f in self.features]
        if self.costs is None:
            return build_tracks(sizes, self.geometries)
        return consistent_tracks(sizes, self.geometries, self.costs)


def match_images(
    rec: Reconstruction, image_dir: Path, cfg: TriangulateConfig, progress: bool, timings: dict[str, float]
) -> Matched:
    """Our features of ``rec``'s images and their matches, guided by the poses or verified."""
    t0 = time.perf_counter()
    images = _ordered(rec)
    threads = _threads(cfg)
    cv2.setNumThreads(threads)
    kind = cfg.features if cfg.features != "auto" else "asift" if len(images) <= FeatureConfig.asift_max_images else "sift"
    features = extract_features(
        image_dir, [im.name for im in images], FeatureConfig(kind=kind, max_features=cfg.max_features), threads, progress
    )
    timings["features"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    match = MatchConfig(pairs="exhaustive")
    pairs = select_pairs(features, match)
    if cfg.matching == "verified":
        found = match_pairs(features, pairs, match, threads, progress)
        matched = Matched(features, verify_pairs(features, found, VerifyConfig(), threads), None)
    else:
        cams = [rec.cameras[im.camera_id] for im in images]
        rays = [cam.pixels_to_rays(f.keypoints) for cam, f in zip(cams, features, strict=True)]
        focal = [float(np.mean(cam.focal)) for cam in cams]
        desc = [_unit(f.descriptors) for f in features]

        def one(p: tuple[int, int]) -> tuple[NDArray[np.int64], Array]:
            i, j = p
            E = relative_essential(images[i].R, images[i].tvec, images[j].R, images[j].tvec)
            return guided_matches(desc[i], desc[j], rays[i], rays[j], E, focal[i], focal[j], cfg)

        found_guided = thread_map(one, pairs, threads, "guided matching", progress)
        kept = [(p, m, c) for p, (m, c) in zip(pairs, found_guided, strict=True) if len(m) >= 2]
        matched = Matched(features, {p: TwoView(m, np.zeros((3, 3)), 0, False) for p, m, _ in kept}, {p: c for p, _, c in kept})
    timings["matching"] = time.perf_counter() - t0
    return matched


def triangulate_own(
    rec: Reconstruction,
    image_dir: Path,
    cfg: TriangulateConfig = TriangulateConfig(),
    progress: bool = True,
    matched: Matched | None = None,
) -> Triangulation:
    """Our triangulator; ``rec``'s cameras and poses are kept (unless ``cfg.refine_poses``).
    ``matched``: ``match_images``' result for ``rec`` and ``cfg``, when the caller has it."""
    images = _ordered(rec)
    cam_ids = sorted({im.camera_id for im in images})
    camera_of = np.array([cam_ids.index(im.camera_id) for im in images], np.int64)
    intr = np.stack([_intrinsics(rec.cameras[c]) for c in cam_ids])
    timings: dict[str, float] = {}
    matched = matched or match_images(rec, image_dir, cfg, progress, timings)
    t0 = time.perf_counter()
    tracks = matched.tracks()
    R = np.stack([im.R for im in images])
    t = np.stack([im.tvec for im in images])
    radial = any(rec.cameras[c].model == "SIMPLE_RADIAL" for c in cam_ids)
    model_name: Literal["SIMPLE_RADIAL", "SIMPLE_PINHOLE"] = "SIMPLE_RADIAL" if radial else "SIMPLE_PINHOLE"
    # One shared camera: its focal (and radial term) moves with the poses. Several (per-image
    # calibrations, dtu24): a focal per image that two-view tracks barely constrain trades
    # against its pose (refined from the true poses, 11 degrees off), so they stay fixed.
    intrinsics = (("f", "k") if radial else ("f",)) if len(cam_ids) == 1 else ()
    mapper_cfg = MapperConfig(
        camera_model=model_name, min_angle=cfg.min_angle, max_error=cfg.max_error, bundle=BundleConfig(refine=intrinsics)
    )
    mapper = IncrementalMapper(matched.features, tracks, matched.geometries, camera_of, intr, mapper_cfg)
    if cfg.refine_poses:
        errors = (*(e for e in (32.0, 16.0) if e > cfg.max_error), cfg.max_error)
        model = mapper.adjust_given(R, t, np.ones(len(images), bool), errors)
    else:
        model = mapper.triangulate_given(R, t)
    timings["triangulation"] = time.perf_counter() - t0
    solved = to_reconstruction(model, matched.features, tracks, camera_of, [im.name for im in images], model_name)
    out = _with_points(rec, solved, keep_poses=not cfg.refine_poses)
    counts = {
        **_counts(out),
        "matches": int(sum(g.num_inliers for g in matched.geometries.values())),
        "pairs_matched": len(matched.geometries),
        "tracks": tracks.num_tracks,
    }
    if cfg.refine_poses:
        after = out.image_by_name()
        moved = [rotation_angle_deg(after[im.name].R @ im.R.T) for im in images if im.name in after]
        counts["rotation_change_deg_median"] = float(np.median(moved)) if moved else 0.0
    return Triangulation(out, counts, timings)


def _with_points(given: Reconstruction, solved: Reconstruction, keep_poses: bool) -> Reconstruction:
    """``solved``'s keypoints and points under ``given``'s ids and cameras, with ``given``'s poses
    (``keep_poses``) or ``solved``'s and its focal."""
    by_name = given.image_by_name()
    ids = {im.id: by_name[im.name].id for im in solved.images.values()}
    out = Reconstruction(dict(given.cameras), {}, {}, given.dense)
    for im in solved.images.values():
        g = by_name[im.name]
        q, tv = (g.qvec, g.tvec) if keep_poses else (im.qvec, im.tvec)
        if not keep_poses:
            out.cameras[g.camera_id] = _refocused(given.cameras[g.camera_id], solved.cameras[im.camera_id])
        out.images[g.id] = Image(g.id, g.name, g.camera_id, q, tv, im.keypoints, im.point3D_ids)
    for pid, p in solved.points3D.items():
        track = np.stack([[ids[int(i)], int(k)] for i, k in p.track])
        out.points3D[pid] = replace(p, track=track)
    return out


def _refocused(old: Camera, new: Camera) -> Camera:
    """``old``'s model with ``new``'s focal (and radial term, for SIMPLE_RADIAL): what the adjustment moved."""
    p = old.params.copy()
    f = new.params[0]
    if old.model == "PINHOLE":
        p[:2] = f
    else:
        p[0] = f
        if old.model == "SIMPLE_RADIAL":
            p[3] = new.params[3]
    return Camera(old.id, old.model, old.width, old.height, p)


def _counts(rec: Reconstruction) -> dict[str, Any]:
    observing = sum(bool((im.point3D_ids >= 0).any()) for im in rec.images.values())
    errors = rec.reprojection_errors()
    return {
        "points": len(rec.points3D),
        "observations": len(errors),
        "images_observing": observing,
        "images": len(rec.images),
        "mean_track_length": round(rec.mean_track_length(), 3),
        "reprojection_px_mean": round(float(errors.mean()), 3) if len(errors) else None,
    }


def triangulate_colmap(
    rec: Reconstruction,
    image_dir: Path,
    cfg: TriangulateConfig = TriangulateConfig(),
    progress: bool = True,
    matched: Matched | None = None,
) -> Triangulation:
    """COLMAP's point triangulator (pycolmap) at ``rec``'s cameras and poses. ``verified``: on
    COLMAP's own SIFT, exhaustive matching and two-view geometries (COLMAP's pipeline as it is);
    ``guided``: on our features and pose-guided matches written into its database (as hloc feeds
    COLMAP), so that the two triangulators differ only in how they build and filter points."""
    import pycolmap

    images = _ordered(rec)
    names = [im.name for im in images]
    timings: dict[str, float] = {}
    work = Path(tempfile.mkdtemp(prefix="wildsplat-triangulate-"))
    try:
        db = work / "database.db"
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = cfg.num_threads
        extraction.sift.max_num_features = cfg.max_features
        t0 = time.perf_counter()
        # Extraction registers the images and cameras in the database (COLMAP 4's rigs and
        # frames with them); guided matching then puts our keypoints in place of its own.
        pycolmap.extract_features(
            db,
            image_dir,
            image_names=names,
            camera_mode=pycolmap.CameraMode.PER_IMAGE,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
        timings["colmap_features"] = time.perf_counter() - t0
        if cfg.matching == "verified":
            t0 = time.perf_counter()
            matching = pycolmap.FeatureMatchingOptions()
            matching.num_threads = cfg.num_threads
            pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
            timings["matching"] = time.perf_counter() - t0
        database = pycolmap.Database.open(str(db))
        try:
            in_db = {im.name: im for im in database.read_all_images()}
            if cfg.matching == "guided":
                matched = matched or match_images(rec, image_dir, cfg, progress, timings)
                _write_matches(database, [in_db[n].image_id for n in names], matched)
        finally:
            database.close()
        given = Reconstruction()
        for im in images:
            d = in_db[im.name]
            given.cameras[d.camera_id] = replace(rec.cameras[im.camera_id], id=d.camera_id)
            given.images[d.image_id] = Image(d.image_id, im.name, d.camera_id, im.qvec, im.tvec)
        write_model(given, work / "given")
        options = pycolmap.IncrementalPipelineOptions()
        options.triangulation.min_angle = cfg.min_angle
        options.mapper.filter_min_tri_angle = cfg.min_angle
        options.mapper.filter_max_reproj_error = cfg.max_error
        options.triangulation.complete_max_reproj_error = cfg.max_error
        options.triangulation.merge_max_reproj_error = cfg.max_error
        options.triangulation.ignore_two_view_tracks = False
        (work / "out").mkdir()
        t0 = time.perf_counter()
        model = pycolmap.triangulate_points(
            pycolmap.Reconstruction(str(work / "given")), db, image_dir, work / "out", options=options
        )
        timings["triangulation"] = time.perf_counter() - t0
        model.write_binary(str(work / "out"))
        solved = read_model(work / "out")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out = _with_points(rec, solved, keep_poses=True)
    return Triangulation(out, _counts(out), timings)


def _write_matches(database: Any, ids: list[int], matched: Matched) -> None:
    """Our keypoints and matches as the database's keypoints, matches and two-view geometries
    (``ids``: the database's image ids, in the order of ``matched.features``)."""
    import pycolmap

    for image_id, f in zip(ids, matched.features, strict=True):
        # COLMAP's database holds keypoints with the pixel centre at 0.5, as ours are.
        database.update_keypoints(image_id, np.ascontiguousarray(f.keypoints, np.float32))
    for (a, b), g in matched.geometries.items():
        i, j, pairs = (ids[a], ids[b], g.matches) if ids[a] < ids[b] else (ids[b], ids[a], g.matches[:, ::-1])
        m = np.ascontiguousarray(pairs, dtype=np.uint32)
        database.write_matches(i, j, m)
        geometry = pycolmap.TwoViewGeometry()
        geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
        geometry.inlier_matches = m
        database.write_two_view_geometry(i, j, geometry)


def triangulate(
    rec: Reconstruction,
    image_dir: Path,
    cfg: TriangulateConfig = TriangulateConfig(),
    progress: bool = True,
    matched: Matched | None = None,
) -> Triangulation:
    """Points for ``rec``'s posed images in ``image_dir`` by ``cfg.triangulator``; ``matched``:
    ``match_images``' result for them, to share between triangulators."""
    if not rec.images:
        raise WildsplatError("no posed image to triangulate from")
    if len(rec.images) < 2:
        raise WildsplatError("triangulation needs at least 2 posed images")
    run = triangulate_own if cfg.triangulator == "own" else triangulate_colmap
    result = run(rec, image_dir, cfg, progress, matched)
    log.info(
        "triangulate (%s, %s matching): %d points from %d images",
        cfg.triangulator,
        cfg.matching,
        result.counts["points"],
        result.counts["images_observing"],
    )
    return result


def read_poses(path: Path, image_dir: Path, names: list[str]) -> Reconstruction:
    """The posed images of the COLMAP model at ``path`` (a model folder, or a run folder's
    ``sparse/0``) that are among ``names`` (by file name), their cameras scaled to the sizes of
    the images in ``image_dir`` (a model of the full-size photos poses their working copies)."""
    model = read_model(find_model(path) or path)
    wanted = set(names)
    rec = Reconstruction()
    for im in sorted(model.images.values(), key=lambda im: im.name):
        if im.name not in wanted:
            continue
        cam = model.cameras[im.camera_id]
        w, h = image_size(image_dir, im.name)
        sx, sy = w / cam.width, h / cam.height
        if abs(sx / sy - 1) > 0.01:
            raise WildsplatError(
                f"{path}: camera {cam.id} is {cam.width}x{cam.height}, image {im.name} {w}x{h}: "
                "another aspect ratio (a crop?), so the poses do not describe these images"
            )
        if (w, h) != (cam.width, cam.height):
            cam = cam.scaled(sx, sy, w, h)
        seen = rec.cameras.get(cam.id)
        if seen is not None and (seen.width, seen.height) != (cam.width, cam.height):
            raise WildsplatError(f"{path}: camera {cam.id} is shared by images of different sizes")
        rec.cameras[cam.id] = cam
        rec.images[im.id] = Image(im.id, im.name, im.camera_id, im.qvec, im.tvec)
    if not rec.images:
        raise WildsplatError(
            f"{path}: none of its {len(model.images)} posed images is among the {len(names)} input images "
            "(they are matched by file name)"
        )
    return rec
