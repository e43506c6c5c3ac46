"""`armdata migrate`: a dataset of the layout before LeRobot's conventions (armdata/1) becomes, column for column and
stat for stat, what `armdata build` writes now; every loader refuses the old layout naming `armdata migrate`."""

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from armdata.constants import (
    ACTION,
    ARMDATA_META,
    COMMAND_BINS,
    OBS_ENV_STATE,
    OBS_STATE,
    RAW_SENSORS,
)
from armdata.dataset.migrate import main as migrate_main
from armdata.dataset.validate import validate_dataset

OLD_SENSORS, OLD_FORMAT = "observation.sensors", "armdata/1"


def write_old_layout(new: Path, old: Path) -> None:
    """The dataset at `new` as format armdata/1 wrote it: one observation.state with every kept channel, raw sensors
    in observation.sensors, the command bins as an int64 `action`, no joint-target action."""
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.feature_utils import get_hf_features_from_features

    from armdata.dataset.stats import frame_stats

    shutil.copytree(new, old)
    info = json.loads((new / "meta/info.json").read_text())
    f = info["features"]
    names = f[OBS_STATE]["names"] + f[OBS_ENV_STATE]["names"]
    feats = {OBS_STATE: {"dtype": "float32", "shape": [len(names)], "names": names}}
    for k, v in f.items():
        if k in (OBS_STATE, OBS_ENV_STATE, ACTION):
            continue
        feats[{RAW_SENSORS: OLD_SENSORS, COMMAND_BINS: "action"}.get(k, k)] = v
    info["features"] = feats
    (old / "meta/info.json").write_text(json.dumps(info, indent=4))
    schema = get_hf_features_from_features({k: {**v, "shape": tuple(v["shape"])} for k, v in feats.items()
                                            if v["dtype"] != "video"}).arrow_schema
    per_episode = {}
    for path in sorted((new / "data").glob("*/*.parquet")):
        t = pq.read_table(path)
        state = np.concatenate([np.stack(t.column(k).to_numpy(zero_copy_only=False)) for k in (OBS_STATE, OBS_ENV_STATE)],
                               axis=1).astype(np.float32)
        cols = []
        for field in schema:
            if field.name == OBS_STATE:
                flat = pa.array(state.reshape(-1), type=pa.float32())
                cols.append(pa.FixedSizeListArray.from_arrays(flat, type=field.type))
            else:
                cols.append(t.column({OLD_SENSORS: RAW_SENSORS, "action": COMMAND_BINS}.get(field.name, field.name)))
        pq.write_table(pa.Table.from_arrays(cols, schema=schema), old / path.relative_to(new))
        ep = t.column("episode_index").to_numpy()
        for e in np.unique(ep):
            per_episode[int(e)] = frame_stats(state[ep == e])
    for path in sorted((new / "meta/episodes").glob("*/*.parquet")):
        rows = pq.read_table(path).to_pylist()
        out = []
        for r in rows:
            d = {}
            for c, v in r.items():
                if c.startswith((f"stats/{OBS_ENV_STATE}/", f"stats/{ACTION}/")):
                    continue
                if c.startswith(f"stats/{OBS_STATE}/"):
                    v = np.asarray(per_episode[r["episode_index"]][c.split("/")[-1]]).tolist()
                c = c.replace(f"stats/{RAW_SENSORS}/", f"stats/{OLD_SENSORS}/").replace(f"stats/{COMMAND_BINS}/",
                                                                                     "stats/action/")
                d[c] = v
            out.append(d)
        pq.write_table(pa.Table.from_pylist(out), old / path.relative_to(new))
    stats = json.loads((new / "meta/stats.json").read_text())
    stats[OBS_STATE] = {k: np.asarray(v).tolist() for k, v in
                        aggregate_stats([{"x": s} for s in per_episode.values()])["x"].items()}
    stats.pop(OBS_ENV_STATE), stats.pop(ACTION)
    stats = {{RAW_SENSORS: OLD_SENSORS, COMMAND_BINS: "action"}.get(k, k): v for k, v in stats.items()}
    (old / "meta/stats.json").write_text(json.dumps(stats, indent=4))
    meta = json.loads((new / ARMDATA_META).read_text())
    meta.update(format=OLD_FORMAT, features={OBS_STATE: names, OLD_SENSORS: meta["features"][RAW_SENSORS]})
    (old / ARMDATA_META).write_text(json.dumps(meta, indent=1))


def _columns(root: Path) -> dict[str, np.ndarray]:
    t = pq.read_table(sorted((root / "data").glob("*/*.parquet")))
    return {c: np.asarray(t.column(c).to_pylist(), dtype=float) for c in t.column_names}


