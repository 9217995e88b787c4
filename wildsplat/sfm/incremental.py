"""Our own Structure-from-Motion: features -> verified pairs -> tracks -> mapping, the mapping
incremental (below) or global (``MapperConfig.engine = "global"``: ``global_mapper``, then the
adjustment rounds of ``IncrementalMapper.adjust_given``).

Mapping follows the incremental scheme of COLMAP (Schoenberger & Frahm 2016): start from a
well-conditioned pair, then repeatedly register the image that sees the most triangulated
tracks (PnP RANSAC), triangulate what it adds, bundle-adjust locally around it and globally
whenever the model has grown by ``global_ba_ratio``, filter outliers after every adjustment,
and give failed tracks another chance (retriangulation, track completion). When no image can
be added, a new model starts from the remaining images; the largest model is returned.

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
from tqdm import tqdm

from wildsplat.errors import WildsplatError, check_range
from wildsplat.executor import Executor, ExecutorConfig
from wildsplat.ingest import default_focal
from wildsplat.posecheck import PairMatches, PoseCheck, PoseCheckConfig, check_poses, match_photos, photos_of_solver
from wildsplat.reconstruction import Camera, Image, Point3D, Reconstruction
from wildsplat.sfm.bundle import BundleConfig, BundleProblem, bundle_adjust, project, unproject
from wildsplat.sfm.colmap import SolverResult
from wildsplat.sfm.features import (
    FeatureConfig,
    Features,
    MatchConfig,
    camera_sizes,
    extract_features,
    match_pairs,
    select_pairs,
)
from wildsplat.sfm.global_mapper import GlobalMapperConfig, components, global_poses, search_focal
from wildsplat.sfm.tracks import Tracks, build_tracks
from wildsplat.sfm.verify import TwoView, VerifyConfig, estimate_focal, relative_pose, sampson_distances, verify_pairs

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


@dataclass(frozen=True)
class MapperConfig:
    camera_mode: Literal["single", "per-image"] = "single"
    """One camera per device and lens (images of one size, upright or sideways:
    ``on_camera_centres``, and one EXIF focal: ``_camera_groups``), or one camera per image."""
    camera_model: Literal["SIMPLE_RADIAL", "SIMPLE_PINHOLE"] = "SIMPLE_RADIAL"
    engine: Literal["incremental", "global"] = "incremental"
    """incremental: grow a model from a seed pair; global: pose every image of the view graph at
    once (``global_mapper``), then adjust."""
    global_mapper: GlobalMapperConfig = field(default_factory=GlobalMapperConfig)
    """The global engine's rotation averaging and positioning."""
    init_min_inliers: int = 50
    init_min_angle: float = 4.0
    """Median triangulation angle (degrees) the initial pair needs."""
    relaxed_start: bool = True
    """When no pair meets ``init_min_inliers`` and ``init_min_angle``, start from pairs that meet
    ``relaxed_init_min_inliers`` and ``relaxed_init_min_angle``: such a model says so
    (``Model.relaxed_start``)."""
    relaxed_init_min_inliers: int = 25
    relaxed_init_min_angle: float = 2.0
    pnp_max_error: float = 6.0
    """PnP RANSAC inlier threshold in pixels."""
    pnp_min_inliers: int = 25
    pnp_min_inlier_ratio: float = 0.25
    pair_min_inliers: int = 12
    """When no image sees enough triangulated tracks for PnP, one is registered from its verified pair
    with a registered image (``_register_from_pair``) if the pair's relative pose has this many
    inliers,"""
    pair_min_support: int = 8
    """and this many observations of tracks or matches of its other pairs fix its distance,"""
    pair_min_support_ratio: float = 0.5
    """being at least this fraction of them: most of a right pose's verified matches agree with it
    (5 dtu24 views: the one wrong pose of 000036 from its pair with 000024 had 13 to 17 of 46)."""
    pair_max_bend: float = 2.0
    """Images registered from pairs are left out again when, after a global adjustment, they have
    turned two of the images that PnP registered against each other by more than this (degrees)."""
    min_angle: float = 1.5
    """Tracks seen under a smaller triangulation angle (degrees) are not kept."""
    max_error: float = 4.0
    """Observations reprojecting worse than this (pixels) are dropped after every adjustment."""
    local_ba_images: int = 6
    global_ba_ratio: float = 1.1
    """Global adjustment whenever the number of registered images grew by this factor."""
    max_models: int = 5
    max_corner_distortion: float = 0.2
    """A focal hypothesis's model whose radial term moves its image corners by more than this
    fraction of their distance from the centre ranks below the others: few views let the
    adjustment trade the focal for distortion (dtu24 at 3 and 5 views: the wrong models that won
    before moved them by 22-26%, the right ones of dtu24 and fox by at most 2.3%; COLMAP calls a
    SIMPLE_RADIAL ``k`` above 1 bogus). Only ranks: a kept model above it comes with a warning."""
    focal_search_max_images: int = 20
    """Without an EXIF focal, sets up to this size are mapped once per focal hypothesis (0.6 to 3.4
    times the long side, and the estimate from the fundamental matrices) and ``_best_hypothesis``
    picks a model: few views rarely pin the focal down from pairs alone, and views that all look
    at one object are the degenerate case of pairwise self-calibration."""
    bundle: BundleConfig = field(default_factory=BundleConfig)


