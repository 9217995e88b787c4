"""The report a person reads: ``report.md`` and a self-contained ``report.html`` with plots."""

from __future__ import annotations

import base64
import html
import io
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from wildsplat.clean import removal_table
from wildsplat.errors import WildsplatError
from wildsplat.io.atomic import atomic_file, write_text
from wildsplat.metrics import align_reconstruction
from wildsplat.reconstruction import Reconstruction

Table = tuple[str, list[str], list[list[str]]]  # title, header, rows

log = logging.getLogger(__name__)


def _fmt(v: Any, digits: int = 3) -> str:
    if isinstance(v, float):
        return f"{v:.{digits}f}" if abs(v) >= 1e-3 or v == 0 else f"{v:.2e}"
    return str(v)


def plot_trajectory(est: Reconstruction, ref: Reconstruction, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sim, names = align_reconstruction(est, ref)
    e, r = est.image_by_name(), ref.image_by_name()
    C_est = sim.apply(np.stack([e[n].center for n in names]))
    C_ref = np.stack([r[n].center for n in names])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    for ax, (i, j), title in zip(axes, [(0, 1), (0, 2)], ["top view (x, y)", "side view (x, z)"], strict=True):
        ax.plot(C_ref[:, i], C_ref[:, j], "o", color="tab:green", label="reference", ms=7, mfc="none")
        ax.plot(C_est[:, i], C_est[:, j], "x", color="tab:red", label="estimated (Sim(3)-aligned)")
        for a, b in zip(C_ref, C_est, strict=True):
            ax.plot([a[i], b[i]], [a[j], b[j]], "-", color="gray", lw=0.8)
        ax.set_title(title)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def plot_reprojection(errors: np.ndarray, path: Path, max_px: float = 4.0) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.hist(np.minimum(errors, max_px), bins=40, range=(0, max_px), color="tab:blue")
    ax.set_xlabel(f"reprojection error (px, values above {max_px:g} in the last bin)")
    ax.set_ylabel("observations")
    ax.set_title(f"{len(errors)} observations, mean {errors.mean():.3f} px, median {np.median(errors):.3f} px")
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def plot_training(train: dict[str, Any], path: Path) -> None:
    """Loss and PSNR over the iterations: the training views' curve and the held-out evaluations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curve = np.asarray(train["curve"], np.float64)
    fig, (ax_loss, ax_psnr) = plt.subplots(1, 2, figsize=(10, 3.5))
    ax_loss.semilogy(curve[:, 0], curve[:, 1], color="tab:blue")
    ax_loss.set_xlabel("iteration")
    ax_loss.set_title("training loss (L1 + D-SSIM)")
    ax_psnr.plot(curve[:, 0], curve[:, 2], color="tab:blue", lw=1, label="training views")
    split = "held-out views" if train["test"]["held_out"] else "all views (none held out)"
    history = train["history"]
    ax_psnr.plot([h["iteration"] for h in history], [h["psnr"] for h in history], "o-", color="tab:red", label=split)
    ax_psnr.set_xlabel("iteration")
    ax_psnr.set_ylabel("PSNR (dB)")
    ax_psnr.legend(loc="best", fontsize=8)
    for ax in (ax_loss, ax_psnr):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def plot_masks(images: Path, masks: Path, path: Path, shown: int = 4, height: int = 192) -> bool:
    """A strip of up to ``shown`` photos with what their masks leave out darkened; False when
    there is none to show."""
    import cv2

    files = sorted(masks.glob("*.png"))
    picked = files[:: max(len(files) // shown, 1)][:shown]
    tiles = []
    for f in picked:
        photo = cv2.imread(str(images / f.stem), cv2.IMREAD_COLOR)
        mask = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if photo is None or mask is None or photo.shape[:2] != mask.shape:
            continue
        photo[mask == 0] //= 4
        tiles.append(cv2.resize(photo, (round(height * photo.shape[1] / photo.shape[0]), height), interpolation=cv2.INTER_AREA))
    if not tiles:
        return False
    with atomic_file(path) as tmp:
        tmp.write_bytes(cv2.imencode(".png", np.concatenate(tiles, axis=1))[1].tobytes())
    return True


def input_gallery(root: Path, summary: dict[str, Any], est: Reconstruction, long_side: int = 84) -> str:
    """Every working image as a thumbnail, marked registered, left out by the pose check, or not registered
    (with the solver's reason in its tooltip)."""
    from PIL import Image as PILImage

    ingest = root / "input" / "ingest.json"
    if not ingest.is_file():
        return ""
    ingested = json.loads(ingest.read_text())
    names = [im["name"] for im in ingested["images"]]
    registered = {im.name for im in est.images.values()}
    left_out = set((summary.get("cameras", {}).get("check") or {}).get("contradicted_images") or [])
    why = summary.get("unregistered_why") or {}
    cells = []
    for name in names:
        path = root / "input" / name
        if not path.is_file():
            continue
        with PILImage.open(path) as opened:
            im = opened.convert("RGB")
        im.thumbnail((long_side, long_side))
        buf = io.BytesIO()
        im.save(buf, format="JPEG", quality=80)
        mark, colour = (
            ("registered", "#2a2")
            if name in registered
            else ("left out by the pose check", "#e80")
            if name in left_out
            else ("not registered", "#d22")
        )
        title = f"{name}: {mark}" + (f": {why[name]}" if name in why and name not in left_out else "")
        cells.append(
            f"<figure style='margin:2px;border:3px solid {colour}' title='{html.escape(title)}'>"
            f"<img alt='{html.escape(name)}' src='data:image/jpeg;base64,{base64.b64encode(buf.getvalue()).decode()}'>"
            f"<figcaption style='font-size:10px;max-width:{long_side}px;overflow:hidden'>{html.escape(name)}"
            f"{'' if name in registered else ': ' + mark}</figcaption></figure>"
        )
    frames = " (frames picked from the video)" if Path(ingested["source"]).is_file() else ""
    return (
        f"<h2>What went in: {len(names)} images{frames}, {len(registered & set(names))} registered</h2>"
        "<div style='display:flex;flex-wrap:wrap'>" + "".join(cells) + "</div>"
    )


def summary_tables(summary: dict[str, Any]) -> list[Table]:
    tables: list[Table] = []
    counts = summary.get("counts", {})
    if counts:
        tables.append(("Counts", ["quantity", "value"], [[k.replace("_", " "), _fmt(v)] for k, v in counts.items()]))
    cameras = summary.get("cameras", {})
    if cameras.get("tried"):
        rows = [["kept", f"{cameras['method']}: {cameras['why']}"]]
        for t in cameras["tried"]:
            label = t["method"] + (" (features inside the masks)" if t.get("masked_features") else "")
            check = t["check"]
            if t["error"]:
                verdict = f"no model: {t['error']}"
            elif check is None:
                verdict = f"{t['registered']} images (not checked)"
            else:
                outcome = "passed" if check["passed"] else "FAILED" if check.get("judged", True) else "could not judge it"
                verdict = f"{t['registered']} images, pose check {outcome}: {check['reason']}"
            for a in t.get("agreement", []):
                verdict += (
                    f"; agrees with {a['other']} on {a['images_agreeing']} of {a['images_shared']} shared images "
                    f"(relative rotations {a['rotation_difference_deg_median']:.1f} deg apart, median)"
                )
                if a["disagreeing_won"] or a["disagreeing_lost"]:
                    verdict += (
                        f", the photos favour it on {len(a['disagreeing_won'])} of the other "
                        f"{len(a['disagreeing_won']) + len(a['disagreeing_lost'])}"
                    )
            rows.append([f"{label} ({t['seconds']:.0f} s)", verdict])
        tables.append(("Cameras: the methods tried and the pose check", ["method", "result"], rows))
    dense = summary.get("dense", {})
    if dense.get("failed"):
        rows = [["failed (the splats start from the sparse points)", dense["failed"]]]
        tables.append(("Dense cloud", ["quantity", "value"], rows))
    elif dense.get("counts"):
        rows = [["source", dense["source"]]] + [[k.replace("_", " "), _fmt(v)] for k, v in dense["counts"].items()]
        per_image = list(dense.get("images", {}).values())
        if per_image:
            rows.append(["pixels with a depth (mean over the images)", f"{np.mean([i['valid'] for i in per_image]):.1%}"])
            rows.append(["of those, agreed by enough other views (mean)", f"{np.mean([i['agreement'] for i in per_image]):.1%}"])
        rows += [[f"left out: {name}", why] for name, why in dense.get("dropped_images", {}).items()]
        tables.append(("Dense cloud", ["quantity", "value"], rows))
    hybrid = summary.get("hybrid")
    if hybrid:
        rows = [["fell back to the pointmap cloud", hybrid["fallback"] or "no"]]
        for name, t in hybrid["triangulations"].items():
            used = " (used)" if t.get("used") else " (for comparison)"
            rows.append(
                [
                    f"triangulator {name}{used}",
                    t["error"]
                    if "error" in t
                    else f"{t['points']} points seen by {t['images_observing']} of {t['images']} images, "
                    f"mean reprojection {_fmt(t['reprojection_px_mean'])} px",
                ]
            )
        if hybrid.get("stereo_agreement") is not None:
            # Where these poses sit on the fragility curve of docs/BENCHMARKS.md (dtu24, 10 views).
            rows.append(
                [
                    "stereo: depths that other views agree with (mean)",
                    f"{hybrid['stereo_agreement']:.1%} (falls back below {hybrid['min_agreement']:.0%}; dtu24, 10 views: "
                    "39% at the true poses, 10% with 0.1 deg of noise on them, 3% with 0.5 deg)",
                ]
            )
        icp = hybrid.get("icp")
        if icp:
            rows.append(
                [
                    "ICP of the pointmap cloud",
                    f"covers {icp['overlap']:.1%} of the stereo cloud, {icp['fitness']:.1%} "
                    f"of it matched, scale {icp['scale']:.4f}, {icp['rotation_deg']:.3f} deg",
                ]
            )
        tables.append(("Hybrid method", ["quantity", "value"], rows))
    clean = summary.get("clean", {}).get("counts")
    if clean:
        rows = [[stage, str(points), f"{removed:.2f}%"] for stage, points, removed in removal_table(clean)]
        tables.append(("Cleaning: points after each stage", ["stage", "points", "removed from raw"], rows))
    poses = summary.get("metrics", {}).get("poses")
    if poses:
        rows = [
            ["images matched to the reference", f"{poses['num_matched']} / {poses['num_reference']}"],
            ["ATE RMSE", f"{_fmt(poses['ate_rmse'], 5)} ({poses['ate_rmse_pct']:.3f}% of the trajectory diameter)"],
            [
                "ATE mean / max",
                f"{_fmt(poses['ate_mean'], 5)} / {_fmt(poses['ate_max'], 5)} "
                f"({poses['ate_mean_pct']:.3f}% / {poses['ate_max_pct']:.3f}%)",
            ],
            [
                "rotation error mean / median / max",
                f"{poses['rot_error_mean_deg']:.3f} / {poses['rot_error_median_deg']:.3f} / {poses['rot_error_max_deg']:.3f} deg",
            ],
            ["rotation error, constant offset removed", f"{poses['rot_error_offset_removed_mean_deg']:.3f} deg"],
            ["RRA@15 / RTA@15 / AUC@30", f"{poses['rra15']:.3f} / {poses['rta15']:.3f} / {poses['auc30']:.3f}"],
            ["trajectory diameter (reference units)", _fmt(poses["trajectory_diameter"])],
        ]
        tables.append(("Poses against the reference (after Sim(3) alignment)", ["metric", "value"], rows))
    reproj = summary.get("metrics", {}).get("reprojection")
    if reproj and reproj.get("count"):
        rows = [[k, _fmt(reproj[k])] for k in ("count", "mean", "median", "p90", "max")]
        tables.append(("Reprojection error (px)", ["statistic", "value"], rows))
    train = summary.get("train")
    if train:
        test = train["test"]
        split = "held-out" if test["held_out"] else "training (no view held out)"
        rows = [
            ["model", train["model"]],
            ["iterations", str(train["iterations"])],
            ["Gaussians", str(train["gaussians"])],
            ["resolution", "x".join(map(str, train["resolution"]))],
            ["train / test views", f"{train['train_views']} / {train['test_views']}"],
        ]
        for h in train["history"]:
            rows.append([f"PSNR / SSIM at {h['iteration']} ({split})", f"{h['psnr']:.2f} dB / {h['ssim']:.4f}"])
        tables.append(("Gaussian splats", ["quantity", "value"], rows))
    timings = summary.get("timings", {})
    if timings:
        tables.append(("Time per stage", ["stage", "seconds"], [[k, f"{v:.2f}"] for k, v in timings.items()]))
    return tables


def scene_section(root: Path) -> str:
    """The report's 3D view: viser's static client with the run's scene inside, loaded into a frame
    when asked (software WebGL would slow every opening of the report), with no server or network."""
    from wildsplat.view import REPORT_VIEW, scene_html

    try:
        page = scene_html(root, REPORT_VIEW)
    except WildsplatError as exc:
        log.info(f"report without its 3D view: {exc}")
        return f"<h2>3D view</h2><p>Not included: {html.escape(str(exc))}.</p>"
    # A JSON string inside <script>: only "</" and "<!--" could end or confuse the script element.
    literal = json.dumps(page).replace("</", "<\\/").replace("<!--", "<\\!--")
    return (
        "<h2>3D view</h2><p>The cameras with their photos, the clouds and the trained splats (the"
        f" {REPORT_VIEW.max_splats:,} most opaque; <code>wildsplat view</code> shows every one); drag to orbit, scroll"
        " to zoom. It opens looking through the first camera.</p>"
        "<button id='scene-open' type='button'>Open the 3D view</button>"
        "<iframe id='scene' title='3D view' hidden style='width:100%;height:600px;border:1px solid #ccc'></iframe>"
        f"<script>const SCENE = {literal};"
        "document.getElementById('scene-open').addEventListener('click', (e) => {"
        "const frame = document.getElementById('scene'); frame.hidden = false; frame.srcdoc = SCENE; e.target.remove();"
        "});</script>"
    )


def _markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def write_report(root: Path, summary: dict[str, Any], est: Reconstruction, ref: Reconstruction | None) -> Path:
    """Write ``report.md``, ``report.html`` and their plots under ``report/``; returns the HTML."""
    figdir = root / "report"
    figdir.mkdir(exist_ok=True)
    figures: list[tuple[str, Path]] = []
    if ref is not None and len(est.images) >= 3:
        plot_trajectory(est, ref, figdir / "trajectory.png")
        figures.append(("Camera centres, estimated vs reference", figdir / "trajectory.png"))
    errors = est.reprojection_errors()
    if len(errors):
        plot_reprojection(errors, figdir / "reprojection.png")
        figures.append(("Reprojection errors", figdir / "reprojection.png"))
    train = summary.get("train")
    if train and train.get("curve"):
        plot_training(train, figdir / "training.png")
        figures.append(("Training curves", figdir / "training.png"))
    depths = sorted((root / "dense" / "depth").glob("*.png"))
    shown = depths[:: max(len(depths) // 3, 1)][:3]
    figures += [(f"Depth map of {p.stem}: photo (left), inverse depth (right, black: none)", p) for p in shown]
    turntable = str((summary.get("masks") or {}).get("source", "")).startswith("auto")
    if turntable and plot_masks(root / "input", root / "input_masks", figdir / "motion_masks.png"):
        caption = "Turntable masks for the cameras (input_masks/): around the keypoints that turn"
        figures.append((caption, figdir / "motion_masks.png"))
    if (root / "masks_auto").is_dir() and plot_masks(root / "images", root / "masks_auto", figdir / "auto_masks.png"):
        figures.append(("Auto masks (masks_auto/): what they leave out is darkened", figdir / "auto_masks.png"))
    renders = sorted((root / "splats" / "renders").glob("*.png"))[:3]
    figures += [(f"Splats: {p.stem}, reference (left) and render (right)", p) for p in renders]
    title = f"wildsplat report: {summary.get('input', root.name)}"
    tables = summary_tables(summary)
    headline = []
    cameras = summary.get("cameras", {})
    if cameras.get("why"):
        headline.append(f"Cameras: {cameras['why']}.")
    if train:
        test = train["test"]
        split = f"held-out PSNR on {test['views']} views" if test["held_out"] else "PSNR on the training views"
        headline.append(
            f"Splats ({train['model']}, {train['gaussians']} Gaussians): {split} {test['psnr']:.2f} dB, SSIM {test['ssim']:.3f}."
        )
    poses = summary.get("metrics", {}).get("poses")
    if poses:
        headline.append(
            f"ATE RMSE {poses['ate_rmse_pct']:.3f}% of the trajectory diameter, "
            f"mean rotation error {poses['rot_error_mean_deg']:.3f} deg."
        )
    skipped = (summary.get("evaluation") or {}).get("skipped")
    if skipped:
        headline.append(f"No pose metrics against the reference: {skipped}.")
    if summary.get("unregistered"):
        headline.append("Unregistered images: " + ", ".join(summary["unregistered"]))
    check = summary.get("cameras", {}).get("check") or {}
    if check.get("passed") and check.get("contradicted_images"):
        headline.append(
            "Of these, left out by the pose check (most of their photo pairs contradict their poses): "
            + ", ".join(check["contradicted_images"])
        )

    warnings = [f"{stage}: {m}" for stage, messages in (summary.get("warnings") or {}).items() for m in messages]
    md = [f"# {title}", "", *headline, ""]
    if warnings:
        md += ["## Warnings", "", *[f"- {w}" for w in warnings], ""]
    for name, header, rows in tables:
        md += [f"## {name}", "", _markdown_table(header, rows), ""]
    for caption, path in figures:
        md += [f"## {caption}", "", f"![{caption}]({path.relative_to(root).as_posix()})", ""]
    md += ["The 3D view of the cameras, clouds and splats is in report.html; `wildsplat view` serves it live.", ""]
    write_text(root / "report.md", "\n".join(md))

    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
        "<style>body{font-family:sans-serif;max-width:960px;margin:2em auto}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    parts += [f"<p>{html.escape(h)}</p>" for h in headline]
    if warnings:
        parts.append("<h2>Warnings</h2><ul>" + "".join(f"<li>{html.escape(w)}</li>" for w in warnings) + "</ul>")
    parts.append(input_gallery(root, summary, est))
    parts.append(scene_section(root))
    for name, header, rows in tables:
        parts.append(f"<h2>{html.escape(name)}</h2><table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>")
        parts += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows]
        parts.append("</table>")
    for caption, path in figures:
        data = base64.b64encode(path.read_bytes()).decode()
        parts.append(f"<h2>{html.escape(caption)}</h2><img alt='{html.escape(caption)}' src='data:image/png;base64,{data}'>")
    parts.append("</body></html>")
    write_text(root / "report.html", "\n".join(parts))
    return root / "report.html"
