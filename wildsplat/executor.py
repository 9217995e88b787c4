"""Where the per-image and per-pair jobs run: on this machine's threads, or as Ray tasks.

The mapper and the training stay in this process; what grows with the photos (features per
image, matching and verification per pair) is a list of independent jobs, each a pure function
of its arguments and seeded from its image or pair (``features.seed_opencv``), so the answer
does not depend on where, in which order or how many times a job runs. Ray (the
``[distributed]`` extra) spreads the jobs over a cluster: a local one that this process starts
with ``workers`` CPUs, or the one at ``address`` that ``ray start --head`` made (docs/ARCHITECTURE.md
says how to run one on several machines). Ray runs again a task whose worker died, up to
``max_retries`` times; the retry computes the same answer.
"""

from __future__ import annotations

import logging
import re
import socket
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

from tqdm import tqdm

from wildsplat.errors import WildsplatError, check_range
from wildsplat.interrupt import thread_map

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")

ExecutorKind = Literal["local", "ray"]
INSTALL_RAY = "pip install -e '.[distributed]'"


@dataclass(frozen=True)
class ExecutorConfig:
    kind: ExecutorKind = "local"
    """``local``: threads of this process; ``ray``: Ray tasks."""
    address: str | None = None
    """The Ray cluster to join (``HOST:PORT`` as ``ray start --head`` prints it, or ``auto``);
    None starts a cluster on this machine with the run's worker count."""
    max_retries: int = 3
    """How often Ray runs a task again whose worker process died."""

    def __post_init__(self) -> None:
        check_range("max_retries", self.max_retries, 0)
        if self.address is not None and self.kind != "ray":
            raise WildsplatError("--ray-address needs --executor ray")
        if self.address not in (None, "auto") and not re.fullmatch(r"(ray://)?[^:/]+:\d+", self.address):
            raise WildsplatError(f"--ray-address must be HOST:PORT (as `ray start --head` prints it) or auto, not {self.address}")


class Executor:
    """Runs lists of independent jobs and returns their results in order.

    ``map(fn, jobs)`` is ``[fn(*job) for job in jobs]``. For Ray, ``fn`` must be a module-level
    function; an argument that many jobs share goes through ``put`` once (Ray hands a job the
    object a top-level argument refers to, read from the cluster's shared memory)."""

    def __init__(self, cfg: ExecutorConfig = ExecutorConfig(), workers: int = 1) -> None:
        self.cfg = cfg
        self.workers = max(workers, 1)
        self._remote: dict[Callable[..., Any], Any] = {}
        if cfg.kind == "ray":
            _connect(cfg, self.workers)

    @property
    def distributed(self) -> bool:
        return self.cfg.kind == "ray"

    def put(self, obj: T) -> T:
        """``obj`` itself, or a reference to it in Ray's object store, which a job receives as
        ``obj`` when it is a top-level argument (typed as ``T`` for that reason)."""
        if not self.distributed:
            return obj
        import ray

        return ray.put(obj)  # type: ignore[return-value]

    def map(
        self, fn: Callable[..., R], jobs: Sequence[tuple[Any, ...]], desc: str | None = None, progress: bool = False
    ) -> list[R]:
        if not self.distributed:
            return thread_map(lambda job: fn(*job), jobs, self.workers, desc, progress)
        return self._ray_map(fn, jobs, desc, progress)

    def _ray_map(self, fn: Callable[..., R], jobs: Sequence[tuple[Any, ...]], desc: str | None, progress: bool) -> list[R]:
        import ray

        if fn not in self._remote:
            self._remote[fn] = ray.remote(max_retries=self.cfg.max_retries, retry_exceptions=False)(fn)
        refs = [self._remote[fn].remote(*job) for job in jobs]
        bar = tqdm(total=len(refs), desc=desc, disable=desc is None or not progress, leave=False)
        try:
            pending = refs
            while pending:
                done, pending = ray.wait(pending, num_returns=len(pending), timeout=0.2)
                bar.update(len(done))
            return ray.get(refs)  # type: ignore[no-any-return]
        except ray.exceptions.RayTaskError as exc:
            # A job's own one-line error (an unreadable image) reads as if it had run here.
            if isinstance(exc.cause, WildsplatError):
                raise exc.cause from None
            raise
        except BaseException:
            for ref in refs:
                ray.cancel(ref)
            raise
        finally:
            bar.close()


def check_executor(cfg: ExecutorConfig) -> None:
    """A one-line error, before any work, when Ray is missing or nothing listens at its address
    (``ray.init`` would wait for minutes, over 3 measured here, before it gave up)."""
    if cfg.kind != "ray":
        return
    try:
        import ray  # noqa: F401
    except ImportError:
        raise WildsplatError(f"--executor ray needs Ray, which is not installed: {INSTALL_RAY}") from None
    if cfg.address in (None, "auto"):
        return
    host, _, port = cfg.address.removeprefix("ray://").rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=5.0).close()
    except OSError as exc:
        raise WildsplatError(f"cannot reach the Ray cluster at {cfg.address}: {exc.strerror or exc}") from None


def _connect(cfg: ExecutorConfig, workers: int) -> None:
    check_executor(cfg)
    import ray

    if ray.is_initialized():
        return
    quiet: dict[str, Any] = {"log_to_driver": False, "configure_logging": False}
    if cfg.address is None:
        ray.init(num_cpus=workers, include_dashboard=False, **quiet)
        return
    try:
        ray.init(address=cfg.address, **quiet)
    except ConnectionError as exc:
        raise WildsplatError(f"cannot join the Ray cluster at {cfg.address}: {exc}") from None
