"""The hybrid method: estimated poses drive triangulation and multi-view stereo, and the result is
merged with the pointmap cloud by ICP.

    hybrid_cloud(rec, image_dir, pointmap, cfg) -> HybridResult

The sparse-view method this project starts from fuses a dense pointmap cloud with a COLMAP
multi-view-stereo cloud made along ground-truth cameras. Without them, the poses come from the
pointmap alignment (or our SfM, or any run folder) and the chain is:

1. points triangulated at those poses (``triangulate``: our triangulator or COLMAP's, the other
   one run too for the report);
2. our CPU multi-view stereo along the poses (``dense.dense_cloud``; COLMAP's PatchMatch needs
   CUDA, which pycolmap's CPU build lacks), its source views and depth ranges from the points;
3. the pointmap cloud aligned to the stereo cloud (or to the points, when the stereo gives none)
   by ICP (Open3D: point-to-point with a scale, then point-to-plane), and both merged on a voxel grid.

It breaks where the poses are off: guided matching then finds few or wrong matches, few points
triangulate, and the stereo, whose views must agree within a pixel, fuses little and that
wrong. Too few points (``min_points``), too few images that see any (``min_view_fraction``), or
a stereo whose views barely agree (``min_agreement``) and that the pointmap cloud does not cover
(``min_overlap``) make it fall back to the pointmap cloud alone, with the reason in the result;
a pointmap cloud that does not cover a stereo whose views agree is left out of the merge.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wildsplat.clean import Mask, budget_cloud, voxel_downsample
from wildsplat.dense import DenseConfig, DenseResult, dense_cloud
from wildsplat.errors import WildsplatError, check_range
from wildsplat.geometry import Sim3, rotation_angle_deg, umeyama
from wildsplat.reconstruction import DenseCloud, Reconstruction
from wildsplat.splat.mesh import open3d
from wildsplat.triangulate import TriangulateConfig, Triangulation, Triangulator, match_images, triangulate

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


@dataclass(frozen=True)
class HybridConfig:
    triangulate: TriangulateConfig = field(default_factory=TriangulateConfig)
    """How the points are triangulated at the pointmap poses (min angle 0.5 degrees, max reprojection error 12 px by default)."""
    compare: bool = True
    """Run the other triangulator too and report its counts (its points are not used)."""
    min_points: int = 1000
    """Fewer triangulated points than this fall back to the pointmap cloud."""
    min_view_fraction: float = 0.5
    """Fewer images than this share that observe any triangulated point fall back to the pointmap
    cloud too."""
    min_agreement: float = 0.15
    """A stereo whose views agree on less than this mean share of an image's depths (``agreement``)
    falls back to the pointmap cloud too, when that cloud does not cover it either
    (``min_overlap``): its views must agree within 1 px, which poses that disagree with each
    other leave nothing to agree on.
    Where the pointmap cloud still covers the stereo, the two are merged. dtu24, 10 views: 0.39 at
    the true poses, 0.41 at the pointmap poses, 0.10 and 0.03 with 0.1 and 0.5 degrees of noise on
    the true poses (docs/BENCHMARKS.md)."""
    icp_coarse: float = 0.02
    """Correspondence distance of the scaled point-to-point ICP, as a share of the target cloud's
    extent (the 90th percentile distance from its median point)."""
    icp_fine: float = 0.005
    """Correspondence distance of the point-to-plane ICP that follows, same unit."""
    icp_iterations: int = 50
    """Iterations of each of the two ICP stages at most."""
    icp_points: int = 100_000
    """Both clouds are voxel-downsampled to about this many points for the ICP."""
    min_overlap: float = 0.5
    """The pointmap cloud is merged only when the aligned cloud covers this share of the target
    (``Icp.overlap``; dtu24, 10 views: 0.995 at the pointmap poses); below, the clouds do not
    describe the same surface, and the one whose views disagree is dropped (``min_agreement``)."""
    max_points: int = 2_000_000
    """The merged cloud is voxel-downsampled to about this many points."""

    def __post_init__(self) -> None:
        check_range("min_points", self.min_points, 0)
        check_range("min_view_fraction", self.min_view_fraction, 0.0, 1.0)
        check_range("min_agreement", self.min_agreement, 0.0, 1.0)
        check_range("icp_coarse", self.icp_coarse, 0.0, low_open=True)
        check_range("icp_fine", self.icp_fine, 0.0, low_open=True)
        check_range("icp_iterations", self.icp_iterations, 1)
        check_range("icp_points", self.icp_points, 100)
        check_range("min_overlap", self.min_overlap, 0.0, 1.0)
        check_range("max_points", self.max_points, 1)


@dataclass
class Icp:
    transform: Sim3
    fitness: float
    """Share of the source points within the fine correspondence distance of the target."""
    rmse: float
    """RMS distance of those inlier correspondences, in the target's units."""
    overlap: float
    """Share of the target's points within the coarse distance of the aligned source: the source
    may hold more (a pointmap cloud reaches where the stereo found nothing), but it must cover
    the target where both see the surface."""

    def as_dict(self) -> dict[str, float]:
        sim = self.transform
        return {
            "fitness": round(self.fitness, 4),
            "overlap": round(self.overlap, 4),
            "rmse": self.rmse,
            "scale": sim.scale,
            "rotation_deg": rotation_angle_deg(sim.R),
            "translation": float(np.linalg.norm(sim.t)),
        }


