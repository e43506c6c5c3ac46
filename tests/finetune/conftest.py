"""Fixtures of the fine-tuning tests: a real Grasp dataset built by `armdata build`, and a tiny Transformer-XL
folder pretrained on it by `armdata pretrain` (the shipped folders are used where a test needs a trained one)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
TINY = ["--policy.d_model=32", "--policy.n_layers=2", "--policy.n_heads=2", "--policy.d_head=8",
        "--policy.d_inner=64", "--policy.mem_len=16", "--lanes=3", "--segment_len=8", "--progress=false",
        "--threads=1"]


@pytest.fixture(scope="session")
def grasp_dataset(tmp_path_factory) -> Path:
    """30 expert Grasp episodes (about 2,000 states), built by `armdata build recipes/grasp.yaml`."""
    from armdata.cli import main

    root = tmp_path_factory.mktemp("ft_data") / "grasp"
    assert main(["build", str(REPO / "recipes/grasp.yaml"), "--episodes=30", f"--root={root}", "--workers=1"]) == 0
    return root


@pytest.fixture(scope="session")
def tiny_policy(grasp_dataset, tmp_path_factory) -> Path:
    """A tiny Transformer-XL pretrained on it for 2 epochs (acts with the recipe's expected decoding)."""
    from armdata.cli import main

    out = tmp_path_factory.mktemp("ft_policy") / "policy"
    assert main(["pretrain", str(REPO / "recipes/pretrain_grasp.yaml"), f"--dataset={grasp_dataset}", "--epochs=2",
                 f"--output={out}", *TINY]) == 0
    return out
