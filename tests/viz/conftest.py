"""Tiny real datasets for the viewer tests, built once per session by `armdata build` (short episodes)."""

from pathlib import Path

import pytest
import yaml

pytest.importorskip("rerun", reason="the viewer tests need rerun-sdk (pip install 'armdata[viz]')")

DIRTY = {"noise_std": 0.01, "dropout_prob": 0.05, "dropout_burst": 2, "spike_prob": 0.01}


def build(directory: Path, name: str, task: dict, **fields) -> Path:
    from armdata.dataset.build import main

    env = {"task": task, **fields.pop("env", {})}
    recipe = Path(directory) / f"{name}.yaml"
    recipe.write_text(yaml.safe_dump({"name": name, "episodes": 2, "workers": 1, "keep_failed": True, "env": env,
                                      **fields}))
    root = Path(directory) / name
    assert main([str(recipe), f"--root={root}"]) == 0
    return root


@pytest.fixture(scope="session")
def viz_workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("viz")


@pytest.fixture(scope="session")
def grasp_dataset(viz_workdir) -> Path:
    """2 grasp episodes of 2 s (20 frames), no camera; dirty sensors and a dead group the cleaning drops."""
    return build(viz_workdir, "grasp_tiny", {"type": "grasp", "max_seconds": 2.0},
                 env={"sensors": {**DIRTY, "dead_channels": ["tcp_acc"]}})


@pytest.fixture(scope="session")
def camera_dataset(viz_workdir) -> Path:
    """2 DelayedReach episodes without delay (cue, go signal, targets), 3 s at most, with a 32 px front camera."""
    return build(viz_workdir, "reach_camera", {"type": "delayed_reach", "delay_s": 0.0, "reach_seconds": 2.0},
                 camera={"enabled": True, "names": ["front"], "width": 32, "height": 32})