@pytest.fixture(params=["grasp_dataset", "video_dataset"])
def old_dataset(request, tmp_path) -> tuple[Path, Path]:
    new = request.getfixturevalue(request.param)
    old = tmp_path / "old"
    write_old_layout(new, old)
    return new, old


def test_migrating_the_old_layout_gives_what_a_build_writes_now(old_dataset, capsys):
    new, old = old_dataset
    assert [p for p in validate_dataset(old) if "armdata migrate" in p]
    assert migrate_main([str(old)]) == 0
    assert "bit for bit" in capsys.readouterr().err
    assert validate_dataset(old) == []
    a, b = _columns(new), _columns(old)
    assert list(a) == list(b)  # the same columns, in the writer's order
    for c in a:
        assert np.array_equal(a[c], b[c], equal_nan=True), f"data column {c!r} differs"
    assert json.loads((new / "meta/stats.json").read_text()) == json.loads((old / "meta/stats.json").read_text())
    ia, ib = (json.loads((r / "meta/info.json").read_text()) for r in (new, old))
    assert ia["features"] == ib["features"]
    ea, eb = (pq.read_table(r / "meta/episodes/chunk-000/file-000.parquet") for r in (new, old))
    assert ea.column_names == eb.column_names
    assert ea.to_pylist() == eb.to_pylist()
    ma, mb = (json.loads((r / ARMDATA_META).read_text()) for r in (new, old))
    assert mb["format"] == "armdata/2" and mb["features"] == ma["features"]
    assert mb["migrated"]["from"] == OLD_FORMAT and mb["migrated"]["action_targets"] == "exact"
    assert (old / "README.md").read_text().count("command.bins") >= 1
    assert not list(old.parent.glob(".old.migrating-*"))
    # a second run is a no-op
    before = {p: p.stat().st_mtime_ns for p in old.rglob("*") if p.is_file()}
    assert migrate_main([str(old)]) == 0
    assert "nothing to do" in capsys.readouterr().err
    assert before == {p: p.stat().st_mtime_ns for p in old.rglob("*") if p.is_file()}


def test_the_txl_loader_reads_the_same_state_and_bins_before_and_after(grasp_dataset, tmp_path):
    """Our Transformer-XL keeps its state vector (robot + task channels, in channel order) and its bins."""
    from policies.txl.data import DatasetError, load_episodes, read_armdata_meta

    old = tmp_path / "old"
    write_old_layout(grasp_dataset, old)
    t = pq.read_table(old / "data/chunk-000/file-000.parquet", columns=[OBS_STATE, "action"])
    state, bins = (np.stack(t.column(k).to_numpy(zero_copy_only=False)) for k in (OBS_STATE, "action"))
    with pytest.raises(DatasetError, match=f"run `armdata migrate {old}`"):
        read_armdata_meta(old)
    assert migrate_main([str(old)]) == 0
    meta = read_armdata_meta(old)
    eps = load_episodes(meta)
    assert np.array_equal(np.concatenate([e.states for e in eps]), state)
    assert np.array_equal(np.concatenate([e.actions for e in eps]), bins)
    assert meta.state_names == json.loads((old / ARMDATA_META).read_text())["cleaning"]["stats"]["names_out"]


def test_every_loader_refuses_the_old_layout_naming_armdata_migrate(grasp_dataset, tmp_path, capsys):
    from armdata.dataset.build import main as build_main
    from armdata.dataset.inspect import main as inspect_main
    from armdata.dataset.merge import main as merge_main
    from armdata.errors import ConfigError
    from armdata.viz.dataset import ArmDataset

    old = tmp_path / "old"
    write_old_layout(grasp_dataset, old)
    hint = f"armdata migrate {old}"
    with pytest.raises(ConfigError, match=hint):
        ArmDataset(old)
    assert inspect_main([str(old), f"--out={tmp_path / 'inspect'}"]) == 2
    assert hint in capsys.readouterr().err
    meta = json.loads((old / ARMDATA_META).read_text())
    meta["shard"] = {"index": 0, "count": 1}
    (old / ARMDATA_META).write_text(json.dumps(meta))
    assert merge_main([str(old), f"--output={tmp_path / 'merged'}"]) == 2
    assert hint in capsys.readouterr().err and not (tmp_path / "merged").exists()
    meta.pop("shard")
    (old / ARMDATA_META).write_text(json.dumps(meta))
    # rebuilding its recipe into it: not "up to date"
    assert build_main([str(old / "meta/recipe.yaml"), f"--root={old}"]) == 2
    assert f"armdata migrate {old}" in capsys.readouterr().err


def test_migrate_refuses_what_it_cannot_migrate(tmp_path, capsys):
    assert migrate_main([str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert migrate_main([]) == 2 and migrate_main(["a", "b"]) == 2
