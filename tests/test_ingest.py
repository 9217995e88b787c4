import logging

import av
import cv2
import numpy as np
import pytest
from PIL import ExifTags
from PIL import Image as PILImage

from wildsplat.errors import WildsplatError
from wildsplat.ingest import IngestConfig, ingest, load_ingest, sharpness


def _photo(seed: int, size=(800, 600)) -> PILImage.Image:
    from skimage import data

    img = data.astronaut()
    rng = np.random.default_rng(seed)
    y, x = rng.integers(0, 512 - 200, 2)
    return PILImage.fromarray(img[y : y + 200, x : x + 200]).resize(size, PILImage.Resampling.BICUBIC)


def test_folder_exif_orientation_focal_resize_and_junk(tmp_path, caplog):
    src = tmp_path / "src"
    src.mkdir()
    exif = PILImage.Exif()
    exif[ExifTags.Base.Orientation] = 6  # rotate 90 degrees clockwise to display
    exif.get_ifd(ExifTags.IFD.Exif)[ExifTags.Base.FocalLengthIn35mmFilm] = 28
    _photo(0).save(src / "a.jpg", exif=exif.tobytes(), quality=95)
    _photo(1).save(src / "b.png")
    (src / "b_copy.png").write_bytes((src / "b.png").read_bytes())
    (src / "notes.txt").write_text("not an image")
    with caplog.at_level(logging.WARNING):
        res = ingest(src, tmp_path / "out", IngestConfig(max_size=400), progress=False)
    by_name = {i.name: i for i in res.images}
    assert sorted(by_name) == ["a.jpg", "b.png"]
    assert res.skipped == ["notes.txt (not a readable image)"]
    assert res.duplicates == [("b_copy.png", "b.png")]
    assert "duplicate" in caplog.text and "notes.txt" in caplog.text
    a = by_name["a.jpg"]
    assert a.original_size == (600, 800) and a.size == (300, 400)  # EXIF rotation applied
    assert a.scale == (0.5, 0.5)
    # 28 mm equivalent on a 3:4 frame: f = 28 / 43.27 * diagonal.
    assert a.focal_prior == pytest.approx(28 / np.hypot(36, 24) * np.hypot(300, 400))
    assert by_name["b.png"].focal_prior is None and by_name["b.png"].size == (400, 300)
    with PILImage.open(tmp_path / "out" / "a.jpg") as im:
        assert im.size == (300, 400)
    assert load_ingest(tmp_path / "out").images == res.images


