"""See a run folder: its cameras, clouds and splats in a browser, through viser (the library under
nerfstudio's and gsplat's viewers), served live (``wildsplat view``) or written as one HTML file
that opens offline (the report's 3D view).

Only reads the run folder. viser is the optional ``view`` extra: ``pip install -e '.[view]'``.

Over 400 lines: the live viewer and the report's static scene (``scene_html``) build one scene
(``add_scene``) from one reading of the run folder (``read_run``).
"""

from __future__ import annotations

import contextlib
import errno
import functools
import logging
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image as PILImage
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from wildsplat.errors import WildsplatError, check_range
from wildsplat.io.colmap import read_model
from wildsplat.io.ply import read_cloud, read_vertices
from wildsplat.reconstruction import Camera, DenseCloud, Image, Reconstruction
from wildsplat.runfolder import RunFolder

if TYPE_CHECKING:
    import viser

log = logging.getLogger(__name__)

SH_C0 = 0.28209479177387814
"""The zeroth spherical-harmonics basis constant (``splat.project.SH_C0``, repeated so that the
viewer imports no numba or torch)."""


@dataclass(frozen=True)
class ViewConfig:
    port: int = 8080
    """Port of the local web server; one in use is refused (viser would silently take the next)."""
    host: str = "127.0.0.1"
    """Address the server listens on (0.0.0.0 serves other machines too)."""
    max_points: int = 400_000
    """Points per cloud layer sent to the browser; a larger cloud is subsampled (seeded)."""
    max_splats: int = 1_000_000
    """Gaussians sent to the browser; more are subsampled, the most opaque kept."""
    first_splats: int = 50_000
    """Gaussians (the most opaque) a browser of ``wildsplat view`` gets first; the rest follow once it
    has drawn these. Without a GPU (software WebGL) a frame of 50,000 large Gaussians takes 6-7 s
    here and one of 300,000 takes 27-37 s: the first picture should not wait for them all."""
    thumbnail: int = 256
    """Long side in pixels of the photo shown in each camera frustum and in the compare panel."""
    splats: bool = True
    """Read and draw the trained splats."""

    def __post_init__(self) -> None:
        check_range("port", self.port, 1, 65535)
        check_range("max_points", self.max_points, 1)
        check_range("max_splats", self.max_splats, 1)
        check_range("first_splats", self.first_splats, 1)
        check_range("thumbnail", self.thumbnail, 16)


REPORT_VIEW = ViewConfig(max_points=100_000, max_splats=100_000, thumbnail=128)
"""The report's 3D view: fewer points, splats and pixels, so that a report stays small and software
WebGL draws it in seconds."""

STATIC_WORKER = Path(__file__).with_name("static_worker.js")
"""Script that lets viser's splat-sorting worker start in a page opened from the disk (why: in the file)."""


@dataclass
class Splats:
    """Trained splats as the browser draws them: centres, covariances, colours (0-1) and opacities."""

    centers: NDArray[np.float32]
    covariances: NDArray[np.float32]
    rgbs: NDArray[np.float32]
    opacities: NDArray[np.float32]
    """``(N, 1)``."""
    surfels: bool
    """2DGS surfels, drawn as Gaussians flattened along their normal."""

    def __len__(self) -> int:
        return len(self.centers)


@dataclass
class RunContents:
    """What a run folder holds for the viewer, read once; ``missing`` says what it does not."""

    rec: Reconstruction | None
    image_dir: Path | None
    unregistered: list[str]
    clouds: dict[str, DenseCloud]
    """Layer name -> cloud, in the order of the chain (sparse points, dense cloud, splat start)."""
    splats: Splats | None
    missing: list[str] = field(default_factory=list)


