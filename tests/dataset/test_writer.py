"""The pyarrow writer's output is a LeRobot v3.0 dataset: LeRobotDataset loads it offline with the right values."""

import json
from dataclasses import dataclass, field

import numpy as np
import pyarrow.parquet as pq
import pytest

from armdata.actions import ActionConfig, CommandCodec
from armdata.cleaning import CleaningConfig, fit_cleaning
from armdata.constants import (
    ACTION,
    ARMDATA_META,
    COMMAND_BINS,
    DATASET_FORMAT,
    DONE,
    JOINT_TARGET,
    OBS_ENV_STATE,
    OBS_STATE,
    RAW_SENSORS,
    REWARD,
    REWARD_TERM_NAMES,
    REWARD_TERMS,
    SIM_MOCAP_POS,
    SIM_QPOS,
    SIM_QVEL,
    SUCCESS,
)
from armdata.dataset.recipe import recipe_hash
from armdata.dataset.staging import EpisodeStore
from armdata.dataset.stats import frame_stats
from armdata.dataset.validate import validate_dataset
from armdata.dataset.video import encoder_settings, image_stats, sample_indices
from armdata.dataset.writer import write_dataset


@dataclass
class HandMadeEpisode:
    """The fields of armdata.rollout.Episode that staging stores, filled with recognisable values."""

    seed: int
    length: int
    images: dict = field(default_factory=dict)
    plan: str = ""

    def __post_init__(self):
        T, rng = self.length, np.random.default_rng(self.seed)
        self.task = "reach: a hand-made episode"
        self.success = True
        self.reason = ""
        self.sensor_names = ["joint_pos.j1", "joint_pos.j2", "goal_pos.z"]  # two of the robot's, one of the task's
        self.sensors = rng.normal(size=(T, 3)).astype(np.float32)
        self.sensors[2:4, 1] = np.nan
        self.qpos = rng.normal(size=(T, 4))  # float64: must stay exact
        self.qvel = rng.normal(size=(T, 3))
        self.mocap_pos = rng.normal(size=(T, 6))
        self.action = np.concatenate([rng.integers(0, 11, (T, 6)), rng.integers(0, 2, (T, 1))], axis=1)
        self.joint_target = rng.normal(size=(T, 7)).astype(np.float32)
        self.action_target = np.concatenate([rng.normal(size=(T, 6)), self.action[:, 6:]], axis=1).astype(np.float32)
        self.reward = np.arange(T, dtype=np.float32) + self.seed
        self.reward_terms = rng.normal(size=(T, len(REWARD_TERM_NAMES))).astype(np.float32)
        self.done = np.arange(T) == T - 1
        self.success_flags = np.arange(T) >= T - 2


