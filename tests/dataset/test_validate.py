"""`armdata validate` names every way a real dataset can be broken (each corruption LeRobot would load silently
or fail on confusingly), and reports all problems at once."""

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from armdata.constants import ACTION, ARMDATA_META, COMMAND_BINS, OBS_ENV_STATE, OBS_STATE, RAW_SENSORS
from armdata.dataset.validate import main, validate_dataset

DATA = "data/chunk-000/file-000.parquet"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"
FRONT = "videos/observation.images.front/chunk-000/file-000.mp4"


def edit_parquet(path, fn):
    t = pq.read_table(path)
    t = fn(t)
    pq.write_table(t, path)


def set_column(t: pa.Table, name: str, values) -> pa.Table:
    i = t.column_names.index(name)
    return t.set_column(i, t.schema.field(i), pa.array(values, type=t.schema.field(i).type))


def edit_json(path, fn):
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))


def _index_restarts(root):
    edit_parquet(root / DATA, lambda t: set_column(t, "index", t.column("frame_index").to_numpy()))


def _timestamps_doubled(root):
    edit_parquet(root / DATA, lambda t: set_column(t, "timestamp", t.column("timestamp").to_numpy() * 2))


def _total_frames_too_small(root):
    edit_json(root / "meta/info.json", lambda d: d.update(total_frames=d["total_frames"] - 10))


def _total_episodes_wrong(root):
    edit_json(root / "meta/info.json", lambda d: d.update(total_episodes=5))


def _tasks_without_pandas_index(root):
    t = pq.read_table(root / "meta/tasks.parquet")
    pq.write_table(t.replace_schema_metadata(None), root / "meta/tasks.parquet")


def _episode_length_wrong(root):
    edit_parquet(root / EPISODES, lambda t: set_column(t, "length", t.column("length").to_numpy() + [1, 0]))


def _episode_boundary_shifted(root):
    def shift(t):
        t = set_column(t, "dataset_from_index", t.column("dataset_from_index").to_numpy() + [0, 3])
        return set_column(t, "dataset_to_index", t.column("dataset_to_index").to_numpy() + [3, 0])

    edit_parquet(root / EPISODES, shift)


def _episode_index_gap(root):
    edit_parquet(root / DATA, lambda t: set_column(t, "episode_index", t.column("episode_index").to_numpy() * 2))


def _frame_index_wrong(root):
    edit_parquet(root / DATA, lambda t: set_column(t, "frame_index", np.arange(t.num_rows)))


def _stats_missing(root):
    edit_json(root / "meta/stats.json", lambda d: d.pop("next.reward"))


def _stats_inconsistent(root):
    edit_json(root / "meta/stats.json", lambda d: d["action"].update(max=[x + 5 for x in d["action"]["max"]]))


def _video_too_short(root):
    """Re-encode the camera's file with only the first episode's frames: the second has none left."""
    from armdata.dataset.video import encode_video, encoder_settings

    n = json.loads((root / ARMDATA_META).read_text())["episodes"][0]["length"]
    encode_video(np.zeros((n, 32, 32, 3), np.uint8), root / FRONT, fps=10, settings=encoder_settings())


def _video_missing(root):
    (root / FRONT).unlink()


def _nan_in_state(root):
    def poke(t):
        s = np.stack(t.column(OBS_STATE).to_numpy(zero_copy_only=False)).copy()
        s[3, 0] = np.nan
        return set_column(t, OBS_STATE, list(s))

    edit_parquet(root / DATA, poke)


def _state_out_of_range(root):
    def poke(t):
        s = np.stack(t.column(OBS_STATE).to_numpy(zero_copy_only=False)).copy()
        s[5, 1] = 1.5
        return set_column(t, OBS_STATE, list(s))

    edit_parquet(root / DATA, poke)


def _state_not_the_cleaning_transform(root):
    edit_json(root / ARMDATA_META, lambda d: d["cleaning"]["stats"].update(
        max=[x + 1 for x in d["cleaning"]["stats"]["max"]]))


def _provenance_missing(root):
    (root / ARMDATA_META).unlink()


def _provenance_incomplete(root):
    edit_json(root / ARMDATA_META, lambda d: [d.pop(k) for k in ("git_commit", "versions")])


def _recipe_tampered(root):
    edit_json(root / ARMDATA_META, lambda d: d["recipe"].update(episodes=99))


def _card_missing(root):
    (root / "README.md").unlink()


def _data_footer_missing(root):
    p = root / DATA
    p.write_bytes(p.read_bytes()[:-100])


def _poke(root, key, fn):
    def poke(t):
        a = np.stack(t.column(key).to_numpy(zero_copy_only=False)).copy()
        fn(a)
        return set_column(t, key, list(a))

    edit_parquet(root / DATA, poke)


def _action_out_of_range(root):
    _poke(root, COMMAND_BINS, lambda a: a.__setitem__((0, 0), 99))


def _old_layout(root):
    edit_json(root / ARMDATA_META, lambda d: d.update(format="armdata/1"))


def _raw_sensors_under_observation(root):
    edit_json(root / "meta/info.json", lambda d: d["features"].update({"observation.sensors": d["features"].pop(RAW_SENSORS)}))


def _int_action(root):
    edit_json(root / "meta/info.json", lambda d: d["features"][ACTION].update(dtype="int64"))


def _nan_in_action(root):
    _poke(root, ACTION, lambda a: a.__setitem__((2, 1), np.nan))


def _gripper_differs(root):
    _poke(root, ACTION, lambda a: a.__setitem__((4, 6), 1 - a[4, 6]))


def _robot_channel_in_environment_state(root):
    def move(d):
        f = d["features"]
        f[OBS_ENV_STATE]["names"][0], f[OBS_STATE]["names"][0] = f[OBS_STATE]["names"][0], f[OBS_ENV_STATE]["names"][0]

    edit_json(root / "meta/info.json", move)


