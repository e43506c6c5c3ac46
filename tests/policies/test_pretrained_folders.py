"""The policy folders shipped in `pretrained/`: what the README promises about them holds in a fresh clone.

They are the trained results that outlive a session's `out/` (which CI and a new checkout never have). Each one
loads through lerobot's own factory, holds out its training seeds without its datasets, and drives its task's
simulator from raw sensors to the success its `closed_loop.json` records, on that file's first held-out seeds.
"""

from __future__ import annotations

import json

import pytest
from policy_helpers import REPO

from armdata.eval import held_out_seeds, policy_env_config, training_seeds
from policies.txl.closed_loop import evaluate_closed_loop

FOLDERS = sorted(p.parent for p in (REPO / "pretrained").glob("*/config.json"))
N_SEEDS = 8  # episodes per folder here; the folder's figure itself comes from closed_loop.json's 800


def test_pretrained_holds_the_path_planning_policy():
    assert (REPO / "pretrained" / "path_planning" / "config.json").is_file(), [str(f) for f in FOLDERS]


@pytest.mark.parametrize("folder", FOLDERS, ids=[f.name for f in FOLDERS])
def test_lerobot_loads_the_shipped_folder(folder):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    import policies.txl  # noqa: F401  (registers "txl")

    cfg = PreTrainedConfig.from_pretrained(folder)
    assert cfg.type == "txl"
    policy = get_policy_class(cfg.type).from_pretrained(folder, config=cfg)
    assert sum(p.numel() for p in policy.parameters()) > 10_000  # a real model, not a placeholder
    assert {p.name for p in folder.iterdir() if p.is_file()} >= {
        "config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json", "closed_loop.json"}


@pytest.mark.parametrize("folder", FOLDERS, ids=[f.name for f in FOLDERS])
def test_shipped_folder_reaches_its_recorded_success_on_its_first_held_out_seeds(folder):
    record = json.loads((folder / "closed_loop.json").read_text())
    recorded = {e["seed"]: bool(e["success"]) for e in record["episodes"]}
    seeds = held_out_seeds(N_SEEDS, start=min(recorded), exclude=training_seeds(folder))
    assert set(seeds) <= set(recorded), "closed_loop.json was run on other seeds than the folder holds out"
    assert len(training_seeds(folder)) >= 1000  # recorded in the folder: no dataset is at hand here
    env = policy_env_config(folder, [a.replace("--env.", "--", 1) for a in record.get("env_overrides") or []])
    res = evaluate_closed_loop(folder, env, seeds,
                               policy_overrides=record.get("policy_overrides") or None)
    got = [e.success for e in res.episodes]
    want = [recorded[s] for s in seeds]
    # the same seeds, weights and simulator: the same outcomes, but for a borderline scene on another CPU's floats
    assert sum(g != w for g, w in zip(got, want)) <= 1, (got, want)
    assert sum(got) >= N_SEEDS // 2  # and a policy that works: random weights succeed on none
