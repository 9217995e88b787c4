"""``transforms.json`` as nerfstudio and instant-ngp read and write it.

Those files hold camera-to-world matrices in OpenGL camera axes (x right, y up, z back); the
conversion to our world-to-camera OpenCV poses happens here and nowhere else. ``cx``/``cy`` are
in the same pixel convention as COLMAP's (nerfstudio's colmap2nerf copies them unchanged).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from wildsplat.errors import WildsplatError
from wildsplat.io.atomic import write_text
from wildsplat.reconstruction import Camera, Image, Reconstruction

_OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def opencv_w2c_to_opengl_c2w(w2c: np.ndarray) -> np.ndarray:
    return np.linalg.inv(w2c) @ _OPENGL_FROM_OPENCV


def opengl_c2w_to_opencv_w2c(c2w: np.ndarray) -> np.ndarray:
    return np.linalg.inv(np.asarray(c2w, dtype=np.float64) @ _OPENGL_FROM_OPENCV)


def _intrinsics_json(cam: Camera) -> dict[str, Any]:
    (fx, fy), (cx, cy) = cam.focal, cam.principal_point
    k1 = k2 = p1 = p2 = 0.0
    if cam.model in ("SIMPLE_RADIAL", "RADIAL"):
        k1 = float(cam.params[3])
        k2 = float(cam.params[4]) if cam.model == "RADIAL" else 0.0
    elif cam.model == "OPENCV":
        k1, k2, p1, p2 = map(float, cam.params[4:8])
    return {
        "camera_model": "OPENCV",
        "w": cam.width,
        "h": cam.height,
        "fl_x": fx,
        "fl_y": fy,
        "cx": cx,
        "cy": cy,
        "k1": k1,
        "k2": k2,
        "p1": p1,
        "p2": p2,
    }


def write_transforms(
    rec: Reconstruction,
    path: str | Path,
    image_dir: str = "images",
    ply_file_path: str | None = "points3D.ply",
    mask_dir: str | None = None,
    depth_dir: str | None = None,
) -> None:
    """Write a nerfstudio ``transforms.json``; paths are relative to the file's folder.

    Masks are ``<mask_dir>/<image name>.png`` (COLMAP's naming) and depth maps
    ``<depth_dir>/<image stem>.npy`` (z-depth in scene units), when those folders are given.
    """
    cams = {cid: _intrinsics_json(c) for cid, c in rec.cameras.items()}
    shared = len(cams) == 1
    out: dict[str, Any] = dict(next(iter(cams.values()))) if shared else {"camera_model": "OPENCV"}
    frames = []
    for im in sorted(rec.images.values(), key=lambda i: i.name):
        frame: dict[str, Any] = {
            "file_path": f"{image_dir}/{im.name}",
            "transform_matrix": opencv_w2c_to_opengl_c2w(im.world_to_cam).tolist(),
            "colmap_im_id": im.id,
        }
        if mask_dir is not None:
            frame["mask_path"] = f"{mask_dir}/{im.name}.png"
        if depth_dir is not None:
            frame["depth_file_path"] = f"{depth_dir}/{Path(im.name).stem}.npy"
        if not shared:
            frame |= {k: v for k, v in cams[im.camera_id].items() if k != "camera_model"}
        frames.append(frame)
    out["frames"] = frames
    if ply_file_path is not None:
        out["ply_file_path"] = ply_file_path
    write_text(path, json.dumps(out, indent=2))


def read_transforms(path: str | Path) -> Reconstruction:
    """Cameras and poses of a nerfstudio / instant-ngp / NeRF-synthetic ``transforms.json``.

    Image names are the file names of ``file_path``; one camera per distinct intrinsics.
    """
    path = Path(path)
    try:
        return _parse_transforms(json.loads(path.read_text()), path)
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError, IndexError) as exc:
        raise WildsplatError(f"{path}: not a readable transforms.json ({type(exc).__name__}: {exc})") from None


def _parse_transforms(meta: dict[str, Any], path: Path) -> Reconstruction:
    frames = meta["frames"]
    rec = Reconstruction()
    cam_ids: dict[tuple[Any, ...], int] = {}
    for iid, frame in enumerate(frames, start=1):
        file_path = str(frame["file_path"])
        intr = _frame_intrinsics(meta, frame, path.parent / file_path)
        key = tuple(intr.items())
        if key not in cam_ids:
            cid = cam_ids[key] = len(cam_ids) + 1
            has_dist = any(intr[k] != 0 for k in ("k1", "k2", "p1", "p2"))
            model = "OPENCV" if has_dist else "PINHOLE"
            params = [intr["fl_x"], intr["fl_y"], intr["cx"], intr["cy"]]
            if has_dist:
                params += [intr["k1"], intr["k2"], intr["p1"], intr["p2"]]
            rec.cameras[cid] = Camera(cid, model, intr["w"], intr["h"], np.array(params))
        w2c = opengl_c2w_to_opencv_w2c(np.array(frame["transform_matrix"], dtype=np.float64))
        name = Path(file_path).name
        if not Path(name).suffix and (path.parent / (file_path + ".png")).exists():
            name += ".png"  # NeRF-synthetic frames omit the extension
        rec.images[iid] = Image.from_Rt(iid, name, cam_ids[key], w2c[:3, :3], w2c[:3, 3])
    return rec


def _frame_intrinsics(meta: dict[str, Any], frame: dict[str, Any], image_path: Path) -> dict[str, Any]:
    def get(key: str, default: Any = None) -> Any:
        return frame.get(key, meta.get(key, default))

    w, h = get("w"), get("h")
    if w is None or h is None:
        from PIL import Image as PILImage

        candidates = [image_path, image_path.with_suffix(".png")]
        found = next((p for p in candidates if p.exists()), None)
        if found is None:
            raise WildsplatError(f"transforms.json gives no image size and {image_path} is missing")
        with PILImage.open(found) as img:
            w, h = img.size
    fl_x, fl_y = get("fl_x"), get("fl_y")
    if fl_x is None:
        angle = get("camera_angle_x")
        if angle is None:
            raise WildsplatError("transforms.json gives neither fl_x nor camera_angle_x")
        fl_x = 0.5 * w / np.tan(0.5 * float(angle))
    if fl_y is None:
        angle_y = get("camera_angle_y")
        fl_y = 0.5 * h / np.tan(0.5 * float(angle_y)) if angle_y is not None else fl_x
    return {
        "w": int(w),
        "h": int(h),
        "fl_x": float(fl_x),
        "fl_y": float(fl_y),
        "cx": float(get("cx", w / 2)),
        "cy": float(get("cy", h / 2)),
        "k1": float(get("k1", 0.0)),
        "k2": float(get("k2", 0.0)),
        "p1": float(get("p1", 0.0)),
        "p2": float(get("p2", 0.0)),
    }
