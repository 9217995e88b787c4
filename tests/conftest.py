from __future__ import annotations

import os
from pathlib import Path

import pytest

from wildsplat.synthetic import SceneConfig, SyntheticScene, write_scene

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("WILDSPLAT_DATA", ROOT.parent / "shared" / "data"))


SLOW_FIXTURES = {"demo_run", "solved", "orbit"}
"""Module fixtures that make a whole run (the demo, an SfM, the demo's views checked): a test that
uses one is slow however quick its own part."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


def dataset(name: str) -> Path:
    """A real dataset of ../shared/data, or a skip that says why."""
    path = DATA / name
    if not path.is_dir():
        pytest.skip(f"dataset {name} not found under {DATA} (set WILDSPLAT_DATA to the shared data folder)")
    return path


@pytest.fixture(scope="session")
def scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synthetic") / "scene"
    write_scene(out, SceneConfig(num_views=10), progress=False)
    return out


@pytest.fixture(scope="session")
def scene() -> SyntheticScene:
    return SyntheticScene(SceneConfig(num_views=10))
