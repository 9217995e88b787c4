"""3DGS and 2DGS training on the CPU: L1 + D-SSIM (2DGS adds its normal-consistency and
depth-distortion losses), Adam with 3DGS's per-parameter learning rates (``adam.py``), adaptive
density control on 3DGS's schedule scaled to the iteration count (``strategy.py``), held-out
evaluation, checkpoints.

Over 400 lines: the trainer's loop, its views, checkpoints, held-out evaluation and outputs;
the schedule and densification are in ``strategy``, Adam in ``adam``.
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numba
import numpy as np
import torch
from tqdm import tqdm

from wildsplat.clean import budget_cloud
from wildsplat.errors import WildsplatError
from wildsplat.interrupt import deferred
from wildsplat.io.atomic import atomic_dir, atomic_file
from wildsplat.io.colmap import read_model
from wildsplat.io.ply import read_cloud
from wildsplat.metrics import psnr, ssim
from wildsplat.reconstruction import Reconstruction
from wildsplat.runfolder import RunFolder, open_run
from wildsplat.splat.adam import Adam
from wildsplat.splat.config import TrainConfig
from wildsplat.splat.core import RenderCamera, RenderInfo, SurfelRender
from wildsplat.splat.gsplat_backend import available as gsplat_available
from wildsplat.splat.gsplat_backend import gsplat
from wildsplat.splat.mesh import MeshConfig, extract_mesh, open3d
from wildsplat.splat.model import Gaussians
from wildsplat.splat.render import render
from wildsplat.splat.ssim import ssim_loss
from wildsplat.splat.strategy import DensifyStats, densify, reset_opacity, scaled, schedule
from wildsplat.splat.surfel import normal_consistency, render_surfels

log = logging.getLogger(__name__)

CURVE_EVERY = 10
"""Iterations per entry of the training curve (``Trainer.curve``)."""


@dataclass
class View:
    name: str
    camera: RenderCamera
    image: torch.Tensor
    """``(H, W, 3)`` float in [0, 1]."""


def view_camera(rec: Reconstruction, image_id: int, width: int, height: int) -> RenderCamera:
    """The rendering camera of an image of ``rec``, its intrinsics scaled to ``width x height``."""
    im = rec.images[image_id]
    cam = rec.cameras[im.camera_id]
    (fx, fy), (cx, cy) = cam.focal, cam.principal_point
    sx, sy = width / cam.width, height / cam.height
    f32 = torch.float32
    return RenderCamera(
        torch.tensor(im.R, dtype=f32), torch.tensor(im.tvec, dtype=f32), fx * sx, fy * sy, cx * sx, cy * sy, width, height
    )


def load_views(run_dir: Path, resolution: int, background: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> list[View]:
    """Undistorted cameras (sparse/0) and images (images/) of an exported run folder. A run with
    object masks (masks/) trains on the masked photos: outside its mask a photo shows
    ``background``, which the splats render behind themselves, so the cleaned cloud (the object
    only) is all the model has to explain (a turntable's background does not turn with it)."""
    folder = RunFolder(run_dir)
    sparse, images = folder.sparse, folder.images
    if not (sparse / "images.bin").exists() and not (sparse / "images.txt").exists():
        raise WildsplatError(f"{run_dir} has no cameras (sparse/0): run 'wildsplat run' or 'wildsplat sfm' first")
    rec = read_model(sparse)
    for cam in rec.cameras.values():
        if cam.has_distortion or cam.model not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise WildsplatError(
                f"camera {cam.id} is {cam.model} with lens distortion; splats train on undistorted cameras: "
                "run 'wildsplat export' on the run folder first"
            )
    views = []
    for iid in sorted(rec.images, key=lambda i: rec.images[i].name):
        im = rec.images[iid]
        bgr = cv2.imread(str(images / im.name), cv2.IMREAD_COLOR)
        if bgr is None:
            raise WildsplatError(f"{images / im.name} is missing or not an image: run 'wildsplat export {run_dir}'")
        h, w = bgr.shape[:2]
        scale = 1.0 if resolution <= 0 else min(1.0, resolution / max(w, h))
        if scale < 1.0:
            w, h = round(w * scale), round(h * scale)
            bgr = cv2.resize(bgr, (w, h), interpolation=cv2.INTER_AREA)
        rgb = torch.from_numpy(np.ascontiguousarray(bgr[:, :, ::-1])).float() / 255.0
        mask_path = folder.masks / f"{im.name}.png"
        if mask_path.exists():
            mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
            if mask is None:
                raise WildsplatError(f"{mask_path} is not an image: run 'wildsplat run' again")
            inside = torch.from_numpy(cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST) > 127)[..., None]
            rgb = torch.where(inside, rgb, torch.tensor(background, dtype=rgb.dtype))
        views.append(View(im.name, view_camera(rec, iid, w, h), rgb))
    return views


