"""CPU splatting: step time against a pure-PyTorch rasterizer, peak memory, and training quality.

    NUMBA_NUM_THREADS=1 taskset -c 0 .venv/bin/python benchmarks/bench_splat.py [--only step,memory,synthetic,dtu24]
        [--model 3dgs|2dgs] [--threads N]

step:      one training step (render + L1/D-SSIM loss + backward + Adam) at 512x384 with 100k
           Gaussians on the synthetic scene: ours, and the same step with PyTorch's projection and
           the pure-PyTorch tile rasterizer (autograd), in the same run.
memory:    peak resident memory of training steps with 300k Gaussians at 512x384 (a subprocess).
synthetic: the CPU preset on the synthetic scene (24 views, true cameras, every 8th held out),
           256x192, 3,000 iterations.
dtu24:     the CPU preset on dtu24 with its ground-truth cameras; the initial cloud is our own SfM's
           sparse cloud, Sim(3)-aligned to the ground-truth frame.

``--threads N`` (default 1) gives numba and PyTorch N threads (run it without the taskset and with
NUMBA_NUM_THREADS unset or at least N): the step on N cores.

With ``--model 2dgs`` the same for surfels (the step without the PyTorch baseline: a pure-PyTorch
surfel rasterizer, tests/surfel_reference.py, is brute force and only fits tiny scenes), and on
the synthetic scene the depth error of the held-out views against the true depth maps and the
Chamfer distance of the TSDF mesh and of the surfel centres to the true object surface.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numba
import numpy as np
import torch

import wildsplat  # noqa: F401 -- import order: cv2 before pycolmap
from wildsplat.io.colmap import write_model
from wildsplat.io.ply import write_cloud
from wildsplat.io.reference import read_reference, sorted_image_names
from wildsplat.metrics import align_reconstruction, chamfer
from wildsplat.reconstruction import DenseCloud
from wildsplat.runfolder import open_run
from wildsplat.splat.config import PRESETS, TrainConfig
from wildsplat.splat.mesh import MeshConfig, extract_mesh
from wildsplat.splat.model import Gaussians
from wildsplat.splat.render import project_torch
from wildsplat.splat.ssim import ssim_torch
from wildsplat.splat.torch_raster import rasterize_torch
from wildsplat.splat.train import (
    Trainer,
    View,
    load_views,
    scene_extent,
    train,
    view_camera,
)
from wildsplat.synthetic import SceneConfig, SyntheticScene, noisy_dense_cloud, write_training_run

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def synthetic_trainer(n: int, model: str = "3dgs") -> Trainer:
    scene = SyntheticScene(SceneConfig(num_views=8))
    cloud, _ = noisy_dense_cloud(scene, num_surface=n * 2 // 3, num_background=n - n * 2 // 3, floater_fraction=0.0, noise=0.0)
    gaussians = Gaussians.from_points(cloud.xyz[:n], np.full((n, 3), 128, np.uint8), 3, surfels=model == "2dgs")
    rec = scene.reconstruction
    views = [
        View(rec.images[i].name, view_camera(rec, i, 512, 384), torch.from_numpy(scene.render(i)[0]).float() / 255)
        for i in sorted(rec.images)
    ]
    # The 2DGS losses on from the first step: the step measured is the full one.
    cfg = TrainConfig(model=model, densify_from=10**9, normal_from=0, distortion_from=0)  # type: ignore[arg-type]
    trainer = Trainer(views, gaussians, cfg, 5.0)
    trainer.sh_active = 3
    return trainer


def torch_step(trainer: Trainer) -> None:
    """The same step with autograd through PyTorch projection and the PyTorch rasterizer."""
    p, view = trainer.params, trainer.train[0]
    sh = torch.cat([p["sh_dc"], p["sh_rest"]], 1)
    proj = project_torch(view.camera, p["means"], p["log_scales"], p["quats"], p["logit_opacities"], sh, 3)
    image = rasterize_torch(proj, view.camera.width, view.camera.height, trainer.background)
    lam = trainer.cfg.lambda_dssim
    loss = (1 - lam) * (image - view.image).abs().mean() + lam * (1 - ssim_torch(image, view.image))
    for v in p.values():
        v.grad = None
    loss.backward()
    trainer.adam.step(p, trainer.lrs())


def bench_step(model: str, threads: int) -> None:
    trainer = synthetic_trainer(100_000, model)
    for _ in range(2):
        trainer.step()  # compile / warm caches
    ours = []
    for _ in range(10):
        t0 = time.perf_counter()
        trainer.step()
        ours.append(time.perf_counter() - t0)
    if model == "2dgs":
        print(
            f"| 2DGS step (with normal and distortion losses), 512x384, 100k surfels, {threads} thread(s) | ours "
            f"{float(np.median(ours)):.3f} s (median of 10) |",
            flush=True,
        )
        return
    ref = []
    for _ in range(2):
        t0 = time.perf_counter()
        torch_step(trainer)
        ref.append(time.perf_counter() - t0)
    a, b = float(np.median(ours)), float(np.median(ref))
    print(
        f"| step, 512x384, 100k Gaussians, {threads} thread(s) | ours {a:.3f} s (median of 10) | PyTorch autograd {b:.2f} s "
        f"(median of 2) | ratio {b / a:.1f}x |",
        flush=True,
    )


def bench_memory_child(model: str) -> None:
    torch.set_num_threads(1)
    trainer = synthetic_trainer(300_000, model)
    for _ in range(3):
        trainer.step()
    # VmHWM, not ru_maxrss: Linux keeps ru_maxrss across exec, so it would count the parent.
    status = Path("/proc/self/status").read_text().splitlines()
    hwm = next(int(line.split()[1]) for line in status if line.startswith("VmHWM"))
    print(json.dumps({"maxrss_kb": hwm, "gaussians": len(trainer.params["means"])}))


def bench_memory(model: str) -> None:
    out = subprocess.run(
        [sys.executable, __file__, "--memory-child", "--model", model], capture_output=True, text=True, check=True
    )
    stats = json.loads(out.stdout.strip().splitlines()[-1])
    print(
        f"| {model} peak memory, 3 steps with {stats['gaussians']} at 512x384 | {stats['maxrss_kb'] / 2**20:.2f} GiB |",
        flush=True,
    )


def bench_train(name: str, run: Path, model: str, scene: SyntheticScene | None = None) -> None:
    cfg = replace(PRESETS["cpu"], model=model, threads=1)
    t0 = time.perf_counter()
    result = train(run, cfg, progress=False)
    dt = time.perf_counter() - t0
    m = result.metrics
    hist = ", ".join(f"{h['iteration']}: {h['psnr']:.2f}" for h in m["history"])
    cells = [
        f"{name}, {model}",
        "x".join(map(str, m["resolution"])),
        str(m["iterations"]),
        str(m["gaussians"]),
        f"{m['train_views']} / {m['test_views']}",
        f"{m['test']['psnr']:.2f} dB",
        f"{m['test']['ssim']:.4f}",
        f"{dt / 60:.1f} min",
        hist,
    ]
    print("| " + " | ".join(cells) + " |", flush=True)
    if model == "2dgs" and scene is not None:
        surfel_geometry(run, result.gaussians, cfg, scene)


@torch.no_grad()
def surfel_geometry(run: Path, gaussians: Gaussians, cfg: TrainConfig, scene: SyntheticScene) -> None:
    """Held-out depth error against the true depth maps, and Chamfer distances (mesh, surfel
    centres) to the true object surface, both restricted to the object's bounding box."""
    views = load_views(run, cfg.resolution)
    trainer = Trainer(views, gaussians, cfg, 1.0)
    trainer.sh_active = cfg.sh_degree
    w, h = views[0].camera.width, views[0].camera.height
    s = w / scene.config.width
    small = SyntheticScene(replace(scene.config, width=w, height=h, focal=scene.config.focal * s))
    names = {im.name: iid for iid, im in small.reconstruction.images.items()}
    rel, absolute, covered = [], [], []
    for v in trainer.test:
        _, _, surf = trainer.render(v.camera)
        assert surf is not None
        true = small.render(names[v.name])[1]
        ok = true > 0
        seen = ok & (surf.alpha.numpy() > 0.5)
        err = np.abs(surf.depth.numpy() - true)[seen]
        rel.append(np.median(err / true[seen]))
        absolute.append(np.mean(err))
        covered.append(seen.sum() / ok.sum())
    c = scene.config
    lo = np.array([-c.box_size / 2, -c.box_size / 2, 0.0]) - 0.05
    hi = np.array([c.box_size / 2, c.box_size / 2, c.box_size + 1.6 * c.sphere_radius]) + 0.05
    truth = scene.sample_surface(200_000)
    t0 = time.perf_counter()
    mesh = extract_mesh(trainer.render_rgbd, [v.camera for v in trainer.train], scene_extent(views), MeshConfig(), progress=False)
    t_mesh = time.perf_counter() - t0

    def crop(p: np.ndarray) -> np.ndarray:
        return p[np.all((p > lo) & (p < hi), axis=1)]

    # The floor below the object is not part of the true surface; points on it are left out.
    def object_only(p: np.ndarray) -> np.ndarray:
        p = crop(p)
        return p[p[:, 2] > 0.01]

    cm = chamfer(object_only(mesh.sample(200_000)), truth)
    cc = chamfer(object_only(gaussians.means.numpy()), truth)
    print(
        f"| 2DGS geometry, synthetic held-out views | depth error median {100 * np.median(rel):.2f}% of depth, "
        f"mean {np.mean(absolute):.4f} units, {100 * np.mean(covered):.1f}% of true pixels covered | "
        f"TSDF mesh ({len(mesh.faces)} triangles, {t_mesh:.1f} s) Chamfer {cm['chamfer']:.4f} (acc {cm['accuracy']:.4f}, "
        f"comp {cm['completeness']:.4f}) | surfel centres Chamfer {cc['chamfer']:.4f} (acc {cc['accuracy']:.4f}, "
        f"comp {cc['completeness']:.4f}) | units: box side {c.box_size} |",
        flush=True,
    )


