"""The mapper of our SfM: ``IncrementalMapper`` grows a model over shared features, tracks and
pair geometries, and adjusts poses that the global engine (``global_mapper``) gives it.

Mapping follows the incremental scheme of COLMAP (Schoenberger & Frahm 2016): start from a
well-conditioned pair, then repeatedly register the image that sees the most triangulated
tracks (PnP RANSAC), triangulate what it adds, bundle-adjust locally around it and globally
whenever the model has grown by ``global_ba_ratio``, filter outliers after every adjustment,
and give failed tracks another chance (retriangulation, track completion). When no image can
be added, a new model starts from the remaining images (``focal_search._build_models``).

Over 400 lines, as one class: registration, triangulation, adjustment and filtering all read
and change the state of the model being built (COLMAP's ``IncrementalMapper`` is one class too).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from wildsplat.errors import check_range
from wildsplat.sfm.bundle import BundleConfig, BundleProblem, bundle_adjust, project, unproject
from wildsplat.sfm.features import Features
from wildsplat.sfm.global_mapper import GlobalMapperConfig
from wildsplat.sfm.model import Model
from wildsplat.sfm.tracks import Tracks
from wildsplat.sfm.verify import TwoView, relative_pose, sampson_distances

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


@dataclass(frozen=True)
class MapperConfig:
    camera_mode: Literal["single", "per-image"] = "single"
    """One camera per device and lens (images of one size, upright or sideways:
    ``on_camera_centres``, and one EXIF focal: ``camera_groups``), or one camera per image."""
    camera_model: Literal["SIMPLE_RADIAL", "SIMPLE_PINHOLE"] = "SIMPLE_RADIAL"
    """SIMPLE_RADIAL (focal, principal point, one radial term) or SIMPLE_PINHOLE (no distortion)."""
    engine: Literal["incremental", "global"] = "incremental"
    """incremental: grow a model from a seed pair; global: pose every image of the view graph at
    once (``global_mapper``), then adjust."""
    global_mapper: GlobalMapperConfig = field(default_factory=GlobalMapperConfig)
    """The global engine's rotation averaging and positioning."""
    init_min_inliers: int = 50
    """Verified matches the initial pair needs."""
    init_min_angle: float = 4.0
    """Median triangulation angle (degrees) the initial pair needs."""
    relaxed_start: bool = True
    """When no pair meets ``init_min_inliers`` and ``init_min_angle``, start from pairs that meet
    ``relaxed_init_min_inliers`` and ``relaxed_init_min_angle``: such a model says so
    (``Model.relaxed_start``)."""
    relaxed_init_min_inliers: int = 25
    """``relaxed_start``: verified matches the initial pair needs."""
    relaxed_init_min_angle: float = 2.0
    """``relaxed_start``: median triangulation angle (degrees) the initial pair needs."""
    pnp_max_error: float = 6.0
    """PnP RANSAC inlier threshold in pixels."""
    pnp_min_inliers: int = 25
    """Observations of triangulated tracks, and PnP inliers among them, an image needs to register."""
    pnp_min_inlier_ratio: float = 0.25
    """Fraction of those observations that must be PnP inliers."""
    pair_min_inliers: int = 12
    """When no image sees enough triangulated tracks for PnP, one is registered from its verified pair
    with a registered image (``_register_from_pair``) if the pair's relative pose has this many
    inliers and the two thresholds below hold."""
    pair_min_support: int = 8
    """Registration from a pair: observations of tracks, or matches of the image's other pairs, that
    must fix its distance."""
    pair_min_support_ratio: float = 0.5
    """Registration from a pair: the share of those observations that must agree with the pose; most
    of a right pose's verified matches do (5 dtu24 views: the one wrong pose of 000036 from its pair
    with 000024 had 13 to 17 of 46)."""
    pair_max_bend: float = 2.0
    """Images registered from pairs are left out again when, after a global adjustment, they have
    turned two of the images that PnP registered against each other by more than this (degrees)."""
    min_angle: float = 1.5
    """Tracks seen under a smaller triangulation angle (degrees) are not kept."""
    max_error: float = 4.0
    """Observations reprojecting worse than this (pixels) are dropped after every adjustment."""
    local_ba_images: int = 6
    """Images of a local adjustment: the new one and those that share the most tracks with it."""
    global_ba_ratio: float = 1.1
    """Global adjustment whenever the number of registered images grew by this factor."""
    max_models: int = 5
    """Models grown at most, each from the images that the earlier ones left out."""
    max_corner_distortion: float = 0.2
    """A focal hypothesis's model whose radial term moves its image corners by more than this
    fraction of their distance from the centre ranks below the others: few views let the
    adjustment trade the focal for distortion (dtu24 at 3 and 5 views: the wrong models that won
    before moved them by 22-26%, the right ones of dtu24 and fox by at most 2.3%; COLMAP calls a
    SIMPLE_RADIAL ``k`` above 1 bogus). Only ranks: a kept model above it comes with a warning."""
    focal_search_max_images: int = 20
    """Without an EXIF focal, sets up to this size are mapped once per focal hypothesis (0.6 to 3.4
    times the long side, and the estimate from the fundamental matrices) and ``best_hypothesis``
    picks a model: few views rarely pin the focal down from pairs alone, and views that all look
    at one object are the degenerate case of pairwise self-calibration."""
    bundle: BundleConfig = field(default_factory=BundleConfig)
    """The bundle adjustment's solver, loss and refined intrinsics."""

    def __post_init__(self) -> None:
        check_range("init_min_inliers", self.init_min_inliers, 8)
        check_range("init_min_angle", self.init_min_angle, 0)
        check_range("relaxed_init_min_inliers", self.relaxed_init_min_inliers, 8)
        check_range("relaxed_init_min_angle", self.relaxed_init_min_angle, 0)
        check_range("pnp_max_error", self.pnp_max_error, 0, low_open=True)
        check_range("pnp_min_inliers", self.pnp_min_inliers, 4)  # PnP's minimal sample plus one to check it
        check_range("pnp_min_inlier_ratio", self.pnp_min_inlier_ratio, 0, 1)
        check_range("pair_min_inliers", self.pair_min_inliers, 5)
        check_range("pair_min_support", self.pair_min_support, 0)
        check_range("pair_min_support_ratio", self.pair_min_support_ratio, 0, 1)
        check_range("pair_max_bend", self.pair_max_bend, 0, low_open=True)
        check_range("min_angle", self.min_angle, 0)
        check_range("max_error", self.max_error, 0, low_open=True)
        check_range("local_ba_images", self.local_ba_images, 1)
        check_range("global_ba_ratio", self.global_ba_ratio, 1)
        check_range("max_models", self.max_models, 1)
        check_range("max_corner_distortion", self.max_corner_distortion, 0, low_open=True)
        check_range("focal_search_max_images", self.focal_search_max_images, 0)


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
