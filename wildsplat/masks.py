"""Object masks without a learned model, from the capture's own geometry.

In an object-centric capture the cameras' optical axes meet at the object. The points of the
cloud near that meeting point, less the plane the object stands on, are the object; projected
into a view they outline its silhouette (every point of an opaque object projects inside its
silhouette, seen or hidden), and GrabCut on the photo's colours, seeded by that outline instead
of a rectangle, draws the edge. A point that most views' masks keep is the object's in every
view, one that most reject is not; the second pass seeds every view with that vote, so the
masks agree with each other. Captures whose cameras do not converge (a facade, a room) get no
auto masks, with the reason.

A turntable's photos show two rigid motions, the background's and the object's, which no set of
poses explains; before the cameras can be solved, ``motion_masks`` keeps the background's
matches out by masking what moves against it.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from tqdm import tqdm

from wildsplat.errors import WildsplatError, check_range
from wildsplat.posecheck import PairMatches
from wildsplat.reconstruction import Reconstruction
from wildsplat.sfm.features import seed_opencv

log = logging.getLogger(__name__)

Mask = NDArray[np.bool_]
Array = NDArray[np.float64]


@dataclass(frozen=True)
class AutoMaskConfig:
    max_off_axis_deg: float = 12.0
    """The point nearest to all optical axes must lie within this angle of the cameras' axes (the
    median over the cameras), else they do not converge on an object."""
    min_spread_deg: float = 20.0
    """The cameras must see the convergence point from directions this far apart (median angle
    from their mean direction); a facade shot from a few steps apart is not an object capture."""
    max_depth_ratio: float = 1.6
    """The convergence point may lie at most this factor beyond the median depth of the points
    that the cameras see: a point far behind the scene is where parallel axes nearly meet."""
    max_points: int = 200_000
    """The cloud is subsampled to this many points (seeded) to find the object."""
    plane_tolerance: float = 0.01
    """Supporting-plane inliers lie within this fraction of the camera distance from it."""
    min_plane_fraction: float = 0.1
    """A plane is the support when it holds this share of the points near the object."""
    max_behind: float = 0.1
    """The supporting plane may pass this share of the camera distance in front of where the axes meet."""
    link_factor: float = 3.0
    """Points closer than this many median neighbour spacings belong to the same body."""
    size: int = 512
    """GrabCut runs on images scaled to this longer side (the masks come back at full size)."""
    band: float = 0.04
    """Width of the uncertain band around the projected outline, as a share of the longer side:
    GrabCut decides there, the rest is taken from the geometry."""
    iterations: int = 3
    """GrabCut iterations per pass."""
    min_votes: float = 0.5
    """Share of the views whose first-pass mask must keep a point for it to stay the object's."""

    def __post_init__(self) -> None:
        check_range("max_off_axis_deg", self.max_off_axis_deg, 0, 90, low_open=True)
        check_range("min_spread_deg", self.min_spread_deg, 0, 90)
        check_range("max_depth_ratio", self.max_depth_ratio, 1)
        check_range("max_points", self.max_points, 100)
        check_range("plane_tolerance", self.plane_tolerance, 0, low_open=True)
        check_range("min_plane_fraction", self.min_plane_fraction, 0, 1)
        check_range("max_behind", self.max_behind, 0)
        check_range("link_factor", self.link_factor, 1)
        check_range("size", self.size, 64)
        check_range("band", self.band, 0, 0.5, low_open=True)
        check_range("iterations", self.iterations, 1)
        check_range("min_votes", self.min_votes, 0, 1)


@dataclass
class AutoMasks:
    masks: dict[int, Mask]
    """By image id, at each camera's size."""
    center: Array
    """Where the optical axes meet."""
    object_points: int
    """Cloud points taken as the object (of the subsampled cloud)."""
    plane: tuple[Array, float] | None
    """The supporting plane ``n . x = d`` that was excluded, when one was found."""
    timings: dict[str, float] = field(default_factory=dict)


