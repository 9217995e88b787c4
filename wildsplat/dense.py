"""The dense stage: a dense coloured cloud along solved cameras, for the splats to start from.

Each registered image is paired with the ``neighbours`` images it shares the most sparse points
with; the stereo pointmap source (``pointmap.stereo``: rectification along the given poses,
semi-global matching both ways with a left-right check) gives each pair's depth on the first
image's pixels, which the poses place in the world. Multi-view consistency between the pairs is
not checked here (the cleaning stage's outlier removal and mask filter follow); the undistorted
cameras of ``sparse/0`` must share one focal length, as the stereo source assumes.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wildsplat.clean import Mask, budget_cloud
from wildsplat.errors import WildsplatError, check_range
from wildsplat.pointmap.graph import strongest_partners
from wildsplat.pointmap.stereo import StereoConfig, StereoSource
from wildsplat.reconstruction import DenseCloud, Reconstruction
from wildsplat.sfm.features import read_image

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DenseConfig:
    neighbours: int = 3
    """Stereo partners per image: those it shares the most sparse points with."""
    stride: int = 2
    """Every ``stride``-th pixel of each depth map enters the cloud (in both directions)."""
    max_points: int = 2_000_000
    """The fused cloud is voxel-downsampled to about this many points."""
    stereo: StereoConfig = field(default_factory=StereoConfig)

    def __post_init__(self) -> None:
        check_range("neighbours", self.neighbours, 1)
        check_range("stride", self.stride, 1)
        check_range("max_points", self.max_points, 1)


@dataclass
class DenseResult:
    cloud: DenseCloud
    counts: dict[str, int]
    timings: dict[str, float]
    dropped: dict[str, str]
    """Pairs (``"a|b"``) that gave no depth, and why."""


def stereo_pairs(rec: Reconstruction, ids: list[int], neighbours: int) -> list[tuple[int, int]]:
    """Pairs ``(i, j)``, ``i < j``, of indices into ``ids`` (image ids): each image with the
    ``neighbours`` it shares the most sparse points with."""
    index = {iid: k for k, iid in enumerate(ids)}
    shared: dict[tuple[int, int], int] = {}
    for p in rec.points3D.values():
        seen = sorted({index[int(i)] for i in p.track[:, 0]})
        for k, a in enumerate(seen):
            for b in seen[k + 1 :]:
                shared[(a, b)] = shared.get((a, b), 0) + 1
    return sorted(strongest_partners(len(ids), shared, neighbours))


def dense_cloud(rec: Reconstruction, image_dir: Path, cfg: DenseConfig = DenseConfig(),
                masks: dict[int, Mask] | None = None, progress: bool = True) -> DenseResult:  # fmt: skip
    """A dense cloud from the undistorted model ``rec`` and its images in ``image_dir``;
    ``masks`` (by image id, at the images' size) keep only the pixels inside them."""
    t0 = time.perf_counter()
    focals = {round(c.focal[0], 3) for c in rec.cameras.values()} | {round(c.focal[1], 3) for c in rec.cameras.values()}
    sizes = {(c.width, c.height) for c in rec.cameras.values()}
    if len(focals) > 1 or len(sizes) > 1 or any(c.has_distortion for c in rec.cameras.values()):
        raise WildsplatError("dense stereo needs one undistorted camera for all images (one focal length, one size): "
                             "solve with --camera-mode single")  # fmt: skip
    ids = sorted(rec.images, key=lambda i: rec.images[i].name)
    pairs = stereo_pairs(rec, ids, cfg.neighbours)
    if not pairs:
        raise WildsplatError("no two registered images share sparse points: nothing to match densely")
    images = [read_image(image_dir / rec.images[i].name) for i in ids]
    source = StereoSource(cfg.stereo, focal_prior=next(iter(focals)))
    poses = {k: (rec.images[i].R, rec.images[i].tvec) for k, i in enumerate(ids)}
    wanted = pairs + [(j, i) for i, j in pairs]
    predicted = source.predict(images, wanted, progress, poses)
    timings: dict[str, Any] = {"matching": source.timings.get("matching", 0.0), "stereo": source.timings.get("stereo", 0.0)}
    t_fusion = time.perf_counter()
    xyz: list[NDArray[np.float32]] = []
    rgb: list[NDArray[np.uint8]] = []
    conf: list[NDArray[np.float32]] = []
    s = cfg.stride
    for pm in predicted:
        (R1, t1), (R2, t2) = poses[pm.i], poses[pm.j]
        baseline = float(np.linalg.norm(t2 - R2 @ R1.T @ t1))  # the pointmaps have a unit baseline
        pts, c = pm.pts_i[::s, ::s], pm.conf_i[::s, ::s]
        keep = (c > 0) & np.isfinite(pts).all(-1)
        if masks is not None and ids[pm.i] in masks:
            keep &= masks[ids[pm.i]][::s, ::s]
        world = (baseline * pts[keep].astype(np.float64) - t1) @ R1
        xyz.append(world.astype(np.float32))
        rgb.append(images[pm.i][::s, ::s][keep])
        conf.append(c[keep].astype(np.float32))
    if not xyz or sum(len(x) for x in xyz) == 0:
        reasons = "; ".join(sorted(set(source.dropped.values())))
        raise WildsplatError(f"dense stereo gave no depth for any of the {len(pairs)} image pairs ({reasons})")
    cloud = DenseCloud(np.concatenate(xyz), np.concatenate(rgb), np.concatenate(conf))
    fused = len(cloud)
    cloud = budget_cloud(cloud, cfg.max_points)
    timings["fusion"] = time.perf_counter() - t_fusion
    timings["total"] = time.perf_counter() - t0
    names = [rec.images[i].name for i in ids]
    dropped = {f"{names[a]}|{names[b]}": why for (a, b), why in source.dropped.items()}
    counts = {"pairs": len(pairs), "pairs_matched": len({(min(p.i, p.j), max(p.i, p.j)) for p in predicted}),
              "depth_points": fused, "dense_points": len(cloud)}  # fmt: skip
    return DenseResult(cloud, counts, timings, dropped)
