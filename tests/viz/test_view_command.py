"""`armdata view --save`: the recording read back holds every entity, with the episode's frame count."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from rrd_helpers import chunks, column, temporal_rows

from armdata.constants import COMMAND_BINS, OBS_ENV_STATE, OBS_STATE, RAW_SENSORS
from armdata.viz.logger import sensor_groups
from armdata.viz.view import main


def _save(dataset: Path, out: Path, *episode_args: str) -> Path:
    assert main([str(dataset), *episode_args, "--save", str(out)]) == 0
    assert out.is_file() and out.stat().st_size > 0
    return out


def _info(dataset: Path) -> dict:
    return json.loads((dataset / "meta" / "info.json").read_text())


def _lengths(dataset: Path) -> list[int]:
    t = pq.read_table(next((dataset / "meta" / "episodes").glob("chunk-*/file-*.parquet")), columns=["length"])
    return t["length"].to_pylist()


def _actions(dataset: Path, episode: int) -> np.ndarray:
    t = pq.read_table(next((dataset / "data").glob("chunk-*/file-*.parquet")), columns=[COMMAND_BINS, "episode_index"],
                      filters=[("episode_index", "=", episode)])
    return np.array(t[COMMAND_BINS].to_pylist())


def _expected_entities(dataset: Path, prefix: str) -> list[str]:
    info = _info(dataset)
    arm = [f"link{i}" for i in range(1, 7)] + ["gripper", "finger_left", "finger_right"]
    joints = [f"j{i}" for i in range(1, 7)] + ["gripper"]
    out = [f"{prefix}/world/arm/{b}" for b in arm] + [f"{prefix}/world/tcp"]
    out += [f"{prefix}/command/bin/{j}" for j in joints] + [f"{prefix}/command/joint_target"]
    out += [f"{prefix}/gripper/opening", f"{prefix}/gripper/command"]
    out += [f"{prefix}/reward/total", f"{prefix}/reward/terms", f"{prefix}/status/done", f"{prefix}/status/success"]
    out += [f"{prefix}/sensors/raw/{g}" for g in sensor_groups(info["features"][RAW_SENSORS]["names"])]
    cleaned = info["features"][OBS_STATE]["names"] + info["features"][OBS_ENV_STATE]["names"]
    out += [f"{prefix}/sensors/cleaned/{g}" for g in sensor_groups(cleaned)]
    return out


def test_saved_recording_has_every_entity_with_the_episode_frame_count(grasp_dataset, tmp_path):
    out = _save(grasp_dataset, tmp_path / "ep1.rrd", "--episode", "1")
    T = _lengths(grasp_dataset)[1]
    rows = temporal_rows(out)
    expected = _expected_entities(grasp_dataset, "/episode_1") + ["/episode_1/world/objects/object"]
    missing = [e for e in expected if e not in rows]
    assert not missing, f"entities missing from the recording: {missing}"
    wrong = {e: rows[e] for e in expected if rows[e] != T}
    assert not wrong, f"entities without one row per frame ({T}): {wrong}"
    assert not any(e.startswith("/episode_0") for e in rows)
    assert not any("/camera/" in e for e in rows)  # this dataset has no camera


def test_command_entities_hold_the_integer_bins_of_every_frame(grasp_dataset, tmp_path):
    out = _save(grasp_dataset, tmp_path / "ep0.rrd", "--episode", "0")
    actions = _actions(grasp_dataset, 0)  # (T, 7) int64
    for j, name in enumerate([f"j{i}" for i in range(1, 7)] + ["gripper"]):
        frames, values = column(out, f"/episode_0/command/bin/{name}", "Scalars:scalars")
        np.testing.assert_array_equal(frames, np.arange(len(actions)))
        got = np.array([v[0] for v in values])
        np.testing.assert_array_equal(got, actions[:, j])  # exact: small integers survive float64
        assert np.all(got == np.round(got))


def test_dropped_channels_appear_raw_only(grasp_dataset, tmp_path):
    state = _info(grasp_dataset)["features"][OBS_STATE]["names"]
    assert not any(n.startswith("tcp_acc") for n in state)  # the dead channel group was dropped by cleaning
    rows = temporal_rows(_save(grasp_dataset, tmp_path / "ep0.rrd", "--episode", "0"))
    assert "/episode_0/sensors/raw/tcp_acc" in rows
    assert "/episode_0/sensors/cleaned/tcp_acc" not in rows


def test_camera_dataset_records_video_cue_targets_and_events(camera_dataset, tmp_path):
    av = pytest.importorskip("av")
    out = _save(camera_dataset, tmp_path / "cam.rrd", "--episode", "0")
    T = _lengths(camera_dataset)[0]
    rows = temporal_rows(out)
    for e in _expected_entities(camera_dataset, "/episode_0") + ["/episode_0/camera/front",
                                                                 "/episode_0/world/targets",
                                                                 "/episode_0/world/cue"]:
        assert rows.get(e) == T, f"{e}: {rows.get(e)} rows, expected {T}"
    # the AV1 samples, taken from the dataset's mp4 without re-encoding, decode to the episode's frames
    _, samples = column(out, "/episode_0/camera/front", "VideoStream:sample")
    codec = av.CodecContext.create("libdav1d", "r")
    decoded = []
    for s in samples:
        decoded += codec.decode(av.Packet(bytes(s[0])))
    decoded += codec.decode(None)
    assert len(decoded) == T and (decoded[0].width, decoded[0].height) == (32, 32)
    # the cue ring shows only while DelayedReach shows the cue (its first second), the targets always
    _, cue = column(out, "/episode_0/world/cue", "Ellipsoids3D:centers")
    shown = np.array([len(c) for c in cue])
    assert shown[:10].tolist() == [1] * 10 and not shown[10:].any()
    _, targets = column(out, "/episode_0/world/targets", "Ellipsoids3D:centers")
    assert {len(t) for t in targets} == {4}
    _, text = column(out, "/episode_0/events", "TextLog:text")
    text = [t[0] for t in text]
    assert any(t.startswith("cue shown: target") for t in text) and "cue hidden" in text and "go signal" in text


def test_several_episodes_go_to_one_recording_with_a_tab_each(camera_dataset, tmp_path):
    a = temporal_rows(_save(camera_dataset, tmp_path / "a.rrd", "--episode", "1", "--episode", "0"))
    b = temporal_rows(_save(camera_dataset, tmp_path / "b.rrd", "--episodes", "0:2"))
    lengths = _lengths(camera_dataset)
    for rows in (a, b):
        for i in (0, 1):
            assert rows[f"/episode_{i}/camera/front"] == lengths[i]
            assert rows[f"/episode_{i}/command/bin/j1"] == lengths[i]
    names = set()
    for c in chunks(tmp_path / "b.rrd", kind="blueprint"):
        rb = c.to_record_batch()
        for col in rb.schema.names:
            if col.endswith(":display_name") or col.endswith(":name"):
                names.update(str(v[0]) if isinstance(v, list) else str(v) for v in rb.column(col).to_pylist())
    assert {"episode 0", "episode 1"} <= names, names


def test_rerun_verifies_the_saved_file(grasp_dataset, tmp_path):
    out = _save(grasp_dataset, tmp_path / "ep.rrd", "--episodes", "0:2")
    rerun = Path(sys.executable).with_name("rerun")
    if not rerun.exists():
        pytest.skip("no rerun CLI beside this Python")
    r = subprocess.run([str(rerun), "rrd", "verify", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize(("args", "message"), [
    (["--episode", "2"], "--episode=2 is invalid: the dataset has 2 episodes; allowed 0..1"),
    (["--episode", "-1"], "allowed 0..1"),
    (["--episodes", "1:5"], "allowed A:B with 0 <= A < B <= 2"),
    (["--episodes", "x"], "--episodes='x' is invalid"),
])
def test_episode_out_of_range_exits_2_naming_the_valid_range(grasp_dataset, tmp_path, capsys, args, message):
    assert main([str(grasp_dataset), *args, "--save", str(tmp_path / "x.rrd")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x.rrd").exists()


def test_missing_dataset_exits_2_naming_the_path(tmp_path, capsys):
    missing = tmp_path / "nope"
    assert main([str(missing), "--save", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "does not exist" in err


def test_viewer_without_display_exits_2_with_the_save_hint(grasp_dataset, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    assert main([str(grasp_dataset), "--episode", "0"]) == 2
    assert "--save FILE.rrd" in capsys.readouterr().err


def test_every_blueprint_view_shows_logged_entities(grasp_dataset, tmp_path):
    out = _save(grasp_dataset, tmp_path / "ep.rrd", "--episodes", "0:2")
    entities = {c.entity_path for c in chunks(out)}
    origins, queries = {}, {}
    for c in chunks(out, kind="blueprint"):
        rb = c.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            origins[c.entity_path] = rb.column("ViewBlueprint:space_origin").to_pylist()[-1][0]
        if "ViewContents:query" in rb.schema.names:
            queries[c.entity_path.removesuffix("/ViewContents")] = rb.column("ViewContents:query").to_pylist()[-1]
    assert len(origins) > 20
    empty = []
    for view, origin in origins.items():
        for q in queries.get(view, ["$origin/**"]):
            path = q.replace("$origin", origin.rstrip("/")).removesuffix("/**") or "/"
            if not any(e == path or e.startswith(path.rstrip("/") + "/") for e in entities):
                empty.append((view, q, origin))
    assert not empty, f"views whose contents match nothing logged: {empty}"
