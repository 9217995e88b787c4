"""The dense stage: multi-view stereo along solved cameras, on a CPU, for the splats to start from.

1. **Source views** (``source_views``): each registered image takes the ``sources`` images that
   share the most sparse points with it seen under a triangulation angle between ``min_angle``
   and ``max_angle`` degrees, from a distance within a factor ``max_distance_ratio`` of its own.
2. **A depth map per image**, bounded by the depths of the sparse points it sees:
   ``planesweep`` (``depth_map``) sweeps fronto-parallel planes, uniform in inverse depth, through the image;
   each source is warped onto it by the plane's homography and scored by normalised
   cross-correlation (which an exposure change does not move), the best ``best_of`` sources
   averaged (so that a view occluded at a pixel does not veto it), the best plane refined by a
   parabola. ``sgbm`` (``sgbm_depths``, the default) is the pointmap source's rectified-pair
   semi-global matching along the poses, the median depth over the pairs of the image with its
   sources; the images it cannot match take the plane sweep.
3. **Geometric consistency and fusion** (``fuse``): a pixel's depth is kept where at least
   ``min_views`` other views' depth maps agree with it (the point projected into the other view,
   that view's depth there lifted back, lands within ``pixel_tolerance`` pixels and
   ``depth_tolerance`` relative depth of where it started); the kept point is the mean of the
   agreeing ones, with the image's colour, the depth map's normal, the number of views that
   agree and the matching score as its confidence. Pixels another image has already fused are
   skipped, so a surface seen by many images is not repeated as many times.
Masks, when given, restrict the depth maps to the object.

Over 400 lines: the two depth sources (plane sweep, rectified SGBM pairs), the check across
views and the fusion share ``DenseConfig`` and ``DepthMap``; apart, each part would import the
others' types.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from wildsplat.clean import Mask, budget_cloud
from wildsplat.errors import WildsplatError, check_range
from wildsplat.executor import Executor, ExecutorConfig
from wildsplat.interrupt import thread_map
from wildsplat.pointmap.stereo import StereoConfig, StereoSource
from wildsplat.reconstruction import OPENCV_TO_COLMAP_PIXEL, DenseCloud, Reconstruction
from wildsplat.sfm.features import read_image

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
DepthMethod = Literal["planesweep", "sgbm"]


@dataclass(frozen=True)
class DenseConfig:
    method: DepthMethod = "sgbm"
    """How each depth map is made: ``sgbm`` (rectified pairs, semi-global matching; images no pair
    matched, and sets of more than one camera, take the plane sweep) or ``planesweep`` (multi-view,
    normalised cross-correlation). sgbm measured more complete and faster (docs/BENCHMARKS.md)."""
    sources: int = 4
    """Source views per image."""
    min_angle: float = 5.0
    """Smallest triangulation angle (degrees) of a shared sparse point that makes it count for a
    source view: below it depth is noise."""
    max_angle: float = 30.0
    """Largest such angle: beyond it the views see the surface too differently to match windows."""
    max_distance_ratio: float = 2.0
    """A source view's distance to the shared points may differ from the image's by this factor."""
    planes: int = 192
    """Depth hypotheses of the plane sweep, uniform in inverse depth."""
    window: int = 7
    """Side of the matching window in pixels (odd)."""
    levels: int = 2
    """Image pyramid levels of the plane sweep: each coarser one fills what the finer left empty."""
    best_of: int = 2
    """The plane sweep averages the scores of this many best-matching sources per pixel."""
    min_score: float = 0.5
    """Smallest averaged cross-correlation a depth needs."""
    min_texture: float = 0.01
    """Smallest standard deviation of the window's intensity (0 to 1) a pixel needs: a uniform
    window (sky, a white wall) matches every depth."""
    min_views: int = 2
    """Other views that must agree with a depth for it to enter the cloud."""
    depth_tolerance: float = 0.01
    """Relative depth difference within which two views agree."""
    pixel_tolerance: float = 1.0
    """Forward-backward reprojection error (pixels) within which two views agree."""
    max_points: int = 2_000_000
    """The fused cloud is voxel-downsampled to about this many points."""
    min_points: int = 1_000
    """A fused cloud with fewer points, or with fewer than the sparse points, is a failure: the
    splats start from the sparse points."""
    max_memory_gb: float = 6.0
    """Configurations whose estimated peak memory exceeds this are refused before they start."""
    threads: int = 1
    """Depth maps computed at once."""
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    """Where the plane sweep's depth maps are computed: threads here, or Ray tasks (the same maps);
    the ``sgbm`` pairs run where ``stereo.executor`` says."""
    stereo: StereoConfig = field(default_factory=StereoConfig)
    """The ``sgbm`` method's pair stereo."""

    def __post_init__(self) -> None:
        check_range("sources", self.sources, 1)
        check_range("min_angle", self.min_angle, 0.0, 90.0)
        check_range("max_angle", self.max_angle, self.min_angle, 180.0)
        check_range("max_distance_ratio", self.max_distance_ratio, 1.0)
        check_range("planes", self.planes, 8)
        check_range("window", self.window, 3)
        if self.window % 2 == 0:
            raise WildsplatError(f"window must be odd, got {self.window}")
        check_range("levels", self.levels, 1, 4)
        check_range("best_of", self.best_of, 1)
        check_range("min_score", self.min_score, -1.0, 1.0)
        check_range("min_texture", self.min_texture, 0.0)
        check_range("min_views", self.min_views, 1)
        check_range("depth_tolerance", self.depth_tolerance, 0.0)
        check_range("pixel_tolerance", self.pixel_tolerance, 0.0)
        check_range("max_points", self.max_points, 1)
        check_range("min_points", self.min_points, 0)
        check_range("max_memory_gb", self.max_memory_gb, 0.0)
        check_range("threads", self.threads, 1)