@dataclass
class TrainResult:
    gaussians: Gaussians
    metrics: dict[str, Any]
    timings: dict[str, float] = field(default_factory=dict)
    config: TrainConfig | None = None
    """The settings it trained with: a resumed run's are its checkpoint's."""


class Trainer:
    def __init__(self, views: list[View], gaussians: Gaussians, cfg: TrainConfig, extent: float) -> None:
        self.cfg = cfg
        self.device = resolve_device(cfg.device)
        views = [replace(v, image=v.image.to(self.device)) for v in views]  # the same tensors on the CPU
        held_out = [cfg.test_every > 0 and k % cfg.test_every == 0 for k in range(len(views))]
        self.test = [v for v, h in zip(views, held_out, strict=True) if h]
        self.train = [v for v, h in zip(views, held_out, strict=True) if not h]
        if not self.train:
            raise WildsplatError("no training views left after holding out every n-th image; lower --test-every")
        self.params = {k: v.detach().to(self.device).clone().requires_grad_(True) for k, v in gaussians.tensors().items()}
        self.adam = Adam(self.params)
        self.extent = extent
        self.iteration = 0
        self.sh_active = 0
        self.background = torch.tensor(cfg.background, dtype=torch.float32, device=self.device)
        self.stats = DensifyStats.zeros(len(self.params["means"]), self.device)
        self.rng = np.random.default_rng(cfg.seed)
        self.history: list[dict[str, float]] = []
        self.curve: list[tuple[int, float, float]] = []
        """Every ``CURVE_EVERY`` iterations: the iteration, the mean loss and the mean training-view PSNR
        of the steps since the last entry (the report's training curves)."""
        self.curve_window: list[tuple[float, float]] = []
        """Loss and PSNR of the steps since the last curve entry (in the checkpoint: a resumed run
        draws the same curve)."""

    def gaussians(self) -> Gaussians:
        return Gaussians.from_tensors({k: v.detach().cpu() for k, v in self.params.items()})

    def render(self, cam: RenderCamera, sh_degree: int | None = None) -> tuple[torch.Tensor, RenderInfo, SurfelRender | None]:
        """Image, what densification needs, and for 2DGS the depth, normal and distortion maps."""
        p = self.params
        degree = self.sh_active if sh_degree is None else sh_degree
        sh = torch.cat([p["sh_dc"], p["sh_rest"]], 1)
        info = RenderInfo()
        args = (cam, p["means"], p["log_scales"], p["quats"], p["logit_opacities"], sh, degree, self.background, info)
        if self.cfg.model == "2dgs":
            surf = render_surfels(*args)
            return surf.image, info, surf
        image, _ = render(*args)
        return image, info, None

    @torch.no_grad()
    def render_rgbd(self, cam: RenderCamera) -> tuple[np.ndarray, np.ndarray]:
        """Colour (uint8) and median depth (2DGS's choice for meshing bounded scenes; 0 where the
        transmittance never falls below 1/2) of a surfel model."""
        image, _, surf = self.render(cam, self.sh_active)
        assert surf is not None, "depth maps need surfels"
        rgb = (image.clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8)
        return rgb, surf.median_depth.cpu().numpy().astype(np.float32)

    def lrs(self) -> dict[str, float]:
        c = self.cfg
        t = min(self.iteration / max(c.iterations, 1), 1.0)
        lr_means = math.exp((1 - t) * math.log(c.lr_means) + t * math.log(c.lr_means_final)) * self.extent
        return {
            "means": lr_means,
            "log_scales": c.lr_scales,
            "quats": c.lr_quats,
            "logit_opacities": c.lr_opacity,
            "sh_dc": c.lr_sh_dc,
            "sh_rest": c.lr_sh_rest,
        }

    def step(self) -> dict[str, float]:
        cfg = self.cfg
        self.iteration += 1
        if self.iteration % scaled(cfg, cfg.sh_up_every) == 0:
            self.sh_active = min(self.sh_active + 1, cfg.sh_degree)
        view = self.train[int(self.rng.integers(len(self.train)))]
        image, info, surf = self.render(view.camera)
        l1 = (image - view.image).abs().mean()
        loss = (1 - cfg.lambda_dssim) * l1 + cfg.lambda_dssim * (1 - ssim_loss(image, view.image))
        if surf is not None:
            if self.iteration > scaled(cfg, cfg.normal_from):
                loss = loss + cfg.lambda_normal * normal_consistency(view.camera, surf)
            if self.iteration > scaled(cfg, cfg.distortion_from):
                loss = loss + cfg.lambda_distortion * surf.distortion.mean()
        for v in self.params.values():
            v.grad = None
        loss.backward()
        radii, screen_grad = torch.from_numpy(info.radii).to(self.device), torch.from_numpy(info.screen_grad()).to(self.device)
        self.stats.add(radii, screen_grad, view.camera.width, view.camera.height)
        self.adam.step(self.params, self.lrs())
        grow, prune_big, reset = schedule(cfg, self.iteration)
        if grow:
            densify(self.params, self.adam, self.stats, cfg, self.extent, prune_big)
        if reset:
            reset_opacity(self.params, self.adam)
        return {"loss": float(loss.detach()), "psnr": psnr(image.detach().cpu().numpy(), view.image.cpu().numpy())}

    @torch.no_grad()
    def evaluate(self, out_dir: Path | None = None) -> dict[str, float]:
        views = self.test or self.train
        ps, ss = [], []
        for v in views:
            image, _, surf = self.render(v.camera, self.sh_active)
            img = image.clamp(0, 1).cpu().numpy()
            ref = v.image.cpu().numpy()
            ps.append(psnr(img, ref))
            ss.append(ssim(img, ref))
            if out_dir is not None:
                panels = [ref, img]
                if surf is not None:  # the camera-frame normals, mapped to colours as 2DGS shows them
                    normal, alpha = surf.normal.clamp(-1, 1).cpu().numpy(), surf.alpha.cpu().numpy()
                    panels.append((normal * -0.5 + 0.5) * alpha[..., None])
                side = (np.concatenate(panels, 1) * 255).round().astype(np.uint8)
                out_dir.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(out_dir / f"{Path(v.name).stem}.png"), side[:, :, ::-1])
        return {"psnr": float(np.mean(ps)), "ssim": float(np.mean(ss)), "views": len(views), "held_out": bool(self.test)}

    def state(self) -> dict[str, Any]:
        return {
            "params": {k: v.detach() for k, v in self.params.items()},
            "m": self.adam.m,
            "v": self.adam.v,
            "adam_step": self.adam.step_count,
            "iteration": self.iteration,
            "sh_active": self.sh_active,
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "history": self.history,
            "curve": self.curve,
            "curve_window": self.curve_window,
            "densify_stats": asdict(self.stats),
            "config": asdict(self.cfg),
        }

    def load_state(self, state: dict[str, Any]) -> None:
        self.params = {k: v.to(self.device).clone().requires_grad_(True) for k, v in state["params"].items()}
        self.adam.m = {k: v.to(self.device) for k, v in state["m"].items()}
        self.adam.v = {k: v.to(self.device) for k, v in state["v"].items()}
        self.adam.step_count = state["adam_step"]
        self.iteration, self.sh_active = state["iteration"], state["sh_active"]
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        self.history = state["history"]
        self.curve = state.get("curve", [])  # checkpoints from before the curve have none
        self.curve_window = state.get("curve_window", [])
        # Mid-interval statistics too: a resumed run densifies exactly as an uninterrupted one.
        self.stats = DensifyStats(**{name: value.to(self.device) for name, value in state["densify_stats"].items()})


