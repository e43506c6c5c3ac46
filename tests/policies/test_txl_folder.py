"""Hub-style policy folders: round trip, LeRobot's own loaders, raw sensors -> commands, and bad folders."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch
from policy_helpers import REPO, copy_folder, synthetic_episodes, tiny_policy_config

from armdata.cleaning import CleaningStats, OnlineCleaner
from armdata.constants import OBS_SENSORS, OBS_STATE
from policies.txl import TXLPolicy
from policies.txl.folder import PolicyFolderError, load_config, load_policy_folder


def _raw_episode():
    return synthetic_episodes(1, seed=5, length=(40, 41))[0]


def test_folder_holds_only_json_and_safetensors(policy_dir):
    names = sorted(p.name for p in policy_dir.iterdir())
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"} <= set(names)
    assert all(n.endswith((".json", ".safetensors")) for n in names), names
    assert json.loads((policy_dir / "config.json").read_text())["type"] == "txl"


def test_from_pretrained_gives_identical_outputs(policy_dir):
    torch.manual_seed(0)
    ref = TXLPolicy(tiny_policy_config(state_dim=7)).eval()  # same seed as the fixture's policy
    loaded = TXLPolicy.from_pretrained(policy_dir)
    assert not loaded.training
    x = torch.rand(2, 30, 7)
    with torch.no_grad():
        torch.testing.assert_close(loaded.model(x)[0], ref.model(x)[0], rtol=0, atol=0)
    for t in range(5):
        assert torch.equal(loaded.select_action({OBS_STATE: x[:, t]}), ref.select_action({OBS_STATE: x[:, t]}))


def test_lerobot_make_policy_and_processors_load_our_folder(policy_dir, synthetic_dataset):
    """LeRobot's own factory functions: PreTrainedConfig.from_pretrained, make_policy, make_pre_post_processors."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import get_policy_class, make_policy, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(policy_dir)
    assert cfg.type == "txl"
    assert get_policy_class("txl") is TXLPolicy
    cfg.pretrained_path = policy_dir
    meta = LeRobotDatasetMetadata("local/txl_synthetic", root=synthetic_dataset)
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(policy_dir))
    ours, ours_pre, ours_post = load_policy_folder(policy_dir)
    raw = _raw_episode()
    policy.reset()
    ours.reset()
    pre.reset()
    ours_pre.reset()
    for t in range(len(raw)):
        a = post(policy.select_action(pre({OBS_SENSORS: torch.from_numpy(raw[t])})))
        b = ours_post(ours.select_action(ours_pre({OBS_SENSORS: torch.from_numpy(raw[t])})))
        assert a.dtype == torch.int64 and a.shape == (1, 7)
        assert torch.equal(a, b)


def test_lerobot_make_policy_builds_a_fresh_policy_from_an_armdata_dataset(synthetic_dataset):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    meta = LeRobotDatasetMetadata("local/txl_synthetic", root=synthetic_dataset)
    cfg = make_policy_config("txl", d_model=32, n_layers=1, n_heads=2, d_head=8, d_inner=32, mem_len=8)
    policy = make_policy(cfg, ds_meta=meta)  # action_nvec comes from the dataset's meta/armdata.json
    assert policy.config.action_nvec == [11] * 6 + [2]
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats, dataset_meta=meta)
    batch = pre({OBS_SENSORS: torch.from_numpy(_raw_episode()[0])})
    assert post(policy.select_action(batch)).shape == (1, 7)


