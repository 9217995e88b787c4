"""`--masks auto` on captures with known masks, and on one it must refuse, one process per run.

    .venv/bin/python benchmarks/bench_masks.py [--out /tmp/wildsplat-bench-masks]
        [--datasets synthetic ethiopian_head sceaux dtu24 fox]

Each dataset runs `wildsplat run DATA --method own --masks auto --until clean` (and, for
ethiopian_head, the same with its given masks, for the camera comparison). Printed: whether the
cameras' pose check found a turntable (and the masks came from the object's motion), the
images registered and the ATE against the reference (on all registered images, and on those
that the run with the given masks registered too), whether the cleaning's auto masks were drawn
or skipped (and why), their mean / lowest IoU with the true masks (brought to the exported
images through the run's own undistortion), and their time per image. A Markdown table.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from wildsplat.clean import read_masks
from wildsplat.export import ideal_camera, resampling_maps
from wildsplat.io.colmap import read_model
from wildsplat.io.reference import read_reference
from wildsplat.metrics import pose_metrics
from wildsplat.synthetic import SceneConfig, write_scene

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
WILDSPLAT = str(ROOT / ".venv" / "bin" / "wildsplat")


def inputs(name: str, out: Path) -> tuple[Path, list[str], Path | None, Path | None]:
    """Images, reference options, the true masks and the reference file of a dataset."""
    if name == "synthetic":
        scene = out / "synthetic-scene"
        if not (scene / "transforms.json").exists():
            write_scene(scene, SceneConfig(num_views=16), progress=False)
        return scene / "images", ["--reference", str(scene / "transforms.json")], scene / "masks", scene / "transforms.json"
    if name == "ethiopian_head":
        d = DATA / name
        ref = ["--reference", str(d / "poses_bounds.npy"), "--reference-images", str(d / "images"), "--reference-scale", "0.4"]
        return d / "images", ref, d / "masks", d / "poses_bounds.npy"
    if name == "dtu24":
        d = DATA / name
        ref = [
            "--reference",
            str(d / "cameras.npz"),
            "--reference-images",
            str(d / "image"),
            "--reference-crop",
            "200",
            "0",
            "--reference-scale",
            "0.32",
        ]
        return d / "image", ref, None, None
    if name == "fox":
        return DATA / name / "images", ["--reference", str(DATA / name / "transforms.json")], None, None
    return DATA / name / "images", [], None, None


def iou_with_truth(run: Path, truth: Path) -> list[float]:
    """IoU of each ``masks_auto/`` mask with the true mask undistorted as the run's export did."""
    cams = read_model(run / "cameras")
    maps = resampling_maps(cams, {cid: ideal_camera(c) for cid, c in cams.cameras.items()})
    sizes = {im.name: (cams.cameras[im.camera_id].width, cams.cameras[im.camera_id].height) for im in cams.images.values()}
    given, _ = read_masks(sizes, truth)
    out = []
    for im in cams.images.values():
        g = given[im.name]
        if im.camera_id in maps:
            g = cv2.remap(g.astype(np.uint8), *maps[im.camera_id], cv2.INTER_NEAREST) > 0
        m = cv2.imread(str(run / "masks_auto" / f"{im.name}.png"), cv2.IMREAD_GRAYSCALE) > 0
        out.append(float((m & g).sum() / (m | g).sum()))
    return out


def ate_on(run: Path, names: set[str], reference: Path) -> float:
    rec = read_model(run / "cameras")
    rec = rec.without_images([n for n in rec.image_by_name() if n not in names])
    image_dir = None if reference.suffix == ".json" else reference.parent / "images"
    return pose_metrics(rec, read_reference(reference, image_dir)).ate_rmse_pct


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path("/tmp/wildsplat-bench-masks"))
    ap.add_argument("--datasets", nargs="+", default=["synthetic", "ethiopian_head", "sceaux", "dtu24"])
    args = ap.parse_args()
    rows = []
    for name in args.datasets:
        images, ref, truth, reference = inputs(name, args.out)
        run = args.out / name
        base = [WILDSPLAT, "run", str(images), "--method", "own", "--quiet", *ref]
        proc = subprocess.run([*base, "-o", str(run), "--masks", "auto", "--until", "clean"], capture_output=True, text=True)
        if proc.returncode != 0:
            rows.append(f"| {name} | failed: {proc.stderr.strip().splitlines()[-1]} | | | | |")
            continue
        s = json.loads((run / "summary.json").read_text())
        turntable = "yes" if (s.get("masks") or {}).get("source", "").startswith("auto: turntable") else "no"
        poses = s.get("metrics", {}).get("poses")
        cameras = f"{s['counts']['images_registered']}/{s['counts']['images_used']}"
        if poses:
            cameras += f", ATE {poses['ate_rmse_pct']:.3f}%"
        if name == "ethiopian_head" and truth is not None and reference is not None:
            given = args.out / f"{name}-given-masks"
            given_masks = ["--masks", str(truth), "--until", "cameras"]
            subprocess.run([*base, "-o", str(given), *given_masks], capture_output=True, check=True)
            g = json.loads((given / "summary.json").read_text())
            common = set(read_model(given / "cameras").image_by_name()) & set(read_model(run / "cameras").image_by_name())
            cameras += (
                f"; given masks: {g['counts']['images_registered']}/{g['counts']['images_used']}, ATE "
                f"{g['metrics']['poses']['ate_rmse_pct']:.3f}%; on the {len(common)} both registered: "
                f"{ate_on(run, common, reference):.3f}% vs {ate_on(given, common, reference):.3f}%"
            )
        auto = s["clean"].get("auto_masks") or {}
        if auto.get("skipped"):
            drawn, iou, per_image = auto["skipped"], "", ""
        else:
            drawn = f"drawn, {auto['object_points']} object points, plane {'found' if auto['plane'] else 'none'}"
            ious = iou_with_truth(run, truth) if truth is not None else []
            iou = f"{np.mean(ious):.3f} / {np.min(ious):.3f}" if ious else "no true masks"
            per_image = f"{sum(auto['timings'].values()) / s['counts']['images_registered']:.2f} s"
        rows.append(f"| {name} | {turntable} | {cameras} | {drawn} | {iou} | {per_image} |")
        print(rows[-1], file=sys.stderr)
    print("| dataset | turntable | cameras (own SfM) | auto masks | IoU mean / lowest | time per image |")
    print("|---|---|---|---|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