def frame_image(k: int, h=32, w=48) -> np.ndarray:
    """A frame whose brightness encodes its index, so that a shifted frame is detected."""
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = (k * 9) % 250
    img[: h // 2, :, 1] = 200
    img[:, : (k % w), 2] = 255
    return img


def write_hand_made(tmp_path, lengths, cameras=(), plans=None, **writer_kw):
    store = EpisodeStore(tmp_path / "staging")
    staged = []
    for i, T in enumerate(lengths):
        ep = HandMadeEpisode(seed=i, length=T, plan=plans[i] if plans else "",
                             images={c: np.stack([frame_image(k + 100 * i) for k in range(T)]) for c in cameras})
        staged.append(store.save(i, ep, fps=10, video=encoder_settings() if cameras else None))
    stats, report = fit_cleaning(CleaningConfig(), [s.arrays()["sensors"] for s in staged], staged[0].sensor_names)
    recipe = {"name": "hand-made"}
    meta = {"format": DATASET_FORMAT, "task": "reach", "recipe": recipe, "recipe_hash": recipe_hash(recipe), "git_commit": None,
            "versions": {"armdata": "test", "lerobot": "test"}, "cleaning": {"stats": stats.to_dict()},
            "episodes": [{"seed": s.seed, "success": s.success} for s in staged],
            "actions": CommandCodec(ActionConfig()).to_dict()}
    root = tmp_path / "ds"
    write_dataset(root, staged, stats, fps=10, repo_id="local/hand", robot_type="test", armdata_meta=meta,
                  card="hand-made", **writer_kw)
    return root, staged, stats


def load(root):
    from lerobot.datasets import LeRobotDataset

    return LeRobotDataset("local/test", root=root)


def test_lerobot_loads_every_feature_with_the_values_written(tmp_path):
    root, staged, stats = write_hand_made(tmp_path, [7, 5, 9])
    ds = load(root)
    assert len(ds) == 21 and ds.num_episodes == 3 and ds.fps == 10
    assert ds.meta.features[RAW_SENSORS]["names"] == ["joint_pos.j1", "joint_pos.j2", "goal_pos.z"]
    assert ds.meta.features[OBS_STATE]["names"] == ["joint_pos.j1", "joint_pos.j2"]
    assert ds.meta.features[OBS_ENV_STATE]["names"] == ["goal_pos.z"]
    assert ds.meta.features[REWARD_TERMS]["names"] == list(REWARD_TERM_NAMES)
    assert ds.meta.features[ACTION]["names"] == ds.meta.features[COMMAND_BINS]["names"] == \
        ["j1", "j2", "j3", "j4", "j5", "j6", "gripper"]
    # what stock policies read (observation.*) and predict (action) is float; nothing else is under observation.
    assert {k for k in ds.meta.features if k.startswith("observation.")} == {OBS_STATE, OBS_ENV_STATE}
    assert ds.meta.features[ACTION]["dtype"] == "float32" and ds.meta.features[COMMAND_BINS]["dtype"] == "int64"
    g = 0
    for e, s in enumerate(staged):
        a = s.arrays()
        state = stats.transform(a["sensors"])
        for t in range(s.length):
            item = ds[g]
            assert item["episode_index"].item() == e and item["frame_index"].item() == t
            assert item["index"].item() == g
            assert item["timestamp"].item() == pytest.approx(t / 10)
            assert item["task"] == "reach: a hand-made episode"
            np.testing.assert_array_equal(item[OBS_STATE].numpy(), state[t, :2])
            np.testing.assert_array_equal(item[OBS_ENV_STATE].numpy(), state[t, 2:])
            np.testing.assert_array_equal(item[RAW_SENSORS].numpy(), a["sensors"][t])  # NaN where dropped
            np.testing.assert_array_equal(item[COMMAND_BINS].numpy(), a["action"][t])
            assert item[COMMAND_BINS].dtype.is_floating_point is False
            np.testing.assert_array_equal(item[ACTION].numpy(), a["action_target"][t])
            assert item[ACTION].dtype.is_floating_point is True
            np.testing.assert_array_equal(item[JOINT_TARGET].numpy(), a["joint_target"][t])
            assert item[REWARD].item() == a["reward"][t]
            np.testing.assert_array_equal(item[REWARD_TERMS].numpy(), a["reward_terms"][t])
            assert bool(item[DONE]) == a["done"][t] and bool(item[SUCCESS]) == a["success_flags"][t]
            g += 1
    # the simulator state is stored as float64 on disk (LeRobot hands out float32 tensors): exact replay
    table = pq.read_table(root / "data/chunk-000/file-000.parquet", columns=[SIM_QPOS, SIM_QVEL, SIM_MOCAP_POS])
    qpos = np.stack(table.column(SIM_QPOS).to_numpy(zero_copy_only=False))
    assert qpos.dtype == np.float64
    np.testing.assert_array_equal(qpos, np.concatenate([s.arrays()["qpos"] for s in staged]))
    assert validate_dataset(root) == []


def test_stats_json_holds_lerobot_stats_consistent_with_the_data(tmp_path):
    root, staged, _ = write_hand_made(tmp_path, [6, 8])
    ds = load(root)
    st = ds.meta.stats
    rewards = np.concatenate([s.arrays()["reward"] for s in staged])
    assert st[REWARD]["min"][0] == rewards.min() and st[REWARD]["max"][0] == rewards.max()
    assert st[REWARD]["mean"][0] == pytest.approx(rewards.mean())
    assert st[REWARD]["std"][0] == pytest.approx(rewards.std())
    assert st["index"]["count"][0] == 14
    sensors = np.concatenate([s.arrays()["sensors"] for s in staged])
    np.testing.assert_allclose(st[RAW_SENSORS]["mean"], np.nanmean(sensors, axis=0), rtol=1e-6)  # NaN ignored
    for key in ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"):
        assert key in st[OBS_STATE] and key in st[OBS_ENV_STATE] and key in st[ACTION]


def test_stat_keys_and_quantiles_are_lerobots():
    from lerobot.datasets.compute_stats import DEFAULT_QUANTILES, get_feature_stats

    from armdata.dataset.stats import QUANTILES

    assert list(QUANTILES.values()) == DEFAULT_QUANTILES
    x = np.random.default_rng(0).normal(size=(40, 2))
    assert frame_stats(x).keys() == get_feature_stats(x, axis=0, keepdims=False).keys()


def test_frame_stats_match_numpy_and_ignore_dropped_readings():
    x = np.random.default_rng(0).normal(size=(50, 3))
    x[::4, 1] = np.nan
    x[:, 2] = np.nan
    s = frame_stats(x)
    v = x[:, 1][~np.isnan(x[:, 1])]
    assert s["mean"][1] == pytest.approx(v.mean()) and s["std"][1] == pytest.approx(v.std())
    for q in (0.01, 0.1, 0.5, 0.9, 0.99):
        assert s[f"q{int(q * 100):02d}"][1] == pytest.approx(np.quantile(v, q))
    assert s["min"][2] == 0.0 and s["count"].tolist() == [50]
    np.testing.assert_allclose(s["q50"][0], np.median(x[:, 0]))


def test_video_frames_decode_at_the_right_timestamps(tmp_path):
    root, staged, _ = write_hand_made(tmp_path, [12, 9], cameras=("front",))
    ds = load(root)
    g = 0
    for e, s in enumerate(staged):
        for t in range(s.length):
            got = (ds[g]["observation.images.front"].numpy().transpose(1, 2, 0) * 255).astype(np.float32)
            errors = [np.abs(got - frame_image(k + 100 * e)).mean() for k in range(s.length)]
            assert int(np.argmin(errors)) == t, (e, t, errors)
            assert errors[t] < 12  # lossy AV1, but the same picture
            g += 1
    info = json.loads((root / "meta/info.json").read_text())
    assert info["features"]["observation.images.front"]["info"]["video.codec"] == "av1"
    assert validate_dataset(root) == []


def test_data_and_video_files_roll_over_at_their_size_limits(tmp_path):
    root, staged, _ = write_hand_made(tmp_path, [10, 10, 10], cameras=("front",), data_files_size_in_mb=0.0001,
                                      video_files_size_in_mb=0.0001)
    assert len(list((root / "data").glob("*/*.parquet"))) == 3
    assert len(list((root / "videos/observation.images.front").glob("*/*.mp4"))) == 3
    assert validate_dataset(root) == []
    ds = load(root)
    assert len(ds) == 30
    assert ds[25]["episode_index"].item() == 2 and ds[25]["frame_index"].item() == 5


def test_episode_metadata_carries_seed_attempt_and_expert_success(tmp_path):
    root, staged, _ = write_hand_made(tmp_path, [4, 4])
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/test", root=root, episode_filter=lambda ep: ep["seed"] == 1)
    assert ds.num_episodes == 1 and len(ds) == 4
    t = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    assert t.column("expert_success").to_pylist() == [True, True]
    assert t.column("attempt").to_pylist() == [0, 1]
    assert (root / "README.md").read_text().startswith("---")
    assert json.loads((root / ARMDATA_META).read_text())["task"] == "reach"
    assert "expert_plan" not in t.column_names  # an expert with one kind of plan adds no column
    root, _, _ = write_hand_made(tmp_path / "planned", [4, 4], plans=["detour", "cartesian"])
    t = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    assert t.column("expert_plan").to_pylist() == ["detour", "cartesian"]
    ds = LeRobotDataset("local/test", root=root, episode_filter=lambda ep: ep["expert_plan"] == "cartesian")
    assert ds.num_episodes == 1 and len(ds) == 4


def test_image_stats_sample_and_summarise_like_lerobot():
    from lerobot.datasets.compute_stats import get_feature_stats
    from lerobot.datasets.compute_stats import sample_indices as lerobot_sample_indices

    for n in (1, 7, 99, 100, 101, 640, 5000):
        assert sample_indices(n) == lerobot_sample_indices(n)
    frames = np.random.default_rng(0).integers(0, 256, (120, 24, 20, 3), dtype=np.uint8)
    ours = image_stats(frames)
    imgs = frames[sample_indices(120)].transpose(0, 3, 1, 2)
    ref = get_feature_stats(imgs, axis=(0, 2, 3), keepdims=True)
    for k in ("min", "max", "mean", "std"):  # LeRobot accumulates in float32
        np.testing.assert_allclose(ours[k], np.squeeze(ref[k] / 255.0, axis=0), atol=1e-4)
    assert ours["count"].tolist() == ref["count"].tolist()
    x = imgs[:, 0].ravel()
    assert ours["q10"][0, 0, 0] == pytest.approx(np.quantile(x, 0.10) / 255)  # exact, where LeRobot's is binned
