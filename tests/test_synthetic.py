import json

import cv2
import numpy as np

from wildsplat.io.transforms import read_transforms
from wildsplat.synthetic import SceneConfig, SyntheticScene


def test_scene_files_and_reference(scene_dir):
    names = sorted(p.name for p in (scene_dir / "images").iterdir())
    assert names == [f"view_{i:03d}.png" for i in range(10)]
    assert sorted(p.name for p in (scene_dir / "masks").iterdir()) == [f"{n}.png" for n in names]
    meta = json.loads((scene_dir / "transforms.json").read_text())
    assert meta["frames"][0]["mask_path"] == "masks/view_000.png.png"
    ref = read_transforms(scene_dir / "transforms.json")
    assert len(ref.images) == 10 and ref.cameras[1].width == 512 and ref.cameras[1].height == 384
    img = cv2.imread(str(scene_dir / "images" / names[0]))
    assert img.shape == (384, 512, 3)
    # Textured enough for SIFT: many keypoints on every view.
    assert len(cv2.SIFT_create().detect(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))) > 500


def test_rendering_is_deterministic(scene):
    a = scene.render(3)
    b = SyntheticScene(SceneConfig(num_views=10)).render(3)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_depth_maps_agree_across_views(scene):
    """Back-project view 1's depth and re-project into view 2: where the point is visible there,
    its depth must equal view 2's depth map."""
    rec = scene.reconstruction
    cam = rec.cameras[1]
    _, d1, _ = scene.render(1)
    _, d2, _ = scene.render(2)
    ys, xs = np.mgrid[0:384:4, 0:512:4]
    px = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], 1)
    z = d1[ys.ravel(), xs.ravel()].astype(np.float64)
    a, b = rec.images[1], rec.images[2]
    X = a.backproject(cam, px, z)
    xy, depth = b.project(cam, X)
    inside = (xy[:, 0] > 1) & (xy[:, 0] < 511) & (xy[:, 1] > 1) & (xy[:, 1] < 383) & (depth > 0)
    m = (xy[inside] - 0.5).astype(np.float32).reshape(1, -1, 2)
    sampled = cv2.remap(d2, m[..., 0], m[..., 1], cv2.INTER_LINEAR).ravel()
    rel = np.abs(sampled - depth[inside]) / depth[inside]
    assert inside.sum() > 5000
    # Exact where visible (median 2e-6 measured); about 16% of the samples are occluded in view 2.
    assert np.median(rel) < 1e-4 and np.mean(rel < 1e-3) > 0.75


def test_surface_samples_are_object_points_in_the_masks(scene):
    pts = scene.sample_surface(20000)
    assert pts.shape == (20000, 3)
    rec = scene.reconstruction
    _, depth, mask = scene.render(1)
    xy, z = rec.images[1].project(rec.cameras[1], pts)
    col, row = np.floor(xy).astype(int).T
    ok = (col >= 0) & (col < 512) & (row >= 0) & (row < 384)
    visible = ok.copy()
    visible[ok] = np.abs(depth[row[ok], col[ok]] - z[ok]) < 0.01
    assert visible.sum() > 3000
    assert mask[row[visible], col[visible]].mean() > 0.98
