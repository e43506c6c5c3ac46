"""`armdata build --shard=I/N` + `armdata merge`: shards of a small recipe merge to the single-machine build (every
file but the provenance byte for byte: data columns, per-episode and dataset stats, videos, cleaning stats), and
bad input is refused with the value named and nothing written."""

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from dataset_helpers import DIRTY, build_ok, write_recipe
from test_build import SHORT_DR, dataset_files

from armdata.constants import ARMDATA_META, OBS_ENV_STATE, OBS_STATE, RAW_SENSORS
from armdata.dataset.build import Shard
from armdata.dataset.build import main as build_main
from armdata.dataset.merge import main as merge_main
from armdata.dataset.merge import same_as_single_build
from armdata.dataset.validate import validate_dataset
from armdata.errors import ConfigError

EPISODES = 5
# dirty sensors and a dead channel group (the cleaning drops it), one small camera (videos are merged too)
FIELDS = dict(episodes=EPISODES, env={"sensors": {**DIRTY, "dead_channels": ["tcp_acc"]}},
              camera={"enabled": True, "names": ["front"], "width": 32, "height": 32})


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> dict:
    """The recipe built whole, as 3 shards, and the shards merged (given out of order)."""
    d = tmp_path_factory.mktemp("shards")
    recipe = write_recipe(d, "dr_shards", SHORT_DR, **FIELDS)
    build_ok(recipe, f"--root={d / 'whole'}")
    shards = [d / f"s{i}" for i in range(3)]
    for i, root in enumerate(shards):
        build_ok(recipe, f"--shard={i}/3", f"--root={root}")
    assert merge_main([str(shards[2]), str(shards[0]), str(shards[1]), f"--output={d / 'merged'}"]) == 0
    return {"dir": d, "recipe": recipe, "whole": d / "whole", "shards": shards, "merged": d / "merged"}


def _meta(root: Path) -> dict:
    return json.loads((root / ARMDATA_META).read_text())


def _columns(root: Path) -> dict[str, np.ndarray]:
    t = pq.read_table(sorted((root / "data").glob("*/*.parquet")))
    return {c: np.asarray(t.column(c).to_pylist(), dtype=float) for c in t.column_names}


def assert_merged_equals_single_build(whole: Path, merged: Path) -> None:
    """Every data column and every stat equal; then every file byte for byte, the provenance record aside (it
    differs by where and when it was built, and the merge adds its `merged` record)."""
    a, b = _columns(whole), _columns(merged)
    assert sorted(a) == sorted(b)
    for c in a:
        assert np.array_equal(a[c], b[c], equal_nan=True), f"data column {c!r} differs"
    sa, sb = (json.loads((r / "meta/stats.json").read_text()) for r in (whole, merged))
    assert sa == sb, [k for k in sa if sa[k] != sb.get(k)]
    ma, mb = _meta(whole), _meta(merged)
    assert ma["cleaning"] == mb["cleaning"]  # fitted on all episodes: config, stats, report
    assert ma["episodes"] == mb["episodes"] and ma["attempts"] == mb["attempts"]
    for k in ("recipe_hash", "simulation_key", "features", "actions", "task", "format"):
        assert ma[k] == mb[k], k
    assert {**ma["recipe"], "root": None} == {**mb["recipe"], "root": None}
    fa, fb = dataset_files(whole), dataset_files(merged)
    assert sorted(fa) == sorted(fb)
    differ = [k for k in fa if fa[k] != fb[k] and k != ARMDATA_META]
    assert differ == [], f"files differ: {differ}"


def test_merged_shards_equal_the_single_build_and_validate(built):
    from lerobot.datasets import LeRobotDataset

    whole, merged = built["whole"], built["merged"]
    assert validate_dataset(merged) == []
    assert_merged_equals_single_build(whole, merged)
    meta = _meta(merged)
    assert "shard" not in meta
    assert meta["merged"]["shards"] == 3 and meta["merged"]["same_as_single_build"] is True
    assert [s["shard"] for s in meta["merged"]["from"]] == ["0/3", "1/3", "2/3"]
    dropped = [c["name"] for c in meta["cleaning"]["report"]["channels"] if c["dropped"]]
    assert dropped == ["tcp_acc.x", "tcp_acc.y", "tcp_acc.z"]
    ds = LeRobotDataset("local/dr_shards", root=merged)
    assert ds.num_episodes == EPISODES and ds[len(ds) - 1][OBS_STATE].shape == (len(meta["features"][OBS_STATE]),)
    assert not list(built["dir"].glob(".merged.merging-*")) and not (built["dir"] / ".merged.merge-lock").exists()


