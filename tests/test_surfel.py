"""The compiled 2DGS rasterizer against the pure-PyTorch autograd reference on tiny scenes, and
the surfel geometry it renders."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from surfel_reference import rasterize_surfels_torch
from test_rasterize import camera, tiny_scene

from wildsplat.geometry import rotation_about_axis
from wildsplat.splat.core import RenderCamera, RenderInfo
from wildsplat.splat.surfel import depth_to_normal, project_surfels, rasterize_surfels, render_surfels


def surfel_scene(seed: int = 0, n: int = 150) -> dict[str, torch.Tensor]:
    s = tiny_scene(n, seed)
    s["log_scales"] = s["log_scales"][:, :2] + 0.9
    return s


def both(params: dict[str, torch.Tensor], cam: RenderCamera) -> tuple[tuple[torch.Tensor, torch.Tensor], ...]:
    bg = torch.tensor([0.2, 0.3, 0.4], dtype=params["means"].dtype)
    p = project_surfels(cam, params["means"], params["log_scales"], params["quats"], params["logit_opacities"], params["sh"], 3)
    maps, alpha, _ = rasterize_surfels(p, cam.width, cam.height, bg)
    return (maps, alpha), rasterize_surfels_torch(p, cam.width, cam.height, bg)


@pytest.mark.slow
def test_forward_matches_reference() -> None:
    (maps, alpha), (ref_maps, ref_alpha) = both(surfel_scene(), camera())
    assert maps.shape == (30, 40, 9)
    assert torch.allclose(maps, ref_maps, atol=2e-5, rtol=1e-5)
    assert torch.allclose(alpha, ref_alpha, atol=1e-6)
    assert alpha.mean() > 0.3 and maps[..., :3].std() > 0.05  # the surfels cover the image


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.slow
def test_gradients_match_autograd_reference(seed: int) -> None:
    cam = camera()
    g = torch.Generator().manual_seed(seed + 10)
    w_maps = torch.randn(30, 40, 9, generator=g, dtype=torch.float64)
    w_alpha = torch.randn(30, 40, generator=g, dtype=torch.float64)
    grads = []
    for which in (0, 1):
        params = {k: v.clone().requires_grad_(True) for k, v in surfel_scene(seed).items()}
        maps, alpha = both(params, cam)[which]
        ((maps * w_maps).sum() + (alpha * w_alpha).sum()).backward()
        grads.append({k: v.grad for k, v in params.items()})
    for name in ("means", "log_scales", "quats", "logit_opacities", "sh"):
        ours, ref = grads[0][name], grads[1][name]
        assert ref is not None and ref.norm() > 0, name
        rel = (ours - ref).norm() / ref.norm()
        assert rel < 1e-4, (name, float(rel))


@pytest.mark.slow
def test_a_plane_renders_its_depth_and_normal() -> None:
    """Small surfels tiling the plane z = 4 + 0.25 x, seen head on: the expected and median
    depth are the plane's, the rendered normal and the depth map's normal are its normal, and
    the distortion of a single surface is about zero."""
    u = np.linspace(-2.5, 2.5, 60)
    xx, yy = np.meshgrid(u, u)
    x, y = xx.ravel(), yy.ravel()
    means = np.stack([x, y, 4 + 0.25 * x], 1)
    normal = np.array([-0.25, 0.0, 1.0]) / np.linalg.norm([-0.25, 0.0, 1.0])
    angle = np.arccos(normal[2])  # a rotation about y taking +z to the normal
    quat = np.array([np.cos(-angle / 2), 0.0, np.sin(-angle / 2), 0.0])
    n = len(means)
    t = torch.float64
    out = render_surfels(
        camera(t),
        torch.tensor(means, dtype=t),
        torch.full((n, 2), np.log(0.2), dtype=t),
        torch.tensor(np.tile(quat, (n, 1)), dtype=t),
        torch.full((n, 1), 4.0, dtype=t),
        torch.zeros(n, 16, 3, dtype=t),
        0,
        torch.zeros(3, dtype=t),
    )
    cam = camera(t)
    rx = (np.arange(40) + 0.5 - cam.cx) / cam.fx * np.ones((30, 1))
    true_depth = 4 / (1 - 0.25 * rx)  # where the ray (rx, ry, 1) z meets z = 4 + 0.25 x
    inner = (slice(3, -3), slice(3, -3))
    assert float(out.alpha[inner].min()) > 0.99
    assert np.abs(out.depth.numpy()[inner] - true_depth[inner]).max() < 0.01
    assert np.abs(out.median_depth.numpy()[inner] - true_depth[inner]).max() < 0.05
    want = -normal  # facing the camera
    assert np.abs(out.normal.numpy()[inner] - want).max() < 1e-3
    from_depth = depth_to_normal(cam, out.depth).numpy()[inner]
    assert np.abs(from_depth - want).max() < 0.02
    assert float(out.distortion[inner].max()) < 1e-5


@pytest.mark.slow
def test_screen_gradient_is_reported_for_densification() -> None:
    params = {k: v.clone().float().requires_grad_(True) for k, v in surfel_scene().items()}
    info = RenderInfo()
    out = render_surfels(
        camera(torch.float32),
        params["means"],
        params["log_scales"],
        params["quats"],
        params["logit_opacities"],
        params["sh"],
        3,
        torch.zeros(3),
        info,
    )
    out.image.sum().backward()
    assert info.radii is not None and info.means2d_grad is not None
    assert info.means2d_grad.shape == (150, 2)
    seen = info.radii > 0
    assert (np.abs(info.means2d_grad[seen]).sum(1) > 0).mean() > 0.5
    assert np.all(info.means2d_grad[~seen] == 0)


@pytest.mark.parametrize("seed", [0, 1])
def test_compiled_projection_matches_the_pytorch_one(seed: int) -> None:
    """``render_surfels`` (both stages compiled) against autograd through ``project_surfels``
    and the compiled rasterizer: maps and gradients, camera rotated and shifted."""
    cam = camera(torch.float32)
    cam.R = torch.tensor(rotation_about_axis(np.array([0.3, 1.0, 0.2]), 0.2), dtype=torch.float32)
    cam.t = torch.tensor([0.1, -0.2, 0.3])
    g = torch.Generator().manual_seed(seed + 20)
    w_maps = torch.randn(30, 40, 9, generator=g)
    w_alpha = torch.randn(30, 40, generator=g)
    bg = torch.tensor([0.2, 0.3, 0.4])
    outs, grads = [], []
    for compiled in (True, False):
        dt = torch.float32 if compiled else torch.float64  # the reference in float64: its own rounding stays out
        params = {k: v.to(dt).clone().requires_grad_(True) for k, v in surfel_scene(seed).items()}
        args = (params["means"], params["log_scales"], params["quats"], params["logit_opacities"], params["sh"], 3)
        if compiled:
            r = render_surfels(cam, *args, bg)
            maps = torch.cat([r.image, r.normal, r.depth[..., None] * r.alpha[..., None]], -1)
            alpha = r.alpha
        else:
            cam64 = replace(cam, R=cam.R.double(), t=cam.t.double())
            full, alpha, _ = rasterize_surfels(project_surfels(cam64, *args), cam.width, cam.height, bg.double())
            maps = full[..., :7]
        ((maps * w_maps[..., :7].to(dt)).sum() + (alpha * w_alpha.to(dt)).sum()).backward()
        outs.append(maps.detach().float())
        grads.append({k: v.grad.float() if v.grad is not None else None for k, v in params.items()})
    assert torch.allclose(outs[0], outs[1], atol=1e-4)
    for name in ("means", "log_scales", "quats", "logit_opacities", "sh"):
        ours, ref = grads[0][name], grads[1][name]
        assert ref is not None and ours is not None and ref.norm() > 0, name
        rel = (ours - ref).norm() / ref.norm()
        assert rel < 1e-4, (name, float(rel))
