"""An offline pointmap source by classical two-view dense stereo: no network weights needed.

Per pair: SIFT/ASIFT matches verified by the SfM code, one focal length for the set from the
fundamental matrices (or the EXIF prior), the relative pose from the essential matrix (unit
baseline: every pair has its own scale, as DUSt3R's have), calibrated rectification, OpenCV
semi-global matching in both directions with a left-right consistency check, and
triangulation back onto the original pixel grids. Both pointmaps come out in the first
camera's frame, like DUSt3R's, with a confidence from the consistency and the local texture.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray

from wildsplat.errors import WildsplatError, check_range
from wildsplat.executor import Executor, ExecutorConfig
from wildsplat.ingest import default_focal
from wildsplat.pointmap import PairPointmaps, SourceFrame
from wildsplat.reconstruction import OPENCV_TO_COLMAP_PIXEL
from wildsplat.sfm.features import FeatureConfig, Features, MatchConfig, detect_features, match_pairs, seed_opencv
from wildsplat.sfm.focal_search import focal_hypotheses, map_hypotheses
from wildsplat.sfm.mapper import MapperConfig
from wildsplat.sfm.tracks import build_tracks
from wildsplat.sfm.verify import (
    TwoView,
    VerifyConfig,
    estimate_focal,
    refine_relative_pose,
    relative_pose,
    sampson_distances,
    verify_pairs,
)

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

NOT_POSED = "an image of the pair has no refined pose"


@dataclass(frozen=True)
class StereoConfig:
    features: FeatureConfig = field(default_factory=FeatureConfig)
    """Local features of the pairs' verification."""
    matching: MatchConfig = field(default_factory=MatchConfig)
    """How the features of a pair are matched."""
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    """The geometric verification of each pair's matches."""
    min_inliers: int = 30
    """Verified matches a pair needs before it is rectified."""
    max_angle: float = 45.0
    """Pairs whose viewing directions differ by more (degrees) are not matched densely: beyond it
    the foreshortening defeats block matching."""
    min_parallax: float = 1.0
    """Median triangulation angle (degrees) a pair needs; below it depth is noise."""
    block_size: int = 5
    """SGBM's matched block side in pixels (odd); its smoothness penalties scale with its area."""
    uniqueness: int = 10
    """SGBM's uniqueness margin in percent."""
    lr_tolerance: float = 1.0
    """Largest left-right disparity disagreement in pixels."""
    min_valid: float = 0.01
    """Pairs with fewer consistent pixels than this fraction of the image are dropped."""
    focal_search_max_images: int = 20
    """Without a known focal, sets up to this size take the focal of our SfM's focal search (its
    mapper once per hypothesis over the verified matches, the model with the most images and
    points wins): the fundamental matrices alone fail on narrow lenses (dtu24: about 200 px for
    926)."""
    threads: int = 1
    """Threads of the features, matching and verification, and pairs matched densely at once."""
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    """Where those per-image and per-pair jobs run: threads here, or Ray tasks (the same results)."""

    def __post_init__(self) -> None:
        check_range("min_inliers", self.min_inliers, 8)
        check_range("max_angle", self.max_angle, 0, 180, low_open=True)
        check_range("min_parallax", self.min_parallax, 0)
        check_range("block_size", self.block_size, 1, 11)
        if self.block_size % 2 == 0:  # OpenCV's SGBM takes odd blocks only
            raise WildsplatError(f"--block-size must be odd, not {self.block_size}")
        check_range("uniqueness", self.uniqueness, 0, 100)
        check_range("lr_tolerance", self.lr_tolerance, 0, low_open=True)
        check_range("min_valid", self.min_valid, 0, 1)
        check_range("focal_search_max_images", self.focal_search_max_images, 0)
        check_range("threads", self.threads, 1)


@dataclass
class _Rectified:
    """One pair's rectification: both cameras turned to a common orientation whose x axis runs
    along the baseline from the first to the second camera, so that every point in front has a
    positive disparity ``u1 - u2 = f / depth`` (unit baseline)."""

    H1: Array
    H2: Array
    R1: Array
    """Rotation from the first camera's frame into the rectified frame; ``R2`` the same for the second."""
    R2: Array
    f: float
    size: tuple[int, int]


@dataclass
class PairDepth:
    """What the dense stage keeps of the pair (i, j)'s pointmaps: image i's depths (unit baseline,
    NaN where stereo found none) and their confidence, a quarter of the pointmaps' bytes."""

    i: int
    j: int
    depth: NDArray[np.float32]
    conf: NDArray[np.float32]


