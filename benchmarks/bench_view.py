"""The viewer and the report in headless Chromium (software WebGL): how long they take to show something.

    .venv/bin/python benchmarks/bench_view.py RUN_DIR [RUN_DIR ...] [--splats 300000] [--first-splats N] [--shots DIR]

For each run folder: the size of report.html (rewritten first), the time until it has loaded offline
in Chromium, and the times until its 3D view has drawn and has settled (after its button is pressed;
settled: the splats' sorted order has been drawn). Then the first run folder's dense cloud (else its
splat start) becomes ``--splats`` untrained Gaussians in a copy (RUN_DIR-view-bench beside it), and
`wildsplat view` on it is timed: until it serves, and until the first frame is visible in Chromium
(5% of the page differs from viser's white background), with the time each screenshot took;
``--first-splats`` is how many the viewer sends before the rest (``ViewConfig.first_splats``).
Screenshots go to ``--shots``; ``--splats 0`` times the reports only.
"""

from __future__ import annotations

import argparse
import io
import shutil
import time
from pathlib import Path

import numpy as np
from PIL import Image
from playwright.sync_api import Locator, Page, sync_playwright

from wildsplat.io.ply import read_cloud
from wildsplat.pipeline import load_run_model, write_run_report
from wildsplat.runfolder import RunFolder, open_run
from wildsplat.splat.model import Gaussians
from wildsplat.view import ViewConfig, start_viewer, stop

ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update"]


def picture(target: Page | Locator) -> np.ndarray:
    """A screenshot of the page or element as an ``(H, W, 3)`` int16 array (differences go negative)."""
    return np.asarray(Image.open(io.BytesIO(target.screenshot(timeout=300_000))).convert("RGB")).astype(np.int16)


def drawn(page: Page, selector: str | None, t0: float, limit: float = 300.0, shots: list[float] | None = None) -> float:
    """Seconds from ``t0`` until 5% of the element (or page) differs from white (a masked object on
    viser's white background covers little more), counted where viser draws no controls. ``shots``
    gets the seconds each screenshot took (each one makes software WebGL draw a frame)."""
    target = page if selector is None else page.locator(selector)
    while time.perf_counter() - t0 < limit:
        start = time.perf_counter()
        shot = picture(target)
        if shots is not None:
            shots.append(time.perf_counter() - start)
        scene = shot[160:, :700]  # below viser's software-WebGL notice, left of its control panel
        if np.mean(np.abs(scene - 255).max(-1) > 24) > 0.05:
            return time.perf_counter() - t0
        page.wait_for_timeout(1_000)  # every screenshot makes software WebGL draw the splats again
    return float("nan")


def settled(page: Page, selector: str, t0: float, limit: float = 300.0) -> float:
    """Seconds from ``t0`` until two screenshots a second apart differ in under 0.5% of the pixels: the
    splats' sorted order has arrived from viser's worker and been drawn."""
    target = page.locator(selector)
    last = None
    while time.perf_counter() - t0 < limit:
        shot = picture(target)
        if last is not None and np.mean(np.abs(shot - last).max(-1) > 24) < 0.005:
            return time.perf_counter() - t0
        last = shot
        page.wait_for_timeout(1_000)
    return float("nan")


def splat_copy(run: Path, count: int) -> Path:
    """A copy of ``run`` whose splats are ``count`` untrained Gaussians from its densest cloud."""
    out = run.parent / f"{run.name}-view-bench"
    if out.exists():
        if not RunFolder(out).is_run_folder:
            raise SystemExit(f"{out} exists and is not a wildsplat run folder: not touching it")
        shutil.rmtree(out)
    shutil.copytree(run, out, ignore=shutil.ignore_patterns("splats", "report*"))
    cloud = read_cloud(out / "dense" / "points.ply" if (out / "dense" / "points.ply").is_file() else out / "points3D.ply")
    keep = np.random.default_rng(0).choice(len(cloud), min(count, len(cloud)), replace=False)
    with open_run(out, existing=True) as r, r.writing(r.splats):
        r.splats.mkdir()
        Gaussians.from_points(cloud.xyz[keep], cloud.rgb[keep], degree=0, opacity=0.8).write_ply(r.splats / "point_cloud.ply")
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--splats", type=int, default=300_000, help="0: the reports only")
    parser.add_argument("--first-splats", type=int, default=ViewConfig.first_splats)
    parser.add_argument("--shots", type=Path, default=Path("/tmp/wildsplat-view-shots"))
    args = parser.parse_args()
    args.shots.mkdir(parents=True, exist_ok=True)
    print("| run folder | report.html (MB) | loaded offline (s) | 3D view drawn (s) | settled (s) |\n|---|---|---|---|---|")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=shutil.which("chromium") or "/usr/bin/chromium", args=ARGS)
        for run in args.runs:
            with open_run(run, existing=True) as r:
                write_run_report(r, load_run_model(run))
            context = browser.new_context(offline=True, viewport={"width": 1100, "height": 900})
            page = context.new_page()
            t0 = time.perf_counter()
            page.goto((run / "report.html").as_uri())
            loaded = time.perf_counter() - t0
            page.screenshot(path=str(args.shots / f"report-{run.name}.png"))
            page.click("#scene-open")
            t0 = time.perf_counter()
            scene = drawn(page, "#scene", t0)
            still = settled(page, "#scene", t0)
            page.locator("#scene").screenshot(path=str(args.shots / f"report-3d-{run.name}.png"), timeout=300_000)
            context.close()
            size = (run / "report.html").stat().st_size / 1e6
            print(f"| {run.name} | {size:.1f} | {loaded:.2f} | {scene:.1f} | {still:.1f} |", flush=True)

        if not args.splats:
            return
        bench = splat_copy(args.runs[0], args.splats)
        t0 = time.perf_counter()
        server = start_viewer(bench, ViewConfig(port=8765, first_splats=args.first_splats))
        serving = time.perf_counter() - t0
        try:
            page = browser.new_page(viewport={"width": 1100, "height": 800})
            t0 = time.perf_counter()
            page.goto(f"http://127.0.0.1:{server.get_port()}")
            shots: list[float] = []
            first = drawn(page, None, t0, shots=shots)
            page.screenshot(path=str(args.shots / f"viewer-{bench.name}.png"), timeout=300_000)
        finally:
            stop(server)
        print(
            f"\n`wildsplat view` on {bench.name} ({args.splats} Gaussians, {args.first_splats} first): "
            f"serving after {serving:.1f} s, "
            f"first frame visible {first:.1f} s after the page was opened; the screenshots took "
            f"{', '.join(f'{t:.1f}' for t in shots)} s"
        )
        browser.close()


if __name__ == "__main__":
    main()
