import cv2
import numpy as np
import pycolmap
import pytest

from wildsplat.errors import WildsplatError
from wildsplat.geometry import look_at
from wildsplat.reconstruction import Camera, Image


def _points(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-0.6, 0.6, (n, 2)), rng.uniform(1.0, 3.0, n)]


@pytest.mark.parametrize(
    "model,params",
    [
        ("SIMPLE_PINHOLE", [400, 256, 192]),
        ("PINHOLE", [400, 410, 250, 190]),
        ("SIMPLE_RADIAL", [400, 256, 192, -0.08]),
        ("RADIAL", [400, 256, 192, -0.08, 0.01]),
        ("OPENCV", [400, 410, 250, 190, -0.1, 0.02, 0.001, -0.002]),
    ],
)
def test_projection_matches_pycolmap_and_inverts(model, params):
    cam = Camera(1, model, 512, 384, np.array(params, dtype=float))
    ref = pycolmap.Camera(model=model, width=512, height=384, params=params)
    x = _points()
    xy = cam.cam_to_pixels(x)
    np.testing.assert_allclose(xy, ref.img_from_cam(x), atol=1e-9)
    rays = cam.pixels_to_rays(xy)
    np.testing.assert_allclose(rays[:, :2], x[:, :2] / x[:, 2:], atol=1e-9)


def test_opencv_model_matches_cv2_projectpoints_with_half_pixel_shift():
    params = [400, 410, 250, 190, -0.1, 0.02, 0.001, -0.002]
    cam = Camera(1, "OPENCV", 512, 384, np.array(params, dtype=float))
    x = _points()
    K = np.array([[400, 0, 250 - 0.5], [0, 410, 190 - 0.5], [0, 0, 1.0]])
    ref, _ = cv2.projectPoints(x, np.zeros(3), np.zeros(3), K, np.array([*params[4:], 0.0]))
    np.testing.assert_allclose(cam.cam_to_pixels(x), ref.reshape(-1, 2) + 0.5, atol=1e-9)


def test_bad_camera_is_a_clear_error():
    with pytest.raises(WildsplatError, match="takes 3 parameters"):
        Camera(1, "SIMPLE_PINHOLE", 10, 10, np.array([1.0, 2.0]))
    with pytest.raises(WildsplatError, match="not supported"):
        Camera(1, "FISHEYE_FOO", 10, 10, np.array([1.0]))


def test_scaling_is_exact_in_pixel_corner_convention():
    cam = Camera(1, "PINHOLE", 1000, 800, np.array([900.0, 905.0, 500.0, 400.0]))
    half = cam.scaled(0.5, 0.5, 500, 400)
    x = _points()
    np.testing.assert_allclose(half.cam_to_pixels(x), cam.cam_to_pixels(x) * 0.5, atol=1e-9)


def test_backproject_inverts_project():
    cam = Camera(1, "OPENCV", 512, 384, np.array([400, 410, 250, 190, -0.1, 0.02, 0.001, -0.002]))
    R, t = look_at(np.array([2.0, -1.0, 3.0]), np.zeros(3), np.array([0, 0, 1.0]))
    im = Image.from_Rt(1, "a.png", 1, R, t)
    world = np.random.default_rng(3).uniform(-0.5, 0.5, (100, 3))
    xy, depth = im.project(cam, world)
    np.testing.assert_allclose(im.backproject(cam, xy, depth), world, atol=1e-8)
