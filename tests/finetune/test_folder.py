"""Fine-tuned folders: hub-style (JSON and safetensors only), loaded the same by `DQNPolicy.from_pretrained`, by
LeRobot's own factory (`PreTrainedConfig.from_pretrained`, `make_policy`, `make_pre_post_processors`) and by
`armdata eval FOLDER` (armdata/cli.py dispatches on the config type), for every init; bad folders named."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from finetune_helpers import REPO, raw_episodes

from armdata.cli import load_txl_controller
from armdata.constants import OBS_SENSORS
from armdata.errors import ConfigError
from policies.dqn import DQNPolicy
from policies.dqn.controller import DQNController
from policies.dqn.folder import PolicyFolderError, grow_from_txl, load_config, load_folder, save_folder

GRASP = REPO / "pretrained" / "grasp"


def _changed(policy) -> None:
    """Give the Q-head weights that move its outputs (the zero correction layer starts to matter)."""
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in policy.q.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))


@pytest.mark.parametrize("init", ["pretrained", "scratch", "mlp"])
def test_a_saved_folder_loads_with_identical_commands_everywhere(init, tmp_path, grasp_dataset):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import get_policy_class, make_policy, make_pre_post_processors

    policy, pre, post = grow_from_txl(GRASP, init, seed=1)
    _changed(policy)
    meta = json.loads((GRASP / "training" / "dataset_meta.json").read_text())
    out = save_folder(tmp_path / "tuned", policy, pre, post, {"dataset_meta.json": meta})
    names = sorted(p.name for p in out.iterdir() if p.is_file())
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"} <= set(names)
    assert all(n.endswith((".json", ".safetensors")) for n in names), names
    assert json.loads((out / "config.json").read_text())["type"] == "txl_dqn"
    assert load_config(out).q_trunk == ("mlp" if init == "mlp" else "txl")

    cfg = PreTrainedConfig.from_pretrained(out)
    assert cfg.type == "txl_dqn" and get_policy_class("txl_dqn") is DQNPolicy
    cfg.pretrained_path = out
    lerobot_policy = make_policy(cfg, ds_meta=LeRobotDatasetMetadata("local/grasp", root=grasp_dataset))
    lpre, lpost = make_pre_post_processors(cfg, pretrained_path=str(out))
    ours = load_txl_controller(str(out), {})  # what `armdata eval FOLDER` is handed
    assert isinstance(ours, DQNController)
    ref = DQNController(policy, pre, post)
    raw = raw_episodes(grasp_dataset)[0]
    for ctrl in (ours, ref):
        ctrl.reset()
    lerobot_policy.reset()
    lpre.reset()
    for obs in raw:
        a, b = ours(obs), ref(obs)
        c = lpost(lerobot_policy.select_action(lpre({OBS_SENSORS: torch.from_numpy(obs)})))[0].numpy()
        assert (a == b).all() and (a == c).all()


def test_armdata_eval_runs_a_fine_tuned_folder(tmp_path):
    from armdata.cli import main

    policy, pre, post = grow_from_txl(GRASP)
    meta = json.loads((GRASP / "training" / "dataset_meta.json").read_text())
    out = save_folder(tmp_path / "tuned", policy, pre, post, {"dataset_meta.json": meta})
    assert main(["eval", str(out), "--task", "grasp", "--episodes", "2", "--workers", "1", "--output",
                 str(tmp_path / "eval")]) == 0
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert len(info["per_episode"]) == 2
    assert main(["eval", str(out), "--task", "grasp", "--episodes", "1", "--policy.decode=argmax", "--output",
                 str(tmp_path / "eval2")]) == 2  # a Q-policy's acting-only fields are the shield's alone
    assert main(["eval", str(out), "--task", "grasp", "--episodes", "1", "--policy.shield=true", "--output",
                 str(tmp_path / "eval2")]) == 2  # and Grasp has no obstacles to shield against
    rrd = tmp_path / "q.rrd"  # --rerun records the Q-values it acted on, one series per bin of each branch
    assert main(["eval", str(out), "--task", "grasp", "--episodes", "1", "--workers", "1", "--output",
                 str(tmp_path / "eval3"), "--rerun", str(rrd)]) == 0
    import rerun.chunk as ch

    reader = ch.RrdReader(rrd)
    (store,) = reader.recordings()
    entities = {c.entity_path for c in reader.stream(store=store).to_chunks()}
    assert {"/episode_0/policy/q_values/j1", "/episode_0/policy/q_values/gripper"} <= entities, sorted(entities)


def test_the_controller_keeps_the_q_values_it_acted_on(grasp_dataset):
    policy, pre, post = grow_from_txl(GRASP)
    ctrl = DQNController(policy, pre, post)
    ctrl.reset()
    raw = raw_episodes(grasp_dataset)[0][0]
    assert ctrl.output() is None
    ctrl.keep_output = True
    command = ctrl(raw)
    kind, q = ctrl.output()
    assert kind == "q_values" and [len(x) for x in q] == policy.config.action_nvec
    # the pretrained start acts by the prior's argmax: the greedy bin of every branch is the command sent
    assert [int(x.argmax()) for x in q] == command.tolist()


def test_bad_folders_are_named(tmp_path):
    out = tmp_path / "tuned"
    policy, pre, post = grow_from_txl(GRASP)
    save_folder(out, policy, pre, post)
    cfg = json.loads((out / "config.json").read_text())
    (out / "config.json").write_text(json.dumps({**cfg, "q_hiden": 3}))
    with pytest.raises(PolicyFolderError, match="unknown keys \\['q_hiden'\\]"):
        load_folder(out)
    (out / "config.json").write_text(json.dumps({**cfg, "q_trunk": "lstm"}))
    with pytest.raises(PolicyFolderError, match="policy.q_trunk='lstm' is invalid"):
        load_folder(out)
    with pytest.raises(PolicyFolderError, match="not 'txl_dqn'"):
        load_config(GRASP)
    (out / "config.json").write_text(json.dumps({**cfg, "q_hidden": 64}))
    with pytest.raises(PolicyFolderError, match="shapes do not match"):
        load_folder(out)


def test_a_q_policy_acts_alone_unless_asked_and_refuses_a_prior_without_a_trunk():
    from policies.dqn.folder import q_config
    from policies.txl.folder import load_config as load_txl_config

    txl = load_txl_config(REPO / "pretrained" / "path_planning")
    assert txl.shield  # the shipped PathPlanning config has one; the Q-policy acts alone unless shield=True
    assert not q_config(txl, "pretrained").shield
    assert q_config(txl, "pretrained", shield=True).shield
    with pytest.raises(ConfigError, match="q_prior=true needs policy.q_trunk='txl'"):
        q_config(txl, "mlp", q_prior=True)


def test_a_folder_write_is_all_or_nothing(tmp_path, monkeypatch):
    """A write that fails half-way leaves the previous folder whole (and no temporary folder is taken for it)."""
    out = tmp_path / "tuned"
    policy, pre, post = grow_from_txl(GRASP)
    save_folder(out, policy, pre, post)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}

    def broken(self, path):
        raise OSError("disk full")

    monkeypatch.setattr(type(post), "save_pretrained", broken)
    _changed(policy)
    with pytest.raises(OSError, match="disk full"):
        save_folder(out, policy, pre, post)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    shutil.rmtree(tmp_path / ".tuned.tmp", ignore_errors=True)
