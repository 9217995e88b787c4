"""Export a reconstruction as the folder that splatting trainers read.

The original 3DGS code takes only PINHOLE / SIMPLE_PINHOLE cameras and 2DGS wants the principal
point at the image centre, so cameras with distortion or an off-centre principal point are
resampled to an ideal PINHOLE camera of the same size and focal length first.
"""

from __future__ import annotations

import os
import shutil
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from wildsplat.clean import Mask, read_masks, write_masks
from wildsplat.errors import WildsplatError
from wildsplat.io.atomic import atomic_dir
from wildsplat.io.colmap import write_model
from wildsplat.io.ply import write_cloud
from wildsplat.io.transforms import write_transforms
from wildsplat.reconstruction import Camera, DenseCloud, Image, Reconstruction
from wildsplat.runfolder import RunFolder


@dataclass(frozen=True)
class ExportConfig:
    colmap_text: bool = False
    """Also write sparse/0 as .txt next to the .bin files."""
    center_principal_point: bool = True
    """Resample so the principal point is the image centre (2DGS needs it)."""


def ideal_camera(cam: Camera, center_principal_point: bool = True) -> Camera:
    (fx, fy), (cx, cy) = cam.focal, cam.principal_point
    if center_principal_point:
        cx, cy = cam.width / 2, cam.height / 2
    return Camera(cam.id, "PINHOLE", cam.width, cam.height, np.array([fx, fy, cx, cy]))


def _needs_resampling(cam: Camera, ideal: Camera) -> bool:
    return cam.has_distortion or not np.allclose(cam.principal_point, ideal.principal_point, atol=1e-6)


def resampling_maps(rec: Reconstruction, ideal: dict[int, Camera]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """``cv2.remap`` maps from each camera that needs resampling to its ideal PINHOLE camera."""
    maps: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for cid, cam in rec.cameras.items():
        if _needs_resampling(cam, ideal[cid]):
            new = ideal[cid]
            xs, ys = np.meshgrid(np.arange(new.width) + 0.5, np.arange(new.height) + 0.5)
            rays = new.pixels_to_rays(np.stack([xs.ravel(), ys.ravel()], 1))
            src = cam.cam_to_pixels(rays) - 0.5  # cv2.remap counts pixel centres from 0
            maps[cid] = (
                src[:, 0].reshape(new.height, new.width).astype(np.float32),
                src[:, 1].reshape(new.height, new.width).astype(np.float32),
            )
    return maps


def undistort(
    rec: Reconstruction,
    image_dir: Path,
    out_dir: Path,
    center_principal_point: bool = True,
    progress: bool = True,
    masks: dict[str, Mask] | None = None,
    masks_out: Path | None = None,
) -> Reconstruction:
    """Write undistorted images of ``rec`` to ``out_dir`` and return the matching PINHOLE model.
    ``masks`` (by image name, at the model's image sizes) go to ``masks_out`` through the same
    mapping, nearest neighbour, so that a mask covers the same pixels as its image."""
    ideal = {cid: ideal_camera(c, center_principal_point) for cid, c in rec.cameras.items()}
    maps = resampling_maps(rec, ideal)
    out = Reconstruction(cameras=ideal, points3D=dict(rec.points3D), dense=rec.dense)
    out_dir.mkdir(parents=True, exist_ok=True)
    resampled_masks: dict[str, Mask] = {}
    for iid, im in tqdm(rec.images.items(), desc="undistort images", disable=not progress):
        src_path = image_dir / im.name
        if not src_path.exists():
            raise WildsplatError(f"image {im.name} of the model is missing from {image_dir}")
        keypoints = im.keypoints
        mask = None if masks is None else masks.get(im.name)
        if im.camera_id in maps:
            img = cv2.imread(str(src_path), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise WildsplatError(f"image {src_path} is not readable")
            mx, my = maps[im.camera_id]
            cv2.imwrite(str(out_dir / im.name), cv2.remap(img, mx, my, cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_CONSTANT))
            rays = rec.cameras[im.camera_id].pixels_to_rays(keypoints)
            keypoints = rays[:, :2] * np.array(ideal[im.camera_id].focal) + np.array(ideal[im.camera_id].principal_point)
            if mask is not None:
                mask = cv2.remap(mask.astype(np.uint8), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0
        else:
            _link_or_copy(src_path, out_dir / im.name)
        if mask is not None:
            resampled_masks[im.name] = mask
        out.images[iid] = Image(im.id, im.name, im.camera_id, im.qvec, im.tvec, keypoints, im.point3D_ids)
    if masks_out is not None:
        write_masks(resampled_masks, masks_out)
    return out


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def splat_init_cloud(rec: Reconstruction) -> DenseCloud:
    """The dense cloud when there is one, else the sparse points; normals zero when unknown,
    because the 3DGS loader reads nx, ny, nz."""
    cloud = rec.dense if rec.dense is not None and len(rec.dense) else rec.sparse_cloud()
    if cloud.normals is None:
        cloud = DenseCloud(cloud.xyz, cloud.rgb, cloud.confidence, np.zeros_like(cloud.xyz, dtype=np.float32))
    return cloud


def write_init_cloud(out: Path, cloud: DenseCloud) -> None:
    """The cloud that initialises the splats, as ``points3D.ply`` and ``sparse/0/points3D.ply``.

    3DGS converts points3D.bin to ``sparse/0/points3D.ply`` on first use unless that file
    exists, so writing it there makes the original code start from our (dense, cleaned) cloud.
    """
    write_cloud(out / "sparse" / "0" / "points3D.ply", cloud)
    write_cloud(out / "points3D.ply", cloud)


def export(
    rec: Reconstruction,
    image_dir: Path,
    out: Path,
    cfg: ExportConfig = ExportConfig(),
    masks_dir: Path | None = None,
    progress: bool = True,
) -> Reconstruction:
    """Write ``images/``, ``sparse/0/``, ``points3D.ply`` and ``transforms.json`` into ``out``, and
    ``masks/`` (undistorted like the images) when ``masks_dir`` holds masks of the model's images."""
    if not rec.images:
        raise WildsplatError("nothing to export: the reconstruction has no registered images")
    masks = None
    if masks_dir is not None and masks_dir.is_dir():
        sizes = {im.name: (rec.cameras[im.camera_id].width, rec.cameras[im.camera_id].height) for im in rec.images.values()}
        masks = read_masks(sizes, masks_dir)[0]
    # The export replaces masks/ or removes a stale one: only ever wildsplat's own (a caller that
    # is no run stage has no RunFolder.writing around it).
    RunFolder(out).check_writable(out / "masks")
    with atomic_dir(out / "images") as tmp_images, atomic_dir(out / "masks") if masks else nullcontext() as tmp_masks:
        ideal = undistort(rec, image_dir, tmp_images, cfg.center_principal_point, progress, masks, tmp_masks)
    if not masks:
        shutil.rmtree(out / "masks", ignore_errors=True)  # an earlier export's, of masks no longer given
    cloud = splat_init_cloud(ideal)
    write_model(ideal, out / "sparse" / "0", "both" if cfg.colmap_text else "bin")
    write_init_cloud(out, cloud)
    # A copy that an earlier 'clean' kept of the previous export would be cleaned instead of this cloud.
    RunFolder(out).raw_ply.unlink(missing_ok=True)
    write_transforms(ideal, out / "transforms.json", mask_dir="masks" if masks else None)
    return ideal
