"""Geometric verification of putative matches, and a focal estimate from the verified pairs.

Every pair gets a fundamental matrix by OpenCV's USAC MAGSAC++ (valid whatever the intrinsics);
its inliers are the verified matches. A homography fitted to those inliers flags pairs that
are planar or a pure rotation (``degenerate``): they join tracks and start a model only when
nothing else can, and a pure rotation never does. With a focal length, an essential matrix
(MAGSAC++ on the normalised inliers) gives the relative pose whose triangulation angle the
initial-pair choice checks.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from wildsplat.errors import check_range
from wildsplat.executor import Executor
from wildsplat.interrupt import thread_map
from wildsplat.sfm.features import Features, Pair, chunk_images, map_pair_chunks, seed_opencv

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class VerifyConfig:
    max_error: float = 2.0
    """Epipolar inlier threshold in pixels (MAGSAC++'s maximum)."""
    confidence: float = 0.9999
    """RANSAC's confidence of having drawn an all-inlier sample when it stops."""
    max_iters: int = 10_000
    """Most RANSAC iterations per fit."""
    min_inliers: int = 15
    """Fewest fundamental-matrix inliers for a pair to count as verified."""
    homography_ratio: float = 0.85
    """A pair is degenerate (planar or pure rotation) when a homography explains this fraction of
    the fundamental matrix's inliers."""
    rotation_tolerance: float = 0.02
    """A degenerate pair is a pure rotation when its homography's eigenvalues are this close to
    unit modulus."""

    def __post_init__(self) -> None:
        check_range("max_error", self.max_error, 0, low_open=True)
        check_range("confidence", self.confidence, 0, 1, low_open=True)
        check_range("max_iters", self.max_iters, 1)
        check_range("min_inliers", self.min_inliers, 8)  # the fundamental matrix's sample
        check_range("homography_ratio", self.homography_ratio, 0, 1)
        check_range("rotation_tolerance", self.rotation_tolerance, 0)


@dataclass
class TwoView:
    matches: NDArray[np.int64]
    """Verified ``(M, 2)`` keypoint indices."""
    F: NDArray[np.float64]
    homography_inliers: int
    degenerate: bool
    rotation_only: bool = False
    """The homography is a rotation (its eigenvalues lie on the unit circle, whatever the
    intrinsics): no parallax, nothing to triangulate."""

    @property
    def num_inliers(self) -> int:
        return len(self.matches)


def verify_pair(f1: Features, f2: Features, matches: NDArray[np.int64], cfg: VerifyConfig) -> TwoView | None:
    p1, p2 = f1.keypoints[matches[:, 0]], f2.keypoints[matches[:, 1]]
    try:  # OpenCV's USAC asserts instead of failing softly on some degenerate samples
        F, mask = cv2.findFundamentalMat(p1, p2, cv2.USAC_MAGSAC, cfg.max_error, cfg.confidence, cfg.max_iters)
    except cv2.error:
        return None
    if F is None or F.shape != (3, 3) or mask is None:
        return None
    inl = mask.ravel().astype(bool)
    if inl.sum() < cfg.min_inliers:
        return None
    try:
        H, hmask = cv2.findHomography(p1[inl], p2[inl], cv2.USAC_MAGSAC, 2 * cfg.max_error, maxIters=cfg.max_iters)
    except cv2.error:
        H, hmask = None, None
    h_inl = int(hmask.sum()) if hmask is not None else 0
    degenerate = H is not None and h_inl >= cfg.homography_ratio * inl.sum()
    rotation_only = False
    if degenerate and abs(np.linalg.det(H)) > 1e-12:
        # K R K^-1 has the eigenvalues of R for any K: 1 and a unit-modulus conjugate pair.
        eig = np.linalg.eigvals(H / np.cbrt(np.linalg.det(H)))
        rotation_only = bool(np.max(np.abs(np.abs(eig) - 1)) < cfg.rotation_tolerance)
    return TwoView(matches[inl], np.asarray(F, np.float64), h_inl, bool(degenerate), rotation_only)


def verify_pairs(
    features: list[Features],
    matches: dict[Pair, NDArray[np.int64]],
    cfg: VerifyConfig = VerifyConfig(),
    threads: int = 1,
    executor: Executor | None = None,
) -> dict[Pair, TwoView]:
    """The verified geometry of every pair that has one, in the order of ``matches``; on
    ``executor`` (None: ``threads`` threads here)."""
    pairs = list(matches)
    executor = executor or Executor(workers=threads)
    if executor.distributed:
        out = map_pair_chunks(executor, _verify_chunk, pairs, features, lambda chunk: (cfg, chunk, [matches[p] for p in chunk]))
    else:
        out = thread_map(lambda p: _verify(p, features[p[0]], features[p[1]], matches[p], cfg), pairs, executor.workers)
    return {p: tv for p, tv in zip(pairs, out, strict=True) if tv is not None}


def _verify(p: Pair, f1: Features, f2: Features, matches: NDArray[np.int64], cfg: VerifyConfig) -> TwoView | None:
    seed_opencv(*p)
    return verify_pair(f1, f2, matches, cfg)


def _verify_chunk(
    cfg: VerifyConfig, pairs: list[Pair], matches: list[NDArray[np.int64]], *features: Features
) -> list[TwoView | None]:
    by_image = dict(zip(chunk_images(pairs), features, strict=True))
    return [_verify(p, by_image[p[0]], by_image[p[1]], m, cfg) for p, m in zip(pairs, matches, strict=True)]


def _essential_gap(F: NDArray[np.float64], K: NDArray[np.float64]) -> float:
    """``(s1 - s2) / (s1 + s2)`` of ``K^T F K``: zero when K makes F an essential matrix."""
    s = np.linalg.svd(K.T @ F @ K, compute_uv=False)
    return float((s[0] - s[1]) / max(s[0] + s[1], 1e-300))


def estimate_focal(
    geometries: list[TwoView], principal_point: tuple[float, float], guess: float, max_pairs: int = 50
) -> float | None:
    """The focal length shared by the views, from their fundamental matrices.

    With the principal point known (the image centre), an essential matrix has two equal
    singular values; we search the focal (0.25 to 4 times ``guess``) that brings the pairs with
    the most inliers closest to that, by the median gap over pairs (self-calibration in the
    spirit of Hartley & Zisserman 19.3, robust to a few bad pairs). None when too few usable
    pairs exist or the minimum sits at the edge of the range (no information).
    """
    usable = sorted((g for g in geometries if not g.degenerate), key=lambda g: -g.num_inliers)[:max_pairs]
    if len(usable) < 3:
        return None
    cx, cy = principal_point

    def median_gap(f: float) -> float:
        K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        return float(np.median([_essential_gap(g.F, K) for g in usable]))

    grid = guess * np.exp(np.linspace(np.log(0.25), np.log(4.0), 161))
    best = int(np.argmin([median_gap(f) for f in grid]))
    if best in (0, len(grid) - 1):
        return None
    lo, hi = grid[best - 1], grid[best + 1]
    for _ in range(30):  # golden-section refinement between the grid neighbours
        a, b = lo + 0.382 * (hi - lo), lo + 0.618 * (hi - lo)
        lo, hi = (lo, b) if median_gap(a) < median_gap(b) else (a, hi)
    return float((lo + hi) / 2)


def relative_pose(
    rays1: NDArray[np.float64], rays2: NDArray[np.float64], max_error_norm: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]] | None:
    """R, t of camera 2 relative to camera 1 from normalised rays (z = 1), and the inliers with
    positive depth in both views."""
    x1, x2 = rays1[:, :2], rays2[:, :2]
    try:
        E, mask = cv2.findEssentialMat(x1, x2, np.eye(3), cv2.USAC_MAGSAC, 0.9999, max_error_norm)
    except cv2.error:
        return None
    if E is None or E.shape != (3, 3):
        return None
    _, R, t, pose_mask = cv2.recoverPose(E, x1, x2, np.eye(3), mask=mask.copy())
    inl = pose_mask.ravel() > 0
    return np.asarray(R, np.float64), np.asarray(t, np.float64).ravel(), inl


