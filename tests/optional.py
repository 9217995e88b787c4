"""Skips for tests that need an optional extra."""

from __future__ import annotations

import pytest

from wildsplat.errors import WildsplatError
from wildsplat.splat.mesh import open3d


def open3d_or_skip() -> None:
    """Skip the test, with the reason, where Open3D (the ``mesh`` extra) does not import."""
    try:
        open3d()
    except WildsplatError as exc:
        pytest.skip(str(exc))
