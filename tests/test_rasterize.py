"""The compiled rasterizer against the pure-PyTorch autograd reference on tiny scenes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wildsplat.geometry import rotation_about_axis
from wildsplat.splat.core import RenderCamera, sh_basis
from wildsplat.splat.rasterize import depth_order
from wildsplat.splat.render import project_torch, rasterize, render
from wildsplat.splat.torch_raster import rasterize_torch


def tiny_scene(n: int = 60, seed: int = 0, dtype: torch.dtype = torch.float64) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "means": (torch.rand(n, 3, generator=g, dtype=dtype) - 0.5) * torch.tensor([2.0, 1.5, 1.0], dtype=dtype)
        + torch.tensor([0, 0, 4.0], dtype=dtype),
        "log_scales": torch.log(0.05 + 0.15 * torch.rand(n, 3, generator=g, dtype=dtype)),
        "quats": torch.randn(n, 4, generator=g, dtype=dtype),
        "logit_opacities": torch.randn(n, 1, generator=g, dtype=dtype) * 2,
        "sh": torch.randn(n, 16, 3, generator=g, dtype=dtype) * 0.3,
    }


def camera(dtype: torch.dtype = torch.float64, width: int = 40, height: int = 30) -> RenderCamera:
    return RenderCamera(torch.eye(3, dtype=dtype), torch.zeros(3, dtype=dtype), 30.0, 30.0, 20.0, 15.0, width, height)


def render_both(params: dict[str, torch.Tensor], cam: RenderCamera, degree: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    bg = torch.tensor([0.2, 0.3, 0.4], dtype=params["means"].dtype)
    p = project_torch(
        cam, params["means"], params["log_scales"], params["quats"], params["logit_opacities"], params["sh"], degree
    )
    ours, _ = rasterize(p, cam.width, cam.height, bg)
    ref = rasterize_torch(p, cam.width, cam.height, bg)
    return ours, ref


def test_forward_matches_reference() -> None:
    ours, ref = render_both(tiny_scene(), camera())
    assert ours.shape == (30, 40, 3)
    assert torch.allclose(ours, ref, atol=1e-5)
    assert ours.std() > 0.05  # the splats cover the image: the test compares something


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gradients_match_autograd_reference(seed: int) -> None:
    cam = camera()
    weights = torch.randn(30, 40, 3, generator=torch.Generator().manual_seed(seed + 10), dtype=torch.float64)
    grads = []
    for which in (0, 1):
        params = {k: v.clone().requires_grad_(True) for k, v in tiny_scene(seed=seed).items()}
        img = render_both(params, cam)[which]
        (img * weights).sum().backward()
        grads.append({k: v.grad for k, v in params.items()})
    for name in ("means", "log_scales", "quats", "logit_opacities", "sh"):
        ours, ref = grads[0][name], grads[1][name]
        rel = (ours - ref).norm() / ref.norm()
        assert ref.norm() > 0, name
        assert rel < 1e-4, (name, float(rel))


def test_the_depth_order_is_a_stable_argsort_of_the_gaussians_in_tiles() -> None:
    """The reference rasterizer bins with the same order, so only numpy's sort can judge it: ties
    (which must keep their index order), negative depths and Gaussians in no tile."""
    rng = np.random.default_rng(3)
    n = 50_000
    depths = rng.normal(2.0, 3.0, n).astype(np.float32)
    depths[: n // 4] = rng.choice(depths[n // 4 :], n // 4)
    rects = rng.integers(0, 3, (n, 4))
    in_tiles = (rects[:, 0] < rects[:, 1]) & (rects[:, 2] < rects[:, 3])
    expected = np.argsort(depths, kind="stable")
    np.testing.assert_array_equal(depth_order(depths, rects), expected[in_tiles[expected]])


def test_opaque_splats_stop_compositing_and_clamp_alpha() -> None:
    params = tiny_scene(n=30, seed=4)
    params["logit_opacities"] = torch.full_like(params["logit_opacities"], 12.0)  # opacity ~1 -> clamped at 0.99
    params["log_scales"] = torch.full_like(params["log_scales"], np.log(0.4))
    ours, ref = render_both(params, camera())
    assert torch.allclose(ours, ref, atol=1e-5)


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_fused_projection_matches_autograd(degree: int) -> None:
    """The compiled projection + rasterizer against PyTorch's projection + the PyTorch rasterizer."""
    cam = camera(torch.float32, 48, 36)
    cam.R = torch.tensor(rotation_about_axis(np.array([0.3, 1.0, 0.2]), 0.2), dtype=torch.float32)
    cam.t = torch.tensor([0.1, -0.2, 0.3])
    weights = torch.randn(36, 48, 3, generator=torch.Generator().manual_seed(7))
    bg = torch.tensor([0.2, 0.3, 0.4])
    grads, images = [], []
    for fused in (True, False):
        params = {k: v.float().clone().requires_grad_(True) for k, v in tiny_scene(n=80, seed=5).items()}
        args = (params["means"], params["log_scales"], params["quats"], params["logit_opacities"], params["sh"], degree)
        if fused:
            img, _ = render(cam, *args, bg)
        else:
            img = rasterize_torch(project_torch(cam, *args), cam.width, cam.height, bg)
        (img * weights).sum().backward()
        images.append(img.detach())
        grads.append({k: v.grad for k, v in params.items()})
    assert torch.allclose(images[0], images[1], atol=1e-5)
    for name in ("means", "log_scales", "quats", "logit_opacities", "sh"):
        ours, ref = grads[0][name], grads[1][name]
        if name == "sh":
            ours, ref = ours[:, : (degree + 1) ** 2], ref[:, : (degree + 1) ** 2]
        rel = (ours - ref).norm() / ref.norm()
        assert rel < 1e-4, (name, float(rel))


def test_sh_basis_is_orthonormal() -> None:
    d = torch.randn(400_000, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    b = sh_basis(3, d)
    gram = 4 * np.pi * (b.T @ b) / len(d)
    assert torch.allclose(gram, torch.eye(16, dtype=torch.float64), atol=0.02)


def test_splat_modules_import_one_another_without_a_cycle_and_core_imports_none() -> None:
    """Every import between ``wildsplat/splat/`` modules, at the top, inside functions or for type
    checking, forms no cycle, and ``core`` (the shared types, maths and constants) is a leaf: a
    renderer that needs a camera type imports it, not another renderer."""
    import ast
    from pathlib import Path

    import wildsplat.splat

    folder = Path(wildsplat.splat.__file__).parent
    modules = {p.stem: p for p in folder.glob("*.py") if p.stem != "__init__"}
    edges: dict[str, set[str]] = {}
    for name, path in modules.items():
        imported = {
            n.module.split(".")[2]
            for n in ast.walk(ast.parse(path.read_text()))
            if isinstance(n, ast.ImportFrom) and n.module and n.module.startswith("wildsplat.splat.")
        }
        edges[name] = imported & set(modules)
    wildsplat_imports = {
        n.module
        for n in ast.walk(ast.parse(modules["core"].read_text()))
        if isinstance(n, ast.ImportFrom) and n.module and n.module.startswith("wildsplat")
    }
    assert wildsplat_imports == set()

    def reaches(start: str, goal: str, seen: set[str]) -> bool:
        return any(v == goal or (v not in seen and reaches(v, goal, seen | {v})) for v in edges[start])

    assert [m for m in modules if reaches(m, m, {m})] == []
