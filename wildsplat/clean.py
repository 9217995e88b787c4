"""Point-cloud cleaning: projective mask filtering, statistical outlier removal, voxels.

Masking the images before matching or inference hurts (the background carries the matches),
so masks are applied afterwards, in 3D: a point is projected into every image and removed when
it lands inside the image but outside that image's (dilated) object mask. Statistical outlier
removal then drops the floaters that survive inside the visual hull.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from tqdm import tqdm

from wildsplat.errors import WildsplatError, check_range
from wildsplat.masks import AutoMaskConfig
from wildsplat.reconstruction import DenseCloud, Reconstruction

log = logging.getLogger(__name__)

Mask = NDArray[np.bool_]


@dataclass(frozen=True)
class CleanConfig:
    dilate: int = 5
    """Iterations of a 3x3 dilation applied to every mask: a safety margin around the object."""
    min_outside_fraction: float = 0.0
    """A point is removed when the fraction of the views that see it and put it outside their
    mask exceeds this; 0 removes it as soon as one view does."""
    sor_k: int = 30
    """Neighbours for statistical outlier removal; 0 turns it off."""
    sor_std: float = 2.0
    """Points whose mean neighbour distance exceeds mean + sor_std * std are removed."""
    adaptive: bool = False
    """Adaptive SOR: the threshold comes from the median and MAD of the neighbour distances,
    which the outliers do not inflate, so one setting holds across noise levels."""
    adaptive_mads: float = 5.0
    """Adaptive SOR: remove points more than this many scaled MADs above the median."""
    radius: float = 0.0
    """Radius outlier removal: points with fewer than radius_min_points within this radius
    are removed; 0 turns it off."""
    radius_min_points: int = 4
    """Radius outlier removal: neighbours within ``radius`` a point needs to stay."""
    voxel: float = 0.0
    """Voxel size for downsampling after cleaning (points averaged per voxel); 0 keeps all."""
    auto_masks: AutoMaskConfig = field(default_factory=AutoMaskConfig)
    """With masks auto: how the object's masks are drawn from the cameras and the cloud."""

    def __post_init__(self) -> None:
        check_range("dilate", self.dilate, 0)
        check_range("min_outside_fraction", self.min_outside_fraction, 0, 1)
        check_range("sor_k", self.sor_k, 0)
        check_range("sor_std", self.sor_std, 0, low_open=True)
        check_range("adaptive_mads", self.adaptive_mads, 0, low_open=True)
        check_range("radius", self.radius, 0)
        check_range("radius_min_points", self.radius_min_points, 1)
        check_range("voxel", self.voxel, 0)


@dataclass
class CleanResult:
    cloud: DenseCloud
    counts: dict[str, int] = field(default_factory=dict)
    """Points after each stage, in order (``raw`` first)."""
    timings: dict[str, float] = field(default_factory=dict)


def removal_table(counts: dict[str, int]) -> list[tuple[str, int, float]]:
    """(stage, points, % of the raw cloud removed so far) for the counts of ``CleanResult``."""
    raw = max(counts.get("raw", 0), 1)
    return [(k, v, 100.0 * (raw - v) / raw) for k, v in counts.items()]


def load_masks(rec: Reconstruction, folder: Path) -> tuple[dict[int, Mask], list[str]]:
    """Masks of the images of ``rec`` by image id, at each camera's size (``read_masks``)."""
    sizes = {im.name: (rec.cameras[im.camera_id].width, rec.cameras[im.camera_id].height) for im in rec.images.values()}
    by_name, missing = read_masks(sizes, folder)
    return {iid: by_name[im.name] for iid, im in rec.images.items() if im.name in by_name}, missing


def mask_path(folder: Path, name: str) -> Path:
    """The mask of image ``name``: ``<name>.png`` (COLMAP's convention), else ``<stem>.png``."""
    full = folder / f"{name}.png"
    stem = folder / f"{Path(name).stem}.png"
    return stem if not full.exists() and stem.exists() else full


def read_masks(sizes: dict[str, tuple[int, int]], folder: Path) -> tuple[dict[str, Mask], list[str]]:
    """Masks of the images named in ``sizes`` as booleans at their ``(width, height)``; 0/255, 0/1
    and alpha all work (a 4-channel mask uses its alpha), other sizes of the same aspect ratio are
    resized. Returns the masks and the images that have none; a mask of another aspect ratio, or
    transposed, is an error that names it."""
    if not folder.is_dir():
        raise WildsplatError(f"mask folder {folder} does not exist")
    masks: dict[str, Mask] = {}
    missing: list[str] = []
    resized: list[str] = []
    for name, (width, height) in sizes.items():
        path = mask_path(folder, name)
        if not path.exists():
            missing.append(name)
            continue
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise WildsplatError(f"mask {path} is not a readable image")
        m = raw[..., 3] if raw.ndim == 3 and raw.shape[2] == 4 else raw if raw.ndim == 2 else raw.max(axis=2)
        if width != height and m.shape == (width, height):
            raise WildsplatError(
                f"mask {path} is {m.shape[1]}x{m.shape[0]}, its image {width}x{height}: transposed (rotated), not stretched"
            )
        if abs(m.shape[1] / m.shape[0] - width / height) > 0.01 * width / height:
            raise WildsplatError(
                f"mask {path} is {m.shape[1]}x{m.shape[0]}, its image {width}x{height}: a different aspect ratio, not stretched"
            )
        if m.shape != (height, width):
            resized.append(f"{path.name} ({m.shape[1]}x{m.shape[0]} to {width}x{height})")
            m = cv2.resize(m, (width, height), interpolation=cv2.INTER_NEAREST)
        masks[name] = m > 0
    if resized:
        log.warning(
            "%d mask(s) resized to their images' size (nearest): %s",
            len(resized),
            ", ".join(resized[:3]) + (", ..." if len(resized) > 3 else ""),
        )
    return masks, missing