def test_preprocessor_turns_raw_sensors_into_the_datasets_state(policy_dir, synthetic_dataset):
    """The folder alone replays the dataset's cleaning: raw readings (with NaNs) -> the normalised state."""
    _, pre, post = load_policy_folder(policy_dir)
    meta = json.loads((synthetic_dataset / "meta" / "armdata.json").read_text())
    cleaner = OnlineCleaner(CleaningStats.from_dict(meta["cleaning"]))
    raw = _raw_episode()
    assert np.isnan(raw).any()
    pre.reset()
    for t in range(len(raw)):
        state = pre({OBS_SENSORS: torch.from_numpy(raw[t])})[OBS_STATE]
        np.testing.assert_allclose(state[0].numpy(), cleaner(raw[t]), rtol=0, atol=0)
    with pytest.raises(ValueError, match="out of range"):
        post(torch.tensor([[11, 0, 0, 0, 0, 0, 0]]))
    step = [s for s in post.steps if hasattr(s, "joint_deltas")][0]
    delta, closed = step.joint_deltas(np.array([5, 5, 5, 5, 5, 10, 1]))
    assert delta[0] == 0.0 and delta[5] == pytest.approx(0.06) and closed  # the codec's bins, from the folder


def test_dataset_batches_with_a_state_pass_through_the_preprocessor(policy_dir):
    _, pre, _ = load_policy_folder(policy_dir)
    x = torch.rand(7)
    out = pre({OBS_STATE: x})
    torch.testing.assert_close(out[OBS_STATE], x[None])


# --- bad folders ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("missing", ["config.json", "model.safetensors", "policy_preprocessor.json"])
def test_missing_file_is_named(policy_dir, tmp_path, missing):
    d = copy_folder(policy_dir, tmp_path / "bad")
    (d / missing).unlink()
    with pytest.raises(PolicyFolderError, match=missing):
        load_policy_folder(d)
    if missing != "policy_preprocessor.json":
        with pytest.raises(PolicyFolderError, match=missing):
            TXLPolicy.from_pretrained(d)


def test_weights_that_do_not_match_the_config_are_named(policy_dir, tmp_path):
    d = copy_folder(policy_dir, tmp_path / "bad")
    cfg = json.loads((d / "config.json").read_text())
    cfg["d_inner"] = 48
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(PolicyFolderError, match=r"fc1\.weight: \(64, 32\) in the file, \(48, 32\) for the config"):
        TXLPolicy.from_pretrained(d)
    cfg["d_inner"], cfg["n_layers"] = 64, 3
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(PolicyFolderError, match=r"missing tensors \['model\.layers\.2\."):
        TXLPolicy.from_pretrained(d)


def test_unknown_config_key_is_named(policy_dir, tmp_path):
    d = copy_folder(policy_dir, tmp_path / "bad")
    cfg = json.loads((d / "config.json").read_text())
    cfg["n_layer"] = 2
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(PolicyFolderError, match=r"unknown keys \['n_layer'\]"):
        TXLPolicy.from_pretrained(d)


def test_config_for_another_policy_type_is_named(policy_dir, tmp_path):
    d = copy_folder(policy_dir, tmp_path / "bad")
    cfg = json.loads((d / "config.json").read_text())
    cfg["type"] = "act"
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(PolicyFolderError, match="policy type 'act', not 'txl'"):
        load_config(d)
    from lerobot.policies.act.configuration_act import ACTConfig

    with pytest.raises(TypeError, match="needs a TXLConfig"):
        TXLPolicy(ACTConfig())


def test_invalid_config_value_is_named(policy_dir, tmp_path):
    d = copy_folder(policy_dir, tmp_path / "bad")
    cfg = json.loads((d / "config.json").read_text())
    cfg["gating"] = "highway"
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(PolicyFolderError, match="policy.gating='highway'"):
        TXLPolicy.from_pretrained(d)


def _with_config_keys(policy_dir, dst, **keys):
    """A copy of the folder whose config.json also holds `keys` (as a folder saved before an option was removed)."""
    d = copy_folder(policy_dir, dst)
    cfg = json.loads((d / "config.json").read_text())
    cfg.update(keys)
    (d / "config.json").write_text(json.dumps(cfg))
    return d


