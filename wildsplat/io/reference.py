"""Readers for reference poses in the formats that public datasets use.

Each returns a ``Reconstruction`` with cameras and poses and no points, so evaluation compares
two objects of the same type. ``read_reference`` picks the reader from the path.
"""

from __future__ import annotations

import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wildsplat.errors import WildsplatError, check_range
from wildsplat.io.colmap import read_model
from wildsplat.io.transforms import read_transforms
from wildsplat.reconstruction import OPENCV_TO_COLMAP_PIXEL, Camera, Image, Reconstruction

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")


def sorted_image_names(folder: str | Path) -> list[str]:
    folder = Path(folder)
    if not folder.is_dir():
        raise WildsplatError(f"image folder {folder} does not exist")
    return sorted(p.name for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def image_size(folder: Path, name: str) -> tuple[int, int]:
    from PIL import Image as PILImage

    with PILImage.open(folder / name) as img:
        return img.size


def read_idr_cameras(
    path: str | Path,
    image_dir: str | Path,
    crop: tuple[float, float] = (0.0, 0.0),
    scale: float = 1.0,
    normalize: bool = True,
) -> Reconstruction:
    """IDR / NeuS ``cameras.npz``: ``world_mat_i`` = ``K [R | t]`` (4x4), ``scale_mat_i``.

    Image ``i`` is the ``i``-th image of ``image_dir`` in sorted order. ``world_mat`` refers to
    the original images; ``crop`` (left, top, in original pixels) then ``scale`` map it to the
    images in ``image_dir``. ``normalize`` applies ``scale_mat`` as NeuS does, which puts the
    object in the unit sphere. DTU's ``K`` is OpenCV-calibrated (pixel centres at integers), so
    half a pixel is added before cropping and scaling, which are exact in COLMAP's convention.
    """
    path = Path(path)
    image_dir = Path(image_dir)
    try:
        data = dict(np.load(path, allow_pickle=False))
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):  # NumPy's own message speaks of allow_pickle
        raise WildsplatError(f"{path} is not a NumPy .npz archive (expected world_mat_i / scale_mat_i arrays)") from None
    names = sorted_image_names(image_dir)
    n = sum(1 for k in data if k.startswith("world_mat_") and not k.startswith("world_mat_inv"))
    if n == 0:
        raise WildsplatError(f"{path} has no world_mat_i arrays")
    if len(names) < n:
        raise WildsplatError(f"{path} has {n} cameras but {image_dir} only {len(names)} images")
    rec = Reconstruction()
    for i in range(n):
        P = data[f"world_mat_{i}"].astype(np.float64)
        if normalize and f"scale_mat_{i}" in data:
            P = P @ data[f"scale_mat_{i}"].astype(np.float64)
        K, R, c_h = (np.asarray(a, dtype=np.float64) for a in cv2.decomposeProjectionMatrix(P[:3, :4])[:3])
        K = K / K[2, 2]
        center = (c_h[:3] / c_h[3]).reshape(3)
        fx, fy = K[0, 0] * scale, K[1, 1] * scale
        cx = (K[0, 2] + OPENCV_TO_COLMAP_PIXEL - crop[0]) * scale
        cy = (K[1, 2] + OPENCV_TO_COLMAP_PIXEL - crop[1]) * scale
        w, h = image_size(image_dir, names[i])
        rec.cameras[i + 1] = Camera(i + 1, "PINHOLE", w, h, np.array([fx, fy, cx, cy]))
        rec.images[i + 1] = Image.from_Rt(i + 1, names[i], i + 1, R, -R @ center)
    return rec