def test_each_shard_is_a_valid_dataset_recording_which_shard_it_is(built):
    whole = _meta(built["whole"])
    seeds = []
    for i, root in enumerate(built["shards"]):
        assert validate_dataset(root) == []
        meta = _meta(root)
        lo, hi = i * EPISODES // 3, (i + 1) * EPISODES // 3
        assert meta["shard"] == {"index": i, "count": 3, "block": [lo, hi]}
        assert meta["recipe_hash"] == whole["recipe_hash"]  # the shard is not part of the recipe's fingerprint
        assert [e["attempt"] for e in meta["episodes"]] == list(range(lo, hi))
        seeds += [e["seed"] for e in meta["episodes"]]
        assert f"| shard | {i} of 3" in (root / "README.md").read_text()
    assert seeds == [e["seed"] for e in whole["episodes"]]
    # a shard's own cleaning fit saw only its episodes: its state differs from the whole build's
    s0, w = _columns(built["shards"][0]), _columns(built["whole"])
    n0 = len(s0["index"])
    assert np.array_equal(s0[RAW_SENSORS], w[RAW_SENSORS][:n0], equal_nan=True)
    assert not (np.array_equal(s0[OBS_STATE], w[OBS_STATE][:n0])
                and np.array_equal(s0[OBS_ENV_STATE], w[OBS_ENV_STATE][:n0]))


def test_rebuilding_a_shard_and_remerging_are_no_ops(built, capsys):
    before = dataset_files(built["shards"][1])
    assert build_main([str(built["recipe"]), "--shard=1/3", f"--root={built['shards'][1]}"]) == 0
    assert "up to date" in capsys.readouterr().err
    assert dataset_files(built["shards"][1]) == before
    merged_before = dataset_files(built["merged"])
    assert merge_main([*map(str, built["shards"]), f"--output={built['merged']}"]) == 0
    assert "up to date" in capsys.readouterr().err
    assert dataset_files(built["merged"]) == merged_before
    # another shard's root, or the whole dataset's, is refused as a shard root (and the other way round)
    assert build_main([str(built["recipe"]), "--shard=0/3", f"--root={built['shards'][1]}"]) == 2
    assert "shard 1/3 of this recipe, not shard 0/3" in capsys.readouterr().err
    assert build_main([str(built["recipe"]), f"--root={built['shards'][1]}"]) == 2
    assert "shard 1/3 of this recipe, not the whole dataset" in capsys.readouterr().err


@pytest.mark.parametrize("value, says", [
    ("3/2", "shard 3 does not exist among 2 shards; allowed I in 0..1"),
    ("2/2", "shard 2 does not exist among 2 shards"),
    ("0/0", "the number of shards N is 0; allowed N >= 1"),
    ("abc", "allowed I/N"),
    ("1/", "allowed I/N"),
    ("-1/2", "allowed I/N"),
    ("0/6", f"6 shards of {EPISODES} episodes would leave shards empty; allowed N <= episodes ({EPISODES})"),
])
def test_bad_shard_values_are_refused_naming_the_value(tmp_path, capsys, value, says):
    recipe = write_recipe(tmp_path, "bad", SHORT_DR, episodes=EPISODES)
    assert build_main([str(recipe), f"--shard={value}", f"--root={tmp_path / 'out'}"]) == 2
    err = capsys.readouterr().err
    assert f"--shard={value!r}" in err and says in err, err
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.partial").exists()


def test_shard_default_root_and_split_of_the_attempts():
    with pytest.raises(ConfigError, match="given twice"):
        from armdata.dataset.build import _shard_arg

        _shard_arg(["--shard=0/2", "--shard", "1/2"])
    assert str(Shard.parse(" 1 / 4 ")) == "1/4"
    for n_eps, n in ((5, 3), (7, 7), (10, 4), (1, 1)):
        limit = 3 * n_eps + 10
        shards = [Shard(i, n) for i in range(n)]
        blocks = [list(s.block(n_eps)) for s in shards]
        assert sum(blocks, []) == list(range(n_eps))  # the blocks are the single build's episodes, in order
        tries = [s.attempts(n_eps, limit) for s in shards]
        assert sorted(sum(tries, [])) == list(range(limit))  # every attempt belongs to exactly one shard
        assert all(t == sorted(t) and t[:len(b)] == b for t, b in zip(tries, blocks, strict=True))


def test_same_as_single_build_only_when_every_block_was_kept():
    from armdata.dataset.merge import ShardDir

    def shard(i, n, block, attempts):
        return ShardDir(Path(f"s{i}"), {"shard": {"index": i, "count": n, "block": block},
                                        "episodes": [{"attempt": a} for a in attempts]}, i, n)

    assert same_as_single_build([shard(0, 2, [0, 2], [0, 1]), shard(1, 2, [2, 5], [2, 3, 4])]) == (True, [])
    # the expert failed attempt 3: shard 1 took its overflow attempt 5 + 1 = 6, a single build would take 5
    assert same_as_single_build([shard(0, 2, [0, 2], [0, 1]), shard(1, 2, [2, 5], [2, 4, 6])]) == (False, [3])