def convergence(rec: Reconstruction, cfg: AutoMaskConfig = AutoMaskConfig()) -> tuple[Array, str | None]:
    """The point nearest (least squares) to every optical axis, and None when the capture is
    object-centric, else the reason it is not."""
    centers = np.array([im.center for im in rec.images.values()])
    axes = np.array([im.R[2] for im in rec.images.values()])
    if len(centers) < 3:
        return np.zeros(3), f"{len(centers)} camera(s): too few to tell where they converge"
    proj = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]
    A, b = proj.sum(0), np.einsum("nij,nj->i", proj, centers)
    if np.linalg.cond(A) > 1e6:
        return np.zeros(3), "the cameras look in parallel directions"
    c = np.linalg.solve(A, b)
    to_c = c - centers
    depth = np.einsum("ni,ni->n", to_c, axes)
    if np.mean(depth > 0) < 0.9:
        return c, "the cameras look away from where their axes meet (a room or a panorama)"
    off_axis = np.degrees(np.arctan2(np.linalg.norm(to_c - depth[:, None] * axes, axis=1), depth))
    if np.median(off_axis) > cfg.max_off_axis_deg:
        return c, (
            f"their axes pass {np.median(off_axis):.0f} degrees from the point nearest to all (over {cfg.max_off_axis_deg:g})"
        )
    dirs = -to_c / np.linalg.norm(to_c, axis=1, keepdims=True)
    mean = dirs.mean(0) / max(np.linalg.norm(dirs.mean(0)), 1e-12)
    spread = np.degrees(np.median(np.arccos(np.clip(dirs @ mean, -1, 1))))
    if spread < cfg.min_spread_deg:
        return c, f"they see it from directions only {spread:.0f} degrees apart (under {cfg.min_spread_deg:g})"
    seen = _seen_depths(rec)
    if seen is not None and np.median(depth) > cfg.max_depth_ratio * seen:
        return c, (
            f"their axes meet {np.median(depth) / seen:.1f} times farther than the points they see "
            "(parallel views of a facade or a street)"
        )
    return c, None


def _seen_depths(rec: Reconstruction) -> float | None:
    """Median depth of the sparse points over all the images that observe them."""
    depths = []
    for im in rec.images.values():
        ids = im.point3D_ids[im.point3D_ids >= 0] if im.point3D_ids is not None else np.zeros(0, np.int64)
        pts = np.array([rec.points3D[i].xyz for i in ids if i in rec.points3D])
        if len(pts):
            depths.append((pts @ im.R.T + im.tvec)[:, 2])
    return float(np.median(np.concatenate(depths))) if depths else None