def sampson_distances(
    R: NDArray[np.float64], t: NDArray[np.float64], r1: NDArray[np.float64], r2: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Signed Sampson distances (normalised image units) of ray pairs (z = 1) to ``E = [t]x R``."""
    E = _essential(R, t / np.linalg.norm(t))
    e1, e2 = r1 @ E.T, r2 @ E
    den = e1[:, 0] ** 2 + e1[:, 1] ** 2 + e2[:, 0] ** 2 + e2[:, 1] ** 2
    return (r2 * e1).sum(1) / np.sqrt(den + 1e-30)


def _sampson(params: NDArray[np.float64], r1: NDArray[np.float64], r2: NDArray[np.float64]) -> NDArray[np.float64]:
    return sampson_distances(Rotation.from_rotvec(params[:3]).as_matrix(), params[3:], r1, r2)


def refine_relative_pose(
    R: NDArray[np.float64], t: NDArray[np.float64], rays1: NDArray[np.float64], rays2: NDArray[np.float64], scale: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``R``, unit ``t`` refined by Levenberg-Marquardt on the Sampson error of the (inlier) rays,
    Cauchy loss at ``scale``: RANSAC's minimal-sample E is only as good as its five points, which
    on a pair with few matches leaves degrees of error (dtu24, docs/BENCHMARKS.md)."""
    from scipy.optimize import least_squares  # 0.12 s to load: not at the command line's start

    x0 = np.r_[Rotation.from_matrix(R).as_rotvec(), t / np.linalg.norm(t)]
    res = least_squares(_sampson, x0, args=(rays1, rays2), loss="cauchy", f_scale=scale, method="trf")
    R1, t1 = Rotation.from_rotvec(res.x[:3]).as_matrix(), res.x[3:] / np.linalg.norm(res.x[3:])
    # The Sampson error cannot tell E's four decompositions apart: keep the one that puts the
    # points in front of both cameras, and the RANSAC pose if that loses points.
    E = _essential(R1, t1)
    x1, x2 = rays1[:, :2] / rays1[:, 2:], rays2[:, :2] / rays2[:, 2:]
    before, _, _, _ = cv2.recoverPose(_essential(R, t), x1, x2, np.eye(3))
    after, R2, t2, _ = cv2.recoverPose(E, x1, x2, np.eye(3))
    if after < before:
        return R, t
    return np.asarray(R2, np.float64), np.asarray(t2, np.float64).ravel()


def _essential(R: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]]) @ R
