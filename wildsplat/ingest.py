"""Input: an image folder or a video, turned into working-resolution images and focal priors.

Images are read with EXIF orientation applied, converted to 8-bit RGB from any mode Pillow
reads (16-bit and float greyscale scaled to their range, alpha composited over black, palette
and CMYK through Pillow), resized so the long side is ``max_size`` (Lanczos, never enlarged), and
written to ``OUT/input/`` with ``ingest.json`` that maps every working image back to its source
file and original resolution. With a ``feature_size`` above ``max_size``, a second copy at that
long side goes to ``OUT/input/features/`` for our SfM to detect features in. A JPEG or PNG keeps
its name; other formats become ``<stem>.png`` (``<name>.png`` when that is taken). Video frames
are sampled at ``fps`` per second, turned upright by the stream's display matrix, keeping the
sharpest frame (variance of the Laplacian) of each window and dropping windows whose best frame
is still blurry.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from PIL import ExifTags, ImageOps, UnidentifiedImageError
from PIL import Image as PILImage
from tqdm import tqdm

from wildsplat.errors import WildsplatError, check_range
from wildsplat.io.atomic import atomic_dir

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")
FEATURE_DIR = "features"
"""The folder, inside the working images', of their copies at ``IngestConfig.feature_size``."""


@dataclass(frozen=True)
class IngestConfig:
    max_size: int = 512
    """Long side of the working images in pixels; 0 keeps the original size."""
    feature_size: int | None = None
    """Long side of the copies our SfM detects features in (``FEATURE_DIR``; keypoints are scaled
    to the working images), since photos taken apart often match only at a higher resolution. A
    copy is written only where it is larger than the working image (never enlarged); 0: none;
    None: twice ``max_size`` where object masks are given (``with_masks``), as the masks leave few
    features at the working size (ethiopian_head: 570 a photo at 512 px), else none."""
    fps: float = 2.0
    """Video frames kept per second; faster sampling gives near-identical frames."""
    blur_ratio: float = 0.35
    """A video window is dropped when its sharpest frame scores below this fraction of the
    median sharpness of all windows."""
    max_frames: int = 300
    """Upper bound on frames taken from one video."""
    max_pixels: int = 150_000_000
    """Images with more pixels are skipped, with the reason (decoding one takes 3 bytes a pixel).
    A JPEG counts at the reduced scale its decoder can read it at for ``max_size``."""

    def __post_init__(self) -> None:
        check_range("max_size", self.max_size, 0)
        if self.feature_size is not None:
            check_range("feature_size", self.feature_size, 0)
        check_range("fps", self.fps, 0, low_open=True)
        check_range("blur_ratio", self.blur_ratio, 0, 1)
        check_range("max_frames", self.max_frames, 1)
        check_range("max_pixels", self.max_pixels, 1)

    def with_masks(self, masked: bool) -> IngestConfig:
        """The config with its ``feature_size`` decided, for a capture with object masks or without."""
        if self.feature_size is not None:
            return self
        return replace(self, feature_size=2 * self.max_size if masked and self.max_size > 0 else 0)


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
    feature_size: tuple[int, int] | None = None
    """Size of the copy in ``FEATURE_DIR`` that features are detected in, or None: the working image."""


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
        tuples = ("original_size", "size", "scale", "feature_size")
        imgs = []
        for d in data["images"]:
            fields: dict[str, Any] = {k: tuple(v) if k in tuples and v is not None else v for k, v in d.items()}
            imgs.append(IngestedImage(**fields))
        duplicates = [(str(a), str(b)) for a, b in data["duplicates"]]
        return cls(imgs, list(data["skipped"]), duplicates, str(data["source"]))

    def focal_priors(self) -> dict[str, float]:
        """EXIF focal per working image name, of the images that have one."""
        return {i.name: i.focal_prior for i in self.images if i.focal_prior is not None}

    def focal_prior(self) -> float | None:
        """Median EXIF focal over the images that have one (None when none has)."""
        return median_focal(self.focal_priors())


def median_focal(focals: dict[str, float]) -> float | None:
    """The median of per-image focals, for the solvers that take one for every image; None when empty."""
    return float(np.median(list(focals.values()))) if focals else None


def default_focal(width: int, height: int) -> float:
    """The focal guess for unknown intrinsics, as COLMAP makes it."""
    return 1.2 * max(width, height)


