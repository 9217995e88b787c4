"""The viewer's reading of a run folder: splat covariances, the cameras it flies to, what it says is
missing, and its errors. What a person sees in the browser is in test_browser.py."""

from __future__ import annotations

import socket
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from wildsplat.cli import main
from wildsplat.errors import WildsplatError
from wildsplat.io.ply import read_cloud
from wildsplat.runfolder import open_run
from wildsplat.splat.core import quat_to_rotmat
from wildsplat.splat.model import Gaussians
from wildsplat.synthetic import SceneConfig, SyntheticScene, write_training_run
from wildsplat.view import camera_view, read_run, read_splats

SMALL = SceneConfig(num_views=9, width=128, height=96, focal=105.0)


def splat_run(out: Path, surfels: bool = False) -> Path:
    """A run folder with true cameras, a cloud and untrained splats made from it."""
    write_training_run(out, SMALL, num_points=20_000)
    cloud = read_cloud(out / "points3D.ply")
    with open_run(out) as run, run.writing(run.splats):
        run.splats.mkdir()
        Gaussians.from_points(cloud.xyz, cloud.rgb, degree=1, opacity=0.9, surfels=surfels).write_ply(
            run.splats / "point_cloud.ply"
        )
    return out


def test_splat_covariances_colours_and_opacities_are_the_trainers(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 200
    g = Gaussians(
        torch.tensor(rng.normal(size=(n, 3)), dtype=torch.float32),
        torch.tensor(rng.normal(-2, 0.5, (n, 3)), dtype=torch.float32),
        torch.tensor(rng.normal(size=(n, 4)), dtype=torch.float32),
        torch.tensor(rng.normal(size=(n, 1)), dtype=torch.float32),
        torch.tensor(rng.normal(size=(n, 1, 3)), dtype=torch.float32),
        torch.zeros((n, 3, 3)),
    )
    g.write_ply(tmp_path / "g.ply")
    s = read_splats(tmp_path / "g.ply")
    M = quat_to_rotmat(g.quats) * torch.exp(g.log_scales)[:, None, :]
    np.testing.assert_allclose(s.covariances, (M @ M.transpose(1, 2)).numpy(), rtol=1e-4, atol=1e-7)  # float32 reference
    np.testing.assert_allclose(s.opacities, torch.sigmoid(g.logit_opacities).numpy(), rtol=1e-5)
    np.testing.assert_allclose(s.rgbs, np.clip(0.5 + 0.28209479 * g.sh_dc[:, 0].numpy(), 0, 1), atol=1e-5)
    assert not s.surfels and np.allclose(s.centers, g.means.numpy())


def test_surfels_are_flat_along_their_normal(tmp_path: Path) -> None:
    xyz = np.random.default_rng(1).normal(size=(50, 3))
    g = Gaussians.from_points(xyz, np.full((50, 3), 200, np.uint8), degree=0, surfels=True)
    g.write_ply(tmp_path / "s.ply")
    s = read_splats(tmp_path / "s.ply")
    normals = quat_to_rotmat(g.quats)[:, :, 2].numpy()
    scale = np.exp(g.log_scales.numpy()).max(1)
    thickness = np.sqrt(np.einsum("ni,nij,nj->n", normals, s.covariances, normals))
    assert s.surfels
    np.testing.assert_allclose(thickness, 0.01 * scale, rtol=1e-3)


def test_a_camera_view_looks_through_the_camera() -> None:
    rec = SyntheticScene(SMALL).reconstruction
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        v = camera_view(im, cam, depth=2.0)
        xy, z = im.project(cam, np.stack([v.look_at, v.look_at + 0.1 * v.up]))
        np.testing.assert_allclose(xy[0], cam.principal_point, atol=1e-6)  # the look-at point: the image centre
        assert z[0] == pytest.approx(2.0) and xy[1, 1] < xy[0, 1] - 1  # up is up in the photo
        assert v.fov == pytest.approx(2 * np.arctan(SMALL.height / 2 / SMALL.focal))
        np.testing.assert_allclose(v.position, im.center)


def test_a_run_folder_without_splats_says_what_is_missing(tmp_path: Path) -> None:
    write_training_run(tmp_path / "run", SMALL, num_points=2_000)
    contents = read_run(tmp_path / "run")
    assert contents.rec is not None and len(contents.rec.images) == SMALL.num_views
    assert list(contents.clouds) == ["splat start"] and contents.splats is None
    assert [m.split(":")[0] for m in contents.missing] == ["dense cloud", "splats"]
    (tmp_path / "plain").mkdir()
    with pytest.raises(WildsplatError, match="not a run folder"):
        read_run(tmp_path / "plain")


def test_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("viser", reason="the 'view' extra (viser) is not installed")
    run = splat_run(tmp_path / "run")
    (tmp_path / "plain").mkdir()
    assert main(["view", str(tmp_path / "plain")]) == 2
    assert main(["view", str(tmp_path / "nowhere")]) == 2
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        assert main(["view", str(run), "--port", str(busy.getsockname()[1])]) == 2
    monkeypatch.setitem(sys.modules, "viser", None)  # the extra not installed
    assert main(["view", str(run)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 4 and all(line.startswith("wildsplat: error: ") for line in lines)
    assert "not a run folder" in lines[0] and "does not exist" in lines[1]
    assert "is in use" in lines[2] and "pip install -e '.[view]'" in lines[3]