def test_merge_refuses_bad_shard_sets_naming_them(built, tmp_path, capsys):
    s0, s1, s2 = map(str, built["shards"])
    out = tmp_path / "out"

    def refused(*args) -> str:
        assert merge_main([*args, f"--output={out}"]) == 2
        assert not out.exists() and not list(tmp_path.glob(".out.*"))
        return capsys.readouterr().err

    err = refused(s0, s2)
    assert "shard 1/3 is missing" in err and f"0/3 ({s0!r})" in err and "--shard=1/3" in err
    assert "shard 0/3 is given twice" in refused(s0, s1, s2, s0)
    assert "it is a whole dataset, not a shard" in refused(s0, s1, str(built["whole"]))
    assert "does not exist" in refused(s0, s1, str(tmp_path / "nope"))
    assert "no SHARD_DIR given" in refused()
    # a shard of another recipe (another seed): its recipe hash and the differing field are named
    other = write_recipe(tmp_path, "dr_shards", SHORT_DR, **{**FIELDS, "episodes": 3}, seed=7)
    build_ok(other, "--shard=1/3", f"--root={tmp_path / 'other'}")
    err = refused(s0, str(tmp_path / "other"), s2)
    h0, h1 = _meta(built["shards"][0])["recipe_hash"], _meta(tmp_path / "other")["recipe_hash"]
    assert "shards of different recipes" in err and h0 in err and h1 in err and "seed: 0 vs 7" in err
    build_ok(other, "--shard=0/2", f"--root={tmp_path / 'other2'}")
    assert "shards of different" in refused(s0, s1, s2, str(tmp_path / "other2"))
    assert "unknown option '--outptu'" in refused(s0, "--outptu=x")


def test_merge_refuses_an_output_holding_something_else(built, tmp_path, capsys):
    shards = [*map(str, built["shards"])]
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    assert merge_main([*shards, f"--output={busy}"]) == 2
    assert f"--output={str(busy)!r} is invalid: it already holds files that are not a dataset" in capsys.readouterr().err
    assert sorted(p.name for p in busy.iterdir()) == ["notes.txt"]
    assert merge_main([*shards, f"--output={built['whole']}"]) == 2  # the single build: not a merge of shards
    assert "it already holds a dataset of the shards' recipe that is not their merge (a single build)" in \
        capsys.readouterr().err
    assert merge_main([*shards, f"--output={built['shards'][0] / 'inside'}"]) == 2
    assert "overlaps shard 0/3" in capsys.readouterr().err
    assert merge_main(shards) == 2 and "--output is missing" in capsys.readouterr().err


def test_a_merge_that_fails_validation_leaves_nothing(built, tmp_path, monkeypatch, capsys):
    import armdata.dataset.validate as validate

    monkeypatch.setattr(validate, "validate_dataset", lambda root: ["[stats] made up"])
    out = tmp_path / "m"
    assert merge_main([*map(str, built["shards"]), f"--output={out}"]) == 1
    assert "failed validation" in capsys.readouterr().err
    assert sorted(tmp_path.iterdir()) == []  # no output, no scratch copy, no lock


def test_shards_replacing_a_failed_attempt_merge_and_say_so(tmp_path, capsys):
    # 7 s is short for the grasp expert: some attempts fail, and a shard replaces them from its overflow seeds
    recipe = write_recipe(tmp_path, "g", {"type": "grasp", "max_seconds": 7.0, "time_threshold_s": 2.5},
                          episodes=6, max_attempts=14)
    for i in range(2):
        build_ok(recipe, f"--shard={i}/2", f"--root={tmp_path / f's{i}'}")
    capsys.readouterr()
    assert merge_main([str(tmp_path / "s1"), str(tmp_path / "s0"), f"--output={tmp_path / 'm'}"]) == 0
    err = capsys.readouterr().err
    assert validate_dataset(tmp_path / "m") == []
    meta = _meta(tmp_path / "m")
    shards = [_meta(tmp_path / f"s{i}") for i in range(2)]
    kept_blocks = all([e["attempt"] for e in m["episodes"]] == list(range(*m["shard"]["block"])) for m in shards)
    assert meta["merged"]["same_as_single_build"] is kept_blocks
    assert ("is not episode for episode what one machine builds" in err) is not kept_blocks
    assert [e["attempt"] for e in meta["episodes"]] == [e["attempt"] for m in shards for e in m["episodes"]]
    assert meta["attempts"]["total"] == sum(m["attempts"]["total"] for m in shards)
