"""Known-answer check of camera conventions on real images: with correct intrinsics and poses,
SIFT matches of two views lie on each other's epipolar lines."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from wildsplat.reconstruction import Reconstruction


def sift_matches(path_a: Path, path_b: Path, max_size: int = 1200) -> tuple[np.ndarray, np.ndarray, float]:
    """Ratio-test matches in COLMAP pixel coordinates of the full-size images."""
    imgs, scales = [], []
    for p in (path_a, path_b):
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        s = min(1.0, max_size / max(img.shape))
        imgs.append(cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else img)
        scales.append(s)
    sift = cv2.SIFT_create(4000)
    (ka, da), (kb, db) = (sift.detectAndCompute(i, None) for i in imgs)
    pairs = cv2.BFMatcher().knnMatch(da, db, k=2)
    good = [m for m, n in pairs if m.distance < 0.75 * n.distance]
    pa = (np.array([ka[m.queryIdx].pt for m in good]) + 0.5) / scales[0]
    pb = (np.array([kb[m.trainIdx].pt for m in good]) + 0.5) / scales[1]
    return pa, pb, 1.0 / scales[1]


def epipolar_errors(rec: Reconstruction, name_a: str, name_b: str, pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    """Distance in pixels of image b from each match's epipolar line."""
    by_name = rec.image_by_name()
    a, b = by_name[name_a], by_name[name_b]
    cam_a, cam_b = rec.cameras[a.camera_id], rec.cameras[b.camera_id]
    R = b.R @ a.R.T
    t = b.tvec - R @ a.tvec
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
    ra, rb = cam_a.pixels_to_rays(pa), cam_b.pixels_to_rays(pb)
    lines = ra @ E.T
    dist = np.abs(np.sum(lines * rb, axis=1)) / np.linalg.norm(lines[:, :2], axis=1)
    return dist * cam_b.focal[0]