@dataclass
class DepthMap:
    depth: NDArray[np.float32]
    """Camera-frame depth per pixel, 0 where there is none."""
    score: NDArray[np.float32]
    """The matching score of that depth (cross-correlation, or SGBM's texture confidence)."""


@dataclass
class DenseResult:
    cloud: DenseCloud
    counts: dict[str, int]
    timings: dict[str, float]
    dropped: dict[str, str]
    """Images that gave no depth map, and why."""
    images: dict[str, dict[str, object]]
    """Per image: its source views, the fraction of its pixels with a depth (``valid``) and the
    fraction of those that ``min_views`` other views agree with (``agreement``)."""
    depths: dict[str, DepthMap]


def _pixels(h: int, w: int) -> Array:
    """COLMAP pixel centres ``(H*W, 2)`` in row-major order."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([xs.ravel(), ys.ravel()], 1) + OPENCV_TO_COLMAP_PIXEL


def source_views(rec: Reconstruction, cfg: DenseConfig) -> tuple[dict[int, list[int]], dict[int, str]]:
    """Source image ids per image id, best first, and why the images without any have none."""
    centers = {iid: im.center for iid, im in rec.images.items()}
    score: dict[int, dict[int, int]] = {iid: {} for iid in rec.images}
    lo, hi = math.radians(cfg.min_angle), math.radians(cfg.max_angle)
    for p in rec.points3D.values():
        seen = sorted({int(i) for i in p.track[:, 0] if int(i) in centers})
        if len(seen) < 2:
            continue
        rays = np.stack([p.xyz - centers[i] for i in seen])
        dist = np.linalg.norm(rays, axis=1)
        unit = rays / dist[:, None]
        angle = np.arccos(np.clip(unit @ unit.T, -1.0, 1.0))
        ratio = dist[:, None] / dist[None, :]
        good = (angle >= lo) & (angle <= hi) & (ratio <= cfg.max_distance_ratio) & (ratio >= 1 / cfg.max_distance_ratio)
        for a, ia in enumerate(seen):
            row = score[ia]
            for b in np.flatnonzero(good[a]):
                row[seen[b]] = row.get(seen[b], 0) + 1
    sources, why = {}, {}
    for iid, row in score.items():
        best = sorted(row, key=lambda j: (-row[j], j))[: cfg.sources]
        if best:
            sources[iid] = best
        else:
            why[iid] = (
                f"no other image shares a sparse point seen {cfg.min_angle:g}-{cfg.max_angle:g} degrees apart "
                "at a similar distance"
            )
    return sources, why


def depth_range(rec: Reconstruction, iid: int) -> tuple[float, float] | None:
    """Near and far bound of the depths of image ``iid``: its sparse points' 1st and 99th
    percentile, widened by a quarter; None when it sees fewer than 10 in front of it."""
    im = rec.images[iid]
    ids = [int(i) for i in im.point3D_ids if int(i) in rec.points3D]
    if len(ids) < 10:
        return None
    z = (np.stack([rec.points3D[i].xyz for i in ids]) @ im.R.T + im.tvec)[:, 2]
    z = z[z > 0]
    if len(z) < 10:
        return None
    near, far = np.percentile(z, [1, 99])
    return float(near) * 0.75, float(far) * 1.25


def _opencv_K(rec: Reconstruction, iid: int, scale: float = 1.0) -> Array:
    """The intrinsics of image ``iid`` in OpenCV pixels of the image resized by ``scale``."""
    K = rec.cameras[rec.images[iid].camera_id].K.copy()
    K[:2] *= scale
    K[:2, 2] -= OPENCV_TO_COLMAP_PIXEL
    return K


def _local_stats(img: NDArray[np.float32], window: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    mean = np.asarray(cv2.boxFilter(img, cv2.CV_32F, (window, window), borderType=cv2.BORDER_REFLECT), np.float32)
    square = np.asarray(cv2.boxFilter(img * img, cv2.CV_32F, (window, window), borderType=cv2.BORDER_REFLECT), np.float32)
    return mean, np.maximum(square - mean * mean, np.float32(0.0))


def plane_sweep(
    rec: Reconstruction,
    iid: int,
    srcs: list[int],
    grays: dict[int, NDArray[np.float32]],
    bounds: tuple[float, float],
    cfg: DenseConfig,
    mask: Mask | None = None,
    scale: float = 1.0,
) -> DepthMap:
    """The depth map of image ``iid`` from its sources ``srcs`` (``grays``: intensities 0 to 1, the
    images resized by ``scale``)."""
    from wildsplat import dense_kernels

    ref = grays[iid]
    h, w = ref.shape
    win = cfg.window
    mean_r, var_r = _local_stats(ref, win)
    textured = var_r >= cfg.min_texture**2
    if mask is not None:
        textured &= mask
    Kr_inv = np.linalg.inv(_opencv_K(rec, iid, scale))
    Rr, tr = rec.images[iid].R, rec.images[iid].tvec
    inv_depths = np.linspace(1 / bounds[0], 1 / bounds[1], cfg.planes)
    k = min(cfg.best_of, len(srcs))
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    pixels = np.stack([xs, ys, np.ones_like(xs)]).reshape(3, -1)
    relative = []  # per source: Ks R Kr^-1 p for every reference pixel p, and Ks t (dense_kernels.plane_maps)
    for s in srcs:
        Rs, ts = rec.images[s].R, rec.images[s].tvec
        R = Rs @ Rr.T
        Ks = _opencv_K(rec, s, scale)
        relative.append(((Ks @ R @ Kr_inv @ pixels).reshape(3, h, w), Ks @ (ts - R @ tr)))
    mx, my = np.empty((h, w), np.float32), np.empty((h, w), np.float32)
    # The best plane so far per pixel, its score and its neighbours' (for the parabola); no cost
    # volume is kept: reading one across its planes costs more than the sweep.
    s0, sm, sp, prev = (np.full((h, w), -1.0, np.float32) for _ in range(4))
    idx = np.zeros((h, w), np.int64)
    best = np.empty((k, h, w), np.float32)
    for d, inv in enumerate(inv_depths):
        best.fill(-1.0)
        for n, (a, c) in enumerate(relative):
            # Pixels of the plane z = 1 / inv in the reference map to the source by a homography.
            dense_kernels.plane_maps(a, c, inv, mx, my)
            warped = np.asarray(
                cv2.remap(grays[srcs[n]], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0),
                np.float32,
            )
            # One three-channel box filter instead of three: the source's mean, its square's and the product's.
            sums = np.asarray(
                cv2.boxFilter(
                    cv2.merge([warped, warped * warped, ref * warped]), cv2.CV_32F, (win, win), borderType=cv2.BORDER_REFLECT
                ),
                np.float32,
            )
            dense_kernels.insert_ncc(sums, warped, mean_r, var_r, best)
        dense_kernels.keep_best_plane(best, d, s0, sm, sp, prev, idx)
    inner = (idx > 0) & (idx < cfg.planes - 1)
    curvature = sm - 2 * s0 + sp
    offset = np.where(inner & (curvature < 0), 0.5 * (sm - sp) / np.where(curvature < 0, curvature, -1.0), 0.0)
    inv = np.interp(idx + np.clip(offset, -0.5, 0.5), np.arange(cfg.planes), inv_depths)
    ok = textured & inner & (s0 >= cfg.min_score)
    depth = np.where(ok, 1.0 / inv, 0.0).astype(np.float32)
    return DepthMap(depth, np.where(ok, s0, 0.0).astype(np.float32))


def depth_map(
    rec: Reconstruction,
    iid: int,
    srcs: list[int],
    pyramid: list[dict[int, NDArray[np.float32]]],
    bounds: tuple[float, float],
    cfg: DenseConfig,
    mask: Mask | None = None,
) -> DepthMap:
    """The plane-sweep depth map of image ``iid`` over an image pyramid (``pyramid[k]``: the grey
    images halved ``k`` times): each coarser level, whose window spans twice the pixels, fills the
    pixels the finer ones left without a depth (weakly textured surfaces)."""
    h, w = pyramid[0][iid].shape
    best: DepthMap | None = None
    for level, grays in enumerate(pyramid):
        small = None
        if mask is not None:
            small = cv2.resize(mask.astype(np.uint8), grays[iid].shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
        dm = plane_sweep(rec, iid, srcs, grays, bounds, cfg, small, 0.5**level)
        if level:
            dm = DepthMap(
                np.asarray(cv2.resize(dm.depth, (w, h), interpolation=cv2.INTER_NEAREST), np.float32),
                np.asarray(cv2.resize(dm.score, (w, h), interpolation=cv2.INTER_NEAREST), np.float32),
            )
            if mask is not None:
                dm.depth[~mask] = 0.0
        if best is None:
            best = dm
        else:
            fill = (best.depth == 0) & (dm.depth > 0)
            best.depth[fill], best.score[fill] = dm.depth[fill], dm.score[fill]
    assert best is not None
    return best


def _camera_key(rec: Reconstruction, iid: int) -> tuple[int, int, float, float]:
    c = rec.cameras[rec.images[iid].camera_id]
    return c.width, c.height, round(c.focal[0], 3), round(c.focal[1], 3)


def _depth_job(
    rec: Reconstruction,
    iid: int,
    srcs: list[int],
    pyramid: list[dict[int, NDArray[np.float32]]],
    cfg: DenseConfig,
    mask: Mask | None,
) -> DepthMap | str:
    """Image ``iid``'s plane-sweep depth map, or why it has none: one job of ``dense_cloud``."""
    bounds = depth_range(rec, iid)
    if bounds is None:
        return "it sees fewer than 10 sparse points: no depth range"
    return depth_map(rec, iid, srcs, pyramid, bounds, cfg, mask)


