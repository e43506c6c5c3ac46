"""The closed-loop helper: a policy folder alone drives the simulator from raw sensor readings."""

from __future__ import annotations

import json

import numpy as np

from policies.txl.closed_loop import evaluate_closed_loop, held_out_seeds, policy_env_config, training_seeds


def test_policy_folder_drives_the_env_on_held_out_seeds(armdata_dataset, trained_policy):
    out = trained_policy  # trained on the real armdata dataset (the build recipe is shipped, or this skips)
    recorded = {e["seed"] for e in json.loads((armdata_dataset / "meta/armdata.json").read_text())["episodes"]}
    assert training_seeds(out) == recorded
    seeds = held_out_seeds(2, start=min(recorded), exclude=training_seeds(out))
    assert not set(seeds) & recorded
    env_cfg = policy_env_config(out, ["--task.max_seconds=1.5"])  # the dataset's env, shortened for the test
    assert env_cfg.task.name == "grasp" and env_cfg.sensors.noise_std > 0  # the recipe's sensors came along
    res = evaluate_closed_loop(out, env_cfg, seeds)
    assert [e.seed for e in res.episodes] == seeds
    assert all(1 <= e.steps <= 15 for e in res.episodes) and 0.0 <= res.success_rate <= 1.0
    assert np.isfinite(res.decision_ms) and res.decision_ms > 0
    assert "grasp: " in res.summary()
