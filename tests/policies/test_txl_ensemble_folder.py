"""`armdata ensemble` joins trained folders of one model into one hub-style folder (config.ensemble > 1) that acts
exactly as the same folders given to `closed_loop` as an ensemble, loads through lerobot, holds out every member's
training seeds, and refuses what it cannot be: members of another model or processors, and training."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from policy_helpers import tiny_policy_config
from test_txl_ensemble import drive, perturbed_copy

from armdata.cli import main as armdata_main
from armdata.errors import ConfigError
from policies.txl.closed_loop import (
    EnsembleController,
    TXLController,
    evaluate_closed_loop,
    held_out_seeds,
    policy_env_config,
    training_seeds,
)
from policies.txl.ensemble import join_folders
from policies.txl.folder import PolicyFolderError
from policies.txl.modeling_txl import TXLPolicy


@pytest.fixture
def joined(path_planning_policy, tmp_path):
    b = perturbed_copy(path_planning_policy, tmp_path / "b")
    c = perturbed_copy(path_planning_policy, tmp_path / "c", seed=2)
    return [path_planning_policy, b, c], join_folders([path_planning_policy, b, c], tmp_path / "ens")


@pytest.mark.parametrize("acting", [{"shield": False, "decode": "expected"}, {"shield": True, "decode": "argmax"}])
def test_ensemble_folder_acts_as_its_members_given_to_closed_loop(joined, acting):
    members, folder = joined
    env_cfg = policy_env_config(folder)
    one, many = TXLController(folder, overrides=acting), EnsembleController(members, overrides=acting)
    alone = TXLController(members[0], overrides=acting)
    assert one.policy.config.ensemble == 3 and len(one.policy.members) == 2
    differs = 0
    for seed in held_out_seeds(2):
        _, got = drive(one, env_cfg, seed, 25)
        _, want = drive(many, env_cfg, seed, 25)
        _, first = drive(alone, env_cfg, seed, 25)
        assert np.array_equal(np.stack(got), np.stack(want))
        differs += len(first) != len(got) or not np.array_equal(np.stack(first), np.stack(got))
    assert differs > 0  # the members change what the first alone would do


def test_lerobot_loads_the_ensemble_folder_with_every_network(joined):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class
    from safetensors import safe_open

    import policies.txl  # noqa: F401  (registers "txl")

    members, folder = joined
    cfg = PreTrainedConfig.from_pretrained(folder)
    assert cfg.type == "txl" and cfg.ensemble == 3
    policy = get_policy_class(cfg.type).from_pretrained(folder, config=cfg)
    with safe_open(str(folder / "model.safetensors"), framework="pt") as f:
        keys = set(f.keys())
    assert any(k.startswith("members.1.model.") for k in keys) and any(k.startswith("model.") for k in keys)
    # each network's weights are its member folder's
    for i, m in enumerate(members):
        want = TXLPolicy.from_pretrained(m).state_dict()
        got = policy.state_dict() if i == 0 else policy.members[i - 1].state_dict()
        assert {k: v.shape for k, v in got.items() if not k.startswith("members.")} == {
            k: v.shape for k, v in want.items()}
        assert all(torch.equal(got[k], v) for k, v in want.items())
    # and nothing else changed: the processors are the first member's
    assert (folder / "policy_preprocessor.json").read_bytes() == (members[0] / "policy_preprocessor.json").read_bytes()
    report = json.loads((folder / "training" / "ensemble.json").read_text())
    assert [m["folder"] for m in report["members"]] == [str(m) for m in members]


def test_ensemble_folder_holds_out_every_members_seeds(path_planning_policy, tmp_path):
    b = perturbed_copy(path_planning_policy, tmp_path / "b")
    meta = json.loads((b / "training" / "dataset_meta.json").read_text())
    meta["seeds"] = sorted(set(meta["seeds"]) | {1_000_000, 1_000_002})  # b saw two of the held-out seeds
    (b / "training" / "dataset_meta.json").write_text(json.dumps(meta))
    folder = join_folders([path_planning_policy, b], tmp_path / "ens")
    assert training_seeds(folder) == training_seeds(path_planning_policy) | training_seeds(b)
    env_cfg = policy_env_config(folder, ["--task.max_seconds=1.0"])
    res = evaluate_closed_loop(folder, env_cfg, episodes=2)
    assert [e.seed for e in res.episodes] == [1_000_001, 1_000_003]


def test_joining_misfits_is_refused_by_name(path_planning_policy, policy_dir, tmp_path, capsys):
    b = perturbed_copy(path_planning_policy, tmp_path / "b")
    with pytest.raises(PolicyFolderError, match="at least 2 policy folders"):
        join_folders([path_planning_policy], tmp_path / "e1")
    with pytest.raises(PolicyFolderError, match=f"{policy_dir} does not fit an ensemble with .*another model"):
        join_folders([path_planning_policy, policy_dir], tmp_path / "e2")
    assert not (tmp_path / "e2").exists() and not (tmp_path / ".e2.tmp").exists()  # nothing half-written
    other = perturbed_copy(path_planning_policy, tmp_path / "other")
    pre = json.loads((other / "policy_preprocessor.json").read_text())
    pre["steps"].reverse()
    (other / "policy_preprocessor.json").write_text(json.dumps(pre))
    with pytest.raises(PolicyFolderError, match="its policy_preprocessor.json differs"):
        join_folders([path_planning_policy, other], tmp_path / "e3")
    with pytest.raises(PolicyFolderError, match="is one of the members"):
        join_folders([path_planning_policy, b], b)
    join_folders([path_planning_policy, b], tmp_path / "e4")
    with pytest.raises(PolicyFolderError, match="exists: choose another folder, or pass --force"):
        join_folders([path_planning_policy, b], tmp_path / "e4")
    with pytest.raises(PolicyFolderError, match="is itself an ensemble of 2"):
        join_folders([tmp_path / "e4", b], tmp_path / "e5")
    # the command line: the same message, exit status 2; --force replaces
    capsys.readouterr()
    args = ["ensemble", f"--policy={path_planning_policy}", f"--policy={b}", f"--output={tmp_path / 'e4'}"]
    assert armdata_main(args) == 2 and "pass --force" in capsys.readouterr().err
    assert armdata_main(args + ["--force"]) == 0 and "ensemble of 2" in capsys.readouterr().out


def test_an_ensemble_does_not_train(path_planning_policy, tmp_path):
    with pytest.raises(ConfigError, match="policy.ensemble=0 is invalid"):
        tiny_policy_config(ensemble=0)
    policy = TXLPolicy(tiny_policy_config(ensemble=2))
    states, actions = torch.rand(2, 5, 7), torch.zeros(2, 5, 7, dtype=torch.long)
    with pytest.raises(ConfigError, match="join them with `armdata ensemble`"):
        policy.forward_segment(states, actions, torch.ones(2, 5, dtype=torch.bool), None)
    with pytest.raises(ConfigError, match="join them with `armdata ensemble`"):
        policy.forward({"observation.state": states, "action": actions})
    from policies.txl.train import init_weights

    folder = join_folders([path_planning_policy, perturbed_copy(path_planning_policy, tmp_path / "b")],
                          tmp_path / "ens")
    one = TXLPolicy.from_pretrained(path_planning_policy)
    with pytest.raises(ConfigError, match="ensemble: folder 2, recipe 1"):
        init_weights(one, folder)