def exif_focal_px(img: PILImage.Image, size: tuple[int, int] | None = None) -> float | None:
    """Focal length in pixels of ``size`` (default: the image's) from the 35 mm equivalent focal
    length in EXIF.

    The 35 mm equivalent is defined on the diagonal of the 36 x 24 mm frame, so
    ``f_px = f35 / 43.27 * diagonal_px``; the diagonal does not change with EXIF orientation.
    """
    width, height = size or img.size
    exif = img.getexif()
    sub = exif.get_ifd(ExifTags.IFD.Exif)
    f35 = sub.get(ExifTags.Base.FocalLengthIn35mmFilm)
    if not f35:
        return None
    diag_px = float(np.hypot(width, height))
    return float(f35) / float(np.hypot(36.0, 24.0)) * diag_px


def sharpness(gray: NDArray[Any]) -> float:
    """Variance of the Laplacian: higher is sharper."""
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def _resize(img: PILImage.Image, max_size: int) -> PILImage.Image:
    w, h = img.size
    if max_size <= 0 or max(w, h) <= max_size:
        return img
    s = max_size / max(w, h)
    return img.resize((max(1, round(w * s)), max(1, round(h * s))), PILImage.Resampling.LANCZOS)


def to_rgb(img: PILImage.Image) -> PILImage.Image:
    """8-bit RGB from any mode Pillow reads. ``convert("RGB")`` clips 16-bit and float greyscale
    (a 16-bit photo turns white), so those are scaled from their range first: 16-bit by 1/257,
    32-bit integers by their bit depth's range, floats from [0, 1] when they lie there. Alpha is
    composited over black, the background the splat trainers render on."""
    if img.mode in ("I", "I;16", "I;16B", "I;16L", "I;16N", "F"):
        a = np.asarray(img, dtype=np.float64)
        if img.mode == "F":
            top = 1.0 if np.nanmax(a, initial=0.0) <= 1.0 else 255.0
        else:
            top = 65535.0 if img.mode.startswith("I;16") or np.max(a, initial=0) > 255 else 255.0
        grey = np.clip(np.nan_to_num(a) / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return PILImage.fromarray(grey, "L").convert("RGB")
    if img.mode in ("RGBA", "LA", "PA", "RGBa", "La") or (img.mode == "P" and "transparency" in img.info):
        rgba = img.convert("RGBA")
        black = PILImage.new("RGBA", rgba.size, (0, 0, 0, 255))
        return PILImage.alpha_composite(black, rgba).convert("RGB")
    return img.convert("RGB")


def _working_image(
    img: PILImage.Image,
    f_exif: float | None,
    source: str,
    name: str,
    cfg: IngestConfig,
    out: Path,
    original_size: tuple[int, int] | None = None,
) -> IngestedImage:
    """``original_size``: the size before a reduced decode (JPEG draft), when there was one."""
    ow, oh = original_size or img.size
    rgb = to_rgb(img)
    small = _resize(rgb, cfg.max_size)
    w, h = small.size
    sx, sy = w / ow, h / oh
    _save(small, out / name)
    size = cfg.feature_size or 0
    large = _resize(rgb, size) if size > max(w, h) and max(rgb.size) > max(w, h) else None
    if large is not None:
        (out / FEATURE_DIR).mkdir(exist_ok=True)
        _save(large, out / FEATURE_DIR / name)
    return IngestedImage(
        name=name,
        source=source,
        original_size=(ow, oh),
        size=(w, h),
        scale=(sx, sy),
        focal_prior=None if f_exif is None else f_exif * sx,
        focal_source="exif" if f_exif is not None else "none",
        feature_size=None if large is None else large.size,
    )


def _save(img: PILImage.Image, path: Path) -> None:
    img.save(path, quality=95) if path.suffix.lower() in (".jpg", ".jpeg") else img.save(path)


def working_names(files: list[Path]) -> dict[Path, str]:
    """A unique working name per file: JPEG and PNG files keep theirs; others become
    ``<stem>.png``, or ``<name>.png`` when that is taken (``view.png``, ``view.tif``,
    ``view.webp`` -> ``view.png``, ``view.tif.png``, ``view.webp.png``). Names are compared
    without case, so the folder also works on case-insensitive file systems."""
    kept = {p: p.name for p in files if p.suffix.lower() in (".jpg", ".jpeg", ".png")}
    taken = {n.lower() for n in kept.values()}
    names = dict(kept)
    for p in files:
        if p in names:
            continue
        for candidate in (f"{p.stem}.png", f"{p.name}.png", *(f"{p.name}.{k}.png" for k in range(2, 10_000))):
            if candidate.lower() not in taken:
                break
        taken.add(candidate.lower())
        names[p] = candidate
    return names


def _open_reduced(raw: PILImage.Image, cfg: IngestConfig) -> tuple[int, int]:
    """Returns the full size. A JPEG over ``max_pixels`` is decoded at the smallest scale its
    decoder offers that still gives ``max_size`` and ``feature_size`` (Pillow's draft mode); any
    other image over ``max_pixels`` raises ``WildsplatError``, before anything is decoded."""
    full = raw.size
    if full[0] * full[1] > cfg.max_pixels and raw.format == "JPEG" and cfg.max_size > 0:
        scale = max(cfg.max_size, cfg.feature_size or 0) / max(full)
        raw.draft("RGB", (max(1, math.ceil(full[0] * scale)), max(1, math.ceil(full[1] * scale))))
    w, h = raw.size
    if w * h > cfg.max_pixels:
        raise WildsplatError(f"{w}x{h} = {w * h / 1e6:.0f} MP, over the limit of {cfg.max_pixels / 1e6:.0f} MP")
    return full


def ingest_folder(folder: Path, out: Path, cfg: IngestConfig, progress: bool = True) -> IngestResult:
    if not folder.is_dir():
        raise WildsplatError(f"input folder {folder} does not exist")
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    if not files:
        raise WildsplatError(f"input folder {folder} is empty")
    result = IngestResult([], source=str(folder.resolve()))
    names = working_names(files)
    seen: dict[str, str] = {}
    # Our own limit (max_pixels, checked before decoding) replaces Pillow's, which refuses a
    # 200 MP JPEG before draft mode could read it at a small scale.
    bomb_limit, PILImage.MAX_IMAGE_PIXELS = PILImage.MAX_IMAGE_PIXELS, None
    try:
        for p in tqdm(files, desc="read images", disable=not progress):
            _read_one(p, names[p], seen, result, cfg, out)
    finally:
        PILImage.MAX_IMAGE_PIXELS = bomb_limit
    return result


def _read_one(p: Path, name: str, seen: dict[str, str], result: IngestResult, cfg: IngestConfig, out: Path) -> None:
    """Read one image file into ``result``: used, a duplicate, or skipped with the reason."""
    digest = hashlib.sha1(p.read_bytes()).hexdigest()
    if digest in seen:
        result.duplicates.append((p.name, seen[digest]))
        return
    try:
        with PILImage.open(p) as raw:
            full = _open_reduced(raw, cfg)
            raw.load()
            seen[digest] = p.name
            img = ImageOps.exif_transpose(raw)
            size = full if img.size == raw.size else (full[1], full[0])  # EXIF orientation may swap the sides
            focal = exif_focal_px(raw, full)
            result.images.append(_working_image(img, focal, str(p.resolve()), name, cfg, out, size))
    except WildsplatError as exc:
        result.skipped.append(f"{p.name} ({exc})")
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError):
        result.skipped.append(f"{p.name} (not a readable image)")


