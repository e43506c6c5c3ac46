"""Stock LeRobot policies on armdata's tasks: ACT and Diffusion Policy trained with `lerobot-train` on our datasets,
evaluated with `lerobot-eval` in our tasks on the held-out seeds our Transformer-XL folders are evaluated on, and
reported beside them by `armdata report`.

    python benchmarks/lerobot_policies.py --dataset grasp=out/lerobot/data/grasp1000 \\
        --dataset path_planning=out/lerobot/data/pp300 --out out/lerobot/bench --episodes 20

For every (method, task): `lerobot-train` (CPU, offline, `--steps` per method below or `--steps METHOD=N`), then
`lerobot-eval --env.type=armdata --seed=1000000` (armdata eval's first held-out seed, so both see the same
scenes); our folders `pretrained/<task>` run through `armdata eval` (their own held-out seeds, which start at the
same seed) and through `lerobot-eval` (the same success, a check of the env plugin). Each lerobot-eval result is also
written as an armdata `eval_info.json` under OUT/run/<method>/<task>/ with a `suite_cell.json` naming the row, so
`armdata report OUT/run` puts ACT and Diffusion beside TXL. Wall times of every command are in OUT/timings.json.

`--ranges ROOT...` instead prints, for each dataset, the range of every feature a stock policy would read or predict
after lerobot's own normaliser (MEAN_STD and MIN_MAX with the dataset's meta/stats.json, in the feature's dtype, as
lerobot casts them), over every frame: the figures of docs/lerobot.md, before (format armdata/1) and after.

Steps already done (a checkpoint, an eval_info.json) are skipped on a rerun. The training settings are small on
purpose (this project's shared 2-core CPU machine): see METHODS; docs/lerobot.md has the figures of a run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SEED = 1_000_000  # armdata.eval.seeds.HELD_OUT_SEED

# stock policies, sized for a CPU budget of minutes; every other field is lerobot's default
METHODS = {
    "act": {"label": "ACT (lerobot-train)", "steps": 3000, "batch_size": 32, "args": [
        "--policy.type=act", "--policy.pretrained_backbone_weights=null", "--policy.chunk_size=10",
        "--policy.n_action_steps=1", "--policy.dim_model=128", "--policy.dim_feedforward=512",
        "--policy.n_heads=4", "--policy.n_encoder_layers=2", "--policy.optimizer_lr=1e-4"]},
    "diffusion": {"label": "Diffusion Policy (lerobot-train)", "steps": 3000, "batch_size": 32, "args": [
        "--policy.type=diffusion", "--policy.horizon=16", "--policy.n_obs_steps=2", "--policy.n_action_steps=8",
        "--policy.down_dims=[64,128,256]", "--policy.diffusion_step_embed_dim=64",
        "--policy.noise_scheduler_type=DDIM", "--policy.num_inference_steps=10"]},
}


def _run(cmd: list[str], log: Path, timings: dict, key: str) -> None:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    log.parent.mkdir(parents=True, exist_ok=True)
    print(f"[{key}] {' '.join(cmd)}", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    with open(log, "w") as f:
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=REPO).returncode
    timings[key] = {"seconds": round(time.monotonic() - t0, 1), "command": cmd, "log": str(log), "returncode": rc}
    if rc != 0:
        raise SystemExit(f"{key} failed (rc {rc}); see {log}")


def train(method: str, task: str, dataset: Path, out: Path, steps: int, timings: dict) -> Path:
    spec = METHODS[method]
    ckpt = out / "train" / f"{method}_{task}"
    model = ckpt / "checkpoints" / "last" / "pretrained_model"
    if model.is_dir():
        return model
    cmd = [sys.executable, "-m", "lerobot.scripts.lerobot_train", *spec["args"], f"--dataset.repo_id=local/{task}",
           f"--dataset.root={dataset}", "--policy.device=cpu", "--policy.push_to_hub=false", f"--steps={steps}",
           f"--batch_size={spec['batch_size']}", "--num_workers=0", f"--save_freq={steps}", "--log_freq=100",
           "--env_eval_freq=0", "--seed=0", f"--output_dir={ckpt}"]
    _run(cmd, out / "logs" / f"train_{method}_{task}.log", timings, f"train/{method}/{task}")
    return model


def lerobot_eval(policy: Path, task: str, n: int, raw: Path, timings: dict, key: str) -> dict:
    if not (raw / "eval_info.json").is_file():
        cmd = [sys.executable, "-m", "lerobot.scripts.lerobot_eval", f"--policy.path={policy}", "--env.type=armdata",
               f"--env.task={task}", f"--eval.n_episodes={n}", "--eval.batch_size=1", "--policy.device=cpu",
               f"--seed={SEED}", f"--output_dir={raw}"]
        _run(cmd, raw.parent / f"{raw.name}.log", timings, key)
    return json.loads((raw / "eval_info.json").read_text())


def as_armdata_eval_info(info: dict, *, task: str, method: str, label: str, policy: Path, raw: Path) -> dict:
    """lerobot-eval's eval_info.json (per_task metrics, seeds --seed + i) in the fields `armdata report` reads."""
    from armdata.eval.info import wilson_interval

    m = info["per_task"][0]["metrics"]
    succ = [bool(s) for s in m["successes"]]
    k, n = sum(succ), len(succ)
    lo, hi = wilson_interval(k, n)
    return {
        "per_episode": [{"episode_ix": i, "sum_reward": r, "max_reward": x, "success": s, "seed": SEED + i}
                        for i, (r, x, s) in enumerate(zip(m["sum_rewards"], m["max_rewards"], succ, strict=True))],
        "aggregated": {k_: info["overall"][k_] for k_ in ("avg_sum_reward", "avg_max_reward", "pc_success", "eval_s",
                                                          "eval_ep_s")},
        "format": 1, "task": task,
        "controller": {"kind": "lerobot", "name": method, "policy": str(policy)},
        "success": {"successes": k, "episodes": n, "rate": k / n if n else float("nan"), "ci95": [lo, hi],
                    "ci_method": "wilson"},
        "seeds": [SEED + i for i in range(n)], "seed_start": SEED,
        "held_out": "lerobot-eval --seed=1000000: episode i runs seed 1000000 + i, none of them a training seed",
        "source": str(raw / "eval_info.json"),
        "run": {"finished": datetime.now(UTC).isoformat(timespec="seconds"), "label": label},
    }