def _apply(H: Array, x: Array) -> Array:
    y = np.c_[x, np.ones(len(x))] @ H.T
    return y[:, :2] / y[:, 2:]


def _pixel_rays(h: int, w: int, K: Array) -> tuple[Array, Array]:
    """Every OpenCV pixel ``(H*W, 2)`` and its unit-depth ray ``(H*W, 3)``."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    pix = np.stack([xs.ravel(), ys.ravel()], 1)
    return pix, np.c_[pix, np.ones(h * w)] @ np.linalg.inv(K).T


def _texture(gray: NDArray[np.uint8]) -> NDArray[np.float32]:
    """Per-pixel confidence 1 to 5, growing with the local gradient (texture makes matches
    reliable); pairs zero it where their depths are not consistent."""
    g = gray.astype(np.float32)
    mag = cv2.GaussianBlur(np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)), (0, 0), 2.0)
    return (1.0 + 4.0 * np.tanh(mag / 64.0)).ravel().astype(np.float32)


class StereoSource:
    """Pairwise pointmaps by semi-global matching over calibrated rectifications."""

    def __init__(self, cfg: StereoConfig = StereoConfig(), focal_prior: float | None = None) -> None:
        self.cfg = cfg
        self.focal_prior = focal_prior
        self.focal: float | None = None
        self.focal_source = ""
        self.features: list[Features] = []
        self.geometries: dict[tuple[int, int], TwoView] = {}
        self.matched: set[tuple[int, int]] = set()
        self.timings: dict[str, float] = {}
        self.dropped: dict[tuple[int, int], str] = {}
        self.executor = Executor(cfg.executor, cfg.threads)

    @staticmethod
    def frame(shape: tuple[int, int]) -> SourceFrame:
        """Stereo pointmaps lie on the input images' own pixels."""
        h, w = shape
        return SourceFrame(1.0, (w, h), (0, 0), (h, w))

    def match(self, images: list[NDArray[np.uint8]], pairs: list[tuple[int, int]], progress: bool = True) -> None:
        """Features of ``images`` and verified matches of the ``pairs`` not matched yet (a second
        pass along refined poses, ``predict(..., poses=...)``, reuses them); the focal length
        from the first call's pairs."""
        cfg = self.cfg
        t0 = time.perf_counter()
        h, w = images[0].shape[:2]
        if not self.features:
            self.features = detect_features(images, cfg.features, progress=progress, executor=self.executor)
        todo = sorted({(min(p), max(p)) for p in pairs} - self.matched)
        if todo:
            matches = match_pairs(self.features, todo, cfg.matching, progress=progress, executor=self.executor)
            self.geometries.update(verify_pairs(self.features, matches, cfg.verify, executor=self.executor))
            self.matched.update(todo)
        self.timings["matching"] = self.timings.get("matching", 0.0) + time.perf_counter() - t0
        if self.focal is not None:
            return
        if self.focal_prior is not None:
            self.focal, self.focal_source = float(self.focal_prior), "prior"
            return
        focal = estimate_focal(list(self.geometries.values()), (w / 2, h / 2), default_focal(w, h))
        self.focal, self.focal_source = (float(focal), "fundamental matrices") if focal else (default_focal(w, h), "default")
        if len(images) <= cfg.focal_search_max_images and self.geometries:
            t0 = time.perf_counter()
            tracks = build_tracks([len(f.keypoints) for f in self.features], self.geometries)
            camera_of = np.zeros(len(images), np.int64)
            start = np.array([[self.focal, w / 2, h / 2, 0.0]])
            mapper = MapperConfig(camera_model="SIMPLE_PINHOLE")
            hypotheses = [start, *focal_hypotheses(self.features, camera_of, start, np.ones(1, bool))]
            models = map_hypotheses(self.features, tracks, self.geometries, camera_of, hypotheses, mapper, progress)
            if models:
                self.focal, self.focal_source = float(models[0].intrinsics[0, 0]), "focal search"
            self.timings["focal_search"] = time.perf_counter() - t0

    def predict(
        self,
        images: list[NDArray[np.uint8]],
        pairs: list[tuple[int, int]],
        progress: bool = True,
        poses: dict[int, tuple[Array, Array]] | None = None,
    ) -> list[PairPointmaps]:
        """Pointmaps at the images' resolution for the pairs in ``pairs`` that stereo can match;
        the others are recorded in ``self.dropped`` with the reason. ``poses`` (world-to-camera
        ``R``, ``t`` by image) replace each pair's relative pose from its essential matrix; pairs
        with an image not in it are dropped."""
        return cast(list[PairPointmaps], self._run(images, pairs, progress, poses, depth_only=False))

    def depths(
        self,
        images: list[NDArray[np.uint8]],
        pairs: list[tuple[int, int]],
        progress: bool = True,
        poses: dict[int, tuple[Array, Array]] | None = None,
    ) -> list[PairDepth]:
        """``predict``, but of each pair only its first image's depths: what a pair's job hands
        back (through Ray's object store, when it runs there) is a quarter of its pointmaps."""
        return cast(list[PairDepth], self._run(images, pairs, progress, poses, depth_only=True))

    def _run(
        self,
        images: list[NDArray[np.uint8]],
        pairs: list[tuple[int, int]],
        progress: bool,
        poses: dict[int, tuple[Array, Array]] | None,
        depth_only: bool,
    ) -> list[PairPointmaps] | list[PairDepth]:
        cfg = self.cfg
        self.match(images, pairs, progress)
        assert self.focal is not None
        h, w = images[0].shape[:2]
        K = np.array(
            [[self.focal, 0, w / 2 - OPENCV_TO_COLMAP_PIXEL], [0, self.focal, h / 2 - OPENCV_TO_COLMAP_PIXEL], [0, 0, 1]]
        )
        t0 = time.perf_counter()
        grays = [np.asarray(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), np.uint8) for im in images]
        # Per image, not per pair: each image is in up to n - 1 pairs.
        textures = [_texture(g) for g in grays]
        ex = self.executor
        pix, rays = (ex.put(a) for a in _pixel_rays(h, w, K))
        grays, textures = [ex.put(g) for g in grays], [ex.put(t) for t in textures]
        kps = [f.keypoints for f in self.features]
        wanted = set(pairs)
        unordered = sorted({(min(p), max(p)) for p in pairs})
        refused: dict[tuple[int, int], str] = {}
        jobs = []
        for p in unordered:
            g = self.geometries.get(p)
            if g is None:
                refused[p] = "too few verified matches"
                continue
            given = None
            if poses is not None:
                if p[0] not in poses or p[1] not in poses:
                    refused[p] = NOT_POSED
                    continue
                (R1, t1), (R2, t2) = poses[p[0]], poses[p[1]]
                given = (R2 @ R1.T, t2 - R2 @ R1.T @ t1)
            i, j = p
            images_ij = (grays[i], grays[j], textures[i], textures[j])
            jobs.append((cfg, p, g, kps[i], kps[j], *images_ij, K, pix, rays, given, depth_only))
        found = dict(zip([job[1] for job in jobs], ex.map(_pair_pointmaps, jobs, "dense stereo", progress), strict=True))
        out: dict[tuple[int, int], PairPointmaps | PairDepth] = {}
        self.dropped = {}
        for p in unordered:
            res = refused.get(p) or found[p]
            if isinstance(res, str):
                self.dropped[p] = res
                continue
            for pm in res:
                if (pm.i, pm.j) in wanted:
                    out[(pm.i, pm.j)] = pm
        self.timings["stereo"] = self.timings.get("stereo", 0.0) + time.perf_counter() - t0
        return [out[p] for p in pairs if p in out]  # type: ignore[return-value]