def sgbm_depths(
    rec: Reconstruction,
    ids: list[int],
    sources: dict[int, list[int]],
    images: dict[int, NDArray[np.uint8]],
    cfg: DenseConfig,
    masks: dict[int, Mask] | None,
    progress: bool,
) -> tuple[dict[int, DepthMap], dict[int, str]]:
    """Depth maps by rectified-pair SGBM along the poses (one camera for all images): per image,
    the median over its pairs with its sources; and why the images without one have none."""
    index = {iid: k for k, iid in enumerate(ids)}
    stereo = StereoSource(cfg.stereo, focal_prior=rec.cameras[rec.images[ids[0]].camera_id].focal[0])
    poses = {index[i]: (rec.images[i].R, rec.images[i].tvec) for i in ids}
    wanted = [(index[i], index[s]) for i in ids for s in sources.get(i, [])]
    predicted = stereo.depths([images[i] for i in ids], wanted, progress, poses)
    per_image: dict[int, list[NDArray[np.float32]]] = {}
    conf: dict[int, NDArray[np.float32]] = {}
    for pd in predicted:
        a = ids[pd.i]
        (R1, t1), (R2, t2) = poses[pd.i], poses[pd.j]
        baseline = float(np.linalg.norm(t2 - R2 @ R1.T @ t1))  # the pairs' depths have a unit baseline
        z = baseline * pd.depth
        per_image.setdefault(a, []).append(np.where((pd.conf > 0) & np.isfinite(z), z, np.nan).astype(np.float32))
        conf[a] = np.maximum(conf.get(a, 0.0), pd.conf)
    out, why = {}, {}
    for iid in ids:
        if iid not in per_image:
            why[iid] = "no pair of it with a source view could be matched densely"
            continue
        stack = np.stack(per_image[iid])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # pixels no pair matched: NaN, as wanted
            z = np.nanmedian(stack, axis=0) if len(stack) > 1 else stack[0]
        ok = np.isfinite(z) & (z > 0)
        if masks is not None and iid in masks:
            ok &= masks[iid]
        out[iid] = DepthMap(np.where(ok, z, 0.0).astype(np.float32), np.where(ok, conf[iid], 0.0).astype(np.float32))
    return out, why