def read_splats(path: Path) -> Splats:
    """A splat PLY in the 3DGS layout (``scale_0..2``) or the 2DGS one (``scale_0..1``)."""
    v = read_vertices(path)
    if "f_dc_0" not in v or "scale_0" not in v or "rot_0" not in v:
        raise WildsplatError(f"{path} is not a Gaussian splat PLY (no f_dc_0 / scale_0 / rot_0 properties)")
    col = lambda *names: np.stack([np.asarray(v[k], np.float64) for k in names], 1)  # noqa: E731
    scale_names = sorted(k for k in v if k.startswith("scale_"))
    scales = np.exp(col(*scale_names))
    surfels = scales.shape[1] == 2
    if surfels:  # a surfel has no thickness; a hundredth of its size keeps the covariance invertible
        scales = np.concatenate([scales, 0.01 * scales.max(1, keepdims=True)], 1)
    R = Rotation.from_quat(col("rot_1", "rot_2", "rot_3", "rot_0")).as_matrix()  # scipy: x y z w, normalised
    cov = np.einsum("nij,nj,nkj->nik", R, scales**2, R)
    rgb = np.clip(0.5 + SH_C0 * col("f_dc_0", "f_dc_1", "f_dc_2"), 0.0, 1.0)
    opacity = 1.0 / (1.0 + np.exp(-col("opacity")))
    f32 = np.float32
    return Splats(col("x", "y", "z").astype(f32), cov.astype(f32), rgb.astype(f32), opacity.astype(f32), surfels)


def read_run(root: Path, splats: bool = True) -> RunContents:
    """The cameras (sparse/0, else the solver's cameras/), clouds and (``splats``) splats that ``root`` holds."""
    run = RunFolder(root)
    if not root.is_dir():
        raise WildsplatError(f"{root} does not exist")
    if not run.is_run_folder:
        raise WildsplatError(f"{root} is not a run folder (no {run.marker.name}): give the -o folder of 'wildsplat run'")
    missing: list[str] = []
    rec = image_dir = None
    for model, images in ((run.sparse, run.images), (run.cameras, run.input)):
        if (model / "images.bin").exists() or (model / "images.txt").exists():
            rec, image_dir = read_model(model), images
            break
    if rec is None:
        missing.append("cameras: the camera stage has not finished ('wildsplat run' makes them)")
    clouds: dict[str, DenseCloud] = {}
    if rec is not None and rec.points3D:
        clouds["sparse points"] = DenseCloud(rec.points_xyz().astype(np.float32), rec.points_rgb())
    for name, path, what in (
        ("dense cloud", run.dense_ply, "dense cloud: the dense stage has not run"),
        ("splat start", run.ply, "splat start (points3D.ply): export has not run"),
    ):
        if path.is_file():
            clouds[name] = read_cloud(path)
        else:
            missing.append(what)
    splat_ply = run.splats / "point_cloud.ply"
    trained = read_splats(splat_ply) if splats and splat_ply.is_file() else None
    if splats and trained is None:
        missing.append("splats: not trained yet ('wildsplat train' or 'wildsplat run' without --until)")
    unregistered = list(run.summary().get("unregistered", []))
    return RunContents(rec, image_dir, unregistered, clouds, trained, missing)


def _subsample(n: int, keep: int, seed: int = 0) -> NDArray[np.int64]:
    if n <= keep:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, keep, replace=False))


@dataclass(frozen=True)
class CameraView:
    """Where a browser camera goes to look through one input camera (viser's OpenCV frame)."""

    name: str
    rotation: NDArray[np.float64]
    """Camera to world: columns are the camera's x (right), y (down) and z (forward) axes."""
    position: NDArray[np.float64]
    look_at: NDArray[np.float64]
    up: NDArray[np.float64]
    fov: float
    """Vertical field of view, radians."""
    aspect: float


def camera_view(image: Image, camera: Camera, depth: float) -> CameraView:
    R_wc = image.R.T
    fov = 2 * np.arctan(camera.height / (2 * camera.focal[1]))
    return CameraView(
        image.name, R_wc, image.center, image.center + depth * R_wc[:, 2], -R_wc[:, 1], float(fov), camera.width / camera.height
    )


def _scene_scale(contents: RunContents) -> tuple[NDArray[np.float64], float]:
    """A centre and a size of the scene (cameras and points, robust to far outliers)."""
    pts: list[NDArray[np.floating]] = [c.xyz[_subsample(len(c), 20_000)] for c in contents.clouds.values() if len(c)]
    if contents.rec is not None and contents.rec.images:
        pts.append(contents.rec.centers())
    if contents.splats is not None:
        pts.append(contents.splats.centers[_subsample(len(contents.splats), 20_000)])
    if not pts:
        return np.zeros(3), 1.0
    xyz = np.concatenate([np.asarray(p, np.float64) for p in pts])
    lo, hi = np.percentile(xyz, 5, axis=0), np.percentile(xyz, 95, axis=0)
    return (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)), 1e-6)