def test_removed_options_at_their_old_defaults_are_dropped_with_a_log_line(policy_dir, tmp_path, caplog):
    """A folder saved before options were removed holds their keys at the values that meant "off": it loads (both
    loaders), says so once per key, and acts exactly as the folder without them."""
    from policies.txl.configuration_txl import REMOVED_FIELDS

    old = _with_config_keys(policy_dir, tmp_path / "old", action_head="factorised", kin_frame="world")
    assert REMOVED_FIELDS["action_head"] == "factorised" and REMOVED_FIELDS["kin_frame"] == "world"
    with caplog.at_level(logging.INFO, logger="policies.txl"):
        policy, pre, post = load_policy_folder(old)
    dropped = [r.getMessage() for r in caplog.records if "dropping" in r.getMessage()]
    assert any("policy.action_head='factorised'" in m for m in dropped), dropped
    assert any("policy.kin_frame='world'" in m for m in dropped), dropped
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="policies.txl"):
        hub = TXLPolicy.from_pretrained(old)
    assert any("action_head" in r.getMessage() for r in caplog.records)
    ref, ref_pre, ref_post = load_policy_folder(policy_dir)
    for name, v in vars(ref.config).items():
        if name != "pretrained_path":
            assert getattr(policy.config, name) == v, name
    raw = _raw_episode()
    for p in (policy, hub, ref):
        p.reset()
    pre.reset()
    ref_pre.reset()
    for t in range(len(raw)):
        want = ref_post(ref.select_action(ref_pre({OBS_SENSORS: torch.from_numpy(raw[t])})))
        got = post(policy.select_action(pre({OBS_SENSORS: torch.from_numpy(raw[t])})))
        assert torch.equal(got, want)
    x = torch.rand(2, 10, 7)
    with torch.no_grad():
        torch.testing.assert_close(hub.model(x)[0], ref.model(x)[0], rtol=0, atol=0)


@pytest.mark.parametrize("key, value", [("action_head", "autoregressive"), ("kin_capsules", True)])
def test_a_removed_option_that_was_on_is_refused_by_name(policy_dir, tmp_path, key, value):
    old = _with_config_keys(policy_dir, tmp_path / "old", **{key: value})
    says = rf"policy\.{key}={value!r} is an option that no longer exists"
    with pytest.raises(PolicyFolderError, match=says):
        load_policy_folder(old)
    with pytest.raises(PolicyFolderError, match=says):
        TXLPolicy.from_pretrained(old)
    with pytest.raises(PolicyFolderError, match=says):
        load_config(old)


def test_pretrain_refuses_a_bad_combination_before_reading_any_data(tmp_path, capsys):
    """policy.shield without policy.kinematics: refused when the recipe is parsed, before the (here missing)
    dataset is opened, and nothing is written."""
    from armdata.cli import main as armdata_main

    out = tmp_path / "o"
    rc = armdata_main(["pretrain", str(REPO / "recipes/pretrain_grasp.yaml"), f"--dataset={tmp_path / 'nothing'}",
                       f"--output={out}", "--policy.shield=true"])
    err = capsys.readouterr().err
    assert rc != 0
    assert "policy.shield" in err and "policy.kinematics" in err, err
    assert "is not an armdata dataset" not in err and "nothing" not in err, err
    assert not out.exists()


def test_lerobot_discovers_the_policy_through_discover_packages_path(policy_dir):
    """A fresh interpreter knows no 'txl' until LeRobot's plugin loader imports `policies.txl`
    (what `--policy.discover_packages_path=policies.txl` does in lerobot-train / lerobot-eval)."""
    import os
    import subprocess
    import sys

    code = (
        "from lerobot.configs.policies import PreTrainedConfig\n"
        "assert 'txl' not in PreTrainedConfig.get_known_choices()\n"
        "from lerobot.configs.parser import load_plugin\n"
        "load_plugin('policies.txl')\n"
        "from lerobot.policies.factory import get_policy_class\n"
        f"cfg = PreTrainedConfig.from_pretrained({str(policy_dir)!r})\n"
        f"p = get_policy_class(cfg.type).from_pretrained({str(policy_dir)!r})\n"
        "print(type(p).__module__, type(p).__name__)\n"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "policies.txl.modeling_txl TXLPolicy" in out.stdout
