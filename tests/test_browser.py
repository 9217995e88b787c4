"""What a person sees, in headless Chromium (Debian's package, driven by Playwright): the viewer of a
small run folder and the report's offline 3D view."""

from __future__ import annotations

import io
import shutil
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from test_view import splat_run

from wildsplat.io.colmap import read_model
from wildsplat.report import write_report
from wildsplat.runfolder import open_run

WHITE = (255, 255, 255)
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
VISER_SPLAT_WARNING = "computeBoundingSphere(): Computed radius is NaN"
"""Logged by viser's Gaussian-splat node itself (seen with 100 well-formed Gaussians), not by our data."""


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    pytest.importorskip("viser", reason="the 'view' extra (viser) is not installed: bash scripts/setup.sh dev")
    sync_api = pytest.importorskip("playwright.sync_api", reason="Playwright is not installed: bash scripts/setup.sh dev")
    if not Path(CHROMIUM).is_file():
        pytest.skip("Chromium is not installed (apt-get install chromium; scripts/test.sh installs it as root)")
    with sync_api.sync_playwright() as p:
        # As root Chromium needs --no-sandbox; the network flags keep it from calling home on a closed network.
        browser = p.chromium.launch(
            executable_path=CHROMIUM, args=["--no-sandbox", "--disable-background-networking", "--disable-component-update"]
        )
        yield browser
        browser.close()


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return splat_run(tmp_path_factory.mktemp("browser") / "run")


def console_errors(page: Any) -> list[str]:
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" and VISER_SPLAT_WARNING not in m.text else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    return errors


def pixels(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)


def changed(a: np.ndarray, b: np.ndarray | tuple[int, int, int]) -> float:
    """Fraction of pixels of ``a`` that differ from ``b`` (an image or a colour) by more than 24 levels."""
    return float(np.mean(np.abs(a - np.asarray(b, np.int16)).max(-1) > 24))


def settled(page: Any, until: Any, element: str | None = None, seconds: float = 90.0) -> np.ndarray:
    """Screenshots of the page (or of its ``element``) until ``until(picture)`` holds (software WebGL
    draws splats in its own time) or ``seconds`` pass; the last one."""
    target = page if element is None else page.locator(element)
    waited = 0.0
    while True:
        picture = pixels(target.screenshot(timeout=120_000))
        if until(picture) or waited >= seconds:
            return picture
        page.wait_for_timeout(1_000)
        waited += 1.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
def test_the_viewer_opens_through_a_camera_draws_the_splats_and_flies_to_another(browser: Any, run: Path) -> None:
    import viser.transforms as vtf

    from wildsplat.view import ViewConfig, camera_views, read_run, start_viewer, stop

    server = start_viewer(run, ViewConfig(port=free_port()))
    try:
        page = browser.new_page(viewport={"width": 900, "height": 600})
        errors = console_errors(page)
        page.goto(f"http://127.0.0.1:{server.get_port()}")
        page.get_by_text("Connected").wait_for(timeout=60_000)
        # viser's background is white; the untrained splats fill most of the view.
        with_splats = settled(page, lambda p: changed(p, WHITE) > 0.5)
        assert changed(with_splats, WHITE) > 0.5

        client = next(iter(server.get_clients().values()))
        views = camera_views(read_run(run))

        def looks_through(view: Any) -> bool:
            forward = vtf.SO3(client.camera.wxyz).as_matrix()[:, 2]
            angle = np.degrees(np.arccos(np.clip(forward @ view.rotation[:, 2], -1, 1)))
            return bool(np.allclose(client.camera.position, view.position, atol=1e-3) and angle < 0.5)

        assert looks_through(views[0])
        page.get_by_role("checkbox", name="splats").uncheck()
        without = settled(page, lambda p: changed(with_splats, p) > 0.3)
        assert changed(with_splats, without) > 0.3
        # Fly to another input camera, as a person would: pick it, press the button.
        page.get_by_role("combobox").first.click()
        page.get_by_role("option", name=views[4].name).click()
        page.get_by_role("button", name="Fly to this camera").click()
        for _ in range(30):
            if looks_through(views[4]):
                break
            page.wait_for_timeout(1_000)
        assert looks_through(views[4])

        assert errors == []
    finally:
        stop(server)


def open_report_view(browser: Any, run: Path, until: Any) -> tuple[np.ndarray, list[str], list[str]]:
    """The report of ``run`` opened from the disk with the network off, its 3D view opened: the view's
    picture once ``until(picture)`` holds, the console errors and the URLs requested."""
    with open_run(run) as r, r.writing(run / "report.md", run / "report.html", run / "report"):
        write_report(run, {"input": "synthetic"}, read_model(run / "sparse" / "0"), None)
    context = browser.new_context(offline=True, viewport={"width": 900, "height": 900})
    page = context.new_page()
    errors = console_errors(page)
    requests: list[str] = []
    page.on("request", lambda r: requests.append(r.url))
    page.goto((run / "report.html").as_uri())
    page.click("#scene-open")
    scene = settled(page, until, "#scene")
    context.close()
    return scene, errors, requests


@pytest.mark.slow
def test_the_report_opens_offline_and_its_3d_view_draws(browser: Any, run: Path) -> None:
    # The cameras' photos and the splats on viser's white.
    scene, errors, requests = open_report_view(browser, run, lambda p: changed(p, WHITE) > 0.2)
    assert changed(scene, WHITE) > 0.2
    assert [u for u in requests if not u.startswith(("file:", "data:", "blob:", "about:"))] == []
    assert errors == []


