"""Splat training end to end on a small synthetic run with true cameras."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from optional import open3d_or_skip

from wildsplat.clean import budget_cloud
from wildsplat.cli import main
from wildsplat.errors import WildsplatError
from wildsplat.io.colmap import read_model, write_model
from wildsplat.io.ply import read_vertices
from wildsplat.reconstruction import DenseCloud
from wildsplat.runfolder import open_run
from wildsplat.splat import strategy
from wildsplat.splat.adam import Adam
from wildsplat.splat.config import TrainConfig
from wildsplat.splat.core import RenderCamera
from wildsplat.splat.mesh import MeshConfig, extract_mesh, open3d
from wildsplat.splat.model import Gaussians
from wildsplat.splat.ssim import ssim_loss, ssim_torch
from wildsplat.splat.strategy import schedule
from wildsplat.splat.surfel import render_surfels
from wildsplat.splat.train import Trainer, View, load_views, resolve_device, train
from wildsplat.synthetic import SceneConfig, write_training_run

SMALL = SceneConfig(num_views=9, width=128, height=96, focal=105.0)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("train") / "run"
    write_training_run(out, SMALL, num_points=30_000)
    return out


@pytest.mark.slow
def test_training_raises_held_out_psnr(small_run: Path) -> None:
    cfg = TrainConfig(iterations=300, init_gaussians=8_000, max_gaussians=30_000, sh_degree=1, evaluations=0, threads=1)
    views = load_views(small_run, 0)
    xyz = np.random.default_rng(0).uniform(-1, 1, (8_000, 3))
    untrained = Trainer(views, Gaussians.from_points(xyz, np.full((8_000, 3), 128, np.uint8), 1), cfg, 4.0).evaluate()
    result = train(small_run, cfg, progress=False)
    test = result.metrics["test"]
    assert test["held_out"] and result.metrics["test_views"] == 2 and result.metrics["train_views"] == 7
    # Measured: 10.2 dB / SSIM 0.07 untrained, 18.8 dB / 0.52 after 300 iterations at 128x96.
    assert test["psnr"] > untrained["psnr"] + 7
    assert test["psnr"] > 17.0 and test["ssim"] > 0.45
    assert (small_run / "splats" / "orbit.gif").stat().st_size > 1000
    assert len(list((small_run / "splats" / "renders").glob("*.png"))) == 2


def test_ply_has_the_3dgs_layout_and_round_trips(tmp_path: Path) -> None:
    g = Gaussians.from_points(np.random.default_rng(1).normal(size=(50, 3)), np.full((50, 3), 200, np.uint8), 3)
    g.sh_rest = torch.randn_like(g.sh_rest)
    g.write_ply(tmp_path / "p.ply")
    names = list(read_vertices(tmp_path / "p.ply"))
    expected = [
        "x",
        "y",
        "z",
        "nx",
        "ny",
        "nz",
        "f_dc_0",
        "f_dc_1",
        "f_dc_2",
        *[f"f_rest_{k}" for k in range(45)],
        "opacity",
        "scale_0",
        "scale_1",
        "scale_2",
        "rot_0",
        "rot_1",
        "rot_2",
        "rot_3",
    ]
    assert names == expected
    back = Gaussians.read_ply(tmp_path / "p.ply")
    for k, v in g.tensors().items():
        assert torch.equal(getattr(back, k), v), k
    # f_rest is channel-major: the first 15 values are the red channel's coefficients.
    assert np.allclose(read_vertices(tmp_path / "p.ply")["f_rest_1"], g.sh_rest[:, 1, 0].numpy())


@pytest.mark.slow
def test_resume_continues_the_checkpoint_with_its_own_settings(small_run: Path, tmp_path: Path) -> None:
    cfg = TrainConfig(iterations=20, init_gaussians=3_000, sh_degree=0, evaluations=0, threads=1)
    train(small_run, cfg, progress=False)
    first = Gaussians.read_ply(small_run / "splats" / "point_cloud.ply")
    # The default config aims at 30,000 iterations; the checkpoint's own 20 are done: nothing left to do.
    again = train(small_run, TrainConfig(threads=1), resume=True, progress=False)
    assert torch.equal(again.gaussians.means, first.means)
    assert again.metrics["iterations"] == 20 and again.config is not None and again.config.init_gaussians == 3_000
    assert [h["iteration"] for h in again.metrics["history"]] == [20]


def test_bad_run_folders_are_refused(small_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["train", str(empty), "--quiet"]) == 2
    assert "make one with 'wildsplat run' or 'wildsplat sfm' first" in capsys.readouterr().err
    with pytest.raises(WildsplatError, match="needs about"):
        train(small_run, TrainConfig(iterations=1, max_gaussians=10**10), progress=False)
    distorted = tmp_path / "distorted"
    rec = read_model(small_run / "sparse" / "0")
    for cam in rec.cameras.values():
        cam.model, cam.params = "OPENCV", np.array([*cam.params, 0.1, 0.0, 0.0, 0.0])
    with open_run(distorted) as run, run.writing(run.sparse, run.ply):
        write_model(rec, run.sparse)
        run.ply.write_bytes((small_run / "points3D.ply").read_bytes())
    with pytest.raises(WildsplatError, match="undistorted cameras"):
        train(distorted, TrainConfig(iterations=1), progress=False)


def test_a_preset_sets_defaults_that_options_override(small_run: Path) -> None:
    """``--preset cpu --iterations 500`` trained the preset's 3,000 iterations. The preset is the
    config the flags start from wherever it stands among them, and every TrainConfig field is a
    flag (``--lr-means``)."""
    argv = [
        "train",
        str(small_run),
        "--iterations",
        "4",
        "--resolution",
        "0",
        "--init-gaussians",
        "2000",
        "--sh-degree",
        "0",
        "--lr-means",
        "0.00032",
        "--quiet",
        "--preset=cpu",
    ]
    assert main(argv) == 0
    summary = json.loads((small_run / "summary.json").read_text())
    assert summary["train"]["iterations"] == 4 and summary["train"]["resolution"] == [128, 96]
    given = summary["parameters"]["train"]
    assert (given["max_gaussians"], given["opacity_reset_every"], given["lr_means"]) == (200_000, 0, 0.00032)


@pytest.mark.slow
def test_cli_trains_and_reports(small_run: Path) -> None:
    assert main(["train", str(small_run), "--iterations", "30", "--init-gaussians", "3000", "--sh-degree", "0", "--quiet"]) == 0
    summary = json.loads((small_run / "summary.json").read_text())
    assert summary["train"]["iterations"] == 30 and "train.train" in summary["timings"]
    assert "Gaussian splats" in (small_run / "report.md").read_text()


def test_schedule_scales_with_the_run_length() -> None:
    def events(cfg: TrainConfig) -> tuple[list[int], list[int]]:
        steps = [schedule(cfg, it) for it in range(1, cfg.iterations + 1)]
        return [i + 1 for i, s in enumerate(steps) if s[0]], [i + 1 for i, s in enumerate(steps) if s[2]]

    densify, reset = events(TrainConfig(iterations=30_000))
    assert densify[0] == 500 and densify[-1] == 15_000 and reset == [3_000, 6_000, 9_000, 12_000, 15_000]
    densify, reset = events(TrainConfig(iterations=3_000))
    assert densify == list(range(100, 1_501, 100)) and reset == [1_000]
    assert events(TrainConfig(iterations=3_000, opacity_reset_every=0))[1] == []


def test_the_ssim_loss_is_the_gaussian_window_ssim_with_zero_padding() -> None:
    from scipy import ndimage

    rng = np.random.default_rng(3)
    ref = rng.uniform(0, 1, (40, 56, 3))
    img = np.clip(ref + rng.normal(0, 0.1, ref.shape), 0, 1)

    def blur(a: np.ndarray) -> np.ndarray:  # 3DGS's window, zero outside the image
        return ndimage.gaussian_filter(a, 1.5, truncate=5 / 1.5, mode="constant")

    values = []
    for ch in range(3):
        a, b = img[..., ch], ref[..., ch]
        mu_a, mu_b = blur(a), blur(b)
        cov, var_a, var_b = blur(a * b) - mu_a * mu_b, blur(a * a) - mu_a**2, blur(b * b) - mu_b**2
        values.append(((2 * mu_a * mu_b + 1e-4) * (2 * cov + 9e-4)) / ((mu_a**2 + mu_b**2 + 1e-4) * (var_a + var_b + 9e-4)))
    expected = float(np.mean(values))
    assert abs(float(ssim_torch(torch.tensor(img), torch.tensor(ref))) - expected) < 1e-9 and 0.5 < expected < 0.99


def test_the_cpu_ssim_kernels_and_their_backward_match_the_pytorch_ops() -> None:
    """The training loss's numba SSIM against ``ssim_torch`` (autograd): the value, and the
    gradient with respect to the render, on an image whose border the window overhangs."""
    rng = np.random.default_rng(5)
    ref = torch.from_numpy(rng.uniform(0, 1, (37, 61, 3)).astype(np.float32))
    start = (ref + torch.from_numpy(rng.normal(0, 0.1, (37, 61, 3)).astype(np.float32))).clamp(0, 1)
    ours, theirs = start.clone().requires_grad_(True), start.clone().requires_grad_(True)
    (2.0 * (1 - ssim_loss(ours, ref))).backward()
    (2.0 * (1 - ssim_torch(theirs, ref))).backward()
    assert abs(float(ssim_loss(start, ref)) - float(ssim_torch(start, ref))) < 1e-6
    assert ours.grad is not None and theirs.grad is not None
    np.testing.assert_allclose(ours.grad.numpy(), theirs.grad.numpy(), rtol=1e-4, atol=1e-5 * float(theirs.grad.abs().max()))


def densify_trainer(max_gaussians: int = 1_000) -> Trainer:
    """A trainer over ten Gaussians set up for one densification (extent 1, so "small" is a largest
    scale <= 0.01): 0-3 hot and small (cloned), 4-6 hot and large (split; 5 the hottest of all), 7 hot,
    small and nearly transparent (cloned, then both pruned), 8-9 cold; 9 has drawn 25 px wide. Its Adam moments are
    the row number + 1, so that a moved row shows where it came from."""
    n = 10
    scale = np.full(n, 0.005)
    scale[4:7] = 0.05
    g = Gaussians(
        torch.arange(n, dtype=torch.float32)[:, None].repeat(1, 3),
        torch.tensor(np.log(scale), dtype=torch.float32)[:, None].repeat(1, 3),
        torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        torch.tensor([[2.0]] * 7 + [[-8.0]] + [[2.0]] * 2),
        torch.zeros((n, 1, 3)),
        torch.zeros((n, 0, 3)),
    )
    camera = RenderCamera(torch.eye(3), torch.zeros(3), 10.0, 10.0, 4.0, 4.0, 8, 8)
    views = [View("v", camera, torch.zeros((8, 8, 3)))]
    trainer = Trainer(views, g, TrainConfig(test_every=0, device="cpu", sh_degree=0, max_gaussians=max_gaussians), 1.0)
    trainer.stats.grad_accum = torch.tensor([1, 2, 3, 4, 5, 8, 6, 7, 0.01, 0.01]) * 1e-3  # row 5 the hottest
    trainer.stats.denom = torch.ones(n)
    trainer.stats.max_radii = torch.tensor([5.0] * 9 + [25.0])
    for moments in (trainer.adam.m, trainer.adam.v):
        for k, v in moments.items():
            moments[k] = torch.arange(1, n + 1, dtype=torch.float32).reshape(-1, *[1] * (v.dim() - 1)) * torch.ones_like(v)
    return trainer


def densify_once(trainer: Trainer, prune_big: bool) -> None:
    strategy.densify(trainer.params, trainer.adam, trainer.stats, trainer.cfg, trainer.extent, prune_big)


def test_densification_clones_splits_prunes_and_carries_the_moments_of_the_survivors() -> None:
    t = densify_trainer()
    before = {k: v.detach().clone() for k, v in t.params.items()}
    densify_once(t, prune_big=False)
    p, m = t.params, t.adam.m["means"][:, 0]
    # 10 + 5 clones + 3 splits into 2 - the 3 split originals - the transparent one and its clone.
    kept = [0, 1, 2, 3, 8, 9]
    assert len(p["means"]) == len(kept) + 4 + 6
    assert all(len(v) == len(p["means"]) for d in (t.adam.m, t.adam.v) for v in d.values())
    assert all(len(x) == len(p["means"]) and not x.any() for x in t.stats.tensors())
    assert m[: len(kept)].tolist() == [k + 1.0 for k in kept] and (m[len(kept) :] == 0).all()  # new rows start at zero
    assert torch.equal(p["means"][len(kept) : len(kept) + 4], before["means"][:4])  # clones sit where their originals do
    children = slice(len(kept) + 4, None)
    np.testing.assert_allclose(torch.exp(p["log_scales"][children]).detach().numpy(), 0.05 / 1.6, rtol=1e-5)
    parent = torch.tensor([4, 5, 6, 4, 5, 6])
    assert ((p["means"][children] - before["means"][parent]).norm(dim=1) < 5 * 0.05 * 3**0.5).all()
    assert all(v.requires_grad and v.is_leaf for v in p.values())


def test_densification_keeps_the_hottest_within_the_budget_and_prunes_the_big() -> None:
    t = densify_trainer(max_gaussians=12)
    densify_once(t, prune_big=False)  # room for 2 new: only the hottest, row 5, is split
    rows = t.params["means"][:, 0].detach()
    assert rows[:8].tolist() == [0.0, 1, 2, 3, 4, 6, 8, 9] and ((rows[8:] - 5).abs() < 0.5).all() and len(rows) == 10
    t = densify_trainer(max_gaussians=10)
    densify_once(t, prune_big=True)  # no room: nothing new; the one drawn 25 px wide goes, and the transparent one
    assert t.params["means"][:, 0].tolist() == [0.0, 1, 2, 3, 4, 5, 6, 8]


def test_initial_cloud_meets_the_budget() -> None:
    rng = np.random.default_rng(0)
    cloud = DenseCloud(rng.uniform(-1, 1, (100_000, 3)).astype(np.float32), rng.integers(0, 255, (100_000, 3), np.uint8))
    small = budget_cloud(cloud, 10_000)
    assert abs(len(small) - 10_000) <= 500
    assert budget_cloud(cloud, 200_000) is cloud


def copy_run(run: Path, dest: Path) -> Path:
    shutil.copytree(run, dest, ignore=shutil.ignore_patterns("splats"))
    return dest


@pytest.mark.slow
def test_2dgs_training_raises_held_out_psnr_and_writes_the_2dgs_layout(small_run: Path, tmp_path: Path) -> None:
    run = copy_run(small_run, tmp_path / "run")
    cfg = TrainConfig(
        model="2dgs", iterations=300, init_gaussians=8_000, max_gaussians=30_000, sh_degree=1, evaluations=0, threads=1
    )
    views = load_views(run, 0)
    xyz = np.random.default_rng(0).uniform(-1, 1, (8_000, 3))
    blank = Gaussians.from_points(xyz, np.full((8_000, 3), 128, np.uint8), 1, surfels=True)
    untrained = Trainer(views, blank, cfg, 4.0).evaluate()
    result = train(run, cfg, progress=False)
    test = result.metrics["test"]
    # Measured: 10.2 dB untrained, 17.6 dB / SSIM 0.48 after 300 iterations at 128x96 (3DGS: 18.9 dB).
    assert test["held_out"] and test["psnr"] > untrained["psnr"] + 6 and test["psnr"] > 16.5
    names = list(read_vertices(run / "splats" / "point_cloud.ply"))
    assert [n for n in names if n.startswith("scale_")] == ["scale_0", "scale_1"]
    back = Gaussians.read_ply(run / "splats" / "point_cloud.ply")
    assert back.surfels and torch.equal(back.log_scales, result.gaussians.log_scales)
    # The held-out renders show the normals beside the reference and the render.
    render = cv2.imread(str(next((run / "splats" / "renders").glob("*.png"))))
    assert render.shape == (96, 3 * 128, 3)
    with pytest.raises(WildsplatError, match="holds a 2dgs model"):
        train(run, replace(cfg, model="3dgs", iterations=310), resume=True, progress=False)


@pytest.mark.slow
def test_tsdf_mesh_of_a_rendered_plane_lies_on_the_plane() -> None:
    """Surfels tiling the plane z = 4 + 0.25 x, fused from three cameras: every mesh vertex lies
    on the plane to within a voxel (a half-pixel slip in the intrinsics would show up here)."""
    open3d_or_skip()
    u = np.linspace(-3, 3, 90)
    xx, yy = (a.ravel() for a in np.meshgrid(u, u))
    means = torch.tensor(np.stack([xx, yy, 4 + 0.25 * xx], 1), dtype=torch.float32)
    angle = np.arccos(1 / np.hypot(1, 0.25))
    n = len(means)
    quats = torch.tensor(np.tile([np.cos(-angle / 2), 0, np.sin(-angle / 2), 0], (n, 1)), dtype=torch.float32)
    params = (means, torch.full((n, 2), float(np.log(0.12))), quats, torch.full((n, 1), 4.0), torch.zeros(n, 1, 3))

    def rgbd(cam: RenderCamera) -> tuple[np.ndarray, np.ndarray]:
        out = render_surfels(cam, *params, 0, torch.zeros(3))
        return np.full((cam.height, cam.width, 3), 128, np.uint8), out.median_depth.numpy()

    cams = []
    for shift in (-0.3, 0.0, 0.3):
        cams.append(RenderCamera(torch.eye(3), torch.tensor([shift, 0.0, 0.0]), 60.0, 60.0, 40.0, 30.0, 80, 60))
    mesh = extract_mesh(rgbd, cams, extent=5.0, cfg=MeshConfig(voxels=1000), progress=False)
    assert len(mesh.faces) > 1000
    v = mesh.vertices.astype(np.float64)
    off_plane = np.abs(v[:, 2] - 4 - 0.25 * v[:, 0]) / np.hypot(1, 0.25)
    assert np.percentile(off_plane, 99) < 10 / 1000  # a voxel is 10 / 1000
    assert v[:, 0].max() - v[:, 0].min() > 4  # the mesh covers the view, not a sliver


@pytest.mark.slow
def test_cli_trains_2dgs_with_a_mesh_and_refuses_a_3dgs_mesh(
    small_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    open3d_or_skip()
    run = copy_run(small_run, tmp_path / "run")
    args = ["train", str(run), "--iterations", "30", "--init-gaussians", "3000", "--sh-degree", "0", "--quiet"]
    assert main([*args, "--mesh"]) == 2
    assert "needs --model 2dgs" in capsys.readouterr().err
    assert not (run / "splats").exists()
    assert main([*args, "--model", "2dgs", "--mesh", "--mesh-voxels", "128"]) == 0
    assert "mesh:" in capsys.readouterr().out
    summary = json.loads((run / "summary.json").read_text())
    assert summary["train"]["model"] == "2dgs" and summary["train"]["mesh"]["faces"] > 100
    o3d = open3d()
    assert len(o3d.io.read_triangle_mesh(str(run / "splats" / "mesh.ply")).triangles) == summary["train"]["mesh"]["faces"]


def test_device_choice_without_cuda(small_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Here (the CPU build of PyTorch): auto trains on the CPU kernels, --device cuda is one line."""
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA; the refusal is for machines without")
    assert resolve_device("auto") == torch.device("cpu")
    assert main(["train", str(small_run), "--iterations", "1", "--device", "cuda", "--quiet"]) == 2
    assert "sees no CUDA device" in capsys.readouterr().err