def read_llff_poses(path: str | Path, image_dir: str | Path) -> Reconstruction:
    """LLFF ``poses_bounds.npy``: per image a 3x5 ``[c2w | (h, w, f)]`` and two depth bounds.

    The rotation columns are (down, right, back) as LLFF's ``imgs2poses`` writes them; image
    ``i`` is the ``i``-th image of ``image_dir`` in sorted order, and the focal length is rescaled
    when those images are smaller than ``(h, w)``. The principal point is the image centre.
    """
    path = Path(path)
    image_dir = Path(image_dir)
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError):
        raise WildsplatError(f"{path} is not a NumPy .npy array (expected the (N, 17) poses_bounds array)") from None
    if arr.ndim != 2 or arr.shape[1] != 17:
        raise WildsplatError(f"{path}: expected an (N, 17) array, got {arr.shape}")
    names = sorted_image_names(image_dir)
    if len(names) != len(arr):
        raise WildsplatError(f"{path} has {len(arr)} poses but {image_dir} has {len(names)} images")
    rec = Reconstruction()
    for i, row in enumerate(arr.astype(np.float64)):
        m = row[:15].reshape(3, 5)
        _h0, w0, f0 = m[:, 4]
        c2w = np.eye(4)
        c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = m[:, 1], m[:, 0], -m[:, 2], m[:, 3]
        w2c = np.linalg.inv(c2w)
        w, h = image_size(image_dir, names[i])
        f = f0 * w / w0
        rec.cameras[i + 1] = Camera(i + 1, "SIMPLE_PINHOLE", w, h, np.array([f, w / 2, h / 2]))
        rec.images[i + 1] = Image.from_Rt(i + 1, names[i], i + 1, w2c[:3, :3], w2c[:3, 3])
    return rec


def read_reference(
    path: str | Path,
    image_dir: str | Path | None = None,
    crop: Sequence[float] = (0.0, 0.0),
    scale: float = 1.0,
) -> Reconstruction:
    """Reference cameras from a COLMAP model folder, ``transforms.json``, ``cameras.npz`` or
    ``poses_bounds.npy``; the last two number their cameras and need ``image_dir``."""
    path = Path(path)
    if not path.exists():
        raise WildsplatError(f"reference {path} does not exist")
    if path.is_dir():
        return read_model(path)
    if path.suffix == ".json":
        return read_transforms(path)
    if path.suffix in (".npz", ".npy"):
        if image_dir is None:
            raise WildsplatError(f"{path.name} numbers its cameras: give the image folder they refer to")
        if path.suffix == ".npz":
            return read_idr_cameras(path, image_dir, crop=(float(crop[0]), float(crop[1])), scale=scale)
        return read_llff_poses(path, image_dir)
    raise WildsplatError(
        f"unknown reference format {path.name} (expected a COLMAP folder, transforms.json, cameras.npz or poses_bounds.npy)"
    )


@dataclass(frozen=True)
class ReferenceSpec:
    """Where the reference cameras are, for evaluation."""

    path: Path
    image_dir: Path | None = None
    """Images that a numbered reference (cameras.npz, poses_bounds.npy) refers to, in sorted order."""
    crop: tuple[float, float] = (0.0, 0.0)
    """For cameras.npz: left and top crop, in original pixels, applied before ``scale``."""
    scale: float = 1.0
    """For cameras.npz: resize factor from the original images to ``image_dir``'s."""

    def load(self) -> Reconstruction:
        return read_reference(self.path, self.image_dir, self.crop, self.scale)

    def __post_init__(self) -> None:
        check_range("reference_scale", self.scale, 0, low_open=True)
        check_range("reference_crop", min(self.crop), 0)

    def paths(self) -> list[Path]:
        return [self.path] + ([] if self.image_dir is None else [self.image_dir])

    def options(self) -> list[str]:
        """The ``wildsplat run`` options that name this reference."""
        out = ["--reference", str(self.path)]
        if self.image_dir is not None:
            out += ["--reference-images", str(self.image_dir)]
        if self.crop != (0.0, 0.0):
            out += ["--reference-crop", *(f"{c:g}" for c in self.crop)]
        if self.scale != 1.0:
            out += ["--reference-scale", f"{self.scale:g}"]
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "image_dir": None if self.image_dir is None else str(self.image_dir),
            "crop": list(self.crop),
            "scale": self.scale,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> ReferenceSpec:
        image_dir = None if d["image_dir"] is None else Path(d["image_dir"])
        return cls(Path(d["path"]), image_dir, (float(d["crop"][0]), float(d["crop"][1])), float(d["scale"]))