@torch.no_grad()
def render_orbit(trainer: Trainer, views: list[View], path: Path, frames: int = 48) -> None:
    """A GIF along the capture path: rotations slerped and centres interpolated between
    consecutive cameras (by name), closed into a loop."""
    from PIL import Image as PILImage
    from scipy.spatial.transform import Rotation, Slerp

    cams = [v.camera for v in views]
    Rs = Rotation.from_matrix(np.stack([c.R.numpy() for c in cams]).astype(np.float64))
    centers = np.stack([c.center.numpy() for c in cams]).astype(np.float64)
    keys = np.arange(len(cams) + 1)
    slerp = Slerp(keys, Rotation.concatenate([Rs, Rs[:1]]))
    loop = np.concatenate([centers, centers[:1]])
    images = []
    ref = cams[0]
    for s in np.linspace(0, len(cams), frames, endpoint=False):
        k, f = int(s), s - int(s)
        R = slerp([s]).as_matrix()[0]
        center = (1 - f) * loop[k] + f * loop[k + 1]
        cam = RenderCamera(
            torch.tensor(R, dtype=torch.float32),
            torch.tensor(-R @ center, dtype=torch.float32),
            ref.fx,
            ref.fy,
            ref.cx,
            ref.cy,
            ref.width,
            ref.height,
        )
        image, _, _ = trainer.render(cam)
        images.append(PILImage.fromarray((image.clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8)))
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=80, loop=0)