def _look_depth(contents: RunContents, scene_center: NDArray[np.float64], size: float) -> float:
    """How far ahead of a camera its orbit centre sits: the median camera's distance to the scene centre."""
    if contents.rec is None or not contents.rec.images:
        return size
    return max(float(np.median(np.linalg.norm(contents.rec.centers() - scene_center, axis=1))), 1e-3 * size)


def camera_views(contents: RunContents, scale: tuple[NDArray[np.float64], float] | None = None) -> list[CameraView]:
    """One view per registered image, in name order; ``scale``: the scene's ``_scene_scale``, if known."""
    if contents.rec is None:
        return []
    center, size = scale or _scene_scale(contents)
    depth = _look_depth(contents, center, size)
    rec = contents.rec
    return [camera_view(im, rec.cameras[im.camera_id], depth) for im in sorted(rec.images.values(), key=lambda i: i.name)]


def thumbnail(path: Path, long_side: int) -> NDArray[np.uint8] | None:
    if not path.is_file():
        return None
    with PILImage.open(path) as opened:
        im = opened.convert("RGB")
    im.thumbnail((long_side, long_side), PILImage.Resampling.LANCZOS)
    return np.asarray(im)


@dataclass
class Layers:
    """The scene nodes of each layer, to switch them on and off together."""

    nodes: dict[str, list[Any]] = field(default_factory=dict)
    views: list[CameraView] = field(default_factory=list)
    """The input cameras the scene drew, for the fly-to."""
    held_back: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    """Indices of the splats ``add_scene`` was told to leave for later (``add_held_back_splats``)."""

    def set_visible(self, layer: str, visible: bool) -> None:
        for node in self.nodes.get(layer, []):
            node.visible = visible


def _frustum_scale(views: list[CameraView], size: float) -> float:
    """viser's ``scale`` for frustums whose photos sit a third of the way to the nearest other camera
    (within 1-10% of the scene's size), so that neighbours do not hide each other."""
    depth = size / 10
    if len(views) > 1:
        nearest, _ = cKDTree(np.stack([v.position for v in views])).query([v.position for v in views], k=2)
        depth = float(np.clip(np.median(nearest[:, 1]) / 3, size / 100, size / 10))
    return depth / _frustum_depth(views[0], 1.0)


def _frustum_depth(view: CameraView, scale: float) -> float:
    """How far in front of the camera viser draws the photo of a frustum of ``scale``: it scales
    frustums to a fixed volume (CameraFrustumVariants.tsx in viser's client)."""
    y = np.tan(view.fov / 2)
    return float(scale / np.cbrt(y * y * view.aspect / 3))