@dataclass
class HybridResult:
    reconstruction: Reconstruction
    """The poses with the triangulated points; its ``dense`` is the merged cloud."""
    counts: dict[str, int | None]
    """Points at every stage: pointmap cloud, triangulated (both triangulators), stereo, aligned
    (pointmap points the ICP matched), merged."""
    fallback: str | None
    """Why the merged cloud is the pointmap cloud alone, when it is."""
    icp: Icp | None
    triangulations: dict[str, dict[str, Any]]
    """Counts and timings of each triangulator, or its error."""
    stereo: DenseResult | None
    timings: dict[str, float]


def extent(xyz: NDArray[np.floating]) -> float:
    """The 90th percentile distance from the median point: a size that outliers do not inflate."""
    xyz = np.asarray(xyz, np.float64)
    return float(np.percentile(np.linalg.norm(xyz - np.median(xyz, axis=0), axis=1), 90))


def icp(source: DenseCloud, target: DenseCloud, cfg: HybridConfig = HybridConfig()) -> Icp:
    """The similarity that brings ``source`` onto ``target``: scaled point-to-point ICP at the coarse
    distance, then rigid point-to-plane ICP at the fine one (Open3D), both from the identity."""
    o3d = open3d("the hybrid method's ICP")
    size = extent(target.xyz)

    def cloud(c: DenseCloud) -> Any:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(budget_cloud(c, cfg.icp_points).xyz, np.float64)))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * cfg.icp_fine * size, max_nn=30))
        return pc

    src, dst = cloud(source), cloud(target)
    reg = o3d.pipelines.registration
    criteria = reg.ICPConvergenceCriteria(max_iteration=cfg.icp_iterations)
    coarse = reg.registration_icp(
        src, dst, cfg.icp_coarse * size, np.eye(4), reg.TransformationEstimationPointToPoint(with_scaling=True), criteria
    )
    T = np.asarray(coarse.transformation)
    scale = float(np.cbrt(np.linalg.det(T[:3, :3])))
    src.transform(T)
    fine = reg.registration_icp(src, dst, cfg.icp_fine * size, np.eye(4), reg.TransformationEstimationPointToPlane(), criteria)
    F = np.asarray(fine.transformation)
    R = F[:3, :3] @ (T[:3, :3] / scale)
    t = F[:3, :3] @ T[:3, 3] + F[:3, 3]
    src.transform(F)
    overlap = reg.evaluate_registration(dst, src, cfg.icp_coarse * size).fitness
    return Icp(Sim3(scale, R, t), float(fine.fitness), float(fine.inlier_rmse), float(overlap))