def _pair_pointmaps(
    cfg: StereoConfig,
    p: tuple[int, int],
    g: TwoView,
    kp1: Array,
    kp2: Array,
    gray1: NDArray[np.uint8],
    gray2: NDArray[np.uint8],
    texture1: NDArray[np.float32],
    texture2: NDArray[np.float32],
    K: Array,
    pix: Array,
    rays: Array,
    given: tuple[Array, Array] | None,
    depth_only: bool,
) -> tuple[PairPointmaps, PairPointmaps] | tuple[PairDepth, PairDepth] | str:
    """Both pointmaps of the pair ``p`` of images ``i``, ``j`` (grey images and texture
    confidences of each), or with ``depth_only`` both images' depths, or why it has none: one job
    of ``StereoSource.predict``, seeded from the pair, so that it gives the same wherever it runs.
    ``given``: the pair's relative pose."""
    seed_opencv(*p)
    i, j = p
    if g.rotation_only and given is None:  # a plane also fits one homography; given poses say which it is
        return "no parallax (a pure rotation)"
    if g.num_inliers < cfg.min_inliers:
        return f"too few verified matches for stereo ({g.num_inliers}, at least {cfg.min_inliers})"
    x1 = kp1[g.matches[:, 0]] - OPENCV_TO_COLMAP_PIXEL
    x2 = kp2[g.matches[:, 1]] - OPENCV_TO_COLMAP_PIXEL
    Kinv = np.linalg.inv(K)
    r1 = np.c_[x1, np.ones(len(x1))] @ Kinv.T
    r2 = np.c_[x2, np.ones(len(x2))] @ Kinv.T
    threshold = cfg.verify.max_error / K[0, 0]
    if given is None:
        pose = relative_pose(r1, r2, threshold)
        if pose is None or pose[2].sum() < cfg.min_inliers:
            return "no relative pose"
        R, t, inl = pose
        R, t = refine_relative_pose(R, t, r1[inl], r2[inl], threshold)
    else:
        R, t = given
        if np.linalg.norm(t) < 1e-12:
            return "no baseline between the refined poses"
        t = t / np.linalg.norm(t)
        inl = np.abs(sampson_distances(R, t, r1, r2)) <= threshold
        if inl.sum() < cfg.min_inliers:
            return "the matches do not fit the refined poses"
    if math.degrees(math.acos(np.clip(R[2, 2], -1, 1))) > cfg.max_angle:
        return f"viewing directions more than {cfg.max_angle:g} degrees apart"
    a = r1[inl] / np.linalg.norm(r1[inl], axis=1, keepdims=True)
    b = r2[inl] @ R / np.linalg.norm(r2[inl], axis=1, keepdims=True)
    if np.degrees(np.median(np.arccos(np.clip((a * b).sum(1), -1, 1)))) < cfg.min_parallax:
        return "too little parallax"
    h, w = gray1.shape
    rect, d_sparse = _rectify(K, R, t, (w, h), x1[inl], x2[inl])
    if rect is None or len(d_sparse) < cfg.min_inliers // 2:
        return "the rectification does not align the matches"
    left = np.asarray(cv2.warpPerspective(gray1, rect.H1, rect.size, flags=cv2.INTER_LINEAR), np.uint8)
    right = np.asarray(cv2.warpPerspective(gray2, rect.H2, rect.size, flags=cv2.INTER_LINEAR), np.uint8)
    lo, hi = np.percentile(d_sparse, [1, 99])
    margin = 0.25 * (hi - lo) + 2
    dmin = math.floor(max(lo - margin, 0.0))
    num = max(16, math.ceil((hi + margin - dmin) / 16) * 16)
    dl, dr = _sgbm(cfg, left, right, dmin, num)
    z_left, z_right = _depths(cfg, dl, dr, rect.f, (rect.f / hi / 2, rect.f / max(lo, 0.5) * 2))
    if (z_left > 0).mean() < cfg.min_valid:
        return "dense matching found too few consistent pixels"
    X1 = _points(z_left, rect.H1, rect.R1, pix, rays)
    X2 = _points(z_right, rect.H2, rect.R2, pix, rays)
    conf1 = np.where(np.isfinite(X1[:, 2]), texture1, np.float32(0))
    conf2 = np.where(np.isfinite(X2[:, 2]), texture2, np.float32(0))
    if depth_only:
        d1, d2 = (X[:, 2].reshape(h, w).astype(np.float32) for X in (X1, X2))
        return PairDepth(i, j, d1, conf1.reshape(h, w)), PairDepth(j, i, d2, conf2.reshape(h, w))
    X2_in_1 = (X2 - t) @ R
    X1_in_2 = X1 @ R.T + t

    def pm(a: int, b: int, pa: Array, pb: Array, ca: NDArray[np.float32], cb: NDArray[np.float32]) -> PairPointmaps:
        return PairPointmaps(
            a,
            b,
            pa.reshape(h, w, 3).astype(np.float32),
            pb.reshape(h, w, 3).astype(np.float32),
            ca.reshape(h, w),
            cb.reshape(h, w),
        )

    return pm(i, j, X1, X2_in_1, conf1, conf2), pm(j, i, X2, X1_in_2, conf2, conf1)