def _normals(depth: NDArray[np.float32], rays: Array) -> Array:
    """Camera-frame unit normals ``(H*W, 3)`` from the depth map's neighbours, facing the camera;
    along the ray where the neighbours give none (a single pixel)."""
    h, w = depth.shape
    X = (rays * depth.reshape(-1, 1).astype(np.float64)).reshape(h, w, 3)
    n = np.cross(np.gradient(X, axis=1), np.gradient(X, axis=0)).reshape(-1, 3)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 1e-12, n / np.maximum(length, 1e-12), rays / np.linalg.norm(rays, axis=1, keepdims=True))
    n *= -np.sign((n * rays).sum(1, keepdims=True) + 1e-12)
    return n


@dataclass
class _Agreement:
    """What the other views say of one image's depths: its pixels with a depth (``sel``), each
    one's summed 3D point over the agreeing views and their number, the partners' pixels and
    which agree, and the depth map's normals (world frame)."""

    sel: NDArray[np.int64]
    total: Array
    count: NDArray[np.int64]
    partners: list[tuple[int, NDArray[np.int64], NDArray[np.bool_]]]
    normals: Array


def _agreement(rec: Reconstruction, depths: dict[int, DepthMap], neighbours: list[int], iid: int, cfg: DenseConfig) -> _Agreement:
    im = rec.images[iid]
    cam = rec.cameras[im.camera_id]
    dm = depths[iid]
    h, w = dm.depth.shape
    pix = _pixels(h, w)
    z = dm.depth.ravel().astype(np.float64)
    sel = np.flatnonzero(z > 0)
    rays = cam.pixels_to_rays(pix)
    X = im.backproject(cam, pix[sel], z[sel])
    total = X.copy()
    count = np.zeros(len(sel), np.int64)
    partners = []
    for j in neighbours:
        if j not in depths:
            continue
        other, cam_j = rec.images[j], rec.cameras[rec.images[j].camera_id]
        with np.errstate(divide="ignore", invalid="ignore"):  # points behind the other camera: dropped below
            q, zj = other.project(cam_j, X)
        qi = np.floor(q).astype(np.int64)  # COLMAP pixel (x, y) lies in pixel floor(x), floor(y)
        inside = (zj > 0) & (qi[:, 0] >= 0) & (qi[:, 0] < cam_j.width) & (qi[:, 1] >= 0) & (qi[:, 1] < cam_j.height)
        flat = np.where(inside, qi[:, 1] * cam_j.width + qi[:, 0], 0)
        dj = np.where(inside, depths[j].depth.ravel()[flat], 0.0).astype(np.float64)
        has = dj > 0
        Xj = np.zeros_like(X)
        Xj[has] = other.backproject(cam_j, qi[has] + OPENCV_TO_COLMAP_PIXEL, dj[has])
        with np.errstate(divide="ignore", invalid="ignore"):
            back, zb = im.project(cam, Xj)
        agree = has & (np.linalg.norm(back - pix[sel], axis=1) <= cfg.pixel_tolerance)
        agree &= np.abs(zb - z[sel]) <= cfg.depth_tolerance * z[sel]
        total[agree] += Xj[agree]
        count += agree
        partners.append((j, flat, agree))
    return _Agreement(sel, total, count, partners, _normals(dm.depth, rays)[sel] @ im.R)