def transformed(cloud: DenseCloud, sim: Sim3) -> DenseCloud:
    normals = None if cloud.normals is None else (cloud.normals.astype(np.float64) @ sim.R.T).astype(np.float32)
    return DenseCloud(
        sim.apply(cloud.xyz.astype(np.float64)).astype(np.float32), cloud.rgb, cloud.confidence, normals, cloud.views
    )


def merge(a: DenseCloud, b: DenseCloud, voxel: float, max_points: int) -> DenseCloud:
    """Both clouds on one voxel grid (one point per occupied voxel), then within ``max_points``."""
    both = DenseCloud(np.concatenate([a.xyz, b.xyz]), np.concatenate([a.rgb, b.rgb]))
    return budget_cloud(voxel_downsample(both, voxel), max_points)


def spacing(xyz: NDArray[np.floating], sample: int = 20_000) -> float:
    """Median distance from a point to its nearest neighbour (on a sample)."""
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, np.float64)
    pick = np.random.default_rng(0).choice(len(xyz), min(sample, len(xyz)), replace=False)
    d, _ = cKDTree(xyz).query(xyz[pick], k=2)
    return float(np.median(d[:, 1]))


def into_frame(pointmap: Reconstruction, rec: Reconstruction) -> DenseCloud:
    """The pointmap model's cloud in ``rec``'s frame: the similarity between the two models'
    camera centres (by image name), the identity when ``rec``'s poses are the pointmap model's."""
    if pointmap.dense is None:
        raise WildsplatError("the pointmap model has no dense cloud")
    ours = rec.image_by_name()
    common = [im for im in pointmap.images.values() if im.name in ours]
    if len(common) < 3:
        raise WildsplatError(f"the pointmap pipeline posed {len(common)} of the images (3 needed to bring its cloud over)")
    sim = umeyama(np.stack([im.center for im in common]), np.stack([ours[im.name].center for im in common]))
    return transformed(pointmap.dense, sim)


def _colmap_cuda() -> bool:
    import pycolmap

    return bool(getattr(pycolmap, "has_cuda", False))


def _triangulations(
    rec: Reconstruction, image_dir: Path, cfg: HybridConfig, progress: bool
) -> tuple[Triangulation, dict[str, dict[str, Any]]]:
    """The triangulation the method builds on, and the counts of both triangulators (on the same
    matches) for the report."""
    timings: dict[str, float] = {}
    matched = match_images(rec, image_dir, cfg.triangulate, progress, timings)
    main = triangulate(rec, image_dir, cfg.triangulate, progress, matched)
    main.timings.update(timings)
    report: dict[str, dict[str, Any]] = {cfg.triangulate.triangulator: {**main.counts, "timings": main.timings, "used": True}}
    if cfg.compare:
        other: Triangulator = "colmap" if cfg.triangulate.triangulator == "own" else "own"
        try:
            extra = triangulate(
                rec, image_dir, replace(cfg.triangulate, triangulator=other, refine_poses=False), progress, matched
            )
            report[other] = {**extra.counts, "timings": extra.timings, "used": False}
        except WildsplatError as exc:
            report[other] = {"error": str(exc), "used": False}
    return main, report


def catastrophe(counts: dict[str, Any], cfg: HybridConfig) -> str | None:
    """Why a triangulation is too sparse to build on, or None."""
    if counts["points"] < cfg.min_points:
        return f"only {counts['points']} points triangulated (at least {cfg.min_points} needed)"
    if counts["images_observing"] < cfg.min_view_fraction * counts["images"]:
        return (
            f"only {counts['images_observing']} of {counts['images']} images observe a triangulated point "
            f"(at least {cfg.min_view_fraction:.0%} needed)"
        )
    return None


def agreement(stereo: DenseResult) -> float:
    """The stereo's mean share of an image's depths that enough other views agree with."""
    shares = [float(i["agreement"]) for i in stereo.images.values()]  # type: ignore[arg-type]
    return float(np.mean(shares)) if shares else 0.0


