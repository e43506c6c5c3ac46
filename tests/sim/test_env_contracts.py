"""Contracts every task env keeps (dm_control's suite_test style), parametrised over the four tasks."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import armdata.envs  # noqa: F401 - registers the Gymnasium ids
from armdata.config import EnvConfig, SensorConfig, task_config
from armdata.constants import GYM_IDS, REWARD_TERM_NAMES, TASKS
from armdata.envs import make_env
from armdata.errors import ConfigError


def _cfg(task, **kw):
    extra = {"delay_s": 2.0} if task == "delayed_reach" else {}
    return EnvConfig(task=task_config(task, **extra), **kw)


def _rollout(env, seed, n=25):
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    traj = [obs]
    for _ in range(n):
        obs, r, term, trunc, info = env.step(rng.integers(env.action_space.nvec))
        traj.append(obs)
        traj.append(np.array([r]))
        if term or trunc:
            break
    return np.concatenate(traj), env.physics.data.qpos.copy()


@pytest.fixture(params=TASKS)
def task(request):
    return request.param


def test_same_seed_same_trajectory_bit_for_bit(task):
    a, qa = _rollout(make_env(_cfg(task)), seed=5)
    b, qb = _rollout(make_env(_cfg(task)), seed=5)
    assert a.tobytes() == b.tobytes()
    assert qa.tobytes() == qb.tobytes()


def test_dirty_sensors_are_seeded_too(task):
    cfg = _cfg(task, sensors=SensorConfig(noise_std=0.05, dropout_prob=0.1, spike_prob=0.02))
    a, _ = _rollout(make_env(cfg), seed=3)
    b, _ = _rollout(make_env(cfg), seed=3)
    assert np.array_equal(a, b, equal_nan=True)
    assert np.isnan(a).any()


def test_initial_states_are_randomised(task):
    env = make_env(_cfg(task))
    first = [env.reset(seed=s)[0] for s in range(4)]
    for i in range(1, 4):
        assert not np.allclose(first[0], first[i])


def test_observations_do_not_share_memory_with_the_simulator(task):
    env = make_env(_cfg(task))
    obs, _ = env.reset(seed=0)
    obs2, *_ = env.step(env.codec.hold())
    d = env.physics.data
    for buf in (d.qpos, d.qvel, d.sensordata, d.mocap_pos, d.site_xpos, d.xpos):
        assert not np.may_share_memory(obs, buf)
        assert not np.may_share_memory(obs2, buf)
    assert not np.may_share_memory(obs, obs2)


def test_gymnasium_check_env_passes(task):
    env = make_env(_cfg(task), render_mode="rgb_array")
    check_env(env, skip_render_check=True)


def test_registered_ids_make_the_right_task(task):
    env = gym.make(GYM_IDS[task], config=_cfg(task))
    assert env.unwrapped.config.task.name == task


def test_info_reports_reward_terms_and_success(task):
    env = make_env(_cfg(task))
    env.reset(seed=1)
    _, r, term, trunc, info = env.step(env.codec.hold())
    assert set(info["reward_terms"]) == set(REWARD_TERM_NAMES)
    assert r == pytest.approx(sum(info["reward_terms"].values()))
    assert isinstance(info["is_success"], bool)


def test_time_limit_is_truncation_not_termination(task):
    cfg = _cfg(task)
    cfg.task.max_seconds = 1.0
    env = make_env(cfg)
    env.reset(seed=2)
    for _ in range(env.max_steps):
        _, _, term, trunc, info = env.step(env.codec.hold())
        if term or trunc:
            break
    if not info["is_success"] and not info["failure"]:
        assert trunc and not term


def test_render_is_an_rgb_image(task):
    env = make_env(_cfg(task, render_width=64, render_height=48), render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and img.std() > 1


def test_command_past_a_joint_limit_is_an_unexpected_action():
    env = make_env(_cfg("grasp"))
    env.reset(seed=0)
    env.command[:] = env.physics.joint_high - 0.001
    a = env.codec.hold()
    a[0] = env.config.actions.bins - 1
    _, _, _, _, info = env.step(a)
    assert info["unexpected_action"]
    assert info["reward_terms"]["collision"] == env.config.rewards.collision
    assert env.command[0] <= env.physics.joint_high[0]


@pytest.mark.parametrize("build, match", [
    (lambda: task_config("stack"), "task='stack'"),
    (lambda: EnvConfig(actions=__import__("armdata.actions").actions.ActionConfig(bins=10)), "actions.bins=10"),
    (lambda: task_config("delayed_reach", delay_s=-1), "task.delay_s=-1"),
    (lambda: task_config("delayed_reach", n_targets=3), "task.n_targets=3"),
    (lambda: EnvConfig(sim=__import__("armdata.config").config.SimConfig(control_hz=7)), "sim.control_hz=7"),
    (lambda: EnvConfig(sim=__import__("armdata.config").config.SimConfig(arm="ur5")), "sim.arm='ur5'"),
    (lambda: SensorConfig(dropout_prob=1.5), "sensors.dropout_prob=1.5"),
    (lambda: task_config("grasp", object_x=(0.9, 0.3)), "task.object_x"),
])
def test_bad_config_values_name_the_value_and_the_valid_range(build, match):
    with pytest.raises(ConfigError, match=match.replace("(", r"\(").replace(")", r"\)")) as e:
        build()
    assert "allowed" in str(e.value) or "choose one of" in str(e.value)


def test_delayed_reach_hides_the_cue_after_the_cue_window():
    env = make_env(_cfg("delayed_reach"))
    obs, _ = env.reset(seed=4)
    names = env.sensor_names
    cue = [i for i, n in enumerate(names) if n.startswith("cue.")]
    assert obs[cue].sum() == 1.0 and obs[cue].argmax() == env.task.cued
    seen_after = []
    for _ in range(25):
        obs, *_ = env.step(env.codec.hold())
        if env.time >= env.task.cfg.cue_seconds:
            seen_after.append(obs[cue].copy())
    assert np.all(np.array(seen_after) == 0)


def test_delayed_reach_fails_when_the_arm_leaves_home_during_the_delay():
    env = make_env(_cfg("delayed_reach"))
    env.reset(seed=0)
    a = env.codec.hold()
    a[1] = env.config.actions.bins - 1  # drive the shoulder away
    for _ in range(30):
        _, r, term, _, info = env.step(a)
        if term:
            break
    assert term and info["failure"] and "home" in info["reason"]
    assert info["reward_terms"]["failure"] == env.config.rewards.failure


@pytest.mark.parametrize("delay", [30.0, 60.0, 90.0])
def test_delayed_reach_delays_of_the_paper_work(delay):
    env = make_env(EnvConfig(task=task_config("delayed_reach", delay_s=delay)))
    assert env.max_steps == int(np.ceil((1.0 + delay + 8.0) * 10))
    env.reset(seed=0)
    assert env.task.go_time == pytest.approx(1.0 + delay)
