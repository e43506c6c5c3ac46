"""`armdata experts`: measure each scripted expert's success over many seeds, executing its quantised commands.

    armdata experts --task grasp --episodes 500 --workers 2
"""

from __future__ import annotations

import argparse
import collections
import multiprocessing as mp
import sys
import time

import numpy as np

from armdata.constants import TASKS


def _run(args: tuple[str, int, list[str]]) -> tuple[int, bool, int, str, float]:
    import draccus

    from armdata.config import EnvConfig
    from armdata.rollout import run_expert_episode

    task, seed, overrides = args
    cfg = draccus.parse(EnvConfig, args=[f"--task.type={task}", *overrides])
    t0 = time.perf_counter()
    ep = run_expert_episode(cfg, seed)
    return seed, ep.success, ep.length, ep.reason, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="armdata experts", description=__doc__.splitlines()[0])
    ap.add_argument("--task", action="append", choices=TASKS, help="task (repeatable; default: all four)")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="first seed; seeds are seed..seed+episodes-1")
    ap.add_argument("--workers", type=int, default=0, help="processes (0 = all cores)")
    ap.add_argument("overrides", nargs="*", help="EnvConfig overrides, e.g. --sim.control_hz=20 (after --)")
    a = ap.parse_args(argv)
    workers = a.workers or mp.cpu_count()
    rows = []
    for task in a.task or TASKS:
        jobs = [(task, a.seed + i, a.overrides) for i in range(a.episodes)]
        t0 = time.perf_counter()
        if workers > 1:
            with mp.get_context("spawn").Pool(workers) as pool:
                res = pool.map(_run, jobs, chunksize=4)
        else:
            res = [_run(j) for j in jobs]
        wall = time.perf_counter() - t0
        ok = sum(r[1] for r in res)
        reasons = collections.Counter(r[3] or "time limit" for r in res if not r[1])
        rows.append((task, ok, len(res), np.mean([r[2] for r in res]), np.mean([r[4] for r in res]), wall,
                     "; ".join(f"{k}: {v}" for k, v in reasons.most_common()) or "-"))
        failed = [r[0] for r in res if not r[1]]
        if failed:
            print(f"{task}: failed seeds {failed[:20]}{' ...' if len(failed) > 20 else ''}", file=sys.stderr)
    print("| task | success | rate | mean steps | s/episode | wall s | failures |")
    print("|---|---|---|---|---|---|---|")
    for task, ok, n, steps, per, wall, why in rows:
        print(f"| {task} | {ok}/{n} | {100 * ok / n:.1f} % | {steps:.0f} | {per:.3f} | {wall:.1f} | {why} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
