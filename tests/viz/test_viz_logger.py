"""The logger serves rollouts too: EpisodeData from `run_expert_episode` plus a policy's per-joint outputs."""

import importlib
import sys

import numpy as np
import pytest
from rrd_helpers import chunks, column, temporal_rows

from armdata.config import EnvConfig, task_config
from armdata.rollout import run_expert_episode
from armdata.viz.episode import EpisodeData
from armdata.viz.logger import Recording
from armdata.viz.scene import ArmScene


@pytest.fixture(scope="module")
def rollout():
    cfg = EnvConfig(task=task_config("grasp", max_seconds=1.5))
    return cfg, run_expert_episode(cfg, seed=0, cameras=("front",), image_size=(32, 24))


def test_rollout_with_policy_outputs_and_images_is_recorded(rollout, tmp_path):
    cfg, ep = rollout
    T, K = ep.length, cfg.actions.bins
    rng = np.random.default_rng(0)
    probs = rng.dirichlet(np.ones(K), size=(T, 6))  # (T, 6, K) per joint
    q_values = [rng.normal(size=(T, K)) for _ in range(6)] + [rng.normal(size=(T, 2))]  # gripper: 2 classes
    data = EpisodeData.from_rollout(ep, fps=cfg.sim.control_hz, command_probs=probs, q_values=q_values)
    out = tmp_path / "rollout.rrd"
    with Recording(ArmScene(cfg), save=out, app_id="armdata_eval") as rec:
        assert rec.log_episode(data, "rollout_0") == "/rollout_0"
    rows = temporal_rows(out)
    for e in ["camera/front", "policy/probs/j1", "policy/probs/j6", "policy/q_values/gripper", "command/bin/j3",
              "world/arm/link6", "world/tcp"]:
        assert rows.get(f"/rollout_0/{e}") == T, e
    assert "/rollout_0/policy/probs/gripper" not in rows  # only the dimensions given
    _, values = column(out, "/rollout_0/policy/probs/j2", "Scalars:scalars")
    np.testing.assert_allclose(np.array(values), probs[:, 1, :])
    _, imgs = column(out, "/rollout_0/camera/front", "Image:buffer")
    assert len(imgs[0][0]) == 32 * 24 * 3
    assert not list(tmp_path.glob(".*.tmp"))  # written under a temporary name, then renamed


def test_inconsistent_arrays_are_refused_with_every_problem_listed(rollout):
    cfg, ep = rollout
    with pytest.raises(ValueError) as e:
        EpisodeData(fps=10, qpos=ep.qpos, sensor_names=ep.sensor_names, sensors=ep.sensors[:-1], action=ep.action,
                    joint_target=ep.joint_target, reward=ep.reward[:-2], reward_terms=ep.reward_terms, done=ep.done,
                    success=ep.success_flags)
    assert "sensors has shape" in str(e.value) and "reward has shape" in str(e.value)


def test_a_failed_recording_leaves_no_file(rollout, tmp_path):
    cfg, ep = rollout
    out = tmp_path / "x.rrd"
    with pytest.raises(RuntimeError), Recording(ArmScene(cfg), save=out) as rec:
        rec.log_episode(EpisodeData.from_rollout(ep, fps=10), "episode_0")
        raise RuntimeError("interrupted")
    assert not out.exists() and not list(tmp_path.iterdir())


def test_app_id_with_a_slash_is_refused(rollout, tmp_path):
    cfg, _ = rollout
    with pytest.raises(ValueError, match="must not contain '/'"):
        Recording(ArmScene(cfg), save=tmp_path / "x.rrd", app_id="local/grasp")


def test_missing_rerun_fails_with_the_install_hint(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "rerun", None)  # makes `import rerun` raise ImportError
    monkeypatch.delitem(sys.modules, "armdata.viz.logger")
    with pytest.raises(ImportError, match=r"pip install 'armdata\[viz\]'"):
        importlib.import_module("armdata.viz.logger")
    monkeypatch.delitem(sys.modules, "armdata.viz.logger", raising=False)
    from armdata.viz.view import main

    assert main(["some/dataset", "--save", "x.rrd"]) == 1
    assert "pip install 'armdata[viz]'" in capsys.readouterr().err


def test_blueprint_has_one_tab_per_episode(rollout, tmp_path):
    cfg, ep = rollout
    out = tmp_path / "two.rrd"
    data = EpisodeData.from_rollout(ep, fps=10)
    with Recording(ArmScene(cfg), save=out) as rec:
        rec.log_episode(data, "episode_0")
        rec.log_episode(data, "episode_1")
    names = []
    for c in chunks(out, kind="blueprint"):
        rb = c.to_record_batch()
        if "ContainerBlueprint:display_name" in rb.schema.names:
            names += [v[0] for v in rb.column("ContainerBlueprint:display_name").to_pylist() if v]
    assert names.count("episode 0") == 1 and names.count("episode 1") == 1


def test_moving_obstacles_are_animated_at_their_recorded_positions(tmp_path):
    cfg = EnvConfig(task=task_config("dynamic_obstacles", max_seconds=1.0))
    ep = run_expert_episode(cfg, seed=2)
    scene = ArmScene(cfg)
    out = tmp_path / "dyn.rrd"
    with Recording(scene, save=out) as rec:
        rec.log_episode(EpisodeData.from_rollout(ep, fps=cfg.sim.control_hz), "episode_0")
    frames, centres = column(out, "/episode_0/world/obstacles", "Ellipsoids3D:centers")
    np.testing.assert_array_equal(frames, np.arange(ep.length))
    mocap = ep.mocap_pos.reshape(ep.length, -1, 3)[:, scene.physics.obstacle_mocap]
    n_active = int((mocap[0, :, 2] > -1).sum())
    got = np.array(centres)  # (T, n_active, 3): parked obstacles are not drawn
    assert got.shape == (ep.length, n_active, 3)
    np.testing.assert_allclose(got, mocap[:, :n_active], atol=1e-6)
    assert np.ptp(got, axis=0).max() > 1e-3  # they move


def test_an_episode_name_is_used_once_per_recording(rollout, tmp_path):
    cfg, ep = rollout
    with pytest.raises(ValueError, match="already in this recording"), \
            Recording(ArmScene(cfg), save=tmp_path / "x.rrd") as rec:
        rec.log_episode(EpisodeData.from_rollout(ep, fps=10), "episode_0")
        rec.log_episode(EpisodeData.from_rollout(ep, fps=10), "episode_0")