def square_splats(run: Path, squares: list[tuple[float, float, tuple[int, int, int], float]], surfels: bool = False) -> None:
    """Replace ``run``'s splats by squares of Gaussians across its first camera's view, each given as
    (depth as a fraction of the distance to what the camera looks at, shift to the right in square
    widths, RGB, opacity); 2DGS surfels face the camera (their normal, the third axis, along its view)."""
    import torch
    from scipy.spatial.transform import Rotation

    from wildsplat.splat.model import Gaussians
    from wildsplat.view import camera_views, read_run

    first = camera_views(read_run(run, splats=False))[0]
    distance = float(np.linalg.norm(first.look_at - first.position))
    u = np.linspace(-1, 1, 40)
    grid = np.stack(np.meshgrid(u, u), -1).reshape(-1, 2)
    points, colours, opacities = [], [], []
    for fraction, shift, colour, opacity in squares:
        depth = fraction * distance
        half = 0.4 * depth * np.tan(first.fov / 2)
        centre = first.position + first.rotation @ np.array([0, 0, depth]) + 2 * half * shift * first.rotation[:, 0]
        points.append(centre + half * grid @ first.rotation[:, :2].T)
        colours.append(np.tile(np.array(colour, np.uint8), (len(grid), 1)))
        opacities.append(np.full(len(grid), opacity))
    g = Gaussians.from_points(np.concatenate(points), np.concatenate(colours), degree=0, surfels=surfels)
    g.logit_opacities = torch.logit(torch.tensor(np.concatenate(opacities), dtype=torch.float32))[:, None]
    if surfels:
        x, y, z, w = Rotation.from_matrix(first.rotation).as_quat()
        g.quats = torch.tensor([w, x, y, z], dtype=torch.float32).repeat(len(g.quats), 1)
    with open_run(run, existing=True) as r, r.writing(r.splats):
        shutil.rmtree(r.splats)
        r.splats.mkdir()
        g.write_ply(r.splats / "point_cloud.ply")


def mean_colour(picture: np.ndarray, rows: tuple[float, float], columns: tuple[float, float]) -> np.ndarray:
    """The mean RGB of the part of ``picture`` between the given fractions of its height and width."""
    h, w = picture.shape[:2]
    part = picture[int(h * rows[0]) : int(h * rows[1]), int(w * columns[0]) : int(w * columns[1])]
    return part.reshape(-1, 3).mean(0)


RED, BLUE = (230, 20, 20), (20, 20, 230)


@pytest.mark.parametrize("surfels", [False, True], ids=["3dgs", "2dgs"])
@pytest.mark.slow
def test_the_report_view_sorts_its_splats_so_the_nearer_ones_hide_the_farther(
    browser: Any, tmp_path: Path, surfels: bool
) -> None:
    run = splat_run(tmp_path / "run")
    # Two opaque squares across the first camera's view, the near red one first in the file: drawn
    # in file order (no sorting) the far blue one would cover it.
    square_splats(run, [(0.5, 0.0, RED, 0.99), (0.7, 0.0, BLUE, 0.99)], surfels)
    middle = lambda p: mean_colour(p, (0.4, 0.6), (0.4, 0.6))  # noqa: E731
    red = lambda p: middle(p)[0] > middle(p)[2] + 100  # noqa: E731
    scene, errors, _ = open_report_view(browser, run, red)
    assert red(scene), f"the middle of the view is {middle(scene).round()} (RGB), not the near red square"
    assert errors == []


@pytest.mark.slow
def test_the_viewer_sends_the_most_opaque_splats_first_and_the_rest_once_they_are_drawn(browser: Any, tmp_path: Path) -> None:
    from wildsplat.view import ViewConfig, start_viewer, stop

    run = splat_run(tmp_path / "run")
    # A red square left of the view's middle and a less opaque blue one right of it; only the red
    # one's 1600 Gaussians go first.
    square_splats(run, [(0.6, -0.55, RED, 0.99), (0.6, 0.55, BLUE, 0.9)])
    left = lambda p: mean_colour(p, (0.45, 0.55), (0.3, 0.45))  # noqa: E731
    right = lambda p: mean_colour(p, (0.45, 0.55), (0.55, 0.7))  # noqa: E731
    red_left = lambda p: left(p)[0] > left(p)[2] + 100  # noqa: E731
    blue_right = lambda p: right(p)[2] > right(p)[0] + 100  # noqa: E731
    both = lambda p: red_left(p) and blue_right(p)  # noqa: E731
    neither = lambda p: not red_left(p) and not blue_right(p)  # noqa: E731
    server = start_viewer(run, ViewConfig(port=free_port(), first_splats=1600))
    try:
        page = browser.new_page(viewport={"width": 900, "height": 600})
        errors = console_errors(page)
        page.goto(f"http://127.0.0.1:{server.get_port()}")
        page.get_by_text("Connected").wait_for(timeout=60_000)
        picture = settled(page, both)
        assert both(picture), f"left of the middle {left(picture).round()}, right {right(picture).round()} (RGB)"
        # Both parts are one layer: switched off together.
        page.get_by_role("checkbox", name="splats").uncheck()
        gone = settled(page, neither)
        assert neither(gone), f"left {left(gone).round()}, right {right(gone).round()} (RGB)"
        assert errors == []
    finally:
        stop(server)
