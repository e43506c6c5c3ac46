"""Tabular Q-learning baseline: the update rule exactly on a tiny chain MDP, the saved table round-trips, the
D-H kinematics it reads the TCP from match the simulator, and the controller runs the task from the raw vector
alone (no env reference; a fresh controller given only the recorded raw vectors answers the same)."""

from __future__ import annotations

import numpy as np
import pytest

from armdata.baselines.qlearning import (
    TABLE_DIR_ENV,
    Discretiser,
    QLearningController,
    QSpec,
    QTable,
    baseline_env_config,
    q_update,
    table_path,
    train,
)
from armdata.cli import main
from armdata.envs import make_env
from armdata.errors import ConfigError
from armdata.eval import BASELINES, evaluate


def test_q_update_on_a_chain_mdp_exactly():
    # states 0 -> 1 -> 2 (terminal); action 0 moves right, action 1 stays; +10 on reaching 2
    Q = np.zeros((3, 2))
    assert q_update(Q, 1, 0, 10.0, 2, True, alpha=0.5, gamma=0.9) == 10.0
    assert Q[1, 0] == 5.0
    q_update(Q, 0, 0, 0.0, 1, False, alpha=0.5, gamma=0.9)
    assert Q[0, 0] == pytest.approx(0.5 * 0.9 * 5.0)  # bootstraps from max_a Q[1, a]
    q_update(Q, 1, 0, 10.0, 2, True, alpha=0.5, gamma=0.9)
    assert Q[1, 0] == 7.5  # terminal: no bootstrap, even though Q[2] is never read
    Q[2] = 100.0
    q_update(Q, 1, 1, 0.0, 2, True, alpha=1.0, gamma=0.9)
    assert Q[1, 1] == 0.0
    # swept to convergence: Q* of the chain
    Q = np.zeros((3, 2))
    for _ in range(200):
        for s, a, r, s2, term in ((0, 0, 0.0, 1, False), (0, 1, 0.0, 0, False), (1, 0, 10.0, 2, True),
                                  (1, 1, 0.0, 1, False)):
            q_update(Q, s, a, r, s2, term, alpha=0.5, gamma=0.9)
    np.testing.assert_allclose(Q[:2], [[9.0, 8.1], [10.0, 9.0]], atol=1e-9)


@pytest.mark.parametrize("task", ["grasp", "path_planning", "dynamic_obstacles", "delayed_reach"])
def test_the_tcp_from_dh_kinematics_is_the_simulators(task):
    env = make_env(baseline_env_config(task))
    obs, _ = env.reset(seed=7)
    spec = QSpec.for_env(env)
    d = Discretiser(spec)
    s, ctx = d.observe(obs)
    p = env.unwrapped.physics
    np.testing.assert_allclose(ctx["tcp"], p.data.site_xpos[p.tcp], atol=1e-6)  # servos at their targets at reset
    assert 0 <= s < spec.n_states
    for a in range(len(spec.actions)):
        cmd = d.command(a, ctx)
        assert cmd.shape == (7,) and env.action_space.contains(cmd)


def test_a_move_goes_the_way_it_says():
    env = make_env(baseline_env_config("path_planning"))
    obs, _ = env.reset(seed=3)
    d = Discretiser(QSpec.for_env(env))
    _, ctx = d.observe(obs)
    p0 = ctx["tcp"]
    for _ in range(3):
        obs, *_ = env.step(d.command(d.spec.actions.index("-z"), ctx))
        _, ctx = d.observe(obs)
    moved = ctx["tcp"] - p0
    assert moved[2] < -0.04 and np.abs(moved[:2]).max() < 0.02


