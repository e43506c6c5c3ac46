"""A Q-policy acting through the collision shield (`armdata finetune --shield=true`, `policy.shield` of a fine-tuned
folder): grown from the shipped DynamicObstacles folder, it acts at step 0 exactly as that folder acts with its
shield; an actor's lanes send what the policy sends; the shield is opt-in and refused where it cannot work."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from finetune_helpers import REPO, closed_loop_differ

from armdata.errors import ConfigError
from policies.dqn.controller import DQNController
from policies.dqn.folder import grow_from_txl, q_config, save_folder
from policies.txl.controller import TXLController

DO = REPO / "pretrained" / "dynamic_obstacles"


def test_at_step_0_the_shielded_q_policy_acts_as_the_shielded_pretrained_folder():
    """The pretrained folder drives with its shield (escape check, unsticking); the Q-policy sees the same
    observations and answers the same command at every step, including the steps where the shield replaced the
    greedy command (it ranks its alternatives by the pretrained network's scores, as the folder's shield does)."""
    ref = TXLController(DO)
    assert ref.policy.config.shield and ref.policy.config.shield_escape > 0
    ours = DQNController(*grow_from_txl(DO, shield=True))
    differ, total = closed_loop_differ(ref, ours, DO, range(1_000_000, 1_000_004))
    same, joints = ours.policy.agreement  # the commands sent against the unshielded greedy ones
    assert total >= 7 * 200 and differ == 0, f"{differ} of {total} joint commands differ"
    assert same < joints, "the shield never replaced a command: the test saw nothing of it"


def test_an_actor_sends_what_the_shielded_policy_sends(tmp_path):
    """Two lanes whose episodes end apart, no exploration: every command a lane sent (and replay holds) is the one
    the saved folder's policy, reset at that episode's start, gives for the same states."""
    from armdata.constants import OBS_STATE
    from policies.dqn.actors import ActorSpec, Exploration, Worker
    from policies.dqn.folder import load_folder
    from policies.dqn.train import Setup, parse

    cfg = parse(str(REPO / "recipes/finetune_dynamic_obstacles.yaml"), ["--lanes=2", "--shield=true"])
    save_folder(tmp_path / "q", *grow_from_txl(DO, shield=True))
    worker = Worker(ActorSpec(policy_dir=str(tmp_path / "q"), env=Setup.of(cfg).env, gamma=cfg.gamma,
                              n_step=cfg.n_step, lanes=2, seed=0), 0, 1)
    try:
        rnd = worker.collect(None, Exploration("nudge", 0.0), 160, keep_episodes=True)
    finally:
        worker.close()
    kept = [e for e in rnd.episodes if e.states is not None]
    assert len({e.steps for e in rnd.episodes}) >= 2 and kept  # ended apart; the successful ones kept
    policy, _, _ = load_folder(tmp_path / "q")
    for e in kept:
        policy.reset()
        with torch.inference_mode():
            sent = np.stack([policy.select_action({OBS_STATE: torch.from_numpy(s[None])})[0].numpy()
                             for s in e.states])
        assert np.array_equal(sent, e.actions), f"seed {e.seed}: {int((sent != e.actions).sum())} differ"
    assert policy.agreement[0] < policy.agreement[1]  # the shield acted in these episodes


def test_the_shield_is_opt_in_and_refused_where_it_cannot_work():
    from policies.dqn.train import parse
    from policies.txl.folder import load_config as load_txl_config

    txl = load_txl_config(DO)
    assert txl.shield and not q_config(txl, "pretrained").shield  # the folder's shield: only when asked for
    on = q_config(txl, "pretrained", shield=True)
    assert on.shield and (on.shield_escape, on.shield_lookahead) == (txl.shield_escape, txl.shield_lookahead)
    with pytest.raises(ConfigError, match="shield=true needs policy.q_trunk='txl'"):
        q_config(txl, "mlp", shield=True)
    with pytest.raises(ConfigError, match="policy.shield=true needs policy.kinematics=true"):  # Grasp has no obstacles
        q_config(load_txl_config(REPO / "pretrained" / "grasp"), "pretrained", shield=True)
    with pytest.raises(ConfigError, match="shield=true is invalid with init='mlp'"):
        parse(str(REPO / "recipes/finetune_dynamic_obstacles.yaml"), ["--shield=true", "--init=mlp"])
    ctrl = DQNController(*grow_from_txl(DO, shield=True))
    assert ctrl.policy.config.shield


def test_a_fine_tuned_folder_acts_with_other_shield_fields_and_no_other(tmp_path):
    from policies.dqn.controller import load_controller

    out = save_folder(tmp_path / "q", *grow_from_txl(DO, shield=True))
    assert not load_controller(out, {"shield": False}).policy.config.shield
    assert load_controller(out, {"shield_escape": 2}).policy.config.shield_escape == 2
    with pytest.raises(ConfigError, match="--policy.decode is invalid for the Q-policy folder .*allowed shield"):
        load_controller(out, {"decode": "argmax"})
    with pytest.raises(ConfigError, match="shield_escape"):
        load_controller(out, {"shield_escape": -1})
    assert dataclasses.asdict(load_controller(out).policy.config) == dataclasses.asdict(
        DQNController.from_folder(out).policy.config)