def add_scene(server: viser.ViserServer, contents: RunContents, cfg: ViewConfig, first_splats: int | None = None) -> Layers:
    """Add the run's cameras, clouds and splats (only the ``first_splats`` most opaque, when given) to
    ``server``'s scene; the browser opens looking through the first input camera. Shown at first: the
    cameras, and the splats or else the last cloud."""
    import viser.transforms as vtf

    center, size = _scene_scale(contents)
    views = camera_views(contents, (center, size))
    layers = Layers(views=views)
    if views:
        up = np.mean([v.up for v in views], 0)
        server.scene.set_up_direction(up / max(float(np.linalg.norm(up)), 1e-12))
        frustum = _frustum_scale(views, size)
        for v in views:
            image = thumbnail(contents.image_dir / v.name, cfg.thumbnail) if contents.image_dir else None
            node = server.scene.add_camera_frustum(
                f"/cameras/{v.name}",
                fov=v.fov,
                aspect=v.aspect,
                scale=frustum,
                thickness=frustum / 40,
                color=(230, 120, 30),
                image=image,
                wxyz=vtf.SO3.from_matrix(v.rotation).wxyz,
                position=v.position,
            )
            layers.nodes.setdefault("cameras", []).append(node)
        first = views[0]
        server.initial_camera.position, server.initial_camera.look_at = first.position, first.look_at
        server.initial_camera.up, server.initial_camera.fov = first.up, first.fov
        # Looking through a camera puts its own frustum's photo over the whole view: clip it away.
        server.initial_camera.near = 1.2 * _frustum_depth(first, frustum)
    else:
        server.initial_camera.position, server.initial_camera.look_at = center - size * np.array([0, 0.3, 1.0]), center
    for i, (name, cloud) in enumerate(contents.clouds.items()):
        keep = _subsample(len(cloud), cfg.max_points)
        visible = contents.splats is None and i == len(contents.clouds) - 1
        layers.nodes[name] = [
            server.scene.add_point_cloud(
                f"/{name.replace(' ', '_')}",
                points=np.asarray(cloud.xyz[keep], np.float32),
                colors=np.asarray(cloud.rgb[keep], np.uint8),
                precision="float32",
                point_size=size / (300 if name == "sparse points" else 900),
                visible=visible,
            )
        ]
    if contents.splats is not None:
        order = np.argsort(-contents.splats.opacities[:, 0], kind="stable")[: cfg.max_splats]
        shown = len(order) if first_splats is None else first_splats
        layers.nodes[_splat_layer(contents.splats)] = [_add_splats(server, "/splats", contents.splats, order[:shown])]
        layers.held_back = order[shown:]
    return layers


def _splat_layer(splats: Splats) -> str:
    return "splats (2DGS surfels)" if splats.surfels else "splats"


def _add_splats(server: viser.ViserServer, name: str, s: Splats, keep: NDArray[np.int64], visible: bool = True) -> Any:
    keep = np.sort(keep)
    return server.scene.add_gaussian_splats(
        name,
        centers=s.centers[keep],
        covariances=s.covariances[keep],
        rgbs=s.rgbs[keep],
        opacities=s.opacities[keep],
        visible=visible,
    )


def add_held_back_splats(server: viser.ViserServer, contents: RunContents, layers: Layers) -> None:
    """The splats ``add_scene`` left for later, as a second node of the splat layer (shown as the layer is)."""
    assert contents.splats is not None and len(layers.held_back)
    nodes = layers.nodes[_splat_layer(contents.splats)]
    nodes.append(_add_splats(server, "/splats_rest", contents.splats, layers.held_back, bool(nodes[0].visible)))
    layers.held_back = layers.held_back[:0]


def _wait_until_drawn(client: viser.ClientHandle, seconds: float = 1.0, timeout: float = 120.0) -> None:
    """Returns once ``client``'s page has drawn frames for ``seconds``: viser grows new splats from
    nothing over their first half second of frames and shows splats added later at once, so the rest
    sent sooner would be in the first full-size frame. Each tiny render asked of viser is made in a
    frame of the page, after the page's own drawing. RuntimeError when the page closes first,
    TimeoutError when it draws nothing for ``timeout`` s (a hidden tab)."""
    first = None
    while True:
        client.get_render(8, 8, timeout=timeout)
        now = time.perf_counter()
        if first is None:
            first = now
        elif now - first >= seconds:
            return


def add_controls(server: viser.ViserServer, contents: RunContents, layers: Layers, cfg: ViewConfig) -> None:
    """Layer switches, a fly-to for every input camera with its photo beside the render, and what the
    run folder lacks."""
    with server.gui.add_folder("Layers"):
        for name, nodes in layers.nodes.items():
            box = server.gui.add_checkbox(name, initial_value=bool(nodes[0].visible))
            box.on_update(functools.partial(_switch, layers, name))
    views = {v.name: v for v in layers.views}
    if views and contents.image_dir is not None:
        image_dir = contents.image_dir
        first = next(iter(views))
        with server.gui.add_folder("Input cameras"):
            pick = server.gui.add_dropdown("camera", options=list(views), initial_value=first)
            fly = server.gui.add_button("Fly to this camera")
            photo = server.gui.add_image(_photo(image_dir / first, cfg), label="the photo from this camera")

        @pick.on_update
        def _(_: Any) -> None:
            photo.image = _photo(image_dir / pick.value, cfg)

        @fly.on_click
        def _(event: Any) -> None:
            v = views[pick.value]
            for client in [event.client] if event.client is not None else list(server.get_clients().values()):
                with client.atomic():
                    client.camera.fov = v.fov
                    client.camera.position = v.position
                    client.camera.look_at = v.look_at
                    client.camera.up_direction = v.up

    notes = []
    if contents.unregistered:
        notes.append(f"**Unregistered images** ({len(contents.unregistered)}, no camera): " + ", ".join(contents.unregistered))
    if contents.missing:
        notes.append("**Not in this run folder yet**: " + "; ".join(contents.missing))
    if notes:
        server.gui.add_markdown("\n\n".join(notes))


