"""Input: an image folder or a video, turned into working-resolution images and focal priors.

Images are read with EXIF orientation applied, resized so the long side is ``max_size``
(Lanczos, never enlarged), and written to ``OUT/input/`` with ``ingest.json`` that maps every
working image back to its source file and original resolution. Video frames are sampled at
``fps`` per second, keeping the sharpest frame (variance of the Laplacian) of each window and
dropping windows whose best frame is still blurry.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from PIL import ExifTags, ImageOps, UnidentifiedImageError
from PIL import Image as PILImage
from tqdm import tqdm

from wildsplat.errors import WildsplatError
from wildsplat.io.atomic import atomic_dir

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")


@dataclass(frozen=True)
class IngestConfig:
    max_size: int = 512
    """Long side of the working images in pixels; 0 keeps the original size."""
    fps: float = 2.0
    """Video frames kept per second; faster sampling gives near-identical frames."""
    blur_ratio: float = 0.35
    """A video window is dropped when its sharpest frame scores below this fraction of the
    median sharpness of all windows."""
    max_frames: int = 300
    """Upper bound on frames taken from one video."""


@dataclass
class IngestedImage:
    name: str
    source: str
    original_size: tuple[int, int]
    size: tuple[int, int]
    scale: tuple[float, float]
    """Working pixels per original pixel, along x and y (pixel-corner origin)."""
    focal_prior: float | None
    """Focal length in working pixels from EXIF, or None when EXIF has none."""
    focal_source: str
    sharpness: float | None = None


@dataclass
class IngestResult:
    images: list[IngestedImage]
    skipped: list[str] = field(default_factory=list)
    duplicates: list[tuple[str, str]] = field(default_factory=list)
    """``(dropped, kept)`` pairs of byte-identical files."""
    source: str = ""

    def to_json(self) -> dict[str, object]:
        return {
            "source": self.source,
            "images": [asdict(i) for i in self.images],
            "skipped": self.skipped,
            "duplicates": self.duplicates,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> IngestResult:
        tuples = ("original_size", "size", "scale")
        imgs = []
        for d in data["images"]:
            fields: dict[str, Any] = {k: tuple(v) if k in tuples else v for k, v in d.items()}
            imgs.append(IngestedImage(**fields))
        duplicates = [(str(a), str(b)) for a, b in data["duplicates"]]
        return cls(imgs, list(data["skipped"]), duplicates, str(data["source"]))

    def focal_prior(self) -> float | None:
        """Median EXIF focal over images, when every image has one."""
        priors = [i.focal_prior for i in self.images]
        if not priors or any(p is None for p in priors):
            return None
        return float(np.median([p for p in priors if p is not None]))


def default_focal(width: int, height: int) -> float:
    """The focal guess for unknown intrinsics, as COLMAP makes it."""
    return 1.2 * max(width, height)


def exif_focal_px(img: PILImage.Image) -> float | None:
    """Focal length in pixels from the 35 mm equivalent focal length in EXIF.

    The 35 mm equivalent is defined on the diagonal of the 36 x 24 mm frame, so
    ``f_px = f35 / 43.27 * diagonal_px``; the diagonal does not change with EXIF orientation.
    """
    width, height = img.size
    exif = img.getexif()
    sub = exif.get_ifd(ExifTags.IFD.Exif)
    f35 = sub.get(ExifTags.Base.FocalLengthIn35mmFilm)
    if not f35:
        return None
    diag_px = float(np.hypot(width, height))
    return float(f35) / float(np.hypot(36.0, 24.0)) * diag_px


def sharpness(gray: NDArray[np.uint8]) -> float:
    """Variance of the Laplacian: higher is sharper."""
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def _resize(img: PILImage.Image, max_size: int) -> PILImage.Image:
    w, h = img.size
    if max_size <= 0 or max(w, h) <= max_size:
        return img
    s = max_size / max(w, h)
    return img.resize((max(1, round(w * s)), max(1, round(h * s))), PILImage.Resampling.LANCZOS)


def _working_image(
    img: PILImage.Image, f_exif: float | None, source: str, name: str, cfg: IngestConfig, out: Path
) -> IngestedImage:
    ow, oh = img.size
    small = _resize(img.convert("RGB"), cfg.max_size)
    w, h = small.size
    sx, sy = w / ow, h / oh
    small.save(out / name, quality=95) if name.lower().endswith((".jpg", ".jpeg")) else small.save(out / name)
    return IngestedImage(
        name=name,
        source=source,
        original_size=(ow, oh),
        size=(w, h),
        scale=(sx, sy),
        focal_prior=None if f_exif is None else f_exif * sx,
        focal_source="exif" if f_exif is not None else "none",
    )


def ingest_folder(folder: Path, out: Path, cfg: IngestConfig, progress: bool = True) -> IngestResult:
    if not folder.is_dir():
        raise WildsplatError(f"input folder {folder} does not exist")
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    if not files:
        raise WildsplatError(f"input folder {folder} is empty")
    result = IngestResult([], source=str(folder.resolve()))
    seen: dict[str, str] = {}
    for p in tqdm(files, desc="read images", disable=not progress):
        digest = hashlib.sha1(p.read_bytes()).hexdigest()
        try:
            with PILImage.open(p) as raw:
                raw.load()
                if digest in seen:
                    result.duplicates.append((p.name, seen[digest]))
                    continue
                seen[digest] = p.name
                name = p.name if p.suffix.lower() in (".jpg", ".jpeg", ".png") else p.stem + ".png"
                img = ImageOps.exif_transpose(raw)
                result.images.append(_working_image(img, exif_focal_px(raw), str(p.resolve()), name, cfg, out))
        except (UnidentifiedImageError, OSError, SyntaxError):
            result.skipped.append(f"{p.name} (not a readable image)")
    return result


def ingest_video(path: Path, out: Path, cfg: IngestConfig, progress: bool = True) -> IngestResult:
    import av

    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError) as exc:  # type: ignore[attr-defined]
        raise WildsplatError(f"cannot open video {path}: {exc}") from None
    # Per window of 1/fps seconds keep the sharpest frame.
    best: dict[int, tuple[float, NDArray[np.uint8], float]] = {}
    try:
        with container:
            stream = container.streams.video[0]
            for frame in tqdm(container.decode(stream), desc="decode video", disable=not progress, unit="frame"):
                if frame.time is None:
                    continue
                window = int(frame.time * cfg.fps)
                if window >= cfg.max_frames:
                    break
                rgb = frame.to_ndarray(format="rgb24")
                gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
                score = sharpness(cv2.resize(gray, (0, 0), fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA))
                if window not in best or score > best[window][0]:
                    best[window] = (score, rgb, float(frame.time))
    except (av.error.FFmpegError, IndexError) as exc:  # type: ignore[attr-defined]
        raise WildsplatError(f"cannot decode video {path}: {exc}") from None
    if not best:
        raise WildsplatError(f"video {path} has no decodable frames")
    median = float(np.median([b[0] for b in best.values()]))
    result = IngestResult([], source=str(path.resolve()))
    for window in sorted(best):
        score, rgb, time = best[window]
        name = f"frame_{window:05d}.png"
        if score < cfg.blur_ratio * median:
            result.skipped.append(f"{name} (blurry, t={time:.2f}s)")
            continue
        item = _working_image(PILImage.fromarray(rgb), None, f"{path.resolve()}@{time:.3f}s", name, cfg, out)
        item.sharpness = score
        result.images.append(item)
    return result


def ingest(
    input_path: str | Path, out_dir: str | Path, cfg: IngestConfig = IngestConfig(), progress: bool = True
) -> IngestResult:
    """Write working images to ``out_dir`` (atomically, as a whole) and return what was used."""
    input_path, out_dir = Path(input_path), Path(out_dir)
    if not input_path.exists():
        raise WildsplatError(f"input {input_path} does not exist")
    with atomic_dir(out_dir) as tmp:
        if input_path.is_dir():
            result = ingest_folder(input_path, tmp, cfg, progress)
        elif input_path.suffix.lower() in VIDEO_SUFFIXES:
            result = ingest_video(input_path, tmp, cfg, progress)
        else:
            raise WildsplatError(f"input {input_path} is neither a folder of images nor a video ({', '.join(VIDEO_SUFFIXES)})")
        for name in result.skipped:
            log.warning("skipped %s", name)
        for dropped, kept in result.duplicates:
            log.warning("%s is an exact duplicate of %s: used once", dropped, kept)
        if len(result.images) < 2:
            raise WildsplatError(f"{input_path} gives {len(result.images)} usable image(s); at least 2 are needed")
        (tmp / "ingest.json").write_text(json.dumps(result.to_json(), indent=2))
    return result


def load_ingest(folder: str | Path) -> IngestResult:
    return IngestResult.from_json(json.loads((Path(folder) / "ingest.json").read_text()))