@dataclass(frozen=True)
class OwnSfmConfig:
    features: FeatureConfig = field(default_factory=FeatureConfig)
    matching: MatchConfig = field(default_factory=MatchConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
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

    def __post_init__(self) -> None:
        check_range("larger_retry_below", self.larger_retry_below, 0, 1)


@dataclass
class Model:
    """One connected model: poses of its registered images, its cameras' intrinsics, its points."""

    registered: list[int]
    R: Array
    t: Array
    intrinsics: Array
    X: Array
    valid: NDArray[np.bool_]
    usable: NDArray[np.bool_]
    """Per observation of ``Tracks``: in the model and not rejected as an outlier."""
    from_pairs: list[int] = field(default_factory=list)
    """The images ``IncrementalMapper._register_from_pair`` registered."""
    relaxed_start: bool = False
    """Started from a pair that met only the relaxed thresholds (``MapperConfig.relaxed_init_min_inliers``)."""


class IncrementalMapper:
    """Builds one model at a time over shared features, tracks and pair geometries.

    State of the model being built: ``registered`` images with poses ``R``, ``t`` (world to
    camera), intrinsics ``intr`` per camera, a point ``X`` per track that is ``valid`` once
    triangulated, and per observation a ``bad`` flag for outliers (which track completion may
    lift again). ``failed`` remembers how many correspondences an image had when PnP last failed,
    so it is retried only once it sees more."""

    def __init__(
        self,
        features: list[Features],
        tracks: Tracks,
        geometries: dict[tuple[int, int], TwoView],
        camera_of: NDArray[np.int64],
        intrinsics: Array,
        cfg: MapperConfig,
        focal_prior: Array | None = None,
    ) -> None:
        """``focal_prior``: per camera, the focal (EXIF) its adjustments hold it near, NaN where none."""
        self.features, self.tracks, self.geometries, self.cfg = features, tracks, geometries, cfg
        self.camera_of = camera_of
        self.intrinsics0 = intrinsics
        self.focal_prior = np.full(len(intrinsics), np.nan) if focal_prior is None else focal_prior
        self.tried: set[tuple[int, int]] = set()
        n = len(features)
        self.obs_xy = np.zeros((len(tracks.image), 2))
        self.obs_by_image: list[NDArray[np.int64]] = []
        order = np.argsort(tracks.image, kind="stable")
        bounds = np.searchsorted(tracks.image[order], np.arange(n + 1))
        for i in range(n):
            idx = order[bounds[i] : bounds[i + 1]]
            self.obs_by_image.append(idx)
            self.obs_xy[idx] = features[i].keypoints[tracks.keypoint[idx]]

    # ---- state of the model being built ----
    def _reset(self) -> None:
        n, t = len(self.features), self.tracks.num_tracks
        self.registered = np.zeros(n, bool)
        self.order: list[int] = []
        self.R = np.tile(np.eye(3), (n, 1, 1))
        self.t = np.zeros((n, 3))
        self.intr = self.intrinsics0.copy()
        self.X = np.zeros((t, 3))
        self.valid = np.zeros(t, bool)
        self.bad = np.zeros(len(self.obs_xy), bool)
        self.failed = np.zeros(n, np.int64)
        self.from_pairs: list[int] = []
        self.last_global = 2
        self.relaxed = False

    def _usable(self) -> NDArray[np.bool_]:
        return self.registered[self.tracks.image] & ~self.bad

    def _obs_intr(self, obs: NDArray[np.int64]) -> Array:
        return self.intr[self.camera_of[self.tracks.image[obs]]]

    def _reproject(self, obs: NDArray[np.int64]) -> tuple[Array, Array]:
        """Pixel error and depth of observations against their track's current point."""
        img = self.tracks.image[obs]
        xy, z = project(self.R[img], self.t[img], self._obs_intr(obs), self.X[self.tracks.track[obs]])
        return np.linalg.norm(xy - self.obs_xy[obs], axis=1), z

    # ---- triangulation ----
    def _triangulate(self, track_ids: NDArray[np.int64]) -> int:
        """Multi-view DLT of the given tracks over their usable observations, twice: after the first
        pass, observations with a large error are dropped. Returns the number of new points."""
        cfg = self.cfg
        if not len(track_ids):
            return 0
        tr = self.tracks
        sel = np.zeros(tr.num_tracks, bool)
        sel[track_ids] = True
        for _ in range(2):
            obs = np.flatnonzero(sel[tr.track] & self._usable())
            if not len(obs):
                return 0
            local, inv = np.unique(tr.track[obs], return_inverse=True)
            img = tr.image[obs]
            rays = unproject(self.obs_xy[obs], self._obs_intr(obs))
            P = np.concatenate([self.R[img], self.t[img][:, :, None]], axis=2)  # (N, 3, 4)
            rows = np.stack([rays[:, 0:1] * P[:, 2] - P[:, 0], rays[:, 1:2] * P[:, 2] - P[:, 1]], axis=1)
            AtA = np.zeros((len(local), 4, 4))
            np.add.at(AtA, inv, np.einsum("nki,nkj->nij", rows, rows))
            _, vecs = np.linalg.eigh(AtA)
            Xh = vecs[:, :, 0]
            ok = np.abs(Xh[:, 3]) > 1e-12
            X = Xh[:, :3] / np.where(ok, Xh[:, 3], 1.0)[:, None]
            self.X[local] = X
            self.valid[local] = False
            err, z = self._reproject(obs)
            wrong = (err > cfg.max_error) | (z <= 0) | ~ok[inv]
            self.bad[obs[wrong]] = True
        good = sel & self._supported(np.flatnonzero(sel[tr.track] & self._usable()))
        self.valid[good] = True
        return int(good.sum())

    def _supported(self, obs: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Per track: at least two of ``obs`` see it, under the minimum triangulation angle or more."""
        counts = np.bincount(self.tracks.track[obs], minlength=self.tracks.num_tracks)
        return (counts >= 2) & (self._max_angle(obs) >= self.cfg.min_angle)

    def _max_angle(self, obs: NDArray[np.int64]) -> Array:
        """Per track, twice the largest angle (degrees) between a viewing ray and the mean ray: the
        triangulation angle for two views and a close bound for more."""
        tr = self.tracks
        out = np.zeros(tr.num_tracks)
        if not len(obs):
            return out
        img = tr.image[obs]
        centers = -np.einsum("nji,nj->ni", self.R[img], self.t[img])
        d = self.X[tr.track[obs]] - centers
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        mean = np.zeros((tr.num_tracks, 3))
        np.add.at(mean, tr.track[obs], d)
        mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)
        ang = np.degrees(np.arccos(np.clip((d * mean[tr.track[obs]]).sum(1), -1, 1)))
        np.maximum.at(out, tr.track[obs], 2 * ang)
        return out

    def _complete_tracks(self) -> None:
        """Give rejected observations of registered images back to their points when they fit now."""
        tr = self.tracks
        obs = np.flatnonzero(self.bad & self.registered[tr.image] & self.valid[tr.track])
        if len(obs):
            err, z = self._reproject(obs)
            self.bad[obs[(err <= self.cfg.max_error) & (z > 0)]] = False

    def _retriangulate(self) -> None:
        tr = self.tracks
        usable = self._usable()
        counts = np.bincount(tr.track[usable], minlength=tr.num_tracks)
        self._triangulate(np.flatnonzero(~self.valid & (counts >= 2)))

    def _filter(self, images: NDArray[np.int64] | None = None) -> None:
        """Reject observations with large errors or behind the camera, then points left with fewer
        than two observations or too small a triangulation angle."""
        tr = self.tracks
        mask = self._usable() & self.valid[tr.track]
        if images is not None:
            mask &= np.isin(tr.image, images)
        obs = np.flatnonzero(mask)
        if len(obs):
            err, z = self._reproject(obs)
            self.bad[obs[(err > self.cfg.max_error) | (z <= 0)]] = True
        self.valid &= self._supported(np.flatnonzero(self._usable() & self.valid[tr.track]))

    # ---- bundle adjustment ----
    def _adjust(self, variable: NDArray[np.int64], refine_intrinsics: bool, max_iterations: int) -> None:
        tr = self.tracks
        usable = self._usable()
        in_var = np.zeros(len(self.features), bool)
        in_var[variable] = True
        pts = np.unique(tr.track[usable & in_var[tr.image] & self.valid[tr.track]])
        if not len(pts):
            return
        in_pts = np.zeros(tr.num_tracks, bool)
        in_pts[pts] = True
        obs = np.flatnonzero(usable & in_pts[tr.track])
        imgs, obs_img = np.unique(tr.image[obs], return_inverse=True)
        cams, img_cam = np.unique(self.camera_of[imgs], return_inverse=True)
        _, obs_pt = np.unique(tr.track[obs], return_inverse=True)
        fixed = ~in_var[imgs] | (imgs == self.order[0])
        cam_fixed = np.ones(len(cams), bool)
        if refine_intrinsics:
            cam_fixed = ~np.isin(cams, self.camera_of[variable])
        bcfg = self.cfg.bundle
        if self.cfg.camera_model == "SIMPLE_PINHOLE":
            bcfg = replace(bcfg, refine=tuple(p for p in bcfg.refine if p != "k"))
        problem = BundleProblem(
            self.R[imgs],
            self.t[imgs],
            img_cam,
            self.intr[cams],
            self.X[pts],
            obs_img,
            obs_pt,
            self.obs_xy[obs],
            fixed,
            cam_fixed,
            self.focal_prior[cams],
        )
        out, _ = bundle_adjust(problem, replace(bcfg, max_iterations=max_iterations))
        self.R[imgs], self.t[imgs], self.intr[cams], self.X[pts] = out.R, out.t, out.intrinsics, out.points

    def _global_adjust(self) -> None:
        self._adjust(np.array(self.order), True, self.cfg.bundle.max_iterations)
        self._filter()
        self._retriangulate()
        self._complete_tracks()

    # ---- initialisation ----
    def _init_pair(self, allowed: NDArray[np.bool_], relaxed: bool) -> tuple[int, int, Array, Array] | None:
        cfg = self.cfg
        min_inliers, min_angle = (
            (cfg.relaxed_init_min_inliers, cfg.relaxed_init_min_angle) if relaxed else (cfg.init_min_inliers, cfg.init_min_angle)
        )
        pairs = [
            (p, g)
            for p, g in self.geometries.items()
            if allowed[p[0]] and allowed[p[1]] and g.num_inliers >= min_inliers and p not in self.tried and not g.rotation_only
        ]
        degree = np.zeros(len(self.features), np.int64)
        for i, j in self.geometries:
            degree[[i, j]] += 1
        # Non-degenerate pairs first, then pairs of well-connected images (a model started on an
        # island stays small), then by inliers; planar pairs serve only when nothing else can.
        pairs.sort(key=lambda pg: (pg[1].degenerate, min(degree[list(pg[0])]) < 3, -pg[1].num_inliers))
        for (i, j), _ in pairs[:40]:
            self.tried.add((i, j))
            r1, r2 = self._pair_rays(i, j)
            pose = relative_pose(r1, r2, 2.0 / self.intr[self.camera_of[i], 0])
            if pose is None:
                continue
            R, t, inl = pose
            if inl.sum() < min_inliers:
                continue
            X = cv2.triangulatePoints(np.eye(3, 4), np.hstack([R, t[:, None]]), r1[inl, :2].T, r2[inl, :2].T)
            X = (X[:3] / X[3]).T
            d1 = X / np.linalg.norm(X, axis=1, keepdims=True)
            c2 = -R.T @ t
            d2 = (X - c2) / np.linalg.norm(X - c2, axis=1, keepdims=True)
            angle = np.degrees(np.median(np.arccos(np.clip((d1 * d2).sum(1), -1, 1))))
            if angle >= min_angle:
                log.debug("initial pair %d-%d: %d inliers, median angle %.1f deg", i, j, inl.sum(), angle)
                return i, j, R, t
        return None

    def _register_pair(self, i: int, j: int, R: Array, t: Array) -> None:
        self.R[i], self.t[i] = np.eye(3), np.zeros(3)
        self.R[j], self.t[j] = R, t
        self.registered[[i, j]] = True
        self.order += [i, j]
        tr = self.tracks
        both = np.bincount(tr.track[np.isin(tr.image, [i, j])], minlength=tr.num_tracks) >= 2
        self._triangulate(np.flatnonzero(both))
        self._adjust(np.array([i, j]), False, self.cfg.bundle.max_iterations)
        self._filter()

    # ---- registration ----
    def _correspondences(self, i: int) -> NDArray[np.int64]:
        obs = self.obs_by_image[i]
        return obs[self.valid[self.tracks.track[obs]] & ~self.bad[obs]]

    def _pnp(
        self, i: int, obs: NDArray[np.int64], focals: list[float] | None = None
    ) -> tuple[Array, Array, int, NDArray[np.int64], float] | None:
        """Pose ``R``, ``t`` of image ``i`` from its observations ``obs`` of triangulated tracks
        by PnP RANSAC (the best of ``focals``, default its camera's) and LM on the inliers;
        also the number of inliers, their positions in ``obs`` and the focal used."""
        cfg = self.cfg
        X = self.X[self.tracks.track[obs]]
        cam = self.camera_of[i]
        best: tuple[int, Array, Array, NDArray[np.int64], float] | None = None
        for f in focals or [float(self.intr[cam, 0])]:
            intr = self.intr[cam].copy()
            intr[0] = f
            rays = unproject(self.obs_xy[obs], np.broadcast_to(intr, (len(obs), 4)))
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                X,
                rays[:, :2],
                np.eye(3),
                None,
                iterationsCount=2000,
                reprojectionError=cfg.pnp_max_error / f,
                confidence=0.9999,
                flags=cv2.SOLVEPNP_AP3P,
            )
            if not ok or inliers is None:
                continue
            if best is None or len(inliers) > best[0]:
                best = (len(inliers), np.asarray(rvec), np.asarray(tvec), np.asarray(inliers, np.int64).ravel(), float(f))
        if best is None:
            return None
        n_inl, rvec, tvec, inliers, f = best
        intr = self.intr[cam].copy()
        intr[0] = f
        rays = unproject(self.obs_xy[obs[inliers]], np.broadcast_to(intr, (len(inliers), 4)))
        rvec, tvec = cv2.solvePnPRefineLM(X[inliers], rays[:, :2], np.eye(3), None, rvec, tvec)
        return np.asarray(cv2.Rodrigues(rvec)[0], np.float64), np.asarray(tvec, np.float64).ravel(), n_inl, inliers, f

    def _register(self, i: int) -> bool:
        cfg = self.cfg
        obs = self._correspondences(i)
        if len(obs) < cfg.pnp_min_inliers:
            return False
        cam = self.camera_of[i]
        # A new camera without a prior takes the focal (0.5 to 2 times its start) that PnP explains
        # best; one with a prior keeps it, for its adjustments to refine.
        camera_known = self.registered[self.camera_of == cam].any() or np.isfinite(self.focal_prior[cam])
        focals = None if camera_known else list(self.intr[cam, 0] * np.exp(np.linspace(-0.7, 0.7, 9)))
        found = self._pnp(i, obs, focals)
        if found is None:
            return False
        R, t, n_inl, inliers, f = found
        if n_inl < cfg.pnp_min_inliers or n_inl < cfg.pnp_min_inlier_ratio * len(obs):
            return False
        self.intr[cam, 0] = f
        self.R[i], self.t[i] = R, t
        self.registered[i] = True
        self.order.append(i)
        outliers = np.setdiff1d(np.arange(len(obs)), inliers)
        self.bad[obs[outliers]] = True
        return True

    def _register_from_pair(self, candidates: NDArray[np.int64]) -> int | None:
        """Register one of ``candidates`` from the relative pose of its best verified pair with a
        registered image ``j`` (its rotation, and its centre on the ray from ``j``'s), at the distance
        along that ray that the most of its observations of triangulated tracks and of its verified
        pairs' matches with the other registered images agree with; the image registered, or None.

        Few, widely spaced views (3 of dtu24 or of nle_tower) rarely share a track between three
        images: PnP has 0 to 8 correspondences while every pair has 15 to 200 verified matches."""
        cfg = self.cfg
        best: dict[int, tuple[int, int]] = {}  # per unregistered image: verified matches, registered partner
        for (a, b), g in self.geometries.items():
            if self.registered[a] != self.registered[b] and not g.rotation_only:
                i, j = (b, a) if self.registered[a] else (a, b)
                best[i] = max(best.get(i, (0, -1)), (g.num_inliers, j))
        for i in sorted((int(i) for i in candidates if i in best), key=lambda i: -best[i][0]):
            j = best[i][1]
            ray_i, ray_j = self._pair_rays(i, j)
            pose = relative_pose(ray_j, ray_i, 2.0 / self.intr[self.camera_of[i], 0])
            if pose is None or pose[2].sum() < cfg.pair_min_inliers:
                continue
            R_ji, t_ji, _ = pose  # camera i from camera j: x_i = R_ji x_j + t_ji, |t_ji| = 1
            others = [
                (int(k), *self._pair_rays(i, int(k)))
                for k in np.flatnonzero(self.registered)
                if k != j and ((i, k) in self.geometries or (k, i) in self.geometries)
            ]
            centres = -np.einsum("nji,nj->ni", self.R[self.registered], self.t[self.registered])
            baselines = np.linalg.norm(centres + self.R[j].T @ self.t[j], axis=1)
            R = R_ji @ self.R[j]
            distances = np.median(baselines[baselines > 0]) * np.geomspace(0.02, 50, 121)
            obs = self._correspondences(i)
            support = [self._support(i, obs, R, R_ji @ self.t[j] + d * t_ji, others)[0] for d in distances]
            k = int(np.argmax(support))
            # A distance the observations do not pin down (a peak at the ends, or none) is a guess.
            available = len(obs) + sum(len(r) for _, r, _ in others)
            if (
                support[k] < max(cfg.pair_min_support, cfg.pair_min_support_ratio * available)
                or support[k] < 2 * np.median(support)
                or k in (0, len(distances) - 1)
            ):
                continue
            t = R_ji @ self.t[j] + distances[k] * t_ji
            n, outliers = self._support(i, obs, R, t, others)
            self.R[i], self.t[i] = R, t
            self.registered[i] = True
            self.order.append(i)
            self.from_pairs.append(i)
            self.bad[outliers] = True
            log.debug("image %d registered from its pair with %d: %d observations agree", i, j, n)
            return i
        return None

    def _pair_rays(self, i: int, j: int) -> tuple[Array, Array]:
        """The normalised rays (z = 1) of the verified matches of images ``i`` and ``j``."""
        g = self.geometries[(i, j)] if (i, j) in self.geometries else self.geometries[(j, i)]
        m = g.matches if (i, j) in self.geometries else g.matches[:, ::-1]
        rays = []
        for k, col in ((i, 0), (j, 1)):
            intr = np.broadcast_to(self.intr[self.camera_of[k]], (len(m), 4))
            rays.append(unproject(self.features[k].keypoints[m[:, col]], intr))
        return rays[0], rays[1]

    def _support(
        self, i: int, obs: NDArray[np.int64], R: Array, t: Array, pairs: list[tuple[int, Array, Array]]
    ) -> tuple[int, NDArray[np.int64]]:
        """How many observations agree with image ``i`` at pose ``R``, ``t``: its observations
        ``obs`` of triangulated tracks within ``max_error`` (in front of it), and the matches of its
        ``pairs`` (registered image, rays of ``i``, rays of that image) within ``max_error`` of their
        epipolar lines; and those of ``obs`` that do not."""
        cfg = self.cfg
        n_obs = len(obs)
        xy, z = project(
            np.broadcast_to(R, (n_obs, 3, 3)),
            np.broadcast_to(t, (n_obs, 3)),
            np.broadcast_to(self.intr[self.camera_of[i]], (n_obs, 4)),
            self.X[self.tracks.track[obs]],
        )
        fits = (np.linalg.norm(xy - self.obs_xy[obs], axis=1) <= cfg.max_error) & (z > 0)
        n = int(fits.sum())
        f = self.intr[self.camera_of[i], 0]
        for k, ray_i, ray_k in pairs:
            R_ik = self.R[k] @ R.T
            n += int((np.abs(sampson_distances(R_ik, self.t[k] - R_ik @ t, ray_i, ray_k)) * f <= cfg.max_error).sum())
        return n, obs[~fits]

    def _local_adjust(self, i: int) -> None:
        tr = self.tracks
        obs = self._correspondences(i)
        shared = self.valid[tr.track] & self._usable() & np.isin(tr.track, tr.track[obs]) & (tr.image != i)
        covis = np.bincount(tr.image[shared], minlength=len(self.features))
        neighbours = [int(k) for k in np.argsort(-covis)[: self.cfg.local_ba_images - 1] if covis[k] > 0]
        refine = self.cfg.camera_mode == "per-image"
        self._adjust(np.array([i, *neighbours]), refine, 25)
        self._filter(np.array([i, *neighbours]))

    def build(self, allowed: NDArray[np.bool_], progress: bool, relaxed: bool = False) -> Model | None:
        """A model of ``allowed`` images, None when no pair starts one (with the relaxed thresholds
        of the initial pair if ``relaxed``)."""
        self._reset()
        init = self._init_pair(allowed, relaxed)
        if init is None:
            return None
        self.relaxed = relaxed
        self._register_pair(*init)
        with tqdm(total=int(allowed.sum()), initial=2, desc="mapping", disable=not progress, leave=False) as bar:
            self._grow(allowed, False, bar)
        self._global_adjust()
        self._global_adjust()  # the retriangulated points join the final adjustment
        return self._model()

    def extend(self, model: Model, allowed: NDArray[np.bool_]) -> Model:
        """``model`` with the ``allowed`` images that ``_register_from_pair`` (and PnP after it) can
        add; ``model`` itself when none joins or when, after a global adjustment, they turn two of
        its images against each other by more than ``pair_max_bend``."""
        self._reset()
        self.registered[model.registered] = True
        self.order = list(model.registered)
        self.R, self.t, self.intr = model.R.copy(), model.t.copy(), model.intrinsics.copy()
        self.X, self.valid = model.X.copy(), model.valid.copy()
        self.bad = self.registered[self.tracks.image] & ~model.usable
        self.last_global, self.relaxed = len(self.order), model.relaxed_start
        if not self._grow(allowed, True):
            return model
        self._global_adjust()
        bend = self._bend(model.R, np.array(model.registered))
        if bend > self.cfg.pair_max_bend:
            log.debug("images %s from their pairs turn the model by %.1f deg: left out", self.from_pairs, bend)
            return model
        self._global_adjust()
        self._global_adjust()
        return self._model()

    def _grow(self, allowed: NDArray[np.bool_], from_pairs: bool, bar: tqdm | None = None) -> int:
        """Register images while one can be (by PnP; with ``from_pairs`` also by
        ``_register_from_pair`` where PnP cannot), each followed by triangulation and adjustment;
        returns how many were added."""
        added_total = 0
        while True:
            candidates = np.flatnonzero(allowed & ~self.registered)
            counts = np.array([len(self._correspondences(int(i))) for i in candidates])
            order = candidates[np.argsort(-counts, kind="stable")]
            added = None
            for i in order[: 2 + len(order) // 4]:  # the best-seen candidates; the rest wait for more points
                if self.failed[i] and len(self._correspondences(int(i))) <= self.failed[i]:
                    continue  # nothing changed since it last failed
                if self._register(int(i)):
                    added = int(i)
                    break
                self.failed[i] = len(self._correspondences(int(i)))
            if added is None and from_pairs:
                added = self._register_from_pair(order)
            if added is None:
                return added_total
            added_total += 1
            if bar is not None:
                bar.update(1)
            tr = self.tracks
            new = self.obs_by_image[added]
            self._triangulate(np.unique(tr.track[new][~self.valid[tr.track[new]]]))
            self._local_adjust(added)
            self._complete_tracks()
            if len(self.order) >= self.cfg.global_ba_ratio * self.last_global:
                self._global_adjust()
                self.last_global = len(self.order)

    def _bend(self, R_before: Array, images: NDArray[np.int64]) -> float:
        """The largest change (degrees) of the relative rotation of two of ``images`` from
        ``R_before`` to now."""
        change = np.einsum("nji,njk->nik", R_before[images], self.R[images])
        traces = np.einsum("nij,mij->nm", change, change)
        return float(np.degrees(np.arccos(np.clip((traces.min() - 1) / 2, -1, 1))))

    def adjust_given(self, R: Array, t: Array, posed: NDArray[np.bool_], max_errors: tuple[float, ...]) -> Model:
        """The ``posed`` images registered at the given poses (world to camera), then
        triangulation and global adjustment once per outlier threshold in ``max_errors``: a start
        from elsewhere (a global alignment) may be tens of pixels off, so the first threshold is
        loose and each round tightens it, the last being the usual ``max_error``. Each round
        triangulates every track afresh from the poses the last one left (observations an early,
        poor pose rejected, a whole pair's matches on dtu24, come back once the pose is better),
        re-registers every image (``_reregister``) and registers by PnP those not posed."""
        self._reset()
        self.registered[:] = posed
        self.order = [int(k) for k in np.flatnonzero(posed)]
        self.R[posed], self.t[posed] = R[posed], t[posed]
        cfg = self.cfg
        try:
            for err in max_errors:
                self.bad[:] = False
                self.valid[:] = False
                # The robust loss scales with the threshold: at 1 px a start tens of pixels off
                # would see every residual as an outlier and barely move.
                bundle = replace(cfg.bundle, loss_scale=max(cfg.bundle.loss_scale, err / 4))
                self.cfg = replace(cfg, max_error=err, bundle=bundle)
                self._retriangulate()
                self._global_adjust()
                added = [i for i in np.flatnonzero(~self.registered) if self._register(int(i))]
                if self._reregister() or added:
                    self._retriangulate()
                    self._global_adjust()
        finally:
            self.cfg = cfg
        return self._model()

    def triangulate_given(self, R: Array, t: Array) -> Model:
        """Every image at the given poses, which stay: every track triangulated and filtered, the
        observations it rejected given back where they fit the points, and what they free
        triangulated again."""
        self._reset()
        self.registered[:] = True
        self.order = list(range(len(self.features)))
        self.R[:], self.t[:] = R, t
        self._retriangulate()
        self._filter()
        self._complete_tracks()
        self._retriangulate()
        self._filter()
        return self._model()

    def _reregister(self) -> int:
        """PnP of every image against the tracks the other images triangulate, kept where it
        finds clearly more inliers than the image's current pose: a pose that starts far off
        settles where its two-view tracks fit (with a narrow lens the epipolar constraints
        barely resist), which adjustment cannot leave but PnP RANSAC jumps out of. Returns how
        many images moved."""
        cfg, tr = self.cfg, self.tracks
        moved = 0
        for i in self.order:
            saved = self.X.copy(), self.valid.copy(), self.bad.copy()
            self.registered[i] = False
            # A wrong pose also spoils its tracks' points, and with them the other images'
            # observations of those tracks: all of them get a fresh chance.
            tracks_i = np.unique(tr.track[self.obs_by_image[i]])
            self.bad[np.isin(tr.track, tracks_i)] = False
            self._triangulate(tracks_i)
            self.bad[self.obs_by_image[i]] = False
            obs = self._correspondences(i)
            pose = self._pnp(i, obs) if len(obs) >= cfg.pnp_min_inliers else None
            self.registered[i] = True
            if pose is not None:
                err, z = self._reproject(obs)
                current = int(((err <= cfg.pnp_max_error) & (z > 0)).sum())
                if pose[2] > max(1.2 * current, cfg.pnp_min_inliers):
                    self.R[i], self.t[i] = pose[0], pose[1]
                    moved += 1
            self.X, self.valid, self.bad = saved
        return moved

    def _model(self) -> Model:
        return Model(
            list(self.order),
            self.R.copy(),
            self.t.copy(),
            self.intr.copy(),
            self.X.copy(),
            self.valid.copy(),
            self._usable(),
            list(self.from_pairs),
            self.relaxed,
        )


def _camera_groups(sizes: list[tuple[int, int]], mode: str, priors: Array) -> NDArray[np.int64]:
    """Camera of every image: one per image, or one per device and lens: per image size in either
    orientation (a phone held upright or sideways) and EXIF focal ``priors`` (NaN: none; a phone's
    wide and tele lenses give photos of one size). A photo without EXIF joins the photos of its
    size with the most common focal, since stripped EXIF rarely means another camera."""
    if mode == "per-image":
        return np.arange(len(sizes))
    device = [(max(s), min(s)) for s in sizes]
    exif = [None if np.isnan(f) else round(float(f), 1) for f in priors]
    common = {}
    for d in set(device):
        known = [f for dd, f in zip(device, exif, strict=True) if dd == d and f is not None]
        common[d] = max(known, key=known.count) if known else None
    lens = [common[d] if f is None else f for d, f in zip(device, exif, strict=True)]
    keys = sorted(set(zip(device, lens, strict=True)), key=str)
    return np.array([keys.index(k) for k in zip(device, lens, strict=True)], np.int64)


def on_camera_centres(features: list[Features], camera_of: NDArray[np.int64]) -> list[Features]:
    """``features`` as their camera sees them: an image turned against its camera's most common
    size gets that size and keypoints moved by the difference of the two centres. With the
    principal point at the image centre and square pixels, an upright and a sideways photo of one
    device are one SIMPLE_RADIAL camera up to that shift, so they share its focal and distortion."""
    out = list(features)
    for c in np.unique(camera_of):
        members = np.flatnonzero(camera_of == c)
        sizes = [features[i].size for i in members]
        common = max(sizes, key=sizes.count)
        for i in members:
            if features[i].size != common:
                shift = (np.array(common) - np.array(features[i].size)) / 2
                out[i] = replace(features[i], keypoints=features[i].keypoints + shift, size=common)
    return out


def initial_intrinsics(
    features: list[Features], camera_of: NDArray[np.int64], geometries: dict[tuple[int, int], TwoView], priors: Array
) -> tuple[Array, list[str]]:
    """SIMPLE_RADIAL parameters per camera (the median of its images' EXIF focal ``priors`` where
    they have one), and where each focal came from."""
    intr, sources = [], []
    for c, (w, h) in enumerate(camera_sizes(features, camera_of).tolist()):
        members = np.flatnonzero(camera_of == c)
        guess = default_focal(w, h)
        known = priors[members][~np.isnan(priors[members])]
        focal, source = (float(np.median(known)) if len(known) else None), "exif"
        if focal is None:
            group = {int(k) for k in members} if len(members) > 1 else None
            same = [g for (i, j), g in geometries.items() if group is None or (i in group and j in group)]
            focal, source = estimate_focal(same, (w / 2, h / 2), guess), "fundamental matrices"
        if focal is None:
            focal, source = guess, "1.2 x max(W, H)"
        intr.append([focal, w / 2, h / 2, 0.0])
        sources.append(source)
    return np.array(intr), sources


def to_reconstruction(
    model: Model, features: list[Features], tracks: Tracks, camera_of: NDArray[np.int64], names: list[str], camera_model: str
) -> Reconstruction:
    """``model`` as a ``Reconstruction`` with the ``features`` as extracted (``model`` is on
    ``on_camera_centres``'s): a turned image gets a camera of its own size, numbered after the
    mapper's, with its camera's focal and distortion."""
    rec = Reconstruction()
    seen = on_camera_centres(features, camera_of)
    camera_id = {}
    for i in model.registered:
        # A device's two orientations are its only two sizes, so the turned one's number is free.
        c, turned = int(camera_of[i]), features[i].size != seen[i].size
        camera_id[i] = c + 1 + len(model.intrinsics) * turned
        (w, h), (w0, h0) = features[i].size, seen[i].size
        f, cx, cy, k = model.intrinsics[c]
        params = [f, cx + (w - w0) / 2, cy + (h - h0) / 2, k][: 4 if camera_model == "SIMPLE_RADIAL" else 3]
        rec.cameras[camera_id[i]] = Camera(camera_id[i], camera_model, w, h, np.array(params))
    keep = model.usable & model.valid[tracks.track]
    point_id = -np.ones(tracks.num_tracks, np.int64)
    kept_tracks = np.flatnonzero(model.valid)
    point_id[kept_tracks] = np.arange(1, len(kept_tracks) + 1)
    for i in sorted(model.registered):
        ids = -np.ones(len(features[i].keypoints), np.int64)
        obs = np.flatnonzero(keep & (tracks.image == i))
        ids[tracks.keypoint[obs]] = point_id[tracks.track[obs]]
        rec.images[i + 1] = Image.from_Rt(
            i + 1, names[i], camera_id[i], model.R[i], model.t[i], keypoints=features[i].keypoints, point3D_ids=ids
        )
    obs = np.flatnonzero(keep)
    by_track = np.argsort(tracks.track[obs], kind="stable")
    obs = obs[by_track]
    bounds = np.searchsorted(tracks.track[obs], kept_tracks), np.searchsorted(tracks.track[obs], kept_tracks, side="right")
    for t, a, b in zip(kept_tracks, *bounds, strict=True):
        o = obs[a:b]
        colors = np.stack([features[int(tracks.image[k])].colors[int(tracks.keypoint[k])] for k in o])
        track = np.stack([tracks.image[o] + 1, tracks.keypoint[o]], axis=1)
        rec.points3D[int(point_id[t])] = Point3D(model.X[t], colors.mean(0).round().astype(np.uint8), 0.0, track)
    errors: dict[int, list[float]] = {}
    for im in rec.images.values():
        has = im.point3D_ids >= 0
        if not has.any():  # an image at a given pose may see no point
            continue
        xy, _ = im.project(rec.cameras[im.camera_id], np.stack([rec.points3D[int(p)].xyz for p in im.point3D_ids[has]]))
        for pid, e in zip(im.point3D_ids[has], np.linalg.norm(xy - im.keypoints[has], axis=1), strict=True):
            errors.setdefault(int(pid), []).append(float(e))
    for pid, errs in errors.items():
        rec.points3D[pid].error = float(np.mean(errs))
    return rec


def _score(model: Model) -> tuple[int, int]:
    return len(model.registered), int(model.valid.sum())


def _build_models(
    mapper: IncrementalMapper, num_images: int, cfg: MapperConfig, progress: bool, relaxed: bool
) -> tuple[list[Model], Model | None]:
    """Models, largest first, each from the images that earlier ones left out (started from pairs
    that meet the ``relaxed`` thresholds if so); and the first pair that no image joined by PnP (a
    model of two images), None when none."""
    models: list[Model] = []
    seed: Model | None = None
    allowed = np.ones(num_images, bool)
    for _ in range(3 * cfg.max_models):
        if len(models) == cfg.max_models or allowed.sum() < 2:
            break
        model = mapper.build(allowed, progress, relaxed)
        if model is None:
            break
        # A model of two images is a pair that could not grow; its images may join another model.
        if len(model.registered) >= 3 or num_images == 2:
            models.append(model)
            allowed[model.registered] = False
        elif seed is None:
            seed = model
    return sorted(models, key=_score, reverse=True), seed


def focal_hypotheses(
    features: list[Features], camera_of: NDArray[np.int64], intrinsics: Array, free: NDArray[np.bool_]
) -> list[Array]:
    """``intrinsics`` with the focal of every ``free`` camera set to 0.6 to 3.4 times its long side."""
    sizes = camera_sizes(features, camera_of)
    out = []
    for ratio in (0.6, 0.85, 1.2, 1.7, 2.4, 3.4):
        h = intrinsics.copy()
        h[free, 0] = ratio * sizes[free].max(axis=1)
        out.append(h)
    return out


def corner_distortion(model: Model, features: list[Features], camera_of: NDArray[np.int64]) -> Array:
    """Per camera of ``model``, how far its radial term moves the image corners, as a fraction of
    their distance from the principal point."""
    half = camera_sizes(features, camera_of) / 2
    return np.asarray(model.intrinsics[:, 3] * (half**2).sum(1) / model.intrinsics[:, 0] ** 2)


def same_model(a: Model, b: Model) -> bool:
    """The same images, and focals within 1%: two starts that converged to one model."""
    focals_agree = np.all(np.abs(a.intrinsics[:, 0] / b.intrinsics[:, 0] - 1) < 0.01)
    return sorted(a.registered) == sorted(b.registered) and bool(focals_agree)


def _best_hypothesis(models: list[Model], features: list[Features], camera_of: NDArray[np.int64], cfg: MapperConfig) -> int:
    """Index of the hypotheses' model that ranks first: plausible cameras (``max_corner_distortion``),
    then most images, then most hypotheses reaching it (its images and focals within 1%), then
    most points. Few views rarely fix the focal: the right model is the one most starts converge to
    (5 dtu24 views, global engine: two of seven reach the right 4-image model, 0.73% ATE, where a
    model of 493 points reached from one start is 5.1% off)."""

    def key(m: Model) -> tuple[bool, int, int, int]:
        plausible = bool(np.all(np.abs(corner_distortion(m, features, camera_of)) <= cfg.max_corner_distortion))
        return plausible, len(m.registered), sum(same_model(m, o) for o in models), int(m.valid.sum())

    keys = [key(m) for m in models]
    return max(range(len(models)), key=lambda i: keys[i])


def map_hypotheses(
    features: list[Features],
    tracks: Tracks,
    geometries: dict[tuple[int, int], TwoView],
    camera_of: NDArray[np.int64],
    hypotheses: list[Array],
    cfg: MapperConfig,
    progress: bool,
    focal_prior: Array | None = None,
) -> list[Model]:
    """The models (largest first) of the intrinsics hypothesis whose largest model
    ``_best_hypothesis`` ranks first, that largest model extended by ``IncrementalMapper.extend``;
    empty when no hypothesis makes a model. ``focal_prior``: per camera, NaN where none
    (``IncrementalMapper``).

    The models of PnP alone pick the hypothesis: counted with the images registered from pairs, a
    wrong model outranks right ones (10 ethiopian_head views: 4 images 7.7% off beat 3 at 0.27%).
    Only where no hypothesis grew beyond a pair do the pairs' extensions compete. Pairs that meet
    only the relaxed thresholds start models when no pair of any hypothesis meets the strict ones."""
    for relaxed in (False, True) if cfg.relaxed_start else (False,):
        found: list[tuple[IncrementalMapper, list[Model], Model | None]] = []
        for intr in tqdm(hypotheses, desc="focal hypotheses", disable=not progress or len(hypotheses) == 1, leave=False):
            mapper = IncrementalMapper(features, tracks, geometries, camera_of, intr, cfg, focal_prior)
            found.append((mapper, *_build_models(mapper, len(features), cfg, progress and len(hypotheses) == 1, relaxed)))
        if any(models or seed is not None for _, models, seed in found):
            break
    grown = [(mapper, models) for mapper, models, _ in found if models]
    if grown:
        mapper, models = grown[_best_hypothesis([m[0] for _, m in grown], features, camera_of, cfg)]
        allowed = np.ones(len(features), bool)
        for other in models[1:]:
            allowed[other.registered] = False
        return sorted([mapper.extend(models[0], allowed), *models[1:]], key=_score, reverse=True)
    extended = [mapper.extend(seed, np.ones(len(features), bool)) for mapper, _, seed in found if seed is not None]
    extended = [m for m in extended if len(m.registered) >= 3]
    return [extended[_best_hypothesis(extended, features, camera_of, cfg)]] if extended else []


def global_models(
    features: list[Features],
    tracks: Tracks,
    geometries: dict[tuple[int, int], TwoView],
    camera_of: NDArray[np.int64],
    hypotheses: list[Array],
    cfg: MapperConfig,
    progress: bool,
    threads: int,
    focal_prior: Array | None = None,
) -> tuple[list[Model], dict[str, int]]:
    """The global engine's model (a list of one, or empty) of the intrinsics hypothesis that
    ``_best_hypothesis`` ranks first: rotation averaging and positioning of the view graph's
    largest component, then the adjustment rounds of ``adjust_given``; and that view graph's counts."""
    found: list[tuple[Model, dict[str, int]]] = []
    errors = (*[e for e in cfg.global_mapper.max_errors if e > cfg.max_error], cfg.max_error)
    for intr in tqdm(hypotheses, desc="focal hypotheses", disable=not progress or len(hypotheses) == 1, leave=False):
        poses = global_poses(features, tracks, geometries, camera_of, intr, cfg.global_mapper, threads)
        if poses is None:
            continue
        mapper = IncrementalMapper(features, tracks, geometries, camera_of, intr, cfg, focal_prior)
        model = mapper.adjust_given(poses.R, poses.t, poses.posed, errors)
        # A posed image whose observations the adjustment rejected has a pose nothing supports:
        # it leaves the model, as one that PnP could not register leaves the incremental one.
        seen = _points_seen(model, tracks, len(features), supported=True)
        model.registered = [i for i in model.registered if seen[i] >= cfg.pnp_min_inliers]
        counts = {
            "view_graph_pairs": poses.pairs_used,
            "view_graph_pairs_dropped": poses.pairs_dropped,
            "view_graph_images": int(poses.posed.sum()),
        }
        found.append((model, counts))
    if not found:
        return [], {}
    model, counts = found[_best_hypothesis([m for m, _ in found], features, camera_of, cfg)]
    return [model], counts


def _points_seen(model: Model, tracks: Tracks, n: int, supported: bool) -> NDArray[np.int64]:
    """Per image, its observations of the model's points (``supported``: only those the model
    kept, not rejected as outliers)."""
    kept = model.valid[tracks.track] & (model.usable if supported else True)
    return np.bincount(tracks.image[kept], minlength=n)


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
    seen = _points_seen(model, tracks, n, supported=False)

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
    camera_of = _camera_groups([f.size for f in features], cfg.mapper.camera_mode, priors)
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