def _rectify(K: Array, R: Array, t: Array, size: tuple[int, int], x1: Array, x2: Array) -> tuple[_Rectified | None, Array]:
    """Calibrated rectification (Fusiello, Trucco & Verri 2000) and the matches' disparities.

    OpenCV's stereoRectify keeps the image plane of both cameras near their own and breaks
    down on converging pairs beyond about 30 degrees (a negative focal, rows misaligned);
    this one turns both to the mean viewing direction and sizes the output to hold both
    warped images (at most twice the input on each side)."""
    c2 = -R.T @ t
    ex = c2 / np.linalg.norm(c2)
    z_mean = np.array([0.0, 0.0, 1.0]) + R.T @ np.array([0.0, 0.0, 1.0])
    ey = np.cross(z_mean, ex)
    ey /= np.linalg.norm(ey)
    R1 = np.stack([ex, ey, np.cross(ex, ey)])
    R2 = R1 @ R.T
    w, h = size
    f = float(K[0, 0])
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], np.float64)
    Kinv = np.linalg.inv(K)
    warped = []
    for Rr in (R1, R2):
        r = np.c_[corners, np.ones(4)] @ Kinv.T @ Rr.T
        if (r[:, 2] <= 0.05).any():
            return None, np.zeros(0)  # an image edge would land behind the rectified camera
        warped.append(f * r[:, :2] / r[:, 2:])
    both = np.concatenate(warped)
    lo, hi = both.min(0), both.max(0)
    scale = min(1.0, 2 * w / (hi[0] - lo[0]), 2 * h / (hi[1] - lo[1]))
    f_new = f * scale
    Kn = np.array([[f_new, 0, -lo[0] * scale], [0, f_new, -lo[1] * scale], [0, 0, 1]])
    out = (math.ceil((hi[0] - lo[0]) * scale) + 1, math.ceil((hi[1] - lo[1]) * scale) + 1)
    rect = _Rectified(Kn @ R1 @ Kinv, Kn @ R2 @ Kinv, R1, R2, f_new, out)
    q1, q2 = _apply(rect.H1, x1), _apply(rect.H2, x2)
    if np.median(np.abs(q1[:, 1] - q2[:, 1])) > 1.0:
        return None, np.zeros(0)
    d = q1[:, 0] - q2[:, 0]
    return rect, d[d > 0]