def _fusion_batch(cfg: DenseConfig) -> int:
    """Images whose agreements ``fuse`` holds at once (and ``estimate_dense_memory`` counts)."""
    return 2 * cfg.threads


def fuse(
    rec: Reconstruction,
    depths: dict[int, DepthMap],
    neighbours: dict[int, list[int]],
    images: dict[int, NDArray[np.uint8]],
    cfg: DenseConfig,
) -> tuple[DenseCloud, dict[int, float]]:
    """The fused cloud and, per image, the fraction of its depths that ``min_views`` views agree with.

    Images in name order claim their agreeing pixels and their partners' (``used``), so a surface
    point is fused once. That claiming is the only ordered part: the agreements, nearly all of the
    time, run on ``cfg.threads`` threads, a few images ahead of the claiming so that the partners'
    pixel lists of only those are held."""
    used = {iid: np.zeros(dm.depth.size, bool) for iid, dm in depths.items()}
    parts: list[tuple[Array, NDArray[np.uint8], Array, NDArray[np.float32], NDArray[np.uint8]]] = []
    agreement = {}
    order = sorted(depths, key=lambda i: rec.images[i].name)
    ahead = _fusion_batch(cfg)
    for start in range(0, len(order), ahead):
        batch = order[start : start + ahead]
        found = thread_map(lambda i: _agreement(rec, depths, neighbours.get(i, []), i, cfg), batch, cfg.threads)
        for iid, a in zip(batch, found, strict=True):
            kept = a.count >= cfg.min_views
            agreement[iid] = float(kept.mean()) if len(a.sel) else 0.0
            fresh = kept & ~used[iid][a.sel]
            for j, flat, agree in a.partners:
                used[j][flat[agree & fresh]] = True
            used[iid][a.sel[fresh]] = True
            parts.append(
                (
                    a.total[fresh] / (a.count[fresh] + 1)[:, None],
                    images[iid].reshape(-1, 3)[a.sel[fresh]],
                    a.normals[fresh],
                    depths[iid].score.ravel()[a.sel[fresh]],
                    np.minimum(a.count[fresh], 255).astype(np.uint8),
                )
            )
    if not parts:
        return DenseCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)), agreement
    xyz, rgb, nrm, score, views = (np.concatenate(c) for c in zip(*parts, strict=True))
    return DenseCloud(xyz.astype(np.float32), rgb, score.astype(np.float32), nrm.astype(np.float32), views), agreement