def write_cell(run: Path, method: str, task: str, info: dict, label: str, family: str) -> None:
    d = run / method / task
    d.mkdir(parents=True, exist_ok=True)
    (d / "eval_info.json").write_text(json.dumps(info, indent=1))
    (d / "suite_cell.json").write_text(json.dumps({"label": label, "family": family}))


def normalised_ranges(root: Path) -> dict[str, dict]:
    """{mode: {feature: (min, max, non-finite count)}} of every non-visual policy feature of the dataset at `root`
    after lerobot's NormalizerProcessorStep (its `_apply_transform`, the code path of a training batch)."""
    import logging

    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    import torch
    from lerobot.configs.types import FeatureType, NormalizationMode
    from lerobot.datasets import LeRobotDataset
    from lerobot.processor.normalize_processor import NormalizerProcessorStep
    from lerobot.utils.feature_utils import dataset_to_policy_features

    ds = LeRobotDataset("local/ranges", root=root)
    feats = {k: v for k, v in dataset_to_policy_features(ds.meta.features).items() if v.type is not FeatureType.VISUAL}
    cols = ds.hf_dataset.with_format("torch")[:]
    out = {}
    for mode in (NormalizationMode.MEAN_STD, NormalizationMode.MIN_MAX):
        step = NormalizerProcessorStep(features=feats, norm_map={t: mode for t in FeatureType}, stats=ds.meta.stats)
        res = {}
        for k, ft in feats.items():
            x = cols[k]
            y = step._apply_transform(x.clone(), k, ft.type).double()
            bad = int((~torch.isfinite(y)).sum())
            fin = y[torch.isfinite(y)]
            res[k] = {"dtype": str(x.dtype).removeprefix("torch."), "min": float(fin.min()) if fin.numel() else None,
                      "max": float(fin.max()) if fin.numel() else None, "non_finite": bad}
        out[mode.value] = res
    return out


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "--ranges":
        for root in argv[1:]:
            print(f"## {root}")
            for mode, res in normalised_ranges(Path(root)).items():
                for k, r in res.items():
                    lo, hi = (f"{r[x]:.4g}" if r[x] is not None else "-" for x in ("min", "max"))
                    print(f"{mode:<9} {k:<32} {r['dtype']:<8} [{lo}, {hi}]  non-finite {r['non_finite']}")
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--dataset", action="append", required=True, help="TASK=ROOT, an armdata dataset per task")
    ap.add_argument("--out", default="out/lerobot/bench")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--steps", action="append", default=[], help="METHOD=N training steps (default: METHODS)")
    ap.add_argument("--methods", default="act,diffusion")
    a = ap.parse_args(argv)
    datasets = dict(x.split("=", 1) for x in a.dataset)
    steps = {m: METHODS[m]["steps"] for m in METHODS} | {k: int(v) for k, v in (x.split("=", 1) for x in a.steps)}
    out, run = Path(a.out), Path(a.out) / "run"
    timings_file = out / "timings.json"
    timings = json.loads(timings_file.read_text()) if timings_file.is_file() else {}
    try:
        for task, root in datasets.items():
            for method in a.methods.split(","):
                model = train(method, task, Path(root), out, steps[method], timings)
                key = f"eval/{method}/{task}"
                info = lerobot_eval(model, task, a.episodes, out / "lerobot_eval" / f"{method}_{task}", timings, key)
                label = f"{METHODS[method]['label']}, {steps[method]} steps"
                write_cell(run, method, task, as_armdata_eval_info(info, task=task, method=method, label=label,
                                                                   policy=model, raw=out / "lerobot_eval" /
                                                                   f"{method}_{task}"), label, method)
            folder = REPO / "pretrained" / task
            txl = run / "txl" / task
            if not (txl / "eval_info.json").is_file():
                _run([sys.executable, "-m", "armdata.cli", "eval", str(folder), "--task", task, "--episodes",
                      str(a.episodes), "--workers", "1", "--output", str(txl)], out / "logs" / f"armdata_eval_{task}.log", timings,
                     f"armdata_eval/txl/{task}")
            lerobot_eval(folder, task, a.episodes, out / "lerobot_eval" / f"txl_{task}", timings, f"eval/txl/{task}")
    finally:
        out.mkdir(parents=True, exist_ok=True)
        timings_file.write_text(json.dumps(timings, indent=1))
    report = out / "report"
    subprocess.run([sys.executable, "-m", "armdata.cli", "report", str(run), "--output", str(report)], cwd=REPO,
                   check=True)
    print((report / "report.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