def ingest_video(path: Path, out: Path, cfg: IngestConfig, progress: bool = True) -> IngestResult:
    import av

    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError) as exc:  # type: ignore[attr-defined]
        raise WildsplatError(f"cannot open video {path}: {exc}") from None
    # Per window of 1/fps seconds keep the sharpest frame.
    best: dict[int, tuple[float, NDArray[np.uint8], float]] = {}
    decoded = 0
    try:
        with container:
            stream = container.streams.video[0]
            for frame in tqdm(container.decode(stream), desc="decode video", disable=not progress, unit="frame"):
                if frame.time is None:
                    continue
                window = int(frame.time * cfg.fps)
                if window >= cfg.max_frames:
                    break
                # The display matrix turns the stored frame counterclockwise (a portrait phone video
                # stores landscape pixels with -90 or 90 degrees).
                stored: NDArray[np.uint8] = frame.to_ndarray(format="rgb24")
                rgb: NDArray[np.uint8] = np.ascontiguousarray(np.rot90(stored, k=round(frame.rotation / 90) % 4))
                decoded += 1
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
    log.info(
        "video: %d frames decoded, %d windows of 1/%g s, kept %d sharp frames (%d blurry dropped)",
        decoded,
        len(best),
        cfg.fps,
        len(result.images),
        len(result.skipped),
    )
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
