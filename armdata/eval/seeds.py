"""Which seeds a closed-loop evaluation runs: held out from every seed a controller was trained on.

A policy folder records its training seeds in `<folder>/training/dataset_meta.json` (`seeds`, written by
pretraining), so that it holds them out without its datasets at hand. Held-out seeds start at `HELD_OUT_SEED`.

Dataset episode seeds are 32-bit hashes (`armdata.rollout.episode_seed`), spread over 0..2**32-1, so a few fall
at or above `HELD_OUT_SEED` (the shipped PathPlanning data holds 1,014,129): held-out seeds always skip the
recorded ones. A baseline, which has no training record, skips `known_training_seeds()`: those of every policy
folder under `pretrained/` and every dataset under `datasets/`.
"""

from __future__ import annotations

import json
from pathlib import Path

HELD_OUT_SEED = 1_000_000


def held_out_seeds(n: int, start: int = HELD_OUT_SEED, exclude: set[int] | None = None) -> list[int]:
    """The first `n` seeds from `start` on that are not in `exclude`."""
    exclude = exclude or set()
    out, s = [], start
    while len(out) < n:
        if s not in exclude:
            out.append(s)
        s += 1
    return out


def dataset_seeds(roots: list[str | Path]) -> list[int]:
    """Every episode's simulation seed in the datasets at `roots` (meta/episodes column "seed"), sorted."""
    import pyarrow.parquet as pq

    seeds: set[int] = set()
    for root in roots:
        for f in sorted((Path(root) / "meta" / "episodes").glob("**/*.parquet")):
            t = pq.read_table(f)
            if "seed" in t.column_names:
                seeds.update(int(s) for s in t.column("seed").to_pylist())
    return sorted(seeds)


def known_training_seeds(roots: list[str | Path] | None = None) -> set[int]:
    """Every seed recorded by the policy folders under `<root>/pretrained/` (`**/training/dataset_meta.json`) and
    the datasets under `<root>/datasets/` (`*/meta/episodes`), for each root (default: the repository and the
    working directory)."""
    if roots is None:
        roots = [Path(__file__).resolve().parents[2], Path.cwd()]
    seeds: set[int] = set()
    for root in dict.fromkeys(Path(r).resolve() for r in roots):
        for meta in sorted((root / "pretrained").glob("**/training/dataset_meta.json")):
            seeds |= training_seeds(meta.parent.parent)
        datasets = sorted(d for d in (root / "datasets").glob("*") if (d / "meta" / "episodes").is_dir())
        seeds.update(dataset_seeds(datasets))
    return seeds


def training_seeds(policy_dir: str | Path | list) -> set[int]:
    """Episode seeds of every training dataset, as the folder records them (`seeds`, written by pretraining); for a
    folder from before that record, its first dataset's recipe episodes and the datasets' meta/episodes where
    they are still there. Of every folder's, for a list."""
    if isinstance(policy_dir, (list, tuple)):
        return set().union(*[training_seeds(d) for d in policy_dir])
    meta_file = Path(policy_dir) / "training" / "dataset_meta.json"
    if not meta_file.is_file():
        return set()
    meta = json.loads(meta_file.read_text())
    if "seeds" in meta:
        return {int(s) for s in meta["seeds"]}
    seeds: set[int] = {int(e["seed"]) for e in meta.get("armdata", {}).get("episodes", []) if "seed" in e}
    return seeds | set(dataset_seeds(meta.get("datasets", [])))