def estimate_training_memory(num_gaussians: int, width: int, height: int, sh_degree: int, model: str = "3dgs") -> int:
    """Bytes a training step needs at most, roughly: parameters with gradients and both Adam
    moments, the projection's per-Gaussian scratch, and the rasterizer's per-entry buffers (about
    8 tiles per Gaussian); 2DGS has twice the per-entry gradients and three times the channels."""
    per = 4 * (3 + 3 + 4 + 1 + 3 * (sh_degree + 1) ** 2)
    if model == "2dgs":
        return int(num_gaussians * (per * 4 + 4 * 200 + 8 * 80) + width * height * 9 * 4 * 40)
    return int(num_gaussians * (per * 4 + 4 * 120 + 8 * 44) + width * height * 3 * 4 * 40)


def resolve_device(name: str) -> torch.device:
    if name == "cpu" or (name == "auto" and not gsplat_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise WildsplatError("--device cuda: PyTorch sees no CUDA device here (it is the CPU build, or no GPU)")
    gsplat()  # one-line error when it is missing
    return torch.device("cuda")


def scene_extent(views: list[View]) -> float:
    """The scene scale 3DGS uses: 1.1 times the largest camera distance from the cameras' mean."""
    centers = torch.stack([v.camera.center for v in views])
    return max(1.1 * float((centers - centers.mean(0)).norm(dim=1).max()), 1e-6)


def train(
    run_dir: Path, cfg: TrainConfig = TrainConfig(), resume: bool = False, progress: bool = True, mesh: MeshConfig | None = None
) -> TrainResult:
    """Train Gaussians on an exported run folder; writes ``splats/`` and returns the metrics.
    ``resume``: continue the run in ``splats/checkpoint.pt`` with its own settings (only
    ``threads`` and ``device`` come from ``cfg``). ``mesh`` (2DGS only): also fuse the rendered
    depths into ``splats/mesh.ply``. A checkpoint is written every ``cfg.checkpoint_every_s``
    seconds and when the training is interrupted."""
    with open_run(run_dir, existing=True) as run, run.writing(run.splats):
        checkpoint = run.splats / "checkpoint.pt"
        state = _load_checkpoint(checkpoint, cfg) if resume else None
        if state is not None:
            cfg = replace(_config_of(state), threads=cfg.threads, device=cfg.device)
        return _train(run_dir, cfg, state, progress, mesh)


def _load_checkpoint(path: Path, cfg: TrainConfig) -> dict[str, Any]:
    if not path.exists():
        raise WildsplatError(f"nothing to resume: {path} does not exist")
    state: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=False)
    if state["config"]["model"] != cfg.model:
        raise WildsplatError(
            f"{path} holds a {state['config']['model']} model, not {cfg.model}: "
            f"train with --model {state['config']['model']}, or without --resume"
        )
    return state


def _config_of(state: dict[str, Any]) -> TrainConfig:
    saved = dict(state["config"])
    saved["background"] = tuple(saved["background"])
    return TrainConfig(**saved)