def dtu_run(out: Path) -> Path:
    """dtu24 with its true cameras, and our SfM's points moved into their frame."""
    from wildsplat.sfm.own import OwnSfmConfig, run_own

    image_dir = DATA / "dtu24" / "image"
    ref = read_reference(DATA / "dtu24" / "cameras.npz", image_dir, (200.0, 0.0), 0.32)
    est = run_own(image_dir, sorted_image_names(image_dir), OwnSfmConfig(num_threads=1), progress=False).reconstruction
    sim3, _ = align_reconstruction(est, ref)
    xyz = sim3.apply(est.points_xyz()).astype(np.float32)
    with open_run(out) as run, run.writing(run.images, run.sparse, run.ply):
        run.images.mkdir()
        for im in ref.images.values():
            shutil.copy(image_dir / im.name, run.images / im.name)
        write_model(ref, run.sparse)
        write_cloud(run.ply, DenseCloud(xyz, est.points_rgb()))
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--only", default="step,memory,synthetic,dtu24")
    parser.add_argument("--model", default="3dgs", choices=["3dgs", "2dgs"])
    parser.add_argument("--memory-child", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if args.memory_child:
        bench_memory_child(args.model)
        return
    only = args.only.split(",")
    torch.set_num_threads(args.threads)
    numba.set_num_threads(args.threads)
    if "step" in only:
        bench_step(args.model, args.threads)
    if "memory" in only:
        bench_memory(args.model)
    print("| scene | resolution | iterations | Gaussians | train / test views | test PSNR | test SSIM | time | PSNR history |")
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        if "synthetic" in only:
            run = Path(tmp) / "synthetic"
            scene = write_training_run(run, SceneConfig(num_views=24), num_points=200_000)
            bench_train("synthetic, true cameras", run, args.model, scene)
        if "dtu24" in only and (DATA / "dtu24").is_dir():
            bench_train("dtu24, true cameras", dtu_run(Path(tmp) / "dtu24"), args.model)


if __name__ == "__main__":
    main()