def _plane_ransac(xyz: Array, tol: float, rng: np.random.Generator, trials: int = 300) -> tuple[Array, float, NDArray[np.bool_]]:
    """The plane ``n . x = d`` with the most points within ``tol``, refit to its inliers."""
    best, best_count = (np.array([0.0, 0.0, 1.0]), 0.0), -1
    for _ in range(trials):
        a, b, c = xyz[rng.choice(len(xyz), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n /= np.linalg.norm(n)
        count = int((np.abs(xyz @ n - n @ a) < tol).sum())
        if count > best_count:
            best, best_count = (n, float(n @ a)), count
    n, d = best
    inliers = np.abs(xyz @ n - d) < tol
    centroid = xyz[inliers].mean(0)
    n = np.linalg.svd(xyz[inliers] - centroid, full_matrices=False)[2][2]
    d = float(n @ centroid)
    return n, d, np.abs(xyz @ n - d) < tol


def object_points(
    xyz: Array, rec: Reconstruction, center: Array, cfg: AutoMaskConfig = AutoMaskConfig(), seed: int = 0
) -> tuple[Array, tuple[Array, float] | None]:
    """The points of ``xyz`` that belong to the object at ``center``, and the supporting plane
    that was excluded (None when none holds ``min_plane_fraction`` of the nearby points)."""
    rng = np.random.default_rng(seed)
    if len(xyz) > cfg.max_points:
        xyz = xyz[rng.choice(len(xyz), cfg.max_points, replace=False)]
    centers = np.array([im.center for im in rec.images.values()])
    dist = float(np.median(np.linalg.norm(centers - center, axis=1)))
    near = xyz[np.linalg.norm(xyz - center, axis=1) < dist]
    if len(near) < 20:
        raise WildsplatError(f"only {len(near)} points lie near where the cameras converge: no object to mask")
    plane = None
    n, d, on_plane = _plane_ransac(near, cfg.plane_tolerance * dist, rng)
    side = np.sign(np.median(centers @ n - d))
    # The support (a floor, a table, a wall) has the cameras on one side, a face of the object
    # has them on both. The axes meet near the object's middle: above a floor, or a little
    # behind the wall an object hangs on (2% of the camera distance on fox).
    support = np.mean(side * (centers @ n - d) > 0) >= 0.9 and side * (n @ center - d) > -cfg.max_behind * dist
    if on_plane.mean() >= cfg.min_plane_fraction and support:
        near = near[side * (near @ n - d) > cfg.plane_tolerance * dist]
        plane = (n * side, d * side)
    tree = cKDTree(near)
    spacing = float(np.median(tree.query(near, k=5)[0][:, 4]))
    pairs = tree.query_pairs(cfg.link_factor * spacing, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(near), len(near)))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    # Isolated specks are noise and floaters: the body nearest the centre among the large ones.
    large = sizes[labels] >= max(20, 0.01 * len(near))
    if not large.any():
        raise WildsplatError("the points near where the cameras converge form no body")
    reach = np.linalg.norm(near - center, axis=1)
    first = labels[np.flatnonzero(large)[np.argmin(reach[large])]]
    extent = reach[labels == first].max()
    bodies = [lab for lab in np.unique(labels[large]) if np.median(reach[labels == lab]) < extent]
    return near[np.isin(labels, [first, *bodies])], None if plane is None else (plane[0], float(plane[1]))


def _pixels(xy: Array, z: Array, shape: tuple[int, ...]) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """(column, row) of every projection ``xy`` (COLMAP pixel coordinates), and which of them land
    in front of the camera and inside an image of ``shape``."""
    px = np.floor(xy).astype(np.int64)
    h, w = shape[:2]
    return px, (z > 0) & (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)


def _outline(px: NDArray[np.int64], shape: tuple[int, ...], radius: int) -> Mask:
    """Filled outline of projected points: disks of ``radius`` pixels, closed and hole-free."""
    h, w = shape[:2]
    img = np.zeros((h, w), np.uint8)
    img[px[:, 1], px[:, 0]] = 255
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    img = np.asarray(cv2.morphologyEx(cv2.dilate(img, disk), cv2.MORPH_CLOSE, disk, iterations=2), np.uint8)
    # A free frame around the image joins every stretch of background that reaches its border.
    framed = np.pad(img, 1)
    cv2.floodFill(framed, None, (0, 0), 128)
    return np.asarray(framed[1:-1, 1:-1] != 128)


def _grabcut(img: NDArray[np.uint8], outline: Mask, sure_fg: Mask | None, band: int, iterations: int) -> Mask:
    """GrabCut with the outline as probable foreground, a band of ``band`` pixels either side of
    its edge and the rest of its convex hull undecided, everything beyond sure background."""
    if not outline.any():
        return outline
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * band + 1, 2 * band + 1))
    inner = cv2.erode(outline.astype(np.uint8), disk) > 0
    # Glossy or plain parts of an object get no depth, and the outline has bays there that
    # reach its edge; in the hull, colour decides.
    hull = np.zeros(outline.shape, np.uint8)
    cv2.fillConvexPoly(hull, cv2.convexHull(cv2.findNonZero(outline.astype(np.uint8))), 1)
    outer = cv2.dilate(hull, disk) > 0
    gc = np.full(outline.shape, cv2.GC_BGD, np.uint8)
    gc[outer] = cv2.GC_PR_BGD
    gc[outline] = cv2.GC_PR_FGD
    gc[inner] = cv2.GC_FGD
    if sure_fg is not None:
        gc[sure_fg] = cv2.GC_FGD
    # GrabCut's colour models learn from a margin of sure background around the band only: the
    # local background is the one to tell apart, and the work shrinks with the crop.
    rows, cols = np.nonzero(outer)
    h, w = outline.shape
    y0, y1 = max(rows.min() - 2 * band, 0), min(rows.max() + 2 * band + 1, h)
    x0, x1 = max(cols.min() - 2 * band, 0), min(cols.max() + 2 * band + 1, w)
    crop = np.ascontiguousarray(gc[y0:y1, x0:x1])
    if not (crop == cv2.GC_BGD).any():
        return outline
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(0)  # GrabCut's k-means starts from OpenCV's global generator: the same masks on every run
    cv2.grabCut(np.ascontiguousarray(img[y0:y1, x0:x1]), crop, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)  # type: ignore[call-overload]
    out = np.zeros_like(outline)
    out[y0:y1, x0:x1] = (crop == cv2.GC_FGD) | (crop == cv2.GC_PR_FGD)
    return out


