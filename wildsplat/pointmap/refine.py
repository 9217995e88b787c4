"""Bundle adjustment of the aligned poses on the stereo source's verified matches.

A stereo pair's pointmaps are only as right as that pair's relative pose, and on pairs with
few matches the essential matrix leaves degrees of error (dtu24, docs/BENCHMARKS.md). The
global alignment makes the pairs agree with each other, but it cannot undo the distortion each
one carries. Tracks over all pairs pin the poses down far better than any single pair: the
aligned poses start our SfM's bundle adjustment (every track triangulated, adjusted, filtered,
with an outlier threshold that tightens round by round), and the stereo source then matches
every pair again along the refined poses.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from wildsplat.errors import WildsplatError
from wildsplat.geometry import rotation_angle_deg
from wildsplat.sfm.bundle import BundleConfig, BundleProblem, residuals
from wildsplat.sfm.features import Features
from wildsplat.sfm.mapper import IncrementalMapper, MapperConfig
from wildsplat.sfm.tracks import build_tracks
from wildsplat.sfm.verify import TwoView

Array = NDArray[np.float64]


@dataclass(frozen=True)
class RefineConfig:
    enabled: bool = True
    """Stereo source only: adjust the aligned poses, then match and align again along them."""
    max_errors: tuple[float, ...] = (32.0, 16.0, 8.0, 4.0)
    """Outlier thresholds (pixels) of the adjustment rounds: the aligned start may be tens of
    pixels off, the last round keeps what our SfM keeps."""
    min_angle: float = 1.5
    """Tracks seen under a smaller triangulation angle (degrees) do not constrain the poses."""
    min_points: int = 50
    """Fewer triangulated tracks than this leave the aligned poses as they are."""


@dataclass
class RefinedPoses:
    poses: dict[int, tuple[Array, Array]]
    """World-to-camera ``R``, ``t`` by image index: the posed images, and those the adjustment
    registered by PnP."""
    focal: float
    stats: dict[str, float]


def refine_poses(
    features: list[Features],
    geometries: dict[tuple[int, int], TwoView],
    poses: dict[int, tuple[Array, Array]],
    focal: float,
    refine_focal: bool,
    cfg: RefineConfig = RefineConfig(),
) -> RefinedPoses:
    """Bundle adjustment of the ``poses`` (by index into ``features``) over the tracks of all
    verified matches; images without a pose join when PnP registers them. The focal length is
    shared and refined when ``refine_focal``. Raises when too few tracks triangulate to trust
    the result."""
    t0 = time.perf_counter()
    n = len(features)
    tracks = build_tracks([len(f.keypoints) for f in features], geometries)
    w, h = features[0].size
    posed = np.zeros(n, bool)
    posed[list(poses)] = True
    R, t = np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3))
    for k, (Rk, tk) in poses.items():
        R[k], t[k] = Rk, tk
    mapper_cfg = MapperConfig(
        camera_model="SIMPLE_PINHOLE", min_angle=cfg.min_angle, bundle=BundleConfig(refine=("f",) if refine_focal else ())
    )
    mapper = IncrementalMapper(
        features, tracks, geometries, np.zeros(n, np.int64), np.array([[focal, w / 2, h / 2, 0.0]]), mapper_cfg
    )
    model = mapper.adjust_given(R, t, posed, cfg.max_errors)
    keep = model.usable & model.valid[tracks.track]
    points = int(model.valid.sum())
    if points < cfg.min_points:
        raise WildsplatError(f"only {points} tracks triangulate at the aligned poses (at least {cfg.min_points} needed)")
    obs = np.flatnonzero(keep)
    pts, obs_point = np.unique(tracks.track[obs], return_inverse=True)
    problem = BundleProblem(
        model.R, model.t, np.zeros(n, np.int64), model.intrinsics, model.X[pts], tracks.image[obs], obs_point, mapper.obs_xy[obs]
    )
    err = np.linalg.norm(residuals(problem), axis=1)
    turned = [rotation_angle_deg(model.R[k] @ Rk.T) for k, (Rk, _) in poses.items()]
    stats = {
        "tracks": float(points),
        "observations": float(len(obs)),
        "reprojection_px_median": float(np.median(err)),
        "rotation_change_deg_median": float(np.median(turned)),
        "rotation_change_deg_max": float(np.max(turned)),
        "images_added": float(len(model.registered) - len(poses)),
        "seconds": time.perf_counter() - t0,
    }
    return RefinedPoses({int(k): (model.R[k], model.t[k]) for k in model.registered}, float(model.intrinsics[0, 0]), stats)
