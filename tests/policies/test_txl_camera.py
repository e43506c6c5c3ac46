"""Camera input (`policy.cameras`): frames of a dataset's video feed a CNN whose features join the state; the same
contracts as the state-only policy (one-step cache = full forward, folder round trip, closed loop), and errors
that name the cameras a dataset has."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_helpers import REPO, TINY_TRAINING, tiny_policy_config

from armdata.constants import OBS_IMAGES, OBS_STATE

CAM = "front"
W, H = 32, 24


@pytest.fixture(scope="module")
def camera_dataset(tmp_path_factory) -> Path:
    """3 short Grasp episodes built by `armdata build` with a 32 x 24 px front camera (AV1 video)."""
    from armdata.cli import main as armdata_main

    root = tmp_path_factory.mktemp("txl_cam") / "grasp_cam"
    rc = armdata_main(["build", str(REPO / "recipes/grasp.yaml"), "--episodes=3", f"--root={root}", "--workers=1",
                       "--keep_failed=true", "--env.task.max_seconds=3", "--camera.enabled=true",
                       f"--camera.names=[{CAM}]", f"--camera.width={W}", f"--camera.height={H}"])
    assert rc == 0
    return root


@pytest.fixture(scope="module")
def camera_policy(camera_dataset, tmp_path_factory) -> Path:
    from armdata.cli import main as armdata_main

    out = tmp_path_factory.mktemp("txl_cam_policy") / "policy"
    rc = armdata_main(["pretrain", str(REPO / "recipes/pretrain_grasp.yaml"), f"--dataset={camera_dataset}",
                       "--epochs=1", "--val_fraction=0", f"--output={out}", f"--policy.cameras=[{CAM}]",
                       "--policy.image_dim=8", *TINY_TRAINING])
    assert rc == 0
    return out


def test_one_step_cache_equals_the_full_forward_with_images():
    from lerobot.configs.types import FeatureType, PolicyFeature

    from policies.txl import TXLPolicy

    cams = ["front", "wrist"]
    feats = {OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(7,)),
             **{f"{OBS_IMAGES}.{c}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, H, W)) for c in cams}}
    torch.manual_seed(0)
    policy = TXLPolicy(tiny_policy_config(dropout=0.0, cameras=cams, image_dim=8, input_features=feats)).eval()
    T = 12
    states = torch.rand(2, T, 7)
    images = torch.randint(0, 256, (2, T, 2, 3, H, W), dtype=torch.uint8)
    full, _ = policy.model(states, images=images)
    policy.reset()
    steps = torch.stack([policy.actors[0].logits(states[:, t], images[:, t].float() / 255, policy.config) for t in range(T)], 1)
    torch.testing.assert_close(steps, full, atol=1e-5, rtol=0)
    # the images matter: other frames, other logits
    other, _ = policy.model(states, images=255 - images)
    assert (other - full).abs().max() > 1e-3
    with pytest.raises(ValueError, match=r"cameras \['front', 'wrist'\]"):
        policy.model(states)


def test_pretrain_loads_the_video_frames_of_each_episode(camera_dataset):
    from armdata.viz.dataset import ArmDataset
    from policies.txl.data import load_datasets

    ref, (eps,) = load_datasets([camera_dataset], [CAM])
    assert ref.image_shapes == {CAM: (3, H, W)}
    viewer = ArmDataset(camera_dataset)
    for e in eps:
        assert e.images.shape == (len(e), 1, 3, H, W) and e.images.dtype == np.uint8
        # the same frames the viewer decodes for that episode, in order
        frames = viewer._decode(camera_dataset / viewer.info["video_path"].format(
            video_key=f"{OBS_IMAGES}.{CAM}", chunk_index=0, file_index=0),
            viewer.episodes[e.index][f"videos/{OBS_IMAGES}.{CAM}/from_timestamp"], len(e))
        np.testing.assert_array_equal(e.images[:, 0].transpose(0, 2, 3, 1), frames)


def test_camera_policy_folder_round_trip_and_closed_loop(camera_policy):
    from policies.txl.closed_loop import TXLController, evaluate_closed_loop
    from policies.txl.folder import load_config

    cfg = load_config(camera_policy)
    assert cfg.cameras == [CAM] and cfg.image_shape == (3, H, W)
    a, b = TXLController(camera_policy), TXLController(camera_policy)
    rng = np.random.default_rng(0)
    raw = rng.normal(size=len(a.sensor_names)).astype(np.float32)
    frames = {CAM: rng.integers(0, 256, (H, W, 3), dtype=np.uint8)}
    for ctrl in (a, b):
        ctrl.reset()
    assert np.array_equal(a(raw, frames), b(raw, frames))
    with pytest.raises(ValueError, match=r"cameras \['front'\]"):
        a(raw)
    res = evaluate_closed_loop(camera_policy, episodes=1, env_config=None)
    assert len(res.episodes) == 1 and res.episodes[0].steps > 0


def test_a_camera_the_dataset_lacks_is_named(camera_dataset, tmp_path, capsys):
    from armdata.cli import main as armdata_main

    rc = armdata_main(["pretrain", str(REPO / "recipes/pretrain_grasp.yaml"), f"--dataset={camera_dataset}",
                       "--epochs=1", f"--output={tmp_path / 'p'}", "--policy.cameras=[wrist]", *TINY_TRAINING])
    assert rc == 1
    err = capsys.readouterr().err
    assert "policy.cameras=['wrist'] is invalid" in err and "['front']" in err


def test_a_camera_policy_can_drive_a_dagger_build(camera_policy, tmp_path):
    import pyarrow.parquet as pq

    from armdata.cli import main as armdata_main
    from armdata.dataset.recipe import parse_recipe
    from armdata.rollout import run_expert_episode
    from policies.txl.closed_loop import TXLController

    recipe = str(REPO / "recipes/grasp.yaml")
    args = ["--episodes=1", "--workers=1", "--env.task.max_seconds=1", "--dagger.expert_prob=0.0"]
    assert armdata_main(["build", recipe, *args, f"--root={tmp_path / 'd'}", f"--dagger.policy={camera_policy}"]) == 0
    table = pq.read_table(sorted((tmp_path / "d/data").glob("**/*.parquet")), columns=["command.bins"])
    seed = json.loads((tmp_path / "d/meta/armdata.json").read_text())["episodes"][0]["seed"]
    ref = run_expert_episode(parse_recipe(recipe, args).env, seed, driver=TXLController(camera_policy), expert_prob=0.0)
    assert np.array_equal(np.array(table.column("command.bins").to_pylist()), ref.action)


def test_lerobot_builds_a_camera_policy_and_trains_it_on_its_own_dataset_batches(camera_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_policy_config

    import policies.txl  # noqa: F401 - registers policy type "txl" with lerobot

    ds = LeRobotDataset("local/grasp_cam", root=camera_dataset)
    cfg = make_policy_config("txl", d_model=32, n_layers=1, n_heads=2, d_head=8, d_inner=32, mem_len=8,
                             cameras=[CAM], image_dim=8)
    policy = make_policy(cfg, ds_meta=ds.meta)
    assert tuple(policy.config.input_features[f"{OBS_IMAGES}.{CAM}"].shape) == (3, H, W)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))  # LeRobot decodes the frames itself
    loss, info = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss) and policy.model.encoder.out.weight.grad.abs().sum() > 0
