"""How long does the PathPlanning expert take to plan a scene, with and without stopping doomed Cartesian candidates?

    python benchmarks/expert_planning.py                      # scenes 0..79 of recipes/path_planning.yaml's env
    python benchmarks/expert_planning.py --scenes 200 --seed 1000000

Planning (`expert.reset()`) is most of what `armdata build` spends on this task, and nearly all of what a
`--plans=[direct,detour,rrt]` build spends on the scenes it skips: every scene tries the Cartesian candidates first,
and a joint-space scene is one where all of them (about 200) fail. The expert's `stop_doomed` stops simulating a
candidate at its first command that none of the margins it could still be chosen at accepts (every Cartesian margin
until a candidate is valid at one, then only the wider ones). Both settings plan the same scenes in one process, one core,
one after the other; the table gives mean seconds per scene by the kind of plan, the totals and their ratio, and
whether every plan came out bit for bit the same (it must: the stop only drops candidates that cannot be chosen).
A third pass plans the scenes as a build keeping only joint-space plans does (`reset_keeping`): a Cartesian scene is
then only classified, at its first candidate valid at any margin.
"""

from __future__ import annotations

import argparse
import hashlib
import time
from collections import defaultdict

import numpy as np

from armdata.dataset.recipe import parse_recipe
from armdata.envs import make_env
from armdata.experts import make_expert

JOINT_SPACE = ("direct", "detour", "rrt")


def plan_all(recipe: str, seeds: range, stop: bool, keep: tuple[str, ...] = ()
             ) -> tuple[dict[int, tuple], dict[str, list[float]]]:
    """({seed: (method, margin, plan digest)}, {method: seconds per scene}) with the expert's stop_doomed = stop,
    each scene planned by `reset_keeping(keep)` (as a build with `plans=keep` plans it; () = reset())."""
    env = make_env(parse_recipe(recipe).env)
    expert = make_expert(env)
    expert.stop_doomed = stop
    plans, times = {}, defaultdict(list)
    for seed in seeds:
        env.reset(seed=seed)
        t0 = time.perf_counter()
        expert.reset_keeping(keep)
        times[expert.method].append(time.perf_counter() - t0)
        plans[seed] = expert.method, expert.margin, hashlib.sha1(np.ascontiguousarray(expert.plan)).hexdigest()
    return plans, times


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--recipe", default="recipes/path_planning.yaml")
    ap.add_argument("--scenes", type=int, default=80)
    ap.add_argument("--seed", type=int, default=0, help="first scene's seed")
    a = ap.parse_args()
    if a.scenes < 1:
        ap.error(f"--scenes={a.scenes}: must be >= 1")
    seeds = range(a.seed, a.seed + a.scenes)
    base_plans, base = plan_all(a.recipe, seeds, False)
    new_plans, new = plan_all(a.recipe, seeds, True)
    kept_plans, kept = plan_all(a.recipe, seeds, True, JOINT_SPACE)
    print(f"PathPlanning expert, {a.scenes} scenes from seed {a.seed} ({a.recipe}), one core\n")
    print("| plan | scenes | every candidate simulated (s/scene) | doomed ones stopped (s/scene) | ratio | "
          f"a build keeping {'/'.join(JOINT_SPACE)} (s/scene) | ratio |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for method in sorted(base, key=lambda m: -len(base[m])):
        b, n, k = (float(np.mean(t.get(method, [np.nan]))) for t in (base, new, kept))
        print(f"| {method} | {len(base[method])} | {b:.3f} | {n:.3f} | {b / n:.2f}x | {k:.3f} | {b / k:.2f}x |")
    tb, tn, tk = (sum(map(sum, t.values())) for t in (base, new, kept))
    print(f"| all | {a.scenes} | {tb / a.scenes:.3f} | {tn / a.scenes:.3f} | **{tb / tn:.2f}x** | "
          f"{tk / a.scenes:.3f} | **{tb / tk:.2f}x** |")
    # a build keeping joint-space scenes plans those in full and only classifies the Cartesian ones
    kinds = sum(kept_plans[s][0] == base_plans[s][0] for s in seeds)
    joint = [s for s in seeds if base_plans[s][0] != "cartesian"]
    print(f"\nkind of plan the same when only classified: {kinds} / {a.scenes}; joint-space plans bit for bit the "
          f"same: {sum(kept_plans[s] == base_plans[s] for s in joint)} / {len(joint)}")
    if kinds != a.scenes or any(kept_plans[s] != base_plans[s] for s in joint):
        raise SystemExit("classifying changed what the expert plans")
    same = sum(base_plans[s] == new_plans[s] for s in seeds)
    print(f"\nplans bit for bit the same: {same} / {a.scenes}")
    if same != a.scenes:
        raise SystemExit(f"{a.scenes - same} plans differ: the early stop changed what the expert plans")


if __name__ == "__main__":
    main()
