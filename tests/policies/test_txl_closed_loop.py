"""The closed-loop helper: a policy folder alone drives the simulator from raw sensor readings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from armdata.cli import main as armdata_main
from policies.txl.closed_loop import evaluate_closed_loop, held_out_seeds, policy_env_config, training_seeds

ROOT = Path(__file__).resolve().parents[2]
TINY = ["--policy.d_model=32", "--policy.n_layers=2", "--policy.n_heads=2", "--policy.d_head=8",
        "--policy.d_inner=64", "--policy.mem_len=16", "--lanes=2", "--segment_len=8", "--progress=false"]


def test_policy_folder_drives_the_env_on_held_out_seeds(armdata_dataset, tmp_path):
    out = tmp_path / "policy"
    assert armdata_main(["pretrain", str(ROOT / "recipes/pretrain_grasp.yaml"), f"--dataset={armdata_dataset}",
                         "--epochs=1", f"--output={out}", *TINY]) == 0
    recorded = {e["seed"] for e in json.loads((armdata_dataset / "meta/armdata.json").read_text())["episodes"]}
    assert training_seeds(out) == recorded
    seeds = held_out_seeds(2, start=min(recorded), exclude=training_seeds(out))
    assert not set(seeds) & recorded
    env_cfg = policy_env_config(out, ["--task.max_seconds=1.5"])  # the dataset's env, shortened for the test
    assert env_cfg.task.name == "grasp" and env_cfg.sensors.noise_std > 0  # the recipe's sensors came along
    res = evaluate_closed_loop(out, env_cfg, seeds)
    assert [e.seed for e in res.episodes] == seeds
    assert all(e.steps == 15 for e in res.episodes) and 0.0 <= res.success_rate <= 1.0
    assert np.isfinite(res.decision_ms) and res.decision_ms > 0
    assert "grasp: " in res.summary()