def _switch(layers: Layers, name: str, event: Any) -> None:
    layers.set_visible(name, event.target.value)


def _photo(path: Path, cfg: ViewConfig) -> NDArray[np.uint8]:
    image = thumbnail(path, cfg.thumbnail)
    return image if image is not None else np.zeros((cfg.thumbnail * 3 // 4, cfg.thumbnail, 3), np.uint8)


def _viser() -> Any:
    try:
        import viser
    except ImportError:
        raise WildsplatError("the viewer needs the 'view' extra: pip install -e '.[view]'") from None
    return viser


def _check_port(host: str, port: int) -> None:
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds: a closing socket is no conflict
        try:
            probe.bind((host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise WildsplatError(f"port {port} is in use: give another with --port") from None
            raise WildsplatError(f"cannot listen on {host}:{port}: {exc.strerror}") from None


@contextlib.contextmanager
def _quiet_viser() -> Iterator[None]:
    """viser prints its own banner and "Server stopped" through rich, whatever ``verbose`` says; our
    log says where the viewer is."""
    import rich

    console = rich.get_console()
    quiet, console.quiet = console.quiet, True
    try:
        yield
    finally:
        console.quiet = quiet


def _server(host: str, port: int) -> viser.ViserServer:
    viser = _viser()
    logging.getLogger("websockets").setLevel(logging.WARNING)  # "server listening", "server closed": ours says it
    with _quiet_viser():
        return viser.ViserServer(host=host, port=port, verbose=False)


def start_viewer(root: Path, cfg: ViewConfig = ViewConfig()) -> viser.ViserServer:
    """Serve the run folder ``root`` at ``http://cfg.host:cfg.port``; the caller stops the server."""
    contents = read_run(root, cfg.splats)
    _check_port(cfg.host, cfg.port)
    server = _server(cfg.host, cfg.port)
    try:
        layers = add_scene(server, contents, cfg, cfg.first_splats)
        add_controls(server, contents, layers, cfg)
    except BaseException:
        stop(server)
        raise
    if len(layers.held_back):
        sending = threading.Lock()

        @server.on_client_connect
        def _(client: viser.ClientHandle) -> None:
            try:
                _wait_until_drawn(client)
            except RuntimeError:  # closed before it drew: the next page to connect waits instead
                return
            except TimeoutError:  # a page that draws nothing gets them all, as it would have at once
                pass
            with sending:
                if len(layers.held_back):
                    add_held_back_splats(server, contents, layers)

    for line in contents.missing:
        log.info(f"not shown: {line}")
    return server


def view(root: Path, cfg: ViewConfig = ViewConfig()) -> None:
    """``wildsplat view``: serve until Ctrl-C."""
    server = start_viewer(root, cfg)
    log.info(f"viewer of {root} at http://{cfg.host}:{server.get_port()} (Ctrl-C to stop)")
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        log.info("viewer stopped")
    finally:
        stop(server)


def scene_html(root: Path, cfg: ViewConfig = ViewConfig()) -> str:
    """The run's 3D scene as one self-contained HTML page (viser's static client with the scene
    inside): it opens from the disk with no server and no network."""
    contents = read_run(root, cfg.splats)
    server = _server("127.0.0.1", 0)
    try:
        add_scene(server, contents, cfg)
        page = str(server.scene.as_html())
    finally:
        stop(server)
    head = page.index("<head>") + len("<head>")
    return f"{page[:head]}<script>{STATIC_WORKER.read_text()}</script>{page[head:]}"


def stop(server: viser.ViserServer) -> None:
    with _quiet_viser():
        server.stop()