def _state_std_not_floored(root):
    edit_json(root / "meta/stats.json", lambda d: d[OBS_STATE].update(std=[1e-3] * len(d[OBS_STATE]["std"])))


def _zero_spread_of_a_varying_channel(root):
    edit_json(root / "meta/stats.json", lambda d: d[ACTION].update(std=[0.0] * len(d[ACTION]["std"])))


def _done_missing_on_last_frame(root):
    edit_parquet(root / DATA, lambda t: set_column(t, "next.done", np.zeros(t.num_rows, bool)))


def _schema_dtype_changed(root):
    edit_parquet(root / DATA, lambda t: t.set_column(t.column_names.index("next.reward"), "next.reward",
                                                      t.column("next.reward").cast(pa.float64())))


def _info_version(root):
    edit_json(root / "meta/info.json", lambda d: d.update(codebase_version="v2.1"))


CORRUPTIONS = {
    # name: (corrupt, tag, words that must appear in one reported problem)
    "index restarting per episode": (_index_restarts, "index", "global index"),
    "timestamps != frame_index / fps": (_timestamps_doubled, "timestamps", "frame_index / fps"),
    "total_frames too small": (_total_frames_too_small, "info", "total_frames"),
    "total_episodes wrong": (_total_episodes_wrong, "info", "total_episodes"),
    "tasks table without its pandas index": (_tasks_without_pandas_index, "tasks", "pandas index"),
    "episode length against meta": (_episode_length_wrong, "episodes", "length"),
    "episode boundaries against meta": (_episode_boundary_shifted, "episodes", "dataset_from_index"),
    "episode_index not contiguous": (_episode_index_gap, "episodes", "episode_index"),
    "frame_index not restarting": (_frame_index_wrong, "episodes", "frame_index"),
    "stats missing a feature": (_stats_missing, "stats", "next.reward"),
    "stats inconsistent with the data": (_stats_inconsistent, "stats", "differs from the data"),
    "video frames != episode length": (_video_too_short, "videos", "expected its length"),
    "video file missing": (_video_missing, "videos", "missing"),
    "NaN in the cleaned state": (_nan_in_state, "state", "NaN"),
    "cleaned state out of [0, 1]": (_state_out_of_range, "state", "leaves [0, 1]"),
    "state != stored cleaning transform": (_state_not_the_cleaning_transform, "state", "cleaning transform"),
    "provenance file missing": (_provenance_missing, "provenance", "armdata.json"),
    "provenance incomplete": (_provenance_incomplete, "provenance", "git_commit"),
    "recipe does not match its hash": (_recipe_tampered, "provenance", "recipe_hash"),
    "dataset card missing": (_card_missing, "provenance", "README.md"),
    "parquet without footer": (_data_footer_missing, "files", "cannot be read"),
    "command bins outside the codec's bins": (_action_out_of_range, "actions", "bins"),
    "the layout before LeRobot's conventions": (_old_layout, "format", "armdata migrate"),
    "raw sensors under observation.": (_raw_sensors_under_observation, "layout", "lie under 'observation.'"),
    "an int64 action": (_int_action, "layout", "expected float32"),
    "NaN in the action": (_nan_in_action, "layout", "NaN"),
    "action's gripper != the bins'": (_gripper_differs, "layout", "gripper"),
    "a robot channel in environment_state": (_robot_channel_in_environment_state, "layout", "belong in"),
    "zero spread of a varying channel": (_zero_spread_of_a_varying_channel, "layout", "zero spread"),
    "the cleaned state's std not floored": (_state_std_not_floored, "layout", "floored at 0.05"),
    "done not on the last frame": (_done_missing_on_last_frame, "episodes", "next.done"),
    "column dtype != feature": (_schema_dtype_changed, "schema", "next.reward"),
    "codebase version": (_info_version, "info", "codebase_version"),
}


def test_the_intact_dataset_is_valid(video_dataset, capsys):
    assert validate_dataset(video_dataset) == []
    assert main([str(video_dataset)]) == 0
    assert "valid" in capsys.readouterr().out


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_each_corruption_is_detected_and_named(name, video_copy, capsys):
    corrupt, tag, words = CORRUPTIONS[name]
    corrupt(video_copy)
    problems = validate_dataset(video_copy)
    assert any(p.startswith(f"[{tag}]") and words in p for p in problems), problems
    assert main([str(video_copy)]) == 1
    assert any(words in line for line in capsys.readouterr().out.splitlines())


def test_every_problem_is_reported_not_just_the_first(video_copy):
    for name in ("index restarting per episode", "tasks table without its pandas index",
                 "NaN in the cleaned state", "dataset card missing", "stats missing a feature"):
        CORRUPTIONS[name][0](video_copy)
    tags = {p.split("]")[0] + "]" for p in validate_dataset(video_copy)}
    assert {"[index]", "[tasks]", "[state]", "[provenance]", "[stats]"} <= tags


def test_a_missing_directory_is_reported(tmp_path, capsys):
    assert main([str(tmp_path / "nope")]) == 1
    assert "not a directory" in capsys.readouterr().out


def test_the_corruptions_lerobot_loads_silently_are_real(video_copy, tmp_path):
    """The reason for the validator: LeRobot 0.6.1 loads these without complaint."""
    from lerobot.datasets import LeRobotDataset

    bad = tmp_path / "bad"
    shutil.copytree(video_copy, bad)
    _total_frames_too_small(bad)
    ds = LeRobotDataset("local/x", root=bad)
    assert len(ds) == json.loads((bad / "meta/info.json").read_text())["total_frames"]  # truncated, silently
