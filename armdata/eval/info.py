"""`eval_info.json`: a closed-loop result in the layout `lerobot-eval` writes, plus this project's fields.

lerobot 0.6.1 (`lerobot/scripts/lerobot_eval.py`, `eval_policy`) writes, per task:

    {"per_episode": [{"episode_ix", "sum_reward", "max_reward", "success", "seed"}, ...],
     "aggregated": {"avg_sum_reward", "avg_max_reward", "pc_success", "eval_s", "eval_ep_s"}}

Those keys are kept as they are (each episode also gets its `steps` and failure `reason`); our fields sit beside
them: `task`, `controller`, `success` (with its 95 % Wilson interval), `failures`, `episode_length`,
`decision_time` (4.2's definition, see `DECISION_TIME`), `seeds`, `env_overrides`, `env`, `run`
(docs/evaluation.md describes each).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from armdata.eval.loop import ClosedLoopResult

EVAL_INFO = "eval_info.json"
FORMAT = 1  # of our fields; lerobot's keep lerobot's meaning
DECISION_TIME = ("wall time per step from the raw observation handed to the controller to the discrete command it "
                 "returns: rendering its cameras, preprocessing (cleaning, normalisation, features), the model and "
                 "postprocessing included; the simulator step excluded. reset_ms: the controller's reset at each "
                 "episode start (where the scripted expert plans), apart from the per-step figures")


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval of a success rate `successes / n` (95 % for the default z): (low, high) in [0, 1]."""
    if n <= 0:
        return float("nan"), float("nan")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"mean": None, "std": None, "p50": None, "p99": None, "min": None, "max": None}
    return {"mean": float(x.mean()), "std": float(x.std()), "p50": float(np.percentile(x, 50)),
            "p99": float(np.percentile(x, 99)), "min": float(x.min()), "max": float(x.max())}


def eval_info(res: ClosedLoopResult, *, controller: dict, seed_start: int, held_out: str, env_overrides: list[str],
              env: dict, run: dict) -> dict:
    """The whole `eval_info.json` of `res`: lerobot's `per_episode` and `aggregated`, then our fields.

    `controller`: what drove ({"kind": "baseline" | "policy", "name": ..., ...}); `held_out`: how the seeds were
    held out; `env`: the full EnvConfig as a dict; `run`: how it ran (the command line, workers)."""
    eps = res.episodes
    n, k = len(eps), sum(e.success for e in eps)
    sums = np.array([e.sum_reward for e in eps], dtype=np.float64)
    maxes = np.array([e.max_reward for e in eps], dtype=np.float64)
    lengths = np.array([e.steps for e in eps], dtype=np.float64)
    low, high = wilson_interval(k, n)
    times = res.step_ms
    return {
        "per_episode": [{"episode_ix": i, "sum_reward": e.sum_reward, "max_reward": e.max_reward,
                         "success": bool(e.success), "seed": int(e.seed), "steps": int(e.steps),
                         "reason": e.failure, **({"task": e.task_info} if e.task_info else {})}
                        for i, e in enumerate(eps)],
        "aggregated": {
            "avg_sum_reward": float(np.nanmean(sums)) if n else float("nan"),
            "avg_max_reward": float(np.nanmean(maxes)) if n else float("nan"),
            "pc_success": 100.0 * k / n if n else float("nan"),
            "eval_s": res.seconds,
            "eval_ep_s": res.seconds / n if n else float("nan"),
        },
        "format": FORMAT,
        "task": res.task,
        "controller": controller,
        "success": {"successes": int(k), "episodes": n, "rate": k / n if n else float("nan"),
                    "ci95": [low, high], "ci_method": "wilson"},
        "failures": dict(sorted(res.failures.items(), key=lambda x: (-x[1], x[0]))),
        **({"heading": _heading(res.heading)} if res.heading is not None else {}),
        "episode_length": {"unit": "steps", "control_hz": env.get("sim", {}).get("control_hz"),
                           **_stats(lengths)},
        "decision_time": {"unit": "ms", **_stats(times), "steps": int(times.size), "torch_threads": res.threads,
                          "workers": res.workers, "definition": DECISION_TIME,
                          "reset_ms": _stats([e.reset_ms for e in eps])},
        "seeds": [int(e.seed) for e in eps],
        "seed_start": int(seed_start),
        "held_out": held_out,
        "env_overrides": list(env_overrides),
        "env": env,
        "run": run,
    }


def _heading(counts: dict[str, int]) -> dict:
    """DelayedReach's choice of target, apart from the reach: episodes heading for the cued target (with a Wilson
    interval on their rate), for another target, or never leaving home."""
    n = sum(counts.values())
    low, high = wilson_interval(counts["cued"], n)
    return {**counts, "episodes": n, "rate_cued": counts["cued"] / n if n else float("nan"), "ci95": [low, high],
            "definition": "the target whose distance from the TCP shrank most as a share of its distance from "
                          "home, at the episode's last step (none: the TCP never left the home ball)"}


def write_eval_info(out_dir: str | Path, info: dict) -> Path:
    """Write `info` to `out_dir/eval_info.json` atomically (a temporary file renamed into place)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / EVAL_INFO
    tmp = out_dir / f".{EVAL_INFO}.{os.getpid()}.tmp"
    try:
        tmp.write_text(json.dumps(info, indent=2, allow_nan=True) + "\n")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