def geometric_masks(
    rec: Reconstruction,
    image_dir: Path,
    xyz: NDArray[np.floating] | None = None,
    cfg: AutoMaskConfig = AutoMaskConfig(),
    progress: bool = True,
) -> AutoMasks:
    """Object masks of every image of ``rec`` (photos in ``image_dir``) from the cloud ``xyz``
    (the sparse points when None). Raises ``WildsplatError`` with the reason when the capture
    is not object-centric or no object stands where the cameras converge."""
    t0 = time.perf_counter()
    center, reason = convergence(rec, cfg)
    if reason is not None:
        raise WildsplatError(f"auto masks skipped: not an object-centric capture ({reason})")
    cloud = rec.points_xyz() if xyz is None else np.asarray(xyz, np.float64)
    obj, plane = object_points(cloud, rec, center, cfg)
    timings = {"object": time.perf_counter() - t0}
    t0 = time.perf_counter()
    spacing = float(np.median(cKDTree(obj).query(obj, k=2)[0][:, 1]))
    images: dict[int, tuple[NDArray[np.uint8], float]] = {}
    for iid, im in rec.images.items():
        photo = cv2.imread(str(image_dir / im.name), cv2.IMREAD_COLOR)
        if photo is None:
            raise WildsplatError(f"image {image_dir / im.name} is not readable")
        scale = min(1.0, cfg.size / max(photo.shape[:2]))
        small = cv2.resize(photo, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else photo
        images[iid] = (np.asarray(small, np.uint8), scale)

    def project(iid: int, points: Array) -> tuple[NDArray[np.int64], float]:
        """Pixels of ``points`` in the scaled image, and the median depth."""
        im = rec.images[iid]
        xy, z = im.project(rec.cameras[im.camera_id], points)
        img, scale = images[iid]
        px, ok = _pixels(xy * scale, z, img.shape)
        return px[ok], float(np.median(z[z > 0])) if (z > 0).any() else 1.0

    def segment(points: Array, force: bool, desc: str) -> dict[int, Mask]:
        """GrabCut of every image around the outline of ``points``; with ``force`` their pixels
        are sure foreground."""
        out = {}
        for iid, im in tqdm(rec.images.items(), desc=desc, disable=not progress):
            img, scale = images[iid]
            px, depth = project(iid, points)
            # Disks as wide as two point spacings seen from the camera close the gaps between points.
            f = rec.cameras[im.camera_id].focal[0] * scale
            radius = int(np.clip(np.ceil(2 * spacing * f / max(depth, 1e-12)), 1, 0.05 * max(img.shape)))
            outline = _outline(px, img.shape, radius)
            sure = None
            if force:
                sure = np.zeros(img.shape[:2], bool)
                sure[px[:, 1], px[:, 0]] = True
            band = max(2, round(cfg.band * max(img.shape)))
            out[iid] = _grabcut(img, outline, sure, band, cfg.iterations)
        return out

    first = segment(obj, False, "auto masks (geometry)")
    votes = np.zeros(len(obj))
    seen = np.zeros(len(obj))
    for iid, m in first.items():
        im = rec.images[iid]
        xy, z = im.project(rec.cameras[im.camera_id], obj)
        px, ok = _pixels(xy * images[iid][1], z, m.shape)
        seen += ok
        votes[ok] += m[px[ok, 1], px[ok, 0]]
    kept = votes >= cfg.min_votes * np.maximum(seen, 1)
    second = segment(obj[kept], True, "auto masks (views agree)")
    masks = {}
    for iid, im in rec.images.items():
        cam = rec.cameras[im.camera_id]
        masks[iid] = cv2.resize(second[iid].astype(np.uint8), (cam.width, cam.height), interpolation=cv2.INTER_NEAREST) > 0
    timings["segment"] = time.perf_counter() - t0
    return AutoMasks(masks, center, int(kept.sum()), plane, timings)


@dataclass(frozen=True)
class TurntableConfig:
    static_share: float = 0.15
    """A keypoint verified in this share of the other photos belongs to the background: a turning
    object shows each of its points to a few photos only (on ethiopian_head under 1% of the object's
    keypoints and 28% of the background's reach 12 of the 65 others)."""
    min_static: int = 6
    """... and in at least this many: with fewer photos, each shows more of the turning object."""
    still_px: float = 0.015
    """A match within this share of the longer side of where the background's homography puts it
    stays with the background."""
    min_matches: int = 15
    """Verified matches a pair needs, and that its moving matches need to count."""
    max_error_px: float = 2.0
    """Fundamental-matrix inlier threshold, pixels."""
    reach: float = 0.03
    """Each moving keypoint marks a disk of this share of the longer side; the disks are closed
    over 5% and the background's (static) keypoints cut out of them at 1%."""

    def __post_init__(self) -> None:
        check_range("static_share", self.static_share, 0, 1, low_open=True)
        check_range("min_static", self.min_static, 1)
        check_range("still_px", self.still_px, 0, 1, low_open=True)
        check_range("min_matches", self.min_matches, 8)
        check_range("max_error_px", self.max_error_px, 0, low_open=True)
        check_range("reach", self.reach, 0, 0.5, low_open=True)


def _verified(photos: PairMatches, p: tuple[int, int], cfg: TurntableConfig) -> NDArray[np.bool_] | None:
    """The matches of pair ``p`` that one fundamental matrix explains (RANSAC), None when too few."""
    m = photos.matches[p]
    if len(m) < cfg.min_matches:
        return None
    seed_opencv(*p)
    x1, x2 = photos.features[p[0]].keypoints[m[:, 0]], photos.features[p[1]].keypoints[m[:, 1]]
    F, inl = cv2.findFundamentalMat(x1, x2, cv2.FM_RANSAC, cfg.max_error_px, 0.999)
    return None if F is None or inl is None else inl.ravel() > 0


def motion_masks(photos: PairMatches, sizes: list[tuple[int, int]], cfg: TurntableConfig = TurntableConfig()) -> dict[str, Mask]:
    """Where the object is in each photo of a turntable capture (the object turns, the camera and
    the background stay; the pose check finds one by its pairs with two rigid motions). The
    background's keypoints are those that many photos share; in every pair their homography is
    the background's motion, and the matches it leaves out that one fundamental matrix explains
    are the object's. The masks cover the object's keypoints (and what turns with it: its
    stand, labels) and leave the background's out: they are for the camera solver, and the
    cleaning's auto masks draw the object's outline. ``sizes``: (width, height) per photo."""
    n = len(photos.names)
    keypoints = [f.keypoints for f in photos.features]
    verified = {p: v for p in photos.matches if (v := _verified(photos, p, cfg)) is not None}
    seen = [np.zeros(len(k), np.int64) for k in keypoints]
    for (i, j), v in verified.items():
        m = photos.matches[i, j][v]
        np.add.at(seen[i], m[:, 0], 1)
        np.add.at(seen[j], m[:, 1], 1)
    static = [s >= max(cfg.min_static, cfg.static_share * (n - 1)) for s in seen]
    moving = [np.zeros(len(k), np.int64) for k in keypoints]
    still = [np.zeros(len(k), np.int64) for k in keypoints]
    for i, j in verified:
        # All the pair's matches: the first fundamental matrix, the background's, left the object's out.
        m = photos.matches[i, j]
        back = static[i][m[:, 0]] | static[j][m[:, 1]]
        if back.sum() < 8:
            continue
        tol = cfg.still_px * max(*sizes[i], *sizes[j])
        x1, x2 = keypoints[i][m[:, 0]].astype(np.float64), keypoints[j][m[:, 1]].astype(np.float64)
        H, _ = cv2.findHomography(x1[back], x2[back], cv2.RANSAC, tol)
        if H is None:
            continue
        stays = np.linalg.norm(cv2.perspectiveTransform(x1[None], H)[0] - x2, axis=1) < tol
        np.add.at(still[i], m[stays, 0], 1)
        np.add.at(still[j], m[stays, 1], 1)
        rest = np.flatnonzero(~stays & ~back)
        if len(rest) < cfg.min_matches:
            continue
        F, inl = cv2.findFundamentalMat(x1[rest], x2[rest], cv2.FM_RANSAC, cfg.max_error_px, 0.999)
        if F is None or inl is None or inl.sum() < cfg.min_matches:
            continue
        turns = rest[inl.ravel() > 0]
        np.add.at(moving[i], m[turns, 0], 1)
        np.add.at(moving[j], m[turns, 1], 1)
    masks = {}
    for k, name in enumerate(photos.names):
        w, h = sizes[k]
        size = max(w, h)
        img = np.zeros((h, w), np.uint8)
        for x, y in keypoints[k][(moving[k] > still[k]) & ~static[k]]:
            cv2.circle(img, (int(x), int(y)), max(1, round(cfg.reach * size)), 255, -1)
        close = max(1, round(0.05 * size))
        img = np.asarray(
            cv2.morphologyEx(img, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * close + 1,) * 2))
        )
        for x, y in keypoints[k][static[k]]:
            cv2.circle(img, (int(x), int(y)), max(1, round(0.01 * size)), 0, -1)
        masks[name] = img > 0
    empty = [name for name, m in masks.items() if not m.any()]
    if empty:
        log.warning("turntable: no moving keypoints in %d photo(s), their masks are empty: %s", len(empty), ", ".join(empty))
    return masks