def estimate_dense_memory(rec: Reconstruction, cfg: DenseConfig) -> float:
    """Peak memory estimate in GB: every image in colour, grey and depth, the fusion's per-pixel
    arrays of the images it holds at once (``fuse``), and each running depth map's working arrays."""
    pixels = [rec.cameras[im.camera_id].width * rec.cameras[im.camera_id].height for im in rec.images.values()]
    largest = max(pixels, default=0)
    held = sum(pixels) * (3 + 4 + 8 + 1)
    sweep = largest * (4 * (30 + cfg.best_of) + 24 * cfg.sources + 8)  # + each source's pixel map (plane_sweep)
    per_map = sweep if cfg.method == "planesweep" else largest * 200
    fusion = largest * 8 * 30 * _fusion_batch(cfg)
    return (held + cfg.threads * per_map + fusion) / 1e9


def dense_cloud(
    rec: Reconstruction,
    image_dir: Path,
    cfg: DenseConfig = DenseConfig(),
    masks: dict[int, Mask] | None = None,
    progress: bool = True,
) -> DenseResult:
    """The fused multi-view stereo cloud of the undistorted model ``rec`` and its images in
    ``image_dir``; ``masks`` (by image id, at the images' size) restrict the depth maps."""
    t0 = time.perf_counter()
    if any(c.has_distortion for c in rec.cameras.values()):
        raise WildsplatError("dense stereo needs undistorted cameras: give it the exported model (sparse/0)")
    need = estimate_dense_memory(rec, cfg)
    if need > cfg.max_memory_gb:
        raise WildsplatError(
            f"dense stereo of {len(rec.images)} images would need about {need:.1f} GB "
            f"(at most {cfg.max_memory_gb:g}): use fewer threads or smaller images"
        )
    ids = sorted(rec.images, key=lambda i: rec.images[i].name)
    sources, dropped = source_views(rec, cfg)
    images = {i: read_image(image_dir / rec.images[i].name) for i in ids}
    t_depth = time.perf_counter()
    depths: dict[int, DepthMap] = {}
    if cfg.method == "sgbm":
        if len({_camera_key(rec, i) for i in ids}) == 1:
            depths, why = sgbm_depths(rec, ids, sources, images, cfg, masks, progress)
            unpaired = [i for i in why if i not in dropped]  # the dropped have no source to sweep with either
            if unpaired:
                log.info("dense: %d image(s) that no pair matched take the plane sweep", len(unpaired))
        else:
            log.info(
                "dense: the images have more than one camera, which rectified pairs need; the plane sweep makes every depth map"
            )
    todo = [i for i in ids if i not in depths and i not in dropped]
    if todo:
        grey = {i: np.asarray(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), np.float32) / np.float32(255) for i, im in images.items()}
        pyramid = [grey]
        for _ in range(cfg.levels - 1):
            pyramid.append({i: np.asarray(cv2.pyrDown(g), np.float32) for i, g in pyramid[-1].items()})

        executor = Executor(cfg.executor, cfg.threads)
        shared, levels = executor.put(rec), executor.put(pyramid)
        jobs = [(shared, iid, sources[iid], levels, cfg, None if masks is None else masks.get(iid)) for iid in todo]
        for iid, res in zip(todo, executor.map(_depth_job, jobs, "depth maps", progress), strict=True):
            if isinstance(res, str):
                dropped[iid] = res
            else:
                depths[iid] = res
    timings = {"depth_maps": time.perf_counter() - t_depth}
    for iid, dm in depths.items():
        if not (dm.depth > 0).any():
            dropped[iid] = "no pixel of its depth map matched (textureless, or no baseline)"
    depths = {i: dm for i, dm in depths.items() if i not in dropped}
    if dropped:
        log.warning(
            "dense: %d image(s) gave no depth map and are left out: %s",
            len(dropped),
            "; ".join(f"{rec.images[i].name} ({r})" for i, r in sorted(dropped.items())),
        )
    if not depths:
        raise WildsplatError(f"dense stereo gave no depth map for any of the {len(ids)} images")
    t_fusion = time.perf_counter()
    neighbours = {i: [j for j in ids if j != i and (j in sources.get(i, []) or i in sources.get(j, []))] for i in ids}
    fused, agreement = fuse(rec, depths, neighbours, images, cfg)
    cloud = budget_cloud(fused, cfg.max_points)
    timings["fusion"] = time.perf_counter() - t_fusion
    timings["total"] = time.perf_counter() - t0
    name = {i: rec.images[i].name for i in ids}
    per_image: dict[str, dict[str, object]] = {}
    for i, dm in depths.items():
        valid = round(float((dm.depth > 0).mean()), 4)
        per_image[name[i]] = {
            "sources": [name[s] for s in sources.get(i, [])],
            "valid": valid,
            "agreement": round(agreement[i], 4),
        }
    counts = {"images": len(ids), "depth_maps": len(depths), "fused_points": len(fused), "dense_points": len(cloud)}
    return DenseResult(
        cloud, counts, timings, {name[i]: r for i, r in dropped.items()}, per_image, {name[i]: dm for i, dm in depths.items()}
    )
