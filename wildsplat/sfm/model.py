"""A model of our SfM's mappers (poses, intrinsics, points and which observations they keep),
and that model as a ``Reconstruction``.

The mappers see an image turned against its camera's common size on that camera's centre
(``on_camera_centres``), so that an upright and a sideways photo of one device share one
camera; ``to_reconstruction`` gives each its own size back.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from wildsplat.reconstruction import Camera, Image, Point3D, Reconstruction
from wildsplat.sfm.features import Features
from wildsplat.sfm.tracks import Tracks

Array = NDArray[np.float64]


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


def camera_groups(sizes: list[tuple[int, int]], mode: str, priors: Array) -> NDArray[np.int64]:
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


def points_seen(model: Model, tracks: Tracks, n: int, supported: bool) -> NDArray[np.int64]:
    """Per image, its observations of the model's points (``supported``: only those the model
    kept, not rejected as outliers)."""
    kept = model.valid[tracks.track] & (model.usable if supported else True)
    return np.bincount(tracks.image[kept], minlength=n)