def test_fewer_than_two_images_is_an_error_and_leaves_nothing(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    with pytest.raises(WildsplatError, match="empty"):
        ingest(src, tmp_path / "out", progress=False)
    _photo(0).save(src / "a.png")
    (src / "junk.jpg").write_bytes(b"\xff\xd8 not really")
    with pytest.raises(WildsplatError, match="1 usable image"):
        ingest(src, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
    with pytest.raises(WildsplatError, match="does not exist"):
        ingest(tmp_path / "nope", tmp_path / "out", progress=False)


def _write_video(path, frames, fps=10, rotation=0):
    with av.open(str(path), "w") as out:
        stream = out.add_stream("mpeg4", rate=fps)
        stream.width, stream.height = frames[0].shape[1], frames[0].shape[0]
        stream.pix_fmt = "yuv420p"
        stream.bit_rate = 8_000_000
        if rotation:
            stream.set_display_rotation(rotation)
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def test_video_sampling_keeps_sharpest_frame_and_drops_blurry_windows(tmp_path):
    from skimage import data

    base = cv2.resize(data.astronaut(), (640, 480))
    frames = []
    for i in range(40):  # 4 s at 10 fps: windows of 5 frames at 2 fps
        f = np.roll(base, 4 * i, axis=1)
        window = i // 5
        if window == 3 or (i % 5) != 2:
            f = cv2.GaussianBlur(f, (0, 0), 6)  # window 3 is blurry throughout
        frames.append(np.ascontiguousarray(f))
    _write_video(tmp_path / "clip.mp4", frames)
    res = ingest(tmp_path / "clip.mp4", tmp_path / "out", IngestConfig(fps=2.0, max_size=320), progress=False)
    names = [i.name for i in res.images]
    assert names == [f"frame_{w:05d}.png" for w in (0, 1, 2, 4, 5, 6, 7)]
    assert any("frame_00003.png (blurry" in s for s in res.skipped)
    # The kept frame of each window is its sharp one (the third), not a blurred neighbour.
    for item in res.images:
        assert item.source.endswith(f"@{(int(item.name[6:11]) * 5 + 2) / 10:.3f}s")
        assert item.size == (320, 240)
    img = cv2.imread(str(tmp_path / "out" / names[0]), cv2.IMREAD_GRAYSCALE)
    assert sharpness(img) > 50


def test_undecodable_video_is_a_clear_error(tmp_path):
    (tmp_path / "bad.mp4").write_bytes(b"\x00" * 1000)
    with pytest.raises(WildsplatError, match="video"):
        ingest(tmp_path / "bad.mp4", tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("rotation", [90, -90])
def test_portrait_phone_video_is_turned_upright(tmp_path, caplog, rotation):
    """A portrait phone video stores landscape pixels and a display matrix; its frames were
    ingested sideways."""
    from skimage import data

    base = cv2.resize(data.astronaut(), (320, 240))
    base[:60, :80] = (255, 0, 0)  # a red corner at the stored top left
    frames = [np.ascontiguousarray(np.roll(base, 2 * i, axis=0)) for i in range(10)]
    _write_video(tmp_path / "portrait.mp4", frames, rotation=rotation)
    with caplog.at_level(logging.INFO):
        res = ingest(tmp_path / "portrait.mp4", tmp_path / "out", IngestConfig(fps=2.0, max_size=0), progress=False)
    assert "kept 2 sharp frames" in caplog.text and "10 frames decoded" in caplog.text
    assert res.images[0].size == (240, 320)  # portrait
    img = cv2.cvtColor(cv2.imread(str(tmp_path / "out" / res.images[0].name)), cv2.COLOR_BGR2RGB).astype(float)
    # Counterclockwise by 90 puts the stored top left at the bottom left; by -90 at the top right.
    corner = img[-50:, :50] if rotation == 90 else img[:50, -50:]
    assert corner[..., 0].mean() > 200 and corner[..., 1].mean() < 60


def _gradient(h=60, w=80):
    return np.tile(np.linspace(0, 1, w), (h, 1))


@pytest.mark.parametrize(
    ("mode", "suffix"),
    [
        ("L", "png"),
        ("I;16", "png"),
        ("I", "tif"),
        ("F", "tif"),
        ("1", "png"),
        ("P", "png"),
        ("P-transparent", "png"),
        ("RGBA", "png"),
        ("LA", "png"),
        ("CMYK", "jpg"),
        ("RGB16", "png"),
    ],
)
def test_every_image_mode_becomes_the_right_rgb(tmp_path, mode, suffix):
    """A 16-bit greyscale PNG became pure white; alpha, palette and CMYK must come out as they look."""
    src = tmp_path / "src"
    src.mkdir()
    g = _gradient()
    rgb = np.stack([g, g[::-1, ::-1], np.full_like(g, 0.5)], 2)
    left = np.zeros(g.shape, bool)
    left[:, :40] = True
    if mode == "L":
        img, expect = PILImage.fromarray((g * 255).round().astype(np.uint8)), np.repeat(g[..., None] * 255, 3, 2)
    elif mode == "I;16":
        img, expect = PILImage.fromarray((g * 65535).round().astype(np.uint16)), np.repeat(g[..., None] * 255, 3, 2)
    elif mode == "I":
        img, expect = PILImage.fromarray((g * 65535).round().astype(np.int32)), np.repeat(g[..., None] * 255, 3, 2)
    elif mode == "F":
        img, expect = PILImage.fromarray(g.astype(np.float32)), np.repeat(g[..., None] * 255, 3, 2)
    elif mode == "1":
        img, expect = PILImage.fromarray(g > 0.5), np.repeat((g > 0.5)[..., None] * 255.0, 3, 2)
    elif mode in ("P", "P-transparent"):
        colours = (rgb * 255).round().astype(np.uint8)
        img = PILImage.fromarray(colours).quantize(64)
        expect = np.asarray(img.convert("RGB"), float)
        if mode == "P-transparent":
            img.info["transparency"] = int(np.asarray(img)[0, 0])
            expect[np.asarray(img) == np.asarray(img)[0, 0]] = 0
    elif mode == "RGBA":
        alpha = np.where(left, 0, 255).astype(np.uint8)
        img = PILImage.fromarray(np.dstack([(rgb * 255).round().astype(np.uint8), alpha]), "RGBA")
        expect = np.where(left[..., None], 0, rgb * 255)
    elif mode == "LA":
        grey = (g * 255).round().astype(np.uint8)
        img = PILImage.fromarray(np.dstack([grey, np.where(left, 0, 255).astype(np.uint8)]), "LA")
        expect = np.where(left[..., None], 0, np.repeat(g[..., None] * 255, 3, 2))
    elif mode == "CMYK":
        img = PILImage.fromarray((rgb * 255).round().astype(np.uint8)).convert("CMYK")
        expect = rgb * 255
    else:  # 16 bits per channel, written by OpenCV
        cv2.imwrite(str(src / "a.png"), (rgb[..., ::-1] * 65535).round().astype(np.uint16))
        img, expect = None, rgb * 255
    if img is not None:
        img.save(src / f"a.{suffix}", **({"quality": 100} if suffix == "jpg" else {}))
    _photo(0, (80, 60)).save(src / "b.png")
    res = ingest(src, tmp_path / "out", IngestConfig(max_size=0), progress=False)
    name = next(i.name for i in res.images if i.name.startswith("a"))
    got = np.asarray(PILImage.open(tmp_path / "out" / name).convert("RGB"), float)
    tolerance = 12 if mode == "CMYK" else 1.01
    assert np.abs(got - expect).max() <= tolerance, (mode, np.abs(got - expect).max())


def test_working_names_stay_unique(tmp_path):
    """view.png, view.tif and view.webp (three photos) were all written to input/view.png."""
    src = tmp_path / "src"
    src.mkdir()
    for k, suffix in enumerate(("png", "tif", "webp")):
        _photo(k, (80, 60)).save(src / f"view.{suffix}", **({"lossless": True} if suffix == "webp" else {}))
    _photo(3, (80, 60)).save(src / "other.bmp")
    res = ingest(src, tmp_path / "out", IngestConfig(max_size=0), progress=False)
    by_source = {i.source.rsplit("/", 1)[1]: i.name for i in res.images}
    assert by_source == {
        "view.png": "view.png",
        "view.tif": "view.tif.png",
        "view.webp": "view.webp.png",
        "other.bmp": "other.png",
    }
    for source, name in by_source.items():
        original = np.asarray(PILImage.open(src / source).convert("RGB"))
        assert np.array_equal(np.asarray(PILImage.open(tmp_path / "out" / name).convert("RGB")), original), source


def _png_header_only(path, width, height):
    """A PNG that claims ``width`` x ``height`` greyscale pixels: enough for anything that checks
    the size before decoding (what Pillow's decompression-bomb check and ours do)."""
    import struct
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\x00" * 100)) + chunk(b"IEND", b"")
    )


def test_huge_images_are_skipped_by_name_or_read_reduced(tmp_path):
    """A 20000x10000 PNG ended the run with 'internal error: DecompressionBombError'."""
    src = tmp_path / "src"
    src.mkdir()
    _png_header_only(src / "panorama.png", 20000, 10000)
    _photo(0, (2000, 1500)).save(src / "big.jpg", quality=90)
    _photo(1).save(src / "b.png")
    _photo(2).save(src / "c.png")
    res = ingest(src, tmp_path / "out", IngestConfig(max_size=400, max_pixels=2_000_000), progress=False)
    assert res.skipped == ["panorama.png (20000x10000 = 200 MP, over the limit of 2 MP)"]
    big = next(i for i in res.images if i.name == "big.jpg")  # 3 MP, decoded at half scale (0.75 MP) by draft mode
    assert big.original_size == (2000, 1500) and big.size == (400, 300) and big.scale == (0.2, 0.2)


def test_the_focal_prior_survives_an_image_without_exif(tmp_path):
    """One image without EXIF switched the prior off for all of them."""
    src = tmp_path / "src"
    src.mkdir()
    exif = PILImage.Exif()
    exif.get_ifd(ExifTags.IFD.Exif)[ExifTags.Base.FocalLengthIn35mmFilm] = 28
    for k in range(3):
        _photo(k).save(src / f"{k}.jpg", exif=exif.tobytes(), quality=95)
    _photo(3).save(src / "3.jpg", quality=95)
    res = ingest(src, tmp_path / "out", IngestConfig(max_size=400), progress=False)
    assert res.focal_prior() == pytest.approx(28 / np.hypot(36, 24) * np.hypot(400, 300))