def disagreement(stereo: DenseResult, cfg: HybridConfig) -> str | None:
    """Why the stereo's views disagree too much to trust the poses, or None."""
    share = agreement(stereo)
    if share < cfg.min_agreement:
        return (
            f"the stereo's views agree on {share:.1%} of their depths (at least {cfg.min_agreement:.0%} needed): "
            "the poses disagree with each other"
        )
    return None


def hybrid_cloud(
    rec: Reconstruction,
    image_dir: Path,
    pointmap: DenseCloud | None,
    cfg: HybridConfig = HybridConfig(),
    dense: DenseConfig | None = None,
    masks: dict[int, Mask] | None = None,
    progress: bool = True,
) -> HybridResult:
    """Triangulation and stereo along ``rec``'s (undistorted) poses, merged with ``pointmap`` (the
    pointmap cloud in ``rec``'s frame, or None); ``dense`` configures the stereo. Raises when too
    few points triangulate and no pointmap cloud is there to fall back to."""
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    tri, report = _triangulations(rec, image_dir, cfg, progress)
    timings["triangulation"] = time.perf_counter() - t0
    points = tri.reconstruction
    counts: dict[str, int | None] = {"pointmap_cloud": None if pointmap is None else len(pointmap)}
    counts.update({f"triangulated_{k}": v.get("points") for k, v in report.items()})
    counts.update(stereo=None, aligned=None, merged=None)
    why = catastrophe(tri.counts, cfg)
    if why is not None and pointmap is None:
        raise WildsplatError(f"the hybrid method broke: {why}, and there is no pointmap cloud to fall back to")
    stereo: DenseResult | None = None
    if why is None:
        cuda = "which this pycolmap has, but wildsplat does not call it" if _colmap_cuda() else "which this pycolmap lacks"
        log.info("hybrid: multi-view stereo by our CPU stereo (COLMAP's PatchMatch needs CUDA, %s)", cuda)
        t0 = time.perf_counter()
        try:
            stereo = dense_cloud(points, image_dir, dense or DenseConfig(), masks, progress)
            counts["stereo"] = len(stereo.cloud)
        except WildsplatError as exc:
            log.warning("hybrid: the stereo along the poses failed (%s); the triangulated points stand in for it", exc)
        timings["stereo"] = time.perf_counter() - t0
    match: Icp | None = None
    target = stereo.cloud if stereo is not None else points.sparse_cloud()
    merged = target
    if why is None and pointmap is not None:
        t0 = time.perf_counter()
        match = icp(pointmap, target, cfg)
        timings["icp"] = time.perf_counter() - t0
        log.info(
            "hybrid: ICP of the pointmap cloud, fitness %.3f, overlap %.3f, RMSE %.4g, scale %.4f",
            match.fitness,
            match.overlap,
            match.rmse,
            match.transform.scale,
        )
        if match.overlap >= cfg.min_overlap:
            counts["aligned"] = round(match.fitness * len(pointmap))
            t0 = time.perf_counter()
            merged = merge(transformed(pointmap, match.transform), target, spacing(target.xyz), cfg.max_points)
            timings["merge"] = time.perf_counter() - t0
        elif stereo is not None and (why := disagreement(stereo, cfg)) is not None:
            why += f", and the pointmap cloud covers only {match.overlap:.0%} of the stereo cloud"
        else:
            log.warning(
                "hybrid: the pointmap cloud does not cover the stereo cloud (%.0f%% of it after the ICP, %.0f%% "
                "needed): left out",
                100 * match.overlap,
                100 * cfg.min_overlap,
            )
    if why is not None:
        assert pointmap is not None
        log.warning("hybrid: %s; the cloud is the pointmap cloud alone", why)
        counts["merged"] = len(pointmap)
        return HybridResult(replace(points, dense=pointmap), counts, why, match, report, stereo, timings)
    counts["merged"] = len(merged)
    return HybridResult(replace(points, dense=merged), counts, None, match, report, stereo, timings)
