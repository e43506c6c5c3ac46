"""Scripted experts for grasp and delayed reach: succeed honestly, emit valid discrete commands, deterministic."""

import numpy as np
import pytest

from armdata.config import EnvConfig, task_config
from armdata.rollout import episode_seed, run_expert_episode


@pytest.mark.parametrize("task, kw", [("grasp", {}), ("delayed_reach", {"delay_s": 3.0})])
def test_expert_succeeds_with_valid_commands(task, kw):
    cfg = EnvConfig(task=task_config(task, **kw))
    for seed in range(4):
        ep = run_expert_episode(cfg, seed)
        assert ep.success, (seed, ep.reason)
        assert ep.success_flags[-1] and ep.done[-1] and not ep.done[:-1].any()
        assert ep.action.dtype == np.int64 and ep.action.shape == (ep.length, 7)
        assert ep.action[:, :6].min() >= 0 and ep.action[:, :6].max() < cfg.actions.bins
        assert ep.reward_terms[-1, 0] == cfg.rewards.success


def test_grasp_expert_lifts_the_object():
    cfg = EnvConfig(task=task_config("grasp"))
    ep = run_expert_episode(cfg, 11)
    from armdata.envs import make_env

    obj_z = ep.qpos[:, make_env(cfg).physics.object_qpos + 2]  # the cube's free joint: x, y, z, quaternion
    assert obj_z[0] == pytest.approx(0.02, abs=1e-3)
    assert obj_z[-1] > 0.02 + 0.095


def test_joint_targets_integrate_the_discrete_commands():
    from armdata.actions import CommandCodec

    cfg = EnvConfig(task=task_config("grasp"))
    ep = run_expert_episode(cfg, 2)
    codec = CommandCodec(cfg.actions)
    q = ep.qpos[0, :6] + np.cumsum(codec.deltas[ep.action[:, :6]], axis=0)
    np.testing.assert_allclose(ep.joint_target[:, :6], q, atol=1e-5)
    assert np.array_equal(ep.joint_target[:, 6], ep.action[:, 6].astype(np.float32))


def test_expert_episode_is_deterministic_per_seed():
    cfg = EnvConfig(task=task_config("grasp"))
    a, b = run_expert_episode(cfg, 7), run_expert_episode(cfg, 7)
    for f in ("sensors", "qpos", "action", "reward"):
        assert getattr(a, f).tobytes() == getattr(b, f).tobytes()


def test_expert_noise_executes_off_by_one_bins_and_records_the_experts_labels():
    from armdata.actions import CommandCodec

    cfg = EnvConfig(task=task_config("grasp"))
    clean, noisy = run_expert_episode(cfg, 3), run_expert_episode(cfg, 3, expert_noise=0.2)
    again = run_expert_episode(cfg, 3, expert_noise=0.2)
    assert noisy.action.tobytes() == again.action.tobytes() and noisy.qpos.tobytes() == again.qpos.tobytes()
    # what ran: the joint targets' steps are the executed bins, one bin off the label in ~20 % of joint-steps
    codec = CommandCodec(cfg.actions)
    prev = np.vstack([noisy.qpos[:1, :6], noisy.joint_target[:-1, :6]])
    executed = np.abs(noisy.joint_target[:, :6] - prev - codec.deltas[noisy.action[:, :6]]) > 1e-4
    assert 0.1 < executed.mean() < 0.3
    # the labels are the expert's answers to the states it drifted into, not a copy of the clean run
    assert noisy.action.shape[1] == clean.action.shape[1] and noisy.qpos.tobytes() != clean.qpos.tobytes()
    assert noisy.success


def test_failed_episode_is_reported_as_failed():
    # a time limit too short to lift the cube: the expert must not be credited
    cfg = EnvConfig(task=task_config("grasp", max_seconds=2.0, time_threshold_s=1.0))
    ep = run_expert_episode(cfg, 0)
    assert not ep.success and not ep.success_flags.any()


def test_episode_seeds_are_distinct_and_stable():
    seeds = [episode_seed(0, i) for i in range(1000)]
    assert len(set(seeds)) == 1000
    assert episode_seed(0, 5) == episode_seed(0, 5) != episode_seed(1, 5)


def test_camera_frames_are_recorded():
    cfg = EnvConfig(task=task_config("grasp", max_seconds=0.5))
    ep = run_expert_episode(cfg, 0, cameras=("front", "wrist"), image_size=(32, 24))
    assert ep.images["front"].shape == (ep.length, 24, 32, 3) and ep.images["wrist"].dtype == np.uint8


class _Scripted:
    """A stand-in DAgger driver: holds still for `hold` steps, then pushes joint 2 one bin up; counts calls."""

    def __init__(self, hold: int = 4):
        self.hold, self.calls, self.resets = hold, 0, 0

    def reset(self):
        self.resets += 1
        self.calls = 0

    def __call__(self, obs):
        self.calls += 1
        a = np.full(7, 5, dtype=np.int64)
        a[-1] = 0
        if self.calls > self.hold:
            a[1] = 6
        return a


