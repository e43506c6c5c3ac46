"""Helpers shared by the dataset tests (a plain module: conftest files are not meant to be imported)."""

from pathlib import Path

import yaml

DIRTY = {"noise_std": 0.01, "dropout_prob": 0.05, "dropout_burst": 2, "spike_prob": 0.01}


def write_recipe(directory: Path, name: str, task: dict, **fields) -> Path:
    """A recipe file; `fields` are top-level recipe fields (dicts for sub-configs)."""
    env = {"task": task, **fields.pop("env", {})}
    data = {"name": name, "episodes": 2, "workers": 1, "env": env, **fields}
    path = Path(directory) / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def build_ok(recipe: Path, *args: str) -> None:
    from armdata.dataset.build import main

    assert main([str(recipe), *args]) == 0
