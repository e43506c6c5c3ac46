"""Sample efficiency of fine-tuning: held-out success against online env steps, for

  pretrained_dqn   `armdata finetune` from the pretrained folder (the recipe as shipped)
  scratch_dqn      the same loop, a GTrXL trunk of the same size at a random init, trained with Q from sequence
                   replay (policies/dqn/sequences.py), no prior, uniform epsilon-greedy from 1 (CleanRL's schedule,
                   shortened to the budget)
  mlp_dqn          the same loop, a memoryless MLP on the current state, uniform epsilon-greedy from 1
  self_imitation   the pretrained policy's own successful rollouts of the same env steps, behaviour-cloned

same recipe, same budget, same training seeds (each method runs once per --seeds entry), same held-out seeds;
then a table (success at every evaluation, per seed and the mean; env steps to reach a success level) and a PNG.
It also measures, in the same run, the raw environment rate with random commands (one env, one process) against
the env steps/s of the DQN runs while they learn (all actor processes together, learner beside them).

    python benchmarks/finetune_efficiency.py --task grasp --env-steps 3000 --eval-every 1000 --seeds 0 1
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
METHODS = {
    "pretrained_dqn": [],
    "scratch_dqn": ["--init=scratch", "--explore=uniform", "--eps_start=1.0", "--eps_end=0.05"],
    "mlp_dqn": ["--init=mlp", "--explore=uniform", "--eps_start=1.0", "--eps_end=0.05"],
    "self_imitation": ["--method=self_imitation"],
}


def raw_env_rate(task_env, seconds: float) -> float:
    """Env steps per second of one env with uniformly random commands (resets included)."""
    from armdata.envs import make_env

    env = make_env(task_env)
    rng = np.random.default_rng(0)
    nvec = env.action_space.nvec
    env.reset(seed=0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, terminated, truncated, _ = env.step(np.array([rng.integers(k) for k in nvec]))
        n += 1
        if terminated or truncated:
            env.reset(seed=n)
    rate = n / (time.perf_counter() - t0)
    env.close()
    return rate


def select_action_ms(folder: str, env_config, episodes: int = 5) -> dict[str, np.ndarray]:
    """ms per `select_action` (one thread) of the pretrained policy alone and of its untrained Q-policy, each
    driving its own closed loop on the first held-out seeds (preprocessing not counted)."""
    import torch

    from armdata.envs import make_env
    from policies.dqn.controller import DQNController
    from policies.dqn.folder import grow_from_txl
    from policies.txl.controller import TXLController

    out = {}
    for name, ctrl in (("pretrained", TXLController(folder, overrides={"shield": False})),
                       ("q_policy", DQNController(*grow_from_txl(folder)))):
        env, times = make_env(env_config), []
        for seed in range(1_000_000, 1_000_000 + episodes):
            obs, _ = env.reset(seed=seed)
            ctrl.reset()
            done = False
            while not done:
                with torch.inference_mode():
                    batch = ctrl.fused.batch(obs)
                    t0 = time.perf_counter()
                    action = ctrl.policy.select_action(batch)
                    times.append(1e3 * (time.perf_counter() - t0))
                obs, _, terminated, truncated, _ = env.step(ctrl.fused.command(action))
                done = terminated or truncated
        env.close()
        out[name] = np.asarray(times)
    return out


def run(method: str, seed: int, args, out: Path) -> list[dict]:
    from policies.dqn.self_imitation import self_imitation
    from policies.dqn.train import finetune, parse

    recipe = REPO / "recipes" / f"finetune_{args.task}.yaml"
    cli = [f"--env_steps={args.env_steps}", f"--eval_every={args.eval_every}", f"--eval_episodes={args.eval_episodes}",
           f"--seed={seed}", f"--workers={args.workers}", f"--lanes={args.lanes}", f"--output={out}",
           "--progress=false", *METHODS[method], *args.extra]
    if args.policy:
        cli.append(f"--policy={args.policy}")
    cfg = parse(str(recipe), cli)
    return self_imitation(cfg) if cfg.method == "self_imitation" else finetune(cfg)


def steps_to(history: list[dict], level: float) -> float:
    """The first evaluated env step at which held-out success reached `level` (inf if never)."""
    return next((h["env_steps"] for h in history if h["success"] >= level), float("inf"))


def table(results: dict, raw_rate: float, level: float) -> str:
    points = sorted({h["env_steps"] for runs in results.values() for hist in runs.values() for h in hist})
    lines = ["held-out success (%) against online env steps; each cell: mean over seeds (per seed)",
             "method          | " + " | ".join(f"{p:>14}" for p in points) + f" | steps to {100 * level:.0f} %",
             "-" * (18 + 17 * len(points) + 16)]
    for method, runs in results.items():
        cells = []
        for p in points:
            vals = [next((h["success"] for h in hist if h["env_steps"] == p), None) for hist in runs.values()]
            vals = [v for v in vals if v is not None]
            cells.append(f"{100 * np.mean(vals):5.1f} ({'/'.join(f'{100 * v:.0f}' for v in vals)})" if vals
                         else "-")
        reach = [steps_to(hist, level) for hist in runs.values()]
        lines.append(f"{method:<15} | " + " | ".join(f"{c:>14}" for c in cells) + " | "
                     + ", ".join("never" if not np.isfinite(r) else str(int(r)) for r in reach))
    lines.append("")
    lines.append(f"raw env rate, random commands, one env in one process: {raw_rate:.0f} steps/s")
    for method, runs in results.items():
        rates = [h["env_steps_per_s"] for hist in runs.values() for h in hist[1:]
                 if np.isfinite(h.get("env_steps_per_s", float("nan")))]
        if rates:
            lines.append(f"{method:<15} env steps/s while learning (all actors): median {np.median(rates):.0f} "
                         f"({np.median(rates) / raw_rate:.2f}x the raw rate), range {min(rates):.0f}-{max(rates):.0f}")
    return "\n".join(lines)


def plot(results: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    for method, runs in results.items():
        points = sorted({h["env_steps"] for hist in runs.values() for h in hist})
        mean = [np.mean([h["success"] for hist in runs.values() for h in hist if h["env_steps"] == p]) for p in points]
        (line,) = ax.plot(points, 100 * np.asarray(mean), "o-", label=method)
        for hist in runs.values():
            ax.plot([h["env_steps"] for h in hist], [100 * h["success"] for h in hist], ".", color=line.get_color(),
                    alpha=0.4)
    ax.set_xlabel("online env steps")
    ax.set_ylabel("held-out success (%)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    import torch

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", default="grasp")
    p.add_argument("--policy", default=None, help="the pretrained folder (default: the recipe's)")
    p.add_argument("--env-steps", type=int, default=3000)
    p.add_argument("--eval-every", type=int, default=1000)
    p.add_argument("--eval-episodes", type=int, default=30)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--lanes", type=int, default=2)
    p.add_argument("--level", type=float, default=0.9, help="success level for the 'steps to' column")
    p.add_argument("--raw-seconds", type=float, default=10.0)
    p.add_argument("--out", default="out/bench/finetune")
    p.add_argument("extra", nargs="*", help="more --field=value for every run (after --)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    from armdata.eval.loop import policy_env_config

    folder = args.policy or f"pretrained/{args.task}"
    t0 = time.perf_counter()
    raw = raw_env_rate(policy_env_config(folder), args.raw_seconds)
    results: dict[str, dict[int, list[dict]]] = {}
    for method in args.methods:
        results[method] = {}
        for seed in args.seeds:
            t = time.perf_counter()
            results[method][seed] = run(method, seed, args, out / f"{method}_s{seed}")
            print(f"[bench] {method} seed {seed}: {time.perf_counter() - t:.0f} s", file=sys.stderr)
    raw_after = raw_env_rate(policy_env_config(folder), args.raw_seconds)
    rate = 0.5 * (raw + raw_after)
    text = table(results, rate, args.level)
    lat = select_action_ms(folder, policy_env_config(folder))
    text += "\n\nselect_action, one thread, closed loop on 5 held-out seeds (ms): " + "; ".join(
        f"{k} median {np.median(v):.3f} p99 {np.percentile(v, 99):.3f} over {len(v)} decisions"
        for k, v in lat.items())
    head = (f"task {args.task}, {args.env_steps} online env steps, evaluations every {args.eval_every} on "
            f"{args.eval_episodes} held-out seeds, training seeds {args.seeds}, {args.workers} actor process(es) x "
            f"{args.lanes} lanes, torch {torch.__version__}; raw env rate before / after the runs {raw:.0f} / "
            f"{raw_after:.0f} steps/s; {time.perf_counter() - t0:.0f} s in all")
    print(head + "\n" + text)
    (out / "table.md").write_text(head + "\n\n```\n" + text + "\n```\n")
    (out / "results.json").write_text(json.dumps({"args": vars(args), "raw_env_rate": [raw, raw_after],
                                                  "select_action_ms": {k: v.tolist() for k, v in lat.items()},
                                                  "results": results}, indent=1))
    plot(results, out / "success_vs_env_steps.png", f"{args.task}: held-out success against online env steps")
    print(f"wrote {out / 'table.md'}, {out / 'success_vs_env_steps.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