def _train(run_dir: Path, cfg: TrainConfig, state: dict[str, Any] | None, progress: bool, mesh: MeshConfig | None) -> TrainResult:
    if mesh is not None:
        if cfg.model != "2dgs":
            raise WildsplatError("mesh extraction fuses surfel depths: it needs --model 2dgs")
        open3d()  # fail before training, not after
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
        numba.set_num_threads(min(cfg.threads, numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]
    torch.manual_seed(cfg.seed)
    folder = RunFolder(run_dir)
    out, cloud_path = folder.splats, folder.ply
    if not cloud_path.exists():
        raise WildsplatError(f"{run_dir} has no points3D.ply: run 'wildsplat run' or 'wildsplat sfm' first")
    t0 = time.perf_counter()
    views = load_views(run_dir, cfg.resolution, cfg.background)
    cloud = read_cloud(cloud_path)
    w, h = views[0].camera.width, views[0].camera.height
    need = estimate_training_memory(cfg.max_gaussians, w, h, cfg.sh_degree, cfg.model)
    available = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    if need > 0.8 * available:
        raise WildsplatError(
            f"--max-gaussians {cfg.max_gaussians} at {w}x{h} needs about {need / 2**30:.1f} GiB, more than 80% of this "
            f"machine's {available / 2**30:.1f} GiB: lower --max-gaussians or --resolution"
        )
    init = budget_cloud(cloud, cfg.init_gaussians)
    extent = scene_extent(views)
    gaussians = Gaussians.from_points(init.xyz, init.rgb, cfg.sh_degree, surfels=cfg.model == "2dgs", seed=cfg.seed)
    trainer = Trainer(views, gaussians, cfg, extent)
    checkpoint = out / "checkpoint.pt"
    if state is not None:
        trainer.load_state(state)
        log.info("resuming at iteration %d of %d", trainer.iteration, cfg.iterations)
    timings = {"load": time.perf_counter() - t0}
    eval_at = {round(cfg.iterations * (k + 1) / (cfg.evaluations + 1)) for k in range(cfg.evaluations)}
    t0 = saved_at = time.perf_counter()
    with tqdm(total=cfg.iterations, initial=trainer.iteration, desc="train", disable=not progress) as bar:
        try:
            while trainer.iteration < cfg.iterations:
                t_step = time.perf_counter()
                with deferred():  # an interrupt waits for the step to finish: the checkpoint is then whole
                    stats = trainer.step()
                    trainer.curve_window.append((stats["loss"], stats["psnr"]))
                    if trainer.iteration % CURVE_EVERY == 0 or trainer.iteration == cfg.iterations:
                        loss, psnr = np.mean(trainer.curve_window, axis=0)
                        trainer.curve.append((trainer.iteration, float(loss), float(psnr)))
                        trainer.curve_window = []
                    if trainer.iteration in eval_at:
                        trainer.history.append({"iteration": trainer.iteration, **trainer.evaluate()})
                if trainer.iteration % 10 == 0 or trainer.iteration == cfg.iterations:
                    bar.set_postfix(
                        loss=f"{stats['loss']:.4f}",
                        psnr=f"{stats['psnr']:.2f}",
                        n=len(trainer.params["means"]),
                        s_it=f"{time.perf_counter() - t_step:.2f}",
                    )
                bar.update(1)
                if trainer.iteration in eval_at or time.perf_counter() - saved_at > cfg.checkpoint_every_s:
                    _save(checkpoint, trainer.state())
                    saved_at = time.perf_counter()
        except KeyboardInterrupt:
            _save(checkpoint, trainer.state())
            log.info("interrupted at iteration %d: saved %s; continue with --resume", trainer.iteration, checkpoint)
            raise
    timings["train"] = time.perf_counter() - t0
    with deferred():
        with atomic_dir(out / "renders") as renders:
            final = trainer.evaluate(renders)
        # A resumed run that had nothing left to do evaluates again; keep one entry per iteration.
        trainer.history = [h for h in trainer.history if h["iteration"] != trainer.iteration]
        trainer.history.append({"iteration": trainer.iteration, **final})
        gaussians = trainer.gaussians()
        gaussians.write_ply(out / "point_cloud.ply")
        _save(checkpoint, trainer.state())
        t0 = time.perf_counter()
        render_orbit(trainer, trainer.train, out / "orbit.gif")
        timings["orbit"] = time.perf_counter() - t0
    metrics = {
        "model": cfg.model,
        "test": final,
        "history": trainer.history,
        "curve": trainer.curve,
        "gaussians": len(gaussians),
        "iterations": trainer.iteration,
        "resolution": [w, h],
        "train_views": len(trainer.train),
        "test_views": len(trainer.test),
    }
    if mesh is not None:
        t0 = time.perf_counter()
        with deferred():
            surface = extract_mesh(trainer.render_rgbd, [v.camera for v in trainer.train], trainer.extent, mesh, progress)
            surface.write_ply(out / "mesh.ply")
        timings["mesh"] = time.perf_counter() - t0
        metrics["mesh"] = {"vertices": len(surface.vertices), "faces": len(surface.faces)}
    return TrainResult(gaussians, metrics, timings, cfg)


def _save(path: Path, state: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as tmp:
        torch.save(state, tmp)
