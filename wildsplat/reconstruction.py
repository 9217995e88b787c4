"""The one data model that flows through every stage.

Conventions, fixed here once:

* Camera frame: OpenCV / COLMAP, x right, y down, z forward.
* Poses are world-to-camera, ``x_cam = R @ x_world + t``, stored as COLMAP stores them: a
  Hamilton quaternion ``qvec = (w, x, y, z)`` and a translation ``tvec``. ``R`` is derived.
* Pixel coordinates follow COLMAP: the centre of the top-left pixel is at ``(0.5, 0.5)``.
  OpenCV functions put it at ``(0, 0)``; convert with ``OPENCV_TO_COLMAP_PIXEL`` where they meet.
* Camera models and parameter orders are COLMAP's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wildsplat.errors import WildsplatError
from wildsplat.geometry import qvec_to_rotmat, rotmat_to_qvec

Array = NDArray[np.float64]

#: Add to an OpenCV pixel coordinate to get the COLMAP one.
OPENCV_TO_COLMAP_PIXEL = 0.5


@dataclass(frozen=True)
class CameraModel:
    name: str
    model_id: int
    params: tuple[str, ...]


CAMERA_MODELS: dict[str, CameraModel] = {
    m.name: m
    for m in (
        CameraModel("SIMPLE_PINHOLE", 0, ("f", "cx", "cy")),
        CameraModel("PINHOLE", 1, ("fx", "fy", "cx", "cy")),
        CameraModel("SIMPLE_RADIAL", 2, ("f", "cx", "cy", "k")),
        CameraModel("RADIAL", 3, ("f", "cx", "cy", "k1", "k2")),
        CameraModel("OPENCV", 4, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    )
}
CAMERA_MODEL_BY_ID: dict[int, CameraModel] = {m.model_id: m for m in CAMERA_MODELS.values()}


def camera_model(name_or_id: str | int) -> CameraModel:
    table: dict[str, CameraModel] | dict[int, CameraModel]
    table = CAMERA_MODEL_BY_ID if isinstance(name_or_id, int) else CAMERA_MODELS
    try:
        return table[name_or_id]  # type: ignore[index]
    except KeyError:
        supported = ", ".join(CAMERA_MODELS)
        raise WildsplatError(f"camera model {name_or_id!r} is not supported (supported: {supported})") from None


@dataclass
class Camera:
    id: int
    model: str
    width: int
    height: int
    params: Array

    def __post_init__(self) -> None:
        self.params = np.asarray(self.params, dtype=np.float64)
        expected = len(camera_model(self.model).params)
        if self.params.shape != (expected,):
            raise WildsplatError(f"camera {self.id}: model {self.model} takes {expected} parameters, got {self.params.size}")

    @property
    def focal(self) -> tuple[float, float]:
        p = self.params
        if self.model in ("PINHOLE", "OPENCV"):
            return float(p[0]), float(p[1])
        return float(p[0]), float(p[0])

    @property
    def principal_point(self) -> tuple[float, float]:
        p = self.params
        if self.model in ("PINHOLE", "OPENCV"):
            return float(p[2]), float(p[3])
        return float(p[1]), float(p[2])

    @property
    def K(self) -> Array:
        """Intrinsic matrix in COLMAP pixel coordinates."""
        (fx, fy), (cx, cy) = self.focal, self.principal_point
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        n_intr = 4 if self.model in ("PINHOLE", "OPENCV") else 3
        return bool(np.any(self.params[n_intr:] != 0.0))

    def _distort(self, u: Array, v: Array) -> tuple[Array, Array]:
        """Normalised undistorted -> normalised distorted coordinates (COLMAP's formulas)."""
        p = self.params
        r2 = u * u + v * v
        if self.model in ("SIMPLE_PINHOLE", "PINHOLE"):
            return u, v
        if self.model == "SIMPLE_RADIAL":
            radial = p[3] * r2
            return u + u * radial, v + v * radial
        if self.model == "RADIAL":
            radial = p[3] * r2 + p[4] * r2 * r2
            return u + u * radial, v + v * radial
        k1, k2, p1, p2 = p[4:8]
        radial = k1 * r2 + k2 * r2 * r2
        uv = u * v
        du = u * radial + 2 * p1 * uv + p2 * (r2 + 2 * u * u)
        dv = v * radial + 2 * p2 * uv + p1 * (r2 + 2 * v * v)
        return u + du, v + dv

    def cam_to_pixels(self, x_cam: Array) -> Array:
        """Project camera-frame points ``(N, 3)`` to COLMAP pixels ``(N, 2)``."""
        x_cam = np.asarray(x_cam, dtype=np.float64)
        u, v = self._distort(x_cam[:, 0] / x_cam[:, 2], x_cam[:, 1] / x_cam[:, 2])
        (fx, fy), (cx, cy) = self.focal, self.principal_point
        return np.stack([fx * u + cx, fy * v + cy], axis=1)

    def pixels_to_rays(self, xy: Array, iterations: int = 50) -> Array:
        """Normalised camera rays ``(N, 3)`` with ``z = 1`` through COLMAP pixels ``(N, 2)``.

        Distortion is inverted by fixed-point iteration, which converges for the moderate
        distortion of real lenses in the supported models.
        """
        xy = np.asarray(xy, dtype=np.float64)
        (fx, fy), (cx, cy) = self.focal, self.principal_point
        ud, vd = (xy[:, 0] - cx) / fx, (xy[:, 1] - cy) / fy
        u, v = ud.copy(), vd.copy()
        if self.has_distortion:
            for _ in range(iterations):
                du, dv = self._distort(u, v)
                u, v = u + (ud - du), v + (vd - dv)
        return np.stack([u, v, np.ones_like(u)], axis=1)

    def scaled(self, sx: float, sy: float, width: int, height: int) -> Camera:
        """The same lens on an image resized by ``(sx, sy)`` (pixel-corner origin, so exact)."""
        p = self.params.copy()
        if self.model in ("PINHOLE", "OPENCV"):
            p[[0, 2]] *= sx
            p[[1, 3]] *= sy
        else:
            if not np.isclose(sx, sy, rtol=1e-3):
                raise WildsplatError(f"camera {self.id}: model {self.model} cannot scale x and y apart")
            p[:3] *= sx
        return Camera(self.id, self.model, width, height, p)


@dataclass
class Image:
    """A registered image: its pose, and its keypoints with the ids of their 3D points."""

    id: int
    name: str
    camera_id: int
    qvec: Array
    tvec: Array
    keypoints: Array = field(default_factory=lambda: np.zeros((0, 2)))
    point3D_ids: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        self.qvec = np.asarray(self.qvec, dtype=np.float64)
        self.tvec = np.asarray(self.tvec, dtype=np.float64)
        self.keypoints = np.asarray(self.keypoints, dtype=np.float64).reshape(-1, 2)
        self.point3D_ids = np.asarray(self.point3D_ids, dtype=np.int64).reshape(-1)
        if len(self.point3D_ids) != len(self.keypoints):
            raise WildsplatError(f"image {self.name}: keypoints and point3D ids differ in length")

    @classmethod
    def from_Rt(cls, id: int, name: str, camera_id: int, R: ArrayLike, t: ArrayLike, **kw: object) -> Image:
        return cls(id, name, camera_id, rotmat_to_qvec(R), np.asarray(t, dtype=np.float64), **kw)  # type: ignore[arg-type]

    @property
    def R(self) -> Array:
        return qvec_to_rotmat(self.qvec)

    @property
    def center(self) -> Array:
        return -self.R.T @ self.tvec

    @property
    def world_to_cam(self) -> Array:
        """4x4 world-to-camera matrix."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.tvec
        return T

    def project(self, camera: Camera, x_world: ArrayLike) -> tuple[Array, Array]:
        """Pixels ``(N, 2)`` and camera-frame depths ``(N,)`` of world points."""
        x_cam = np.asarray(x_world, dtype=np.float64) @ self.R.T + self.tvec
        return camera.cam_to_pixels(x_cam), x_cam[:, 2]

    def backproject(self, camera: Camera, xy: ArrayLike, depth: ArrayLike) -> Array:
        """World points at camera-frame depths ``depth`` ``(N,)`` behind COLMAP pixels ``xy``
        ``(N, 2)``: the inverse of ``project``."""
        x_cam = camera.pixels_to_rays(np.asarray(xy, dtype=np.float64)) * np.asarray(depth, dtype=np.float64)[:, None]
        return (x_cam - self.tvec) @ self.R


@dataclass
class Point3D:
    """A sparse point; ``track`` rows are ``(image_id, keypoint index)``."""

    xyz: Array
    rgb: NDArray[np.uint8]
    error: float
    track: NDArray[np.int64]

    def __post_init__(self) -> None:
        self.xyz = np.asarray(self.xyz, dtype=np.float64)
        self.rgb = np.asarray(self.rgb, dtype=np.uint8)
        self.track = np.asarray(self.track, dtype=np.int64).reshape(-1, 2)


@dataclass
class DenseCloud:
    xyz: NDArray[np.float32]
    rgb: NDArray[np.uint8]
    confidence: NDArray[np.float32] | None = None
    normals: NDArray[np.float32] | None = None
    views: NDArray[np.uint8] | None = None
    """Per point, how many views' depth maps agree with it (multi-view stereo clouds)."""

    def __len__(self) -> int:
        return len(self.xyz)

    def subset(self, keep: NDArray[np.bool_] | NDArray[np.int64]) -> DenseCloud:
        return DenseCloud(
            self.xyz[keep],
            self.rgb[keep],
            None if self.confidence is None else self.confidence[keep],
            None if self.normals is None else self.normals[keep],
            None if self.views is None else self.views[keep],
        )


@dataclass
class Reconstruction:
    cameras: dict[int, Camera] = field(default_factory=dict)
    images: dict[int, Image] = field(default_factory=dict)
    points3D: dict[int, Point3D] = field(default_factory=dict)
    dense: DenseCloud | None = None

    def image_by_name(self) -> dict[str, Image]:
        return {im.name: im for im in self.images.values()}

    def points_xyz(self) -> Array:
        if not self.points3D:
            return np.zeros((0, 3))
        return np.stack([p.xyz for p in self.points3D.values()])

    def points_rgb(self) -> NDArray[np.uint8]:
        if not self.points3D:
            return np.zeros((0, 3), dtype=np.uint8)
        return np.stack([p.rgb for p in self.points3D.values()])

    def sparse_cloud(self) -> DenseCloud:
        """The sparse points as a cloud (positions and colours)."""
        return DenseCloud(self.points_xyz().astype(np.float32), self.points_rgb())

    def centers(self) -> Array:
        return np.stack([im.center for im in self.images.values()])

    def mean_track_length(self) -> float:
        if not self.points3D:
            return 0.0
        return float(np.mean([len(p.track) for p in self.points3D.values()]))

    def reprojection_errors(self) -> Array:
        """Pixel error of every observation of every sparse point."""
        errors = []
        for im in self.images.values():
            has = im.point3D_ids >= 0
            if not has.any():
                continue
            xyz = np.stack([self.points3D[int(i)].xyz for i in im.point3D_ids[has]])
            xy, _ = im.project(self.cameras[im.camera_id], xyz)
            errors.append(np.linalg.norm(xy - im.keypoints[has], axis=1))
        return np.concatenate(errors) if errors else np.zeros(0)

    def without_images(self, names: set[str] | list[str]) -> Reconstruction:
        """A copy without the images ``names``: their observations leave the tracks, and points
        seen by fewer than two of the remaining images go. The dense cloud is kept whole (it
        carries no record of the views that made it)."""
        gone = set(names)
        drop = np.array([im.id for im in self.images.values() if im.name in gone], dtype=np.int64)
        images = {i: im for i, im in self.images.items() if im.name not in gone}
        points = {}
        for pid, pt in self.points3D.items():
            track = pt.track[~np.isin(pt.track[:, 0], drop)]
            if len(np.unique(track[:, 0])) >= 2:
                points[pid] = Point3D(pt.xyz, pt.rgb, pt.error, track)
        alive = np.fromiter(points, dtype=np.int64, count=len(points))
        kept = {
            i: Image(
                im.id,
                im.name,
                im.camera_id,
                im.qvec,
                im.tvec,
                im.keypoints,
                np.where(np.isin(im.point3D_ids, alive), im.point3D_ids, -1),
            )
            for i, im in images.items()
        }
        cameras = {c: cam for c, cam in self.cameras.items() if any(im.camera_id == c for im in kept.values())}
        return Reconstruction(cameras, kept, points, self.dense)

    def validate(self) -> None:
        """Check that ids refer to existing cameras, images and points, both ways."""
        for im in self.images.values():
            if im.camera_id not in self.cameras:
                raise WildsplatError(f"image {im.name} refers to missing camera {im.camera_id}")
            for idx in np.flatnonzero(im.point3D_ids >= 0):
                pid = int(im.point3D_ids[idx])
                if pid not in self.points3D:
                    raise WildsplatError(f"image {im.name} refers to missing point {pid}")
        for pid, pt in self.points3D.items():
            for image_id, idx in pt.track:
                obs = self.images.get(int(image_id))
                if obs is None or idx >= len(obs.point3D_ids) or obs.point3D_ids[idx] != pid:
                    raise WildsplatError(f"point {pid}: track element ({image_id}, {idx}) is inconsistent")
