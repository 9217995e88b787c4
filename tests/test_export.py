import cv2
import numpy as np
import pycolmap
import pytest

from wildsplat.errors import WildsplatError
from wildsplat.export import export
from wildsplat.metrics import psnr
from wildsplat.reconstruction import Camera, Image, Point3D, Reconstruction
from wildsplat.synthetic import SceneConfig, SyntheticScene


def test_undistortion_matches_an_ideal_camera_render(tmp_path):
    """Render the scene through a distorted, off-centre lens, export, and compare with a render
    through the ideal PINHOLE camera that the export claims the images now have."""
    scene = SyntheticScene(SceneConfig(num_views=4))
    truth = scene.reconstruction
    distorted = Camera(1, "OPENCV", 512, 384, np.array([420.0, 420.0, 262.0, 185.0, -0.12, 0.02, 0.001, -0.001]))
    rec = Reconstruction(cameras={1: distorted}, images=dict(truth.images))
    src = tmp_path / "src"
    src.mkdir()
    (tmp_path / "masks").mkdir()
    pts = scene.sample_surface(50, seed=1)
    for iid, im in truth.images.items():
        scene.reconstruction.cameras[1] = distorted
        rgb, _, mask = scene.render(iid)
        cv2.imwrite(str(src / im.name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(tmp_path / "masks" / f"{im.name}.png"), mask.astype(np.uint8) * 255)
        xy, _ = im.project(distorted, pts)
        rec.images[iid] = Image(im.id, im.name, 1, im.qvec, im.tvec, xy, np.arange(50) + iid * 100)
        for k in range(50):
            rec.points3D[int(iid * 100 + k)] = Point3D(pts[k], [0, 0, 0], 0.0, [[iid, k]])
    ideal = export(rec, src, tmp_path / "out", masks_dir=tmp_path / "masks", progress=False)
    cam = ideal.cameras[1]
    assert cam.model == "PINHOLE" and cam.principal_point == (256.0, 192.0)
    scene.reconstruction.cameras[1] = cam
    for iid, im in ideal.images.items():
        expected, _, true_mask = scene.render(iid)
        # The mask went through the images' mapping: it is the ideal camera's mask but for edge pixels.
        mask = cv2.imread(str(tmp_path / "out" / "masks" / f"{im.name}.png"), cv2.IMREAD_GRAYSCALE) > 0
        assert (mask != true_mask).sum() < 0.02 * true_mask.sum()
        got = cv2.cvtColor(cv2.imread(str(tmp_path / "out" / "images" / im.name)), cv2.COLOR_BGR2RGB)
        valid = got.sum(axis=2) > 0
        valid = cv2.erode(valid.astype(np.uint8), np.ones((5, 5))) > 0
        assert valid.mean() > 0.9
        # Measured 33-35 dB; the distorted input itself scores 16-17 dB against the ideal render.
        assert psnr(got[valid] / 255.0, expected[valid] / 255.0) > 30
        # Keypoints moved with the images: they are the ideal projections now.
        xy, _ = im.project(cam, pts)
        np.testing.assert_allclose(im.keypoints, xy, atol=1e-6)
    model = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0"))
    assert model.num_reg_images() == 4 and model.cameras[1].model.name == "PINHOLE"
    assert (tmp_path / "out" / "sparse" / "0" / "points3D.ply").exists()
    assert (tmp_path / "out" / "transforms.json").exists() and (tmp_path / "out" / "points3D.ply").exists()
    assert '"mask_path": "masks/' in (tmp_path / "out" / "transforms.json").read_text()


def test_an_export_never_removes_masks_it_did_not_write(tmp_path):
    """Exporting without masks removes an earlier export's masks/; a user's masks/ in the target
    folder is refused by name and stays."""
    scene = SyntheticScene(SceneConfig(num_views=3))
    src = tmp_path / "photos"
    src.mkdir()
    for iid, im in scene.reconstruction.images.items():
        cv2.imwrite(str(src / im.name), scene.render(iid)[0])
    user = tmp_path / "scene" / "masks"
    user.mkdir(parents=True)
    (user / "view_000.png.png").write_bytes(b"the user's mask")
    with pytest.raises(WildsplatError, match="is in the way"):
        export(scene.reconstruction, src, tmp_path / "scene", progress=False)
    assert not (tmp_path / "scene" / "images").exists()  # refused before anything was written
    assert (user / "view_000.png.png").read_bytes() == b"the user's mask"
