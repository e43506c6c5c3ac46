"""Plain helpers of the fine-tuning tests, imported by name (a conftest.py is not importable across folders)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
GRASP_RECIPE = REPO / "recipes" / "finetune_grasp.yaml"
# a run that takes a few seconds: one actor process, two lanes, tiny batches, two evaluation episodes
TINY_RUN = ["--workers=1", "--lanes=2", "--round_steps=16", "--eval_every=64", "--eval_episodes=2",
            "--demo_episodes=1", "--learning_starts=32", "--batch_size=32", "--value_warmup=4", "--progress=false",
            "--n_step=3", "--q.hidden=32", "--q.branch_hidden=8"]


def raw_episodes(root: Path) -> list[np.ndarray]:
    """Every episode's raw sensor readings (T, D_raw) of an armdata dataset, in episode order."""
    import pyarrow.parquet as pq

    from armdata.constants import RAW_SENSORS

    rows: dict[int, list[np.ndarray]] = {}
    for f in sorted((Path(root) / "data").glob("**/*.parquet")):
        t = pq.read_table(f, columns=[RAW_SENSORS, "episode_index"])
        sensors = np.asarray(t.column(RAW_SENSORS).to_pylist(), dtype=np.float32)
        for i, e in enumerate(t.column("episode_index").to_pylist()):
            rows.setdefault(int(e), []).append(sensors[i])
    return [np.stack(rows[e]) for e in sorted(rows)]


def closed_loop_differ(ref, ours, folder, seeds) -> tuple[int, int]:
    """(joint-steps that differ, joint-steps): controller `ref` drives the env of pretrained `folder` on `seeds`,
    `ours` sees the same observations and answers at every step."""
    from armdata.envs import make_env
    from armdata.eval.loop import policy_env_config

    env = make_env(policy_env_config(folder))
    differ = total = 0
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            ref.reset()
            ours.reset()
            done = False
            while not done:
                a, b = ref(obs), ours(obs)
                differ += int((a != b).sum())
                total += a.size
                obs, _, terminated, truncated, _ = env.step(a)
                done = terminated or truncated
    finally:
        env.close()
    return differ, total