def test_the_saved_table_round_trips(tmp_path):
    table = train("grasp", 2, chunk=1)
    assert table.training["seeds"] == [0, 1] and len(table.training["curve"]) == 2
    path = table.save(tmp_path / "t.npz")
    back = QTable.load(path)
    np.testing.assert_array_equal(back.q, table.q.astype(np.float32))
    np.testing.assert_array_equal(back.counts, table.counts)
    assert back.spec == table.spec and back.training == table.training
    assert not list(tmp_path.glob(".*tmp"))
    assert path.stat().st_size < 1_000_000


def test_training_on_held_out_seeds_is_refused():
    with pytest.raises(ConfigError, match="held-out"):
        train("grasp", 5, seed=999_998)


def test_the_controller_runs_from_the_raw_vector_only(tmp_path, monkeypatch):
    env = make_env(baseline_env_config("dynamic_obstacles"))
    spec = QSpec.for_env(env)
    rng = np.random.default_rng(0)
    table = QTable(spec, rng.normal(size=(spec.n_states, len(spec.actions))),
                   np.zeros((spec.n_states, len(spec.actions)), dtype=np.int64), {"episodes": 0})
    table.save(table_path("dynamic_obstacles", tmp_path))
    monkeypatch.setenv(TABLE_DIR_ENV, str(tmp_path))
    assert BASELINES["qlearning"].factory is QLearningController
    res = evaluate(QLearningController, baseline_env_config("dynamic_obstacles"), [1_000_000, 1_000_001])
    assert len(res.episodes) == 2 and all(e.steps > 0 for e in res.episodes)

    ctrl = QLearningController(env)
    env_objects = (type(env), type(env.unwrapped), type(env.unwrapped.physics), type(env.unwrapped.task))
    assert not any(isinstance(v, env_objects) for v in vars(ctrl).values())
    assert not any(isinstance(v, env_objects) for v in vars(ctrl.disc).values())
    # record the raw vectors it saw and the commands it gave; a fresh controller built from the table alone
    # (no env at all) answers the same for the same raw vectors
    raws, cmds = [], []
    obs, _ = env.reset(seed=1_000_000)
    ctrl.reset()
    for _ in range(40):
        cmd = ctrl(obs)
        raws.append(obs.copy())
        cmds.append(cmd)
        obs, _, term, trunc, _ = env.step(cmd)
        if term or trunc:
            break
    fresh = QLearningController(table=QTable.load(table_path("dynamic_obstacles", tmp_path)))
    fresh.reset()
    assert all(np.array_equal(fresh(r), c) for r, c in zip(raws, cmds))


def test_delayed_reach_latches_the_cue_in_its_first_second():
    env = make_env(baseline_env_config("delayed_reach", ["--env.task.delay_s=2"]))
    d = Discretiser(QSpec.for_env(env))
    obs, _ = env.reset(seed=5)
    d.observe(obs)
    assert d.cued == env.unwrapped.task.cued
    for _ in range(15):  # past the cue window: the cue channels are dark, the latched cue stays
        obs, *_ = env.step(env.unwrapped.codec.hold())
        d.observe(obs)
    assert not obs[d.ix_cue].any() and d.cued == env.unwrapped.task.cued


def test_a_missing_table_says_how_to_train_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(TABLE_DIR_ENV, str(tmp_path))
    assert main(["eval", "qlearning", "--task", "grasp", "--episodes", "1", "--output", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "armdata train-baseline qlearning --task grasp" in err and not (tmp_path / "o").exists()


def test_train_baseline_command(tmp_path, capsys):
    out = tmp_path / "q.npz"
    assert main(["train-baseline", "qlearning", "--task", "delayed_reach", "--episodes", "1",
                 "--env.task.delay_s=1", "--output", str(out)]) == 0
    t = QTable.load(out)
    assert t.training["env_overrides"] == ["--env.task.delay_s=1"] and t.spec.task == "delayed_reach"
    assert main(["train-baseline", "qlearning", "--task", "nope"]) == 2
    assert main(["train-baseline", "qlearning", "--task", "grasp", "--output", str(tmp_path / "x.txt")]) == 2
    assert "--output" in capsys.readouterr().err