def dilate(mask: Mask, iterations: int) -> Mask:
    if iterations <= 0:
        return mask
    return cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=iterations) > 0


def mask_filter(
    xyz: NDArray[np.floating], rec: Reconstruction, masks: dict[int, Mask], cfg: CleanConfig, progress: bool = True
) -> NDArray[np.bool_]:
    """Keep-mask of points: see ``CleanConfig.min_outside_fraction``. Views in which a point is
    behind the camera or outside the frame do not vote."""
    xyz = np.asarray(xyz, dtype=np.float64)
    seen = np.zeros(len(xyz), dtype=np.int32)
    outside = np.zeros(len(xyz), dtype=np.int32)
    for iid, mask in tqdm(masks.items(), desc="mask filter", disable=not progress or len(xyz) < 200_000):
        im = rec.images[iid]
        cam = rec.cameras[im.camera_id]
        big = dilate(mask, cfg.dilate)
        xy, z = im.project(cam, xyz)
        col, row = np.floor(xy[:, 0]).astype(np.int64), np.floor(xy[:, 1]).astype(np.int64)
        ok = (z > 0) & (col >= 0) & (col < cam.width) & (row >= 0) & (row < cam.height)
        idx = np.flatnonzero(ok)
        seen[idx] += 1
        outside[idx[~big[row[idx], col[idx]]]] += 1
    return outside <= cfg.min_outside_fraction * np.maximum(seen, 1)


def _knn_mean_distance(xyz: NDArray[np.floating], k: int, workers: int = -1) -> NDArray[np.float64]:
    """Mean distance of every point to its k nearest other points (queried on ``workers`` threads, -1: every core)."""
    # An unbalanced, non-compacted tree builds faster and also queries faster on dense
    # surface clouds: 18.8 s instead of 21.4 s for 1.5M points, k = 30, one core.
    tree = cKDTree(xyz, balanced_tree=False, compact_nodes=False)
    dist, _ = tree.query(xyz, k=k + 1, workers=workers)
    return np.asarray(dist[:, 1:].mean(axis=1))


def statistical_outliers(xyz: NDArray[np.floating], k: int = 30, std_ratio: float = 2.0, workers: int = -1) -> NDArray[np.bool_]:
    """Keep-mask: mean distance to the k nearest neighbours at most mean + std_ratio * std
    (Open3D's and PCL's rule)."""
    if len(xyz) <= k:
        return np.ones(len(xyz), dtype=bool)
    d = _knn_mean_distance(xyz, k, workers)
    return d <= d.mean() + std_ratio * d.std()


def adaptive_outliers(xyz: NDArray[np.floating], k: int = 30, mads: float = 5.0, workers: int = -1) -> NDArray[np.bool_]:
    """Keep-mask with a threshold set from robust statistics of the cloud itself.

    The fixed rule's mean and standard deviation are inflated by the very outliers it hunts, so
    its threshold loosens as floaters and noise grow. The median and the scaled median absolute
    deviation of the mean neighbour distances are not: points beyond median + ``mads`` * MAD go.
    """
    if len(xyz) <= k:
        return np.ones(len(xyz), dtype=bool)
    d = _knn_mean_distance(xyz, k, workers)
    med = float(np.median(d))
    mad = 1.4826 * float(np.median(np.abs(d - med)))
    return d <= med + mads * max(mad, 1e-12)


def radius_outliers(xyz: NDArray[np.floating], radius: float, min_points: int, workers: int = -1) -> NDArray[np.bool_]:
    """Keep-mask: at least ``min_points`` other points within ``radius``."""
    counts = cKDTree(xyz).query_ball_point(xyz, r=radius, return_length=True, workers=workers)
    return np.asarray(counts) - 1 >= min_points


