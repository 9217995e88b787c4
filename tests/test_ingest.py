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


def _write_video(path, frames, fps=10):
    with av.open(str(path), "w") as out:
        stream = out.add_stream("mpeg4", rate=fps)
        stream.width, stream.height = frames[0].shape[1], frames[0].shape[0]
        stream.pix_fmt = "yuv420p"
        stream.bit_rate = 8_000_000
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
