"""Mesh extraction from trained 2DGS surfels: TSDF fusion of their rendered median depths and
colours over the training views (Open3D's ``ScalableTSDFVolume``), then the largest connected
pieces kept, as the 2DGS code does for bounded scenes.

Open3D is optional (``pip install wildsplat[mesh]``); nothing else imports it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from wildsplat.errors import WildsplatError, check_range
from wildsplat.io.ply import write_vertices

if TYPE_CHECKING:  # core loads PyTorch, which the hybrid method's import of open3d() need not
    from wildsplat.splat.core import RenderCamera


@dataclass(frozen=True)
class MeshConfig:
    voxels: int = 512
    """TSDF voxels across the depth range (``voxel = depth_range / voxels``)."""
    depth_range: float = 0.0
    """Depths beyond this are not fused; 0: twice the scene extent (the cameras' spread)."""
    sdf_trunc: float = 5.0
    """Truncation of the signed distance, in voxels (2DGS: 0.02 at 0.004 voxels)."""
    keep_clusters: int = 50
    """The largest connected pieces kept; 0 keeps all."""

    def __post_init__(self) -> None:
        check_range("mesh_voxels", self.voxels, 16)
        check_range("depth_range", self.depth_range, 0)
        check_range("sdf_trunc", self.sdf_trunc, 0, low_open=True)
        check_range("keep_clusters", self.keep_clusters, 0)


@dataclass
class Mesh:
    vertices: NDArray[np.float32]
    faces: NDArray[np.int32]
    colors: NDArray[np.uint8]

    def write_ply(self, path: str | Path) -> None:
        v, c = self.vertices, self.colors
        write_vertices(
            path, {"x": v[:, 0], "y": v[:, 1], "z": v[:, 2], "red": c[:, 0], "green": c[:, 1], "blue": c[:, 2]}, self.faces
        )

    def sample(self, n: int, seed: int = 0) -> NDArray[np.float64]:
        """``n`` points spread uniformly by area over the triangles."""
        tri = self.vertices[self.faces].astype(np.float64)
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        rng = np.random.default_rng(seed)
        pick = rng.choice(len(tri), size=n, p=area / area.sum())
        a, b = rng.random((2, n))
        flip = a + b > 1
        a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
        t = tri[pick]
        return t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])


def open3d(purpose: str = "mesh extraction") -> Any:
    """The Open3D module, or a one-line error that says what ``purpose`` needs it for."""
    try:
        import open3d as o3d
    except ImportError as exc:
        hint = "; it needs the system's libusb-1.0 (Debian: apt install libusb-1.0-0)" if "libusb" in str(exc) else ""
        raise WildsplatError(f"{purpose} needs Open3D: pip install 'wildsplat[mesh]' ({exc}{hint})") from None
    return o3d


def extract_mesh(
    render: Callable[[RenderCamera], tuple[NDArray[np.uint8], NDArray[np.float32]]],
    cameras: Sequence[RenderCamera],
    extent: float,
    cfg: MeshConfig = MeshConfig(),
    progress: bool = True,
) -> Mesh:
    """Fuse ``render(camera) -> (rgb, depth)`` (depth 0: none) over ``cameras`` into a mesh."""
    o3d = open3d()
    depth_range = cfg.depth_range or 2.0 * extent
    voxel = depth_range / cfg.voxels
    volume = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=voxel, sdf_trunc=cfg.sdf_trunc * voxel, color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8
    )
    for cam in tqdm(cameras, desc="TSDF", disable=not progress):
        rgb, depth = render(cam)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)),
            o3d.geometry.Image(np.ascontiguousarray(depth, np.float32)),
            depth_scale=1.0,
            depth_trunc=depth_range,
            convert_rgb_to_intensity=False,
        )
        # Open3D's pixel centres are integers; ours (COLMAP's) are at + 0.5.
        intrinsic = o3d.camera.PinholeCameraIntrinsic(cam.width, cam.height, cam.fx, cam.fy, cam.cx - 0.5, cam.cy - 0.5)
        extrinsic = np.eye(4)
        extrinsic[:3, :3], extrinsic[:3, 3] = cam.R.numpy(), cam.t.numpy()
        volume.integrate(rgbd, intrinsic, extrinsic)
    mesh = volume.extract_triangle_mesh()
    if len(mesh.triangles) == 0:
        raise WildsplatError("TSDF fusion gave an empty mesh: no rendered depth within the depth range")
    if cfg.keep_clusters > 0:
        clusters, sizes, _ = mesh.cluster_connected_triangles()
        clusters, sizes = np.asarray(clusters), np.asarray(sizes)
        if len(sizes) > cfg.keep_clusters:
            smallest = np.sort(sizes)[-cfg.keep_clusters]
            mesh.remove_triangles_by_mask(sizes[clusters] < smallest)
            mesh.remove_unreferenced_vertices()
    colors = np.clip(np.round(np.asarray(mesh.vertex_colors) * 255), 0, 255).astype(np.uint8)
    return Mesh(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.triangles, np.int32), colors)
