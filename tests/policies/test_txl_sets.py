"""The optional set encoder (policy.set_inputs): obstacle slots through one shared encoder, pooled."""

from __future__ import annotations

import json

import pytest
import torch
from policy_helpers import REPO, TINY_TRAINING, tiny_policy_config

from armdata.errors import ConfigError
from policies.txl import TXLPolicy
from policies.txl.configuration_txl import set_index_from_names
from policies.txl.encoders import SetEncoder

# a PathPlanning-like state: goal, three obstacle slots, start (the channel names armdata's env writes)
NAMES = ([f"goal_pos.{a}" for a in "xyz"] + [f"obstacle{k}.{a}" for k in range(3) for a in "xyzr"]
         + [f"start_pos.{a}" for a in "xyz"] + ["joint_cmd.j1"])
SETS = dict(set_inputs=["obstacle"], set_dim=16, set_index=set_index_from_names(["obstacle"], NAMES))


def _policy(seed: int = 0, **kw) -> TXLPolicy:
    torch.manual_seed(seed)
    return TXLPolicy(tiny_policy_config(state_dim=len(NAMES), **SETS, **kw)).eval()


def test_set_index_groups_numbered_channels_by_element():
    assert set_index_from_names(["obstacle"], NAMES) == [[3, 4, 5, 6], [7, 8, 9, 10], [11, 12, 13, 14]]
    assert set_index_from_names([], NAMES) == []
    with pytest.raises(ConfigError, match=r"'obstakle'.*\['obstacle'\]"):  # names the prefixes there are
        set_index_from_names(["obstakle"], NAMES)
    with pytest.raises(ConfigError, match="same fields"):
        set_index_from_names(["obstacle", "target"], NAMES + ["target0.x"])


def test_set_features_do_not_depend_on_which_slot_an_element_is_in():
    torch.manual_seed(0)
    enc = SetEncoder(tiny_policy_config(state_dim=len(NAMES), **SETS))
    x = torch.rand(5, len(NAMES))
    swapped = x.clone()
    swapped[:, 3:7], swapped[:, 11:15] = x[:, 11:15], x[:, 3:7]  # obstacles 0 and 2 trade slots
    out = enc(x)
    assert out.shape == (5, 2 * 16)
    torch.testing.assert_close(enc(swapped), out, rtol=0, atol=1e-6)
    moved = x.clone()
    moved[:, 4] += 0.3  # one obstacle moves: the features change
    assert not torch.allclose(enc(moved), out, atol=1e-4)


@pytest.mark.parametrize("mem_len", [64, 0])
def test_one_step_cache_equals_the_full_forward_with_sets(mem_len):
    p = _policy(mem_len=mem_len)
    x = torch.rand(3, 40, len(NAMES))
    with torch.no_grad():
        full = p.model(x)[0] if mem_len else torch.cat([p.model(x[:, t:t + 1])[0] for t in range(40)], 1)
    p.reset()
    steps = torch.stack([p.actors[0].logits(x[:, t], None, p.config) for t in range(40)], 1)
    assert (steps - full).abs().max().item() < 1e-5


def test_set_policy_folder_round_trip(tmp_path):
    p = _policy()
    p.save_pretrained(tmp_path / "policy")
    loaded = TXLPolicy.from_pretrained(tmp_path / "policy")
    assert loaded.config.set_index == SETS["set_index"] and loaded.config.set_inputs == ["obstacle"]
    x = torch.rand(2, 20, len(NAMES))
    with torch.no_grad():
        torch.testing.assert_close(loaded.model(x)[0], p.model(x)[0], rtol=0, atol=0)


def test_bad_set_configs_are_named():
    with pytest.raises(ConfigError, match="policy.set_index"):
        tiny_policy_config(state_dim=len(NAMES), set_inputs=["obstacle"], set_index=[[3, 4], [5]])
    with pytest.raises(ConfigError, match="set_index is empty"):
        tiny_policy_config(state_dim=len(NAMES), set_inputs=["obstacle"]).validate_features()
    with pytest.raises(ConfigError, match="beyond the state"):
        tiny_policy_config(state_dim=len(NAMES), set_inputs=["obstacle"], set_index=[[3, 40]]).validate_features()


def test_pretrain_fills_the_set_index_from_a_path_planning_dataset_and_the_folder_drives_the_env(
        path_planning_dataset, path_planning_policy, tmp_path, capsys):
    """End to end: a real PathPlanning build, the shipped recipe's `set_inputs: [obstacle]`, lerobot's config
    loader, a rollout."""
    from lerobot.configs.policies import PreTrainedConfig

    from armdata.cli import main as armdata_main
    from policies.txl.closed_loop import evaluate_closed_loop, held_out_seeds, policy_env_config

    data, out = path_planning_dataset, path_planning_policy
    cfg = PreTrainedConfig.from_pretrained(out)  # lerobot's own loader parses the nested index
    assert cfg.type == "txl" and cfg.set_inputs == ["obstacle"] and len(cfg.set_index) == 5  # n_obstacles max 5
    assert all(len(r) == 4 for r in cfg.set_index)
    names = json.loads((out / "training" / "dataset_meta.json").read_text())["state_names"]
    assert [names[i] for i in cfg.set_index[1]] == [f"obstacle1.{a}" for a in "xyzr"]
    env_cfg = policy_env_config(out, ["--task.max_seconds=1.0"])
    res = evaluate_closed_loop(out, env_cfg, held_out_seeds(1))
    assert len(res.episodes) == 1 and 1 <= res.episodes[0].steps <= 10
    capsys.readouterr()
    recipe = str(REPO / "recipes/pretrain_path_planning.yaml")
    assert armdata_main(["pretrain", recipe, f"--dataset={data}", "--epochs=1", f"--output={tmp_path / 'x'}",
                         *TINY_TRAINING, "--policy.set_inputs=[obstacles]"]) != 0
    assert "set_inputs entry 'obstacles'" in capsys.readouterr().err
