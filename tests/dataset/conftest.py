"""Small real datasets, built once per session by the real simulator and experts (short episodes, few of them)."""

import shutil
from pathlib import Path

import pytest
from dataset_helpers import DIRTY, build_ok, write_recipe


@pytest.fixture(scope="session")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("datasets")


@pytest.fixture(scope="session")
def grasp_dataset(workdir) -> Path:
    """3 grasp episodes with dirty sensors and a dead channel group (so that cleaning drops something)."""
    recipe = write_recipe(workdir, "grasp_small", {"type": "grasp"}, episodes=3,
                          env={"sensors": {**DIRTY, "dead_channels": ["tcp_acc"]}},
                          cleaning={"exempt": ["object_pos", "object_yaw"]})
    build_ok(recipe, f"--root={workdir / 'grasp_small'}")
    return workdir / "grasp_small"


@pytest.fixture(scope="session")
def video_dataset(workdir) -> Path:
    """2 grasp episodes with two 32 px cameras (video features)."""
    recipe = write_recipe(workdir, "grasp_video", {"type": "grasp"}, episodes=2, env={"sensors": DIRTY},
                          camera={"enabled": True, "names": ["front", "wrist"], "width": 32, "height": 32})
    build_ok(recipe, f"--root={workdir / 'grasp_video'}")
    return workdir / "grasp_video"


@pytest.fixture
def video_copy(video_dataset, tmp_path) -> Path:
    """A private copy to corrupt."""
    dst = tmp_path / "ds"
    shutil.copytree(video_dataset, dst)
    return dst