def _sgbm(cfg: StereoConfig, left: NDArray[np.uint8], right: NDArray[np.uint8], dmin: int, num: int) -> tuple[Array, Array]:
    """Disparities of the left and of the right image (NaN where SGBM found none)."""
    bs = cfg.block_size
    sgbm = cv2.StereoSGBM.create(
        minDisparity=dmin,
        numDisparities=num,
        blockSize=bs,
        P1=8 * bs * bs,
        P2=32 * bs * bs,
        uniquenessRatio=cfg.uniqueness,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    raw_l = sgbm.compute(left, right).astype(np.float64)
    # The right image's disparities: the same matcher on the mirrored pair (right becomes left).
    raw_r = sgbm.compute(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]))[:, ::-1].astype(np.float64)
    dl = np.where(raw_l >= dmin * 16, raw_l / 16, np.nan)
    dr = np.where(raw_r >= dmin * 16, raw_r / 16, np.nan)
    return dl, dr


def _depths(cfg: StereoConfig, dl: Array, dr: Array, f: float, zrange: tuple[float, float]) -> tuple[Array, Array]:
    """Rectified depths (unit baseline) of the left-right consistent pixels, 0 elsewhere."""
    tol = cfg.lr_tolerance
    h, w = dl.shape
    cols = np.arange(w)[None, :]
    rows = np.arange(h)[:, None].repeat(w, 1)

    def consistent(d: Array, other: Array, sign: int) -> NDArray[np.bool_]:
        target = np.round(cols + sign * np.nan_to_num(d, nan=-1e6)).astype(np.int64)
        inside = np.isfinite(d) & (target >= 0) & (target < w)
        back = np.full_like(d, np.nan)
        back[inside] = other[rows[inside], target[inside]]
        return inside & (np.abs(np.nan_to_num(back, nan=1e9) - d) <= tol) & (d > 0)

    out = []
    for d, other, sign in ((dl, dr, -1), (dr, dl, +1)):
        ok = consistent(d, other, sign)
        z = np.zeros_like(d)
        z[ok] = f / d[ok]
        z[(z < zrange[0]) | (z > zrange[1])] = 0.0
        out.append(z)
    return out[0], out[1]


def _points(z_rect: Array, H: Array, R_rect: Array, pix: Array, rays: Array) -> Array:
    """Camera-frame points ``(H*W, 3)`` of the original pixels ``pix`` (rays ``rays``) from
    the rectified depth map (nearest sample; NaN where there is none)."""
    q = np.round(_apply(H, pix)).astype(np.int64)
    rh, rw = z_rect.shape
    inside = (q[:, 0] >= 0) & (q[:, 0] < rw) & (q[:, 1] >= 0) & (q[:, 1] < rh)
    z = np.zeros(len(rays))
    z[inside] = z_rect[q[inside, 1], q[inside, 0]]
    depth_rect = (rays @ R_rect.T)[:, 2]  # a ray's depth in the rectified frame per unit of its own
    X = rays * (z / depth_rect)[:, None]
    X[z <= 0] = np.nan
    return X