def test_adam_on_the_cpu_keeps_to_a_float64_adam() -> None:
    # The reference: the textbook update (Kingma and Ba, eps added to the root) in float64. The
    # kernel's float32 values were 5.2e-8 from it in the median after 20 steps, as PyTorch's
    # float32 ops are; with 1 - 0.999 rounded in float32 they were 1.2e-6 off.
    rng = np.random.default_rng(0)
    shapes = {"means": (500, 3), "sh_rest": (500, 15, 3)}
    start = {k: rng.normal(size=s) for k, s in shapes.items()}
    params = {k: torch.tensor(x, dtype=torch.float32, requires_grad=True) for k, x in start.items()}
    ref = {k: x.copy() for k, x in start.items()}
    m = {k: np.zeros(s) for k, s in shapes.items()}
    v = {k: np.zeros(s) for k, s in shapes.items()}
    adam, lrs = Adam(params), {"means": 1e-3, "sh_rest": 5e-2}
    for step in range(1, 21):
        # sh_rest's gradient a strided view, as the split of the SH tensor's gradient hands it over
        grads = {
            "means": torch.tensor(rng.normal(size=(500, 3)), dtype=torch.float32),
            "sh_rest": torch.tensor(rng.normal(size=(500, 16, 3)), dtype=torch.float32)[:, 1:],
        }
        for k, g in grads.items():
            params[k].grad = g
            m[k] = 0.9 * m[k] + 0.1 * g.numpy()
            v[k] = 0.999 * v[k] + 0.001 * g.numpy().astype(np.float64) ** 2
            ref[k] -= lrs[k] * (m[k] / (1 - 0.9**step)) / (np.sqrt(v[k] / (1 - 0.999**step)) + 1e-15)
        adam.step(params, lrs)
    for k in params:
        error = np.abs(params[k].detach().numpy() - ref[k])
        assert np.median(error) < 1e-7 and error.max() < 3e-6, (k, np.median(error), error.max())
