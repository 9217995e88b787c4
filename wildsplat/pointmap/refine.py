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

import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from wildsplat.errors import WildsplatError
from wildsplat.sfm.bundle import BundleConfig, BundleProblem, residuals
from wildsplat.sfm.features import Features
from wildsplat.sfm.incremental import IncrementalMapper, MapperConfig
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
    R: Array
    """``(N, 3, 3)`` world-to-camera rotations, in the order of the images given."""
    t: Array
    focal: float
    stats: dict[str, float]


def refine_poses(
    features: list[Features], geometries: dict[tuple[int, int], TwoView], images: list[int], R: Array, t: Array,
    focal: float, refine_focal: bool, cfg: RefineConfig = RefineConfig(),
) -> RefinedPoses:  # fmt: skip
    """Bundle adjustment of the poses ``R``, ``t`` of ``images`` (indices into ``features``) over
    the tracks of their verified matches; the focal length is shared and refined when
    ``refine_focal``. Raises when too few tracks triangulate to trust the result."""
    t0 = time.perf_counter()
    index = {k: m for m, k in enumerate(images)}
    feats = [features[k] for k in images]
    geoms = {(index[a], index[b]): g for (a, b), g in geometries.items() if a in index and b in index}
    tracks = build_tracks([len(f.keypoints) for f in feats], geoms)
    w, h = feats[0].size
    mapper_cfg = MapperConfig(camera_model="SIMPLE_PINHOLE", min_angle=cfg.min_angle,
                              bundle=BundleConfig(refine=("f",) if refine_focal else ()))  # fmt: skip
    mapper = IncrementalMapper(feats, tracks, geoms, np.zeros(len(images), np.int64),
                               np.array([[focal, w / 2, h / 2, 0.0]]), mapper_cfg)  # fmt: skip
    model = mapper.adjust_given(R, t, cfg.max_errors)
    keep = model.usable & model.valid[tracks.track]
    points = int(model.valid.sum())
    if points < cfg.min_points:
        raise WildsplatError(f"only {points} tracks triangulate at the aligned poses (at least {cfg.min_points} needed)")
    obs = np.flatnonzero(keep)
    pts, obs_point = np.unique(tracks.track[obs], return_inverse=True)
    problem = BundleProblem(model.R, model.t, np.zeros(len(images), np.int64), model.intrinsics, model.X[pts],
                            tracks.image[obs], obs_point, mapper.obs_xy[obs])  # fmt: skip
    err = np.linalg.norm(residuals(problem), axis=1)
    turned = [math.degrees(math.acos(np.clip((np.trace(a @ b.T) - 1) / 2, -1, 1))) for a, b in zip(model.R, R, strict=True)]
    stats = {
        "tracks": float(points), "observations": float(len(obs)), "reprojection_px_median": float(np.median(err)),
        "rotation_change_deg_median": float(np.median(turned)), "rotation_change_deg_max": float(np.max(turned)),
        "seconds": time.perf_counter() - t0,
    }  # fmt: skip
    return RefinedPoses(model.R, model.t, float(model.intrinsics[0, 0]), stats)