def test_dagger_labels_with_and_without_replanning_are_the_experts_answers():
    """`replan` sets the PathPlanning expert's own switch: its labels are its answers, step by step, in the states
    the driver leads to, planning again (True) or keeping its reset plan (False); the driven states are the same."""
    from armdata.envs import make_env
    from armdata.experts import make_expert

    cfg = EnvConfig(task=task_config("path_planning", max_seconds=2.0))
    eps = {r: run_expert_episode(cfg, 1, driver=_Scripted(), expert_prob=0.0, replan=r) for r in (True, False)}
    assert eps[True].qpos.tobytes() == eps[False].qpos.tobytes()  # the driver drives either way
    assert (eps[True].action != eps[False].action).any()
    for replan, ep in eps.items():
        env, drv = make_env(cfg), _Scripted()
        expert = make_expert(env)
        expert.replan = replan
        obs, _ = env.reset(seed=1)
        expert.reset()
        drv.reset()
        answers, done = [], False
        while not done:
            answers.append(expert.act())
            obs, _, term, trunc, _ = env.step(drv(obs))
            done = term or trunc
        np.testing.assert_array_equal(np.array(answers), ep.action)


def test_dagger_driver_executes_and_the_expert_labels():
    from armdata.actions import CommandCodec

    cfg = EnvConfig(task=task_config("grasp", max_seconds=2.0))
    codec = CommandCodec(cfg.actions)
    drv = _Scripted()
    ep = run_expert_episode(cfg, 3, driver=drv, expert_prob=0.0)
    assert drv.resets == 1 and drv.calls == ep.length  # the driver saw every observation
    prev = np.vstack([ep.qpos[:1, :6], ep.joint_target[:-1, :6]])
    ran = np.rint((ep.joint_target[:, :6] - prev) / codec.deltas[6]).astype(int)
    assert (ran[:4] == 0).all() and (ran[4:, 1] == 1).all()  # what ran is the driver's
    assert (ep.action[:, :6] != 5).any()  # the labels are the expert's (it would not hold still)
    assert not ep.success
    # the expert's command runs on about expert_prob of the steps, from its own stream: reproducible
    half = run_expert_episode(cfg, 3, driver=_Scripted(), expert_prob=0.5)
    again = run_expert_episode(cfg, 3, driver=_Scripted(), expert_prob=0.5)
    assert half.qpos.tobytes() == again.qpos.tobytes() and half.action.tobytes() == again.action.tobytes()
    step = half.joint_target[:, :6] - np.vstack([half.qpos[:1, :6], half.joint_target[:-1, :6]])
    expert_ran = np.abs(step - codec.deltas[half.action[:, :6]]).max(axis=1) < 1e-5
    assert 0.2 < expert_ran.mean() < 0.8


def test_self_imitation_labels_are_the_executed_commands():
    """label="driver": `action` is the command that ran on every step, the driver's or, with chance expert_prob,
    the expert's; with expert_prob 0 the drive is the same as DAgger's."""
    from armdata.actions import CommandCodec

    cfg = EnvConfig(task=task_config("grasp", max_seconds=2.0))
    codec = CommandCodec(cfg.actions)
    own = run_expert_episode(cfg, 3, driver=_Scripted(), expert_prob=0.0, label="driver")
    dagger = run_expert_episode(cfg, 3, driver=_Scripted(), expert_prob=0.0)
    assert own.qpos.tobytes() == dagger.qpos.tobytes()
    for ep in (own, run_expert_episode(cfg, 3, driver=_Scripted(), expert_prob=0.5, label="driver")):
        step = ep.joint_target[:, :6] - np.vstack([ep.qpos[:1, :6], ep.joint_target[:-1, :6]])
        np.testing.assert_allclose(step, codec.deltas[ep.action[:, :6]], atol=1e-5)
    assert (own.action[4:, 1] == 6).all() and not (own.action == dagger.action).all()


def test_a_teacher_labels_every_state_the_driver_leads_to():
    cfg = EnvConfig(task=task_config("grasp", max_seconds=2.0))
    teacher = _Scripted(hold=2)
    ep = run_expert_episode(cfg, 3, driver=_Scripted(), expert_prob=0.0, label="teacher", teacher=teacher)
    drive = run_expert_episode(cfg, 3, driver=_Scripted(), expert_prob=0.0, label="driver")
    assert ep.qpos.tobytes() == drive.qpos.tobytes()  # the driver drives
    assert teacher.resets == 1 and teacher.calls == ep.length
    assert (ep.action[:2, 1] == 5).all() and (ep.action[2:, 1] == 6).all()  # the teacher's answers
    with pytest.raises(ValueError, match="teacher"):
        run_expert_episode(cfg, 3, driver=_Scripted(), label="teacher")