def voxel_index(xyz: NDArray[np.floating], size: float) -> NDArray[np.int64]:
    """One integer per point that names its voxel of edge ``size``, ordered like the voxels'
    integer coordinates (a 1-D key: ``np.unique(axis=0)`` on the coordinates themselves took most
    of the dense stage's 100 s of fusion on fox's 2 million points)."""
    cells = np.floor(np.asarray(xyz, dtype=np.float64) / size).astype(np.int64)
    cells -= cells.min(0)
    span = cells.max(0) + 1
    if float(np.prod(span.astype(np.float64))) < 2.0**62:
        return np.asarray((cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2], np.int64)
    return np.asarray(np.unique(cells, axis=0, return_inverse=True)[1].ravel(), np.int64)


def voxel_downsample(cloud: DenseCloud, size: float) -> DenseCloud:
    """One point per occupied voxel: the mean position, colour, confidence and normal, the most
    views of its points."""
    _, inverse, counts = np.unique(voxel_index(cloud.xyz, size), return_inverse=True, return_counts=True)
    inverse = inverse.ravel()

    def mean(a: NDArray[np.generic]) -> NDArray[np.float64]:
        cols = a.reshape(len(a), -1).astype(np.float64)
        out = np.stack([np.bincount(inverse, c, len(counts)) for c in cols.T], axis=1) / counts[:, None]
        return out if a.ndim == 2 else out[:, 0]

    normals = None
    if cloud.normals is not None:
        n = mean(cloud.normals)
        normals = (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)).astype(np.float32)
    conf = None if cloud.confidence is None else mean(cloud.confidence).astype(np.float32)
    views = None
    if cloud.views is not None:
        views = np.zeros(len(counts), np.uint8)
        np.maximum.at(views, inverse, cloud.views)
    return DenseCloud(mean(cloud.xyz).astype(np.float32), np.round(mean(cloud.rgb)).astype(np.uint8), conf, normals, views)


def budget_cloud(cloud: DenseCloud, budget: int) -> DenseCloud:
    """About ``budget`` points: the cleaning stage's voxel downsampling at the voxel size, found by
    bisection on the number of occupied voxels, that leaves that many."""
    if len(cloud) <= budget:
        return cloud
    xyz = np.asarray(cloud.xyz, np.float64)
    lo, hi = 0.0, float(np.max(xyz.max(0) - xyz.min(0)))
    size = hi
    for _ in range(30):
        mid = (lo + hi) / 2
        occupied = len(np.unique(voxel_index(xyz, mid)))
        if abs(occupied - budget) < 0.05 * budget:
            size = mid
            break
        lo, hi = (mid, hi) if occupied > budget else (lo, mid)
        size = hi
    return voxel_downsample(cloud, size)


def clean_cloud(
    cloud: DenseCloud,
    rec: Reconstruction,
    masks: dict[int, Mask] | None,
    cfg: CleanConfig = CleanConfig(),
    progress: bool = True,
    workers: int = -1,
) -> CleanResult:
    """Run mask filter -> SOR (or adaptive SOR) -> radius filter -> voxels, counting each stage;
    the neighbour queries on ``workers`` threads (-1: every core), which change no result.

    Raises ``WildsplatError`` naming the stage and setting when nothing is left.
    """
    result = CleanResult(cloud, {"raw": len(cloud)})

    def step(name: str, setting: str, keep: NDArray[np.bool_], t0: float) -> None:
        if not keep.any():
            raise WildsplatError(f"cleaning removed every point at the '{name}' stage ({setting}); the unfiltered cloud is kept")
        result.cloud = result.cloud.subset(keep)
        result.counts[name] = len(result.cloud)
        result.timings[name] = time.perf_counter() - t0

    if len(cloud) == 0:
        raise WildsplatError("the cloud to clean is empty")
    if masks:
        t0 = time.perf_counter()
        step("mask", f"--dilate {cfg.dilate}", mask_filter(result.cloud.xyz, rec, masks, cfg, progress), t0)
    if cfg.sor_k > 0:
        t0 = time.perf_counter()
        if cfg.adaptive:
            keep = adaptive_outliers(result.cloud.xyz, cfg.sor_k, cfg.adaptive_mads, workers)
            step("adaptive_sor", f"--sor-k {cfg.sor_k} --adaptive", keep, t0)
        else:
            keep = statistical_outliers(result.cloud.xyz, cfg.sor_k, cfg.sor_std, workers)
            step("sor", f"--sor-k {cfg.sor_k} --sor-std {cfg.sor_std}", keep, t0)
    if cfg.radius > 0:
        t0 = time.perf_counter()
        keep = radius_outliers(result.cloud.xyz, cfg.radius, cfg.radius_min_points, workers)
        step("radius", f"--radius {cfg.radius}", keep, t0)
    if cfg.voxel > 0:
        t0 = time.perf_counter()
        result.cloud = voxel_downsample(result.cloud, cfg.voxel)
        result.counts["voxel"] = len(result.cloud)
        result.timings["voxel"] = time.perf_counter() - t0
    return result


def write_masks(masks: dict[str, Mask], folder: Path) -> None:
    """Masks by image name as ``<name>.png``, 0/255 (what ``read_masks`` reads back)."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, m in masks.items():
        cv2.imwrite(str(folder / f"{name}.png"), m.astype(np.uint8) * 255)
